//! `lts bench shards`: the labelling of one simulated site as a single `lts label --full` and as
//! sharded jobs (`plan label`, N worker processes of `lts task` at once, `commit`) with 1, 2, 3
//! ... workers, all on this machine and in this run, so the times compare as ratios.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::Context as _;

use crate::commands::Context;

const SITE: &str = "bench";

/// This executable with `--quiet --lake LAKE args`, its output dropped and its errors piped.
pub(super) fn command(lake: &Path, args: &[&str]) -> anyhow::Result<Command> {
    let exe = std::env::current_exe().context("this executable")?;
    let mut c = Command::new(exe);
    c.arg("--quiet")
        .arg("--lake")
        .arg(lake)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    Ok(c)
}

/// Runs this executable with `--quiet --lake LAKE args`; fails with its error output.
fn lts(lake: &Path, args: &[&str]) -> anyhow::Result<()> {
    let out = command(lake, args)?
        .output()
        .with_context(|| format!("lts {}", args.join(" ")))?;
    if !out.status.success() {
        anyhow::bail!(
            "lts {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

/// One sharded labelling: plan, `workers` task processes at once, commit; the seconds of each.
fn sharded(lake: &Path, workers: usize, tile: f32) -> anyhow::Result<[f64; 3]> {
    let job = format!("bench-shards-{workers}-{}", std::process::id());
    let t = Instant::now();
    let tile = tile.to_string();
    lts(
        lake,
        &[
            "plan",
            "label",
            "--site",
            SITE,
            "--tile-size",
            &tile,
            "--out",
            &job,
        ],
    )?;
    let plan_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let count = workers.to_string();
    let children = (0..workers)
        .map(|i| {
            let index = i.to_string();
            command(lake, &["task", &job, "--index", &index, "--count", &count])?
                .spawn()
                .context("start a worker")
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    for (i, c) in children.into_iter().enumerate() {
        let out = c.wait_with_output().context("wait for a worker")?;
        if !out.status.success() {
            anyhow::bail!(
                "worker {i} of {workers}: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
    }
    let tasks_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    lts(lake, &["commit", &job])?;
    Ok([plan_s, tasks_s, t.elapsed().as_secs_f64()])
}

/// Simulates `sessions` sessions of the default lot, ingests, prepares and registers them, then
/// times the labelling: once in one process, sharded with each count in `workers`, and once
/// more in one process (the two single runs bracket the sharded ones).
pub fn bench_shards(
    ctx: &Context,
    sessions: usize,
    workers: &[usize],
    tile: f32,
    out: Option<&Path>,
) -> anyhow::Result<()> {
    if sessions < 2 || workers.is_empty() || workers.contains(&0) {
        anyhow::bail!("want --sessions of 2 or more and --workers of 1 or more each");
    }
    let tmp = tempfile::tempdir().context("temporary folder")?;
    let dir = out.unwrap_or(tmp.path());
    std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    let cfg = lts_sim::SimConfig {
        sessions,
        write_images: false,
        ..Default::default()
    };
    let sim_dir = dir.join("sim");
    let manifest = super::bench::simulate_into(ctx, &cfg, &sim_dir, lts_sim::OutputFormat::Mcap)?;
    let lake = dir.join("lake");
    for (k, s) in manifest.sessions.iter().enumerate() {
        let id = format!("s{k:02}");
        let file = sim_dir.join(&s.recording);
        let file = file.to_string_lossy();
        lts(&lake, &["ingest", "--site", SITE, "--session", &id, &file])?;
    }
    lts(&lake, &["prep", "--site", SITE])?;
    lts(&lake, &["register", "--site", SITE])?;
    println!(
        "sharded labelling benchmark: {sessions} simulated sessions of the default lot, tiles of {tile} m, {} cores",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let single = || -> anyhow::Result<f64> {
        let t = Instant::now();
        lts(&lake, &["label", "--site", SITE, "--full"])?;
        Ok(t.elapsed().as_secs_f64())
    };
    let first = single()?;
    println!("one process (lts label --full): {first:.2} s");
    let mut rows = Vec::new();
    for &n in workers {
        let [plan, tasks, commit] = sharded(&lake, n, tile)?;
        let total = plan + tasks + commit;
        println!(
            "{n} worker(s): plan {plan:.2} s + tasks {tasks:.2} s + commit {commit:.2} s = {total:.2} s"
        );
        rows.push((n, total));
    }
    let last = single()?;
    println!("one process again: {last:.2} s");
    let base = 0.5 * (first + last);
    for (n, total) in rows {
        println!("ratio {n} worker(s) / one process: {:.2}", total / base);
    }
    Ok(())
}
