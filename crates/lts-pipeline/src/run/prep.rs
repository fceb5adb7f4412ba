//! The `prep` stage: ground, outliers and normals of every session not yet prepared with the
//! pipeline's parameters.

use serde_json::{Value, json};

use super::{Runner, Stage, list, say, stage_of};
use crate::plans::prep::{PrepPlan, prep};

/// `[prep]`.
pub struct PrepStage;

impl Stage for PrepStage {
    fn name(&self) -> String {
        "prep".into()
    }

    /// The parameters, and every session's points version and prep record.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let sessions = r.per_session(
            |s| json!({"points_version": s.points_version, "prep": stage_of(s, "prep")}),
        )?;
        Ok(json!({
            "params": serde_json::to_value(&r.p.prep_config).unwrap_or(Value::Null),
            "sessions": sessions,
        }))
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        r.whole(self, |r| {
            let p = r.p;
            if r.records()?.is_empty() {
                return Err(r.err(
                    "prep",
                    format!("site {} has no session in {}", p.site, r.lake_location),
                ));
            }
            let plan = PrepPlan {
                site: p.site.clone(),
                session: None,
                force: false,
                config: p.prep_config.clone(),
            };
            let run = prep(&r.lake, &plan, &lts_core::NoProgress)?;
            let mut did = Vec::new();
            for rep in &run.prepared {
                say!(r, "  {}", crate::plans::prep::session_line(&p.site, rep))?;
                did.push(rep.session.to_string());
            }
            let rest = run.up_to_date;
            Ok(match (did.is_empty(), rest) {
                (true, _) => format!("all {rest} sessions already prepared with these parameters"),
                (false, 0) => format!("prepared {}", list(&did)),
                (false, n) => format!(
                    "prepared {}; {n} sessions already prepared with these parameters",
                    list(&did)
                ),
            })
        })
    }
}
