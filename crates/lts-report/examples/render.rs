//! Renders one example of each figure (default folder `/tmp/lts-report-examples`, or the first
//! argument) and prints how long each took; the top-down map has 10^6 points per panel.

use std::path::PathBuf;
use std::time::Instant;

use lts_eval::RocCurve;
use lts_report::{Colormap, MarkdownTable, fmt3, histogram_figure, roc_figure, topdown_figure};

/// A small deterministic pseudo-random generator (uniform in [0, 1)).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A parking-lot-like cloud: ground, a building, rows of cars, a few poles; stability truth.
fn cloud(n: usize, r: &mut Lcg) -> (Vec<[f32; 3]>, Vec<f32>) {
    let mut pts = Vec::with_capacity(n);
    let mut vals = Vec::with_capacity(n);
    for i in 0..n {
        match i % 10 {
            0..=4 => {
                pts.push([r.next() * 40.0, r.next() * 30.0, 0.02 * r.next()]);
                vals.push(0.0);
            }
            5 | 6 => {
                let (x, y) = (3.0 + r.next() * 12.0, 19.0 + r.next() * 8.0);
                pts.push([x, y, 2.0 + r.next() * 5.0]);
                vals.push(0.0);
            }
            7 => {
                let pole = (r.next() * 5.0).floor();
                pts.push([
                    20.0 + pole * 4.0 + 0.2 * r.next(),
                    26.0 + 0.2 * r.next(),
                    r.next() * 6.0,
                ]);
                vals.push(0.0);
            }
            _ => {
                let bay = (r.next() * 16.0).floor();
                let row = (bay / 8.0).floor();
                let col = bay % 8.0;
                let x = 18.0 + col * 2.6 + r.next() * 1.8;
                let y = 4.0 + row * 9.0 + r.next() * 4.4;
                pts.push([x, y, 0.3 + r.next() * 1.2]);
                // Some cars stay in their bay all the time.
                vals.push(if (bay as u32).is_multiple_of(5) {
                    0.0
                } else {
                    1.0
                });
            }
        }
    }
    (pts, vals)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/tmp/lts-report-examples"));
    std::fs::create_dir_all(&dir)?;
    let mut r = Lcg(42);
    let n = 1_000_000;
    let (pts, truth) = cloud(n, &mut r);
    // Labels: the truth blurred and shifted, foliage-like noise; predictions closer to truth.
    let label: Vec<f32> = truth
        .iter()
        .map(|t| (0.45 * t + 0.6 * r.next().powf(1.5)).min(1.0))
        .collect();
    let pred: Vec<f32> = truth
        .iter()
        .map(|t| (0.5 * t + 0.6 * r.next() * r.next()).min(1.0))
        .collect();
    let dynamic: Vec<bool> = truth.iter().map(|t| *t > 0.5).collect();

    let t = Instant::now();
    let roc_label = RocCurve::new(&label, &dynamic)?;
    let roc_pred = RocCurve::new(&pred, &dynamic)?;
    let noisy: Vec<f32> = label.iter().map(|l| 0.5 * l + 0.5 * r.next()).collect();
    let roc_noisy = RocCurve::new(&noisy, &dynamic)?;
    println!("3 ROC curves over {n} points: {:?}", t.elapsed());
    let t = Instant::now();
    roc_figure(
        &dir.join("roc.png"),
        "area1: stability scores against truth",
        &[
            ("labels".to_string(), &roc_label),
            ("LTS-NET prediction".to_string(), &roc_pred),
            ("noisy labels".to_string(), &roc_noisy),
        ],
    )?;
    println!("roc.png: {:?}", t.elapsed());

    let by_class = |want: bool| -> Vec<f32> {
        label
            .iter()
            .zip(&dynamic)
            .filter(|(_, d)| **d == want)
            .map(|(v, _)| *v)
            .collect()
    };
    let (stable, moving) = (by_class(false), by_class(true));
    let t = Instant::now();
    histogram_figure(
        &dir.join("histogram.png"),
        "area1: labels by truth class",
        &[
            ("truth stable".to_string(), &stable[..]),
            ("truth dynamic".to_string(), &moving[..]),
        ],
        50,
    )?;
    println!("histogram.png: {:?}", t.elapsed());

    let t = Instant::now();
    topdown_figure(
        &dir.join("topdown.png"),
        "area1 session s02 (10^6 points per panel)",
        &[
            ("truth".to_string(), &pts[..], &truth[..]),
            ("label".to_string(), &pts[..], &label[..]),
            ("prediction".to_string(), &pts[..], &pred[..]),
        ],
        Colormap::Stability,
    )?;
    println!("topdown.png, 3 panels x {n} points: {:?}", t.elapsed());

    let small = 5_000;
    let t = Instant::now();
    topdown_figure(
        &dir.join("topdown-sparse.png"),
        "sparse: 5000 points",
        &[
            ("truth".to_string(), &pts[..small], &truth[..small]),
            ("label".to_string(), &pts[..small], &label[..small]),
        ],
        Colormap::Stability,
    )?;
    println!("topdown-sparse.png: {:?}", t.elapsed());

    let mut table = MarkdownTable::new(&["curve", "ROC AUC", "G-mean threshold"]);
    for (name, c) in [
        ("labels", &roc_label),
        ("prediction", &roc_pred),
        ("noisy", &roc_noisy),
    ] {
        table.push(vec![
            name.to_string(),
            fmt3(c.auc()),
            fmt3(c.gmean_optimal().threshold),
        ]);
    }
    print!("{}", table.to_markdown());
    Ok(())
}
