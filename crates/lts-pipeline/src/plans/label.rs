//! Label: the stability labels of every registered session of a site, incrementally.

use lts_core::SiteId;
use lts_label::decay::DecaySource;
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
    /// Where the decay came from (given, or the reference session's spacing).
    pub decay: DecaySource,
    /// Recompute every label instead of only the new work (same result, bit for bit).
    pub full: bool,
    /// The tiles the site is labelled in (the result does not depend on them; memory does).
    pub tiles: TileOptions,
}

/// The label parameters of `site`: the decay `lambda` when given, else chosen from the spacing
/// of the site's reference session ([`lts_label::decay`]); the distance cap follows the decay
/// (where the label is within 1e-4 of 1). Refused when the decay is not finite and positive.
pub fn resolve_params(
    lake: &Lake,
    site: &SiteId,
    lambda: Option<f32>,
) -> anyhow::Result<(LabelParams, DecaySource)> {
    let (params, decay) = lts_label::decay::site_params(lake, site, lambda)?;
    params.validate()?;
    Ok((params, decay))
}

/// The decay as the summaries print it: as given, or with where it was chosen from.
pub fn describe_decay(lambda: f32, decay: &DecaySource) -> String {
    match decay {
        DecaySource::Given => format!("lambda {lambda}"),
        other => format!("lambda {lambda:.2}, {other}"),
    }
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

/// One line on a labelling run: mode, sessions, the decay (see [`describe_decay`]), the time
/// when given, the sessions it added, the tiles, the labels table version.
pub fn summary(rep: &LabelReport, decay: &str, seconds: Option<f64>) -> String {
    format!(
        "{} labelling of {} sessions ({}){}{}{}; labels table version {}",
        rep.mode,
        rep.sessions.len(),
        decay,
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
            ", {} tiles of {} m (at most {} points of a tile and {} of a session read at once)",
            t.tiles, t.tile_size_m, t.most_tile_points, t.most_chunk_points
        )),
        rep.labels_version
    )
}
