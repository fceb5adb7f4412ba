//! `lts train`: LTS-NET (or the classifier baseline) on the labelled sessions of the lake.

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressStyle};
use lts_core::{SessionId, SiteId};
use lts_model::dataset::{labelled_sessions, load_session};
use lts_model::model_dir::EpochRecord;
use lts_model::train::{TrainObserver, TrainOptions, train};
use lts_model::{ModelConfig, ModelKind};

use crate::cli::{KindArg, TrainArgs};
use crate::commands::Context;
use crate::progress::new_bar;

/// Progress bars for epochs: loss and submaps per second.
pub struct TrainBars {
    bar: ProgressBar,
    quiet: bool,
}

impl TrainBars {
    /// Bars on stderr unless `quiet`.
    pub fn new(quiet: bool) -> Self {
        let bar = new_bar(quiet);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {prefix} {bar:25} {pos}/{len} batches {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        TrainBars { bar, quiet }
    }
}

impl TrainObserver for TrainBars {
    fn epoch_start(&mut self, epoch: usize, epochs: usize, batches: usize) {
        self.bar.set_prefix(format!("epoch {epoch}/{epochs}"));
        self.bar.set_length(batches as u64);
        self.bar.set_position(0);
    }
    fn batch(&mut self, done: usize, loss: f64, submaps_per_s: f64) {
        self.bar.set_position(done as u64);
        self.bar
            .set_message(format!("loss {loss:.4}, {submaps_per_s:.2} submaps/s"));
    }
    fn epoch_end(&mut self, r: &EpochRecord) {
        let val = match (r.val_auc, r.val_rmse) {
            (Some(a), Some(e)) => format!(", validation AUC {a:.4} RMSE {e:.4}"),
            _ => String::new(),
        };
        let line = format!(
            "epoch {}: loss {:.4}, lr {:.2e}, {:.2} submaps/s, {:.1} s{val}",
            r.epoch, r.loss, r.lr, r.submaps_per_s, r.seconds
        );
        if self.quiet {
            tracing::info!("{line}");
        } else {
            self.bar.println(line);
        }
    }
    fn message(&mut self, text: &str) {
        if !self.quiet {
            self.bar.println(text);
        }
    }
}

impl Drop for TrainBars {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// `SITE/SESSION` parsed.
pub fn parse_map_ref(s: &str) -> anyhow::Result<(SiteId, SessionId)> {
    let (a, b) = s
        .split_once('/')
        .with_context(|| format!("{s}: expected SITE/SESSION"))?;
    Ok((SiteId::new(a)?, SessionId::new(b)?))
}

pub fn run(ctx: &Context, a: TrainArgs) -> anyhow::Result<()> {
    let lake = ctx.open_lake()?;
    let mut cfg = ModelConfig::load(&a.config).with_context(|| format!("--config {}", a.config))?;
    if let Some(e) = a.epochs {
        cfg.train.epochs = e;
    }
    let kind = match a.kind {
        KindArg::Regression => ModelKind::Regression,
        KindArg::Classifier => ModelKind::Classifier,
    };
    let val_refs: Vec<(SiteId, SessionId)> = a
        .validate
        .iter()
        .map(|s| parse_map_ref(s).with_context(|| "--validate".to_string()))
        .collect::<anyhow::Result<_>>()?;
    let mut train_maps = Vec::new();
    for s in &a.site {
        let site = SiteId::new(s).context("--site")?;
        let labelled = labelled_sessions(&lake, &site)?;
        if labelled.is_empty() {
            anyhow::bail!("--site {site}: no labelled session (run lts label --site {site})");
        }
        for session in labelled {
            if !a.sessions.is_empty() && !a.sessions.iter().any(|x| x == session.as_str()) {
                continue;
            }
            if val_refs
                .iter()
                .any(|(vs, vx)| *vs == site && *vx == session)
            {
                continue;
            }
            train_maps.push(load_session(&lake, &site, &session, true)?);
        }
    }
    if train_maps.is_empty() {
        anyhow::bail!(
            "--sessions {}: none of them is a labelled session of the given sites",
            a.sessions.join(",")
        );
    }
    let val_maps = val_refs
        .iter()
        .map(|(site, session)| load_session(&lake, site, session, true))
        .collect::<Result<Vec<_>, _>>()?;
    let points: usize = train_maps.iter().map(|m| m.xyz.len()).sum();
    eprintln!(
        "training {kind} on {} ({} points), validating on {}",
        train_maps
            .iter()
            .map(|m| m.name.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        points,
        if val_maps.is_empty() {
            "nothing".to_string()
        } else {
            val_maps
                .iter()
                .map(|m| m.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        }
    );
    let opts = TrainOptions {
        kind,
        resume: a.resume,
        device: lts_model::device(),
        eval_batch: cfg.train.batch_size.max(4),
        validate_every: a.validate_every,
    };
    let mut bars = TrainBars::new(ctx.quiet);
    let info = train(&cfg, &train_maps, &val_maps, &a.out, &opts, &mut bars)
        .with_context(|| format!("training into {}", a.out.display()))?;
    drop(bars);
    println!(
        "trained {} for {} epochs ({:.0} s, {} parameters): best epoch {}, training AUC {:.4}, RMSE {:.4}, threshold {:.3}",
        info.kind,
        info.epochs,
        info.train_seconds,
        info.parameters,
        info.best_epoch,
        info.train_auc.unwrap_or(f64::NAN),
        info.train_rmse.unwrap_or(f64::NAN),
        info.threshold
    );
    println!("model: {}", a.out.display());
    Ok(())
}
