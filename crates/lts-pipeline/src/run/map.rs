//! The `map` stage: the site's long-term map, updated when its labels changed.

use lts_map::MapSource;
use serde_json::{Value, json};

use super::{Runner, Stage};
use crate::plans::map::{MapPlan, map, summary};

/// `[map]`.
pub struct MapStage;

impl Stage for MapStage {
    fn name(&self) -> String {
        "map".into()
    }

    /// The parameters, the labels table's and the maps table's versions.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let params = r.p.file.map.unwrap_or_default().params();
        Ok(json!({
            "params": serde_json::to_value(params).unwrap_or(Value::Null),
            "labels": r.lake.table_version(&lts_lake::schema::LABELS)?,
            "maps": r.lake.table_version(&lts_lake::schema::MAPS)?,
        }))
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        r.whole(self, |r| {
            let plan = MapPlan {
                site: r.p.site.clone(),
                source: MapSource::Labels,
                params: r.p.file.map.unwrap_or_default().params(),
                force: false,
            };
            let rep = map(&r.lake, &plan, r.progress)?;
            Ok(summary(&plan.site, &rep))
        })
    }
}
