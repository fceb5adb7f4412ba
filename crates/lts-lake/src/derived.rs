//! Derived tables: prepared points and labels, rebuilt from the raw points by the stages.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BooleanArray, Float32Array, Int32Array, RecordBatch, StringArray,
};
use deltalake::kernel::{Action, Add};
use deltalake::protocol::SaveMode;
use lts_core::{LabelMap, PreparedMap, SessionId, SiteId};
use serde_json::Value;

use crate::error::{LakeError, Result};
use crate::files::{self, DataFile};
use crate::lake::Lake;
use crate::schema::{LABELS, PREPARED, TableSpec};

fn f32s(it: impl Iterator<Item = f32>) -> ArrayRef {
    Arc::new(Float32Array::from_iter_values(it))
}

pub(crate) fn prepared_batch(
    site: &SiteId,
    session: &SessionId,
    m: &PreparedMap,
) -> Result<RecordBatch> {
    prepared_rows_batch(site, session, m, 0..m.len())
}

/// Rows of a prepared file written a part at a time: a multiple of the row group's rows, so
/// that the file is the one a single batch gives ([`crate::writer::DataWriter::encode_parts`]).
pub(crate) const PREPARED_PART_ROWS: usize = 16 * crate::writer::ROW_GROUP_ROWS;

/// The prepared table's batch of the rows `rows` of `m`.
pub(crate) fn prepared_rows_batch(
    site: &SiteId,
    session: &SessionId,
    m: &PreparedMap,
    rows: std::ops::Range<usize>,
) -> Result<RecordBatch> {
    let n = m.len();
    if m.ground.len() != n || m.outlier.len() != n || m.normal.len() != n {
        return Err(LakeError::corrupt(
            PREPARED.name,
            "prepared columns differ in length",
        ));
    }
    let (xyz, normal) = (&m.xyz[rows.clone()], &m.normal[rows.clone()]);
    let len = rows.len();
    RecordBatch::try_new(
        PREPARED.arrow_schema(),
        vec![
            crate::writer::repeated(site.as_str(), len),
            crate::writer::repeated(session.as_str(), len),
            f32s(xyz.iter().map(|p| p[0])),
            f32s(xyz.iter().map(|p| p[1])),
            f32s(xyz.iter().map(|p| p[2])),
            Arc::new(BooleanArray::from(m.ground[rows.clone()].to_vec())),
            Arc::new(BooleanArray::from(m.outlier[rows].to_vec())),
            f32s(normal.iter().map(|p| p[0])),
            f32s(normal.iter().map(|p| p[1])),
            f32s(normal.iter().map(|p| p[2])),
        ],
    )
    .map_err(|e| LakeError::arrow(PREPARED.name, e))
}

pub(crate) fn labels_batch(
    site: &SiteId,
    session: &SessionId,
    m: &LabelMap,
    ids: &[SessionId],
) -> Result<RecordBatch> {
    let n = m.len();
    let max_session: StringArray = m
        .argmax
        .iter()
        .map(|&j| {
            usize::try_from(j)
                .ok()
                .and_then(|j| ids.get(j))
                .map(|s| s.as_str())
        })
        .collect();
    RecordBatch::try_new(
        LABELS.arrow_schema(),
        vec![
            crate::writer::repeated(site.as_str(), n),
            crate::writer::repeated(session.as_str(), n),
            f32s(m.xyz.iter().map(|p| p[0])),
            f32s(m.xyz.iter().map(|p| p[1])),
            f32s(m.xyz.iter().map(|p| p[2])),
            f32s(m.label.iter().copied()),
            f32s(m.max_d.iter().copied()),
            Arc::new(max_session),
            Arc::new(Int32Array::from_iter_values(
                m.n_sessions.iter().map(|v| *v as i32),
            )),
        ],
    )
    .map_err(|e| LakeError::arrow(LABELS.name, e))
}

/// Rows of one data file of the labels table: a session's labels are cut into files of this many
/// points (the last one shorter), so that a session can be written, and read back, in parts.
pub const LABELS_FILE_ROWS: usize = 1 << 20;

/// A session's labels as the batches of its data files, [`LABELS_FILE_ROWS`] rows each (one
/// empty batch for a session of no points).
pub(crate) fn labels_files(
    site: &SiteId,
    session: &SessionId,
    m: &LabelMap,
    ids: &[SessionId],
) -> Result<Vec<RecordBatch>> {
    let whole = labels_batch(site, session, m, ids)?;
    let n = whole.num_rows();
    if n <= LABELS_FILE_ROWS {
        return Ok(vec![whole]);
    }
    Ok((0..n)
        .step_by(LABELS_FILE_ROWS)
        .map(|at| whole.slice(at, LABELS_FILE_ROWS.min(n - at)))
        .collect())
}

/// Appends the rows of a batch of the labels table (from `file`) to `m`; `ids[j]` names session
/// index `j` of its `argmax` (-1 for a session not among them).
pub(crate) fn label_rows(
    file: &DataFile,
    b: &RecordBatch,
    ids: &[SessionId],
    m: &mut LabelMap,
) -> Result<()> {
    let f = |n: &str| column::<Float32Array>(&LABELS, file, b, n);
    let (x, y, z, l, d) = (f("x")?, f("y")?, f("z")?, f("label")?, f("max_d")?);
    let who = column::<StringArray>(&LABELS, file, b, "max_session")?;
    let ns = column::<Int32Array>(&LABELS, file, b, "n_sessions")?;
    for r in 0..b.num_rows() {
        m.xyz.push([x.value(r), y.value(r), z.value(r)]);
        m.label.push(l.value(r));
        m.max_d.push(d.value(r));
        m.argmax.push(if who.is_null(r) {
            -1
        } else {
            ids.iter()
                .position(|s| s.as_str() == who.value(r))
                .map(|p| p as i32)
                .unwrap_or(-1)
        });
        m.n_sessions
            .push(ns.value(r).clamp(0, u16::MAX as i32) as u16);
    }
    Ok(())
}

/// Appends the rows of a batch of the prepared table (from `file`) to `m`.
pub(crate) fn prepared_rows(file: &str, b: &RecordBatch, m: &mut PreparedMap) -> Result<()> {
    let missing = |name: &str| LakeError::DataFile {
        table: PREPARED.name.into(),
        file: file.to_owned(),
        message: format!("column {name} missing or of the wrong type"),
    };
    let f = |n: &str| {
        b.column_by_name(n)
            .and_then(|c| c.as_any().downcast_ref::<Float32Array>())
            .ok_or_else(|| missing(n))
    };
    let flag = |n: &str| {
        b.column_by_name(n)
            .and_then(|c| c.as_any().downcast_ref::<BooleanArray>())
            .ok_or_else(|| missing(n))
    };
    let (x, y, z, nx, ny, nz) = (f("x")?, f("y")?, f("z")?, f("nx")?, f("ny")?, f("nz")?);
    let (g, o) = (flag("ground")?, flag("outlier")?);
    for r in 0..b.num_rows() {
        m.xyz.push([x.value(r), y.value(r), z.value(r)]);
        m.normal.push([nx.value(r), ny.value(r), nz.value(r)]);
        m.ground.push(g.value(r));
        m.outlier.push(o.value(r));
    }
    Ok(())
}

pub(crate) fn column<'b, T: 'static>(
    spec: &TableSpec,
    file: &DataFile,
    b: &'b RecordBatch,
    name: &str,
) -> Result<&'b T> {
    b.column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| LakeError::DataFile {
            table: spec.name.into(),
            file: file.path.clone(),
            message: format!("column {name} missing or of the wrong type"),
        })
}

/// Writes the labels of a site's sessions as data files, one session (or one part of a session)
/// at a time, and publishes them in one commit that replaces the site's earlier labels: only
/// what one call is given need be in memory at once. Files written and not committed (an error, a crash) belong to no table
/// version; `lts vacuum` removes them.
pub struct LabelsWriter<'a> {
    lake: &'a Lake,
    site: SiteId,
    ids: Vec<SessionId>,
    writer: crate::writer::DataWriter,
    adds: Vec<Add>,
}

impl LabelsWriter<'_> {
    /// Writes the labels of session index `k`'s next `m.len()` points: a data file per
    /// [`LABELS_FILE_ROWS`] points, as [`Lake::write_labels`] writes them
    /// ([`Lake::restore_labels`] rebuilds the same bytes). A session written in several calls
    /// gets the files of one call with all its points when every call but the last gives a
    /// multiple of [`LABELS_FILE_ROWS`] points.
    pub fn write(&mut self, k: usize, m: &LabelMap) -> Result<()> {
        let session = self.ids.get(k).ok_or_else(|| {
            LakeError::corrupt(
                LABELS.name,
                format!("session index {k} of {} sessions", self.ids.len()),
            )
        })?;
        let parts = labels_files(&self.site, session, m, &self.ids)?;
        let adds = self.lake.block_on(self.writer.write_all(&parts))?;
        self.adds.extend(adds);
        Ok(())
    }

    /// Publishes every file written in one commit of the labels table that removes the site's
    /// earlier labels; `meta` goes into the commit info. Returns the table version.
    pub fn commit(mut self, meta: &HashMap<String, Value>) -> Result<i64> {
        files::in_write_order(&mut self.adds);
        let site = self.site.clone();
        let doomed =
            |f: &DataFile| f.partition.get("site").map(String::as_str) == Some(site.as_str());
        self.lake.block_on(self.lake.commit_replacing(
            &LABELS,
            doomed,
            format!("site = '{}'", self.site),
            &self.adds,
            "label",
            meta,
        ))
    }
}

impl Lake {
    pub(crate) async fn write_files(
        &self,
        spec: &TableSpec,
        batches: Vec<RecordBatch>,
    ) -> Result<Vec<Add>> {
        let table = self.load(spec, None).await?;
        let w = crate::writer::DataWriter::for_table(spec, &table);
        let mut adds = Vec::new();
        for b in batches {
            adds.extend(w.write(&b).await?);
        }
        files::in_write_order(&mut adds);
        Ok(adds)
    }

    /// Whether a data file holds one of `sessions` of `site` (the files a stage's run replaces).
    fn of_sessions<'a>(
        site: &'a SiteId,
        sessions: &'a [SessionId],
    ) -> impl Fn(&DataFile) -> bool + 'a {
        move |f: &DataFile| {
            f.partition.get("site").map(String::as_str) == Some(site.as_str())
                && f.partition
                    .get("session")
                    .is_some_and(|s| sessions.iter().any(|x| x.as_str() == s))
        }
    }

    /// Replaces, in one commit, the files of `spec` that `doomed` selects by the files of
    /// `batches` (an append when none is selected); `predicate` describes the selection in the
    /// commit info.
    pub(crate) fn replace_files(
        &self,
        spec: &TableSpec,
        doomed: impl Fn(&DataFile) -> bool,
        predicate: String,
        batches: Vec<RecordBatch>,
        operation: &str,
        meta: &HashMap<String, Value>,
    ) -> Result<i64> {
        self.block_on(async {
            let adds = self.write_files(spec, batches).await?;
            self.commit_replacing(spec, doomed, predicate, &adds, operation, meta)
                .await
        })
    }

    /// Commits `adds` (files already written) to `spec`, removing the files that `doomed`
    /// selects (an append when none is selected), in one commit.
    pub(crate) async fn commit_replacing(
        &self,
        spec: &TableSpec,
        doomed: impl Fn(&DataFile) -> bool,
        predicate: String,
        adds: &[Add],
        operation: &str,
        meta: &HashMap<String, Value>,
    ) -> Result<i64> {
        self.commit(spec, operation, meta, |current| {
            let mut actions: Vec<Action> = current
                .iter()
                .filter(|f| doomed(f))
                .map(|f| Action::Remove(f.remove.clone()))
                .collect();
            let mode = if actions.is_empty() {
                SaveMode::Append
            } else {
                SaveMode::Overwrite
            };
            actions.extend(adds.iter().cloned().map(Action::Add));
            Ok((actions, mode, Some(predicate.clone())))
        })
        .await
    }

    /// The decoded data files of one session's partition of `spec`, in write order.
    pub(crate) async fn read_session(
        &self,
        spec: &TableSpec,
        site: &SiteId,
        session: &SessionId,
        version: Option<i64>,
    ) -> Result<Vec<(DataFile, Vec<RecordBatch>)>> {
        self.read_partition(
            spec,
            &[("site", site.as_str()), ("session", session.as_str())],
            version,
        )
        .await
    }

    /// The decoded data files of `spec` whose partition values match `filters`, in the order
    /// they were written ([`files::write_order`]).
    pub(crate) async fn read_partition(
        &self,
        spec: &TableSpec,
        filters: &[(&str, &str)],
        version: Option<i64>,
    ) -> Result<Vec<(DataFile, Vec<RecordBatch>)>> {
        let fetched = self.fetch_partition(spec, filters, version).await?;
        files::decode(spec.name, fetched)
    }

    /// The bytes of the data files of `spec` whose partition values match `filters`, in the
    /// order they were written, not yet checked nor decoded.
    pub(crate) async fn fetch_partition(
        &self,
        spec: &TableSpec,
        filters: &[(&str, &str)],
        version: Option<i64>,
    ) -> Result<Vec<(DataFile, bytes::Bytes)>> {
        let table = self.load(spec, version).await?;
        let list = files::list_in_write_order(spec.name, &table, filters).await?;
        files::fetch(spec.name, &table, &list).await
    }

    /// Stores the prepared points of a session (replacing earlier ones) in one commit.
    pub fn write_prepared(
        &self,
        site: &SiteId,
        session: &SessionId,
        map: &PreparedMap,
    ) -> Result<i64> {
        self.write_prepared_many(site, &[(session.clone(), map)])
    }

    /// Writes the prepared points of several sessions of `site` in one commit, replacing what
    /// each had; returns the table version.
    pub fn write_prepared_many(
        &self,
        site: &SiteId,
        maps: &[(SessionId, &PreparedMap)],
    ) -> Result<i64> {
        self.write_prepared_parts(site, maps, PREPARED_PART_ROWS)
    }

    /// [`Lake::write_prepared_many`] with each session's file encoded `part_rows` rows at a
    /// time (a multiple of the row group's rows): the columns of one part are built at a time,
    /// not those of a whole session beside its prepared map.
    pub(crate) fn write_prepared_parts(
        &self,
        site: &SiteId,
        maps: &[(SessionId, &PreparedMap)],
        part_rows: usize,
    ) -> Result<i64> {
        debug_assert!(part_rows > 0 && part_rows.is_multiple_of(crate::writer::ROW_GROUP_ROWS));
        let sessions: Vec<SessionId> = maps.iter().map(|(s, _)| s.clone()).collect();
        let mut meta = HashMap::new();
        meta.insert(
            "lts.session".into(),
            Value::from(
                sessions
                    .iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(","),
            ),
        );
        self.block_on(async {
            let table = self.load(&PREPARED, None).await?;
            let w = crate::writer::DataWriter::for_table(&PREPARED, &table);
            let mut adds = Vec::with_capacity(maps.len());
            for (session, m) in maps.iter().filter(|(_, m)| !m.is_empty()) {
                let starts = (0..m.len()).step_by(part_rows);
                let parts = starts.map(|a| {
                    prepared_rows_batch(
                        site,
                        session,
                        m,
                        a..a.saturating_add(part_rows).min(m.len()),
                    )
                });
                let values = [site.to_string(), session.to_string()];
                adds.push(w.write_parts(&values, parts).await?);
            }
            files::in_write_order(&mut adds);
            self.commit_replacing(
                &PREPARED,
                Self::of_sessions(site, &sessions),
                format!("site = '{site}'"),
                &adds,
                "prep",
                &meta,
            )
            .await
        })
    }

    /// Reads the prepared points of a session (empty when it was not prepared).
    pub fn read_prepared(&self, site: &SiteId, session: &SessionId) -> Result<PreparedMap> {
        let decoded = self.block_on(self.read_session(&PREPARED, site, session, None))?;
        let mut m = PreparedMap::default();
        for (file, batches) in &decoded {
            for b in batches {
                prepared_rows(&file.path, b, &mut m)?;
            }
        }
        Ok(m)
    }

    /// Stores the labels of every session of a site in one commit, replacing the site's earlier
    /// labels. `ids[j]` names session index `j` of the maps' `argmax`; `meta` goes into the
    /// commit info (sessions used, lambda).
    pub fn write_labels(
        &self,
        site: &SiteId,
        ids: &[SessionId],
        maps: &[LabelMap],
        meta: &HashMap<String, Value>,
    ) -> Result<i64> {
        let mut w = self.labels_writer(site, ids)?;
        for (k, m) in maps.iter().enumerate() {
            w.write(k, m)?;
        }
        w.commit(meta)
    }

    /// Starts writing the labels of every session of `site` one session at a time (see
    /// [`LabelsWriter`]); `ids[j]` names session index `j` of the maps' `argmax`.
    pub fn labels_writer(&self, site: &SiteId, ids: &[SessionId]) -> Result<LabelsWriter<'_>> {
        let table = self.block_on(self.load(&LABELS, None))?;
        Ok(LabelsWriter {
            lake: self,
            site: site.clone(),
            ids: ids.to_vec(),
            writer: crate::writer::DataWriter::for_table(&LABELS, &table),
            adds: Vec::new(),
        })
    }

    /// Reads the labels of a session at the latest labels version or at `version`.
    pub fn read_labels(
        &self,
        site: &SiteId,
        session: &SessionId,
        ids: &[SessionId],
        version: Option<i64>,
    ) -> Result<LabelMap> {
        let decoded = self.block_on(self.read_session(&LABELS, site, session, version))?;
        let mut m = LabelMap::default();
        for (file, batches) in &decoded {
            for b in batches {
                label_rows(file, b, ids, &mut m)?;
            }
        }
        Ok(m)
    }

    /// The site's last labelling commit: its labels table version and the sessions it used, in
    /// their index order; `None` before the site's first labelling run.
    pub fn last_label_run(&self, site: &SiteId) -> Result<Option<(i64, Vec<SessionId>)>> {
        Ok(self
            .label_commits()?
            .into_iter()
            .rev()
            .find(|(_, m)| m.get("lts.site").and_then(Value::as_str) == Some(site.as_str()))
            .map(|(v, m)| (v, crate::log::listed_sessions(&m))))
    }

    /// The commit infos of the labels table, oldest first: (version, lts metadata).
    pub fn label_commits(&self) -> Result<Vec<(i64, serde_json::Map<String, Value>)>> {
        Ok(self
            .log_commits(&LABELS)?
            .into_iter()
            .filter_map(|c| Some((c.version, c.info?)))
            .collect())
    }
}
