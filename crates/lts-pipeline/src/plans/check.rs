//! `lts check`: what lts sees in recordings before ingesting them, and how a site's sessions
//! overlap the reference and how well they registered.

use std::path::PathBuf;

use lts_core::{SessionId, SiteId};
use lts_ingest::IngestOptions;
use lts_ingest::inspect::{FileCheck, inspect};
use lts_lake::Lake;
use lts_lake::stages::{PrepStage, RegisterStage};
use lts_prep::level::{LevelParams, ground_up};

/// Recordings to look at, with ingest's topic choices.
#[derive(Debug, Clone, Default)]
pub struct CheckPlan {
    /// The files.
    pub files: Vec<PathBuf>,
    /// MCAP: the PointCloud2 topic, when there are several.
    pub cloud_topic: Option<String>,
    /// MCAP: the pose topic, when there are several.
    pub pose_topic: Option<String>,
}

/// Each file's check, or why it could not be read at all (one bad file does not hide the
/// others).
pub fn check_files(plan: &CheckPlan) -> Vec<(PathBuf, Result<FileCheck, String>)> {
    let ids = (SiteId::new("check"), SessionId::new("check"));
    plan.files
        .iter()
        .map(|f| {
            let result = match &ids {
                (Ok(site), Ok(session)) => {
                    let mut opts = IngestOptions::new(site.clone(), session.clone());
                    opts.cloud_topic = plan.cloud_topic.clone();
                    opts.pose_topic = plan.pose_topic.clone();
                    inspect(f, &opts).map(with_tilt).map_err(|e| e.to_string())
                }
                _ => Err("internal: invalid check ids".to_owned()),
            };
            (f.clone(), result)
        })
        .collect()
}

/// `c` with the tilt of its ground from the frame's z, as prep would find it (on the check's
/// sample of the points), and a warning when prep would level the frame.
fn with_tilt(mut c: FileCheck) -> FileCheck {
    let params = LevelParams::default();
    let level = ground_up(&std::mem::take(&mut c.sample), &params);
    c.tilt_deg = level.as_ref().map(|l| l.tilt_deg);
    if let Some(l) = level.filter(|l| params.levels(l.tilt_deg)) {
        c.warnings.push(format!(
            "the ground is {:.1} deg from the frame's z (a frame without gravity, as a LiDAR-only \
             odometry or a handheld run gives): prep levels it on the ground's vertical",
            l.tilt_deg
        ));
    }
    c
}

/// One session of a site, as registration left it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SessionCheck {
    /// The session.
    pub session: String,
    /// Points stored.
    pub points: u64,
    /// Whether it is prepared.
    pub prepared: bool,
    /// Its point spacing as prep measured it (metres), which the parameters left unset follow.
    pub spacing_m: Option<f64>,
    /// The parameters prep chose from its points, by configuration key.
    pub chosen: std::collections::BTreeMap<String, f64>,
    /// How far its frame's z is tilted from the ground's vertical (degrees), when prep found it
    /// tilted and prepared (and registration registers) it levelled.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tilt_deg: Option<f64>,
    /// The reference it was registered to, when it was.
    pub reference: Option<String>,
    /// How (`icp`, `trusted`, `reference`, `failed`).
    pub method: Option<String>,
    /// Where ICP started (`initial`: its own frame; `global-search`: the global search's guess,
    /// as for a session in a frame of its own).
    pub start: Option<String>,
    /// Its overlap with the reference: the share of its points within the inlier distance of
    /// the reference's once registered.
    pub overlap: Option<f64>,
    /// The registration's residual, metres.
    pub rmse_m: Option<f64>,
    /// Whether the registration is usable.
    pub registered: bool,
    /// Why not, and what to try.
    pub reason: Option<String>,
}

/// Every session of `site` with its overlap and registration residual.
pub fn check_site(lake: &Lake, site: &SiteId) -> anyhow::Result<Vec<SessionCheck>> {
    let records = lake.sessions(Some(site))?;
    anyhow::ensure!(
        !records.is_empty(),
        "site {site} has no session in the lake"
    );
    Ok(records
        .iter()
        .map(|r| {
            let reg = r.stage::<RegisterStage>("register");
            let prep = r.stage::<PrepStage>("prep");
            SessionCheck {
                session: r.session.to_string(),
                points: r.num_points,
                prepared: prep.is_some(),
                spacing_m: prep.as_ref().and_then(|p| p.density).map(|d| d.spacing_m),
                tilt_deg: prep
                    .as_ref()
                    .and_then(|p| p.level_up)
                    .map(lts_prep::level::tilt_deg_of),
                chosen: prep.map(|p| p.chosen).unwrap_or_default(),
                reference: reg.as_ref().map(|g| g.reference.clone()),
                method: reg.as_ref().map(|g| g.method.clone()),
                start: reg.as_ref().and_then(|g| g.start.clone()),
                overlap: reg.as_ref().map(|g| g.inlier_ratio),
                rmse_m: reg.as_ref().map(|g| g.rmse_m),
                registered: reg.as_ref().is_some_and(|g| g.converged),
                reason: reg.and_then(|g| g.reason),
            }
        })
        .collect())
}
