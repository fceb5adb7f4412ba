//! Listing a table's data files and reading them back as Arrow batches.

use std::collections::BTreeMap;

use arrow::array::RecordBatch;
use bytes::Bytes;
use deltalake::{DeltaTable, PartitionFilter};
use futures::TryStreamExt;
use object_store::ObjectStoreExt;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use rayon::prelude::*;

use crate::error::{LakeError, Result};

/// One active data file of a table version.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct DataFile {
    /// Path relative to the table root (`site=a/session=b/part-...parquet`).
    pub path: String,
    /// Size in bytes, as the log records it.
    pub size: i64,
    /// Rows, as the log's statistics record them.
    pub num_records: Option<usize>,
    /// The log's modification time (ms since the epoch); strictly increasing in write order
    /// among the files lts writes in one go (see [`in_write_order`]).
    pub modification_time: i64,
    /// Partition values parsed from the path.
    pub partition: BTreeMap<String, String>,
    /// The file as a Delta `remove` action, should a commit drop it.
    pub remove: deltalake::kernel::Remove,
}

/// Makes the logged modification times of `adds` strictly increasing in the order they were
/// written (a millisecond later where two flushes share one). File names are random
/// (`part-00000-<uuid>`), so these times are what gives a partition's files back in write order
/// ([`crate::Lake`]'s readers sort by them).
pub(crate) fn in_write_order(adds: &mut [deltalake::kernel::Add]) {
    for i in 1..adds.len() {
        let prev = adds[i - 1].modification_time;
        adds[i].modification_time = adds[i].modification_time.max(prev + 1);
    }
}

/// The order in which lts wrote a partition's files: by logged modification time
/// ([`in_write_order`]), by path between equal times (files written before those times were
/// kept strictly increasing are in a fixed order too).
pub(crate) fn write_order(a: &DataFile, b: &DataFile) -> std::cmp::Ordering {
    (a.modification_time, &a.path).cmp(&(b.modification_time, &b.path))
}

/// The data files of `table` whose partition values match `filters`, in [`write_order`].
pub(crate) async fn list_in_write_order(
    name: &str,
    table: &DeltaTable,
    filters: &[(&str, &str)],
) -> Result<Vec<DataFile>> {
    let mut list = list_files(name, table, filters).await?;
    list.sort_by(write_order);
    Ok(list)
}

/// Parses `a=1/b=2/file` into `{a: 1, b: 2}`.
pub(crate) fn partition_of(path: &str) -> BTreeMap<String, String> {
    path.split('/')
        .filter_map(|seg| seg.split_once('='))
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect()
}

/// Active files of the loaded version of `table`, restricted to `filters` (key = value).
pub(crate) async fn list_files(
    name: &str,
    table: &DeltaTable,
    filters: &[(&str, &str)],
) -> Result<Vec<DataFile>> {
    if table.version().is_none() {
        return Ok(Vec::new());
    }
    let filters = filters
        .iter()
        .map(|(k, v)| PartitionFilter::try_from((*k, "=", *v)))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| LakeError::delta(name, e))?;
    let views: Vec<_> = table
        .get_active_add_actions_by_partitions(&filters)
        .try_collect()
        .await
        .map_err(|e| LakeError::delta(name, e))?;
    Ok(views
        .into_iter()
        .map(|v| {
            let path = v.path().to_string();
            DataFile {
                partition: partition_of(&path),
                size: v.size(),
                num_records: v.num_records(),
                modification_time: v.modification_time(),
                remove: v.remove_action(true),
                path,
            }
        })
        .collect())
}

/// Fetches the bytes of `files` from the table's object store.
pub(crate) async fn fetch(
    name: &str,
    table: &DeltaTable,
    files: &[DataFile],
) -> Result<Vec<(DataFile, Bytes)>> {
    let store = table.object_store();
    let mut out = Vec::with_capacity(files.len());
    for f in files {
        let path = deltalake::Path::parse(&f.path).map_err(|e| LakeError::DataFile {
            table: name.to_owned(),
            file: f.path.clone(),
            message: e.to_string(),
        })?;
        let bytes = async { store.get(&path).await?.bytes().await }
            .await
            .map_err(|e| LakeError::DataFile {
                table: name.to_owned(),
                file: f.path.clone(),
                message: e.to_string(),
            })?;
        out.push((f.clone(), bytes));
    }
    Ok(out)
}

/// Decodes Parquet files (in parallel), returning their batches file by file; refuses any file
/// whose SHA-256 differs from the one its name records ([`LakeError::Damaged`]).
pub(crate) fn decode(
    name: &str,
    files: Vec<(DataFile, Bytes)>,
) -> Result<Vec<(DataFile, Vec<RecordBatch>)>> {
    files
        .into_par_iter()
        .map(|(f, bytes)| {
            let err = |message: String| LakeError::DataFile {
                table: name.to_owned(),
                file: f.path.clone(),
                message,
            };
            crate::checksum::check(name, &f.path, &bytes)?;
            let reader = ParquetRecordBatchReaderBuilder::try_new(bytes)
                .map_err(|e| err(e.to_string()))?
                .with_batch_size(64 * 1024)
                .build()
                .map_err(|e| err(e.to_string()))?;
            let batches = reader
                .collect::<std::result::Result<Vec<_>, _>>()
                .map_err(|e| err(e.to_string()))?;
            Ok((f, batches))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn partitions_from_hive_paths() {
        let p = partition_of("site=a/session=s-1/part-0001.parquet");
        assert_eq!(p.get("site").map(String::as_str), Some("a"));
        assert_eq!(p.get("session").map(String::as_str), Some("s-1"));
        assert_eq!(p.len(), 2);
    }
}

/// The data files of one table version, for engines that read the Parquet files themselves
/// (a plain Parquet listing: Ballista's executors know nothing of the Delta log).
#[derive(Debug, Clone)]
pub struct TableFiles {
    /// The table's version (`None`: the table has no commit yet).
    pub version: Option<i64>,
    /// The table's Arrow schema, partition columns included, in the table's column order.
    pub schema: arrow::datatypes::SchemaRef,
    /// The partition columns, which the files do not hold (their values are in the log).
    pub partition_columns: Vec<String>,
    /// Every active file: its absolute URL and its partition values.
    pub files: Vec<(url::Url, BTreeMap<String, String>)>,
}
