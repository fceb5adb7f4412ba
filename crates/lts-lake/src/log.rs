//! Reading a table's Delta log commit by commit: what each commit added and removed, and the
//! `lts.*` entries of its commit info (which delta-rs does not give back).

use futures::TryStreamExt;
use object_store::ObjectStoreExt;
use serde_json::Value;

use crate::error::{LakeError, Result};
use crate::lake::Lake;
use crate::schema::TableSpec;

/// One commit of a table's log.
#[derive(Debug, Clone, PartialEq)]
pub struct LogCommit {
    /// The table version it made.
    pub version: i64,
    /// The `lts.*` entries of its commit info, when it has one.
    pub info: Option<serde_json::Map<String, Value>>,
    /// Paths of the data files it added (percent-decoded, relative to the table root).
    pub added: Vec<String>,
    /// Paths of the data files it removed.
    pub removed: Vec<String>,
}

impl Lake {
    /// Every commit of table `spec` still in its log (JSON commits; a checkpoint's history is
    /// gone with the JSON it replaced), oldest first.
    pub fn log_commits(&self, spec: &TableSpec) -> Result<Vec<LogCommit>> {
        let name = spec.name;
        let logs = self.block_on(async {
            let table = self.load(spec, None).await?;
            let store = table.object_store();
            let metas: Vec<_> = store
                .list(Some(&deltalake::Path::from("_delta_log")))
                .try_collect()
                .await
                .map_err(|e| LakeError::corrupt(name, format!("listing its log: {e}")))?;
            let mut logs = Vec::new();
            for meta in metas {
                let file = meta.location.filename().unwrap_or_default().to_owned();
                let Some(v) = file
                    .strip_suffix(".json")
                    .and_then(|stem| stem.parse::<i64>().ok())
                else {
                    continue;
                };
                let bytes = async { store.get(&meta.location).await?.bytes().await }
                    .await
                    .map_err(|e| LakeError::corrupt(name, format!("reading {file}: {e}")))?;
                logs.push((v, bytes));
            }
            Ok::<_, LakeError>(logs)
        })?;
        let mut out: Vec<LogCommit> = logs
            .into_iter()
            .map(|(version, bytes)| {
                let mut c = LogCommit {
                    version,
                    info: None,
                    added: Vec::new(),
                    removed: Vec::new(),
                };
                for line in String::from_utf8_lossy(&bytes).lines() {
                    let Ok(Value::Object(o)) = serde_json::from_str::<Value>(line) else {
                        continue;
                    };
                    if let Some(Value::Object(ci)) = o.get("commitInfo") {
                        c.info = Some(
                            ci.iter()
                                .filter(|(k, _)| k.starts_with("lts."))
                                .map(|(k, v)| (k.clone(), v.clone()))
                                .collect(),
                        );
                    }
                    let path = |key: &str| {
                        o.get(key)
                            .and_then(|a| a.get("path"))
                            .and_then(|p| p.as_str())
                            .map(percent_decode)
                    };
                    c.added.extend(path("add"));
                    c.removed.extend(path("remove"));
                }
                c
            })
            .collect();
        out.sort_by_key(|c| c.version);
        Ok(out)
    }
}

/// A log path as the file's path (Delta percent-encodes them).
fn percent_decode(s: &str) -> String {
    url::form_urlencoded::parse(format!("x={}", s.replace('+', "%2B")).as_bytes())
        .next()
        .map(|(_, v)| v.into_owned())
        .unwrap_or_else(|| s.to_owned())
}

/// The session ids a commit info lists under `lts.sessions`, in its order (ids that do not
/// validate are left out).
pub fn listed_sessions(info: &serde_json::Map<String, Value>) -> Vec<lts_core::SessionId> {
    info.get("lts.sessions")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|s| s.as_str().and_then(|s| lts_core::SessionId::new(s).ok()))
                .collect()
        })
        .unwrap_or_default()
}
