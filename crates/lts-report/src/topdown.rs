//! The top-down map figure.

use std::ops::Range;
use std::path::Path;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::ReportError;
use crate::colormap::{Colormap, NAN_COLOR};
use crate::figure::{FONT, GRID_BOLD, canvas, draw_err, ensure_font, invalid, save_png};

/// One panel of [`topdown_figure`]: its title, the points (x, y, z in metres) and one value in
/// `[0, 1]` per point.
pub type Panel<'a> = (String, &'a [[f32; 3]], &'a [f32]);

/// Margin around each panel's chart, in pixels.
const MARGIN: u32 = 12;
/// Height of the x label area below each panel.
const X_LABEL_AREA: u32 = 54;
/// Width of the y label area left of each panel.
const Y_LABEL_AREA: u32 = 76;
/// Height of the figure title line.
const TITLE_AREA: u32 = 44;
/// Height of a panel's caption line.
const CAPTION_AREA: u32 = 32;
/// Width of the colour bar column at the right.
const COLORBAR_AREA: u32 = 160;

/// The data extent `(x0, x1, y0, y1)` of the finite points of all panels, padded by 2 %.
pub(crate) fn extent(panels: &[Panel<'_>]) -> (f64, f64, f64, f64) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (_, pts, _) in panels {
        for p in pts.iter().filter(|p| p[0].is_finite() && p[1].is_finite()) {
            let (x, y) = (p[0] as f64, p[1] as f64);
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if x0 > x1 {
        return (0.0, 1.0, 0.0, 1.0);
    }
    let fix = |a: f64, b: f64| {
        if b - a > 1e-9 {
            (a, b)
        } else {
            (a - 0.5, b + 0.5)
        }
    };
    let ((x0, x1), (y0, y1)) = (fix(x0, x1), fix(y0, y1));
    let pad = 0.02 * (x1 - x0).max(y1 - y0);
    (x0 - pad, x1 + pad, y0 - pad, y1 + pad)
}

/// The plot area of one panel in pixels for `n` panels over data of `dy / dx` = `aspect`.
fn plot_size(n: usize, aspect: f64) -> (u32, u32) {
    let w = (1560 / n.max(1) as u32).clamp(300, 640);
    let h = (w as f64 * aspect.clamp(0.35, 1.6)).round() as u32;
    (w, h)
}

/// The figure's size in pixels for `n` panels over data of `dy / dx` = `aspect`.
pub(crate) fn figure_size(n: usize, aspect: f64) -> (u32, u32) {
    let (pw, ph) = plot_size(n, aspect);
    (
        n.max(1) as u32 * (pw + Y_LABEL_AREA + 2 * MARGIN) + COLORBAR_AREA,
        TITLE_AREA + CAPTION_AREA + ph + X_LABEL_AREA + 2 * MARGIN,
    )
}

/// Where one panel's plot area lies on the canvas and which data it shows.
struct PanelFrame {
    px: Range<i32>,
    py: Range<i32>,
    ex: (f64, f64),
    ey: (f64, f64),
}

/// Draws side-by-side top-down maps into a PNG at `path` (written atomically): one panel per
/// entry of `panels` (title, points, values), x to the right and y up in metres, with equal
/// aspect and one extent shared by all panels, each point coloured by its value with
/// `colormap` (NaN grey), and a colour bar at the right. Where points overlap the highest (by
/// z) is on top, as if drawn sorted by z. Points whose x or y is not finite are skipped.
///
/// The points are rasterised straight into the pixel buffer through a per-panel z-buffer (one
/// square of 1 to 4 pixels each, larger when points are sparse), not as one plotters element
/// per point, so 10^6 points per panel take milliseconds.
///
/// Fails with [`ReportError::InvalidInput`] if `panels` is empty or a panel has not one value
/// per point.
pub fn topdown_figure(
    path: &Path,
    title: &str,
    panels: &[Panel<'_>],
    colormap: Colormap,
) -> Result<(), ReportError> {
    if panels.is_empty() {
        return Err(invalid(path, "a top-down figure needs at least one panel"));
    }
    for (name, pts, vals) in panels {
        if pts.len() != vals.len() {
            return Err(invalid(
                path,
                format!(
                    "panel {name:?} has {} points but {} values",
                    pts.len(),
                    vals.len()
                ),
            ));
        }
    }
    ensure_font(path)?;
    let err = draw_err(path);
    let n = panels.len();
    let (dx0, dx1, dy0, dy1) = extent(panels);
    let (w, h) = figure_size(n, (dy1 - dy0) / (dx1 - dx0));
    let (pw, _) = plot_size(n, (dy1 - dy0) / (dx1 - dx0));
    let panel_w = pw + Y_LABEL_AREA + 2 * MARGIN;
    let any_nan = panels.iter().any(|(_, _, v)| v.iter().any(|v| v.is_nan()));

    let mut buf = canvas(w, h);
    let mut frames = Vec::with_capacity(n);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(&err)?;
        let body = title_band(&root, title, 28, TITLE_AREA).map_err(&err)?;
        let (panels_area, bar_area) = body.split_horizontally(n as u32 * panel_w);
        let mut areas = Vec::with_capacity(n);
        for (area, (name, _, _)) in panels_area.split_evenly((1, n)).iter().zip(panels) {
            areas.push(title_band(area, name, 22, CAPTION_AREA).map_err(&err)?);
        }
        // Expand the extent so that one metre has the same length in x and y.
        let (aw, ah) = areas[0].dim_in_pixel();
        let plot_w = aw.saturating_sub(2 * MARGIN + Y_LABEL_AREA).max(1) as f64;
        let plot_h = ah.saturating_sub(2 * MARGIN + X_LABEL_AREA).max(1) as f64;
        let scale = (plot_w / (dx1 - dx0)).min(plot_h / (dy1 - dy0));
        let (cx, cy) = ((dx0 + dx1) / 2.0, (dy0 + dy1) / 2.0);
        let (hx, hy) = (plot_w / scale / 2.0, plot_h / scale / 2.0);
        let ex = (cx - hx, cx + hx);
        let ey = (cy - hy, cy + hy);
        let span = (2.0 * hx).max(2.0 * hy);
        let decimals = if span >= 20.0 {
            0
        } else if span >= 2.0 {
            1
        } else {
            2
        };
        let fmt = move |v: &f64| format!("{v:.decimals$}");

        for area in &areas {
            let mut chart = ChartBuilder::on(area)
                .margin(MARGIN)
                .x_label_area_size(X_LABEL_AREA)
                .y_label_area_size(Y_LABEL_AREA)
                .build_cartesian_2d(ex.0..ex.1, ey.0..ey.1)
                .map_err(&err)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .disable_y_mesh()
                .x_labels(6)
                .y_labels(6)
                .x_label_formatter(&fmt)
                .y_label_formatter(&fmt)
                .label_style((FONT, 17))
                .axis_desc_style((FONT, 19))
                .x_desc("x [m]")
                .y_desc("y [m]")
                .draw()
                .map_err(&err)?;
            let (px, py) = chart.plotting_area().get_pixel_range();
            frames.push(PanelFrame { px, py, ex, ey });
        }

        // The plot areas get a thin frame; the points are drawn inside it later.
        for f in &frames {
            root.draw(&Rectangle::new(
                [(f.px.start - 1, f.py.start - 1), (f.px.end, f.py.end)],
                GRID_BOLD.stroke_width(1),
            ))
            .map_err(&err)?;
        }
        draw_colorbar(&bar_area, &frames[0], colormap, any_nan).map_err(&err)?;
        root.present().map_err(&err)?;
    }

    let total: usize = panels.iter().map(|(_, p, _)| p.len()).sum();
    for (frame, (_, pts, vals)) in frames.iter().zip(panels) {
        rasterise(&mut buf, w, frame, pts, vals, colormap, total / n);
    }
    save_png(path, w, h, &buf)
}

/// Draws the points of one panel into the RGB canvas `buf` (`width` pixels per row): each
/// point a square of side 1 to 4 pixels, chosen from the mean point density (`mean_points` per
/// panel), and where squares overlap the point with the largest z wins (ties: the later point).
fn rasterise(
    buf: &mut [u8],
    width: u32,
    f: &PanelFrame,
    pts: &[[f32; 3]],
    vals: &[f32],
    colormap: Colormap,
    mean_points: usize,
) {
    let pw = (f.px.end - f.px.start).max(1) as usize;
    let ph = (f.py.end - f.py.start).max(1) as usize;
    let density = mean_points.max(1) as f64 / (pw * ph) as f64;
    let side = ((0.6 / density).sqrt().round() as i64).clamp(1, 4);
    let (lo, hi) = (-(side - 1) / 2, side / 2);
    let sx = pw as f64 / (f.ex.1 - f.ex.0);
    let sy = ph as f64 / (f.ey.1 - f.ey.0);
    let mut zbuf = vec![f32::NEG_INFINITY; pw * ph];
    let stride = 3 * width as usize;
    for (p, &v) in pts.iter().zip(vals) {
        if !(p[0].is_finite() && p[1].is_finite()) {
            continue;
        }
        let cx = ((p[0] as f64 - f.ex.0) * sx).floor() as i64;
        let cy = ((f.ey.1 - p[1] as f64) * sy).floor() as i64;
        let z = if p[2].is_nan() {
            f32::NEG_INFINITY
        } else {
            p[2]
        };
        let rgb = colormap.color(v);
        for dy in lo..=hi {
            let y = cy + dy;
            if y < 0 || y >= ph as i64 {
                continue;
            }
            for dx in lo..=hi {
                let x = cx + dx;
                if x < 0 || x >= pw as i64 {
                    continue;
                }
                let zi = y as usize * pw + x as usize;
                if z >= zbuf[zi] {
                    zbuf[zi] = z;
                    let bx = f.px.start as usize + x as usize;
                    let by = f.py.start as usize + y as usize;
                    let o = by * stride + 3 * bx;
                    buf[o..o + 3].copy_from_slice(&rgb);
                }
            }
        }
    }
}

/// Writes `text` centred in a band of `height` pixels at the top of `area`; returns the rest.
fn title_band<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    text: &str,
    size: u32,
    height: u32,
) -> Result<DrawingArea<DB, plotters::coord::Shift>, DrawingAreaErrorKind<DB::ErrorType>> {
    let (band, rest) = area.split_vertically(height);
    let (w, _) = band.dim_in_pixel();
    let style = TextStyle::from((FONT, size).into_font()).pos(Pos::new(HPos::Center, VPos::Center));
    band.draw(&Text::new(text, (w as i32 / 2, height as i32 / 2), style))?;
    Ok(rest)
}

/// The colour bar beside the panels, as tall as their plot areas, with ticks at 0, 0.25, 0.5,
/// 0.75 and 1 and, if some value is NaN, a grey "no value" swatch below.
fn draw_colorbar<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    frame: &PanelFrame,
    colormap: Colormap,
    any_nan: bool,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (_, by) = area.get_base_pixel();
    let top = frame.py.start - by;
    let bottom = frame.py.end - by;
    let (x0, x1) = (18, 44);
    let rows = (bottom - top).max(2);
    for r in 0..rows {
        let v = 1.0 - r as f32 / (rows - 1) as f32;
        let [cr, cg, cb] = colormap.color(v);
        area.draw(&Rectangle::new(
            [(x0, top + r), (x1, top + r + 1)],
            RGBColor(cr, cg, cb).filled(),
        ))?;
    }
    area.draw(&Rectangle::new(
        [(x0 - 1, top - 1), (x1, bottom)],
        BLACK.stroke_width(1),
    ))?;
    let label = TextStyle::from((FONT, 17).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
    for (v, text) in [
        (1.0, "1 dynamic"),
        (0.75, "0.75"),
        (0.5, "0.5"),
        (0.25, "0.25"),
        (0.0, "0 stable"),
    ] {
        let y = top + ((1.0 - v) * (rows - 1) as f64).round() as i32;
        area.draw(&PathElement::new(
            [(x1, y), (x1 + 6, y)],
            BLACK.stroke_width(1),
        ))?;
        area.draw(&Text::new(text, (x1 + 10, y), label.clone()))?;
    }
    if any_nan {
        let y = bottom + 22;
        let [r, g, b] = NAN_COLOR;
        area.draw(&Rectangle::new(
            [(x0, y - 8), (x1, y + 8)],
            RGBColor(r, g, b).filled(),
        ))?;
        area.draw(&Text::new("no value", (x1 + 10, y), label))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extent_is_padded_and_never_empty() {
        let pts = [[0.0f32, 0.0, 0.0], [10.0, 5.0, 1.0], [f32::NAN, 100.0, 0.0]];
        let vals = [0.0f32; 3];
        let (x0, x1, y0, y1) = extent(&[("a".into(), &pts[..], &vals[..])]);
        assert!((x0 + 0.2).abs() < 1e-9 && (x1 - 10.2).abs() < 1e-9);
        assert!((y0 + 0.2).abs() < 1e-9 && (y1 - 5.2).abs() < 1e-9);
        assert_eq!(
            extent(&[("a".into(), &[][..], &[][..])]),
            (0.0, 1.0, 0.0, 1.0)
        );
        let one = [[3.0f32, 4.0, 0.0]];
        let (x0, x1, _, _) = extent(&[("a".into(), &one[..], &vals[..1])]);
        assert!(x0 < 3.0 && x1 > 3.0);
    }

    #[test]
    fn higher_points_win() {
        let frame = PanelFrame {
            px: 0..10,
            py: 0..10,
            ex: (0.0, 10.0),
            ey: (0.0, 10.0),
        };
        let mut buf = vec![255u8; 3 * 10 * 10];
        // Two points on the same pixel: the higher one (value 1, red) is drawn first.
        let pts = [[5.5f32, 5.5, 2.0], [5.5, 5.5, 1.0]];
        rasterise(
            &mut buf,
            10,
            &frame,
            &pts,
            &[1.0, 0.0],
            Colormap::Stability,
            10_000,
        );
        let o = 3 * (4 * 10 + 5);
        assert_eq!(buf[o..o + 3], crate::stability_color(1.0));
    }
}
