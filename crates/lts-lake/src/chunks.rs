//! A session's rows of one table a few row groups at a time, in the order the whole read gives
//! them: how a stage reads a session larger than it wants to hold.
//!
//! Every file is checked against the SHA-256 its name records before any of its rows is given:
//! a small file is fetched whole and checked in memory, a large one is streamed through the hash
//! first and then read a range of row groups at a time.

use std::collections::VecDeque;
use std::sync::Arc;

use arrow::array::RecordBatch;
use bytes::Bytes;
use lts_core::{LabelMap, PreparedMap, SessionId, SiteId};
use object_store::{ObjectStore, ObjectStoreExt};
use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ParquetRecordBatchReaderBuilder};
use rayon::prelude::*;

use crate::derived::{label_rows, prepared_rows};
use crate::error::{LakeError, Result};
use crate::files::{self, DataFile};
use crate::row_groups::{Segments, check_streamed, footer, object_path, table_file_error};
use crate::schema::{LABELS, PREPARED, TableSpec};
use crate::{Lake, checksum};

/// Files up to this size are fetched whole and checked in memory; larger ones are hashed as a
/// stream and then read by ranges, so that no more than this is held of a file at once.
const WHOLE_FILE_BYTES: i64 = 64 << 20;

/// The file being read: its footer, its bytes when fetched whole, its next row group.
struct OpenFile {
    file: DataFile,
    meta: ArrowReaderMetadata,
    whole: Option<Bytes>,
    next: usize,
}

/// A session's data files of one table, read a few row groups at a time.
struct SessionRows<'a> {
    lake: &'a Lake,
    table: &'static str,
    store: Arc<dyn ObjectStore>,
    files: VecDeque<(DataFile, ArrowReaderMetadata)>,
    open: Option<OpenFile>,
    rows_per_read: usize,
    rows: u64,
    /// Files up to this size are fetched whole ([`WHOLE_FILE_BYTES`] but in tests).
    whole_file_bytes: i64,
}

impl<'a> SessionRows<'a> {
    /// The files of `spec` for `site`/`session` at `version` (the latest when `None`), in write
    /// order, with their footers; at most `rows_per_read` rows a read (at least one row group).
    fn open(
        lake: &'a Lake,
        spec: &'static TableSpec,
        site: &SiteId,
        session: &SessionId,
        version: Option<i64>,
        rows_per_read: usize,
    ) -> Result<Self> {
        let (store, files) = lake.block_on(async {
            let table = lake.load(spec, version).await?;
            let list = files::list_in_write_order(
                spec.name,
                &table,
                &[("site", site.as_str()), ("session", session.as_str())],
            )
            .await?;
            let store = table.object_store();
            let mut files = VecDeque::with_capacity(list.len());
            for f in list {
                let meta = footer(spec.name, store.clone(), &f).await?;
                files.push_back((f, meta));
            }
            Ok::<_, LakeError>((store, files))
        })?;
        let rows = files
            .iter()
            .map(|(_, m)| m.metadata().file_metadata().num_rows().max(0) as u64)
            .sum();
        Ok(Self {
            lake,
            table: spec.name,
            store,
            files,
            open: None,
            rows_per_read: rows_per_read.max(1),
            rows,
            whole_file_bytes: WHOLE_FILE_BYTES,
        })
    }

    /// Opens the next file: fetched whole and checked, or hashed as a stream.
    fn open_next(&mut self) -> Result<bool> {
        let Some((file, meta)) = self.files.pop_front() else {
            return Ok(false);
        };
        let (table, store, whole_file_bytes) =
            (self.table, self.store.clone(), self.whole_file_bytes);
        let whole = self.lake.block_on(async {
            if file.size <= whole_file_bytes {
                let path = object_path(table, &file.path)?;
                let bytes = async { store.get(&path).await?.bytes().await }
                    .await
                    .map_err(|e| table_file_error(table, &file.path, e))?;
                checksum::check(table, &file.path, &bytes)?;
                Ok::<_, LakeError>(Some(bytes))
            } else {
                check_streamed(table, store.as_ref(), &file.path).await?;
                Ok(None)
            }
        })?;
        self.open = Some(OpenFile {
            file,
            meta,
            whole,
            next: 0,
        });
        Ok(true)
    }

    /// The next row groups' batches (one per row group, in order) and their file; `None` at
    /// the end.
    fn next_groups(&mut self) -> Result<Option<(DataFile, Vec<RecordBatch>)>> {
        loop {
            if self.open.is_none() && !self.open_next()? {
                return Ok(None);
            }
            let Some(o) = self.open.as_mut() else {
                return Ok(None);
            };
            let groups = o.meta.metadata().row_groups();
            if o.next >= groups.len() {
                self.open = None;
                continue;
            }
            let (first, mut end, mut rows) = (o.next, o.next, 0u64);
            while end < groups.len()
                && (end == first
                    || rows + groups[end].num_rows().max(0) as u64 <= self.rows_per_read as u64)
            {
                rows += groups[end].num_rows().max(0) as u64;
                end += 1;
            }
            let (table, path) = (self.table, o.file.path.clone());
            let segments = match &o.whole {
                Some(bytes) => Segments {
                    len: bytes.len() as u64,
                    parts: vec![(0, bytes.clone())],
                },
                None => {
                    let (start, stop) = groups[first..end].iter().flat_map(|g| g.columns()).fold(
                        (u64::MAX, 0u64),
                        |(s, e), c| {
                            let (at, n) = c.byte_range();
                            (s.min(at), e.max(at + n))
                        },
                    );
                    let start = start.min(stop);
                    let store = self.store.clone();
                    let bytes = self.lake.block_on(async {
                        store
                            .get_range(&object_path(table, &path)?, start..stop)
                            .await
                            .map_err(|e| table_file_error(table, &path, e))
                    })?;
                    Segments {
                        len: o.file.size.max(0) as u64,
                        parts: vec![(start, bytes)],
                    }
                }
            };
            let meta = o.meta.clone();
            o.next = end;
            let batches = (first..end)
                .into_par_iter()
                .map(|index| {
                    let err = |e: parquet::errors::ParquetError| table_file_error(table, &path, e);
                    let rows = meta.metadata().row_group(index).num_rows().max(1) as usize;
                    let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(
                        segments.clone(),
                        meta.clone(),
                    )
                    .with_row_groups(vec![index])
                    .with_batch_size(rows)
                    .build()
                    .map_err(err)?;
                    let mut out = Vec::new();
                    for b in reader {
                        out.push(b.map_err(|e| table_file_error(table, &path, e))?);
                    }
                    Ok(out)
                })
                .collect::<Result<Vec<Vec<RecordBatch>>>>()?
                .into_iter()
                .flatten()
                .collect();
            return Ok(Some((o.file.clone(), batches)));
        }
    }
}

/// A session's prepared points a few row groups at a time (see [`Lake::prepared_chunks`]).
pub struct PreparedChunks<'a> {
    rows: SessionRows<'a>,
}

impl PreparedChunks<'_> {
    /// The session's prepared points in all, by the files' footers.
    pub fn rows(&self) -> u64 {
        self.rows.rows
    }
}

impl Iterator for PreparedChunks<'_> {
    type Item = Result<PreparedMap>;

    fn next(&mut self) -> Option<Self::Item> {
        let chunk = |(file, batches): (DataFile, Vec<RecordBatch>)| {
            let mut m = PreparedMap::default();
            for b in &batches {
                prepared_rows(&file.path, b, &mut m)?;
            }
            Ok(m)
        };
        self.rows
            .next_groups()
            .transpose()
            .map(|r| r.and_then(chunk))
    }
}

/// A session's stored labels, taken a given number of points at a time (see
/// [`Lake::labels_chunks`]).
pub struct LabelChunks<'a> {
    rows: SessionRows<'a>,
    ids: Vec<SessionId>,
    buffer: LabelMap,
    session: SessionId,
}

impl LabelChunks<'_> {
    /// The session's labelled points in all, by the files' footers.
    pub fn rows(&self) -> u64 {
        self.rows.rows
    }

    /// The labels of the next `n` points; an error when fewer are left.
    pub fn take(&mut self, n: usize) -> Result<LabelMap> {
        while self.buffer.len() < n {
            let Some((file, batches)) = self.rows.next_groups()? else {
                return Err(LakeError::corrupt(
                    LABELS.name,
                    format!(
                        "session {}: {n} labels asked for, {} left",
                        self.session,
                        self.buffer.len()
                    ),
                ));
            };
            for b in &batches {
                label_rows(&file, b, &self.ids, &mut self.buffer)?;
            }
        }
        let rest = self.buffer.split_off(n);
        Ok(std::mem::replace(&mut self.buffer, rest))
    }
}

impl Lake {
    /// A session's prepared points as [`Lake::read_prepared`] gives them, in chunks of whole row
    /// groups of at most `rows` points each (at least one row group): what is held at once is a
    /// chunk, and of a large file its current range. Each file is checked against its recorded
    /// SHA-256 before its first chunk. Empty when the session was not prepared.
    pub fn prepared_chunks(
        &self,
        site: &SiteId,
        session: &SessionId,
        rows: usize,
    ) -> Result<PreparedChunks<'_>> {
        Ok(PreparedChunks {
            rows: SessionRows::open(self, &PREPARED, site, session, None, rows)?,
        })
    }

    /// A session's labels as [`Lake::read_labels`] gives them (latest version, `ids[j]` naming
    /// session index `j`), taken a number of points at a time with [`LabelChunks::take`].
    pub fn labels_chunks(
        &self,
        site: &SiteId,
        session: &SessionId,
        ids: &[SessionId],
    ) -> Result<LabelChunks<'_>> {
        Ok(LabelChunks {
            rows: SessionRows::open(
                self,
                &LABELS,
                site,
                session,
                None,
                crate::writer::ROW_GROUP_ROWS,
            )?,
            ids: ids.to_vec(),
            buffer: LabelMap::default(),
            session: session.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::row_groups::tests::session_of;
    use crate::writer::ROW_GROUP_ROWS;

    fn ids() -> (SiteId, SessionId) {
        (
            SiteId::new("a").expect("site"),
            SessionId::new("s0").expect("session"),
        )
    }

    fn concat(chunks: impl Iterator<Item = Result<PreparedMap>>, most: &mut usize) -> PreparedMap {
        let mut all = PreparedMap::default();
        for c in chunks {
            let c = c.expect("chunk");
            *most = (*most).max(c.len());
            all.append(c);
        }
        all
    }

    #[test]
    fn prepared_chunks_are_the_whole_read_a_few_row_groups_at_a_time() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().to_str().expect("utf-8")).expect("lake");
        let (site, session) = ids();
        let map = session_of(3 * ROW_GROUP_ROWS + 77);
        lake.write_prepared(&site, &session, &map).expect("write");
        let whole = lake.read_prepared(&site, &session).expect("read");
        assert_eq!(whole, map);
        for (rows, most_expected) in [
            (1, ROW_GROUP_ROWS),
            (ROW_GROUP_ROWS, ROW_GROUP_ROWS),
            (2 * ROW_GROUP_ROWS + 5, 2 * ROW_GROUP_ROWS),
            (usize::MAX, map.len()),
        ] {
            for whole_file_bytes in [WHOLE_FILE_BYTES, 0] {
                let mut chunks = lake.prepared_chunks(&site, &session, rows).expect("chunks");
                chunks.rows.whole_file_bytes = whole_file_bytes;
                assert_eq!(chunks.rows(), map.len() as u64);
                let mut most = 0;
                assert_eq!(concat(chunks, &mut most), whole, "{rows} rows a chunk");
                assert_eq!(most, most_expected, "{rows} rows a chunk");
            }
        }
        // A session never prepared: no chunk.
        let other = SessionId::new("s1").expect("session");
        let mut none = lake.prepared_chunks(&site, &other, 10).expect("chunks");
        assert_eq!(none.rows(), 0);
        assert!(none.next().is_none());

        // A damaged file is refused before any of its rows is given, fetched whole or by ranges.
        let file = lake.prepared_row_groups(&site, &session).expect("groups")[0]
            .file
            .clone();
        let path = dir.path().join("prepared").join(&file);
        let mut bytes = std::fs::read(&path).expect("file");
        let at = bytes.len() / 2;
        bytes[at] ^= 0x55;
        std::fs::write(&path, bytes).expect("damage");
        for whole_file_bytes in [WHOLE_FILE_BYTES, 0] {
            let mut chunks = lake.prepared_chunks(&site, &session, 1).expect("chunks");
            chunks.rows.whole_file_bytes = whole_file_bytes;
            let err = chunks.next().expect("an answer").expect_err("damaged");
            assert!(
                matches!(err, LakeError::Damaged { .. }) && err.to_string().contains(&file),
                "{err}"
            );
        }
    }

    #[test]
    fn a_prepared_file_written_a_part_at_a_time_is_the_one_written_at_once() {
        let (site, session) = ids();
        let map = session_of(3 * ROW_GROUP_ROWS + 77);
        let file_of = |part_rows: usize| -> (String, i64) {
            let dir = tempfile::tempdir().expect("tempdir");
            let lake = Lake::open(dir.path().to_str().expect("utf-8")).expect("lake");
            lake.write_prepared_parts(&site, &[(session.clone(), &map)], part_rows)
                .expect("write");
            assert_eq!(lake.read_prepared(&site, &session).expect("read"), map);
            let files = lake
                .block_on(async {
                    let t = lake.load(&crate::schema::PREPARED, None).await?;
                    files::list_files(crate::schema::PREPARED.name, &t, &[]).await
                })
                .expect("files");
            assert_eq!(files.len(), 1, "{part_rows} rows a part");
            let sha = checksum::recorded(&files[0].path).unwrap_or_default();
            (sha.to_owned(), files[0].size)
        };
        // One part, and parts of one and of two row groups: the same file (its name ends in
        // its SHA-256), which is also what one batch of the whole session encodes to.
        let whole = file_of(64 * ROW_GROUP_ROWS);
        assert_eq!(file_of(ROW_GROUP_ROWS), whole);
        assert_eq!(file_of(2 * ROW_GROUP_ROWS), whole);
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().to_str().expect("utf-8")).expect("lake");
        let table = lake
            .block_on(lake.load(&crate::schema::PREPARED, None))
            .expect("table");
        let w = crate::writer::DataWriter::for_table(&crate::schema::PREPARED, &table);
        let batch = crate::derived::prepared_batch(&site, &session, &map).expect("batch");
        let (bytes, sha, _) = w
            .encode(&batch, crate::writer::Encoding::CURRENT)
            .expect("encode");
        assert_eq!((sha, bytes.len() as i64), whole);
    }

    fn labels_of(n: usize) -> LabelMap {
        LabelMap {
            xyz: (0..n).map(|i| [i as f32, -(i as f32), 0.5]).collect(),
            label: (0..n).map(|i| (i % 100) as f32 / 100.0).collect(),
            max_d: (0..n).map(|i| (i % 13) as f32 * 0.1).collect(),
            argmax: (0..n).map(|i| (i % 3) as i32 - 1).collect(),
            n_sessions: (0..n).map(|i| (i % 2) as u16 + 1).collect(),
        }
    }

    #[test]
    fn labels_are_files_of_a_fixed_size_written_at_once_or_in_parts_and_read_in_steps() {
        use crate::LABELS_FILE_ROWS;
        let (site, session) = ids();
        let all = [session.clone()];
        let map = labels_of(LABELS_FILE_ROWS + 1234);
        let meta = std::collections::HashMap::new();
        let files_of = |lake: &Lake| -> Vec<(String, i64)> {
            let mut f: Vec<(String, i64)> = lake
                .block_on(async {
                    let t = lake.load(&LABELS, None).await?;
                    files::list_files(LABELS.name, &t, &[]).await
                })
                .expect("files")
                .into_iter()
                .map(|f| {
                    (
                        checksum::recorded(&f.path).unwrap_or_default().to_owned(),
                        f.size,
                    )
                })
                .collect();
            f.sort();
            f
        };
        // At once.
        let a = tempfile::tempdir().expect("tempdir");
        let lake_a = Lake::open(a.path().to_str().expect("utf-8")).expect("lake");
        lake_a
            .write_labels(&site, &all, std::slice::from_ref(&map), &meta)
            .expect("write");
        let files_a = files_of(&lake_a);
        assert_eq!(files_a.len(), 2, "{files_a:?}");
        // In two parts, the first of a file's size: the same files (their names end in their
        // SHA-256).
        let b = tempfile::tempdir().expect("tempdir");
        let lake_b = Lake::open(b.path().to_str().expect("utf-8")).expect("lake");
        let mut w = lake_b.labels_writer(&site, &all).expect("writer");
        let mut first = map.clone();
        let second = first.split_off(LABELS_FILE_ROWS);
        w.write(0, &first).expect("part");
        w.write(0, &second).expect("part");
        w.commit(&meta).expect("commit");
        assert_eq!(files_of(&lake_b), files_a);

        // Read whole, and in steps across the files' and row groups' edges.
        let mut steps = lake_b.labels_chunks(&site, &session, &all).expect("chunks");
        assert_eq!(steps.rows(), map.len() as u64);
        let mut got = LabelMap::default();
        let mut at = 0;
        for n in [1, ROW_GROUP_ROWS, 3 * ROW_GROUP_ROWS + 7, LABELS_FILE_ROWS] {
            let n = n.min(map.len() - at);
            let part = steps.take(n).expect("take");
            assert_eq!(part.len(), n);
            got.append(part);
            at += n;
        }
        let rest = map.len() - at;
        got.append(steps.take(rest).expect("the rest"));
        assert_eq!(
            got,
            lake_b
                .read_labels(&site, &session, &all, None)
                .expect("read")
        );
        let err = steps.take(1).expect_err("none left");
        assert!(
            err.to_string().contains("1 labels asked for, 0 left"),
            "{err}"
        );

        // A damaged file is rebuilt by restore_labels from the labels computed again.
        let (name, _) = &files_a[1];
        let damaged = lake_b
            .block_on(async {
                let t = lake_b.load(&LABELS, None).await?;
                files::list_files(LABELS.name, &t, &[]).await
            })
            .expect("files")
            .into_iter()
            .find(|f| checksum::recorded(&f.path) == Some(name.as_str()))
            .expect("the file")
            .path;
        let path = b.path().join("labels").join(&damaged);
        let good = std::fs::read(&path).expect("file");
        let mut bytes = good.clone();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x55;
        std::fs::write(&path, bytes).expect("damage");
        assert!(lake_b.read_labels(&site, &session, &all, None).is_err());
        let restored = lake_b
            .restore_labels(
                &site,
                &all,
                std::slice::from_ref(&map),
                std::slice::from_ref(&damaged),
            )
            .expect("restore");
        assert_eq!(restored, vec![damaged]);
        assert_eq!(std::fs::read(&path).expect("file"), good);
    }
}
