//! `lts simulate`.

use std::path::Path;

use anyhow::Context as _;
use lts_sim::{Manifest, OutputFormat, SimConfig};

use crate::cli::{SimFormat, SimulateArgs};
use crate::commands::Context;
use crate::progress::new_bar;

pub fn run(ctx: &Context, a: SimulateArgs) -> anyhow::Result<()> {
    let mut config = match &a.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
            serde_json::from_str::<SimConfig>(&text)
                .with_context(|| format!("{}: not a simulator configuration", path.display()))?
        }
        None if a.small => SimConfig::small(),
        None => SimConfig::default(),
    };
    config.seed = a.seed;
    config.sessions = a.sessions;
    config.write_images = !a.no_images;
    let format = match a.format {
        SimFormat::Mcap => OutputFormat::Mcap,
        SimFormat::Ply => OutputFormat::Ply,
        SimFormat::Pcd => OutputFormat::Pcd,
    };
    let manifest = simulate(ctx, &config, &a.out, format)?;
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

/// Runs the simulator with a progress bar over scans.
pub fn simulate(
    ctx: &Context,
    config: &SimConfig,
    out: &Path,
    format: OutputFormat,
) -> anyhow::Result<Manifest> {
    std::fs::create_dir_all(out).with_context(|| format!("--out {}", out.display()))?;
    let bar = new_bar(ctx.quiet);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    let progress = |p: lts_sim::SimProgress| {
        if let lts_sim::SimProgress::ScanCast {
            session,
            scan,
            scans,
            ..
        } = p
        {
            bar.set_message(format!(
                "simulating session {session}: scan {}/{scans}",
                scan + 1
            ));
        }
    };
    let manifest = lts_sim::simulate(config, out, format, &progress)
        .with_context(|| format!("simulating into {}", out.display()))?;
    bar.finish_and_clear();
    Ok(manifest)
}
