//! The ROC figure.

use std::path::Path;

use lts_eval::RocCurve;
use plotters::element::DashedPathElement;
use plotters::prelude::*;

use crate::ReportError;
use crate::figure::{
    FONT, GRID_BOLD, GRID_LIGHT, canvas, draw_err, ensure_font, save_png, series_color,
};

/// Width of the ROC figure in pixels.
pub const ROC_WIDTH: u32 = 900;
/// Height of the ROC figure in pixels.
pub const ROC_HEIGHT: u32 = 860;

/// Draws ROC curves into a PNG at `path` (written atomically, [`ROC_WIDTH`] x [`ROC_HEIGHT`]
/// pixels): false positive rate on x, true positive rate on y, both over `[0, 1]`; one colour per
/// curve; the chance diagonal dashed; each curve's G-mean-optimal point
/// ([`RocCurve::gmean_optimal`]) as a ringed dot. The legend, in the lower right where curves
/// better than chance do not go, gives each curve's name, ROC AUC (3 decimals) and G-mean
/// threshold. Curves with many points are thinned to about one point per 1.5 pixels.
///
/// `curves` may be empty (the figure then has the diagonal only).
pub fn roc_figure(
    path: &Path,
    title: &str,
    curves: &[(String, &RocCurve)],
) -> Result<(), ReportError> {
    ensure_font(path)?;
    let err = draw_err(path);
    let (w, h) = (ROC_WIDTH, ROC_HEIGHT);
    let mut buf = canvas(w, h);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(&err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 28))
            .margin(20)
            .margin_right(36)
            .x_label_area_size(62)
            .y_label_area_size(76)
            // A little room around [0, 1] so that curves along the edges stay visible.
            .build_cartesian_2d(-0.015f64..1.015f64, -0.015f64..1.015f64)
            .map_err(&err)?;
        chart
            .configure_mesh()
            .x_labels(11)
            .y_labels(11)
            .max_light_lines(1)
            .x_label_formatter(&|v| format!("{:.1}", v.abs()))
            .y_label_formatter(&|v| format!("{:.1}", v.abs()))
            .label_style((FONT, 18))
            .axis_desc_style((FONT, 21))
            .x_desc("false positive rate")
            .y_desc("true positive rate")
            .light_line_style(GRID_LIGHT)
            .bold_line_style(GRID_BOLD)
            .draw()
            .map_err(&err)?;

        let grey = RGBColor(140, 140, 140);
        chart
            .draw_series(DashedLineSeries::new(
                [(0.0, 0.0), (1.0, 1.0)],
                10,
                7,
                grey.stroke_width(2),
            ))
            .map_err(&err)?
            .label("chance (AUC 0.500)")
            .legend(move |(x, y)| {
                DashedPathElement::new([(x, y), (x + 28, y)], 7, 5, grey.stroke_width(2))
            });

        let plot_px = chart.plotting_area().dim_in_pixel().0.max(1) as f64;
        for (i, (name, curve)) in curves.iter().enumerate() {
            let color = series_color(i);
            let best = curve.gmean_optimal();
            chart
                .draw_series(LineSeries::new(
                    thin(curve, 1.5 / plot_px),
                    color.stroke_width(3),
                ))
                .map_err(&err)?
                .label(format!(
                    "{name}: AUC {:.3}, G-mean thr. {}",
                    curve.auc(),
                    fmt_threshold(best.threshold)
                ))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 28, y)], color.stroke_width(3))
                });
        }
        // The markers go over every curve, so none hides another curve's optimum.
        for (i, (_, curve)) in curves.iter().enumerate() {
            let best = curve.gmean_optimal();
            let at = (best.fpr, best.tpr);
            chart
                .draw_series([
                    Circle::new(at, 8, WHITE.filled()),
                    Circle::new(at, 6, series_color(i).filled()),
                    Circle::new(at, 8, BLACK.stroke_width(2)),
                ])
                .map_err(&err)?;
        }
        if !curves.is_empty() {
            chart
                .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())
                .map_err(&err)?
                .label("G-mean-optimal point")
                .legend(|(x, y)| Circle::new((x + 14, y), 7, BLACK.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .margin(16)
            .legend_area_size(36)
            .label_font((FONT, 18))
            .background_style(WHITE.mix(0.92))
            .border_style(RGBColor(120, 120, 120))
            .draw()
            .map_err(&err)?;
        root.present().map_err(&err)?;
    }
    save_png(path, w, h, &buf)
}

/// The curve's points, dropping those within `step` (in FPR + TPR) of the last one kept; the
/// first and last points are always kept.
fn thin(curve: &RocCurve, step: f64) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::with_capacity(curve.points.len().min(8192));
    let n = curve.points.len();
    for (i, p) in curve.points.iter().enumerate() {
        let keep = match out.last() {
            None => true,
            Some(&(x, y)) => i + 1 == n || (p.fpr - x).abs() + (p.tpr - y).abs() >= step,
        };
        if keep {
            out.push((p.fpr, p.tpr));
        }
    }
    out
}

/// A threshold for the legend: 3 decimals, or `inf` for the point where nothing is dynamic.
fn fmt_threshold(t: f64) -> String {
    if t.is_infinite() {
        "inf".to_string()
    } else {
        crate::fmt3(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lts_eval::RocPoint;

    #[test]
    fn thinning_keeps_ends_and_drops_subpixel_steps() {
        let points: Vec<RocPoint> = (0..=10_000)
            .map(|i| {
                let t = i as f64 / 10_000.0;
                RocPoint {
                    threshold: 1.0 - t,
                    fpr: t,
                    tpr: t.sqrt(),
                }
            })
            .collect();
        let c = RocCurve {
            points,
            positives: 1,
            negatives: 1,
        };
        let thinned = thin(&c, 0.5 / 800.0);
        assert!(thinned.len() < 3000, "{} points", thinned.len());
        assert_eq!(thinned[0], (0.0, 0.0));
        assert_eq!(*thinned.last().unwrap(), (1.0, 1.0));
    }
}
