//! The pipeline file: its TOML model (every table `deny_unknown_fields`), and the file resolved
//! into a [`Pipeline`]: paths made absolute against the file's folder, sources listed, ids and
//! times checked. Every error is one line naming the file and the key at fault.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use lts_core::{SessionId, SiteId};
use lts_model::ModelKind;
use lts_prep::stage::{PrepConfig, RegisterConfig};
use serde::Deserialize;

use crate::plans::export::{ExportFrame, ExportWhat};

/// The whole file, as written.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineFile {
    /// Name of the pipeline (its state file's name); default: the file's stem.
    pub name: Option<String>,
    /// The site every stage works on (not with `[protocol]`, whose areas are its sites).
    pub site: Option<String>,
    /// The lake (folder relative to the pipeline file, or a `file://` URL); default: `--lake`.
    pub lake: Option<String>,
    /// Where the recordings come from.
    pub sources: Option<SourcesSpec>,
    /// Ingest the sources.
    pub ingest: Option<IngestSpec>,
    /// Ground, outliers, normals.
    pub prep: Option<PrepSpec>,
    /// Registration to the reference session.
    pub register: Option<RegisterSpec>,
    /// Stability labels.
    pub label: Option<LabelSpec>,
    /// The site's long-term map.
    pub map: Option<MapSpec>,
    /// Train a model.
    pub train: Option<TrainSpec>,
    /// Score sessions with a model.
    pub predict: Option<PredictSpec>,
    /// Files to export (`[[export]]`, any number).
    #[serde(default)]
    pub export: Vec<ExportSpec>,
    /// The per-tile stability history to a file.
    pub history: Option<HistorySpec>,
    /// A Rerun recording of the site.
    pub view: Option<ViewSpec>,
    /// The paper's protocol on simulated areas (a pipeline of its own, without site stages).
    pub protocol: Option<ProtocolSpec>,
}

/// `[protocol]`: the paper's protocol on simulated areas.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProtocolSpec {
    /// The output folder: recordings, models, report, figures, `.rrd` files.
    pub out: PathBuf,
    /// The network: `paper`, `small`, `tiny` or a `.toml` / `.json` file (default `small`).
    pub config: Option<String>,
    /// Training epochs (default: the configuration's).
    pub epochs: Option<usize>,
    /// Score only this many maps of each area besides the training map (default: all).
    pub maps_per_area: Option<usize>,
    /// The report's title.
    pub title: Option<String>,
    /// The areas (`[[protocol.areas]]`), at least one.
    #[serde(default)]
    pub areas: Vec<AreaToml>,
    /// The experiments (`[[protocol.experiments]]`); default: `exp1` trains on the first
    /// area's `s00`, `exp2` on the second's.
    #[serde(default)]
    pub experiments: Vec<ExperimentToml>,
}

/// Which built-in simulated site an area starts from.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AreaSize {
    /// The 70 x 90 m lot.
    Large,
    /// The 40 x 30 m lot.
    Small,
}

/// `[[protocol.areas]]`: one simulated area.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AreaToml {
    /// The site id.
    pub site: String,
    /// The simulator's seed.
    pub seed: u64,
    /// `large` or `small` (default `small`); or `config`.
    pub size: Option<AreaSize>,
    /// A simulator configuration (JSON, as `lts simulate --config`) instead of `size`.
    pub config: Option<PathBuf>,
    /// Sessions (default 5).
    pub sessions: Option<usize>,
}

/// `[[protocol.experiments]]`: both networks trained on one map.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentToml {
    /// Its name (model folders and model ids start with it).
    pub name: String,
    /// The training map, `AREA/SESSION`.
    pub train: String,
}

/// `[sources]`: a folder with a pattern, and/or an explicit list of files.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourcesSpec {
    /// A folder of recordings, one session each (the session id is the file's stem).
    pub folder: Option<PathBuf>,
    /// Which files of `folder` (`*` and `?` wildcards); default `*.mcap`.
    pub glob: Option<String>,
    /// MCAP cloud topic for every source without its own.
    pub cloud_topic: Option<String>,
    /// MCAP pose topic for every source without its own.
    pub pose_topic: Option<String>,
    /// Explicit sources (`[[sources.files]]`).
    #[serde(default)]
    pub files: Vec<FileSpec>,
}

/// `[[sources.files]]`: one session.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileSpec {
    /// The recording; wildcards in its last component make one session of several files
    /// (KITTI scans, in name order).
    pub path: PathBuf,
    /// Session id; default: the file's stem.
    pub session: Option<String>,
    /// Recording time, RFC 3339; default: the first scan's stamp.
    pub recorded_at: Option<String>,
    /// MCAP: the PointCloud2 topic.
    pub cloud_topic: Option<String>,
    /// MCAP: the pose topic.
    pub pose_topic: Option<String>,
    /// KITTI pose file (one 3x4 pose a line).
    pub poses: Option<PathBuf>,
}

/// `[ingest]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IngestSpec {
    /// Voxel size (metres) of the session maps; default: every point kept.
    pub voxel: Option<f64>,
    /// When a source's content changed since it was ingested: replace the session (default), or
    /// stop with an error (`false`).
    pub replace_changed: Option<bool>,
}

/// `[prep]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrepSpec {
    /// A JSON parameter file, as `lts prep --config`.
    pub config: Option<PathBuf>,
    /// The parameters inline (`[prep.params]`, same fields as the JSON file).
    pub params: Option<PrepConfig>,
}

/// `[register]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegisterSpec {
    /// The reference session; default: the first ingested.
    pub reference: Option<String>,
    /// A JSON parameter file, as `lts register --config`.
    pub config: Option<PathBuf>,
    /// The parameters inline (`[register.params]`).
    pub params: Option<RegisterConfig>,
}

/// `[label]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelSpec {
    /// Decay of the label with distance, per metre.
    pub lambda: Option<f32>,
}

/// `[map]`: the parameters of `lts map`.
#[derive(Debug, Default, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapSpec {
    /// Voxel edge, metres (default 0.2).
    pub voxel: Option<f64>,
    /// Stable below this mean label (default 0.5).
    pub threshold: Option<f32>,
    /// ...and seen by at least this many sessions (default 2).
    pub min_sessions: Option<u32>,
}

impl MapSpec {
    /// The map parameters, defaults where the file says nothing.
    pub fn params(&self) -> lts_map::MapParams {
        let d = lts_map::MapParams::default();
        lts_map::MapParams {
            voxel_m: self.voxel.unwrap_or(d.voxel_m),
            stable_below: self.threshold.unwrap_or(d.stable_below),
            min_sessions: self.min_sessions.unwrap_or(d.min_sessions),
        }
    }
}

/// `[train]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSpec {
    /// `regression` (default) or `classifier`.
    pub kind: Option<ModelKind>,
    /// `paper` (default), `small`, `tiny`, or a .toml/.json file.
    pub config: Option<String>,
    /// Epochs; default: the configuration's.
    pub epochs: Option<usize>,
    /// Sessions to train on; default: every labelled session.
    #[serde(default)]
    pub sessions: Vec<String>,
    /// Held-out sessions for validation.
    #[serde(default)]
    pub validate: Vec<String>,
    /// Validate every N epochs.
    pub validate_every: Option<usize>,
    /// The model folder.
    pub out: PathBuf,
}

/// `sessions = "all"` or a list.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum SessionsSpec {
    /// `"all"`.
    Word(String),
    /// Session ids.
    List(Vec<String>),
}

/// `[predict]`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictSpec {
    /// The model folder; default: `[train] out`.
    pub model: Option<PathBuf>,
    /// `"all"` (default: every prepared, registered session) or a list of session ids.
    pub sessions: Option<SessionsSpec>,
    /// Submaps per forward pass.
    pub batch: Option<usize>,
    /// Passes at different headings; default: the model's `infer.rotations`.
    pub rotations: Option<u32>,
    /// `"dense"` or `"cover"`; default: the model's `infer.scoring`.
    pub scoring: Option<lts_model::config::Scoring>,
    /// Name of the model in the lake; default: the model folder's name.
    pub model_id: Option<String>,
}

/// `[[export]]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExportSpec {
    /// The session (not with `what = "map"`).
    pub session: Option<String>,
    /// `labels` (default), `prediction` or `map`.
    pub what: Option<ExportWhat>,
    /// With `what = "map"`: `stable` (default) or `all`.
    pub layer: Option<crate::plans::map::MapLayers>,
    /// `reference` (default) or `session`.
    pub frame: Option<ExportFrame>,
    /// Output: .ply, .pcd or .parquet.
    pub out: PathBuf,
    /// Only points scored below the threshold.
    #[serde(default)]
    pub stable_only: bool,
    /// Threshold for `stable_only`.
    pub threshold: Option<f64>,
    /// With `what = "prediction"`: which model's predictions.
    pub model_id: Option<String>,
}

/// `[history]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistorySpec {
    /// Tile side, metres (default 10).
    pub tile_size: Option<f64>,
    /// Labels at or above this are unstable (default 0.5).
    pub threshold: Option<f64>,
    /// Area as [xmin, ymin, xmax, ymax].
    pub bbox: Option<[f64; 4]>,
    /// Output file: `.csv`, `.json`, anything else gets the aligned table.
    pub out: PathBuf,
}

/// `[view]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewSpec {
    /// The .rrd file to write.
    pub save: PathBuf,
    /// Only this session.
    pub session: Option<String>,
    /// At most this many points per entity (default 500 000).
    pub max_points: Option<usize>,
    /// Every point, no decimation.
    #[serde(default)]
    pub full: bool,
    /// Tile side of the history, metres (default 10).
    pub tile_size: Option<f64>,
    /// Also a top-down PNG.
    pub png: Option<PathBuf>,
}

/// One session's recordings, resolved.
#[derive(Debug, Clone)]
pub struct Source {
    /// Where in the file it was named (`sources.files[2]`, `sources.folder`).
    pub key: String,
    /// Session id.
    pub session: SessionId,
    /// Absolute paths, at least one.
    pub files: Vec<PathBuf>,
    /// Recording time (checked RFC 3339).
    pub recorded_at: Option<String>,
    /// Cloud topic.
    pub cloud_topic: Option<String>,
    /// Pose topic.
    pub pose_topic: Option<String>,
    /// KITTI poses, absolute.
    pub poses: Option<PathBuf>,
}

/// What `[train] config` names.
#[derive(Debug, Clone)]
pub struct TrainConfigRef {
    /// What to pass to `lts train --config`: a built-in name or an absolute path.
    pub spec: String,
}

/// A pipeline file read, checked, and its paths made absolute.
#[derive(Debug)]
pub struct Pipeline {
    /// The file.
    pub path: PathBuf,
    /// Its folder (absolute): relative paths start here.
    pub dir: PathBuf,
    /// Name (state file name).
    pub name: String,
    /// Site.
    pub site: SiteId,
    /// The lake location from the file, resolved.
    pub lake: Option<String>,
    /// Sources, in ingest order.
    pub sources: Vec<Source>,
    /// The rest of the file, with paths resolved.
    pub file: PipelineFile,
    /// `[prep]` parameters (file or inline, else defaults).
    pub prep_config: PrepConfig,
    /// `[register]` parameters.
    pub register_config: RegisterConfig,
    /// `[train] config`, resolved.
    pub train_config: Option<TrainConfigRef>,
    /// `[protocol]`, resolved.
    pub protocol: Option<crate::protocol::Protocol>,
}

fn bad(file: &Path, key: &str, msg: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{}: {key}: {msg}", file.display())
}

/// The table header (`a.b`, `sources.files[1]`) in force at byte `pos` of `text`.
fn table_at(text: &str, pos: usize) -> Option<String> {
    let mut current: Option<String> = None;
    let mut counts: std::collections::HashMap<String, usize> = Default::default();
    let mut offset = 0;
    for line in text.split_inclusive('\n') {
        if offset > pos {
            break;
        }
        let t = line.trim();
        if let Some(inner) = t.strip_prefix("[[").and_then(|r| r.split("]]").next()) {
            let name = inner.trim().to_owned();
            let n = counts.entry(name.clone()).or_insert(0);
            current = Some(format!("{name}[{n}]"));
            *n += 1;
        } else if let Some(inner) = t.strip_prefix('[').and_then(|r| r.split(']').next()) {
            current = Some(inner.trim().to_owned());
        }
        offset += line.len();
    }
    current
}

/// A TOML error as one line: the file, the line, the key (with its table) and the message.
fn toml_error(file: &Path, text: &str, e: &toml::de::Error) -> anyhow::Error {
    let msg = e.message().trim().replace('\n', " ");
    let Some(span) = e.span() else {
        return anyhow::anyhow!("{}: {msg}", file.display());
    };
    let start = span.start.min(text.len());
    let line_no = text[..start].matches('\n').count() + 1;
    let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[start..].find('\n').map_or(text.len(), |i| start + i);
    let line = text[line_start..line_end].trim();
    let where_ = if line.starts_with('[') {
        // The span is a table header (an unknown table, a table missing a field).
        format!("{line}: ")
    } else if let Some((k, _)) = line.split_once('=') {
        let k = k.trim().trim_matches('"');
        // A key's own line lies after its header, so the table found is the key's.
        match table_at(text, line_start) {
            Some(t) => format!("key `{t}.{k}`: "),
            None => format!("key `{k}`: "),
        }
    } else {
        String::new()
    };
    anyhow::anyhow!("{}: line {line_no}: {where_}{msg}", file.display())
}

/// `*` and `?` wildcards over a whole file name.
pub fn glob_match(pattern: &str, name: &str) -> bool {
    let p: Vec<char> = pattern.chars().collect();
    let n: Vec<char> = name.chars().collect();
    let (mut pi, mut ni) = (0, 0);
    let (mut star, mut mark) = (None, 0);
    while ni < n.len() {
        if pi < p.len() && (p[pi] == '?' || p[pi] == n[ni]) {
            pi += 1;
            ni += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some(pi);
            mark = ni;
            pi += 1;
        } else if let Some(s) = star {
            pi = s + 1;
            mark += 1;
            ni = mark;
        } else {
            return false;
        }
    }
    p[pi..].iter().all(|c| *c == '*')
}

fn has_wildcard(s: &str) -> bool {
    s.contains('*') || s.contains('?')
}

/// Files of `dir` whose names match `pattern`, sorted by name.
fn matching_files(dir: &Path, pattern: &str) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let name = e.file_name();
        let Some(name) = name.to_str() else { continue };
        if glob_match(pattern, name) && e.path().is_file() {
            out.push(e.path());
        }
    }
    out.sort();
    Ok(out)
}

fn session_of(file: &Path, path: &Path, key: &str) -> anyhow::Result<SessionId> {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    SessionId::new(&stem).map_err(|e| {
        bad(
            file,
            key,
            format!(
                "{}: its name does not make a session id ({e}); give `session`",
                path.display()
            ),
        )
    })
}

impl Pipeline {
    /// Reads and checks a pipeline file: one resolve per section.
    pub fn load(path: &Path) -> anyhow::Result<Pipeline> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the pipeline file", path.display()))?;
        let mut file: PipelineFile =
            toml::from_str(&text).map_err(|e| toml_error(path, &text, &e))?;
        let abs = std::path::absolute(path).with_context(|| path.display().to_string())?;
        let dir = abs
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        let name = resolve_name(path, &file)?;
        let protocol = match file.protocol.take() {
            Some(spec) => Some(resolve_protocol(path, &dir, spec)?),
            None => None,
        };
        let site = resolve_site(path, &file, protocol.as_ref())?;
        let lake = file.lake.as_ref().map(|l| {
            if l.contains("://") {
                l.clone()
            } else {
                dir.join(l).display().to_string()
            }
        });
        let sources = match &file.sources {
            Some(src) => resolve_sources(path, &dir, src)?,
            None => Vec::new(),
        };
        if file.ingest.is_some() && sources.is_empty() {
            return Err(bad(
                path,
                "ingest",
                "an [ingest] stage needs [sources] (a folder or files)",
            ));
        }
        if let Some(v) = file.ingest.as_ref().and_then(|i| i.voxel)
            && !(v.is_finite() && v > 0.0)
        {
            return Err(bad(
                path,
                "ingest.voxel",
                format!("{v}: want a positive size"),
            ));
        }
        let prep_config = match file.prep.as_mut() {
            Some(p) => json_config(
                path,
                "prep",
                p.config.as_ref().map(|c| dir.join(c)).as_deref(),
                p.params.take(),
            )?,
            None => PrepConfig::default(),
        };
        let register_config = match file.register.as_mut() {
            Some(r) => json_config(
                path,
                "register",
                r.config.as_ref().map(|c| dir.join(c)).as_deref(),
                r.params.take(),
            )?,
            None => RegisterConfig::default(),
        };
        if let Some(r) = file.register.as_ref().and_then(|r| r.reference.as_ref()) {
            SessionId::new(r).map_err(|e| bad(path, "register.reference", e))?;
        }
        if let Some(l) = file.label.as_ref().and_then(|l| l.lambda) {
            lts_label::decay::params_for_lambda(l)
                .validate()
                .map_err(|e| bad(path, "label.lambda", e))?;
        }
        let train_config = match file.train.as_mut() {
            Some(t) => Some(resolve_train(path, &dir, t)?),
            None => None,
        };
        let train_out = file.train.as_ref().map(|t| t.out.clone());
        if let Some(p) = file.predict.as_mut() {
            resolve_predict(path, &dir, p, train_out.as_deref())?;
        }
        resolve_outputs(path, &dir, &mut file)?;
        Ok(Pipeline {
            path: abs,
            dir,
            name,
            site,
            lake,
            sources,
            file,
            prep_config,
            register_config,
            train_config,
            protocol,
        })
    }
}

/// The pipeline's name (its state file's): `name`, else the file's stem.
fn resolve_name(path: &Path, file: &PipelineFile) -> anyhow::Result<String> {
    let name = match &file.name {
        Some(n) => n.clone(),
        None => path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "pipeline".into()),
    };
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
        || name.starts_with('.')
    {
        return Err(bad(
            path,
            "name",
            format!("{name:?}: use letters, digits, '.', '_', '-'"),
        ));
    }
    Ok(name)
}

/// The site every stage works on: `site`, or a protocol's first area (a protocol pipeline
/// has no site stages).
fn resolve_site(
    path: &Path,
    file: &PipelineFile,
    protocol: Option<&crate::protocol::Protocol>,
) -> anyhow::Result<SiteId> {
    Ok(match (&file.site, protocol) {
        (Some(s), None) => SiteId::new(s).map_err(|e| bad(path, "site", e))?,
        (None, Some(p)) => {
            let site_stages = [
                ("sources", file.sources.is_some()),
                ("ingest", file.ingest.is_some()),
                ("prep", file.prep.is_some()),
                ("register", file.register.is_some()),
                ("label", file.label.is_some()),
                ("map", file.map.is_some()),
                ("train", file.train.is_some()),
                ("predict", file.predict.is_some()),
                ("export", !file.export.is_empty()),
                ("history", file.history.is_some()),
                ("view", file.view.is_some()),
            ];
            if let Some((t, _)) = site_stages.iter().find(|(_, present)| *present) {
                return Err(bad(
                    path,
                    t,
                    "a [protocol] pipeline has no site stages (its areas are built by the protocol)",
                ));
            }
            SiteId::new(&p.areas[0].name).map_err(|e| bad(path, "protocol.areas[0].site", e))?
        }
        (Some(_), Some(_)) => {
            return Err(bad(
                path,
                "site",
                "a [protocol] pipeline names its sites in [[protocol.areas]]",
            ));
        }
        (None, None) => return Err(bad(path, "site", "missing: the site the stages work on")),
    })
}

/// `[sources]`: the explicit files and the folder's matches, one session each, in ingest order.
fn resolve_sources(path: &Path, dir: &Path, src: &SourcesSpec) -> anyhow::Result<Vec<Source>> {
    let mut sources: Vec<Source> = Vec::new();
    let explicit: Vec<Source> = src
        .files
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let key = format!("sources.files[{i}]");
            let p = dir.join(&f.path);
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            let files = if has_wildcard(&name) {
                let parent = p.parent().unwrap_or(Path::new("."));
                let found = matching_files(parent, &name).map_err(|e| {
                    bad(
                        path,
                        &format!("{key}.path"),
                        format!("{}: {e}", parent.display()),
                    )
                })?;
                if found.is_empty() {
                    return Err(bad(
                        path,
                        &format!("{key}.path"),
                        format!("{}: matches no file", p.display()),
                    ));
                }
                found
            } else {
                if !p.is_file() {
                    return Err(bad(
                        path,
                        &format!("{key}.path"),
                        format!("{}: no such file", p.display()),
                    ));
                }
                vec![p.clone()]
            };
            let session = match &f.session {
                Some(s) => {
                    SessionId::new(s).map_err(|e| bad(path, &format!("{key}.session"), e))?
                }
                None if has_wildcard(&name) => {
                    return Err(bad(
                        path,
                        &format!("{key}.session"),
                        "a path with wildcards needs a session id",
                    ));
                }
                None => session_of(path, &p, &format!("{key}.path"))?,
            };
            if let Some(t) = &f.recorded_at {
                chrono::DateTime::parse_from_rfc3339(t).map_err(|e| {
                    bad(
                        path,
                        &format!("{key}.recorded_at"),
                        format!("{t:?} is not an RFC 3339 time ({e})"),
                    )
                })?;
            }
            let poses = match &f.poses {
                Some(q) => {
                    let q = dir.join(q);
                    if !q.is_file() {
                        return Err(bad(
                            path,
                            &format!("{key}.poses"),
                            format!("{}: no such file", q.display()),
                        ));
                    }
                    Some(q)
                }
                None => None,
            };
            Ok(Source {
                key,
                session,
                files,
                recorded_at: f.recorded_at.clone(),
                cloud_topic: f.cloud_topic.clone().or_else(|| src.cloud_topic.clone()),
                pose_topic: f.pose_topic.clone().or_else(|| src.pose_topic.clone()),
                poses,
            })
        })
        .collect::<anyhow::Result<_>>()?;
    let mut used = vec![false; explicit.len()];
    if let Some(folder) = &src.folder {
        let d = dir.join(folder);
        if !d.is_dir() {
            return Err(bad(
                path,
                "sources.folder",
                format!("{}: no such folder", d.display()),
            ));
        }
        let pattern = src.glob.as_deref().unwrap_or("*.mcap");
        let found = matching_files(&d, pattern)
            .map_err(|e| bad(path, "sources.folder", format!("{}: {e}", d.display())))?;
        if found.is_empty() {
            return Err(bad(
                path,
                "sources.glob",
                format!("{pattern:?} matches no file in {}", d.display()),
            ));
        }
        for f in found {
            // An explicit entry for the same file takes its place (and its settings).
            if let Some(k) = explicit
                .iter()
                .position(|s| s.files.len() == 1 && s.files[0] == f)
            {
                if !used[k] {
                    used[k] = true;
                    sources.push(explicit[k].clone());
                }
                continue;
            }
            sources.push(Source {
                key: "sources.folder".into(),
                session: session_of(path, &f, "sources.glob")?,
                files: vec![f],
                recorded_at: None,
                cloud_topic: src.cloud_topic.clone(),
                pose_topic: src.pose_topic.clone(),
                poses: None,
            });
        }
    } else if src.glob.is_some() {
        return Err(bad(path, "sources.glob", "needs `sources.folder`"));
    }
    for (k, s) in explicit.into_iter().enumerate() {
        if !used[k] {
            sources.push(s);
        }
    }
    for (i, s) in sources.iter().enumerate() {
        if let Some(o) = sources[..i].iter().find(|o| o.session == s.session) {
            return Err(bad(
                path,
                &s.key,
                format!("session {} is also named by {}", s.session, o.key),
            ));
        }
    }
    Ok(sources)
}

/// A stage's parameters: a JSON file (`config`) or inline (`params`), else the defaults.
fn json_config<T: for<'de> Deserialize<'de> + Default>(
    file: &Path,
    key: &str,
    cfg: Option<&Path>,
    inline: Option<T>,
) -> anyhow::Result<T> {
    match (cfg, inline) {
        (Some(_), Some(_)) => Err(bad(file, key, "give `config` or `params`, not both")),
        (None, Some(p)) => Ok(p),
        (None, None) => Ok(T::default()),
        (Some(c), None) => {
            let text = std::fs::read_to_string(c).map_err(|e| {
                bad(
                    file,
                    &format!("{key}.config"),
                    format!("{}: {e}", c.display()),
                )
            })?;
            serde_json::from_str(&text).map_err(|e| {
                bad(
                    file,
                    &format!("{key}.config"),
                    format!("{}: not a valid configuration: {e}", c.display()),
                )
            })
        }
    }
}

/// A network configuration named at `key`: a built-in name, or a file relative to the pipeline's
/// folder; returns what `ModelConfig::load` takes (the name, or the absolute path) and the
/// configuration.
fn network_config(
    path: &Path,
    dir: &Path,
    key: &str,
    name: &str,
) -> anyhow::Result<(String, lts_model::ModelConfig)> {
    let spec = if lts_model::ModelConfig::named(name).is_some() {
        name.to_owned()
    } else {
        let p = dir.join(name);
        if !p.is_file() {
            return Err(bad(
                path,
                key,
                format!(
                    "{}: no such file (or use paper, small, demo, tiny)",
                    p.display()
                ),
            ));
        }
        p.display().to_string()
    };
    let config = lts_model::ModelConfig::load(&spec).map_err(|e| bad(path, key, e))?;
    Ok((spec, config))
}

/// `[train]`: its paths resolved, its sessions checked, its network configuration found.
fn resolve_train(path: &Path, dir: &Path, t: &mut TrainSpec) -> anyhow::Result<TrainConfigRef> {
    t.out = dir.join(&t.out);
    for s in t.sessions.iter() {
        SessionId::new(s).map_err(|e| bad(path, "train.sessions", e))?;
    }
    for s in t.validate.iter() {
        SessionId::new(s).map_err(|e| bad(path, "train.validate", e))?;
    }
    let name = t.config.clone().unwrap_or_else(|| "paper".into());
    let (spec, _) = network_config(path, dir, "train.config", &name)?;
    Ok(TrainConfigRef { spec })
}

/// `[predict]`: its model (default: `[train] out`, given as `train_out`) and sessions checked.
fn resolve_predict(
    path: &Path,
    dir: &Path,
    p: &mut PredictSpec,
    train_out: Option<&Path>,
) -> anyhow::Result<()> {
    match (&p.model, train_out) {
        (Some(m), _) => p.model = Some(dir.join(m)),
        (None, Some(out)) => p.model = Some(out.to_path_buf()),
        (None, None) => {
            return Err(bad(
                path,
                "predict.model",
                "needed when the pipeline has no [train] stage",
            ));
        }
    }
    match &p.sessions {
        Some(SessionsSpec::Word(w)) if w != "all" => {
            return Err(bad(
                path,
                "predict.sessions",
                format!("{w:?}: want \"all\" or a list of session ids"),
            ));
        }
        Some(SessionsSpec::List(l)) => {
            for s in l {
                SessionId::new(s).map_err(|e| bad(path, "predict.sessions", e))?;
            }
        }
        _ => {}
    }
    if p.batch == Some(0) {
        return Err(bad(path, "predict.batch", "want at least 1"));
    }
    if p.rotations.is_some_and(|r| !(1..=64).contains(&r)) {
        return Err(bad(path, "predict.rotations", "want 1 to 64"));
    }
    Ok(())
}

/// `[[export]]`, `[history]` and `[view]`: output paths resolved, ids and numbers checked;
/// `[map]`'s numbers too.
fn resolve_outputs(path: &Path, dir: &Path, file: &mut PipelineFile) -> anyhow::Result<()> {
    if let Some(m) = &file.map {
        m.params().validate().map_err(|e| bad(path, "map", e))?;
    }
    for (i, e) in file.export.iter_mut().enumerate() {
        let key = format!("export[{i}].session");
        match (&e.session, e.what) {
            (Some(s), _) => {
                SessionId::new(s).map_err(|x| bad(path, &key, x))?;
            }
            (None, Some(ExportWhat::Map)) => {}
            (None, _) => return Err(bad(path, &key, "missing (only what = \"map\" needs none)")),
        }
        e.out = dir.join(&e.out);
    }
    if let Some(h) = file.history.as_mut() {
        h.out = dir.join(&h.out);
        if let Some(t) = h.tile_size
            && !(t.is_finite() && t > 0.0)
        {
            return Err(bad(
                path,
                "history.tile_size",
                "want a positive number of metres",
            ));
        }
        if let Some([x0, y0, x1, y1]) = h.bbox
            && !(x0 < x1 && y0 < y1)
        {
            return Err(bad(
                path,
                "history.bbox",
                "want [xmin, ymin, xmax, ymax] with xmin < xmax and ymin < ymax",
            ));
        }
    }
    if let Some(v) = file.view.as_mut() {
        v.save = dir.join(&v.save);
        v.png = v.png.as_ref().map(|p| dir.join(p));
        if let Some(s) = &v.session {
            SessionId::new(s).map_err(|e| bad(path, "view.session", e))?;
        }
    }
    Ok(())
}

/// `[protocol]` checked and resolved: areas, experiments, the network's configuration.
fn resolve_protocol(
    path: &Path,
    dir: &Path,
    spec: ProtocolSpec,
) -> anyhow::Result<crate::protocol::Protocol> {
    use crate::protocol::{AreaSpec, ExperimentSpec, Protocol};
    if spec.areas.is_empty() {
        return Err(bad(
            path,
            "protocol.areas",
            "want at least one [[protocol.areas]]",
        ));
    }
    let mut areas: Vec<AreaSpec> = Vec::new();
    for (i, a) in spec.areas.iter().enumerate() {
        let key = format!("protocol.areas[{i}]");
        SiteId::new(&a.site).map_err(|e| bad(path, &format!("{key}.site"), e))?;
        if areas.iter().any(|o| o.name == a.site) {
            return Err(bad(
                path,
                &format!("{key}.site"),
                format!("{} is named twice", a.site),
            ));
        }
        let mut sim = match (&a.config, a.size) {
            (Some(_), Some(_)) => {
                return Err(bad(path, &key, "give `size` or `config`, not both"));
            }
            (Some(c), None) => {
                let c = dir.join(c);
                let text = std::fs::read_to_string(&c).map_err(|e| {
                    bad(
                        path,
                        &format!("{key}.config"),
                        format!("{}: {e}", c.display()),
                    )
                })?;
                serde_json::from_str::<lts_sim::SimConfig>(&text).map_err(|e| {
                    bad(
                        path,
                        &format!("{key}.config"),
                        format!("{}: not a simulator configuration: {e}", c.display()),
                    )
                })?
            }
            (None, Some(AreaSize::Large)) => lts_sim::SimConfig::default(),
            (None, Some(AreaSize::Small) | None) => lts_sim::SimConfig::small(),
        };
        sim.seed = a.seed;
        sim.sessions = a.sessions.unwrap_or(5);
        sim.validate().map_err(|e| bad(path, &key, e))?;
        areas.push(AreaSpec {
            name: a.site.clone(),
            sim,
        });
    }
    let experiments: Vec<ExperimentSpec> = if spec.experiments.is_empty() {
        areas
            .iter()
            .take(2)
            .enumerate()
            .map(|(k, a)| ExperimentSpec {
                name: format!("exp{}", k + 1),
                area: a.name.clone(),
                session: "s00".into(),
            })
            .collect()
    } else {
        let mut v: Vec<ExperimentSpec> = Vec::new();
        for (i, e) in spec.experiments.iter().enumerate() {
            let key = format!("protocol.experiments[{i}]");
            crate::protocol::model_id(&e.name, "lts-net")
                .map_err(|x| bad(path, &format!("{key}.name"), x))?;
            if v.iter().any(|o| o.name == e.name) {
                return Err(bad(
                    path,
                    &format!("{key}.name"),
                    format!("{} is named twice", e.name),
                ));
            }
            let Some((area, session)) = e.train.split_once('/') else {
                return Err(bad(
                    path,
                    &format!("{key}.train"),
                    format!("{:?}: want AREA/SESSION", e.train),
                ));
            };
            if !areas.iter().any(|a| a.name == area) {
                return Err(bad(
                    path,
                    &format!("{key}.train"),
                    format!("{area} is not one of the areas"),
                ));
            }
            SessionId::new(session).map_err(|x| bad(path, &format!("{key}.train"), x))?;
            v.push(ExperimentSpec {
                name: e.name.clone(),
                area: area.into(),
                session: session.into(),
            });
        }
        v
    };
    let model_name = spec.config.clone().unwrap_or_else(|| "small".into());
    let (_, mut model) = network_config(path, dir, "protocol.config", &model_name)?;
    if let Some(e) = spec.epochs {
        if e == 0 {
            return Err(bad(path, "protocol.epochs", "want at least 1"));
        }
        model.train.epochs = e;
    }
    Ok(Protocol {
        out: dir.join(&spec.out),
        areas,
        experiments,
        model,
        model_name,
        maps_per_area: spec.maps_per_area,
        title: spec
            .title
            .unwrap_or_else(|| "LTS-NET protocol on simulated areas".into()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn globs() {
        assert!(glob_match("*.mcap", "s00.mcap"));
        assert!(!glob_match("*.mcap", "s00.truth.ply"));
        assert!(glob_match("s??.mcap", "s01.mcap"));
        assert!(!glob_match("s?.mcap", "s01.mcap"));
        assert!(glob_match("*", "x"));
        assert!(glob_match("a*b*c", "aXbYc"));
        assert!(!glob_match("a*b*c", "aXbY"));
    }

    #[test]
    fn unknown_key_names_table_and_key() {
        let dir = tempfile::tempdir().expect("dir");
        let p = dir.path().join("p.toml");
        std::fs::write(&p, "site = \"lot\"\n[train]\nout = \"m\"\nepocs = 3\n").expect("write");
        let e = Pipeline::load(&p).expect_err("unknown key").to_string();
        assert!(e.contains("p.toml: line 4: key `train.epocs`"), "{e}");
        assert!(!e.contains('\n'), "{e}");
    }

    #[test]
    fn the_shipped_pipelines_parse() {
        for (name, text) in [
            ("quick.toml", include_str!("../../../pipelines/quick.toml")),
            (
                "site.example.toml",
                include_str!("../../../pipelines/site.example.toml"),
            ),
        ] {
            let f: PipelineFile = toml::from_str(text)
                .map_err(|e| toml_error(Path::new(name), text, &e))
                .expect("a valid pipeline");
            assert!(f.ingest.is_some() && f.train.is_some(), "{name}");
        }
        let paper = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../pipelines/paper.toml");
        let p = Pipeline::load(&paper).expect("paper.toml loads");
        let proto = p.protocol.expect("a protocol");
        assert_eq!(proto.areas.len(), 2);
        assert_eq!(proto.experiments.len(), 2);
        assert_eq!(proto.experiments[1].area, "area2");
        // The smaller protocols: Exp. 1 on the small areas, two maps of each scored, with the
        // `small` network (2048 points a submap) and the paper's own (4096, 60 epochs).
        for (name, points, epochs) in [("paper-small.toml", 2048, 40), ("paper-net.toml", 4096, 60)]
        {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../pipelines")
                .join(name);
            let p = Pipeline::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
            let proto = p.protocol.expect("a protocol");
            assert_eq!(proto.experiments.len(), 1, "{name}");
            assert_eq!(proto.maps_per_area, Some(2), "{name}");
            assert_eq!(proto.model.submap.points, points, "{name}");
            assert_eq!(proto.model.train.epochs, epochs, "{name}");
        }
    }

    #[test]
    fn array_tables_are_indexed() {
        let text = "site = \"a\"\n[[sources.files]]\npath = \"x\"\n[[sources.files]]\nbogus = 1\n";
        let pos = text.find("bogus").expect("pos");
        assert_eq!(table_at(text, pos).as_deref(), Some("sources.files[1]"));
    }
}
