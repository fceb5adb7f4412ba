//! Finding and removing data files that no table version needs.
//!
//! A data file is needed when the latest snapshot references it or when any commit still in the
//! log added it (time travel to that version reads it). Files that no commit ever added were left
//! by interrupted jobs (or commits that lost a race) and are invisible to every reader: those are
//! what vacuum removes, with the spill folders (`_lts/tmp`) of ingests that died and the folders
//! of sharded jobs that were committed (`_lts/jobs/<job>` with `committed.json`).
//!
//! It works on folders and on object storage alike: the tables' objects are listed through the
//! lake's object store and compared with every path the logs mention. Only files older than a
//! retention period go: a younger unreferenced file may belong to a write still under way
//! (its commit comes after its files).

use std::collections::BTreeSet;

use futures::TryStreamExt;
use object_store::ObjectStoreExt;
use std::path::{Path, PathBuf};

use crate::error::{LakeError, Result};
use crate::files;
use crate::lake::Lake;
use crate::schema::ALL_TABLES;

/// What [`Lake::vacuum`] found (and removed unless it was a dry run).
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct VacuumReport {
    /// Files no commit references, older than the retention period, as paths on disk (a folder
    /// lake) or URLs (object storage); and folders: spill folders of dead ingests, committed
    /// jobs.
    pub unreferenced: Vec<String>,
    /// Their total size in bytes.
    pub bytes: u64,
    /// Unreferenced files left because they are younger than the retention period.
    pub too_young: usize,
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
    report.unreferenced.push(dir.display().to_string());
    Ok(())
}

impl Lake {
    /// Lists (and unless `dry_run`, deletes) data files that no commit references and that are
    /// older than `retention`, with the spill folders of dead ingests and the folders of
    /// committed jobs.
    pub fn vacuum(&self, dry_run: bool, retention: std::time::Duration) -> Result<VacuumReport> {
        let mut report = VacuumReport {
            removed: !dry_run,
            ..Default::default()
        };
        let store = self.root_store()?;
        let cutoff = chrono::Utc::now()
            - chrono::Duration::from_std(retention).unwrap_or(chrono::Duration::MAX);
        for spec in ALL_TABLES {
            // Every file any commit still in the log adds or removes.
            let mut referenced: BTreeSet<String> = self
                .log_commits(spec)?
                .into_iter()
                .flat_map(|c| c.added.into_iter().chain(c.removed))
                .collect();
            let active = self.block_on(async {
                let t = self.load(spec, None).await?;
                files::list_files(spec.name, &t, &[]).await
            })?;
            referenced.extend(active.into_iter().map(|f| f.path));
            let err = |e: object_store::Error| LakeError::DataFile {
                table: spec.name.to_owned(),
                file: String::new(),
                message: format!("listing: {e}"),
            };
            let prefix = object_store::path::Path::from(spec.name);
            let objects: Vec<object_store::ObjectMeta> = self
                .block_on(store.list(Some(&prefix)).try_collect())
                .map_err(err)?;
            let log = format!("{}/_delta_log/", spec.name);
            let table = format!("{}/", spec.name);
            for obj in objects {
                let key = obj.location.to_string();
                let Some(rel) = key.strip_prefix(&table) else {
                    continue;
                };
                if key.starts_with(&log) || referenced.contains(rel) {
                    continue;
                }
                if obj.last_modified > cutoff {
                    report.too_young += 1;
                    continue;
                }
                report.bytes += obj.size;
                if !dry_run {
                    self.block_on(store.delete(&obj.location)).map_err(|e| {
                        LakeError::DataFile {
                            table: spec.name.to_owned(),
                            file: rel.to_owned(),
                            message: format!("removing: {e}"),
                        }
                    })?;
                }
                report.unreferenced.push(self.show(&key));
            }
        }
        let Some(root) = self.local_root().map(Path::to_path_buf) else {
            self.vacuum_remote_jobs(&store, dry_run, &mut report)?;
            report.unreferenced.sort();
            return Ok(report);
        };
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

    /// An object key of the lake as people read it: a path on disk, or the object's URL.
    fn show(&self, key: &str) -> String {
        match self.local_root() {
            Some(root) => root.join(key).display().to_string(),
            None => format!("{}{key}", self.root()),
        }
    }

    /// The objects of committed jobs on object storage (`_lts/jobs/<job>/...` beside a
    /// `committed.json`).
    fn vacuum_remote_jobs(
        &self,
        store: &deltalake::logstore::ObjectStoreRef,
        dry_run: bool,
        report: &mut VacuumReport,
    ) -> Result<()> {
        let err = |e: object_store::Error| LakeError::Location {
            location: format!("{}{}", self.root(), crate::jobs::JOBS_DIR),
            message: e.to_string(),
        };
        let prefix = object_store::path::Path::from(crate::jobs::JOBS_DIR);
        let objects: Vec<object_store::ObjectMeta> = self
            .block_on(store.list(Some(&prefix)).try_collect())
            .map_err(err)?;
        let job_of = |key: &str| -> Option<String> {
            let rest = key.strip_prefix(crate::jobs::JOBS_DIR)?.strip_prefix('/')?;
            Some(rest.split('/').next()?.to_owned())
        };
        let committed: BTreeSet<String> = objects
            .iter()
            .filter_map(|o| {
                let key = o.location.to_string();
                let job = job_of(&key)?;
                (key == format!(
                    "{}/{job}/{}",
                    crate::jobs::JOBS_DIR,
                    crate::jobs::COMMITTED_FILE
                ))
                .then_some(job)
            })
            .collect();
        for job in &committed {
            for o in objects
                .iter()
                .filter(|o| job_of(o.location.as_ref()).as_ref() == Some(job))
            {
                report.bytes += o.size;
                if !dry_run {
                    self.block_on(store.delete(&o.location)).map_err(err)?;
                }
            }
            report
                .unreferenced
                .push(self.show(&format!("{}/{job}", crate::jobs::JOBS_DIR)));
        }
        Ok(())
    }
}
