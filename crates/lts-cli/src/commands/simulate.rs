//! `lts simulate`.

use anyhow::Context as _;
use lts_pipeline::plans::simulate::{SimulatePlan, simulate};
use lts_sim::{OutputFormat, SimConfig};

use crate::cli::{SimFormat, SimSensor, SimulateArgs};
use crate::commands::Context;
use crate::progress::Bar;

pub fn run(ctx: &Context, a: SimulateArgs) -> anyhow::Result<()> {
    let mut config = match &a.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
            serde_json::from_str::<SimConfig>(&text)
                .with_context(|| format!("{}: not a simulator configuration", path.display()))?
        }
        None if a.street => SimConfig::street(),
        None if a.small => SimConfig::small(),
        None => SimConfig::default(),
    };
    config.seed = a.seed;
    config.sessions = a.sessions;
    config.write_images = !a.no_images;
    if let Some(sensor) = a.sensor {
        config.lidar = match sensor {
            SimSensor::Hdl32 => lts_sim::LidarConfig::default(),
            SimSensor::Os64 => lts_sim::LidarConfig::os1_64(),
            SimSensor::Vlp16 => lts_sim::LidarConfig::vlp16(),
        };
    }
    let format = match a.format {
        SimFormat::Mcap => OutputFormat::Mcap,
        SimFormat::Ply => OutputFormat::Ply,
        SimFormat::Pcd => OutputFormat::Pcd,
    };
    let plan = SimulatePlan {
        config,
        out: a.out.clone(),
        format,
    };
    let manifest = simulate(&plan, &Bar::new(ctx.quiet)).context("--out")?;
    for s in &manifest.sessions {
        println!(
            "{}  {}  {:>8} points  {:>3} scans  dynamic {:.1} %  {}",
            s.id,
            s.recorded_at,
            s.points,
            s.scans,
            100.0 * s.dynamic_fraction,
            a.out.join(&s.recording).display()
        );
    }
    println!(
        "wrote {} sessions of a {} x {} m site (seed {}) to {}",
        manifest.sessions.len(),
        manifest.width_m,
        manifest.length_m,
        manifest.seed,
        a.out.display()
    );
    Ok(())
}
