//! The labelling benchmark: synthetic multi-session sites, Morton sorting, NPY export, and the
//! same queries run through SciPy's `cKDTree` for a ratio measured in the same run.

use crate::coverage::Coverage;
use crate::labels::{
    LabelError, LabelParams, PreparedSession, SessionInput, SessionLabels, add_session,
    label_all_prepared,
};
use lts_core::Aabb32;
use lts_core::rng::SplitMix64;
use rayon::prelude::*;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A small fixed-seed generator: lts-core's [`SplitMix64`] (seeded by [`SplitMix64::new`]) with
/// the f32 draws of the benchmark and the tests under their short names.
#[derive(Debug, Clone)]
pub struct Rng(SplitMix64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Self(SplitMix64::new(seed))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn f32(&mut self) -> f32 {
        self.0.f32()
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        self.0.range_f32(lo, hi)
    }

    /// A point uniform in [-s, s)^3.
    pub fn point(&mut self, s: f32) -> [f32; 3] {
        self.0.point_f32(s)
    }

    /// Roughly normal (sum of four uniforms), standard deviation `sigma`.
    pub fn noise(&mut self, sigma: f32) -> f32 {
        self.0.noise_f32(sigma)
    }
}

/// The permutation that puts `points` in 3-D Morton order (stable for equal codes).
pub fn morton_order(points: &[[f32; 3]]) -> Vec<u32> {
    let finite = points.iter().filter(|p| p.iter().all(|v| v.is_finite()));
    let bounds = Aabb32::of(finite.copied());
    let (lo, ext) = (bounds.min, bounds.longest_side());
    let cell = (ext as f64 / ((1u64 << 21) - 1) as f64).max(1e-9);
    let mut keys: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let c = [0, 1, 2].map(|a| {
                if p[a].is_finite() {
                    lts_core::spatial::cell_index(p[a] as f64, lo[a] as f64, cell)
                        .min((1 << 21) - 1)
                } else {
                    (1 << 21) - 1
                }
            });
            (lts_core::spatial::morton3(c[0], c[1], c[2]), i as u32)
        })
        .collect();
    keys.par_sort_unstable();
    keys.into_iter().map(|(_, i)| i).collect()
}

/// Sorts `points` in place in 3-D Morton order.
pub fn morton_sort(points: &mut [[f32; 3]]) {
    let order = morton_order(points);
    let sorted: Vec<[f32; 3]> = order.iter().map(|&i| points[i as usize]).collect();
    points.copy_from_slice(&sorted);
}

fn npy_header(descr: &str, shape: &str) -> Vec<u8> {
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    // magic (6) + version (2) + length (2) + dict, padded with spaces, ending in '\n', to 64.
    let total = 10 + dict.len() + 1;
    dict.push_str(&" ".repeat((64 - total % 64) % 64));
    dict.push('\n');
    let mut h = b"\x93NUMPY\x01\x00".to_vec();
    h.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h
}

/// Writes an `N x 3` float32 array as NPY version 1.0 (little endian, C order).
pub fn write_npy_f32(path: &Path, data: &[[f32; 3]]) -> io::Result<()> {
    let mut w = io::BufWriter::with_capacity(1 << 20, std::fs::File::create(path)?);
    w.write_all(&npy_header("<f4", &format!("({}, 3)", data.len())))?;
    for p in data {
        for v in p {
            w.write_all(&v.to_le_bytes())?;
        }
    }
    w.flush()
}

/// Writes a boolean vector as NPY version 1.0 (`|b1`, shape `(N,)`).
pub fn write_npy_bool(path: &Path, data: &[bool]) -> io::Result<()> {
    let mut w = io::BufWriter::with_capacity(1 << 20, std::fs::File::create(path)?);
    w.write_all(&npy_header("|b1", &format!("({},)", data.len())))?;
    let bytes: Vec<u8> = data.iter().map(|b| *b as u8).collect();
    w.write_all(&bytes)?;
    w.flush()
}

#[derive(Debug, Clone, Copy)]
enum Surface {
    /// `o + a u + b v`, a, b in [0, 1).
    Quad {
        o: [f32; 3],
        u: [f32; 3],
        v: [f32; 3],
    },
    /// A vertical cylinder's side.
    Cyl {
        c: [f32; 2],
        z0: f32,
        r: f32,
        h: f32,
    },
}

impl Surface {
    fn area(&self) -> f32 {
        match *self {
            Surface::Quad { u, v, .. } => {
                let c = [
                    u[1] * v[2] - u[2] * v[1],
                    u[2] * v[0] - u[0] * v[2],
                    u[0] * v[1] - u[1] * v[0],
                ];
                (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()
            }
            Surface::Cyl { r, h, .. } => std::f32::consts::TAU * r * h,
        }
    }

    fn sample(&self, rng: &mut Rng) -> [f32; 3] {
        match *self {
            Surface::Quad { o, u, v } => {
                let (a, b) = (rng.f32(), rng.f32());
                [0, 1, 2].map(|k| o[k] + a * u[k] + b * v[k])
            }
            Surface::Cyl { c, z0, r, h } => {
                let t = rng.f32() * std::f32::consts::TAU;
                [c[0] + r * t.cos(), c[1] + r * t.sin(), z0 + rng.f32() * h]
            }
        }
    }
}

/// The five faces (four sides and the top) of an axis-aligned box standing on z0.
fn box_faces(out: &mut Vec<Surface>, c: [f32; 3], size: [f32; 3]) {
    let [cx, cy, z0] = c;
    let [w, d, h] = size;
    let (x0, y0) = (cx - w / 2.0, cy - d / 2.0);
    let q = |o: [f32; 3], u: [f32; 3], v: [f32; 3]| Surface::Quad { o, u, v };
    out.push(q([x0, y0, z0], [w, 0.0, 0.0], [0.0, 0.0, h]));
    out.push(q([x0, y0 + d, z0], [w, 0.0, 0.0], [0.0, 0.0, h]));
    out.push(q([x0, y0, z0], [0.0, d, 0.0], [0.0, 0.0, h]));
    out.push(q([x0 + w, y0, z0], [0.0, d, 0.0], [0.0, 0.0, h]));
    out.push(q([x0, y0, z0 + h], [w, 0.0, 0.0], [0.0, d, 0.0]));
}

/// The static part of the synthetic site: buildings (facades and roofs), walls, ramps, poles.
fn static_scene() -> Vec<Surface> {
    let mut r = Rng::new(42);
    let mut s = Vec::new();
    for _ in 0..14 {
        let c = [r.range(-70.0, 70.0), r.range(-70.0, 70.0), 0.0];
        let size = [r.range(8.0, 25.0), r.range(8.0, 25.0), r.range(6.0, 20.0)];
        box_faces(&mut s, c, size);
    }
    for _ in 0..12 {
        let o = [r.range(-75.0, 75.0), r.range(-75.0, 75.0), 0.0];
        let (len, t) = (r.range(10.0, 30.0), r.range(0.0, std::f32::consts::PI));
        let u = [len * t.cos(), len * t.sin(), 0.0];
        s.push(Surface::Quad {
            o,
            u,
            v: [0.0, 0.0, r.range(1.0, 2.5)],
        });
    }
    for _ in 0..8 {
        let o = [
            r.range(-75.0, 75.0),
            r.range(-75.0, 75.0),
            r.range(0.5, 3.0),
        ];
        s.push(Surface::Quad {
            o,
            u: [r.range(4.0, 12.0), 0.0, r.range(-1.0, 1.0)],
            v: [0.0, r.range(4.0, 10.0), r.range(0.5, 2.0)],
        });
    }
    for _ in 0..60 {
        s.push(Surface::Cyl {
            c: [r.range(-78.0, 78.0), r.range(-78.0, 78.0)],
            z0: 0.0,
            r: r.range(0.08, 0.2),
            h: r.range(3.0, 8.0),
        });
    }
    s
}

/// One session of the synthetic site: `n` points sampled on the static surfaces plus this
/// session's parked cars (40 slots, each taken with probability 0.7 and shifted along the slot:
/// those are the dynamic parts), with about 1 cm of noise, in Morton order.
pub fn synthetic_session(n: usize, session_seed: u64) -> Vec<[f32; 3]> {
    let mut surfaces = static_scene();
    let mut slots = Rng::new(7);
    let mut r = Rng::new(1000 + session_seed);
    for _ in 0..40 {
        let c = [slots.range(-60.0, 60.0), slots.range(-60.0, 60.0), 0.2];
        let taken = r.f32() < 0.7;
        let shift = r.range(-0.6, 0.6);
        if taken {
            box_faces(&mut surfaces, [c[0] + shift, c[1], c[2]], [4.5, 1.8, 1.3]);
        }
    }
    let mut cum = Vec::with_capacity(surfaces.len());
    let mut total = 0.0f64;
    for s in &surfaces {
        total += s.area() as f64;
        cum.push(total);
    }
    // Sample in parallel blocks, each with its own generator, so the cloud is deterministic.
    const BLOCK: usize = 65_536;
    let blocks = n.div_ceil(BLOCK);
    let mut pts: Vec<[f32; 3]> = (0..blocks)
        .into_par_iter()
        .flat_map_iter(|b| {
            let mut r = Rng::new(session_seed.wrapping_mul(1_000_003) ^ b as u64);
            let m = BLOCK.min(n - b * BLOCK);
            let cum = &cum;
            let surfaces = &surfaces;
            (0..m)
                .map(move |_| {
                    let t = r.f32() as f64 * total;
                    let i = cum.partition_point(|c| *c <= t).min(surfaces.len() - 1);
                    let p = surfaces[i].sample(&mut r);
                    [
                        p[0] + r.noise(0.01),
                        p[1] + r.noise(0.01),
                        p[2] + r.noise(0.01),
                    ]
                })
                .collect::<Vec<_>>()
        })
        .collect();
    morton_sort(&mut pts);
    pts
}

/// What to benchmark.
#[derive(Debug, Clone)]
pub struct BenchConfig {
    /// Sessions labelled in full (the benchmark then adds one more).
    pub sessions: usize,
    /// Points per session.
    pub points_per_session: usize,
    /// Where to write the NPY arrays for the SciPy comparison (`None`: not written).
    pub npy_dir: Option<PathBuf>,
    /// Labelling parameters.
    pub params: LabelParams,
    /// Times the full recompute of all sessions and the incremental addition are each run,
    /// alternately; their medians are reported (single runs of a few seconds vary by a third
    /// on a shared machine).
    pub repeats: usize,
}

impl Default for BenchConfig {
    fn default() -> Self {
        Self {
            sessions: 5,
            points_per_session: 1_000_000,
            npy_dir: None,
            params: LabelParams::default(),
            repeats: 5,
        }
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// What the benchmark measured (seconds are wall clock).
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    /// Sessions labelled in full.
    pub sessions: usize,
    /// Points per session.
    pub points_per_session: usize,
    /// Nearest-neighbour queries of the full labelling (covered point-session pairs).
    pub queries: u64,
    /// Building the indexes and coverages of the sessions.
    pub build_s: f64,
    /// Querying all ordered pairs and merging.
    pub query_s: f64,
    /// `build_s + query_s`.
    pub full_s: f64,
    /// Labelled points per second of the full labelling (`sessions * points / full_s`).
    pub points_per_s: f64,
    /// Queries per second of the full labelling (`queries / full_s`).
    pub queries_per_s: f64,
    /// Full labelling of `sessions + 1` sessions (median of the repeats).
    pub full_plus_one_s: f64,
    /// Adding the last session to the labels of the first `sessions` ([`add_session`]; median
    /// of the repeats).
    pub add_s: f64,
    /// `add_s / full_plus_one_s`.
    pub add_ratio: f64,
    /// Whether the incremental result equalled the full recompute bit for bit.
    pub add_bit_exact: bool,
}

/// Errors of the benchmark.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// Writing the NPY arrays failed.
    #[error("writing benchmark arrays: {0}")]
    Io(#[from] io::Error),
    /// The labelling refused its input.
    #[error(transparent)]
    Label(#[from] LabelError),
}

fn inputs(s: &[Vec<[f32; 3]>]) -> Vec<SessionInput<'_>> {
    s.iter()
        .map(|p| SessionInput {
            id: "bench",
            points: p,
            coverage_points: p,
            sensor_positions: &[],
        })
        .collect()
}

/// Generates `sessions + 1` synthetic sessions, times the full labelling of the first
/// `sessions`, then `repeats` times the full labelling of all and adding the last one
/// incrementally; writes the
/// arrays for [`run_scipy`] when `npy_dir` is set (`s{k}.npy` queries, `t{k}.npy` targets,
/// `mask_{k}_{j}.npy` which queries of k session j covers).
pub fn run_label_bench(cfg: &BenchConfig) -> Result<BenchReport, BenchError> {
    let p = &cfg.params;
    p.validate()?;
    let clouds: Vec<Vec<[f32; 3]>> = (0..=cfg.sessions)
        .map(|k| synthetic_session(cfg.points_per_session, k as u64 + 1))
        .collect();
    let all = inputs(&clouds);
    let first = &all[..cfg.sessions];

    if let Some(dir) = &cfg.npy_dir {
        std::fs::create_dir_all(dir)?;
        let covs: Vec<Coverage> = first
            .iter()
            .map(|s| {
                Coverage::from_points(
                    s.coverage_points,
                    p.coverage_cell_m,
                    p.coverage_dilate_cells,
                    None,
                )
            })
            .collect();
        for (k, s) in first.iter().enumerate() {
            write_npy_f32(&dir.join(format!("s{k}.npy")), s.points)?;
            write_npy_f32(&dir.join(format!("t{k}.npy")), s.coverage_points)?;
            for (j, c) in covs.iter().enumerate() {
                if j != k {
                    let m: Vec<bool> = s.points.iter().map(|q| c.covers(*q)).collect();
                    write_npy_bool(&dir.join(format!("mask_{k}_{j}.npy")), &m)?;
                }
            }
        }
    }

    let t = Instant::now();
    let prep: Vec<PreparedSession> = first
        .par_iter()
        .map(|s| PreparedSession::new(s, p))
        .collect();
    let build_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let labels = label_all_prepared(first, &prep);
    let query_s = t.elapsed().as_secs_f64();
    drop(prep);
    let full_s = build_s + query_s;
    let queries: u64 = labels
        .iter()
        .flat_map(|l| l.n_sessions.iter())
        .map(|n| *n as u64)
        .sum();

    let (mut full_times, mut add_times) = (Vec::new(), Vec::new());
    let mut add_bit_exact = true;
    for _ in 0..cfg.repeats.max(1) {
        let t = Instant::now();
        let full6 = crate::labels::label_all(&all, p)?;
        full_times.push(t.elapsed().as_secs_f64());

        let mut inc: Vec<SessionLabels> = labels.clone();
        let t = Instant::now();
        add_session(&mut inc, first, &all[cfg.sessions], p)?;
        add_times.push(t.elapsed().as_secs_f64());
        add_bit_exact &=
            inc.len() == full6.len() && inc.iter().zip(&full6).all(|(a, b)| a.bit_eq(b));
    }
    let full_plus_one_s = median(full_times);
    let add_s = median(add_times);

    let n_points = (cfg.sessions * cfg.points_per_session) as f64;
    Ok(BenchReport {
        sessions: cfg.sessions,
        points_per_session: cfg.points_per_session,
        queries,
        build_s,
        query_s,
        full_s,
        points_per_s: n_points / full_s,
        queries_per_s: queries as f64 / full_s,
        full_plus_one_s,
        add_s,
        add_ratio: add_s / full_plus_one_s,
        add_bit_exact,
    })
}

/// The SciPy side: builds one `cKDTree` per session (timed), then runs
/// `tree_j.query(q_kj, workers=-1)` for every ordered pair in the same order as lts (session k
/// major, j minor), on the same covered queries. Arguments: folder, sessions, optional cap for
/// a second run with `distance_upper_bound`.
pub const SCIPY_SCRIPT: &str = r#"
import sys, time
import numpy as np
from scipy.spatial import cKDTree
d, n = sys.argv[1], int(sys.argv[2])
cap = float(sys.argv[3]) if len(sys.argv) > 3 else None
T = [np.load(f"{d}/t{k}.npy") for k in range(n)]
P = [np.load(f"{d}/s{k}.npy") for k in range(n)]
Q = {(k, j): np.ascontiguousarray(P[k][np.load(f"{d}/mask_{k}_{j}.npy")])
     for k in range(n) for j in range(n) if j != k}
def run(ub):
    t0 = time.perf_counter()
    trees = [cKDTree(t) for t in T]
    t1 = time.perf_counter()
    nq = 0
    for k in range(n):
        for j in range(n):
            if j != k:
                q = Q[(k, j)]
                if ub is None:
                    trees[j].query(q, workers=-1)
                else:
                    trees[j].query(q, workers=-1, distance_upper_bound=ub)
                nq += len(q)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, nq
b, q, nq = run(None)
print(f"build_s={b} query_s={q} queries={nq}")
if cap is not None:
    b, q, nq = run(cap)
    print(f"ub_build_s={b} ub_query_s={q}")
"#;

/// SciPy's timings on the arrays [`run_label_bench`] wrote.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ScipyTiming {
    /// Building the trees.
    pub build_s: f64,
    /// Querying all pairs.
    pub query_s: f64,
    /// Queries run (must equal lts's).
    pub queries: u64,
    /// The same with `distance_upper_bound = cap` (build + query), when asked.
    pub upper_bound_total_s: Option<f64>,
}

impl ScipyTiming {
    /// Build plus query.
    pub fn total_s(&self) -> f64 {
        self.build_s + self.query_s
    }
}

/// Runs [`SCIPY_SCRIPT`] with `python3` on the arrays in `dir`; `Err` with the reason when
/// python3 or SciPy is missing or the script fails.
pub fn run_scipy(dir: &Path, sessions: usize, cap: Option<f32>) -> Result<ScipyTiming, String> {
    let mut cmd = std::process::Command::new("python3");
    cmd.arg("-c")
        .arg(SCIPY_SCRIPT)
        .arg(dir)
        .arg(sessions.to_string());
    if let Some(c) = cap {
        cmd.arg(c.to_string());
    }
    let out = cmd.output().map_err(|e| format!("running python3: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "python3 failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut t = ScipyTiming::default();
    let (mut ub_b, mut ub_q) = (None, None);
    for tok in text.split_whitespace() {
        let Some((k, v)) = tok.split_once('=') else {
            continue;
        };
        let f: f64 = v.parse().map_err(|_| format!("bad output {tok:?}"))?;
        match k {
            "build_s" => t.build_s = f,
            "query_s" => t.query_s = f,
            "queries" => t.queries = f as u64,
            "ub_build_s" => ub_b = Some(f),
            "ub_query_s" => ub_q = Some(f),
            _ => {}
        }
    }
    if let (Some(b), Some(q)) = (ub_b, ub_q) {
        t.upper_bound_total_s = Some(b + q);
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(Vec::new()).is_nan());
    }

    #[test]
    fn npy_header_is_aligned_and_readable() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        write_npy_f32(&p, &[[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]]).unwrap();
        let b = std::fs::read(&p).unwrap();
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        let h = std::str::from_utf8(&b[10..10 + hl]).unwrap();
        assert!(h.contains("'shape': (2, 3)") && h.ends_with('\n'), "{h}");
        assert_eq!(b.len(), 10 + hl + 24);
        assert_eq!(&b[b.len() - 4..], &6.5f32.to_le_bytes());
        let q = dir.path().join("m.npy");
        write_npy_bool(&q, &[true, false, true]).unwrap();
        let b = std::fs::read(&q).unwrap();
        assert_eq!(&b[b.len() - 3..], &[1, 0, 1]);
    }

    #[test]
    fn morton_order_is_a_permutation_and_sorts_neighbours_together() {
        let mut r = Rng::new(9);
        let pts: Vec<[f32; 3]> = (0..1000).map(|_| r.point(10.0)).collect();
        let mut o = morton_order(&pts);
        let mut s = pts.clone();
        morton_sort(&mut s);
        assert_eq!(s[0], pts[o[0] as usize]);
        o.sort_unstable();
        assert!(o.iter().enumerate().all(|(i, v)| i as u32 == *v));
        let step = |v: &[[f32; 3]]| -> f32 {
            v.windows(2)
                .map(|w| crate::nn::dist2(w[0], w[1]).sqrt())
                .sum()
        };
        assert!(step(&s) < step(&pts) / 3.0);
    }

    #[test]
    fn synthetic_sessions_are_deterministic() {
        let a = synthetic_session(5000, 1);
        assert_eq!(a.len(), 5000);
        assert_eq!(a, synthetic_session(5000, 1));
        assert_ne!(a, synthetic_session(5000, 2));
    }

    #[test]
    fn small_bench_runs_and_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = BenchConfig {
            sessions: 2,
            points_per_session: 4000,
            npy_dir: Some(dir.path().to_path_buf()),
            params: LabelParams::default(),
            repeats: 2,
        };
        let r = run_label_bench(&cfg).unwrap();
        assert!(r.add_bit_exact);
        assert!(r.queries > 0 && r.queries <= 8000);
        assert!(dir.path().join("mask_0_1.npy").exists());
    }
}
