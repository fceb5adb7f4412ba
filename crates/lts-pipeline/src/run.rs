//! `lts run`: the stages of a pipeline file done like a build tool. Each stage is a [`Stage`]
//! (one file each under `run/`): its name, the fingerprint of its inputs (parameters as JSON and
//! the lake state it reads and writes) and the work, done through [`crate::plans`].
//!
//! A stage is skipped when its fingerprint equals the one recorded when it last completed. The
//! fingerprint is taken again after the stage ran and stored, so a later run compares against
//! the lake as the stage left it: whoever changes its inputs (a new session, a replaced
//! recording, other parameters, a hand-run `lts prep --force`) makes it run again. Ingest and
//! predict work, and record, session by session.

mod export;
mod history;
mod ingest;
mod label;
mod map;
mod predict;
mod prep;
mod protocol;
mod register;
mod train;
mod view;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use lts_core::Progress;
use lts_lake::stages::PrepStage;
use lts_lake::{Lake, SessionRecord};
use serde_json::{Value, json};

use crate::protocol::Area;
use crate::spec::Pipeline;
use crate::state::{RunState, StageRecord, why_changed};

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

/// One stage of a pipeline: what it is called, what it depends on, and its work.
pub trait Stage {
    /// Its name in the output and the state file (`prep`, `export[1]`, `area area1`).
    fn name(&self) -> String;

    /// The fingerprint of everything it reads and writes: when it equals the one recorded when
    /// the stage last completed, the stage is skipped.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value>;

    /// Decides whether to work, works, and records what it did in the run state. Most stages
    /// do it with [`Runner::whole`]; ingest and predict decide and record session by session.
    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()>;
}

/// The stages of a pipeline, in the order they run.
pub fn stages(p: &Pipeline) -> Vec<Box<dyn Stage>> {
    let mut v: Vec<Box<dyn Stage>> = Vec::new();
    if let Some(proto) = &p.protocol {
        for (i, a) in proto.areas.iter().enumerate() {
            v.push(Box::new(protocol::AreaStage(i, a.name.clone())));
        }
        for (i, e) in proto.experiments.iter().enumerate() {
            v.push(Box::new(protocol::ExperimentStage(i, e.name.clone())));
        }
        v.push(Box::new(protocol::ReportStage));
        return v;
    }
    let f = &p.file;
    if f.ingest.is_some() {
        v.push(Box::new(ingest::IngestStage));
    }
    if f.prep.is_some() {
        v.push(Box::new(prep::PrepStage));
    }
    if f.register.is_some() {
        v.push(Box::new(register::RegisterStage));
    }
    if f.label.is_some() {
        v.push(Box::new(label::LabelStage));
    }
    if f.map.is_some() {
        v.push(Box::new(map::MapStage));
    }
    if f.train.is_some() {
        v.push(Box::new(train::TrainStage));
    }
    if f.predict.is_some() {
        v.push(Box::new(predict::PredictStage));
    }
    for i in 0..f.export.len() {
        v.push(Box::new(export::ExportStage(i)));
    }
    if f.history.is_some() {
        v.push(Box::new(history::HistoryStage));
    }
    if f.view.is_some() {
        v.push(Box::new(view::ViewStage));
    }
    v
}

/// Runs the stages of a pipeline in order.
pub struct Runner<'a> {
    lake: Lake,
    lake_location: String,
    p: &'a Pipeline,
    /// The state as loaded (empty with --force): what "unchanged" compares against.
    old: RunState,
    /// The state as it is being rewritten.
    state: RunState,
    state_path: PathBuf,
    opts: RunOptions,
    /// With --dry-run: the first stage that would run (later stages may then see other inputs).
    pending: Option<String>,
    /// Where the stage lines go.
    out: &'a mut dyn Write,
    /// Where the stages' progress goes.
    progress: &'a dyn Progress,
    /// When the run began.
    started: Instant,
    /// The protocol's areas as built or found; None once one would run in a dry run.
    areas: Option<Vec<Area>>,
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

/// Creates the folder an output file of the pipeline goes in.
fn create_parent(file: &Path) -> anyhow::Result<()> {
    if let Some(d) = file.parent()
        && !d.as_os_str().is_empty()
    {
        std::fs::create_dir_all(d).with_context(|| d.display().to_string())?;
    }
    Ok(())
}

fn sha_of(path: &Path) -> Value {
    lts_lake::hash::sha256_file(path).map_or(Value::Null, Value::from)
}

fn now() -> String {
    chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true)
}

/// A few ids, or the first ones and the count.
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

/// A stage line, as `writeln!` to the runner's output.
macro_rules! say {
    ($r:expr, $($t:tt)*) => {
        $r.say(format_args!($($t)*))
    };
}
pub(crate) use say;

impl<'a> Runner<'a> {
    /// Opens the lake (the pipeline's, else `default_lake`) and the state; stage lines go to
    /// `out`, the stages' progress to `progress`.
    pub fn new(
        default_lake: &str,
        p: &'a Pipeline,
        opts: RunOptions,
        out: &'a mut dyn Write,
        progress: &'a dyn Progress,
    ) -> anyhow::Result<Runner<'a>> {
        let lake_location = p.lake.clone().unwrap_or_else(|| default_lake.to_owned());
        let lake = Lake::open(&lake_location)?;
        let state_path = crate::state::state_path(&lake, &p.dir, &p.name);
        let loaded = RunState::load(&state_path);
        let old = if opts.force {
            RunState::default()
        } else {
            loaded.clone()
        };
        Ok(Runner {
            lake,
            lake_location,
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
            out,
            progress,
            started: Instant::now(),
            areas: Some(Vec::new()),
            outcomes: Vec::new(),
        })
    }

    /// The state file.
    pub fn state_path(&self) -> &Path {
        &self.state_path
    }

    /// The lake's location.
    pub fn lake_location(&self) -> &str {
        &self.lake_location
    }

    /// Runs every stage the pipeline has, in the fixed order.
    pub fn run_all(&mut self) -> anyhow::Result<()> {
        for stage in stages(self.p) {
            stage.run(self)?;
        }
        Ok(())
    }

    /// Runs `stage` as a whole: skipped when its fingerprint is unchanged, else `work` (which
    /// returns the summary) and the fingerprint taken again and recorded.
    pub fn whole(
        &mut self,
        stage: &dyn Stage,
        work: impl FnOnce(&mut Runner<'a>) -> anyhow::Result<String>,
    ) -> anyhow::Result<()> {
        let name = stage.name();
        let started = Instant::now();
        let fp = stage.fingerprint(self)?;
        if !self.start(&name, &fp)? {
            return Ok(());
        }
        let summary = work(self)?;
        let after = stage.fingerprint(self)?;
        self.record(&name, after, BTreeMap::new(), &summary)?;
        self.done(&name, &summary, started)
    }

    /// Writes one line to the run's output.
    pub(crate) fn say(&mut self, line: std::fmt::Arguments<'_>) -> anyhow::Result<()> {
        writeln!(self.out, "{line}")?;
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
        match (self.pending.clone(), self.opts.dry_run) {
            (Some(first), true) => say!(
                self,
                "{name}: up to date now ({why}); checked again once `{first}` has run"
            )?,
            _ => say!(self, "{name}: skipped: {why}")?,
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
            say!(self, "{name}: would run: {why}")?;
            if self.pending.is_none() {
                self.pending = Some(name.into());
            }
            return Ok(false);
        }
        say!(self, "{name}: running: {why}")?;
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
        say!(
            self,
            "{name}: done: {summary} ({:.1} s)",
            started.elapsed().as_secs_f64()
        )
    }

    /// A JSON object with one entry per session of the site: `entry` of its catalog record.
    fn per_session(
        &self,
        entry: impl Fn(&SessionRecord) -> Value,
    ) -> anyhow::Result<serde_json::Map<String, Value>> {
        Ok(self
            .records()?
            .iter()
            .map(|s| (s.session.to_string(), entry(s)))
            .collect())
    }

    /// The per-session records of stage `name` when it last ran.
    fn old_items(&self, name: &str) -> BTreeMap<String, Value> {
        self.old
            .stages
            .get(name)
            .map(|r| r.items.clone())
            .unwrap_or_default()
    }
}

/// What a pipeline run did.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// Every stage's outcome, in order.
    pub outcomes: Vec<Outcome>,
    /// Seconds in all.
    pub seconds: f64,
}

/// Loads the pipeline file at `path` and runs its stages, with `--lake` `default_lake` unless
/// the file names one; writes a header, one line per stage (what it did, or why not) and a
/// closing line to `out`.
pub fn run_file(
    default_lake: &str,
    path: &Path,
    opts: RunOptions,
    out: &mut dyn Write,
    progress: &dyn Progress,
) -> anyhow::Result<RunSummary> {
    let started = Instant::now();
    let p = Pipeline::load(path)?;
    let mut runner = Runner::new(default_lake, &p, opts, out, progress)?;
    let sites = match &p.protocol {
        Some(proto) => {
            let names: Vec<&str> = proto.areas.iter().map(|a| a.name.as_str()).collect();
            format!("protocol on {}", names.join(", "))
        }
        None => format!("site {}", p.site),
    };
    let header = format!(
        "pipeline {} ({}): {sites}, lake {}, state {}{}",
        p.name,
        p.path.display(),
        runner.lake_location(),
        runner.state_path().display(),
        if opts.force {
            " (ignored: --force)"
        } else {
            ""
        }
    );
    say!(runner, "{header}")?;
    runner.run_all()?;
    let ran = runner.outcomes.iter().filter(|o| o.ran).count();
    let skipped = runner.outcomes.len() - ran;
    if opts.dry_run {
        say!(
            runner,
            "pipeline {}: {ran} stages would run, {skipped} are up to date (dry run: nothing done)",
            p.name
        )?;
    } else {
        let names: Vec<String> = runner
            .outcomes
            .iter()
            .filter(|o| o.ran)
            .map(|o| o.stage.clone())
            .collect();
        say!(
            runner,
            "pipeline {}: {ran} stages ran, {skipped} skipped in {:.1} s{}",
            p.name,
            started.elapsed().as_secs_f64(),
            if names.is_empty() {
                String::new()
            } else {
                format!(" (ran: {})", names.join(", "))
            }
        )?;
    }
    Ok(RunSummary {
        outcomes: runner.outcomes,
        seconds: started.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_protocol_pipeline_has_its_areas_experiments_and_report_in_order() {
        let paper = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines/paper.toml");
        let p = Pipeline::load(&paper).expect("paper.toml loads");
        let names: Vec<String> = stages(&p).iter().map(|s| s.name()).collect();
        assert_eq!(
            names,
            [
                "area area1",
                "area area2",
                "experiment exp1",
                "experiment exp2",
                "report"
            ]
        );
    }

    #[test]
    fn a_site_pipeline_runs_its_sections_in_the_fixed_order() {
        let dir = tempfile::tempdir().expect("dir");
        std::fs::write(dir.path().join("a.ply"), b"not read when loading").expect("write");
        let text = r#"
site = "lot"
[sources]
files = [{ path = "a.ply" }]
[[export]]
session = "a"
out = "a-labels.ply"
[view]
save = "lot.rrd"
[label]
[ingest]
[[export]]
session = "a"
out = "b.pcd"
[prep]
"#;
        let path = dir.path().join("p.toml");
        std::fs::write(&path, text).expect("write");
        let p = Pipeline::load(&path).expect("loads");
        let names: Vec<String> = stages(&p).iter().map(|s| s.name()).collect();
        assert_eq!(
            names,
            ["ingest", "prep", "label", "export[0]", "export[1]", "view"]
        );
    }
}
