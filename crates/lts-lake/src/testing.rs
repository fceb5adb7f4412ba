//! Fixtures for the tests of the crates above the lake: a session committed from points alone,
//! as the stages' unit tests need one without a recording to ingest.

use chrono::TimeZone as _;
use lts_core::{Aabb, Pose, SessionId, SessionMap, SiteId};

use crate::{CommitReport, Lake, PoseRow, Result, SessionRecord};

/// Commits `xyz` (local coordinates of the site's frame) as `session` of `site`: one scan seen
/// from `sensor`, recorded `day` days after 2023-11-14 22:13:20 UTC, no intensity, no source
/// files; `replace` as in [`Lake::commit_session`].
pub fn commit_points_session(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    xyz: Vec<[f32; 3]>,
    day: i64,
    sensor: [f64; 3],
    replace: bool,
) -> Result<CommitReport> {
    let n = xyz.len();
    let mut bbox = Aabb::empty();
    for p in &xyz {
        bbox.grow([p[0] as f64, p[1] as f64, p[2] as f64]);
    }
    let mut w = lake.points_writer(site, session)?;
    w.write_chunk(&SessionMap {
        xyz,
        intensity: None,
        scan: vec![0; n],
    })?;
    let record = SessionRecord {
        site: site.clone(),
        session: session.clone(),
        recorded_at: chrono::Utc
            .timestamp_opt(1_700_000_000 + 86_400 * day, 0)
            .single()
            .unwrap_or_default(),
        ingested_at: chrono::Utc::now(),
        origin: [0.0; 3],
        frame_id: "map".into(),
        sensor_frame_id: "lidar".into(),
        num_points: n as u64,
        num_scans: 1,
        num_input_points: n as u64,
        voxel_m: None,
        has_intensity: false,
        bbox,
        sources: Vec::new(),
        skipped: Vec::new(),
        stages: Default::default(),
        points_version: 0,
    };
    let pose = PoseRow {
        scan: 0,
        stamp_ns: 0,
        local_from_sensor: Pose::translation(sensor[0], sensor[1], sensor[2]),
        points: n as u64,
    };
    lake.commit_session(record, w.finish()?, &[pose], replace)
}

/// Damages one byte of a data file in place, on a folder or a bucket alike: XORs the byte at
/// `offset` of file `path` (relative to table `spec`'s root) with `mask` (non-zero), keeping
/// the file's size; applying it twice restores the file. Returns the file's size. For the
/// tests of `lts verify` and of reads refusing damage.
pub fn flip_byte(
    lake: &Lake,
    spec: &crate::schema::TableSpec,
    path: &str,
    offset: u64,
    mask: u8,
) -> Result<u64> {
    use object_store::ObjectStoreExt as _;
    let key = object_store::path::Path::from(format!("{}/{path}", spec.name));
    let store = lake.root_store()?;
    let err = |e: object_store::Error| crate::LakeError::DataFile {
        table: spec.name.to_owned(),
        file: path.to_owned(),
        message: e.to_string(),
    };
    lake.block_on(async {
        let mut bytes = store
            .get(&key)
            .await
            .map_err(err)?
            .bytes()
            .await
            .map_err(err)?
            .to_vec();
        let len = bytes.len() as u64;
        if let Some(b) = bytes.get_mut(offset as usize) {
            *b ^= mask;
        }
        store
            .put(&key, bytes::Bytes::from(bytes).into())
            .await
            .map_err(err)?;
        Ok(len)
    })
}
