//! A simulated parking lot recorded over months by a ray-cast spinning LiDAR, with per-point truth;
//! and a second, independent scene generator, a city street ([`street`], chosen by
//! [`SimConfig::generator`]), sharing only the ray caster, the sensor and the outputs with the lot.
//!
//! The pieces, in the order [`simulate`] uses them:
//!
//! - [`config`]: [`SimConfig`] (site size, object counts, sessions, sensor), with a 70 x 90 m
//!   default and a 40 x 30 m [`SimConfig::small`] preset.
//! - [`site`]: the layout drawn from the seed: buildings, bays, medians with kerbs, light poles and
//!   trees, fences, works, and the fleet of cars with the ones that never move.
//! - [`sessions`]: per session, the date, the world offset (`world_from_site`) and what changed:
//!   cars, pedestrians, bicycles, the season of the crowns, the works.
//! - [`scene`] and [`geometry`]: the primitives of a session in a uniform grid; exact first-hit ray
//!   casting against planes, boxes, cylinders and ellipsoids.
//! - [`trajectory`] and [`lidar`]: the drive through the aisles and the HDL-32E-like scans, rays
//!   cast in parallel, deterministic whatever the thread count ([`lts_core::rng`]).
//! - [`output`]: the recording (MCAP, PLY or PCD), `<session>.truth.ply` and `manifest.json`;
//!   [`render`]: top-down pictures.
//!
//! Frames: the site frame has its origin at a corner of the lot, z up, ground at z = 0. Session
//! `s` is recorded in its own world frame, `p_world = world_from_site(s) * p_site`; the poses
//! written are `world_from_sensor = world_from_site * site_from_sensor`. MCAP clouds are in the
//! sensor frame; PLY / PCD maps and the truth files are in the world frame. The truth file holds
//! the recording's points in the same order (scan after scan, firing order within a scan).

use std::path::{Path, PathBuf};

pub mod class;
pub mod config;
pub mod geometry;
pub mod lidar;
mod mcap_rec;
pub mod output;
pub mod render;
pub mod scene;
pub mod sessions;
pub mod site;
pub mod street;
pub mod trajectory;

pub use class::Class;
pub use config::{Generator, SimConfig};
pub use lidar::{LidarConfig, ScanKey, ScanPoint, cast_scan};
pub use output::{Manifest, OutputFormat, SessionEntry};
pub use sessions::{SessionPlan, SessionScene, build_session, plan_sessions};
pub use site::{Site, generate_site};

/// Why a simulation failed.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// Writing a recording, truth file or image failed.
    #[error(transparent)]
    Format(#[from] lts_formats::FormatError),
    /// A file or folder could not be created or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The manifest could not be encoded or decoded.
    #[error("{}: {source}", path.display())]
    Json {
        /// The manifest.
        path: PathBuf,
        /// The underlying error.
        source: serde_json::Error,
    },
    /// The configuration cannot be simulated (the message says why).
    #[error("invalid simulation config: {0}")]
    Config(String),
}

impl SimError {
    /// An [`SimError::Io`] for `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        SimError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Simulates every session of `config` into `out_dir`: `<id>.<mcap|ply|pcd>`, `<id>.truth.ply`,
/// `manifest.json` and, when `config.write_images`, `site.png` and `sessions_0_1.png`.
/// `progress` gets a phase per session, counting its scans as they are cast.
pub fn simulate(
    config: &SimConfig,
    out_dir: &Path,
    format: OutputFormat,
    progress: &dyn lts_core::Progress,
) -> Result<Manifest, SimError> {
    config.validate()?;
    std::fs::create_dir_all(out_dir).map_err(|e| SimError::io(out_dir, e))?;
    let world = World::new(config)?;
    let plans = plan_sessions(config)?;
    let mut entries = Vec::with_capacity(plans.len());
    let mut kept: Vec<SessionScene> = Vec::new();
    for plan in &plans {
        let session = world.session(plan, config);
        progress.phase(
            &format!("simulating session {}", plan.id),
            Some(session.trajectory.len() as u64),
            lts_core::Unit::Items,
        );
        let entry = output::record_session(&session, config, out_dir, format, progress)?;
        tracing::debug!(session = %plan.id, points = entry.points, "session recorded");
        entries.push(entry);
        if kept.len() < 2 {
            kept.push(session);
        }
    }
    let mut images = Vec::new();
    if config.write_images
        && let Some(first) = kept.first()
    {
        let paths = render::write_site_images(
            first,
            kept.get(1),
            config.width_m,
            config.length_m,
            config.image_px_per_m,
            out_dir,
        )?;
        images = paths
            .iter()
            .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect();
    }
    let manifest = Manifest {
        generator: match config.generator {
            Generator::Lot => "lts-sim".to_owned(),
            Generator::Street => "lts-sim/street".to_owned(),
        },
        seed: config.seed,
        width_m: config.width_m,
        length_m: config.length_m,
        format,
        classes: output::class_entries(),
        sessions: entries,
        images,
        config: config.clone(),
    };
    manifest.write(&out_dir.join("manifest.json"))?;
    Ok(manifest)
}

/// Writes the pictures of `config` without recording: `out_dir/site.png` (session 0, top-down,
/// by class, site frame) and `out_dir/sessions_0_1.png` (sessions 0 and 1 side by side, both in
/// the site frame) when there are two sessions; returns the paths written.
pub fn render_site(config: &SimConfig, out_dir: &Path) -> Result<Vec<PathBuf>, SimError> {
    let world = World::new(config)?;
    let plans = plan_sessions(config)?;
    std::fs::create_dir_all(out_dir).map_err(|e| SimError::io(out_dir, e))?;
    let scenes: Vec<SessionScene> = plans
        .iter()
        .take(2)
        .map(|p| world.session(p, config))
        .collect();
    match scenes.first() {
        Some(first) => render::write_site_images(
            first,
            scenes.get(1),
            config.width_m,
            config.length_m,
            config.image_px_per_m,
            out_dir,
        ),
        None => Ok(Vec::new()),
    }
}

/// The site of either generator.
enum World {
    Lot(Box<Site>),
    Street(Box<street::Street>),
}

impl World {
    fn new(config: &SimConfig) -> Result<World, SimError> {
        Ok(match config.generator {
            Generator::Lot => World::Lot(Box::new(generate_site(config)?)),
            Generator::Street => World::Street(Box::new(street::generate_street(config)?)),
        })
    }

    fn session(&self, plan: &SessionPlan, config: &SimConfig) -> SessionScene {
        match self {
            World::Lot(site) => build_session(site, plan, config),
            World::Street(s) => street::build_street_session(s, plan, config),
        }
    }
}
