//! A top-down picture of the sessions with the viewer's colouring, for places where the viewer
//! cannot run (a README, a headless machine).
//!
//! One panel per session shown, on one extent (reference frame, x right, y up, metres), drawn by
//! [`lts_report::topdown_figure`] with the label colormap of
//! [`lts_report::colormap::stability_color`]: each kept (off-ground, non-outlier) point coloured
//! by its label, the highest point on top; the points of a session without labels in the
//! colormap's grey for "no value" ([`lts_report::NAN_COLOR`]). The ground is left out: seen from
//! above it would cover the picture (the viewer has it as its own entity).

use std::path::Path;

use lts_report::colormap::Colormap;

use crate::VizError;
use crate::load::{LayerKind, SiteData};

/// Panels of one session: (title, points, values).
type Panels = Vec<(String, Vec<[f32; 3]>, Vec<f32>)>;

/// The panels of [`topdown_png`]: per session shown, its title and its points with their values
/// (labels; NaN for points without labels, and for the ground when `with_ground`).
pub fn topdown_panels(data: &SiteData, with_ground: bool) -> Panels {
    data.sessions
        .iter()
        .map(|s| {
            let mut xyz = Vec::new();
            let mut values = Vec::new();
            // The ground first, so that a point above it wins a tie.
            let order = [LayerKind::Ground, LayerKind::Points, LayerKind::Labels];
            for kind in order {
                if kind == LayerKind::Ground && !with_ground {
                    continue;
                }
                for l in s.layers.iter().filter(|l| l.kind == kind) {
                    xyz.extend_from_slice(&l.xyz);
                    match &l.values {
                        Some(v) => values.extend_from_slice(v),
                        None => values.extend(std::iter::repeat_n(f32::NAN, l.xyz.len())),
                    }
                }
            }
            let labelled = s.layers.iter().any(|l| l.kind == LayerKind::Labels);
            let title = format!(
                "{} ({}){}",
                s.id,
                s.recorded_at.format("%Y-%m-%d"),
                if labelled { "" } else { ", no labels" }
            );
            (title, xyz, values)
        })
        .collect()
}

/// Writes the top-down figure of the sessions shown in `data` to `path` (PNG, atomically).
pub fn topdown_png(data: &SiteData, path: &Path) -> Result<(), VizError> {
    let panels = topdown_panels(data, false);
    if panels.iter().all(|(_, p, _)| p.is_empty()) {
        return Err(VizError::Invalid(format!(
            "{}: site {} has no point to draw",
            path.display(),
            data.site
        )));
    }
    let borrowed: Vec<lts_report::Panel<'_>> = panels
        .iter()
        .map(|(t, p, v)| (t.clone(), p.as_slice(), v.as_slice()))
        .collect();
    let title = format!(
        "site {}: labels of the off-ground points, 0 long-term stable .. 1 dynamic",
        data.site
    );
    lts_report::topdown_figure(path, &title, &borrowed, Colormap::Stability)?;
    Ok(())
}
