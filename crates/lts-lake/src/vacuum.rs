//! Finding and removing data files that no table version needs.
//!
//! A data file is needed when the latest snapshot references it or when any commit still in the
//! log added it (time travel to that version reads it). Files that no commit ever added were left
//! by interrupted jobs (or commits that lost a race) and are invisible to every reader: those are
//! what vacuum removes, with the spill folders (`_lts/tmp`) of ingests that died and the folders
//! of sharded jobs that were committed (`_lts/jobs/<job>` with `committed.json`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::error::{LakeError, Result};
use crate::files;
use crate::lake::Lake;
use crate::schema::ALL_TABLES;

/// What [`Lake::vacuum`] found (and removed unless it was a dry run).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct VacuumReport {
    /// Files no commit references, as paths on disk (and folders: spill folders of dead ingests,
    /// committed jobs).
    pub unreferenced: Vec<PathBuf>,
    /// Their total size in bytes.
    pub bytes: u64,
    /// Whether they were removed.
    pub removed: bool,
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let p = entry.path();
        let name = entry.file_name();
        if name == "_delta_log" {
            continue;
        }
        if entry.file_type()?.is_dir() {
            walk(&p, out)?;
        } else {
            out.push(p);
        }
    }
    Ok(())
}

/// Counts a leftover folder's bytes into `report` and lists it; removes it unless `dry_run`.
fn remove_folder(dir: PathBuf, dry_run: bool, report: &mut VacuumReport) -> Result<()> {
    let mut files = Vec::new();
    let _ = walk(&dir, &mut files);
    report.bytes += files
        .iter()
        .filter_map(|f| std::fs::metadata(f).ok())
        .map(|m| m.len())
        .sum::<u64>();
    if !dry_run {
        std::fs::remove_dir_all(&dir).map_err(|e| LakeError::Io {
            path: dir.display().to_string(),
            source: e,
        })?;
    }
    report.unreferenced.push(dir);
    Ok(())
}

/// Paths of data files added by any commit JSON in `log_dir`.
fn added_in_log(log_dir: &Path) -> std::io::Result<BTreeSet<String>> {
    let mut out = BTreeSet::new();
    for entry in std::fs::read_dir(log_dir)? {
        let p = entry?.path();
        if p.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let text = std::fs::read_to_string(&p)?;
        for line in text.lines() {
            let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
                continue;
            };
            for key in ["add", "remove"] {
                if let Some(path) = v
                    .get(key)
                    .and_then(|a| a.get("path"))
                    .and_then(|p| p.as_str())
                {
                    out.insert(percent_decode(path));
                }
            }
        }
    }
    Ok(out)
}

fn percent_decode(s: &str) -> String {
    url::form_urlencoded::parse(format!("x={}", s.replace('+', "%2B")).as_bytes())
        .next()
        .map(|(_, v)| v.into_owned())
        .unwrap_or_else(|| s.to_owned())
}

impl Lake {
    /// Lists (and unless `dry_run`, deletes) data files that no commit references.
    pub fn vacuum(&self, dry_run: bool) -> Result<VacuumReport> {
        let Some(root) = self.local_root() else {
            return Err(LakeError::Location {
                location: self.root().to_string(),
                message: "vacuum works on lake folders only; on object storage, expire \
                          unreferenced objects with the store's lifecycle rules"
                    .into(),
            });
        };
        let mut report = VacuumReport {
            removed: !dry_run,
            ..Default::default()
        };
        for spec in ALL_TABLES {
            let dir = root.join(spec.name);
            let io = |e| LakeError::Io {
                path: dir.display().to_string(),
                source: e,
            };
            let mut referenced = added_in_log(&dir.join("_delta_log")).map_err(io)?;
            let active = self.block_on(async {
                let t = self.load(spec, None).await?;
                files::list_files(spec.name, &t, &[]).await
            })?;
            referenced.extend(active.into_iter().map(|f| f.path));
            let mut on_disk = Vec::new();
            walk(&dir, &mut on_disk).map_err(io)?;
            for p in on_disk {
                let rel = p
                    .strip_prefix(&dir)
                    .map(|r| r.to_string_lossy().replace('\\', "/"))
                    .unwrap_or_default();
                if referenced.contains(&rel) {
                    continue;
                }
                report.bytes += std::fs::metadata(&p).map(|m| m.len()).unwrap_or(0);
                if !dry_run {
                    std::fs::remove_file(&p).map_err(|e| LakeError::Io {
                        path: p.display().to_string(),
                        source: e,
                    })?;
                }
                report.unreferenced.push(p);
            }
        }
        // Spill folders of ingests that died (their lock is free).
        let tmp = root.join("_lts").join("tmp");
        if let Ok(entries) = std::fs::read_dir(&tmp) {
            for e in entries.flatten() {
                let dir = e.path();
                if !dir.is_dir() {
                    continue;
                }
                let in_use = std::fs::File::open(dir.join(".lock"))
                    .map(|f| matches!(f.try_lock(), Err(std::fs::TryLockError::WouldBlock)))
                    .unwrap_or(false);
                if in_use {
                    continue;
                }
                remove_folder(dir, dry_run, &mut report)?;
            }
        }
        // Sharded jobs whose results were committed: their task files are in the tables now.
        // Jobs not committed yet are work in progress and stay.
        let jobs = root.join(crate::jobs::JOBS_DIR);
        if let Ok(entries) = std::fs::read_dir(&jobs) {
            for e in entries.flatten() {
                let dir = e.path();
                if !dir.join(crate::jobs::COMMITTED_FILE).is_file() {
                    continue;
                }
                remove_folder(dir, dry_run, &mut report)?;
            }
        }
        report.unreferenced.sort();
        Ok(report)
    }
}
