//! The `label` stage: the site's stability labels, incrementally.

use serde_json::{Value, json};

use super::{Runner, Stage, prepared_version, say, stage_of};
use crate::plans::label::{LabelPlan, describe_decay, label, resolve_params, summary};

/// `[label]`.
pub struct LabelStage;

fn lambda(r: &Runner<'_>) -> Option<f32> {
    r.p.file.label.as_ref().and_then(|l| l.lambda)
}

impl Stage for LabelStage {
    fn name(&self) -> String {
        "label".into()
    }

    /// The parameters, and every session's points, prep, registration and labels.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let sessions = r.per_session(|s| {
            json!({
                "points_version": s.points_version,
                "prepared": prepared_version(s),
                "register": stage_of(s, "register"),
                "label": stage_of(s, "label"),
            })
        })?;
        Ok(json!({
            "params": serde_json::to_value(resolve_params(&r.lake, &r.p.site, lambda(r))?.0)
                .unwrap_or(Value::Null),
            "sessions": sessions,
        }))
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        r.whole(self, |r| {
            let (params, decay) = resolve_params(&r.lake, &r.p.site, lambda(r))?;
            let plan = LabelPlan {
                site: r.p.site.clone(),
                params,
                decay,
                full: false,
                tiles: Default::default(),
            };
            let rep = label(&r.lake, &plan, &lts_core::NoProgress)?;
            for (s, n) in rep.sessions.iter().zip(&rep.points) {
                say!(r, "  labelled {}/{s}: {n} points", plan.site)?;
            }
            let decay = describe_decay(plan.params.lambda, &plan.decay);
            Ok(summary(&rep, &decay, None))
        })
    }
}
