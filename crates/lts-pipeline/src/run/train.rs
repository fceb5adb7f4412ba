//! The `train` stage: a model trained on the site's labelled sessions.

use lts_core::SessionId;
use lts_model::{ModelConfig, ModelKind};
use serde_json::{Value, json};

use super::{Runner, Stage, list, sha_of, stage_of};
use crate::plans::train::{TrainPlan, train};

/// `[train]`.
pub struct TrainStage;

/// The `[train] config` as named in the file (a built-in name or an absolute path).
fn config_spec(r: &Runner<'_>) -> String {
    r.p.train_config
        .as_ref()
        .map_or("paper".to_owned(), |c| c.spec.clone())
}

impl Stage for TrainStage {
    fn name(&self) -> String {
        "train".into()
    }

    /// The parameters, the label records of the sessions it trains and validates on, and the
    /// weights it wrote.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let Some(t) = &r.p.file.train else {
            return Ok(Value::Null);
        };
        let cfg = ModelConfig::load(&config_spec(r)).map_err(|e| r.err("train.config", e))?;
        let labels: serde_json::Map<String, Value> = r
            .records()?
            .iter()
            .filter(|s| {
                let id = s.session.as_str();
                let trained = if t.sessions.is_empty() {
                    s.stages.contains_key("label")
                } else {
                    t.sessions.iter().any(|x| x == id)
                };
                trained || t.validate.iter().any(|x| x == id)
            })
            .map(|s| (s.session.to_string(), stage_of(s, "label")))
            .collect();
        Ok(json!({
            "params": {
                "kind": t.kind.unwrap_or(ModelKind::Regression),
                "config": cfg,
                "epochs": t.epochs,
                "sessions": t.sessions,
                "validate": t.validate,
                "validate_every": t.validate_every,
                "out": t.out.display().to_string(),
            },
            "labels": labels,
            "model": sha_of(&t.out.join(lts_model::model_dir::WEIGHTS)),
        }))
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let p = r.p;
        let Some(t) = &p.file.train else {
            return Ok(());
        };
        r.whole(self, |r| {
            let site = r.p.site.clone();
            let mut config =
                ModelConfig::load(&config_spec(r)).map_err(|e| r.err("train.config", e))?;
            if let Some(e) = t.epochs {
                config.train.epochs = e;
            }
            let validate = t
                .validate
                .iter()
                .map(|s| Ok((site.clone(), SessionId::new(s)?)))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let plan = TrainPlan {
                sites: vec![site],
                sessions: t.sessions.clone(),
                validate,
                out: t.out.clone(),
                kind: t.kind.unwrap_or(ModelKind::Regression),
                config,
                resume: false,
                validate_every: t.validate_every.unwrap_or(1),
            };
            let rep = train(&r.lake, &plan, r.progress)
                .map_err(|e| e.context(format!("{}: [train]", r.p.path.display())))?;
            let i = &rep.info;
            Ok(format!(
                "trained {} on {} for {} epochs into {}: training AUC {:.4}, threshold {:.3}",
                i.kind,
                list(&i.trained_on),
                i.epochs,
                t.out.display(),
                i.train_auc.unwrap_or(f64::NAN),
                i.threshold
            ))
        })
    }
}
