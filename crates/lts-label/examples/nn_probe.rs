//! Probe: one session pair, single thread, several cell sizes.
use lts_label::bench::synthetic_session;
use lts_label::nn::GridIndex;
use std::time::Instant;

fn main() {
    let n: usize = std::env::var("N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    let a = synthetic_session(n, 1);
    let b = synthetic_session(n, 2);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    for cell in [None, Some(0.15), Some(0.2), Some(0.3), Some(0.4), Some(0.6)] {
        pool.install(|| {
            let t = Instant::now();
            let ix = GridIndex::build(&b, 2.0, cell);
            let bt = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let d = ix.nearest_many(&a);
            let qt = t.elapsed().as_secs_f64();
            let capped = d.iter().filter(|v| **v >= 2.0).count();
            let mean: f64 = d.iter().map(|v| *v as f64).sum::<f64>() / d.len() as f64;
            println!(
                "cell {:?} -> {:.3} m, {:.1} pts/cell: build {:.3} s, query {:.3} s = {:.0} ns/q, capped {}, mean d {:.4}",
                cell, ix.cell_size(), ix.len() as f64 / ix.occupied_cells() as f64, bt, qt, qt * 1e9 / a.len() as f64, capped, mean
            );
        });
    }
}
