//! Simulates a site and prints sizes and timings: `simulate_site OUT_DIR [default|small|tiny] [mcap|ply|pcd] [SEED]`.

use std::path::PathBuf;
use std::time::Instant;

use lts_sim::{OutputFormat, SimConfig, simulate};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let out = PathBuf::from(args.get(1).map_or("sim-out", String::as_str));
    let mut config = match args.get(2).map(String::as_str) {
        Some("small") => SimConfig::small(),
        Some("tiny") => SimConfig::tiny(),
        _ => SimConfig::default(),
    };
    let format = match args.get(3).map(String::as_str) {
        Some("ply") => OutputFormat::Ply,
        Some("pcd") => OutputFormat::Pcd,
        _ => OutputFormat::Mcap,
    };
    if let Some(seed) = args.get(4) {
        config.seed = seed.parse()?;
    }
    let t0 = Instant::now();
    let cast_s = std::cell::Cell::new(0.0f64);
    let mark = std::cell::Cell::new(Instant::now());
    let manifest = simulate(&config, &out, format, &|p| match p {
        lts_sim::SimProgress::SessionStarted { .. } => mark.set(Instant::now()),
        lts_sim::SimProgress::ScanCast { scan, scans, .. } if scan + 1 == scans => {
            cast_s.set(cast_s.get() + mark.get().elapsed().as_secs_f64())
        }
        _ => {}
    })?;
    let secs = t0.elapsed().as_secs_f64();
    for s in &manifest.sessions {
        println!(
            "{} {} scans {} points {} dynamic {:.3}",
            s.id, s.recorded_at, s.scans, s.points, s.dynamic_fraction
        );
    }
    println!(
        "{} sessions in {secs:.2} s ({:.2} s casting, the rest writing and rendering)",
        manifest.sessions.len(),
        cast_s.get()
    );
    Ok(())
}
