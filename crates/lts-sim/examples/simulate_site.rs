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
    let casting = CastTime::default();
    let manifest = simulate(&config, &out, format, &casting)?;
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
        casting.seconds()
    );
    Ok(())
}

/// Time spent casting scans: from a session's start to its last scan, summed over sessions.
#[derive(Default)]
struct CastTime(std::sync::Mutex<(Option<(Instant, u64)>, f64)>);

impl CastTime {
    fn seconds(&self) -> f64 {
        self.0.lock().map_or(0.0, |s| s.1)
    }
}

impl lts_core::Progress for CastTime {
    fn phase(&self, _: &str, total: Option<u64>, _: lts_core::Unit) {
        if let Ok(mut s) = self.0.lock() {
            s.0 = Some((Instant::now(), total.unwrap_or(0)));
        }
    }

    fn position(&self, done: u64) {
        if let Ok(mut s) = self.0.lock()
            && let Some((start, total)) = s.0
            && done == total
        {
            s.1 += start.elapsed().as_secs_f64();
        }
    }
}
