//! `lts bench archive`: an archive grown month by month as a user grows it, every stage timed.
//!
//! A simulated lot scaled so that a session holds about `--points` points (the default lot's
//! area and object counts times the same factor) is recorded `--sessions` times. Then, month
//! by month, the new session is ingested, prepared, registered and labelled (incrementally from
//! the third month on) and the site's map updated, each step by this executable in a process of
//! its own (as a user would type it), timed from process start to exit, with the peak resident
//! memory the child reports (`LTS_REPORT_PEAK_MEMORY`). At the checkpoint months the archive is
//! also queried (an area's history, natively and by SQL where built in), reviewed (`lts view
//! --save`), verified and vacuumed (dry run). The figures are printed as they come and, with
//! `--out`, written to `archive.csv`; at the end, each stage's cost against its points (the
//! session's for the per-session stages, the archive's for the rest) as a least-squares slope.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;

use crate::commands::Context;
use crate::commands::bench_map::reported_peak;
use crate::commands::bench_shards::command;

const SITE: &str = "archive";

/// Points of a session of the default lot (70 x 90 m) and of the small one (40 x 30 m), raw, as
/// ingested without a voxel filter (seed 1); the lot is scaled from them and the points it
/// gives are printed, not assumed.
const DEFAULT_LOT_POINTS: f64 = 1_064_000.0;
const SMALL_LOT_POINTS: f64 = 305_000.0;

/// What the benchmark is asked for.
pub struct ArchiveBench {
    /// Sessions (months) in the archive at the end.
    pub sessions: usize,
    /// Points a session should hold, about.
    pub points: usize,
    /// Months after which the archive is queried, reviewed and verified (the last one always).
    pub checkpoints: Vec<usize>,
    /// Where to keep the recordings, the lake and `archive.csv` (default: a temporary folder).
    pub out: Option<PathBuf>,
}

/// One timed step: which stage, after how many months, its time, peak memory and points.
struct Step {
    month: usize,
    stage: &'static str,
    seconds: f64,
    peak_mib: f64,
    /// The points the stage's cost is measured against: the session's (ingest, prep,
    /// register) or the archive's (everything else).
    points: u64,
}

/// Runs `lts --quiet --lake LAKE args` as a child with its peak memory reported; its time
/// (process start to exit) and peak MiB, or its error output.
fn timed(lake: &Path, args: &[&str]) -> anyhow::Result<(f64, f64)> {
    let t = Instant::now();
    let out = command(lake, args)?
        .env("LTS_REPORT_PEAK_MEMORY", "1")
        .output()
        .with_context(|| format!("lts {}", args.join(" ")))?;
    let seconds = t.elapsed().as_secs_f64();
    anyhow::ensure!(
        out.status.success(),
        "lts {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr).trim()
    );
    let peak = reported_peak(&out.stderr).map_or(f64::NAN, |b| b as f64 / (1 << 20) as f64);
    Ok((seconds, peak))
}

/// A lot whose sessions hold about `points` points: the default lot with its area (sides and
/// object counts) scaled up from 1.06 M points, the small lot scaled up to that from 305 k, and
/// below it the small lot with scans farther apart.
pub(crate) fn scaled_lot(sessions: usize, points: f64) -> lts_sim::SimConfig {
    let (base, area) = if points >= DEFAULT_LOT_POINTS {
        (lts_sim::SimConfig::default(), points / DEFAULT_LOT_POINTS)
    } else {
        (
            lts_sim::SimConfig::small(),
            (points / SMALL_LOT_POINTS).max(1.0),
        )
    };
    let spacing = base.scan_spacing_m * (SMALL_LOT_POINTS / points).max(1.0);
    let side = area.sqrt();
    let by_area = |n: usize| ((n as f64 * area).round() as usize).max(1);
    let by_side = |n: usize| ((n as f64 * side).round() as usize).max(1);
    lts_sim::SimConfig {
        sessions,
        width_m: base.width_m * side,
        length_m: base.length_m * side,
        buildings: by_side(base.buildings),
        fence_segments: by_side(base.fence_segments),
        light_poles: by_area(base.light_poles),
        trees: by_area(base.trees),
        cars: by_area(base.cars),
        pedestrians: by_area(base.pedestrians),
        bicycles: by_area(base.bicycles),
        construction_huts: by_area(base.construction_huts),
        scan_spacing_m: spacing,
        write_images: false,
        ..base
    }
}

/// Least-squares slope and intercept of `y` against `x`; `None` with fewer than two distinct x.
fn fit(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    let n = x.len() as f64;
    if x.len() < 2 {
        return None;
    }
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    if sxx <= 0.0 {
        return None;
    }
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let slope = sxy / sxx;
    Some((slope, my - slope * mx))
}

/// The benchmark's table so far, one line a step, and `archive.csv` when kept.
struct Record {
    steps: Vec<Step>,
    csv: Option<std::fs::File>,
}

impl Record {
    fn push(&mut self, step: Step) -> anyhow::Result<()> {
        println!(
            "{:>5} {:<14} {:>9.2} {:>9.0} {:>12}",
            step.month, step.stage, step.seconds, step.peak_mib, step.points
        );
        if let Some(f) = &mut self.csv {
            writeln!(
                f,
                "{},{},{:.3},{:.1},{}",
                step.month, step.stage, step.seconds, step.peak_mib, step.points
            )
            .context("archive.csv")?;
        }
        self.steps.push(step);
        Ok(())
    }

    /// Every step of `stage`, in month order.
    fn of(&self, stage: &str) -> Vec<&Step> {
        self.steps.iter().filter(|s| s.stage == stage).collect()
    }
}

/// Runs the benchmark.
pub fn bench_archive(ctx: &Context, b: &ArchiveBench) -> anyhow::Result<()> {
    anyhow::ensure!(
        (2..=100).contains(&b.sessions),
        "--sessions {}: want 2 to 100 (the simulator's session ids run to s99)",
        b.sessions
    );
    anyhow::ensure!(
        b.points >= 10_000,
        "--points {}: want at least 10000 points a session",
        b.points
    );
    let tmp = tempfile::tempdir().context("temporary folder")?;
    let dir = b.out.as_deref().unwrap_or(tmp.path());
    std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    let sim_dir = dir.join("sim");
    let lake = dir.join("lake");
    anyhow::ensure!(
        !lake.exists(),
        "{}: a lake is already there; give an empty --out",
        lake.display()
    );
    let cfg = scaled_lot(b.sessions, b.points as f64);
    println!(
        "archive benchmark: {} sessions of a {:.0} x {:.0} m lot (about {} points each), {} cores",
        b.sessions,
        cfg.width_m,
        cfg.length_m,
        b.points,
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let t = Instant::now();
    let manifest = super::bench::simulate_into(ctx, &cfg, &sim_dir, lts_sim::OutputFormat::Mcap)?;
    let mean_points = manifest.sessions.iter().map(|s| s.points).sum::<usize>() as f64
        / manifest.sessions.len() as f64;
    println!(
        "simulated in {:.1} s: {:.2} M points a session on average",
        t.elapsed().as_secs_f64(),
        mean_points / 1e6
    );
    let mut checkpoints: Vec<usize> = b
        .checkpoints
        .iter()
        .copied()
        .filter(|&c| c >= 2 && c < b.sessions)
        .collect();
    checkpoints.push(b.sessions);
    checkpoints.dedup();

    let csv = match &b.out {
        Some(_) => {
            let path = dir.join("archive.csv");
            let mut f = std::fs::File::create(&path).with_context(|| path.display().to_string())?;
            writeln!(f, "month,stage,seconds,peak_mib,points").context("archive.csv")?;
            Some(f)
        }
        None => None,
    };
    let mut rec = Record {
        steps: Vec::new(),
        csv,
    };
    println!(
        "{:>5} {:<14} {:>9} {:>9} {:>12}",
        "month", "stage", "seconds", "peak MiB", "points"
    );
    // The area every query asks about: a 40 x 40 m square in the middle of the lot.
    let (cx, cy) = (cfg.width_m / 2.0, cfg.length_m / 2.0);
    let bbox = format!("{},{},{},{}", cx - 20.0, cy - 20.0, cx + 20.0, cy + 20.0);
    let mut archive_points = 0u64;
    for (k, s) in manifest.sessions.iter().enumerate() {
        let month = k + 1;
        let id = format!("m{k:02}");
        let file = sim_dir.join(&s.recording);
        let file = file.to_string_lossy().into_owned();
        let session_points = s.points as u64;
        archive_points += session_points;
        let mut step = |stage: &'static str, args: &[&str], points: u64| -> anyhow::Result<()> {
            let (seconds, peak_mib) = timed(&lake, args)?;
            rec.push(Step {
                month,
                stage,
                seconds,
                peak_mib,
                points,
            })
        };
        step(
            "ingest",
            &[
                "ingest",
                "--site",
                SITE,
                "--session",
                &id,
                "--recorded-at",
                &s.recorded_at,
                &file,
            ],
            session_points,
        )?;
        step("prep", &["prep", "--site", SITE], session_points)?;
        step("register", &["register", "--site", SITE], session_points)?;
        if month < 2 {
            continue;
        }
        step("label", &["label", "--site", SITE], archive_points)?;
        step("map", &["map", "--site", SITE], archive_points)?;
        if !checkpoints.contains(&month) {
            continue;
        }
        step(
            "history",
            &[
                "history", "--site", SITE, "--bbox", &bbox, "--format", "csv",
            ],
            archive_points,
        )?;
        if cfg!(feature = "sql") {
            let query = format!(
                "SELECT session, count(*) AS points, avg(label) AS mean_label FROM labels \
                 WHERE site = '{SITE}' AND x BETWEEN {} AND {} AND y BETWEEN {} AND {} \
                 GROUP BY session ORDER BY session",
                cx - 20.0,
                cx + 20.0,
                cy - 20.0,
                cy + 20.0
            );
            step("sql area", &["sql", &query], archive_points)?;
        }
        let rrd = dir.join(format!("view-{month:02}.rrd"));
        let rrd = rrd.to_string_lossy().into_owned();
        step(
            "view --save",
            &["view", "--site", SITE, "--save", &rrd],
            archive_points,
        )?;
        step("verify", &["verify", "--site", SITE], archive_points)?;
        step("vacuum", &["vacuum", "--dry-run"], archive_points)?;
    }
    summary(&rec);
    if b.out.is_some() {
        println!("figures: {}", dir.join("archive.csv").display());
    }
    Ok(())
}

/// Each stage's cost against its points, and the monthly update's growth with the archive.
fn summary(rec: &Record) {
    println!("\nper stage: seconds per million points (least-squares slope), peak memory");
    for stage in [
        "ingest",
        "prep",
        "register",
        "label",
        "map",
        "history",
        "sql area",
        "view --save",
        "verify",
        "vacuum",
    ] {
        let steps = rec.of(stage);
        if steps.is_empty() {
            continue;
        }
        let x: Vec<f64> = steps.iter().map(|s| s.points as f64 / 1e6).collect();
        let y: Vec<f64> = steps.iter().map(|s| s.seconds).collect();
        let mean_rate = y.iter().sum::<f64>() / x.iter().sum::<f64>();
        let peak = steps.iter().map(|s| s.peak_mib).fold(0.0, f64::max);
        // A slope only where the points vary (the archive's; a session's are all alike).
        let spread =
            x.iter().copied().fold(0.0, f64::max) / x.iter().copied().fold(f64::MAX, f64::min);
        let slope = match fit(&x, &y) {
            Some((slope, intercept)) if spread > 1.5 => {
                format!("{slope:.3} s/M + {intercept:.2} s")
            }
            _ => "-".to_owned(),
        };
        println!(
            "{stage:<14} mean {mean_rate:>7.3} s/M points   fit {slope:<24} peak {peak:>7.0} MiB"
        );
    }
    let label = rec.of("label");
    if let (Some(first), Some(last)) = (label.first(), label.last())
        && last.month > first.month
    {
        println!(
            "monthly labelling: {:.1} s at {} sessions, {:.1} s at {} ({:.2}x the time for {:.2}x the archive)",
            first.seconds,
            first.month,
            last.seconds,
            last.month,
            last.seconds / first.seconds,
            last.points as f64 / first.points as f64
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_line() {
        let x = [1.0, 2.0, 4.0, 8.0];
        let y: Vec<f64> = x.iter().map(|v| 3.0 * v + 0.5).collect();
        let (s, i) = fit(&x, &y).unwrap();
        assert!((s - 3.0).abs() < 1e-12 && (i - 0.5).abs() < 1e-12);
        assert!(fit(&[2.0, 2.0], &[1.0, 3.0]).is_none());
        assert!(fit(&[1.0], &[1.0]).is_none());
    }

    #[test]
    fn the_lot_scales_with_the_points() {
        let d = lts_sim::SimConfig::default();
        let one = scaled_lot(3, DEFAULT_LOT_POINTS);
        assert_eq!(
            (one.width_m, one.cars, one.buildings),
            (d.width_m, d.cars, d.buildings)
        );
        let four = scaled_lot(3, 4.0 * DEFAULT_LOT_POINTS);
        assert_eq!(four.width_m, 2.0 * d.width_m);
        assert_eq!(four.length_m, 2.0 * d.length_m);
        assert_eq!(four.cars, 4 * d.cars);
        assert_eq!(four.buildings, 2 * d.buildings);
        assert_eq!(four.scan_spacing_m, d.scan_spacing_m);
        let small = lts_sim::SimConfig::small();
        let half = scaled_lot(3, SMALL_LOT_POINTS / 2.0);
        assert_eq!((half.width_m, half.cars), (small.width_m, small.cars));
        assert_eq!(half.scan_spacing_m, 2.0 * small.scan_spacing_m);
        for c in [one, four, half] {
            assert!(c.validate().is_ok());
        }
    }
}
