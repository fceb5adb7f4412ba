//! Probe: cost split between near and far queries.
use lts_label::bench::synthetic_session;
use lts_label::nn::GridIndex;
use std::time::Instant;

fn main() {
    let a = synthetic_session(1_000_000, 1);
    let b = synthetic_session(1_000_000, 2);
    let ix = GridIndex::build(&b, 2.0, Some(0.3));
    let mut d = vec![0.0f32; a.len()];
    ix.blocks().with_shape(16, 0.2).nearest_into(&a, &mut d);
    for (lo, hi) in [(0.0f32, 0.15f32), (0.15, 0.5), (0.5, 1.99), (1.99, 3.0)] {
        let q: Vec<[f32; 3]> = a
            .iter()
            .zip(&d)
            .filter(|(_, v)| **v >= lo && **v < hi)
            .map(|(q, _)| *q)
            .collect();
        let mut o = vec![0.0f32; q.len()];
        let t = Instant::now();
        for _ in 0..3 {
            ix.blocks().with_shape(16, 0.2).nearest_into(&q, &mut o);
        }
        let el = t.elapsed().as_secs_f64() / 3.0;
        println!(
            "d in [{lo},{hi}): {} queries, {:.3} s total, {:.0} ns/q",
            q.len(),
            el,
            el * 1e9 / q.len().max(1) as f64
        );
    }
}
