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

/// The share of the site's labelled points a worker read, from its `lts task` line ("read N of
/// the site's M labelled points").
fn read_share(line: &str) -> Option<f64> {
    let rest = line.split("; read ").nth(1)?;
    let mut words = rest.split_whitespace();
    let read: f64 = words.next()?.parse().ok()?;
    let total: f64 = words.nth(3)?.parse().ok()?;
    (total > 0.0).then_some(read / total)
}

/// What one sharded labelling took: the seconds of the plan, the tasks and the commit, and the
/// share of the site's labelled points each worker read.
type Sharded = ([f64; 3], Vec<Option<f64>>);

/// One sharded labelling: plan, `workers` task processes at once, commit.
fn sharded(lake: &Path, workers: usize, tile: f32) -> anyhow::Result<Sharded> {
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
                .stdout(Stdio::piped())
                .spawn()
                .context("start a worker")
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut shares = Vec::with_capacity(workers);
    for (i, c) in children.into_iter().enumerate() {
        let out = c.wait_with_output().context("wait for a worker")?;
        if !out.status.success() {
            anyhow::bail!(
                "worker {i} of {workers}: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        shares.push(
            String::from_utf8_lossy(&out.stdout)
                .lines()
                .find_map(read_share),
        );
    }
    let tasks_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    lts(lake, &["commit", &job])?;
    Ok(([plan_s, tasks_s, t.elapsed().as_secs_f64()], shares))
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
        let ([plan, tasks, commit], shares) = sharded(&lake, n, tile)?;
        let total = plan + tasks + commit;
        let read: Vec<String> = shares
            .iter()
            .map(|r| r.map_or("?".into(), |r| format!("{:.0} %", 100.0 * r)))
            .collect();
        println!(
            "{n} worker(s): plan {plan:.2} s + tasks {tasks:.2} s + commit {commit:.2} s = {total:.2} s; each read {} of the site's labelled points",
            read.join(", ")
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

#[cfg(test)]
mod tests {
    #[test]
    fn a_workers_read_share_from_its_line() {
        let line = "job j, worker 0 of 2: 3 tasks run (10 points), 0 already done, in 0.10 s; \
                    read 250 of the site's 1000 labelled points from the lake";
        assert_eq!(super::read_share(line), Some(0.25));
        assert_eq!(super::read_share("job j, worker 0 of 2: 3 tasks run"), None);
    }
}
