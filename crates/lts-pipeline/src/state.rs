//! The run state: for every stage of a pipeline, the fingerprint of what it depended on when it
//! last completed. One JSON file, rewritten atomically after each completed stage (and after each
//! ingested or scored session), so a run killed at any point starts again where it stopped.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// The state file's format version.
pub const FORMAT: u32 = 1;

/// One stage's record.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    /// The fingerprint (parameters and lake state) when the stage last completed.
    pub inputs: Value,
    /// Per-session fingerprints, for the stages that work session by session.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub items: BTreeMap<String, Value>,
    /// When it completed.
    pub done_at: String,
    /// What it did.
    pub summary: String,
}

/// The whole state of a pipeline.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// [`FORMAT`].
    pub format: u32,
    /// The pipeline file.
    pub pipeline: String,
    /// Stage name -> record.
    pub stages: BTreeMap<String, StageRecord>,
}

impl RunState {
    /// Reads the state; an absent file is an empty state, and so is an unreadable one (with a
    /// warning: the state only saves work, the lake is the truth).
    pub fn load(path: &Path) -> RunState {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return RunState::default(),
            Err(e) => {
                tracing::warn!("{}: {e}; running every stage", path.display());
                return RunState::default();
            }
        };
        match serde_json::from_str::<RunState>(&text) {
            Ok(s) if s.format == FORMAT => s,
            Ok(s) => {
                tracing::warn!(
                    "{}: state format {} (this lts writes {FORMAT}); running every stage",
                    path.display(),
                    s.format
                );
                RunState::default()
            }
            Err(e) => {
                tracing::warn!(
                    "{}: not a pipeline state ({e}); running every stage",
                    path.display()
                );
                RunState::default()
            }
        }
    }

    /// Writes the state atomically (temporary file, fsync, rename).
    pub fn save(&mut self, path: &Path, pipeline: &Path) -> anyhow::Result<()> {
        self.format = FORMAT;
        self.pipeline = pipeline.display().to_string();
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
        }
        let text = serde_json::to_vec_pretty(self)?;
        lts_core::atomic::write_bytes_atomic(path, &text)
            .with_context(|| format!("{}: writing the pipeline state", path.display()))
    }
}

/// Where a pipeline's state lives: `<lake>/_lts_pipelines/<name>.json` for a local lake, else
/// `.<name>.lts-state.json` beside the pipeline file.
pub fn state_path(lake: &lts_lake::Lake, pipeline_dir: &Path, name: &str) -> PathBuf {
    match lake.local_root() {
        Some(root) => root.join("_lts_pipelines").join(format!("{name}.json")),
        None => pipeline_dir.join(format!(".{name}.lts-state.json")),
    }
}

/// Why `new` differs from `old`, in a few words: the top-level keys that changed and, for maps
/// keyed by session, which sessions are new, gone or changed.
pub fn why_changed(old: Option<&Value>, new: &Value) -> String {
    let Some(old) = old else {
        return "never run".into();
    };
    let (Some(o), Some(n)) = (old.as_object(), new.as_object()) else {
        return "inputs changed".into();
    };
    let list = |v: &[String]| -> String {
        if v.len() <= 4 {
            v.join(", ")
        } else {
            format!("{} and {} more", v[..3].join(", "), v.len() - 3)
        }
    };
    let mut parts = Vec::new();
    let keys: std::collections::BTreeSet<&String> = o.keys().chain(n.keys()).collect();
    for k in keys {
        let (a, b) = (o.get(k), n.get(k));
        if a == b {
            continue;
        }
        match (a.and_then(Value::as_object), b.and_then(Value::as_object)) {
            (Some(a), Some(b)) if k == "sessions" || k == "labels" => {
                let added: Vec<String> =
                    b.keys().filter(|x| !a.contains_key(*x)).cloned().collect();
                let gone: Vec<String> = a.keys().filter(|x| !b.contains_key(*x)).cloned().collect();
                let changed: Vec<String> = b
                    .iter()
                    .filter(|(x, v)| a.get(*x).is_some_and(|w| w != *v))
                    .map(|(x, _)| x.clone())
                    .collect();
                let mut s = Vec::new();
                if !added.is_empty() {
                    s.push(format!("{} new", list(&added)));
                }
                if !gone.is_empty() {
                    s.push(format!("{} gone", list(&gone)));
                }
                if !changed.is_empty() {
                    s.push(format!("{} changed", list(&changed)));
                }
                parts.push(format!("{k}: {}", s.join(", ")));
            }
            _ => parts.push(format!("{k} changed")),
        }
    }
    if parts.is_empty() {
        "inputs changed".into()
    } else {
        parts.join("; ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn why() {
        let a = serde_json::json!({"params": 1, "sessions": {"a": 1, "b": 2}});
        let b = serde_json::json!({"params": 2, "sessions": {"a": 1, "b": 3, "c": 1}});
        assert_eq!(
            why_changed(Some(&a), &b),
            "params changed; sessions: c new, b changed"
        );
        assert_eq!(why_changed(None, &b), "never run");
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().expect("dir");
        let p = dir.path().join("x/s.json");
        let mut s = RunState::default();
        s.stages.insert(
            "prep".into(),
            StageRecord {
                inputs: serde_json::json!({"a": 1}),
                ..Default::default()
            },
        );
        s.save(&p, Path::new("p.toml")).expect("save");
        assert_eq!(RunState::load(&p), s);
        assert_eq!(
            RunState::load(&dir.path().join("none")),
            RunState::default()
        );
    }
}
