//! Train: LTS-NET (or the classifier baseline) on the labelled sessions of the lake.

use std::path::PathBuf;

use anyhow::Context as _;
use lts_core::{Progress, SessionId, SiteId};
use lts_lake::Lake;
use lts_model::dataset::{labelled_sessions, load_session};
use lts_model::model_dir::ModelInfo;
use lts_model::train::TrainOptions;
use lts_model::{ModelConfig, ModelKind};

/// What to train on, and how.
#[derive(Debug, Clone)]
pub struct TrainPlan {
    /// Sites to train on: every labelled session of each (see `sessions`).
    pub sites: Vec<SiteId>,
    /// Only these sessions (looked up in every site); empty: all.
    pub sessions: Vec<String>,
    /// Held-out maps for validation and model selection.
    pub validate: Vec<(SiteId, SessionId)>,
    /// The model folder.
    pub out: PathBuf,
    /// Regression (LTS-NET) or the classifier.
    pub kind: ModelKind,
    /// The network and its training settings (epochs included).
    pub config: ModelConfig,
    /// Continue from the folder's last checkpoint.
    pub resume: bool,
    /// Validate every this many epochs.
    pub validate_every: usize,
}

/// What a training run did.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// The model as written to `model.json`.
    pub info: ModelInfo,
    /// The maps trained on, by name.
    pub trained_on: Vec<String>,
    /// Their points in all.
    pub points: usize,
    /// The validation maps, by name.
    pub validated_on: Vec<String>,
}

/// `SITE/SESSION` parsed.
pub fn parse_map_ref(s: &str) -> anyhow::Result<(SiteId, SessionId)> {
    let (a, b) = s
        .split_once('/')
        .with_context(|| format!("{s}: expected SITE/SESSION"))?;
    Ok((SiteId::new(a)?, SessionId::new(b)?))
}

/// Loads the plan's maps and trains into `plan.out`; `progress` gets a phase per epoch and a
/// line per epoch.
pub fn train(
    lake: &Lake,
    plan: &TrainPlan,
    progress: &dyn Progress,
) -> anyhow::Result<TrainReport> {
    let mut train_maps = Vec::new();
    for site in &plan.sites {
        let labelled = labelled_sessions(lake, site)?;
        if labelled.is_empty() {
            anyhow::bail!("site {site}: no labelled session (run lts label --site {site})");
        }
        for session in labelled {
            if !plan.sessions.is_empty() && !plan.sessions.iter().any(|x| x == session.as_str()) {
                continue;
            }
            if plan
                .validate
                .iter()
                .any(|(vs, vx)| vs == site && *vx == session)
            {
                continue;
            }
            train_maps.push(load_session(lake, site, &session, true)?);
        }
    }
    if train_maps.is_empty() {
        anyhow::bail!(
            "sessions {}: none of them is a labelled session of the given sites",
            plan.sessions.join(",")
        );
    }
    let val_maps = plan
        .validate
        .iter()
        .map(|(site, session)| load_session(lake, site, session, true))
        .collect::<Result<Vec<_>, _>>()?;
    let names = |maps: &[lts_model::data::MapInput]| -> Vec<String> {
        maps.iter().map(|m| m.name.clone()).collect()
    };
    let points: usize = train_maps.iter().map(|m| m.xyz.len()).sum();
    let (trained_on, validated_on) = (names(&train_maps), names(&val_maps));
    progress.line(&format!(
        "training {} on {} ({} points), validating on {}",
        plan.kind,
        trained_on.join(", "),
        points,
        if validated_on.is_empty() {
            "nothing".to_string()
        } else {
            validated_on.join(", ")
        }
    ));
    let opts = TrainOptions {
        kind: plan.kind,
        resume: plan.resume,
        device: lts_model::device(),
        eval_batch: plan.config.train.batch_size.max(4),
        validate_every: plan.validate_every,
    };
    let info = lts_model::train::train(
        &plan.config,
        &train_maps,
        &val_maps,
        &plan.out,
        &opts,
        progress,
    )
    .with_context(|| format!("training into {}", plan.out.display()));
    progress.finish();
    Ok(TrainReport {
        info: info?,
        trained_on,
        points,
        validated_on,
    })
}
