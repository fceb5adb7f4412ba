//! `lts verify`: every data file checked against the checksum it was written with, and, with
//! `--repair`, damaged files put back from what the lake can rebuild them from.
//!
//! A repair never replaces data by something else: each damaged file is rebuilt by running the
//! stage that wrote it again on its inputs, and put back at its path only when the rebuilt
//! bytes hash as the file was written ([`lts_lake::checksum`]). So the log, every version and
//! time travel stay as they were. What is rebuilt from what:
//! - prepared points: the session's raw points, with the prep parameters its record keeps;
//! - labels: the site's prepared sessions, with the last labelling run's sessions and
//!   parameters (a full recompute, which equals the incremental runs bit for bit);
//! - raw points and poses: the session's source recordings, when they are still where they were
//!   ingested from and their SHA-256 is the one recorded;
//! - predictions: the session's prepared points scored again by the model folder and with the
//!   passes and batch its commit records, when that folder is still there;
//! - the map: the labels (or predictions) its commit records, fused again with its parameters;
//! - the catalog cannot be rebuilt (it holds registrations and stage records): the report says
//!   what to do instead.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context as _;
use lts_core::{ModelId, Progress, SessionId, SiteId};
use lts_lake::stages::PrepStage;
use lts_lake::{DamagedFile, Lake, VerifyDepth, VerifyReport};

/// What to check, and whether to repair.
#[derive(Debug, Clone)]
pub struct VerifyPlan {
    /// Only this site.
    pub site: Option<SiteId>,
    /// Presence and size only, or every byte.
    pub depth: VerifyDepth,
    /// Hash the source recordings too.
    pub sources: bool,
    /// Put back what can be rebuilt, then check again.
    pub repair: bool,
}

/// What became of one damaged file in a repair.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Repair {
    /// The file as the check reported it.
    pub file: DamagedFile,
    /// Whether it holds its written bytes again.
    pub restored: bool,
    /// How it was rebuilt, or why it could not be, and what to do instead.
    pub how: String,
}

/// What [`verify`] found and did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct VerifyOutcome {
    /// The check (after the repair, where one was asked for and anything was restored).
    pub report: VerifyReport,
    /// The check before the repair, where one was made.
    pub before: Option<VerifyReport>,
    /// One entry per damaged file, when repairing.
    pub repairs: Vec<Repair>,
}

/// Checks the lake and, where asked, repairs it.
pub fn verify(
    lake: &Lake,
    plan: &VerifyPlan,
    progress: &dyn Progress,
) -> anyhow::Result<VerifyOutcome> {
    progress.status("checking data files");
    let report = lake.verify(plan.site.as_ref(), plan.depth, plan.sources)?;
    if !plan.repair || report.damaged.is_empty() {
        return Ok(VerifyOutcome {
            report,
            before: None,
            repairs: Vec::new(),
        });
    }
    let repairs = repair(lake, &report.damaged, progress);
    progress.status("checking again");
    let after = lake.verify(plan.site.as_ref(), VerifyDepth::Full, plan.sources)?;
    Ok(VerifyOutcome {
        report: after,
        before: Some(report),
        repairs,
    })
}

/// Rebuilds what it can of `damaged`, one group of files (a session's raw files, a session's
/// prepared files, a site's labels) at a time; one group failing does not stop the others.
pub fn repair(lake: &Lake, damaged: &[DamagedFile], progress: &dyn Progress) -> Vec<Repair> {
    let mut groups: BTreeMap<(Group, String, String), Vec<&DamagedFile>> = BTreeMap::new();
    let mut out = Vec::new();
    for d in damaged {
        let site = d.site.clone().unwrap_or_default();
        let session = d.session.clone().unwrap_or_default();
        match d.table.as_str() {
            "points" | "poses" => groups
                .entry((Group::Raw, site, session))
                .or_default()
                .push(d),
            "prepared" => groups
                .entry((Group::Prepared, site, session))
                .or_default()
                .push(d),
            "labels" => groups
                .entry((Group::Labels, site, String::new()))
                .or_default()
                .push(d),
            "maps" => groups
                .entry((Group::Map, site, String::new()))
                .or_default()
                .push(d),
            "predictions" => {
                let model = d.path.split('/').find_map(|seg| seg.strip_prefix("model="));
                groups
                    .entry((
                        Group::Predictions(model.unwrap_or_default().to_owned()),
                        site,
                        session,
                    ))
                    .or_default()
                    .push(d)
            }
            _ => out.push(Repair {
                file: d.clone(),
                restored: false,
                how: "the catalog holds registrations and stage records that no raw data \
                      reproduces: restore the file from a copy of the lake"
                    .into(),
            }),
        }
    }
    for ((group, site, session), files) in groups {
        progress.status(&format!("repairing {} of {site}/{session}", group.what()));
        let targets = |table: &str| -> Vec<String> {
            files
                .iter()
                .filter(|d| d.table == table)
                .map(|d| d.path.clone())
                .collect()
        };
        let result = (|| -> anyhow::Result<(Vec<String>, String)> {
            let site = SiteId::new(&site).context("the file's site partition")?;
            if lts_lake::checksum::recorded(&files[0].path).is_none() {
                anyhow::bail!(
                    "written before lts recorded checksums: a rebuild cannot be shown to equal it; \
                     run the stage that wrote it again"
                );
            }
            match group {
                Group::Raw => {
                    let session = SessionId::new(&session).context("the file's session")?;
                    restore_raw(
                        lake,
                        &site,
                        &session,
                        targets("points"),
                        targets("poses"),
                        progress,
                    )
                }
                Group::Prepared => {
                    let session = SessionId::new(&session).context("the file's session")?;
                    restore_prepared(lake, &site, &session, &targets("prepared"))
                }
                Group::Labels => restore_labels(lake, &site, &targets("labels")),
                Group::Map => {
                    let map = lts_map::rebuild_map(lake, &site)?;
                    let done = lake.restore_map(&site, &map, &targets("maps"))?;
                    Ok((
                        done,
                        "fused again from the labels (or predictions) its commit records".into(),
                    ))
                }
                Group::Predictions(model) => {
                    let session = SessionId::new(&session).context("the file's session")?;
                    let model = ModelId::new(model).context("the file's model partition")?;
                    restore_predictions(
                        lake,
                        &site,
                        &session,
                        &model,
                        &targets("predictions"),
                        progress,
                    )
                }
            }
        })();
        for d in files {
            let (restored, how) = match &result {
                Ok((done, how)) if done.contains(&d.path) => (true, how.clone()),
                Ok((_, how)) => (
                    false,
                    format!(
                        "{how}, but the rebuilt file differs from the one written (the inputs or \
                         the software changed since): run the stage again"
                    ),
                ),
                Err(e) => (false, format!("{e:#}")),
            };
            out.push(Repair {
                file: d.clone(),
                restored,
                how,
            });
        }
    }
    out
}

/// What a group of damaged files is rebuilt from, in the order the repair goes: each rebuild
/// reads what the ones before it put back.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
enum Group {
    Raw,
    Prepared,
    Labels,
    /// A model's predictions (the model id).
    Predictions(String),
    /// The site's long-term map (after the labels and predictions it is fused from).
    Map,
}

impl Group {
    fn what(&self) -> &'static str {
        match self {
            Group::Raw => "the raw points",
            Group::Prepared => "the prepared points",
            Group::Labels => "the labels",
            Group::Predictions(_) => "the predictions",
            Group::Map => "the map",
        }
    }
}

fn restore_predictions(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    model: &ModelId,
    targets: &[String],
    progress: &dyn Progress,
) -> anyhow::Result<(Vec<String>, String)> {
    let commits = lake.log_commits(&lts_lake::schema::PREDICTIONS)?;
    let meta = commits
        .iter()
        .rev()
        .find(|c| targets.iter().any(|t| c.added.contains(t)))
        .and_then(|c| c.info.as_ref())
        .context("the commit that wrote it is no longer in the log: run `lts predict` again")?;
    let dir = meta
        .get("lts.model_dir")
        .and_then(|v| v.as_str())
        .map(PathBuf::from)
        .context("its commit does not say which model folder scored it: run `lts predict` again")?;
    anyhow::ensure!(
        dir.join("weights.safetensors").is_file(),
        "its model folder {} is not there any more (predictions are scored by a model that lives \
         outside the lake): run `lts predict --site {site} --session {session}` with the model again",
        dir.display()
    );
    let rotations = meta
        .get("lts.rotations")
        .and_then(|v| v.as_u64())
        .map(|r| r as usize);
    let batch = meta
        .get("lts.batch")
        .and_then(|v| v.as_u64())
        .map(|b| b as usize)
        .unwrap_or(8);
    // Predictions from before the setting was recorded were all scored with `cover`.
    let scoring = match meta.get("lts.scoring").and_then(|v| v.as_str()) {
        Some(s) => s
            .parse::<lts_model::config::Scoring>()
            .map_err(|e| anyhow::anyhow!("its commit's lts.scoring: {e}"))?,
        None => lts_model::config::Scoring::Cover,
    };
    let trained = lts_model::model_dir::TrainedModel::load(&dir, &lts_model::device())?;
    let infer = trained.infer(rotations, Some(scoring));
    // As `lts predict` scored it: levelled where the frame is tilted, stored as read.
    let (map, levelling) = lts_model::dataset::read_session(lake, site, session, false)?;
    let levelled = lts_model::dataset::levelled(&map, levelling.as_ref());
    let (score, votes) = trained.predict(&levelled, batch, &infer, progress)?;
    drop(levelled);
    progress.finish();
    let pm = lts_core::PredictionMap {
        xyz: map.xyz,
        score,
        votes,
    };
    let _lock = lake.lock_site(site)?;
    let done = lake.restore_predictions(site, session, model, &pm, targets)?;
    Ok((
        done,
        format!("scored again by the model in {}", dir.display()),
    ))
}

fn restore_raw(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    points: Vec<String>,
    poses: Vec<String>,
    progress: &dyn Progress,
) -> anyhow::Result<(Vec<String>, String)> {
    let rec = lake
        .session(site, session)?
        .with_context(|| format!("session {site}/{session} is not in the catalog"))?;
    let mut files = Vec::new();
    for src in &rec.sources {
        let path = PathBuf::from(&src.path);
        anyhow::ensure!(
            path.is_file(),
            "its source {} is not there any more: ingest the recording again",
            src.path
        );
        let sha = lts_lake::hash::sha256_file(&path)
            .with_context(|| format!("reading source {}", src.path))?;
        anyhow::ensure!(
            sha == src.sha256,
            "its source {} changed since it was ingested (SHA-256 {sha}, recorded {})",
            src.path,
            src.sha256
        );
        files.push(path);
    }
    let _lock = lake.lock_site(site)?;
    let mut opts = lts_ingest::IngestOptions::new(site.clone(), session.clone());
    opts.voxel_m = rec.voxel_m;
    opts.recorded_at = Some(rec.recorded_at);
    let targets = lts_ingest::RestoreTargets { points, poses };
    let done = lts_ingest::restore(lake, &files, &opts, &targets, progress)?;
    Ok((
        done,
        format!(
            "re-read from its {} source recording(s), whose SHA-256 matches",
            files.len()
        ),
    ))
}

fn restore_prepared(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    targets: &[String],
) -> anyhow::Result<(Vec<String>, String)> {
    let rec = lake
        .session(site, session)?
        .with_context(|| format!("session {site}/{session} is not in the catalog"))?;
    let stage: PrepStage = rec.stage("prep").context(
        "the session's record has no prep stage to take the parameters from: run `lts prep` again",
    )?;
    let cfg: lts_prep::stage::PrepConfig = serde_json::from_value(stage.params)
        .context("the recorded prep parameters do not read back: run `lts prep` again")?;
    let _lock = lake.lock_site(site)?;
    let (prepared, _) = lts_prep::stage::compute_prep(lake, site, session, &cfg)?;
    let done = lake.restore_prepared(site, session, &prepared.map, targets)?;
    Ok((
        done,
        "prepared again from the raw points with the recorded parameters".into(),
    ))
}

fn restore_labels(
    lake: &Lake,
    site: &SiteId,
    targets: &[String],
) -> anyhow::Result<(Vec<String>, String)> {
    let _lock = lake.lock_site(site)?;
    let (ids, maps) = lts_label::stage::recompute_stored_labels(lake, site)?
        .with_context(|| format!("site {site} has no labelling run on record"))?;
    let done = lake.restore_labels(site, &ids, &maps, targets)?;
    Ok((
        done,
        format!(
            "labelled again from the prepared points of its {} sessions with the last run's parameters",
            ids.len()
        ),
    ))
}
