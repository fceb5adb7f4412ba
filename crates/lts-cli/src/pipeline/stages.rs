//! The stages of a pipeline: for each, the fingerprint of its inputs (parameters as JSON and
//! the lake state it reads and writes) and the function that runs it through the library.
//!
//! A stage is skipped when its fingerprint equals the one recorded when it last completed. The
//! fingerprint is taken again after the stage ran and stored, so a later run compares against
//! the lake as the stage left it: whoever changes its inputs (a new session, a replaced
//! recording, other parameters, a hand-run `lts prep --force`) makes it run again. Ingest and
//! predict work, and record, session by session.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use lts_core::SessionId;
use lts_label::labels::LabelParams;
use lts_lake::stages::{PrepStage, RegisterStage};
use lts_lake::{Lake, SessionRecord};
use lts_prep::stage::{needs_prep, prep_session, register_site};
use serde_json::{Value, json};

use super::spec::{FrameSpec, KindSpec, Pipeline, SessionsSpec, WhatSpec};
use super::state::{RunState, StageRecord, why_changed};
use crate::cli::{
    ExportArgs, ExportFrame, ExportWhat, HistoryArgs, IngestArgs, KindArg, PredictArgs,
    TableFormat, TrainArgs, ViewArgs,
};
use crate::commands::Context;

mod protocol;

/// `lts run` flags.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunOptions {
    /// Ignore the state file: every stage checks the lake again.
    pub force: bool,
    /// Only say what would run.
    pub dry_run: bool,
}

/// What one stage did.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Stage name (`ingest`, `export[0]`...).
    pub stage: String,
    /// Whether it did work (or, with --dry-run, would).
    pub ran: bool,
}

/// Runs the stages of a pipeline in order.
pub struct Runner<'a> {
    ctx: Context,
    lake: Lake,
    p: &'a Pipeline,
    /// The state as loaded (empty with --force): what "unchanged" compares against.
    old: RunState,
    /// The state as it is being rewritten.
    state: RunState,
    state_path: PathBuf,
    opts: RunOptions,
    /// With --dry-run: the first stage that would run (later stages may then see other inputs).
    pending: Option<String>,
    /// Every stage's outcome, in order.
    pub outcomes: Vec<Outcome>,
}

enum Decision {
    UpToDate(String),
    Run(String),
}

/// Size and modification time of a file, or null when it is missing.
fn stat(path: &Path) -> Value {
    match std::fs::metadata(path) {
        Ok(m) => {
            let mtime = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_nanos() as u64);
            json!({"path": path.display().to_string(), "size": m.len(), "mtime_ns": mtime})
        }
        Err(_) => Value::Null,
    }
}

fn sha_of(path: &Path) -> Value {
    lts_lake::hash::sha256_file(path).map_or(Value::Null, Value::from)
}

fn now() -> String {
    chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true)
}

fn list(ids: &[String]) -> String {
    if ids.len() <= 6 {
        ids.join(", ")
    } else {
        format!("{}, ... ({} in all)", ids[..4].join(", "), ids.len())
    }
}

fn stage_of(r: &SessionRecord, name: &str) -> Value {
    r.stages.get(name).cloned().unwrap_or(Value::Null)
}

fn prepared_version(r: &SessionRecord) -> Value {
    r.stage::<PrepStage>("prep")
        .map_or(Value::Null, |p| Value::from(p.prepared_version))
}

impl<'a> Runner<'a> {
    /// Opens the lake (the pipeline's, else `--lake`) and the state.
    pub fn new(ctx: &Context, p: &'a Pipeline, opts: RunOptions) -> anyhow::Result<Runner<'a>> {
        let ctx = Context {
            lake: p.lake.clone().unwrap_or_else(|| ctx.lake.clone()),
            quiet: ctx.quiet,
        };
        let lake = ctx.open_lake()?;
        let state_path = super::state::state_path(&lake, &p.dir, &p.name);
        let loaded = RunState::load(&state_path);
        let old = if opts.force {
            RunState::default()
        } else {
            loaded.clone()
        };
        Ok(Runner {
            ctx,
            lake,
            p,
            state: if opts.force {
                RunState::default()
            } else {
                loaded
            },
            old,
            state_path,
            opts,
            pending: None,
            outcomes: Vec::new(),
        })
    }

    /// The state file.
    pub fn state_path(&self) -> &Path {
        &self.state_path
    }

    /// The lake's location.
    pub fn lake_location(&self) -> &str {
        &self.ctx.lake
    }

    /// Runs every stage the pipeline has, in the fixed order.
    pub fn run_all(&mut self) -> anyhow::Result<()> {
        let p = self.p;
        if let Some(proto) = &p.protocol {
            return self.protocol(proto);
        }
        if p.file.ingest.is_some() {
            self.ingest()?;
        }
        if p.file.prep.is_some() {
            self.prep()?;
        }
        if p.file.register.is_some() {
            self.register()?;
        }
        if p.file.label.is_some() {
            self.label()?;
        }
        if p.file.train.is_some() {
            self.train()?;
        }
        if p.file.predict.is_some() {
            self.predict()?;
        }
        for i in 0..p.file.export.len() {
            self.export(i)?;
        }
        if p.file.history.is_some() {
            self.history()?;
        }
        if p.file.view.is_some() {
            self.view()?;
        }
        Ok(())
    }

    fn err(&self, key: &str, msg: impl std::fmt::Display) -> anyhow::Error {
        anyhow::anyhow!("{}: {key}: {msg}", self.p.path.display())
    }

    fn records(&self) -> anyhow::Result<Vec<SessionRecord>> {
        Ok(self.lake.sessions(Some(&self.p.site))?)
    }

    fn decide(&self, name: &str, inputs: &Value) -> Decision {
        match self.old.stages.get(name) {
            Some(r) if r.inputs == *inputs => Decision::UpToDate(format!(
                "inputs unchanged since it last ran at {}",
                r.done_at
            )),
            r => Decision::Run(why_changed(r.map(|r| &r.inputs), inputs)),
        }
    }

    /// Decides stage `name` on its inputs `fp`: says why it is skipped, or begins it and says why
    /// it runs. True when the stage's work is to be done now (false too in a dry run).
    fn start(&mut self, name: &str, fp: &Value) -> anyhow::Result<bool> {
        match self.decide(name, fp) {
            Decision::UpToDate(why) => {
                self.skipped(name, &why)?;
                Ok(false)
            }
            Decision::Run(why) => self.begin(name, &why),
        }
    }

    fn skipped(&mut self, name: &str, why: &str) -> anyhow::Result<()> {
        match (&self.pending, self.opts.dry_run) {
            (Some(first), true) => {
                out!("{name}: up to date now ({why}); checked again once `{first}` has run")?
            }
            _ => out!("{name}: skipped: {why}")?,
        }
        self.outcomes.push(Outcome {
            stage: name.into(),
            ran: false,
        });
        Ok(())
    }

    /// Announces a stage that runs; false with --dry-run (nothing is done).
    fn begin(&mut self, name: &str, why: &str) -> anyhow::Result<bool> {
        self.outcomes.push(Outcome {
            stage: name.into(),
            ran: true,
        });
        if self.opts.dry_run {
            out!("{name}: would run: {why}")?;
            if self.pending.is_none() {
                self.pending = Some(name.into());
            }
            return Ok(false);
        }
        out!("{name}: running: {why}")?;
        Ok(true)
    }

    fn record(
        &mut self,
        name: &str,
        inputs: Value,
        items: BTreeMap<String, Value>,
        summary: &str,
    ) -> anyhow::Result<()> {
        if self.opts.dry_run {
            return Ok(());
        }
        self.state.stages.insert(
            name.into(),
            StageRecord {
                inputs,
                items,
                done_at: now(),
                summary: summary.into(),
            },
        );
        self.state.save(&self.state_path, &self.p.path)
    }

    fn done(&mut self, name: &str, summary: &str, started: Instant) -> anyhow::Result<()> {
        out!(
            "{name}: done: {summary} ({:.1} s)",
            started.elapsed().as_secs_f64()
        )?;
        Ok(())
    }

    // ---------------------------------------------------------------- ingest

    /// One source's fingerprint without its content hash: the files' sizes and times, and the
    /// parameters.
    fn ingest_item(&self, k: usize) -> anyhow::Result<(Value, Value)> {
        let src = &self.p.sources[k];
        let mut files = Vec::new();
        for f in &src.files {
            let s = stat(f);
            if s.is_null() {
                return Err(self.err(
                    &format!("{}.path", src.key),
                    format!("{}: no such file", f.display()),
                ));
            }
            files.push(s);
        }
        let voxel = self.p.file.ingest.as_ref().and_then(|i| i.voxel);
        let params = json!({
            "recorded_at": src.recorded_at,
            "cloud_topic": src.cloud_topic,
            "pose_topic": src.pose_topic,
            "poses": src.poses.as_deref().map(stat),
            "voxel": voxel,
        });
        Ok((Value::from(files), params))
    }

    fn ingest(&mut self) -> anyhow::Result<()> {
        let name = "ingest";
        let started = Instant::now();
        let replace_changed = self
            .p
            .file
            .ingest
            .as_ref()
            .and_then(|i| i.replace_changed)
            .unwrap_or(true);
        let voxel = self.p.file.ingest.as_ref().and_then(|i| i.voxel);
        let records = self.records()?;
        let old_items = self
            .old
            .stages
            .get(name)
            .map(|r| r.items.clone())
            .unwrap_or_default();
        let mut items: BTreeMap<String, Value> = BTreeMap::new();
        let mut todo: Vec<(usize, String, Value, bool)> = Vec::new();
        let (mut unchanged, mut same_content) = (0, 0);
        for (k, src) in self.p.sources.iter().enumerate() {
            let id = src.session.to_string();
            let (files, params) = self.ingest_item(k)?;
            let rec = records.iter().find(|r| r.session == src.session);
            let lake_sha: Option<Vec<String>> = rec.map(|r| {
                let mut v: Vec<String> = r.sources.iter().map(|s| s.sha256.clone()).collect();
                v.sort();
                v
            });
            let old = old_items.get(&id);
            if let (Some(ls), Some(o)) = (&lake_sha, old)
                && o["files"] == files
                && o["params"] == params
                && o["sha256"] == json!(ls)
            {
                items.insert(id, o.clone());
                unchanged += 1;
                continue;
            }
            // Hash the content (again only when a file's size or time changed).
            let mut sha: Vec<String> = if let Some(o) = old.filter(|o| o["files"] == files)
                && let Some(a) = o["sha256"].as_array()
            {
                a.iter()
                    .filter_map(|v| v.as_str().map(str::to_owned))
                    .collect()
            } else {
                let mut v = Vec::new();
                for f in &src.files {
                    let h = sha_of(f);
                    let Some(h) = h.as_str() else {
                        return Err(self.err(
                            &format!("{}.path", src.key),
                            format!("{}: cannot be read", f.display()),
                        ));
                    };
                    v.push(h.to_owned());
                }
                v
            };
            sha.sort();
            let item = json!({"files": files, "params": params, "sha256": sha});
            let recorded_ok = |r: &SessionRecord| match &src.recorded_at {
                None => true,
                Some(t) => chrono::DateTime::parse_from_rfc3339(t)
                    .is_ok_and(|t| t.with_timezone(&chrono::Utc) == r.recorded_at),
            };
            let why = match rec {
                None => "new".to_owned(),
                Some(_) if lake_sha.as_ref() != Some(&sha) => {
                    if !replace_changed {
                        return Err(self.err(
                            &src.key,
                            format!(
                                "session {id}: its recording differs from the one in the lake (SHA-256); set [ingest] replace_changed = true to replace it"
                            ),
                        ));
                    }
                    "its recording changed".to_owned()
                }
                Some(r) if r.voxel_m != voxel => "its voxel size changed".to_owned(),
                Some(r) if !recorded_ok(r) => "its recorded_at changed".to_owned(),
                Some(_) if old.is_some_and(|o| o["params"] != params) => {
                    "its ingest parameters changed".to_owned()
                }
                Some(_) => {
                    items.insert(id, item);
                    same_content += 1;
                    continue;
                }
            };
            todo.push((k, why, item, rec.is_some()));
        }
        let gone: Vec<String> = records
            .iter()
            .filter(|r| !self.p.sources.iter().any(|s| s.session == r.session))
            .map(|r| r.session.to_string())
            .collect();
        let mut kept = Vec::new();
        if unchanged > 0 {
            kept.push(format!("{unchanged} sessions unchanged since the last run"));
        }
        if same_content > 0 {
            kept.push(format!(
                "{same_content} already in the lake with the same content (SHA-256)"
            ));
        }
        if !gone.is_empty() {
            kept.push(format!(
                "{} in the lake but not in the sources, left as they are",
                list(&gone)
            ));
        }
        let inputs = json!({"sessions": items.clone()});
        if todo.is_empty() {
            let why = kept.join("; ");
            if same_content > 0 || self.old.stages.get(name).is_none_or(|r| r.items != items) {
                self.record(name, inputs, items, &why)?;
            }
            self.skipped(name, &why)?;
            return Ok(());
        }
        let why = todo
            .iter()
            .map(|(k, w, _, _)| format!("{} {w}", self.p.sources[*k].session))
            .collect::<Vec<_>>()
            .join(", ");
        if !self.begin(name, &why)? {
            return Ok(());
        }
        let mut did = Vec::new();
        for (k, _, item, replace) in todo {
            let src = &self.p.sources[k];
            let args = IngestArgs {
                site: self.p.site.to_string(),
                session: src.session.to_string(),
                recorded_at: src.recorded_at.clone(),
                cloud_topic: src.cloud_topic.clone(),
                pose_topic: src.pose_topic.clone(),
                poses: src.poses.clone(),
                voxel,
                replace,
                json: false,
                files: src.files.clone(),
            };
            let sum = crate::commands::ingest::ingest(&self.ctx, &args).with_context(|| {
                format!(
                    "{}: {}: ingesting {}",
                    self.p.path.display(),
                    src.key,
                    src.files[0].display()
                )
            })?;
            out!(
                "  ingested {}/{}: {} points ({} read) from {} scans{}",
                sum.site,
                sum.session,
                sum.points,
                sum.input_points,
                sum.scans,
                if sum.skipped.is_empty() {
                    String::new()
                } else {
                    format!("; {} clouds skipped (no usable pose)", sum.skipped.len())
                }
            )?;
            did.push(src.session.to_string());
            items.insert(src.session.to_string(), item);
            // Recorded after every session: a killed run does not ingest it again.
            let partial = json!({"sessions": items.clone()});
            self.record(name, partial, items.clone(), "interrupted")?;
        }
        let mut summary = format!("ingested {}", list(&did));
        if !kept.is_empty() {
            summary.push_str("; ");
            summary.push_str(&kept.join("; "));
        }
        let inputs = json!({"sessions": items.clone()});
        self.record(name, inputs, items, &summary)?;
        self.done(name, &summary, started)?;
        Ok(())
    }

    // ---------------------------------------------------------------- prep

    fn prep_fingerprint(&self, records: &[SessionRecord]) -> Value {
        let sessions: serde_json::Map<String, Value> = records
            .iter()
            .map(|r| {
                (
                    r.session.to_string(),
                    json!({"points_version": r.points_version, "prep": stage_of(r, "prep")}),
                )
            })
            .collect();
        json!({
            "params": serde_json::to_value(&self.p.prep_config).unwrap_or(Value::Null),
            "sessions": sessions,
        })
    }

    fn prep(&mut self) -> anyhow::Result<()> {
        let name = "prep";
        let started = Instant::now();
        let records = self.records()?;
        let fp = self.prep_fingerprint(&records);
        if !self.start(name, &fp)? {
            return Ok(());
        }
        if records.is_empty() {
            return Err(self.err(
                "prep",
                format!("site {} has no session in {}", self.p.site, self.ctx.lake),
            ));
        }
        let cfg = &self.p.prep_config;
        let todo: Vec<&SessionRecord> = records.iter().filter(|r| needs_prep(r, cfg)).collect();
        let mut did = Vec::new();
        for r in &todo {
            let rep = prep_session(&self.lake, &self.p.site, &r.session, cfg)?;
            out!(
                "  prepared {}/{}: {} points, {} ground, {} outliers in {:.1} s",
                self.p.site,
                rep.session,
                rep.points,
                rep.ground,
                rep.outliers,
                rep.seconds
            )?;
            did.push(r.session.to_string());
        }
        let rest = records.len() - todo.len();
        let summary = match (did.is_empty(), rest) {
            (true, _) => format!("all {rest} sessions already prepared with these parameters"),
            (false, 0) => format!("prepared {}", list(&did)),
            (false, n) => format!(
                "prepared {}; {n} sessions already prepared with these parameters",
                list(&did)
            ),
        };
        let after = self.prep_fingerprint(&self.records()?);
        self.record(name, after, BTreeMap::new(), &summary)?;
        self.done(name, &summary, started)?;
        Ok(())
    }

    // ---------------------------------------------------------------- register

    fn reference(&self) -> Option<SessionId> {
        self.p
            .file
            .register
            .as_ref()
            .and_then(|r| r.reference.as_deref())
            .and_then(|s| SessionId::new(s).ok())
    }

    fn register_fingerprint(&self, records: &[SessionRecord]) -> Value {
        let sessions: serde_json::Map<String, Value> = records
            .iter()
            .map(|r| {
                (
                    r.session.to_string(),
                    json!({
                        "ingested_at": r.ingested_at.to_rfc3339(),
                        "prepared": prepared_version(r),
                        "register": stage_of(r, "register"),
                    }),
                )
            })
            .collect();
        json!({
            "params": {
                "reference": self.reference().map(|r| r.to_string()),
                "config": serde_json::to_value(&self.p.register_config).unwrap_or(Value::Null),
            },
            "sessions": sessions,
        })
    }

    fn register(&mut self) -> anyhow::Result<()> {
        let name = "register";
        let started = Instant::now();
        let records = self.records()?;
        let fp = self.register_fingerprint(&records);
        if !self.start(name, &fp)? {
            return Ok(());
        }
        let reference = self.reference();
        let reports = register_site(
            &self.lake,
            &self.p.site,
            reference.as_ref(),
            &self.p.register_config,
            false,
        )?;
        let mut did = Vec::new();
        let mut failed = Vec::new();
        for r in reports.iter().filter(|r| !r.kept) {
            let t = r.stage.pose();
            let (_, _, yaw) = t.rotation.euler_angles();
            out!(
                "  registered {}/{} -> {}: t = ({:+.3}, {:+.3}, {:+.3}) m, yaw {:+.3} deg, inliers {:.1} %, rmse {:.3} m ({}){}",
                self.p.site,
                r.session,
                r.stage.reference,
                t.translation.x,
                t.translation.y,
                t.translation.z,
                yaw.to_degrees(),
                100.0 * r.stage.inlier_ratio,
                r.stage.rmse_m,
                r.stage.method,
                if r.stage.converged { "" } else { "  FAILED" }
            )?;
            if r.stage.converged {
                did.push(r.session.to_string());
            } else {
                failed.push(r.session.to_string());
            }
        }
        if !failed.is_empty() {
            return Err(self.err(
                "register",
                format!("registration failed for {}", failed.join(", ")),
            ));
        }
        let kept = reports.iter().filter(|r| r.kept).count();
        let summary = match (did.is_empty(), kept) {
            (true, n) => format!("all {n} registrations up to date"),
            (false, 0) => format!("registered {}", list(&did)),
            (false, n) => format!("registered {}; {n} registrations unchanged", list(&did)),
        };
        let after = self.register_fingerprint(&self.records()?);
        self.record(name, after, BTreeMap::new(), &summary)?;
        self.done(name, &summary, started)?;
        Ok(())
    }

    // ---------------------------------------------------------------- label

    fn label_params(&self) -> LabelParams {
        let mut params = LabelParams::default();
        if let Some(l) = self.p.file.label.as_ref().and_then(|l| l.lambda) {
            params.lambda = l;
            params.max_distance_m = LabelParams::cap_for(l, 1e-4);
        }
        params
    }

    fn label_fingerprint(&self, records: &[SessionRecord]) -> Value {
        let sessions: serde_json::Map<String, Value> = records
            .iter()
            .map(|r| {
                (
                    r.session.to_string(),
                    json!({
                        "points_version": r.points_version,
                        "prepared": prepared_version(r),
                        "register": stage_of(r, "register"),
                        "label": stage_of(r, "label"),
                    }),
                )
            })
            .collect();
        json!({
            "params": serde_json::to_value(self.label_params()).unwrap_or(Value::Null),
            "sessions": sessions,
        })
    }

    fn label(&mut self) -> anyhow::Result<()> {
        let name = "label";
        let started = Instant::now();
        let records = self.records()?;
        let fp = self.label_fingerprint(&records);
        if !self.start(name, &fp)? {
            return Ok(());
        }
        let params = self.label_params();
        let rep = lts_label::stage::label_site(&self.lake, &self.p.site, &params, false)?;
        for (s, n) in rep.sessions.iter().zip(&rep.points) {
            out!("  labelled {}/{s}: {n} points", self.p.site)?;
        }
        let summary = crate::commands::label::summary(&rep, params.lambda, None);
        let after = self.label_fingerprint(&self.records()?);
        self.record(name, after, BTreeMap::new(), &summary)?;
        self.done(name, &summary, started)?;
        Ok(())
    }

    // ---------------------------------------------------------------- train

    /// The sessions `[train]` uses (named, else every labelled one) and their label records.
    fn train_fingerprint(&self, records: &[SessionRecord]) -> anyhow::Result<Value> {
        let Some(t) = &self.p.file.train else {
            return Ok(Value::Null);
        };
        let cfg_spec = self
            .p
            .train_config
            .as_ref()
            .map_or("paper".to_owned(), |c| c.spec.clone());
        let cfg =
            lts_model::ModelConfig::load(&cfg_spec).map_err(|e| self.err("train.config", e))?;
        let labels: serde_json::Map<String, Value> = records
            .iter()
            .filter(|r| {
                let id = r.session.as_str();
                let trained = if t.sessions.is_empty() {
                    r.stages.contains_key("label")
                } else {
                    t.sessions.iter().any(|s| s == id)
                };
                trained || t.validate.iter().any(|s| s == id)
            })
            .map(|r| (r.session.to_string(), stage_of(r, "label")))
            .collect();
        Ok(json!({
            "params": {
                "kind": t.kind.unwrap_or(KindSpec::Regression),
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

    fn train(&mut self) -> anyhow::Result<()> {
        let name = "train";
        let started = Instant::now();
        let Some(t) = &self.p.file.train else {
            return Ok(());
        };
        let records = self.records()?;
        let fp = self.train_fingerprint(&records)?;
        if !self.start(name, &fp)? {
            return Ok(());
        }
        let site = self.p.site.to_string();
        let args = TrainArgs {
            site: vec![site.clone()],
            sessions: t.sessions.clone(),
            validate: t.validate.iter().map(|s| format!("{site}/{s}")).collect(),
            out: t.out.clone(),
            kind: match t.kind.unwrap_or(KindSpec::Regression) {
                KindSpec::Regression => KindArg::Regression,
                KindSpec::Classifier => KindArg::Classifier,
            },
            epochs: t.epochs,
            config: self
                .p
                .train_config
                .as_ref()
                .map_or("paper".to_owned(), |c| c.spec.clone()),
            resume: false,
            validate_every: t.validate_every.unwrap_or(1),
        };
        crate::commands::train::run(&self.ctx, args)
            .with_context(|| format!("{}: [train]", self.p.path.display()))?;
        let info: Option<lts_model::model_dir::ModelInfo> =
            lts_model::model_dir::read_json(&t.out, lts_model::model_dir::INFO).ok();
        let summary = match info {
            Some(i) => format!(
                "trained {} on {} for {} epochs into {}: training AUC {:.4}, threshold {:.3}",
                i.kind,
                list(&i.trained_on),
                i.epochs,
                t.out.display(),
                i.train_auc.unwrap_or(f64::NAN),
                i.threshold
            ),
            None => format!("trained into {}", t.out.display()),
        };
        let after = self.train_fingerprint(&self.records()?)?;
        self.record(name, after, BTreeMap::new(), &summary)?;
        self.done(name, &summary, started)?;
        Ok(())
    }

    // ---------------------------------------------------------------- predict

    fn predict(&mut self) -> anyhow::Result<()> {
        let name = "predict";
        let started = Instant::now();
        let Some(spec) = &self.p.file.predict else {
            return Ok(());
        };
        let model_dir = spec
            .model
            .clone()
            .ok_or_else(|| self.err("predict.model", "missing"))?;
        let records = self.records()?;
        let selected: Vec<&SessionRecord> = match &spec.sessions {
            Some(SessionsSpec::List(ids)) => {
                let mut v = Vec::new();
                for id in ids {
                    match records.iter().find(|r| r.session.as_str() == id) {
                        Some(r) => v.push(r),
                        None if self.opts.dry_run && self.pending.is_some() => {}
                        None => {
                            return Err(self.err(
                                "predict.sessions",
                                format!("{id}: not a session of site {}", self.p.site),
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
        let model_id = crate::commands::predict::model_id(&model_dir, Some(&id_name))
            .map_err(|e| self.err("predict.model_id", e))?;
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
        let old_items = self
            .old
            .stages
            .get(name)
            .map(|r| r.items.clone())
            .unwrap_or_default();
        let mut items = BTreeMap::new();
        let mut todo: Vec<(SessionId, Value, String)> = Vec::new();
        for r in &selected {
            let stored = self
                .lake
                .prediction_models(&self.p.site, &r.session)?
                .contains(&model_id);
            let item = json!({
                "model": model,
                "points_version": r.points_version,
                "prepared": prepared_version(r),
                "register": stage_of(r, "register"),
            });
            let id = r.session.to_string();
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
                    todo.push((r.session.clone(), item, why));
                }
            }
        }
        let up_to_date = items.len();
        if todo.is_empty() {
            let why = format!("{up_to_date} sessions scored with this model, inputs unchanged");
            self.skipped(name, &why)?;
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
        if !self.begin(name, &why)? {
            return Ok(());
        }
        let mut did = Vec::new();
        for (session, item, _) in todo {
            let args = PredictArgs {
                model: model_dir.clone(),
                site: Some(self.p.site.to_string()),
                session: Some(session.to_string()),
                input: None,
                out: None,
                model_id: Some(model_id.to_string()),
                batch: spec.batch.unwrap_or(8),
                rotations: spec.rotations,
            };
            crate::commands::predict::run(&self.ctx, args).with_context(|| {
                format!("{}: [predict] session {session}", self.p.path.display())
            })?;
            did.push(session.to_string());
            items.insert(session.to_string(), item);
            let partial = json!({"sessions": items.clone()});
            self.record(name, partial, items.clone(), "interrupted")?;
        }
        let mut summary = format!("scored {} with model {model_id}", list(&did));
        if up_to_date > 0 {
            summary.push_str(&format!("; {up_to_date} sessions up to date"));
        }
        let inputs = json!({"sessions": items.clone()});
        self.record(name, inputs, items, &summary)?;
        self.done(name, &summary, started)?;
        Ok(())
    }

    // ---------------------------------------------------------------- export

    fn export_fingerprint(&self, i: usize, records: &[SessionRecord]) -> anyhow::Result<Value> {
        let e = &self.p.file.export[i];
        let rec = records.iter().find(|r| r.session.as_str() == e.session);
        let what = e.what.unwrap_or(WhatSpec::Labels);
        let predictions = if what == WhatSpec::Prediction {
            Value::from(self.lake.table_version(&lts_lake::schema::PREDICTIONS)?)
        } else {
            Value::Null
        };
        Ok(json!({
            "params": {
                "session": e.session,
                "what": what,
                "frame": e.frame.unwrap_or(FrameSpec::Reference),
                "stable_only": e.stable_only,
                "threshold": e.threshold,
                "model_id": e.model_id,
            },
            "session": rec.map(|r| json!({
                "label": stage_of(r, "label"),
                "register": stage_of(r, "register"),
                "points_version": r.points_version,
            })),
            "predictions": predictions,
            "out": stat(&e.out),
        }))
    }

    fn export(&mut self, i: usize) -> anyhow::Result<()> {
        let name = format!("export[{i}]");
        let started = Instant::now();
        let records = self.records()?;
        let fp = self.export_fingerprint(i, &records)?;
        if !self.start(&name, &fp)? {
            return Ok(());
        }
        let e = &self.p.file.export[i];
        if let Some(d) = e.out.parent() {
            std::fs::create_dir_all(d).with_context(|| d.display().to_string())?;
        }
        let args = ExportArgs {
            site: self.p.site.to_string(),
            session: e.session.clone(),
            out: e.out.clone(),
            frame: match e.frame.unwrap_or(FrameSpec::Reference) {
                FrameSpec::Reference => ExportFrame::Reference,
                FrameSpec::Session => ExportFrame::Session,
            },
            what: match e.what.unwrap_or(WhatSpec::Labels) {
                WhatSpec::Labels => ExportWhat::Labels,
                WhatSpec::Prediction => ExportWhat::Prediction,
            },
            stable_only: e.stable_only,
            threshold: e.threshold,
            model_id: e.model_id.clone(),
        };
        crate::commands::export::run(&self.ctx, args)
            .with_context(|| format!("{}: [[export]] {i}", self.p.path.display()))?;
        let summary = format!("wrote {}", e.out.display());
        let after = self.export_fingerprint(i, &self.records()?)?;
        self.record(&name, after, BTreeMap::new(), &summary)?;
        self.done(&name, &summary, started)?;
        Ok(())
    }

    // ---------------------------------------------------------------- history

    fn history_fingerprint(&self, records: &[SessionRecord]) -> Value {
        let Some(h) = &self.p.file.history else {
            return Value::Null;
        };
        let labels: serde_json::Map<String, Value> = records
            .iter()
            .map(|r| {
                (
                    r.session.to_string(),
                    json!({"recorded_at": r.recorded_at.to_rfc3339(), "label": stage_of(r, "label")}),
                )
            })
            .collect();
        json!({
            "params": {
                "tile_size": h.tile_size.unwrap_or(10.0),
                "threshold": h.threshold.unwrap_or(0.5),
                "bbox": h.bbox,
            },
            "labels": labels,
            "out": stat(&h.out),
        })
    }

    fn history(&mut self) -> anyhow::Result<()> {
        let name = "history";
        let started = Instant::now();
        let Some(h) = &self.p.file.history else {
            return Ok(());
        };
        let records = self.records()?;
        let fp = self.history_fingerprint(&records);
        if !self.start(name, &fp)? {
            return Ok(());
        }
        let ext = h
            .out
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        let args = HistoryArgs {
            site: self.p.site.to_string(),
            bbox: h.bbox.map(|b| b.to_vec()),
            tile_size: h.tile_size.unwrap_or(10.0),
            threshold: h.threshold.unwrap_or(0.5),
            format: match ext.as_deref() {
                Some("csv") => TableFormat::Csv,
                Some("json") => TableFormat::Json,
                _ => TableFormat::Table,
            },
            engine: crate::cli::HistoryEngine::Native,
        };
        let mut buf = Vec::new();
        crate::commands::history::write_history(&self.ctx, &args, &mut buf)
            .with_context(|| format!("{}: [history]", self.p.path.display()))?;
        if let Some(d) = h.out.parent() {
            std::fs::create_dir_all(d).with_context(|| d.display().to_string())?;
        }
        lts_core::atomic::write_bytes_atomic(&h.out, &buf)
            .with_context(|| h.out.display().to_string())?;
        let summary = format!("wrote {}", h.out.display());
        let after = self.history_fingerprint(&self.records()?);
        self.record(name, after, BTreeMap::new(), &summary)?;
        self.done(name, &summary, started)?;
        Ok(())
    }

    // ---------------------------------------------------------------- view

    fn view_fingerprint(&self, records: &[SessionRecord]) -> anyhow::Result<Value> {
        let Some(v) = &self.p.file.view else {
            return Ok(Value::Null);
        };
        let sessions: serde_json::Map<String, Value> = records
            .iter()
            .map(|r| {
                (
                    r.session.to_string(),
                    json!({"points_version": r.points_version, "stages": r.stages}),
                )
            })
            .collect();
        Ok(json!({
            "params": {
                "session": v.session,
                "max_points": v.max_points,
                "full": v.full,
                "tile_size": v.tile_size,
            },
            "sessions": sessions,
            "predictions": self.lake.table_version(&lts_lake::schema::PREDICTIONS)?,
            "out": stat(&v.save),
            "png": v.png.as_deref().map(stat),
        }))
    }

    fn view(&mut self) -> anyhow::Result<()> {
        let name = "view";
        let started = Instant::now();
        let Some(v) = &self.p.file.view else {
            return Ok(());
        };
        let records = self.records()?;
        let fp = self.view_fingerprint(&records)?;
        if !self.start(name, &fp)? {
            return Ok(());
        }
        for p in std::iter::once(&v.save).chain(v.png.as_ref()) {
            if let Some(d) = p.parent() {
                std::fs::create_dir_all(d).with_context(|| d.display().to_string())?;
            }
        }
        let args = ViewArgs {
            site: self.p.site.to_string(),
            session: v.session.clone(),
            save: Some(v.save.clone()),
            spawn: false,
            connect: None,
            max_points: v.max_points.unwrap_or(500_000),
            full: v.full,
            tile_size: v.tile_size.unwrap_or(10.0),
            png: v.png.clone(),
        };
        crate::commands::view::run(&self.ctx, args)
            .with_context(|| format!("{}: [view]", self.p.path.display()))?;
        let summary = format!("wrote {}", v.save.display());
        let after = self.view_fingerprint(&self.records()?)?;
        self.record(name, after, BTreeMap::new(), &summary)?;
        self.done(name, &summary, started)?;
        Ok(())
    }
}
