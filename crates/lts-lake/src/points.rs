//! Writing and reading the raw points of a session.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Float32Array, Int32Array, RecordBatch};
use deltalake::DeltaTable;
use deltalake::kernel::Add;
use lts_core::{SessionId, SessionMap, SiteId};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rayon::prelude::*;

use crate::error::{LakeError, Result};
use crate::lake::Lake;
use crate::schema::POINTS;
use crate::writer::{DataWriter, EncodedFile};

/// Writes the points of one session as data files that no commit references yet.
///
/// Call [`PointsWriter::write_chunk`] with spatially sorted chunks (each becomes one Parquet
/// file of row groups of [`crate::writer::ROW_GROUP_ROWS`]), then [`PointsWriter::finish`]; the files become
/// part of the lake only through [`Lake::commit_session`].
///
/// The files' logged modification times are made strictly increasing in write order
/// ([`crate::files::in_write_order`]), so [`Lake::read_points`] gives the chunks back in the
/// order they were written, in every lake they are written to.
pub struct PointsWriter<'a> {
    lake: &'a Lake,
    site: SiteId,
    session: SessionId,
    writer: DataWriter,
    pending: PendingPoints,
    /// Restoring instead of writing: the damaged files (paths in the points table) that chunks
    /// reproducing them bit for bit are written back to (see [`Lake::points_restorer`]).
    restore: Option<Vec<String>>,
    /// Files encoded by the last [`PointsWriter::write_chunks`], put by the next one (while it
    /// encodes) or by [`PointsWriter::finish`].
    unput: Vec<EncodedFile>,
}

/// Data files written for a session and not yet committed.
#[derive(Debug, Clone, Default)]
pub struct PendingPoints {
    pub(crate) adds: Vec<Add>,
    /// Rows written.
    pub rows: u64,
    /// Bytes written.
    pub bytes: u64,
    /// Whether the points carry intensity.
    pub has_intensity: bool,
    /// Restoring: the damaged files put back (the other chunks are not written).
    pub restored: Vec<String>,
}

impl PendingPoints {
    /// Number of files written.
    pub fn files(&self) -> usize {
        self.adds.len()
    }
}

impl<'a> PointsWriter<'a> {
    pub(crate) fn new(lake: &'a Lake, site: &SiteId, session: &SessionId) -> Result<Self> {
        let table: DeltaTable = lake.block_on(lake.load(&POINTS, None))?;
        let writer = DataWriter::for_table(&POINTS, &table);
        Ok(Self {
            lake,
            site: site.clone(),
            session: session.clone(),
            writer,
            pending: PendingPoints::default(),
            restore: None,
            unput: Vec::new(),
        })
    }

    /// Writes one chunk of points as one data file.
    pub fn write_chunk(&mut self, chunk: &SessionMap) -> Result<()> {
        self.write_chunks(std::slice::from_ref(chunk))
    }

    /// [`PointsWriter::write_chunk`] for each of `chunks`, in order, their files encoded in
    /// parallel: the files and their order are those of writing the chunks one by one.
    pub fn write_chunks(&mut self, chunks: &[SessionMap]) -> Result<()> {
        let chunks: Vec<&SessionMap> = chunks.iter().filter(|c| !c.is_empty()).collect();
        for chunk in &chunks {
            self.pending.has_intensity |= chunk.intensity.is_some();
            self.pending.rows += chunk.len() as u64;
        }
        if let Some(targets) = &self.restore {
            let batches = chunks
                .par_iter()
                .map(|c| points_batch(&self.site, &self.session, c))
                .collect::<Result<Vec<_>>>()?;
            for batch in &batches {
                let restored = self.lake.block_on(self.writer.restore(batch, targets))?;
                self.pending.restored.extend(restored);
            }
            return Ok(());
        }
        let schema = self.writer.file_schema().clone();
        let files = chunks
            .par_iter()
            .map(|c| {
                RecordBatch::try_new(schema.clone(), point_columns(c))
                    .map_err(|e| LakeError::arrow(POINTS.name, e))
            })
            .collect::<Result<Vec<_>>>()?;
        // The files of the last call are put while these are encoded.
        let unput = std::mem::take(&mut self.unput);
        let (encoded, put) = rayon::join(|| self.writer.encode_files(&files), || self.put(unput));
        self.add(put?);
        self.unput = encoded?;
        Ok(())
    }

    /// Puts `files` of this session in order.
    fn put(&self, files: Vec<EncodedFile>) -> Result<Vec<Add>> {
        if files.is_empty() {
            return Ok(Vec::new());
        }
        let values = [self.site.to_string(), self.session.to_string()];
        self.lake.block_on(self.writer.put_files(&values, files))
    }

    fn add(&mut self, adds: Vec<Add>) {
        self.pending.bytes += adds.iter().map(|a| a.size.max(0) as u64).sum::<u64>();
        self.pending.adds.extend(adds);
    }

    /// The files written, the last ones put now, to hand to [`Lake::commit_session`].
    pub fn finish(mut self) -> Result<PendingPoints> {
        let unput = std::mem::take(&mut self.unput);
        let adds = self.put(unput)?;
        self.add(adds);
        crate::files::in_write_order(&mut self.pending.adds);
        Ok(self.pending)
    }
}

/// The file columns of a chunk: x, y, z, intensity, scan.
fn point_columns(chunk: &SessionMap) -> Vec<ArrayRef> {
    let col = |k: usize| -> ArrayRef {
        Arc::new(Float32Array::from_iter_values(
            chunk.xyz.iter().map(|p| p[k]),
        ))
    };
    let intensity: ArrayRef = match &chunk.intensity {
        Some(v) => Arc::new(Float32Array::from(v.clone())),
        None => Arc::new(Float32Array::new_null(chunk.len())),
    };
    let scan: ArrayRef = Arc::new(Int32Array::from_iter_values(
        chunk.scan.iter().map(|s| *s as i32),
    ));
    vec![col(0), col(1), col(2), intensity, scan]
}

/// A chunk as a batch of the points table, partition columns included.
fn points_batch(site: &SiteId, session: &SessionId, chunk: &SessionMap) -> Result<RecordBatch> {
    let n = chunk.len();
    let mut columns = vec![
        crate::writer::repeated(site.as_str(), n),
        crate::writer::repeated(session.as_str(), n),
    ];
    columns.extend(point_columns(chunk));
    RecordBatch::try_new(POINTS.arrow_schema(), columns)
        .map_err(|e| LakeError::arrow(POINTS.name, e))
}

fn f32_column<'b>(batch: &'b RecordBatch, name: &str, file: &str) -> Result<&'b Float32Array> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<Float32Array>())
        .ok_or_else(|| LakeError::DataFile {
            table: POINTS.name.into(),
            file: file.into(),
            message: format!("column {name} missing or not float"),
        })
}

impl Lake {
    /// Starts writing the points of a session (see [`PointsWriter`]).
    pub fn points_writer(&self, site: &SiteId, session: &SessionId) -> Result<PointsWriter<'_>> {
        PointsWriter::new(self, site, session)
    }

    /// A writer that writes nothing new: each chunk is encoded as [`PointsWriter`] would write
    /// it and, where its bytes hash as one of the damaged files `targets` (paths in the points
    /// table) records, put back at that path (see `restore.rs`).
    pub fn points_restorer(
        &self,
        site: &SiteId,
        session: &SessionId,
        targets: Vec<String>,
    ) -> Result<PointsWriter<'_>> {
        let mut w = PointsWriter::new(self, site, session)?;
        w.restore = Some(targets);
        Ok(w)
    }

    /// Reads back the points of a session, in stored (spatial) order, at the latest points
    /// version or at `version`: its files in the order they were written (see
    /// [`PointsWriter`]), each file's rows in order.
    ///
    /// The files are decoded side by side, each a batch at a time straight into vectors of its
    /// own, and only the columns a [`SessionMap`] holds: a session's batches are never all in
    /// memory at once, nor its partition columns decoded.
    pub fn read_points(
        &self,
        site: &SiteId,
        session: &SessionId,
        version: Option<i64>,
    ) -> Result<SessionMap> {
        let filters = [("site", site.as_str()), ("session", session.as_str())];
        let fetched = self.block_on(self.fetch_partition(&POINTS, &filters, version))?;
        let pieces: Vec<SessionMap> = fetched
            .into_par_iter()
            .map(|(file, bytes)| points_of_file(&file.path, bytes))
            .collect::<Result<_>>()?;
        let rows: usize = pieces.iter().map(SessionMap::len).sum();
        let all_intensity = pieces.iter().all(|p| p.intensity.is_some());
        let mut out = SessionMap {
            xyz: Vec::with_capacity(rows),
            scan: Vec::with_capacity(rows),
            intensity: (all_intensity && rows > 0).then(|| Vec::with_capacity(rows)),
        };
        for piece in pieces {
            out.xyz.extend_from_slice(&piece.xyz);
            out.scan.extend_from_slice(&piece.scan);
            if let (Some(all), Some(i)) = (out.intensity.as_mut(), &piece.intensity) {
                all.extend_from_slice(i);
            }
        }
        Ok(out)
    }
}

/// The points of one data file of the points table (`path`, its bytes), checked against the
/// SHA-256 its name records and decoded a batch at a time; its intensities only when none is
/// null.
fn points_of_file(path: &str, bytes: bytes::Bytes) -> Result<SessionMap> {
    let err = |message: String| LakeError::DataFile {
        table: POINTS.name.into(),
        file: path.into(),
        message,
    };
    crate::checksum::check(POINTS.name, path, &bytes)?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(bytes).map_err(|e| err(e.to_string()))?;
    let rows = builder.metadata().file_metadata().num_rows().max(0) as usize;
    let mask = ProjectionMask::columns(
        builder.parquet_schema(),
        ["x", "y", "z", "intensity", "scan"],
    );
    let reader = builder
        .with_projection(mask)
        .with_batch_size(64 * 1024)
        .build()
        .map_err(|e| err(e.to_string()))?;
    let mut out = SessionMap {
        xyz: Vec::with_capacity(rows),
        scan: Vec::with_capacity(rows),
        intensity: None,
    };
    let mut intensity = Vec::with_capacity(rows);
    let mut all_intensity = true;
    for b in reader {
        let b = b.map_err(|e| err(e.to_string()))?;
        let (x, y, z) = (
            f32_column(&b, "x", path)?,
            f32_column(&b, "y", path)?,
            f32_column(&b, "z", path)?,
        );
        let i = f32_column(&b, "intensity", path)?;
        let scan = b
            .column_by_name("scan")
            .and_then(|c| c.as_any().downcast_ref::<Int32Array>())
            .ok_or_else(|| err("column scan missing or not int".into()))?;
        for r in 0..b.num_rows() {
            out.xyz.push([x.value(r), y.value(r), z.value(r)]);
            out.scan.push(scan.value(r).max(0) as u32);
        }
        if i.null_count() > 0 {
            all_intensity = false;
        } else if all_intensity {
            intensity.extend_from_slice(i.values());
        }
    }
    out.intensity = all_intensity.then_some(intensity);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checksum;

    fn chunk(n: usize, seed: u32) -> SessionMap {
        SessionMap {
            xyz: (0..n)
                .map(|i| {
                    let v = (i as u32).wrapping_mul(2_654_435_761) ^ seed;
                    [(v % 1000) as f32 * 0.01, (v / 1000 % 1000) as f32, i as f32]
                })
                .collect(),
            intensity: Some((0..n).map(|i| (i % 7) as f32).collect()),
            scan: (0..n).map(|i| (i / 100) as u32).collect(),
        }
    }

    #[test]
    fn chunks_encoded_together_are_the_files_written_one_by_one() {
        let dir = tempfile::tempdir().unwrap();
        let site = SiteId::new("s").unwrap();
        let session = SessionId::new("a").unwrap();
        let chunks = [
            chunk(70_000, 1),
            SessionMap::default(),
            chunk(5, 2),
            chunk(3000, 3),
        ];
        let files = |lake: &str, together: bool| {
            let lake = Lake::open(dir.path().join(lake).to_str().unwrap()).unwrap();
            let mut w = lake.points_writer(&site, &session).unwrap();
            if together {
                w.write_chunks(&chunks).unwrap();
            } else {
                chunks.iter().for_each(|c| w.write_chunk(c).unwrap());
            }
            let p = w.finish().unwrap();
            let hashes: Vec<String> = p
                .adds
                .iter()
                .map(|a| checksum::recorded(&a.path).unwrap().to_owned())
                .collect();
            (hashes, p.rows, p.bytes, p.has_intensity)
        };
        let one_by_one = files("one", false);
        assert_eq!(one_by_one.0.len(), 3);
        assert_eq!(one_by_one.1, 73_005);
        assert_eq!(files("together", true), one_by_one);
        // The files are those of the table's own batches (partition columns included) encoded
        // as every other table's files are.
        let lake = Lake::open(dir.path().join("full").to_str().unwrap()).unwrap();
        let table = lake.block_on(lake.load(&POINTS, None)).unwrap();
        let writer = DataWriter::for_table(&POINTS, &table);
        let full: Vec<String> = chunks
            .iter()
            .filter(|c| !c.is_empty())
            .map(|c| {
                let batch = points_batch(&site, &session, c).unwrap();
                let mut parts = writer.split(&batch).unwrap();
                assert_eq!(parts.len(), 1);
                let (_, part) = parts.pop().unwrap();
                writer
                    .encode(&part, crate::writer::Encoding::CURRENT)
                    .unwrap()
                    .1
            })
            .collect();
        assert_eq!(full, one_by_one.0);
    }
}
