//! Map: the site's long-term map, built or updated from its labels (or a model's predictions).

use lts_core::{MapLayer, Progress, SiteId};
use lts_lake::Lake;
use lts_map::{MapParams, MapReport, MapSource, map_site};

/// How to build a site's map.
#[derive(Debug, Clone)]
pub struct MapPlan {
    /// The site.
    pub site: SiteId,
    /// Labels, or a model's predictions.
    pub source: MapSource,
    /// Voxel, threshold, sessions needed.
    pub params: MapParams,
    /// Rebuild even when the inputs did not change.
    pub force: bool,
}

/// Builds or updates the map (one commit, none when it is up to date).
pub fn map(lake: &Lake, plan: &MapPlan, progress: &dyn Progress) -> anyhow::Result<MapReport> {
    Ok(map_site(
        lake,
        &plan.site,
        &plan.source,
        &plan.params,
        plan.force,
        progress,
    )?)
}

/// One line on a map run.
pub fn summary(site: &SiteId, rep: &MapReport) -> String {
    let pct = |n: usize| 100.0 * n as f64 / rep.voxels.max(1) as f64;
    format!(
        "map of {site}{}: {} voxels from {} sessions ({}), {} long-term stable ({:.1} %), {} latest ({:.1} %); maps table version {}{}",
        if rep.up_to_date { " up to date" } else { "" },
        rep.voxels,
        rep.sessions.len(),
        rep.source,
        rep.stable,
        pct(rep.stable),
        rep.latest,
        pct(rep.latest),
        rep.maps_version,
        if rep.up_to_date {
            String::new()
        } else {
            format!(", {} points fused in {:.2} s", rep.points, rep.seconds)
        }
    )
}

/// Which voxels of the map an export or a view takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapLayers {
    /// The long-term stable layer only (for localisation).
    #[default]
    Stable,
    /// Both layers: the stable structure and the latest state of the rest.
    All,
}

impl MapLayers {
    /// Whether a voxel of `layer` is taken.
    pub fn takes(self, layer: MapLayer) -> bool {
        self == MapLayers::All || layer == MapLayer::Stable
    }
}

impl std::str::FromStr for MapLayers {
    type Err = String;

    /// `stable` or `all`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "stable" => Ok(MapLayers::Stable),
            "all" => Ok(MapLayers::All),
            _ => Err(format!("{s:?}: want stable or all")),
        }
    }
}
