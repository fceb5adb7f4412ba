//! The `export[i]` stages: a session's labels or predictions to a file.

use lts_core::{ModelId, SessionId};
use serde_json::{Value, json};

use super::{Runner, Stage, create_parent, stage_of, stat};
use crate::plans::export::{ExportPlan, ExportWhat, export};

/// `[[export]]` number `.0`.
pub struct ExportStage(pub usize);

impl Stage for ExportStage {
    fn name(&self) -> String {
        format!("export[{}]", self.0)
    }

    /// The parameters, the session's labels, registration and points, the predictions table's
    /// version (for predictions) and the output file.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let e = &r.p.file.export[self.0];
        let records = r.records()?;
        let rec = records
            .iter()
            .find(|s| Some(s.session.as_str()) == e.session.as_deref());
        let what = e.what.unwrap_or_default();
        let predictions = if what == ExportWhat::Prediction {
            Value::from(r.lake.table_version(&lts_lake::schema::PREDICTIONS)?)
        } else {
            Value::Null
        };
        let maps = if what == ExportWhat::Map {
            Value::from(r.lake.table_version(&lts_lake::schema::MAPS)?)
        } else {
            Value::Null
        };
        Ok(json!({
            "params": {
                "session": e.session,
                "what": what,
                "frame": e.frame.unwrap_or_default(),
                "stable_only": e.stable_only,
                "threshold": e.threshold,
                "model_id": e.model_id,
                "layer": e.layer,
            },
            "session": rec.map(|s| json!({
                "label": stage_of(s, "label"),
                "register": stage_of(s, "register"),
                "points_version": s.points_version,
            })),
            "predictions": predictions,
            "maps": maps,
            "out": stat(&e.out),
        }))
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let i = self.0;
        r.whole(self, |r| {
            let e = &r.p.file.export[i];
            create_parent(&e.out)?;
            let plan = ExportPlan {
                site: r.p.site.clone(),
                session: e.session.as_deref().map(SessionId::new).transpose()?,
                out: e.out.clone(),
                frame: e.frame.unwrap_or_default(),
                what: e.what.unwrap_or_default(),
                stable_only: e.stable_only,
                threshold: e.threshold,
                model_id: e.model_id.as_deref().map(ModelId::new).transpose()?,
                layers: e.layer.unwrap_or_default(),
            };
            export(&r.lake, &plan)
                .map_err(|x| x.context(format!("{}: [[export]] {i}", r.p.path.display())))?;
            Ok(format!("wrote {}", e.out.display()))
        })
    }
}
