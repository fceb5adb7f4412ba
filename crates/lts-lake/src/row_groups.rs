//! A session's prepared points by row group: each row group's bounds from its statistics, and
//! the points of only the row groups a reader asks for.
//!
//! Points are stored in Morton order of their tiles, so a row group (64 k rows) covers a small
//! patch of the site and a reader of one area needs few of them. The byte ranges of the row
//! groups asked for are fetched and decoded, nothing else; each file they come from is first
//! checked against the SHA-256 its name records, streamed through the hash without being kept
//! (a file whose every row group is asked for is fetched once and checked in memory).

use std::sync::Arc;

use bytes::{Buf, Bytes};
use futures::TryStreamExt;
use lts_core::{PreparedMap, SessionId, SiteId};
use object_store::{ObjectStore, ObjectStoreExt};
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use parquet::arrow::async_reader::ParquetObjectReader;
use parquet::file::reader::{ChunkReader, Length};
use parquet::file::statistics::Statistics;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::derived::prepared_rows;
use crate::error::{LakeError, Result};
use crate::files::{self, DataFile};
use crate::schema::PREPARED;
use crate::{Lake, checksum};

/// One row group of a session's prepared points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RowGroup {
    /// The data file, relative to the table's root.
    pub file: String,
    /// The row group's position in the file.
    pub index: usize,
    /// Its rows.
    pub rows: u64,
    /// Least x, y, z of its points by the file's statistics, in the session's frame
    /// (`-inf` where the statistics say nothing).
    pub min: [f32; 3],
    /// Greatest x, y, z (`+inf` where the statistics say nothing).
    pub max: [f32; 3],
}

/// Some byte ranges of one file, enough to decode the row groups they hold.
#[derive(Clone)]
pub(crate) struct Segments {
    pub(crate) len: u64,
    pub(crate) parts: Vec<(u64, Bytes)>,
}

impl Segments {
    fn slice(&self, start: u64, length: Option<usize>) -> parquet::errors::Result<Bytes> {
        self.parts
            .iter()
            .find(|(at, b)| start >= *at && start < *at + b.len() as u64)
            .and_then(|(at, b)| {
                let from = (start - at) as usize;
                let to = length.map_or(b.len(), |n| from + n);
                (to <= b.len()).then(|| b.slice(from..to))
            })
            .ok_or_else(|| {
                parquet::errors::ParquetError::General(format!(
                    "bytes at {start} of the file were not fetched"
                ))
            })
    }
}

impl Length for Segments {
    fn len(&self) -> u64 {
        self.len
    }
}

impl ChunkReader for Segments {
    type T = bytes::buf::Reader<Bytes>;

    fn get_read(&self, start: u64) -> parquet::errors::Result<Self::T> {
        Ok(self.slice(start, None)?.reader())
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        self.slice(start, Some(length))
    }
}

/// A data file of `table` that could not be read.
pub(crate) fn table_file_error(table: &str, f: &str, e: impl std::fmt::Display) -> LakeError {
    LakeError::DataFile {
        table: table.to_owned(),
        file: f.to_owned(),
        message: e.to_string(),
    }
}

fn file_error(f: &str, e: impl std::fmt::Display) -> LakeError {
    table_file_error(PREPARED.name, f, e)
}

pub(crate) fn object_path(table: &str, f: &str) -> Result<object_store::path::Path> {
    object_store::path::Path::parse(f).map_err(|e| table_file_error(table, f, e))
}

/// The Parquet metadata of a file of `table`, read from its footer alone.
pub(crate) async fn footer(
    table: &str,
    store: Arc<dyn ObjectStore>,
    f: &DataFile,
) -> Result<ArrowReaderMetadata> {
    let mut reader = ParquetObjectReader::new(store, object_path(table, &f.path)?)
        .with_file_size(f.size.max(0) as u64);
    ArrowReaderMetadata::load_async(&mut reader, ArrowReaderOptions::new())
        .await
        .map_err(|e| table_file_error(table, &f.path, e))
}

/// Refuses a file of `table` when its bytes do not have the SHA-256 its name records; streams
/// them through the hash, keeping none.
pub(crate) async fn check_streamed(table: &str, store: &dyn ObjectStore, file: &str) -> Result<()> {
    let Some(want) = checksum::recorded(file) else {
        return Ok(());
    };
    let err = |e: object_store::Error| table_file_error(table, file, e);
    let mut stream = store
        .get(&object_path(table, file)?)
        .await
        .map_err(err)?
        .into_stream();
    let mut h = Sha256::new();
    while let Some(chunk) = stream.try_next().await.map_err(err)? {
        h.update(&chunk);
    }
    let got = crate::hash::hex(&h.finalize());
    if got == want {
        Ok(())
    } else {
        Err(LakeError::Damaged {
            table: table.to_owned(),
            file: file.to_owned(),
            message: format!("its SHA-256 is {got}, it was written as {want}"),
        })
    }
}

/// A float column's bounds in one row group, infinite where the statistics say nothing.
fn bounds(meta: &parquet::file::metadata::RowGroupMetaData, column: Option<usize>) -> (f32, f32) {
    let stats = column.and_then(|c| meta.column(c).statistics());
    match stats {
        Some(Statistics::Float(s)) => (
            s.min_opt().copied().unwrap_or(f32::NEG_INFINITY),
            s.max_opt().copied().unwrap_or(f32::INFINITY),
        ),
        _ => (f32::NEG_INFINITY, f32::INFINITY),
    }
}

impl Lake {
    /// The row groups of a session's prepared points, in the order [`Lake::read_prepared`]
    /// gives their points, with their bounds from the files' statistics (their footers alone are
    /// read). Empty when the session was not prepared.
    pub fn prepared_row_groups(&self, site: &SiteId, session: &SessionId) -> Result<Vec<RowGroup>> {
        self.block_on(async {
            let table = self.load(&PREPARED, None).await?;
            let list = files::list_in_write_order(
                PREPARED.name,
                &table,
                &[("site", site.as_str()), ("session", session.as_str())],
            )
            .await?;
            let store = table.object_store();
            let mut out = Vec::new();
            for f in &list {
                let meta = footer(PREPARED.name, store.clone(), f).await?;
                let schema = meta.metadata().file_metadata().schema_descr();
                let column = |name: &str| {
                    schema
                        .columns()
                        .iter()
                        .position(|c| c.path().string() == name)
                };
                let (cx, cy, cz) = (column("x"), column("y"), column("z"));
                for (index, rg) in meta.metadata().row_groups().iter().enumerate() {
                    let (bx, by, bz) = (bounds(rg, cx), bounds(rg, cy), bounds(rg, cz));
                    out.push(RowGroup {
                        file: f.path.clone(),
                        index,
                        rows: rg.num_rows().max(0) as u64,
                        min: [bx.0, by.0, bz.0],
                        max: [bx.1, by.1, bz.1],
                    });
                }
            }
            Ok(out)
        })
    }

    /// The prepared points of the row groups `groups` of a session (from
    /// [`Lake::prepared_row_groups`]), one after the other in the order given: only their byte
    /// ranges are read, after each of their files is checked against its recorded SHA-256.
    pub fn read_prepared_groups(
        &self,
        site: &SiteId,
        session: &SessionId,
        groups: &[RowGroup],
    ) -> Result<PreparedMap> {
        let fetched: Vec<(usize, Segments, ArrowReaderMetadata)> = self.block_on(async {
            let table = self.load(&PREPARED, None).await?;
            let list = files::list_files(
                PREPARED.name,
                &table,
                &[("site", site.as_str()), ("session", session.as_str())],
            )
            .await?;
            let store = table.object_store();
            // Per file read: its metadata, and its bytes when every row group of it is asked
            // for (fetched once, checked in memory); otherwise its hash is checked streamed and
            // the row groups' ranges are fetched alone.
            let mut files: Vec<(DataFile, ArrowReaderMetadata, Option<Bytes>)> = Vec::new();
            let mut out = Vec::with_capacity(groups.len());
            for g in groups {
                let at = match files.iter().position(|(f, _, _)| f.path == g.file) {
                    Some(at) => at,
                    None => {
                        let f = list.iter().find(|f| f.path == g.file).ok_or_else(|| {
                            file_error(
                                &g.file,
                                format!("not a file of session {site}/{session}'s prepared points"),
                            )
                        })?;
                        let meta = footer(PREPARED.name, store.clone(), f).await?;
                        let asked = groups.iter().filter(|x| x.file == f.path).count();
                        let whole = if asked >= meta.metadata().num_row_groups() {
                            let path = object_path(PREPARED.name, &f.path)?;
                            let bytes = async { store.get(&path).await?.bytes().await }
                                .await
                                .map_err(|e| file_error(&f.path, e))?;
                            checksum::check(PREPARED.name, &f.path, &bytes)?;
                            Some(bytes)
                        } else {
                            check_streamed(PREPARED.name, store.as_ref(), &f.path).await?;
                            None
                        };
                        files.push((f.clone(), meta, whole));
                        files.len() - 1
                    }
                };
                let (f, meta, whole) = &files[at];
                let rg = meta
                    .metadata()
                    .row_groups()
                    .get(g.index)
                    .ok_or_else(|| file_error(&f.path, format!("no row group {}", g.index)))?;
                let part = match whole {
                    Some(bytes) => (0, bytes.clone()),
                    None => {
                        let (start, end) =
                            rg.columns().iter().fold((u64::MAX, 0u64), |(s, e), c| {
                                let (at, n) = c.byte_range();
                                (s.min(at), e.max(at + n))
                            });
                        let bytes = store
                            .get_range(&object_path(PREPARED.name, &f.path)?, start..end.max(start))
                            .await
                            .map_err(|e| file_error(&f.path, e))?;
                        (start, bytes)
                    }
                };
                out.push((
                    g.index,
                    Segments {
                        len: f.size.max(0) as u64,
                        parts: vec![part],
                    },
                    meta.clone(),
                ));
            }
            Ok::<_, LakeError>(out)
        })?;
        let decoded: Vec<PreparedMap> = fetched
            .into_par_iter()
            .zip(groups.par_iter())
            .map(|((index, segments, meta), g)| {
                let rows = g.rows.max(1) as usize;
                let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(segments, meta)
                    .with_row_groups(vec![index])
                    .with_batch_size(rows)
                    .build()
                    .map_err(|e| file_error(&g.file, e))?;
                let mut m = PreparedMap::default();
                for b in reader {
                    let b = b.map_err(|e| file_error(&g.file, e))?;
                    prepared_rows(&g.file, &b, &mut m)?;
                }
                if m.len() as u64 != g.rows {
                    return Err(file_error(
                        &g.file,
                        format!(
                            "row group {} holds {} rows, its footer said {}",
                            index,
                            m.len(),
                            g.rows
                        ),
                    ));
                }
                Ok(m)
            })
            .collect::<Result<_>>()?;
        let mut all = PreparedMap::default();
        for m in decoded {
            all.append(m);
        }
        Ok(all)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn session_of(n: usize) -> PreparedMap {
        // Points along a line, in order: each row group a stretch of it.
        PreparedMap {
            xyz: (0..n)
                .map(|i| [i as f32 * 0.01, (i % 7) as f32, (i % 3) as f32])
                .collect(),
            ground: (0..n).map(|i| i % 5 == 0).collect(),
            outlier: (0..n).map(|i| i % 11 == 0).collect(),
            normal: (0..n).map(|_| [0.0, 0.0, 1.0]).collect(),
        }
    }

    #[test]
    fn row_groups_read_alone_equal_the_whole_session() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().to_str().expect("utf-8")).expect("lake");
        let (site, session) = (
            SiteId::new("a").expect("site"),
            SessionId::new("s0").expect("session"),
        );
        let rows = crate::writer::ROW_GROUP_ROWS;
        let map = session_of(2 * rows + 1000);
        lake.write_prepared(&site, &session, &map).expect("write");
        let groups = lake.prepared_row_groups(&site, &session).expect("groups");
        assert_eq!(groups.len(), 3);
        assert_eq!(groups.iter().map(|g| g.rows).sum::<u64>(), map.len() as u64);
        let whole = lake.read_prepared(&site, &session).expect("read");
        assert_eq!(
            lake.read_prepared_groups(&site, &session, &groups)
                .expect("groups"),
            whole
        );
        // One row group alone: its rows, inside its bounds.
        let mut first = 0usize;
        for g in &groups {
            let part = lake
                .read_prepared_groups(&site, &session, std::slice::from_ref(g))
                .expect("one group");
            let n = g.rows as usize;
            assert_eq!(part.xyz, whole.xyz[first..first + n]);
            assert_eq!(part.ground, whole.ground[first..first + n]);
            assert!(
                part.xyz
                    .iter()
                    .all(|p| (0..3).all(|a| p[a] >= g.min[a] && p[a] <= g.max[a]))
            );
            first += n;
        }
        assert!(groups[0].max[0] < groups[2].min[0], "{groups:?}");

        // A damaged file is refused, named.
        let path = dir.path().join("prepared").join(&groups[0].file);
        let mut bytes = std::fs::read(&path).expect("file");
        let at = bytes.len() / 2;
        bytes[at] ^= 0x55;
        std::fs::write(&path, bytes).expect("damage");
        let err = lake
            .read_prepared_groups(&site, &session, &groups[2..])
            .expect_err("damaged");
        assert!(
            matches!(err, LakeError::Damaged { .. }) && err.to_string().contains(&groups[0].file),
            "{err}"
        );
    }
}
