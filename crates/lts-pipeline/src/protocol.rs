//! The paper's protocol on simulated areas, in steps that `lts demo` runs one after the other and
//! `lts run` (a pipeline with `[protocol]`) runs only when their inputs changed: each area is
//! simulated, ingested, prepared, registered and labelled; each experiment trains LTS-NET and the
//! classifier baseline on one map and scores the maps of every area into the lake's predictions
//! table; the report reads labels, predictions and the simulator's truth back from the lake and
//! writes Table 1 (labels), Table 2 (predictions), figures and JSON.

pub mod dufomap;
pub mod localise;
mod report;

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use lts_core::{ModelId, PredictionMap, Progress, SessionId, SiteId};
use lts_label::labels::LabelParams;
use lts_lake::Lake;
use lts_model::model_dir::TrainedModel;
use lts_model::train::{TrainOptions, train};
use lts_model::{ModelConfig, ModelKind};
use lts_prep::stage::{PrepConfig, RegisterConfig, needs_prep, prep_session, register_site};
use lts_sim::{Manifest, OutputFormat, SimConfig};

pub use report::{Summary, report};

use crate::plans::ingest::{IngestPlan, ingest};
use crate::plans::predict::prediction_meta;
use crate::plans::simulate::{SimulatePlan, simulate};

/// The two networks every experiment trains: (kind, name in model ids and folders).
pub const NETWORKS: [(ModelKind, &str); 2] = [
    (ModelKind::Regression, "lts-net"),
    (ModelKind::Classifier, "baseline"),
];

/// A simulated area: a site of the lake recorded `sim.sessions` times.
#[derive(Debug, Clone)]
pub struct AreaSpec {
    /// The site id (and the folder of its recordings under the protocol's output).
    pub name: String,
    /// What the simulator builds.
    pub sim: SimConfig,
}

/// One experiment: both networks trained on one map, then run on the maps of every area.
#[derive(Debug, Clone)]
pub struct ExperimentSpec {
    /// Its name (`exp1`): model folders and model ids start with it.
    pub name: String,
    /// The area of the training map.
    pub area: String,
    /// The training map's session.
    pub session: String,
}

/// The whole protocol.
#[derive(Debug, Clone)]
pub struct Protocol {
    /// Recordings (one folder per area), models, report, figures and `.rrd` files.
    pub out: PathBuf,
    /// The areas, in table order.
    pub areas: Vec<AreaSpec>,
    /// The experiments, in table order.
    pub experiments: Vec<ExperimentSpec>,
    /// The network's configuration (epochs included).
    pub model: ModelConfig,
    /// How the configuration was named (`tiny`, `small`, a file), for the report.
    pub model_name: String,
    /// Score at most this many maps of each area besides the training map (None: all, and the
    /// training map too).
    pub maps_per_area: Option<usize>,
    /// The report's title.
    pub title: String,
}

impl Protocol {
    /// The folder of an area's recordings and truth.
    pub fn area_dir(&self, area: &str) -> PathBuf {
        self.out.join(area)
    }

    /// The folder of an experiment's network `name`.
    pub fn model_dir(&self, experiment: &str, name: &str) -> PathBuf {
        self.out.join("models").join(experiment).join(name)
    }

    /// The `.rrd` recording of an area.
    pub fn rrd(&self, area: &str) -> PathBuf {
        self.out.join(format!("{area}.rrd"))
    }

    /// The area an experiment trains on, by name.
    pub fn area_index(&self, name: &str) -> anyhow::Result<usize> {
        self.areas
            .iter()
            .position(|a| a.name == name)
            .with_context(|| format!("no area named {name:?}"))
    }
}

/// A simulated area in the lake.
pub struct Area {
    /// The site id as a string (table rows).
    pub name: String,
    /// The site.
    pub site: SiteId,
    /// Where its recordings and truth files are.
    pub dir: PathBuf,
    /// What the simulator wrote.
    pub manifest: Manifest,
}

/// The site's last labelling run: its labels version, the sessions in its index order, and
/// their catalog records in time order.
pub(crate) fn labelled_sessions(
    lake: &Lake,
    site: &SiteId,
) -> anyhow::Result<(i64, Vec<SessionId>, Vec<lts_lake::SessionRecord>)> {
    let (version, ids) = lake
        .last_label_run(site)?
        .with_context(|| format!("site {site}: no labels"))?;
    let mut records = lake.sessions(Some(site))?;
    records.retain(|r| ids.contains(&r.session));
    records.sort_by_key(|r| (r.recorded_at, r.session.clone()));
    Ok((version, ids, records))
}

/// A session's prepared points in the reference frame, with each one's scan and flags.
pub(crate) struct ReferencePoints {
    /// x, y, z in the reference session's local frame.
    pub xyz: Vec<[f32; 3]>,
    /// The scan each point came from.
    pub scan: Vec<u32>,
    /// Ground points.
    pub ground: Vec<bool>,
    /// Statistical outliers.
    pub outlier: Vec<bool>,
}

/// Reads a session's raw points (for their scans) and prepared points (for their flags) and
/// moves the points into the reference frame by the session's registration; `None` when the
/// two tables disagree on the points.
pub(crate) fn reference_points(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    reg: &lts_lake::stages::RegisterStage,
) -> anyhow::Result<Option<ReferencePoints>> {
    let raw = lake.read_points(site, session, None)?;
    let prep = lake.read_prepared(site, session)?;
    if raw.len() != prep.len() {
        return Ok(None);
    }
    let pose = reg.pose();
    let xyz = prep
        .xyz
        .iter()
        .map(|p| {
            let q = pose * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    Ok(Some(ReferencePoints {
        xyz,
        scan: raw.scan,
        ground: prep.ground,
        outlier: prep.outlier,
    }))
}

/// Simulates an area into `dir`, ingests every session (5 cm voxels; a session already there is
/// replaced), prepares, registers and labels the site.
pub fn build_area(
    lake: &Lake,
    spec: &AreaSpec,
    dir: &Path,
    progress: &dyn Progress,
) -> anyhow::Result<Area> {
    let name = spec.name.as_str();
    let config = &spec.sim;
    progress.line(&format!(
        "[{name}] simulating {} x {} m, {} sessions",
        config.width_m, config.length_m, config.sessions
    ));
    let manifest = simulate(
        &SimulatePlan {
            config: config.clone(),
            out: dir.to_path_buf(),
            format: OutputFormat::Mcap,
        },
        progress,
    )?;
    let site = SiteId::new(name)?;
    for s in &manifest.sessions {
        let session = SessionId::new(&s.id)?;
        let mut options = lts_ingest::IngestOptions::new(site.clone(), session.clone());
        options.replace = lake.session(&site, &session)?.is_some();
        options.voxel_m = Some(0.05);
        options.recorded_at = Some(
            chrono::DateTime::parse_from_rfc3339(&s.recorded_at)
                .with_context(|| format!("{}: recorded_at {:?}", name, s.recorded_at))?
                .with_timezone(&chrono::Utc),
        );
        let plan = IngestPlan {
            options,
            files: vec![dir.join(&s.recording)],
        };
        let sum = ingest(lake, &plan, progress)
            .with_context(|| format!("ingesting {}", dir.join(&s.recording).display()))?;
        progress.line(&format!(
            "[{name}] ingested {}: {} points ({} read, 5 cm voxels)",
            s.id, sum.points, sum.input_points
        ));
    }
    let prep = PrepConfig::default();
    for r in lake.sessions(Some(&site))? {
        if needs_prep(&r, &prep) {
            let rep = prep_session(lake, &site, &r.session, &prep)?;
            progress.line(&format!(
                "[{name}] prepared {}: {} ground, {} outliers of {} points",
                rep.session, rep.ground, rep.outliers, rep.points
            ));
        }
    }
    register_site(lake, &site, None, &RegisterConfig::default(), false)?;
    // Both areas are labelled with one decay (the default, 5 per metre), so that a network
    // trained on one area is scored against labels of the other on the same scale; `lts label`
    // chooses it from each site's spacing instead (here about 4.3 cm, so about 5.2).
    let label = lts_label::stage::label_site(lake, &site, &LabelParams::default(), false)?;
    progress.line(&format!(
        "[{name}] {} labelling of {} sessions in {:.1} s",
        label.mode,
        label.sessions.len(),
        label.seconds
    ));
    let map = lts_map::map_site(
        lake,
        &site,
        &lts_map::MapSource::Labels,
        &lts_map::MapParams::default(),
        false,
        progress,
    )?;
    progress.line(&format!(
        "[{name}] {}",
        crate::plans::map::summary(&site, &map)
    ));
    Ok(Area {
        name: name.into(),
        site,
        dir: dir.to_path_buf(),
        manifest,
    })
}

/// An area built before: its manifest read back, checked against `spec`, and every session of
/// it labelled in the lake.
pub fn load_area(lake: &Lake, spec: &AreaSpec, dir: &Path) -> anyhow::Result<Area> {
    let path = dir.join("manifest.json");
    let manifest = Manifest::read(&path)?;
    if manifest.config != spec.sim {
        anyhow::bail!(
            "{}: simulated with another configuration than area {:?} asks for",
            path.display(),
            spec.name
        );
    }
    let site = SiteId::new(&spec.name)?;
    for s in &manifest.sessions {
        let rec = lake.session(&site, &SessionId::new(&s.id)?)?;
        if !rec.is_some_and(|r| r.stages.contains_key("label")) {
            anyhow::bail!(
                "area {}: session {} is not labelled in the lake",
                spec.name,
                s.id
            );
        }
    }
    Ok(Area {
        name: spec.name.clone(),
        site,
        dir: dir.to_path_buf(),
        manifest,
    })
}

/// The maps of area `area` (sessions `sessions`, in order) that experiment `exp` scores, with
/// whether it trained on each: every map without a limit; with `maps_per_area`, that many maps
/// besides the training map.
pub fn maps_to_score(
    proto: &Protocol,
    exp: &ExperimentSpec,
    area: &str,
    sessions: &[String],
) -> Vec<(String, bool)> {
    let mut out = Vec::new();
    let mut others = 0;
    for s in sessions {
        let trained = exp.area == area && exp.session == *s;
        match proto.maps_per_area {
            None => out.push((s.clone(), trained)),
            Some(_) if trained => {}
            Some(limit) => {
                others += 1;
                if others <= limit {
                    out.push((s.clone(), false));
                }
            }
        }
    }
    out
}

impl Area {
    /// Its sessions, in the simulator's order.
    pub fn sessions(&self) -> Vec<String> {
        self.manifest
            .sessions
            .iter()
            .map(|s| s.id.clone())
            .collect()
    }
}

/// The model id of network `name` of experiment `experiment` in the predictions table.
pub fn model_id(experiment: &str, name: &str) -> anyhow::Result<ModelId> {
    Ok(ModelId::new(format!("{experiment}-{name}"))?)
}

/// Trains both networks of `exp` on its map (into [`Protocol::model_dir`]) and scores the maps of
/// every area with them ([`maps_to_score`]) into the lake's predictions table.
pub fn run_experiment(
    lake: &Lake,
    proto: &Protocol,
    exp: &ExperimentSpec,
    areas: &[Area],
    progress: &dyn Progress,
) -> anyhow::Result<()> {
    let tr = &areas[proto.area_index(&exp.area)?];
    let sid = SessionId::new(&exp.session)?;
    let train_map = lts_model::dataset::load_session(lake, &tr.site, &sid, true)?;
    let cfg = &proto.model;
    let mut models = Vec::new();
    for (kind, name) in NETWORKS {
        let path = proto.model_dir(&exp.name, name);
        progress.line(&format!(
            "[{}] training {kind} on {} ({} points), {} epochs -> {}",
            exp.name,
            train_map.name,
            train_map.xyz.len(),
            cfg.train.epochs,
            path.display()
        ));
        let opts = TrainOptions {
            kind,
            resume: false,
            device: lts_model::device(),
            eval_batch: 8,
            validate_every: 1,
        };
        let info = train(
            cfg,
            std::slice::from_ref(&train_map),
            &[],
            &path,
            &opts,
            progress,
        );
        progress.finish();
        let info = info?;
        progress.line(&format!(
            "[{}] {kind}: {:.0} s, training AUC {:.4}, threshold {:.3}",
            exp.name,
            info.train_seconds,
            info.train_auc.unwrap_or(f64::NAN),
            info.threshold
        ));
        models.push((TrainedModel::load(&path, &lts_model::device())?, name));
    }
    for area in areas {
        for (session, _) in maps_to_score(proto, exp, &area.name, &area.sessions()) {
            let sid = SessionId::new(&session)?;
            let map = lts_model::dataset::load_session(lake, &area.site, &sid, true)?;
            for (model, name) in &models {
                let t0 = std::time::Instant::now();
                let infer = model.infer(None, None);
                let scored = model.predict(&map, 8, &infer, progress);
                progress.finish();
                let (score, votes) = scored?;
                let mut meta = prediction_meta(model, &infer);
                meta.insert("lts.experiment".into(), serde_json::json!(exp.name));
                lake.write_predictions(
                    &area.site,
                    &sid,
                    &model_id(&exp.name, name)?,
                    &PredictionMap {
                        xyz: map.xyz.clone(),
                        score,
                        votes,
                    },
                    &meta,
                )?;
                progress.line(&format!(
                    "[{}] {name} scored {}/{session}: {} points in {:.1} s",
                    exp.name,
                    area.name,
                    map.xyz.len(),
                    t0.elapsed().as_secs_f64()
                ));
            }
        }
    }
    Ok(())
}

/// Writes each area's Rerun recording ([`Protocol::rrd`]).
pub fn write_views(lake: &Lake, proto: &Protocol, areas: &[Area]) -> anyhow::Result<Vec<PathBuf>> {
    let mut rrds = Vec::new();
    for area in areas {
        let path = proto.rrd(&area.name);
        lts_viz::view_site(
            lake,
            &area.site,
            &lts_viz::LoadOptions::default(),
            &lts_viz::LogOptions::default(),
            &lts_viz::Target::Save(path.clone()),
        )?;
        rrds.push(path);
    }
    Ok(rrds)
}

/// What a whole protocol run produced.
pub struct ProtocolRun {
    /// The report's tables and files.
    pub summary: Summary,
    /// The Rerun recording of each area.
    pub rrds: Vec<PathBuf>,
}

/// Runs the whole protocol in order, as `lts demo` does: builds every area, runs every
/// experiment, writes the recordings and the report.
pub fn run_protocol(
    lake: &Lake,
    proto: &Protocol,
    progress: &dyn Progress,
) -> anyhow::Result<ProtocolRun> {
    let start = std::time::Instant::now();
    let areas = proto
        .areas
        .iter()
        .map(|s| build_area(lake, s, &proto.area_dir(&s.name), progress))
        .collect::<anyhow::Result<Vec<_>>>()?;
    for exp in &proto.experiments {
        run_experiment(lake, proto, exp, &areas, progress)?;
    }
    let rrds = write_views(lake, proto, &areas)?;
    let summary = report(lake, proto, &areas, &rrds, start.elapsed().as_secs_f64())?;
    Ok(ProtocolRun { summary, rrds })
}
