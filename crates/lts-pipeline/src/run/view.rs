//! The `view` stage: a Rerun recording of the site (and a top-down picture).

use lts_core::SessionId;
use lts_viz::Target;
use serde_json::{Value, json};

use super::{Runner, Stage, create_parent, stat};
use crate::plans::view::{ViewPlan, view};

/// `[view]`.
pub struct ViewStage;

impl Stage for ViewStage {
    fn name(&self) -> String {
        "view".into()
    }

    /// The parameters, every session's points and stage records, the predictions table's
    /// version and the output files.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let Some(v) = &r.p.file.view else {
            return Ok(Value::Null);
        };
        let sessions =
            r.per_session(|s| json!({"points_version": s.points_version, "stages": s.stages}))?;
        Ok(json!({
            "params": {
                "session": v.session,
                "max_points": v.max_points,
                "full": v.full,
                "tile_size": v.tile_size,
            },
            "sessions": sessions,
            "predictions": r.lake.table_version(&lts_lake::schema::PREDICTIONS)?,
            "out": stat(&v.save),
            "png": v.png.as_deref().map(stat),
        }))
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let p = r.p;
        let Some(v) = &p.file.view else {
            return Ok(());
        };
        r.whole(self, |r| {
            for f in std::iter::once(&v.save).chain(v.png.as_ref()) {
                create_parent(f)?;
            }
            let plan = ViewPlan {
                site: p.site.clone(),
                session: v.session.as_deref().map(SessionId::new).transpose()?,
                target: Some(Target::Save(v.save.clone())),
                max_points: (!v.full).then_some(v.max_points.unwrap_or(500_000)),
                tile_size: v.tile_size.unwrap_or(10.0),
                png: v.png.clone(),
            };
            let rep = view(&r.lake, &plan)
                .map_err(|e| e.context(format!("{}: [view]", p.path.display())))?;
            for w in &rep.warnings {
                tracing::warn!("{w}");
            }
            Ok(format!("wrote {}", v.save.display()))
        })
    }
}
