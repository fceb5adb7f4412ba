//! Label: the stability labels of every registered session of a site, incrementally.

use lts_core::SiteId;
use lts_label::labels::LabelParams;
use lts_label::stage::{LabelReport, label_site_tiled};
use lts_label::tiled::TileOptions;
use lts_lake::Lake;

/// How to label a site.
#[derive(Debug, Clone)]
pub struct LabelPlan {
    /// The site.
    pub site: SiteId,
    /// Decay, distance cap and the rest.
    pub params: LabelParams,
    /// Recompute every label instead of only the new work (same result, bit for bit).
    pub full: bool,
    /// The tiles the site is labelled in (the result does not depend on them; memory does).
    pub tiles: TileOptions,
}

/// The label parameters for a decay `lambda` (per metre), else the defaults: the distance cap
/// follows lambda (where the label is within 1e-4 of 1).
pub fn label_params(lambda: Option<f32>) -> LabelParams {
    let mut params = LabelParams::default();
    if let Some(l) = lambda {
        params.lambda = l;
        params.max_distance_m = LabelParams::cap_for(l, 1e-4);
    }
    params
}

/// Labels the site (one commit), tile by tile, reporting to `progress`.
pub fn label(
    lake: &Lake,
    plan: &LabelPlan,
    progress: &dyn lts_core::Progress,
) -> anyhow::Result<LabelReport> {
    plan.params.validate()?;
    Ok(label_site_tiled(
        lake,
        &plan.site,
        &plan.params,
        plan.full,
        &plan.tiles,
        progress,
    )?)
}

/// One line on a labelling run: mode, sessions, lambda, the time when given, the sessions it
/// added, the tiles, the labels table version.
pub fn summary(rep: &LabelReport, lambda: f32, seconds: Option<f64>) -> String {
    format!(
        "{} labelling of {} sessions (lambda {}){}{}{}; labels table version {}",
        rep.mode,
        rep.sessions.len(),
        lambda,
        seconds.map_or(String::new(), |s| format!(" in {s:.2} s")),
        if rep.added.is_empty() {
            String::new()
        } else {
            format!(
                ", added {}",
                rep.added
                    .iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        },
        rep.tiles.map_or(String::new(), |t| format!(
            ", {} tiles of {} m (at most {} points at once)",
            t.tiles, t.tile_size_m, t.most_tile_points
        )),
        rep.labels_version
    )
}
