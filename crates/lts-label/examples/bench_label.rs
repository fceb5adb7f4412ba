//! Labelling benchmark: lts against SciPy's cKDTree on the same queries, in the same run.
//!
//! `cargo run -p lts-label --release --example bench_label` (env: `LTS_BENCH_POINTS`,
//! `LTS_BENCH_SESSIONS`).

use lts_label::bench::{BenchConfig, run_label_bench, run_scipy};

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = tempfile::tempdir()?;
    let cfg = BenchConfig {
        sessions: env_usize("LTS_BENCH_SESSIONS", 5),
        points_per_session: env_usize("LTS_BENCH_POINTS", 1_000_000),
        npy_dir: Some(dir.path().to_path_buf()),
        ..BenchConfig::default()
    };
    let r = run_label_bench(&cfg)?;
    println!(
        "lts: {} sessions x {} points, {} queries: build {:.3} s + query {:.3} s = {:.3} s; {:.2} M points/s, {:.2} M queries/s",
        r.sessions,
        r.points_per_session,
        r.queries,
        r.build_s,
        r.query_s,
        r.full_s,
        r.points_per_s / 1e6,
        r.queries_per_s / 1e6
    );
    println!(
        "lts: add session {}: {:.3} s vs full recompute of {}: {:.3} s -> {:.1} % (bit exact: {})",
        r.sessions + 1,
        r.add_s,
        r.sessions + 1,
        r.full_plus_one_s,
        100.0 * r.add_ratio,
        r.add_bit_exact
    );
    match run_scipy(dir.path(), cfg.sessions, Some(cfg.params.max_distance_m)) {
        Ok(s) => {
            println!(
                "cKDTree(workers=-1): build {:.3} s + query {:.3} s = {:.3} s, {} queries",
                s.build_s,
                s.query_s,
                s.total_s(),
                s.queries
            );
            println!(
                "ratio cKDTree / lts: {:.2}x (query only: {:.2}x)",
                s.total_s() / r.full_s,
                s.query_s / r.query_s
            );
            if let Some(ub) = s.upper_bound_total_s {
                println!(
                    "cKDTree with distance_upper_bound={}: {:.3} s -> ratio {:.2}x",
                    cfg.params.max_distance_m,
                    ub,
                    ub / r.full_s
                );
            }
            if s.queries != r.queries {
                println!(
                    "WARNING: query counts differ ({} vs {})",
                    s.queries, r.queries
                );
            }
        }
        Err(e) => println!("cKDTree comparison skipped: {e}"),
    }
    Ok(())
}
