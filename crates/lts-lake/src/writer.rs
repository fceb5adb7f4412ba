//! Writing a table's data files: each file is encoded in memory, hashed, named after its hash and
//! put in one request, and its Delta `add` action carries the hash.
//!
//! The SHA-256 of every data file lts writes is computed from the bytes being written (no second
//! read) and recorded twice in the table's log: in the file name
//! (`part-<uuid>.sha256-<hex>.zstd.parquet`, which every reader of the log sees and no checkpoint
//! or log cleanup drops) and in the add action's `tags` (`lts.sha256`, for other Delta tools).
//! [`crate::checksum`] reads it back from the name. The Parquet writer of the pinned stack writes
//! no page CRCs (`parquet` 58 leaves them out), so the file hash is the only check.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use arrow::array::{Array, RecordBatch, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Schema, SchemaRef};
use bytes::Bytes;
use deltalake::DeltaTable;
use deltalake::kernel::Add;
use deltalake::logstore::{ObjectStoreRef, ObjectStoreRetryExt};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::ParquetMetaData;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::statistics::Statistics;
use rayon::prelude::*;
use serde_json::{Map, Value};

use crate::checksum;
use crate::error::{LakeError, Result};
use crate::schema::TableSpec;

/// Rows per Parquet row group: small enough that row-group statistics prune area queries.
pub const ROW_GROUP_ROWS: usize = 64 * 1024;

/// The Parquet encodings lts has written data files with. New files use the newest; a damaged
/// file is restored by whichever one rebuilds its recorded bytes, so that files written before a
/// change of encoding stay repairable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Encoding {
    /// [`Encoding::PlainFloats`] compressed with zstd at level 1: ingest 1.03-1.13x faster than
    /// at level 3 (medians of alternating runs), for points tables 0.2-0.4 % larger.
    PlainFloatsZstd1,
    /// Float columns plain (no dictionary: their values are nearly all distinct, and within a
    /// row group the dictionary never fills up and falls back, so it cost time and space);
    /// zstd at level 3.
    PlainFloats,
    /// Parquet's defaults for every column (dictionary pages included), zstd at level 3: files
    /// written before `PlainFloats`.
    Defaults,
}

impl Encoding {
    /// What new files are written with.
    pub(crate) const CURRENT: Encoding = Encoding::PlainFloatsZstd1;
    /// Every encoding, newest first.
    pub(crate) const ALL: [Encoding; 3] = [
        Encoding::PlainFloatsZstd1,
        Encoding::PlainFloats,
        Encoding::Defaults,
    ];

    /// The zstd level of its files.
    fn zstd_level(self) -> i32 {
        match self {
            Encoding::PlainFloatsZstd1 => 1,
            Encoding::PlainFloats | Encoding::Defaults => 3,
        }
    }

    /// Whether its float columns are written without dictionaries.
    fn plain_floats(self) -> bool {
        self != Encoding::Defaults
    }
}

/// The Parquet settings of every data file of `schema` in `encoding`: zstd at the encoding's
/// level, row groups of [`ROW_GROUP_ROWS`], chunk statistics, `created_by` naming lts (no time or
/// host: a rebuilt file is the same bytes).
pub(crate) fn writer_properties(schema: &Schema, encoding: Encoding) -> WriterProperties {
    let level = ZstdLevel::try_new(encoding.zstd_level()).unwrap_or_default();
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(level))
        .set_max_row_group_row_count(Some(ROW_GROUP_ROWS))
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_created_by(format!("lts {}", env!("CARGO_PKG_VERSION")));
    if encoding.plain_floats() {
        for f in schema.fields() {
            if matches!(f.data_type(), DataType::Float32 | DataType::Float64) {
                b = b.set_column_dictionary_enabled(
                    parquet::schema::types::ColumnPath::from(f.name().as_str()),
                    false,
                );
            }
        }
    }
    b.build()
}

/// A string column of `n` rows all `v` (a partition column of one session's batch), built in one
/// go rather than a row at a time.
pub(crate) fn repeated(v: &str, n: usize) -> arrow::array::ArrayRef {
    let offsets = arrow::buffer::OffsetBuffer::<i32>::from_lengths(std::iter::repeat_n(v.len(), n));
    let values = arrow::buffer::Buffer::from_vec(v.repeat(n).into_bytes());
    Arc::new(StringArray::new(offsets, values, None))
}

/// Whether every row of `c` is `v`: each row as long as `v`, and the values `v` over and over.
fn all_rows_are(c: &StringArray, v: &str) -> bool {
    let offsets = c.value_offsets();
    let (Some(&first), Some(&last)) = (offsets.first(), offsets.last()) else {
        return true;
    };
    let len = v.len();
    if offsets.windows(2).any(|w| (w[1] - w[0]) as usize != len) {
        return false;
    }
    len == 0
        || c.value_data()[first as usize..last as usize]
            .chunks_exact(len)
            .all(|row| row == v.as_bytes())
}

/// A data file encoded and not yet put: its bytes, their SHA-256 and its footer.
pub(crate) type EncodedFile = (Vec<u8>, String, ParquetMetaData);

/// Writes batches of one table as data files that no commit references yet.
pub(crate) struct DataWriter {
    spec: TableSpec,
    store: ObjectStoreRef,
    /// The file schema: the table's columns less its partition columns.
    file_schema: SchemaRef,
    /// Positions of the partition columns in the table schema, in `partition_by` order.
    partition_idx: Vec<usize>,
    /// Positions of the file columns in the table schema.
    file_idx: Vec<usize>,
}

impl DataWriter {
    /// A writer for the data files of `table`, whose description is `spec`.
    pub(crate) fn for_table(spec: &TableSpec, table: &DeltaTable) -> Self {
        let full = spec.arrow_schema();
        let is_partition = |name: &str| spec.partition_by.contains(&name);
        let partition_idx = spec
            .partition_by
            .iter()
            .filter_map(|p| full.index_of(p).ok())
            .collect();
        let file_idx: Vec<usize> = (0..full.fields().len())
            .filter(|&i| !is_partition(full.field(i).name()))
            .collect();
        let file_schema = Arc::new(Schema::new(
            file_idx
                .iter()
                .map(|&i| full.field(i).clone())
                .collect::<Vec<_>>(),
        ));
        Self {
            spec: *spec,
            store: table.object_store(),
            file_schema,
            partition_idx,
            file_idx,
        }
    }

    /// Writes `batch` (the table's columns, partition columns included) as one data file per
    /// partition it holds, rows in order, and returns their add actions.
    pub(crate) async fn write(&self, batch: &RecordBatch) -> Result<Vec<Add>> {
        self.write_all(std::slice::from_ref(batch)).await
    }

    /// [`DataWriter::write`] for several batches: their files encoded in parallel, then put in
    /// order, so that the files and their order are those of writing the batches one by one.
    pub(crate) async fn write_all(&self, batches: &[RecordBatch]) -> Result<Vec<Add>> {
        let parts: Vec<(Vec<String>, RecordBatch)> = batches
            .par_iter()
            .map(|batch| self.split(batch))
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .flatten()
            .collect();
        let encoded = parts
            .par_iter()
            .map(|(_, part)| self.encode(part, Encoding::CURRENT))
            .collect::<Result<Vec<_>>>()?;
        let mut adds = Vec::with_capacity(parts.len());
        for ((values, _), file) in parts.iter().zip(encoded) {
            adds.push(self.put_file(values, file).await?);
        }
        Ok(adds)
    }

    /// The schema of the data files: the table's columns less its partition columns.
    pub(crate) fn file_schema(&self) -> &SchemaRef {
        &self.file_schema
    }

    /// Encodes batches of the file columns only ([`DataWriter::file_schema`]) as data files, in
    /// parallel, for [`DataWriter::put_files`]: the files [`DataWriter::write_all`] writes,
    /// without building the partition columns to split the rows by and then drop them.
    pub(crate) fn encode_files(&self, file_batches: &[RecordBatch]) -> Result<Vec<EncodedFile>> {
        file_batches
            .par_iter()
            .map(|b| {
                let capacity = b.get_array_memory_size();
                self.encode_file_batches(
                    std::iter::once(Ok(b.clone())),
                    Encoding::CURRENT,
                    capacity,
                )
            })
            .collect()
    }

    /// Puts `files` ([`DataWriter::encode_files`]) in the partition `values`, in order, and
    /// returns their add actions.
    pub(crate) async fn put_files(
        &self,
        values: &[String],
        files: Vec<EncodedFile>,
    ) -> Result<Vec<Add>> {
        let mut adds = Vec::with_capacity(files.len());
        for file in files {
            adds.push(self.put_file(values, file).await?);
        }
        Ok(adds)
    }

    /// `batch` split by partition: each partition's values and rows (the batch itself when it
    /// holds one partition).
    pub(crate) fn split(&self, batch: &RecordBatch) -> Result<Vec<(Vec<String>, RecordBatch)>> {
        self.partitions(batch)?
            .into_iter()
            .map(|(values, rows)| {
                let part = match rows {
                    None => batch.clone(),
                    Some(idx) => self.take(batch, idx)?,
                };
                Ok((values, part))
            })
            .collect()
    }

    /// The partitions of `batch`: their values and, where the batch holds more than one, the
    /// rows of each (in order of first appearance).
    #[allow(clippy::type_complexity)] // a list of (partition values, row indices)
    fn partitions(&self, batch: &RecordBatch) -> Result<Vec<(Vec<String>, Option<Vec<u32>>)>> {
        let cols: Vec<&StringArray> = self
            .partition_idx
            .iter()
            .map(|&i| {
                batch
                    .columns()
                    .get(i)
                    .and_then(|c| c.as_any().downcast_ref::<StringArray>())
                    .filter(|c| c.null_count() == 0)
                    .ok_or_else(|| {
                        LakeError::corrupt(
                            self.spec.name,
                            format!(
                                "partition column {} missing, not a string or with nulls",
                                self.spec.partition_by.get(i).copied().unwrap_or("?")
                            ),
                        )
                    })
            })
            .collect::<Result<_>>()?;
        let key = |r: usize| -> Vec<&str> { cols.iter().map(|c| c.value(r)).collect() };
        let n = batch.num_rows();
        if n == 0 {
            return Ok(Vec::new());
        }
        let first = key(0);
        if cols.iter().zip(&first).all(|(c, v)| all_rows_are(c, v)) {
            return Ok(vec![(first.iter().map(|s| s.to_string()).collect(), None)]);
        }
        let mut order: Vec<Vec<&str>> = Vec::new();
        let mut rows: HashMap<Vec<&str>, Vec<u32>> = HashMap::new();
        for r in 0..n {
            let k = key(r);
            rows.entry(k.clone())
                .or_insert_with(|| {
                    order.push(k);
                    Vec::new()
                })
                .push(r as u32);
        }
        Ok(order
            .into_iter()
            .map(|k| {
                let idx = rows.remove(&k).unwrap_or_default();
                (k.iter().map(|s| s.to_string()).collect(), Some(idx))
            })
            .collect())
    }

    /// Encodes one partition's rows as the bytes of one Parquet file in `encoding`, with their
    /// SHA-256 and footer.
    pub(crate) fn encode(&self, batch: &RecordBatch, encoding: Encoding) -> Result<EncodedFile> {
        self.encode_parts(std::iter::once(Ok(batch.clone())), encoding)
    }

    /// [`DataWriter::encode`] of the rows of `parts` (batches of the table's columns, of one
    /// partition), one after the other: only one part's columns are built at a time. With
    /// parts of a multiple of [`ROW_GROUP_ROWS`] rows (the last one excepted), the file is the
    /// same byte for byte as one batch of all the rows gives.
    pub(crate) fn encode_parts(
        &self,
        parts: impl Iterator<Item = Result<RecordBatch>>,
        encoding: Encoding,
    ) -> Result<EncodedFile> {
        let file_batches = parts.map(|batch| {
            let batch = batch?;
            let cols = self
                .file_idx
                .iter()
                .map(|&i| batch.column(i).clone())
                .collect::<Vec<_>>();
            RecordBatch::try_new(self.file_schema.clone(), cols)
                .map_err(|e| LakeError::arrow(self.spec.name, e))
        });
        self.encode_file_batches(file_batches, encoding, 0)
    }

    /// [`DataWriter::encode_parts`] of batches of the file columns, into a buffer of `capacity`
    /// bytes to start with.
    fn encode_file_batches(
        &self,
        file_batches: impl Iterator<Item = Result<RecordBatch>>,
        encoding: Encoding,
        capacity: usize,
    ) -> Result<EncodedFile> {
        let name = self.spec.name;
        let mut buf = Vec::with_capacity(capacity);
        let parquet_err = |e: parquet::errors::ParquetError| LakeError::Corrupt {
            table: name.to_owned(),
            message: format!("encoding a data file: {e}"),
        };
        let mut w = ArrowWriter::try_new(
            &mut buf,
            self.file_schema.clone(),
            Some(writer_properties(&self.file_schema, encoding)),
        )
        .map_err(parquet_err)?;
        for file_batch in file_batches {
            w.write(&file_batch?).map_err(parquet_err)?;
        }
        let meta = w.close().map_err(parquet_err)?;
        let sha = crate::hash::sha256(&buf);
        Ok((buf, sha, meta))
    }

    /// Writes one data file of the partition `values` from `parts` ([`DataWriter::encode_parts`])
    /// and returns its add action.
    pub(crate) async fn write_parts(
        &self,
        values: &[String],
        parts: impl Iterator<Item = Result<RecordBatch>>,
    ) -> Result<Add> {
        let file = self.encode_parts(parts, Encoding::CURRENT)?;
        self.put_file(values, file).await
    }

    /// Puts `bytes` at `path` (relative to the table root).
    async fn put(&self, path: &str, bytes: Vec<u8>) -> Result<()> {
        let name = self.spec.name;
        let location = deltalake::Path::parse(path).map_err(|e| LakeError::DataFile {
            table: name.to_owned(),
            file: path.to_owned(),
            message: e.to_string(),
        })?;
        self.store
            .put_with_retries(&location, Bytes::from(bytes).into(), 15)
            .await
            .map_err(|e| LakeError::DataFile {
                table: name.to_owned(),
                file: path.to_owned(),
                message: format!("writing: {e}"),
            })?;
        Ok(())
    }

    /// Encodes `batch` as [`DataWriter::write`] would (or as lts wrote files before, see
    /// [`Encoding`]) and, for each file whose bytes hash as one of `targets` records, puts them
    /// back at that target's path: the file is then what was written, and no commit is needed.
    /// Returns the paths restored.
    pub(crate) async fn restore(
        &self,
        batch: &RecordBatch,
        targets: &[String],
    ) -> Result<Vec<String>> {
        let mut restored = Vec::new();
        for (_, part) in self.split(batch)? {
            for encoding in Encoding::ALL {
                let (bytes, sha, _) = self.encode(&part, encoding)?;
                if let Some(t) = targets
                    .iter()
                    .find(|t| checksum::recorded(t) == Some(sha.as_str()))
                {
                    self.put(t, bytes).await?;
                    restored.push(t.clone());
                    break;
                }
            }
        }
        Ok(restored)
    }

    fn take(&self, batch: &RecordBatch, idx: Vec<u32>) -> Result<RecordBatch> {
        let idx = UInt32Array::from(idx);
        let cols = batch
            .columns()
            .iter()
            .map(|c| arrow::compute::take(c.as_ref(), &idx, None))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| LakeError::arrow(self.spec.name, e))?;
        RecordBatch::try_new(batch.schema(), cols).map_err(|e| LakeError::arrow(self.spec.name, e))
    }

    /// Puts one partition's file as [`DataWriter::encode`] made it and returns its add action.
    async fn put_file(&self, values: &[String], (buf, sha, meta): EncodedFile) -> Result<Add> {
        let dir: Vec<String> = self
            .spec
            .partition_by
            .iter()
            .zip(values)
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        let file = checksum::file_name(&uuid::Uuid::new_v4().to_string(), &sha);
        let path = if dir.is_empty() {
            file
        } else {
            format!("{}/{file}", dir.join("/"))
        };
        let size = buf.len() as i64;
        self.put(&path, buf).await?;
        let modification_time = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_millis() as i64)
            .unwrap_or(0);
        Ok(Add {
            partition_values: self
                .spec
                .partition_by
                .iter()
                .zip(values)
                .map(|(k, v)| (k.to_string(), Some(v.clone())))
                .collect(),
            path,
            size,
            modification_time,
            data_change: true,
            stats: Some(stats_json(&meta, &self.file_schema)),
            tags: Some(HashMap::from([(
                checksum::TAG.to_owned(),
                Some(sha.clone()),
            )])),
            deletion_vector: None,
            base_row_id: None,
            default_row_commit_version: None,
            clustering_provider: None,
        })
    }
}

/// The Delta statistics of a file (`numRecords`, and per column `nullCount`, `minValues`,
/// `maxValues`), from its Parquet footer. Bounds are given for numeric columns and strings of
/// at most 32 bytes; other columns have none, which readers take as "no pruning".
fn stats_json(meta: &ParquetMetaData, schema: &Schema) -> String {
    let mut nulls = Map::new();
    let mut mins = Map::new();
    let mut maxs = Map::new();
    for (i, field) in schema.fields().iter().enumerate() {
        let mut null_count = Some(0u64);
        let mut lo: Option<Value> = None;
        let mut hi: Option<Value> = None;
        let mut bounded = true;
        for rg in meta.row_groups() {
            let Some(stats) = rg.columns().get(i).and_then(|c| c.statistics()) else {
                null_count = None;
                bounded = false;
                continue;
            };
            null_count = null_count.zip(stats.null_count_opt()).map(|(a, b)| a + b);
            match bounds(stats, field.data_type()) {
                Some((a, b)) => {
                    lo = Some(match lo {
                        Some(x) if cmp(&x, &a).is_le() => x,
                        _ => a,
                    });
                    hi = Some(match hi {
                        Some(x) if cmp(&x, &b).is_ge() => x,
                        _ => b,
                    });
                }
                None => bounded = false,
            }
        }
        let name = field.name().clone();
        if let Some(n) = null_count {
            nulls.insert(name.clone(), Value::from(n));
        }
        if bounded && let (Some(a), Some(b)) = (lo, hi) {
            mins.insert(name.clone(), a);
            maxs.insert(name, b);
        }
    }
    let mut stats = Map::new();
    stats.insert(
        "numRecords".into(),
        Value::from(meta.file_metadata().num_rows()),
    );
    stats.insert("minValues".into(), Value::Object(mins));
    stats.insert("maxValues".into(), Value::Object(maxs));
    stats.insert("nullCount".into(), Value::Object(nulls));
    Value::Object(stats).to_string()
}

/// A row group's bounds of one column as JSON values, where the column type has them.
fn bounds(stats: &Statistics, ty: &DataType) -> Option<(Value, Value)> {
    let float =
        |a: f64, b: f64| (a.is_finite() && b.is_finite()).then(|| (Value::from(a), Value::from(b)));
    match (stats, ty) {
        (Statistics::Int32(s), DataType::Int32) => {
            Some((Value::from(*s.min_opt()?), Value::from(*s.max_opt()?)))
        }
        (Statistics::Int64(s), DataType::Int64) => {
            Some((Value::from(*s.min_opt()?), Value::from(*s.max_opt()?)))
        }
        (Statistics::Float(s), DataType::Float32) => {
            float(f64::from(*s.min_opt()?), f64::from(*s.max_opt()?))
        }
        (Statistics::Double(s), DataType::Float64) => float(*s.min_opt()?, *s.max_opt()?),
        (Statistics::ByteArray(s), DataType::Utf8) => {
            let (a, b) = (s.min_opt()?.as_utf8().ok()?, s.max_opt()?.as_utf8().ok()?);
            (a.len() <= 32 && b.len() <= 32).then(|| (Value::from(a), Value::from(b)))
        }
        _ => None,
    }
}

/// Orders two bound values of one column (both numbers or both strings).
fn cmp(a: &Value, b: &Value) -> std::cmp::Ordering {
    match (a, b) {
        (Value::String(x), Value::String(y)) => x.cmp(y),
        _ => {
            let (x, y) = (a.as_f64().unwrap_or(0.0), b.as_f64().unwrap_or(0.0));
            match (a.as_i64(), b.as_i64()) {
                (Some(i), Some(j)) => i.cmp(&j),
                _ => x.total_cmp(&y),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, Int32Array};
    use arrow::datatypes::Field;

    #[test]
    fn a_repeated_column_is_the_column_built_row_by_row() {
        for (v, n) in [("site-1", 5), ("", 3), ("x", 0)] {
            let built = StringArray::from_iter_values(std::iter::repeat_n(v, n));
            let fast = repeated(v, n);
            let fast = fast.as_any().downcast_ref::<StringArray>().unwrap();
            assert_eq!(fast, &built);
            assert!(all_rows_are(fast, v));
        }
    }

    #[test]
    fn rows_that_differ_are_found() {
        // Same total bytes, other lengths; same lengths, other bytes; a slice of a longer column.
        let c = StringArray::from(vec!["ab", "ab", "a", "abb"]);
        assert!(!all_rows_are(&c, "ab"));
        let c = StringArray::from(vec!["ab", "ab", "ac"]);
        assert!(!all_rows_are(&c, "ab"));
        let c = StringArray::from(vec!["zz", "ab", "ab", "zz"]);
        assert!(all_rows_are(&c.slice(1, 2), "ab"));
        assert!(!all_rows_are(&c.slice(1, 3), "ab"));
        let c = StringArray::from(vec!["", ""]);
        assert!(all_rows_are(&c, ""));
        assert!(!all_rows_are(&c, "a"));
    }

    #[test]
    fn stats_cover_every_row_group() {
        let schema = Arc::new(Schema::new(vec![
            Field::new("x", DataType::Float32, false),
            Field::new("n", DataType::Int32, true),
            Field::new("s", DataType::Utf8, false),
        ]));
        let rows = ROW_GROUP_ROWS + 10;
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Float32Array::from_iter_values(
                    (0..rows).map(|i| i as f32 - 5.5),
                )),
                Arc::new(Int32Array::from_iter(
                    (0..rows).map(|i| (i % 3 != 0).then_some(-(i as i32))),
                )),
                Arc::new(StringArray::from_iter_values(
                    (0..rows).map(|i| if i == rows - 1 { "zz" } else { "b" }),
                )),
            ],
        )
        .unwrap();
        let mut buf = Vec::new();
        let props = writer_properties(&schema, Encoding::CURRENT);
        let mut w = ArrowWriter::try_new(&mut buf, schema.clone(), Some(props)).unwrap();
        w.write(&batch).unwrap();
        let meta = w.close().unwrap();
        assert_eq!(meta.num_row_groups(), 2);
        let v: Value = serde_json::from_str(&stats_json(&meta, &schema)).unwrap();
        assert_eq!(v["numRecords"], rows as i64);
        assert_eq!(v["minValues"]["x"], -5.5);
        assert_eq!(v["maxValues"]["x"], rows as f64 - 1.0 - 5.5);
        assert_eq!(
            v["minValues"]["n"],
            -(rows as i64 - 1) + (rows - 1).is_multiple_of(3) as i64
        );
        assert_eq!(v["maxValues"]["n"], -1);
        assert_eq!(v["nullCount"]["n"], rows.div_ceil(3) as i64);
        assert_eq!(v["nullCount"]["x"], 0);
        assert_eq!(v["minValues"]["s"], "b");
        assert_eq!(v["maxValues"]["s"], "zz");
    }
}
