//! Writing a session as a ROS 2 MCAP recording (clouds in the sensor frame, poses in the world
//! frame, one of each per scan at the same stamp).

use std::path::Path;

use lts_formats::mcap_ros2::{McapRos2Writer, Ros2Kind};

use crate::SimError;
use crate::config::SimConfig;
use crate::output::{CLOUD_FRAME, CLOUD_TOPIC, POSE_FRAME, POSE_TOPIC, Truth, cast_session};
use crate::sessions::SessionScene;

/// Casts every scan of `session` into an MCAP file at `path`; returns the truth.
pub(crate) fn record_mcap(
    session: &SessionScene,
    config: &SimConfig,
    path: &Path,
    report: &dyn Fn(usize, usize),
) -> Result<Truth, SimError> {
    let mut writer = McapRos2Writer::create(path)?;
    let clouds = writer.add_channel(CLOUD_TOPIC, Ros2Kind::PointCloud2)?;
    let poses = writer.add_channel(POSE_TOPIC, Ros2Kind::PoseStamped)?;
    let world_from_site = session.plan.world_from_site;
    let truth = cast_session(session, config, |k, stamp, site_from_sensor, pts| {
        let xyz: Vec<[f32; 3]> = pts
            .iter()
            .map(|p| [p.sensor[0] as f32, p.sensor[1] as f32, p.sensor[2] as f32])
            .collect();
        let intensity: Vec<f32> = pts.iter().map(|p| p.intensity).collect();
        writer.write_cloud(clouds, stamp, CLOUD_FRAME, &xyz, Some(&intensity))?;
        let world_from_sensor = world_from_site * site_from_sensor;
        writer.write_pose(poses, stamp, POSE_FRAME, &world_from_sensor)?;
        report(k, pts.len());
        Ok(())
    })?;
    writer.finish()?;
    Ok(truth)
}
