//! Probe: one session pair, single thread, several grid and block shapes.
use lts_label::bench::synthetic_session;
use lts_label::nn::GridIndex;
use std::time::Instant;

/// CPU seconds of this thread (utime + stime from /proc, 10 ms ticks).
fn cpu() -> f64 {
    let s = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
    let rest = s.rsplit_once(')').map(|x| x.1).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (t(11) + t(12)) / 100.0
}

fn main() {
    let n: usize = std::env::var("N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    let a = synthetic_session(n, 1);
    let b = synthetic_session(n, 2);
    for cell in [0.2f32, 0.3, 0.4] {
        let t = Instant::now();
        let ix = GridIndex::build(&b, 2.0, Some(cell));
        let bt = t.elapsed().as_secs_f64();
        for block in [4usize, 8, 16] {
            for rf in [0.4f32, 0.6, 0.8] {
                let mut out = vec![0.0f32; a.len()];
                let t = Instant::now();
                let c0 = cpu();
                for _ in 0..3 {
                    for (q, o) in a.chunks(4096).zip(out.chunks_mut(4096)) {
                        ix.blocks().with_shape(block, rf * cell).nearest_into(q, o);
                    }
                }
                let qt = (cpu() - c0) / 3.0;
                let _ = t;
                println!(
                    "cell {cell} ({:.1} pts/cell, build {bt:.3}) block {block} reach {:.2}: {:.0} ns/q",
                    ix.len() as f64 / ix.occupied_cells() as f64,
                    rf * cell,
                    qt * 1e9 / a.len() as f64
                );
            }
        }
        let t = Instant::now();
        let mut c = ix.cursor();
        let s: f32 = a.iter().map(|q| c.nearest(*q)).sum();
        println!(
            "cell {cell} cursor: {:.0} ns/q ({s})",
            t.elapsed().as_secs_f64() * 1e9 / a.len() as f64
        );
    }
}
