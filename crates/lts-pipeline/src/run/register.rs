//! The `register` stage: every prepared session aligned to the reference session.

use lts_core::SessionId;
use serde_json::{Value, json};

use super::{Runner, Stage, list, prepared_version, say, stage_of};
use crate::plans::register::{RegisterPlan, RegisterRun, register};

/// `[register]`.
pub struct RegisterStage;

fn reference(r: &Runner<'_>) -> Option<SessionId> {
    r.p.file
        .register
        .as_ref()
        .and_then(|g| g.reference.as_deref())
        .and_then(|s| SessionId::new(s).ok())
}

impl Stage for RegisterStage {
    fn name(&self) -> String {
        "register".into()
    }

    /// The reference and parameters, and every session's ingest time, prep and registration.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let sessions = r.per_session(|s| {
            json!({
                "ingested_at": s.ingested_at.to_rfc3339(),
                "prepared": prepared_version(s),
                "register": stage_of(s, "register"),
            })
        })?;
        Ok(json!({
            "params": {
                "reference": reference(r).map(|g| g.to_string()),
                "config": serde_json::to_value(&r.p.register_config).unwrap_or(Value::Null),
            },
            "sessions": sessions,
        }))
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        r.whole(self, |r| {
            let plan = RegisterPlan {
                site: r.p.site.clone(),
                reference: reference(r),
                config: r.p.register_config.clone(),
                force: false,
            };
            let run = register(&r.lake, &plan)?;
            let mut did = Vec::new();
            for s in run.sessions.iter().filter(|s| !s.kept) {
                let line = RegisterRun::line(&plan.site, s, false);
                say!(r, "  registered {line}")?;
                if s.stage.converged {
                    did.push(s.session.to_string());
                }
            }
            let failed = run.failed();
            if !failed.is_empty() && run.sessions.len() - failed.len() < 2 {
                return Err(r.err(
                    "register",
                    format!(
                        "no session could be registered to the reference (failed: {})",
                        failed.join(", ")
                    ),
                ));
            }
            let kept = run
                .sessions
                .iter()
                .filter(|s| s.kept && s.stage.converged)
                .count();
            let summary = match (did.is_empty(), kept) {
                (true, n) => format!("all {n} registrations up to date"),
                (false, 0) => format!("registered {}", list(&did)),
                (false, n) => format!("registered {}; {n} registrations unchanged", list(&did)),
            };
            Ok(if failed.is_empty() {
                summary
            } else {
                format!(
                    "{summary}; not registered (left out of the labels): {}",
                    failed.join(", ")
                )
            })
        })
    }
}
