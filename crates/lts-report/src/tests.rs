//! Tests of the figures: each writes a PNG that decodes, has the expected size and is not blank.

use std::collections::HashSet;
use std::fs::File;
use std::path::Path;

use lts_eval::RocCurve;

use crate::figure::{PALETTE, series_color};
use crate::{Colormap, ReportError, histogram_figure, roc_figure, stability_color, topdown_figure};

/// A small deterministic pseudo-random generator (uniform in [0, 1)).
pub(crate) struct Lcg(u64);

impl Lcg {
    pub(crate) fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// Scores that separate `n` points of which a third are dynamic, more or less well.
pub(crate) fn scores(n: usize, separation: f32, seed: u64) -> (Vec<f32>, Vec<bool>) {
    let mut r = Lcg(seed);
    let truth: Vec<bool> = (0..n).map(|i| i % 3 == 0).collect();
    let s = truth
        .iter()
        .map(|&t| (r.next() + if t { separation } else { 0.0 }) / (1.0 + separation))
        .collect();
    (s, truth)
}

/// A site-like cloud: a ground plane of stable points, a box-shaped "building", and "cars".
pub(crate) fn cloud(n: usize, seed: u64) -> (Vec<[f32; 3]>, Vec<f32>) {
    let mut r = Lcg(seed);
    let mut pts = Vec::with_capacity(n);
    let mut vals = Vec::with_capacity(n);
    for i in 0..n {
        let (x, y) = (r.next() * 40.0, r.next() * 30.0);
        match i % 4 {
            0 | 1 => {
                pts.push([x, y, 0.0]);
                vals.push(0.1 * r.next());
            }
            2 => {
                // A building 10 x 8 m, 6 m high, near the top-left corner.
                let (bx, by) = (4.0 + r.next() * 10.0, 18.0 + r.next() * 8.0);
                pts.push([bx, by, r.next() * 6.0]);
                vals.push(0.05 + 0.1 * r.next());
            }
            _ => {
                // Cars in a row of bays; their stability rises along x.
                let car = (r.next() * 6.0).floor();
                let cx = 18.0 + car * 3.2 + r.next() * 1.8;
                let cy = 6.0 + r.next() * 4.5;
                pts.push([cx, cy, 0.3 + r.next() * 1.2]);
                vals.push((0.3 + car / 6.0 + 0.1 * r.next()).min(1.0));
            }
        }
    }
    (pts, vals)
}

/// Decodes an 8-bit RGB PNG: (width, height, pixels).
pub(crate) fn decode(path: &Path) -> (u32, u32, Vec<[u8; 3]>) {
    let decoder = png::Decoder::new(File::open(path).expect("open the PNG"));
    let mut reader = decoder.read_info().expect("PNG header");
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("PNG data");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    let pixels = buf[..info.buffer_size()]
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    (info.width, info.height, pixels)
}

fn count(pixels: &[[u8; 3]], rgb: [u8; 3]) -> usize {
    pixels.iter().filter(|p| **p == rgb).count()
}

fn distinct(pixels: &[[u8; 3]]) -> usize {
    pixels.iter().collect::<HashSet<_>>().len()
}

fn rgb(c: plotters::style::RGBColor) -> [u8; 3] {
    [c.0, c.1, c.2]
}

/// Only the named file is left in its folder (no temporary file of the atomic write).
fn only_file(dir: &Path, name: &str) {
    let names: Vec<String> = std::fs::read_dir(dir)
        .expect("list the folder")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec![name.to_string()]);
}

#[test]
fn roc_figure_has_every_curve_colour() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("roc.png");
    let curves: Vec<(String, RocCurve)> = [(0.2, 1), (0.5, 2), (0.8, 3)]
        .iter()
        .map(|&(sep, seed)| {
            let (s, t) = scores(5000, sep, seed);
            (
                format!("session s0{seed}"),
                RocCurve::new(&s, &t).expect("curve"),
            )
        })
        .collect();
    let refs: Vec<(String, &RocCurve)> = curves.iter().map(|(n, c)| (n.clone(), c)).collect();
    roc_figure(&path, "labels against truth", &refs).expect("ROC figure");
    only_file(dir.path(), "roc.png");
    let (w, h, px) = decode(&path);
    assert_eq!((w, h), (crate::roc::ROC_WIDTH, crate::roc::ROC_HEIGHT));
    assert!(distinct(&px) > 20, "{} colours", distinct(&px));
    for i in 0..curves.len() {
        let n = count(&px, rgb(series_color(i)));
        assert!(n > 300, "curve {i}: {n} pixels of its colour");
    }
    // A colour of no curve is absent.
    assert_eq!(count(&px, rgb(PALETTE[5])), 0);
    // Replacing the file works too.
    roc_figure(&path, "again", &refs[..1]).expect("ROC figure");
    only_file(dir.path(), "roc.png");
}

#[test]
fn roc_figure_without_curves_draws_the_diagonal() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("empty.png");
    roc_figure(&path, "nothing yet", &[]).expect("ROC figure");
    let (w, h, px) = decode(&path);
    assert_eq!((w, h), (crate::roc::ROC_WIDTH, crate::roc::ROC_HEIGHT));
    assert!(count(&px, [140, 140, 140]) > 300);
}

#[test]
fn histogram_figure_has_every_series() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("hist.png");
    let mut r = Lcg(7);
    let stable: Vec<f32> = (0..20_000).map(|_| r.next() * r.next() * 0.6).collect();
    let dynamic: Vec<f32> = (0..3_000).map(|_| 1.0 - r.next() * r.next()).collect();
    let series = [
        ("truth stable".to_string(), &stable[..]),
        ("truth dynamic".to_string(), &dynamic[..]),
    ];
    histogram_figure(&path, "label distribution", &series, 40).expect("histogram");
    only_file(dir.path(), "hist.png");
    let (w, h, px) = decode(&path);
    assert_eq!(
        (w, h),
        (crate::histogram::HIST_WIDTH, crate::histogram::HIST_HEIGHT)
    );
    assert!(distinct(&px) > 20);
    for i in 0..series.len() {
        let n = count(&px, rgb(series_color(i)));
        assert!(n > 200, "series {i}: {n} pixels of its colour");
    }
}

#[test]
fn histogram_figure_rejects_zero_bins() {
    let path = Path::new("/tmp/never-written.png");
    let e = histogram_figure(path, "t", &[], 0).expect_err("zero bins");
    assert!(matches!(e, ReportError::InvalidInput { .. }));
    assert!(e.to_string().contains("never-written.png"), "{e}");
}

#[test]
fn topdown_figure_shows_the_values() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("map.png");
    let (pts, truth) = cloud(60_000, 3);
    let label: Vec<f32> = truth.iter().map(|v| (v * 0.8 + 0.1).min(1.0)).collect();
    let mut pred = truth.clone();
    pred[10] = f32::NAN;
    let panels = [
        ("truth".to_string(), &pts[..], &truth[..]),
        ("label".to_string(), &pts[..], &label[..]),
        ("prediction".to_string(), &pts[..], &pred[..]),
    ];
    topdown_figure(&path, "area1 s02", &panels, Colormap::Stability).expect("top-down");
    only_file(dir.path(), "map.png");
    let (w, h, px) = decode(&path);
    let (x0, x1, y0, y1) = crate::topdown::extent(&panels);
    assert_eq!(
        (w, h),
        crate::topdown::figure_size(3, (y1 - y0) / (x1 - x0))
    );
    assert!(distinct(&px) > 100, "{} colours", distinct(&px));
    // The colour bar has both ends, the points many stable colours.
    assert!(count(&px, stability_color(0.0)) > 10);
    assert!(count(&px, stability_color(1.0)) > 10);
    assert!(count(&px, stability_color(0.02)) > 1000);
    assert!(count(&px, crate::NAN_COLOR) > 10, "the no-value swatch");
}

#[test]
fn topdown_figure_checks_its_input() {
    let path = Path::new("/tmp/never-written-either.png");
    let e = topdown_figure(path, "t", &[], Colormap::Stability).expect_err("no panels");
    assert!(matches!(e, ReportError::InvalidInput { .. }));
    let pts = [[0.0f32; 3]; 3];
    let vals = [0.0f32; 2];
    let e = topdown_figure(
        path,
        "t",
        &[("p".to_string(), &pts[..], &vals[..])],
        Colormap::Stability,
    )
    .expect_err("length mismatch");
    assert!(e.to_string().contains("never-written-either.png"), "{e}");
    assert!(e.to_string().contains("3 points but 2 values"), "{e}");
}

#[test]
fn unwritable_path_is_named_in_the_error() {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("no-such-folder").join("roc.png");
    let e = roc_figure(&path, "t", &[]).expect_err("missing folder");
    assert!(matches!(e, ReportError::Io { .. }), "{e:?}");
    assert!(
        e.to_string().contains(&path.display().to_string()),
        "{e} names {}",
        path.display()
    );
    let e = histogram_figure(&path, "t", &[], 10).expect_err("missing folder");
    assert!(e.to_string().contains(&path.display().to_string()), "{e}");
    let pts = [[1.0f32, 2.0, 3.0]];
    let e = topdown_figure(
        &path,
        "t",
        &[("p".to_string(), &pts[..], &[0.5][..])],
        Colormap::Stability,
    )
    .expect_err("missing folder");
    assert!(e.to_string().contains(&path.display().to_string()), "{e}");
}
