//! The sessions table (the catalog) and the commit that makes a session exist.

use std::collections::BTreeSet;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BooleanArray, Float64Array, Int32Array, Int64Array, RecordBatch, StringArray,
    TimestampMicrosecondArray,
};
use chrono::{DateTime, Utc};
use deltalake::kernel::Action;
use deltalake::protocol::SaveMode;
use lts_core::{Aabb, LocalFrame, SessionId, SiteId};
use serde::{Deserialize, Serialize};

use crate::error::{LakeError, Result};
use crate::files::{self, DataFile};
use crate::lake::{CommitReport, Lake, TableVersions};
use crate::points::PendingPoints;
use crate::poses::PoseRow;
use crate::schema::{POINTS, POSES, SESSIONS};

/// One ingested source file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceFile {
    /// Path as given on the command line, made absolute.
    pub path: String,
    /// Size in bytes.
    pub size_bytes: u64,
    /// SHA-256 of the content, hex.
    pub sha256: String,
    /// `mcap`, `pcd`, `ply` or `kitti`.
    pub format: String,
}

/// A cloud that was not ingested, and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SkippedScan {
    /// Index of the cloud in the source (message index on its topic, or file index).
    pub index: u64,
    /// Its time stamp.
    pub stamp_ns: i64,
    /// Why it was skipped.
    pub reason: String,
}

/// One row of the catalog.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionRecord {
    /// Site.
    pub site: SiteId,
    /// Session.
    pub session: SessionId,
    /// When it was recorded.
    pub recorded_at: DateTime<Utc>,
    /// When lts ingested it.
    pub ingested_at: DateTime<Utc>,
    /// The site's local frame (points are stored as world minus its origin).
    pub origin: [f64; 3],
    /// Fixed frame of the recording.
    pub frame_id: String,
    /// Frame of the clouds.
    pub sensor_frame_id: String,
    /// Rows in the points table.
    pub num_points: u64,
    /// Scans (rows in the poses table).
    pub num_scans: u32,
    /// Finite points read before downsampling.
    pub num_input_points: u64,
    /// Voxel size of the downsampling.
    pub voxel_m: Option<f64>,
    /// Whether the points carry intensity.
    pub has_intensity: bool,
    /// Bounding box in the session world frame.
    pub bbox: Aabb,
    /// Files ingested.
    pub sources: Vec<SourceFile>,
    /// Clouds not ingested.
    pub skipped: Vec<SkippedScan>,
    /// Later stages done on the session: name -> details.
    pub stages: serde_json::Map<String, serde_json::Value>,
    /// Version of the points table that holds the session's points.
    pub points_version: i64,
}

impl SessionRecord {
    /// The local frame of the session.
    pub fn local_frame(&self) -> LocalFrame {
        LocalFrame {
            origin: self.origin,
        }
    }
}

fn micros(t: &DateTime<Utc>) -> i64 {
    t.timestamp_micros()
}

fn to_batch(rows: &[SessionRecord]) -> Result<RecordBatch> {
    let s = |f: &dyn Fn(&SessionRecord) -> String| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
    };
    let d = |f: &dyn Fn(&SessionRecord) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(rows.iter().map(f)))
    };
    let ts = |f: &dyn Fn(&SessionRecord) -> i64| -> ArrayRef {
        Arc::new(
            TimestampMicrosecondArray::from_iter_values(rows.iter().map(f)).with_timezone("UTC"),
        )
    };
    RecordBatch::try_new(
        SESSIONS.arrow_schema(),
        vec![
            s(&|r| r.site.to_string()),
            s(&|r| r.session.to_string()),
            ts(&|r| micros(&r.recorded_at)),
            ts(&|r| micros(&r.ingested_at)),
            d(&|r| r.origin[0]),
            d(&|r| r.origin[1]),
            d(&|r| r.origin[2]),
            s(&|r| r.frame_id.clone()),
            s(&|r| r.sensor_frame_id.clone()),
            Arc::new(Int64Array::from_iter_values(
                rows.iter().map(|r| r.num_points as i64),
            )),
            Arc::new(Int32Array::from_iter_values(
                rows.iter().map(|r| r.num_scans as i32),
            )),
            Arc::new(Int64Array::from_iter_values(
                rows.iter().map(|r| r.num_input_points as i64),
            )),
            Arc::new(Float64Array::from_iter(rows.iter().map(|r| r.voxel_m))),
            Arc::new(BooleanArray::from_iter(
                rows.iter().map(|r| Some(r.has_intensity)),
            )),
            d(&|r| r.bbox.min[0]),
            d(&|r| r.bbox.min[1]),
            d(&|r| r.bbox.min[2]),
            d(&|r| r.bbox.max[0]),
            d(&|r| r.bbox.max[1]),
            d(&|r| r.bbox.max[2]),
            s(&|r| to_json(&r.sources)),
            s(&|r| to_json(&r.skipped)),
            s(&|r| to_json(&r.stages)),
            Arc::new(Int64Array::from_iter_values(
                rows.iter().map(|r| r.points_version),
            )),
        ],
    )
    .map_err(|e| LakeError::arrow(SESSIONS.name, e))
}

/// A JSON column's text.
fn to_json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_else(|_| "null".into())
}

fn from_batch(file: &DataFile, b: &RecordBatch) -> Result<Vec<SessionRecord>> {
    let bad = |m: String| LakeError::DataFile {
        table: SESSIONS.name.into(),
        file: file.path.clone(),
        message: m,
    };
    fn get<'b, T: 'static>(b: &'b RecordBatch, c: &str) -> Option<&'b T> {
        b.column_by_name(c)
            .and_then(|a| a.as_any().downcast_ref::<T>())
    }
    let col_err = |c: &str| bad(format!("column {c} missing or of the wrong type"));
    let s = |c: &str| get::<StringArray>(b, c).ok_or_else(|| col_err(c));
    let d = |c: &str| get::<Float64Array>(b, c).ok_or_else(|| col_err(c));
    let l = |c: &str| get::<Int64Array>(b, c).ok_or_else(|| col_err(c));
    let t = |c: &str| get::<TimestampMicrosecondArray>(b, c).ok_or_else(|| col_err(c));
    // The partition column lives in the folder name, not in the file.
    let site = file
        .partition
        .get("site")
        .ok_or_else(|| bad("file is not under a site=... folder".into()))?;
    let site = SiteId::new(site.as_str()).map_err(|e| bad(e.to_string()))?;
    let (session, frame, sensor_frame) = (s("session")?, s("frame_id")?, s("sensor_frame_id")?);
    let (sources, skipped, stages) = (s("sources")?, s("skipped")?, s("stages")?);
    let (rec, ing) = (t("recorded_at")?, t("ingested_at")?);
    let (ox, oy, oz) = (d("origin_x")?, d("origin_y")?, d("origin_z")?);
    let voxel = d("voxel_m")?;
    let bb: Vec<&Float64Array> = ["min_x", "min_y", "min_z", "max_x", "max_y", "max_z"]
        .iter()
        .map(|c| d(c))
        .collect::<Result<_>>()?;
    let (np, nip, pv) = (
        l("num_points")?,
        l("num_input_points")?,
        l("points_version")?,
    );
    let ns = get::<Int32Array>(b, "num_scans").ok_or_else(|| col_err("num_scans"))?;
    let hi = get::<BooleanArray>(b, "has_intensity").ok_or_else(|| col_err("has_intensity"))?;
    let ts = |v: i64| {
        DateTime::<Utc>::from_timestamp_micros(v)
            .ok_or_else(|| bad(format!("timestamp {v} out of range")))
    };
    let mut out = Vec::with_capacity(b.num_rows());
    for r in 0..b.num_rows() {
        let js = |a: &StringArray, c: &str| -> Result<serde_json::Value> {
            serde_json::from_str(a.value(r)).map_err(|e| bad(format!("column {c}: {e}")))
        };
        out.push(SessionRecord {
            site: site.clone(),
            session: SessionId::new(session.value(r)).map_err(|e| bad(e.to_string()))?,
            recorded_at: ts(rec.value(r))?,
            ingested_at: ts(ing.value(r))?,
            origin: [ox.value(r), oy.value(r), oz.value(r)],
            frame_id: frame.value(r).to_owned(),
            sensor_frame_id: sensor_frame.value(r).to_owned(),
            num_points: np.value(r).max(0) as u64,
            num_scans: ns.value(r).max(0) as u32,
            num_input_points: nip.value(r).max(0) as u64,
            voxel_m: (!voxel.is_null(r)).then(|| voxel.value(r)),
            has_intensity: hi.value(r),
            bbox: Aabb {
                min: [bb[0].value(r), bb[1].value(r), bb[2].value(r)],
                max: [bb[3].value(r), bb[4].value(r), bb[5].value(r)],
            },
            sources: serde_json::from_value(js(sources, "sources")?)
                .map_err(|e| bad(format!("column sources: {e}")))?,
            skipped: serde_json::from_value(js(skipped, "skipped")?)
                .map_err(|e| bad(format!("column skipped: {e}")))?,
            stages: match js(stages, "stages")? {
                serde_json::Value::Object(m) => m,
                _ => return Err(bad("column stages: not a JSON object".into())),
            },
            points_version: pv.value(r),
        });
    }
    Ok(out)
}

impl Lake {
    /// Catalog rows with the file that holds each, at `version` (latest when `None`).
    pub(crate) async fn session_rows(
        &self,
        site: Option<&SiteId>,
        version: Option<i64>,
    ) -> Result<Vec<(DataFile, SessionRecord)>> {
        let table = self.load(&SESSIONS, version).await?;
        let filter: Vec<(&str, &str)> = site.map(|s| ("site", s.as_str())).into_iter().collect();
        let list = files::list_files(SESSIONS.name, &table, &filter).await?;
        let fetched = files::fetch(SESSIONS.name, &table, &list).await?;
        let mut rows = Vec::new();
        for (file, batches) in files::decode(SESSIONS.name, fetched)? {
            for b in &batches {
                for r in from_batch(&file, b)? {
                    rows.push((file.clone(), r));
                }
            }
        }
        rows.sort_by(|a, b| {
            (&a.1.site, a.1.recorded_at, &a.1.session).cmp(&(
                &b.1.site,
                b.1.recorded_at,
                &b.1.session,
            ))
        });
        Ok(rows)
    }

    pub(crate) async fn sessions_at(
        &self,
        site: Option<&SiteId>,
        version: Option<i64>,
    ) -> Result<Vec<SessionRecord>> {
        Ok(self
            .session_rows(site, version)
            .await?
            .into_iter()
            .map(|(_, r)| r)
            .collect())
    }

    /// The catalog as it stood at a version of the sessions table (time travel).
    pub fn sessions_at_version(
        &self,
        site: Option<&SiteId>,
        version: i64,
    ) -> Result<Vec<SessionRecord>> {
        self.block_on(self.sessions_at(site, Some(version)))
    }

    /// The local frame the site's sessions share, if the site has any session.
    pub fn site_frame(&self, site: &SiteId) -> Result<Option<LocalFrame>> {
        Ok(self.sessions(Some(site))?.first().map(|r| r.local_frame()))
    }

    /// Makes a session exist: commits its points (written with [`Lake::points_writer`]), then
    /// its poses, then its catalog row, each as one Delta commit, under the site's write lock.
    ///
    /// Files of the session's partitions present at commit time are removed by the same commits:
    /// those of the session being replaced (`replace`), or those an interrupted ingest left
    /// behind. Without `replace`, an existing session is refused before anything is committed.
    pub fn commit_session(
        &self,
        mut record: SessionRecord,
        points: PendingPoints,
        poses: &[PoseRow],
        replace: bool,
    ) -> Result<CommitReport> {
        let _lock = self.lock_site(&record.site)?;
        let (site, session) = (record.site.clone(), record.session.clone());
        if !replace && self.session(&site, &session)?.is_some() {
            return Err(LakeError::SessionExists { site, session });
        }
        let pose_adds = self.write_poses(&site, &session, poses)?;
        let part = [("site", site.as_str()), ("session", session.as_str())];
        let (points_v, removed_points) =
            self.block_on(self.replace_partition(&POINTS, "ingest", &part, &points.adds))?;
        let (poses_v, removed_poses) =
            self.block_on(self.replace_partition(&POSES, "ingest", &part, &pose_adds))?;
        record.points_version = points_v;
        record.num_points = points.rows;
        record.has_intensity = points.has_intensity;
        let sessions_v = self.put_session_row(&record)?;
        Ok(CommitReport {
            versions: TableVersions {
                points: points_v,
                poses: poses_v,
                sessions: sessions_v,
            },
            removed_files: removed_points + removed_poses,
            added_files: points.adds.len() + pose_adds.len(),
        })
    }

    /// Writes `record` as the catalog row of its session, replacing the old row in one commit.
    pub(crate) fn put_session_row(&self, record: &SessionRecord) -> Result<i64> {
        self.put_session_rows(&record.site, std::slice::from_ref(record))
    }

    /// Writes `records` (all of `site`) as their sessions' catalog rows in one commit.
    ///
    /// The new rows go into a new file; the files that held the old rows are removed, and any
    /// other rows they held are carried over into the new file. When the site's catalog changed
    /// between reading it and committing, the whole step is redone on the new catalog.
    pub(crate) fn put_session_rows(&self, site: &SiteId, records: &[SessionRecord]) -> Result<i64> {
        let targets: BTreeSet<&SessionId> = records.iter().map(|r| &r.session).collect();
        let mut last = String::new();
        for _ in 0..20 {
            let attempt = self.block_on(async {
                let rows = self.session_rows(Some(site), None).await?;
                let seen: BTreeSet<String> = rows.iter().map(|(f, _)| f.path.clone()).collect();
                let mut old: Vec<&DataFile> = rows
                    .iter()
                    .filter(|(_, r)| targets.contains(&r.session))
                    .map(|(f, _)| f)
                    .collect();
                old.sort_by(|a, b| a.path.cmp(&b.path));
                old.dedup_by(|a, b| a.path == b.path);
                let mut keep: Vec<SessionRecord> = rows
                    .iter()
                    .filter(|(f, r)| {
                        !targets.contains(&r.session) && old.iter().any(|o| o.path == f.path)
                    })
                    .map(|(_, r)| r.clone())
                    .collect();
                keep.extend(records.iter().cloned());
                let table = self.load(&SESSIONS, None).await?;
                let adds = crate::writer::DataWriter::for_table(&SESSIONS, &table)
                    .write(&to_batch(&keep)?)
                    .await?;
                let mut actions: Vec<Action> = old
                    .iter()
                    .map(|f| Action::Remove(f.remove.clone()))
                    .collect();
                actions.extend(adds.into_iter().map(Action::Add));
                let mode = if old.is_empty() {
                    SaveMode::Append
                } else {
                    SaveMode::Overwrite
                };
                let predicate = format!("site = '{site}'");
                self.commit(&SESSIONS, "catalog", &Default::default(), |current| {
                    let now: BTreeSet<String> = current
                        .iter()
                        .filter(|f| {
                            f.partition.get("site").map(String::as_str) == Some(site.as_str())
                        })
                        .map(|f| f.path.clone())
                        .collect();
                    if now != seen {
                        return Err(LakeError::Conflict {
                            table: SESSIONS.name.into(),
                            attempts: 1,
                            message: format!("the catalog of site {site} changed while committing"),
                        });
                    }
                    Ok((actions.clone(), mode, Some(predicate.clone())))
                })
                .await
            });
            match attempt {
                Ok(v) => return Ok(v),
                Err(LakeError::Conflict { message, .. }) => last = message,
                Err(e) => return Err(e),
            }
        }
        Err(LakeError::Conflict {
            table: SESSIONS.name.into(),
            attempts: 20,
            message: last,
        })
    }

    /// Changes the catalog rows of several sessions of one site in one commit, under its lock.
    pub fn update_sessions<F>(
        &self,
        site: &SiteId,
        sessions: &[SessionId],
        mut change: F,
    ) -> Result<i64>
    where
        F: FnMut(&mut SessionRecord),
    {
        let _lock = self.lock_site(site)?;
        let all = self.sessions(Some(site))?;
        let mut records = Vec::with_capacity(sessions.len());
        for s in sessions {
            let mut r = all
                .iter()
                .find(|r| &r.session == s)
                .cloned()
                .ok_or_else(|| LakeError::SessionNotFound {
                    site: site.clone(),
                    session: s.clone(),
                })?;
            change(&mut r);
            records.push(r);
        }
        self.put_session_rows(site, &records)
    }

    /// Changes the catalog row of a session (for example to record a stage as done), in one
    /// commit under the site's lock.
    pub fn update_session<F>(&self, site: &SiteId, session: &SessionId, change: F) -> Result<i64>
    where
        F: FnOnce(&mut SessionRecord),
    {
        let _lock = self.lock_site(site)?;
        let mut record =
            self.session(site, session)?
                .ok_or_else(|| LakeError::SessionNotFound {
                    site: site.clone(),
                    session: session.clone(),
                })?;
        change(&mut record);
        self.put_session_row(&record)
    }
}
