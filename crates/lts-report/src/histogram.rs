//! The histogram figure.

use std::path::Path;

use plotters::prelude::*;

use crate::ReportError;
use crate::figure::{
    FONT, GRID_BOLD, GRID_LIGHT, canvas, draw_err, ensure_font, invalid, save_png, series_color,
};

/// Width of the histogram figure in pixels.
pub const HIST_WIDTH: u32 = 1000;
/// Height of the histogram figure in pixels.
pub const HIST_HEIGHT: u32 = 640;

/// Fraction of each series' finite values in each of `bins` equal bins over `[0, 1]`; values
/// outside are counted in the end bins. Also returns the number of finite values.
pub(crate) fn fractions(values: &[f32], bins: usize) -> (Vec<f64>, usize) {
    let mut counts = vec![0usize; bins];
    let mut n = 0usize;
    for v in values.iter().filter(|v| !v.is_nan()) {
        let i = ((v.clamp(0.0, 1.0) as f64) * bins as f64) as usize;
        counts[i.min(bins - 1)] += 1;
        n += 1;
    }
    let fr = counts
        .iter()
        .map(|&c| if n == 0 { 0.0 } else { c as f64 / n as f64 })
        .collect();
    (fr, n)
}

/// Draws overlaid histograms of values in `[0, 1]` into a PNG at `path` (written atomically,
/// [`HIST_WIDTH`] x [`HIST_HEIGHT`] pixels). Each series is normalised to the fraction of its
/// points per bin, so series of different sizes compare, and drawn as a translucent fill under
/// a solid outline in its own colour; the legend gives its name and point count. NaN values are
/// left out, values outside `[0, 1]` are counted in the first or last bin.
///
/// Fails with [`ReportError::InvalidInput`] if `bins` is 0.
pub fn histogram_figure(
    path: &Path,
    title: &str,
    series: &[(String, &[f32])],
    bins: usize,
) -> Result<(), ReportError> {
    if bins == 0 {
        return Err(invalid(path, "a histogram needs at least one bin"));
    }
    ensure_font(path)?;
    let err = draw_err(path);
    let hists: Vec<(Vec<f64>, usize)> = series.iter().map(|(_, v)| fractions(v, bins)).collect();
    let peak = hists
        .iter()
        .flat_map(|(f, _)| f.iter().copied())
        .fold(0.0f64, f64::max);
    // Headroom above the highest bar for the legend, one line per series.
    let ymax = (peak * (1.12 + 0.075 * series.len() as f64)).max(0.01);
    let legend_pos = legend_position(&hists, bins, peak);

    let (w, h) = (HIST_WIDTH, HIST_HEIGHT);
    let mut buf = canvas(w, h);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(&err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 28))
            .margin(20)
            .margin_right(30)
            .x_label_area_size(62)
            .y_label_area_size(86)
            .build_cartesian_2d(-0.01f64..1.01f64, 0f64..ymax)
            .map_err(&err)?;
        let y_decimals = if ymax >= 0.05 { 2 } else { 3 };
        chart
            .configure_mesh()
            .x_labels(11)
            .y_labels(8)
            .max_light_lines(1)
            .x_label_formatter(&|v| format!("{:.1}", v.abs()))
            .y_label_formatter(&|v| format!("{v:.y_decimals$}"))
            .label_style((FONT, 18))
            .axis_desc_style((FONT, 21))
            .x_desc("value (0 = stable, 1 = dynamic)")
            .y_desc("fraction of points per bin")
            .light_line_style(GRID_LIGHT)
            .bold_line_style(GRID_BOLD)
            .draw()
            .map_err(&err)?;

        let width = 1.0 / bins as f64;
        for (i, (fr, _)) in hists.iter().enumerate() {
            let fill = series_color(i).mix(0.22).filled();
            chart
                .draw_series(
                    fr.iter()
                        .enumerate()
                        .filter(|(_, f)| **f > 0.0)
                        .map(|(b, f)| {
                            let x0 = b as f64 * width;
                            Rectangle::new([(x0, 0.0), (x0 + width, *f)], fill)
                        }),
                )
                .map_err(&err)?;
        }
        for (i, ((name, _), (fr, n))) in series.iter().zip(&hists).enumerate() {
            let color = series_color(i);
            // One outline per run of non-empty bins, so that empty stretches show no baseline
            // over the other series.
            let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
            let mut run: Vec<(f64, f64)> = Vec::new();
            for (b, f) in fr.iter().enumerate() {
                let (x0, x1) = (b as f64 * width, (b + 1) as f64 * width);
                if *f > 0.0 {
                    if run.is_empty() {
                        run.push((x0, 0.0));
                    }
                    run.push((x0, *f));
                    run.push((x1, *f));
                } else if !run.is_empty() {
                    run.push((x0, 0.0));
                    runs.push(std::mem::take(&mut run));
                }
            }
            if !run.is_empty() {
                run.push((1.0, 0.0));
                runs.push(run);
            }
            let style = color.stroke_width(2);
            chart
                .draw_series(runs.into_iter().map(|r| PathElement::new(r, style)))
                .map_err(&err)?
                .label(format!("{name} (n = {})", group_thousands(*n)))
                .legend(move |(x, y)| {
                    EmptyElement::at((x, y))
                        + Rectangle::new([(0, -8), (26, 8)], color.mix(0.22).filled())
                        + Rectangle::new([(0, -8), (26, 8)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(legend_pos)
            .margin(14)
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

/// The upper corner (or middle) whose third of the x range has the lowest bars.
fn legend_position(hists: &[(Vec<f64>, usize)], bins: usize, peak: f64) -> SeriesLabelPosition {
    if peak <= 0.0 {
        return SeriesLabelPosition::UpperRight;
    }
    let third_max = |lo: f64, hi: f64| {
        hists
            .iter()
            .flat_map(|(f, _)| {
                f.iter().enumerate().filter_map(move |(b, v)| {
                    let c = (b as f64 + 0.5) / bins as f64;
                    (lo..hi).contains(&c).then_some(*v)
                })
            })
            .fold(0.0f64, f64::max)
    };
    let candidates = [
        (third_max(0.6, 1.01), 0),
        (third_max(-0.01, 0.4), 1),
        (third_max(0.3, 0.7), 2),
    ];
    let mut best = candidates[0];
    for c in &candidates[1..] {
        if c.0 < best.0 - 1e-12 {
            best = *c;
        }
    }
    match best.1 {
        0 => SeriesLabelPosition::UpperRight,
        1 => SeriesLabelPosition::UpperLeft,
        _ => SeriesLabelPosition::UpperMiddle,
    }
}

/// `1234567` as `1,234,567`.
fn group_thousands(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::with_capacity(s.len() + s.len() / 3);
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fractions_sum_to_one_and_clamp() {
        let (f, n) = fractions(&[0.0, 0.05, 0.5, 0.99, 1.0, 1.5, -2.0, f32::NAN], 10);
        assert_eq!(n, 7);
        assert!((f.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!((f[0] - 3.0 / 7.0).abs() < 1e-12);
        assert!((f[9] - 3.0 / 7.0).abs() < 1e-12);
        assert!((f[5] - 1.0 / 7.0).abs() < 1e-12);
        let (empty, n) = fractions(&[], 4);
        assert_eq!((empty, n), (vec![0.0; 4], 0));
    }

    #[test]
    fn thousands() {
        assert_eq!(group_thousands(0), "0");
        assert_eq!(group_thousands(999), "999");
        assert_eq!(group_thousands(1000), "1,000");
        assert_eq!(group_thousands(1234567), "1,234,567");
    }
}
