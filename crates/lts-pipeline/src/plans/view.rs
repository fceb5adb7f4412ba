//! View: a site streamed to Rerun (a saved recording, a spawned or running viewer) and, if
//! asked, a top-down picture.

use std::path::PathBuf;

use anyhow::Context as _;
use lts_core::{SessionId, SiteId};
use lts_lake::Lake;
use lts_viz::topdown::topdown_png;
use lts_viz::{LoadOptions, LogOptions, LogReport, Target};

/// What to show, and where.
#[derive(Debug, Clone)]
pub struct ViewPlan {
    /// The site.
    pub site: SiteId,
    /// Only this session (the stability history still covers every session).
    pub session: Option<SessionId>,
    /// Where the recording goes (None: only the picture).
    pub target: Option<Target>,
    /// At most this many points per entity (None: every point).
    pub max_points: Option<usize>,
    /// Tile side of the per-tile stability history, metres.
    pub tile_size: f64,
    /// Also draw a top-down PNG of the same colouring.
    pub png: Option<PathBuf>,
}

/// What a view sent and wrote.
#[derive(Debug)]
pub struct ViewReport {
    /// What went to the target, when there was one.
    pub sent: Option<LogReport>,
    /// Sessions drawn in the picture, when there was one.
    pub png_sessions: Option<usize>,
    /// What the loading found worth telling (missing labels, predictions).
    pub warnings: Vec<String>,
}

/// Loads the site and sends it to the plan's target, then draws the picture.
pub fn view(lake: &Lake, plan: &ViewPlan) -> anyhow::Result<ViewReport> {
    if !(plan.tile_size.is_finite() && plan.tile_size > 0.0) {
        anyhow::bail!(
            "--tile-size {}: must be a positive number of metres",
            plan.tile_size
        );
    }
    if plan.max_points == Some(0) {
        anyhow::bail!("--max-points 0: want at least one point per entity (or --full)");
    }
    let data = lts_viz::load_site(
        lake,
        &plan.site,
        &LoadOptions {
            session: plan.session.clone(),
            tile_m: plan.tile_size,
            threshold: 0.5,
            max_points: plan.max_points,
        },
    )?;
    let log = LogOptions {
        max_points: plan.max_points,
        ..LogOptions::default()
    };
    let sent = match &plan.target {
        Some(target) => {
            let what = match target {
                Target::Save(p) => format!("--save {}", p.display()),
                Target::Spawn => "--spawn".to_owned(),
                Target::Connect(u) => format!("--connect {u}"),
            };
            Some(lts_viz::send(&data, &log, target).with_context(|| what.clone())?)
        }
        None => None,
    };
    let png_sessions = match &plan.png {
        Some(png) => {
            topdown_png(&data, png).context("--png")?;
            Some(data.sessions.len())
        }
        None => None,
    };
    Ok(ViewReport {
        sent,
        png_sessions,
        warnings: data.warnings.clone(),
    })
}
