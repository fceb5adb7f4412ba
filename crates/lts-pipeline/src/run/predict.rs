//! The `predict` stage: the pipeline's model scores every prepared, registered session (or
//! the ones named) into the predictions table, recorded session by session.

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::Context as _;
use lts_core::SessionId;
use lts_lake::SessionRecord;
use lts_lake::stages::RegisterStage;
use serde_json::{Value, json};

use super::{Runner, Stage, list, prepared_version, sha_of, stage_of};
use crate::plans::predict::{PredictInput, PredictPlan, model_id, predict};
use crate::spec::SessionsSpec;

/// `[predict]`.
pub struct PredictStage;

impl Stage for PredictStage {
    fn name(&self) -> String {
        "predict".into()
    }

    /// The model's files and every session's points, prep and registration.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let Some(spec) = &r.p.file.predict else {
            return Ok(Value::Null);
        };
        let model = spec.model.as_ref().map(|m| {
            json!({
                "weights": sha_of(&m.join(lts_model::model_dir::WEIGHTS)),
                "info": sha_of(&m.join(lts_model::model_dir::INFO)),
            })
        });
        let sessions = r.per_session(|s| {
            json!({
                "points_version": s.points_version,
                "prepared": prepared_version(s),
                "register": stage_of(s, "register"),
            })
        })?;
        Ok(json!({"model": model, "sessions": sessions}))
    }

    /// Decides session by session: a session scored with this model on the same inputs, whose
    /// predictions are in the lake, is left alone.
    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let p = r.p;
        let name = "predict";
        let started = Instant::now();
        let Some(spec) = &p.file.predict else {
            return Ok(());
        };
        let model_dir = spec
            .model
            .clone()
            .ok_or_else(|| r.err("predict.model", "missing"))?;
        let records = r.records()?;
        let selected: Vec<&SessionRecord> = match &spec.sessions {
            Some(SessionsSpec::List(ids)) => {
                let mut v = Vec::new();
                for id in ids {
                    match records.iter().find(|r| r.session.as_str() == id) {
                        Some(r) => v.push(r),
                        None if r.opts.dry_run && r.pending.is_some() => {}
                        None => {
                            return Err(r.err(
                                "predict.sessions",
                                format!("{id}: not a session of site {}", p.site),
                            ));
                        }
                    }
                }
                v
            }
            _ => records
                .iter()
                .filter(|r| {
                    r.stages.contains_key("prep")
                        && r.stage::<RegisterStage>("register")
                            .is_some_and(|g| g.converged)
                })
                .collect(),
        };
        // The id from the folder's name as written (the folder may not exist yet in a dry run).
        let id_name = spec.model_id.clone().unwrap_or_else(|| {
            model_dir
                .file_name()
                .map_or("model".to_owned(), |n| n.to_string_lossy().into_owned())
        });
        let model_id =
            model_id(&model_dir, Some(&id_name)).map_err(|e| r.err("predict.model_id", e))?;
        let mut model = json!({
            "weights": sha_of(&model_dir.join(lts_model::model_dir::WEIGHTS)),
            "info": sha_of(&model_dir.join(lts_model::model_dir::INFO)),
            "id": model_id.to_string(),
            "batch": spec.batch.unwrap_or(8),
        });
        // Only when given, so that pipelines written before the setting keep their fingerprints.
        if let Some(r) = spec.rotations {
            model["rotations"] = json!(r);
        }
        if let Some(s) = spec.scoring {
            model["scoring"] = json!(s.as_str());
        }
        let old_items = r.old_items(name);
        let mut items = BTreeMap::new();
        let mut todo: Vec<(SessionId, Value, String)> = Vec::new();
        for rec in &selected {
            let stored = r
                .lake
                .prediction_models(&p.site, &rec.session)?
                .contains(&model_id);
            let item = json!({
                "model": model,
                "points_version": rec.points_version,
                "prepared": prepared_version(rec),
                "register": stage_of(rec, "register"),
            });
            let id = rec.session.to_string();
            match old_items.get(&id) {
                Some(o) if *o == item && stored => {
                    items.insert(id, item);
                }
                o => {
                    let why = match o {
                        None => "not scored by this pipeline yet".to_owned(),
                        Some(_) if !stored => "its predictions are not in the lake".to_owned(),
                        Some(o) if o["model"] != model => "the model changed".to_owned(),
                        Some(_) => "its points or registration changed".to_owned(),
                    };
                    todo.push((rec.session.clone(), item, why));
                }
            }
        }
        let up_to_date = items.len();
        if todo.is_empty() {
            let why = format!("{up_to_date} sessions scored with this model, inputs unchanged");
            r.skipped(name, &why)?;
            return Ok(());
        }
        let mut whys: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for (s, _, w) in &todo {
            whys.entry(w.clone()).or_default().push(s.to_string());
        }
        let why = whys
            .iter()
            .map(|(w, s)| format!("{}: {w}", list(s)))
            .collect::<Vec<_>>()
            .join("; ");
        if !r.begin(name, &why)? {
            return Ok(());
        }
        let mut did = Vec::new();
        for (session, item, _) in todo {
            let plan = PredictPlan {
                model: model_dir.clone(),
                ensemble: Vec::new(),
                input: PredictInput::Session {
                    site: p.site.clone(),
                    session: session.clone(),
                },
                out: None,
                model_id: Some(model_id.to_string()),
                batch: spec.batch.unwrap_or(8),
                rotations: spec.rotations.map(|n| n as usize),
                scoring: spec.scoring,
            };
            predict(&r.lake, &plan, r.progress)
                .with_context(|| format!("{}: [predict] session {session}", p.path.display()))?;
            did.push(session.to_string());
            items.insert(session.to_string(), item);
            let partial = json!({"sessions": items.clone()});
            r.record(name, partial, items.clone(), "interrupted")?;
        }
        let mut summary = format!("scored {} with model {model_id}", list(&did));
        if up_to_date > 0 {
            summary.push_str(&format!("; {up_to_date} sessions up to date"));
        }
        let inputs = json!({"sessions": items.clone()});
        r.record(name, inputs, items, &summary)?;
        r.done(name, &summary, started)?;
        Ok(())
    }
}
