//! The poses table: one sensor pose per scan.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Float64Array, Int32Array, Int64Array, RecordBatch};
use deltalake::kernel::Add;
use lts_core::{Pose, SessionId, SiteId};
use nalgebra::{Quaternion, Translation3, UnitQuaternion};

use crate::error::{LakeError, Result};
use crate::lake::Lake;
use crate::schema::POSES;

/// The pose of one scan, in the site's local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseRow {
    /// Scan index.
    pub scan: u32,
    /// Scan time, nanoseconds since the Unix epoch.
    pub stamp_ns: i64,
    /// `local_from_sensor`: the sensor pose in the site's local frame.
    pub local_from_sensor: Pose,
    /// Points the scan contributed before downsampling.
    pub points: u64,
}

pub(crate) fn batch(site: &SiteId, session: &SessionId, rows: &[PoseRow]) -> Result<RecordBatch> {
    let n = rows.len();
    let f = |g: &dyn Fn(&PoseRow) -> f64| -> ArrayRef {
        Arc::new(Float64Array::from_iter_values(rows.iter().map(g)))
    };
    RecordBatch::try_new(
        POSES.arrow_schema(),
        vec![
            crate::writer::repeated(site.as_str(), n),
            crate::writer::repeated(session.as_str(), n),
            Arc::new(Int32Array::from_iter_values(
                rows.iter().map(|r| r.scan as i32),
            )),
            Arc::new(Int64Array::from_iter_values(
                rows.iter().map(|r| r.stamp_ns),
            )),
            f(&|r| r.local_from_sensor.translation.x),
            f(&|r| r.local_from_sensor.translation.y),
            f(&|r| r.local_from_sensor.translation.z),
            f(&|r| r.local_from_sensor.rotation.i),
            f(&|r| r.local_from_sensor.rotation.j),
            f(&|r| r.local_from_sensor.rotation.k),
            f(&|r| r.local_from_sensor.rotation.w),
            Arc::new(Int64Array::from_iter_values(
                rows.iter().map(|r| r.points as i64),
            )),
        ],
    )
    .map_err(|e| LakeError::arrow(POSES.name, e))
}

impl Lake {
    /// Writes the poses of a session as one data file that no commit references yet.
    pub(crate) fn write_poses(
        &self,
        site: &SiteId,
        session: &SessionId,
        rows: &[PoseRow],
    ) -> Result<Vec<Add>> {
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        let b = batch(site, session, rows)?;
        self.block_on(async {
            let table = self.load(&POSES, None).await?;
            crate::writer::DataWriter::for_table(&POSES, &table)
                .write(&b)
                .await
        })
    }

    /// Reads the poses of a session, in scan order.
    pub fn read_poses(
        &self,
        site: &SiteId,
        session: &SessionId,
        version: Option<i64>,
    ) -> Result<Vec<PoseRow>> {
        let mut rows = Vec::new();
        for (file, batches) in self.block_on(self.read_session(&POSES, site, session, version))? {
            for b in batches {
                let missing = |c: &str| LakeError::DataFile {
                    table: POSES.name.into(),
                    file: file.path.clone(),
                    message: format!("column {c} missing or of the wrong type"),
                };
                let d = |c: &str| {
                    b.column_by_name(c)
                        .and_then(|a| a.as_any().downcast_ref::<Float64Array>())
                        .ok_or_else(|| missing(c))
                };
                let scan = b
                    .column_by_name("scan")
                    .and_then(|a| a.as_any().downcast_ref::<Int32Array>())
                    .ok_or_else(|| missing("scan"))?;
                let long = |c: &str| {
                    b.column_by_name(c)
                        .and_then(|a| a.as_any().downcast_ref::<Int64Array>())
                        .ok_or_else(|| missing(c))
                };
                let (stamp, pts) = (long("stamp_ns")?, long("points")?);
                let (tx, ty, tz) = (d("tx")?, d("ty")?, d("tz")?);
                let (qx, qy, qz, qw) = (d("qx")?, d("qy")?, d("qz")?, d("qw")?);
                for r in 0..b.num_rows() {
                    let q = Quaternion::new(qw.value(r), qx.value(r), qy.value(r), qz.value(r));
                    rows.push(PoseRow {
                        scan: scan.value(r).max(0) as u32,
                        stamp_ns: stamp.value(r),
                        local_from_sensor: Pose::from_parts(
                            Translation3::new(tx.value(r), ty.value(r), tz.value(r)),
                            UnitQuaternion::from_quaternion(q),
                        ),
                        points: pts.value(r).max(0) as u64,
                    });
                }
            }
        }
        rows.sort_by_key(|r| r.scan);
        Ok(rows)
    }
}
