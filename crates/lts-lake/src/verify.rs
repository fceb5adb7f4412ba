//! Checking that every data file the tables reference is there and holds the bytes written.
//!
//! Each file written since checksums exist records its SHA-256 in its name ([`crate::checksum`]):
//! verify recomputes it, streaming, files in parallel, so any changed byte is found in time
//! proportional to the bytes. Older files cannot be checked that way: they are decoded (which
//! finds damage that breaks the encoding, not a changed value) and reported as unverifiable.

use std::collections::BTreeMap;
use std::path::Path;

use futures::StreamExt;
use lts_core::SiteId;
use object_store::ObjectStoreExt;
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use crate::error::Result;
use crate::files::{self, DataFile};
use crate::hash::hex;
use crate::lake::Lake;
use crate::schema::{ALL_TABLES, POINTS, POSES, TableSpec};

/// How thoroughly [`Lake::verify`] looks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VerifyDepth {
    /// Every file present with the size the log records (no data read).
    Quick,
    /// Also every file's SHA-256 recomputed (files without one decoded instead).
    Full,
}

/// A data file whose bytes are not the ones the log says were written.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct DamagedFile {
    /// The table.
    pub table: String,
    /// The file, relative to the table's root.
    pub path: String,
    /// Its site partition, where the table has one.
    pub site: Option<String>,
    /// Its session partition, where the table has one.
    pub session: Option<String>,
    /// Rows the log says it holds.
    pub rows: Option<u64>,
    /// What is wrong with it.
    pub problem: String,
}

impl DamagedFile {
    /// What the file holds, for people: "the labels of session lot/s01 (3 rows)".
    pub fn holds(&self) -> String {
        let what = match self.table.as_str() {
            "points" => "the raw points",
            "poses" => "the scan poses",
            "sessions" => "the catalog rows",
            "prepared" => "the prepared points",
            "labels" => "the labels",
            "predictions" => "the predictions",
            other => other,
        };
        let of = match (&self.site, &self.session) {
            (Some(site), Some(s)) => format!(" of session {site}/{s}"),
            (Some(site), None) => format!(" of site {site}"),
            _ => String::new(),
        };
        let rows = self
            .rows
            .map(|r| format!(" ({r} rows)"))
            .unwrap_or_default();
        format!("{what}{of}{rows}")
    }

    /// One line: table, file, what it holds and what is wrong.
    pub fn line(&self) -> String {
        format!(
            "{}/{}: {} ({})",
            self.table,
            self.path,
            self.problem,
            self.holds()
        )
    }
}

/// What [`Lake::verify`] found.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct VerifyReport {
    /// Data files checked.
    pub files: usize,
    /// Their size in bytes, as the log records it.
    pub bytes: u64,
    /// Rows they hold, as the log records it.
    pub rows: u64,
    /// Files whose SHA-256 was recomputed and matched.
    pub checksummed: usize,
    /// Files written before checksums existed (decoded, but a changed value cannot be found in
    /// them), one path each as `table/path`.
    pub unverifiable: Vec<String>,
    /// Source recordings whose hash was checked.
    pub sources_checked: usize,
    /// Damaged or missing data files.
    pub damaged: Vec<DamagedFile>,
    /// Every problem, one line each, naming the table and file or the session (damaged files
    /// included).
    pub problems: Vec<String>,
    /// Things that could not be checked (a source file moved away), one line each.
    pub notes: Vec<String>,
}

/// The outcome of checking one file's bytes.
enum FileCheck {
    Sound { checksummed: bool },
    Damaged(String),
}

impl Lake {
    /// Checks every data file of the latest version of every table (restricted to `site`):
    /// present and of the size the log records; with [`VerifyDepth::Full`], holding the bytes
    /// its recorded SHA-256 says (older files: decoding, with the rows the log records). Then,
    /// per session, that the points and poses add up to the catalog's counts and, with
    /// `check_sources`, that the source files still present hash as recorded.
    pub fn verify(
        &self,
        site: Option<&SiteId>,
        depth: VerifyDepth,
        check_sources: bool,
    ) -> Result<VerifyReport> {
        let mut rep = VerifyReport::default();
        let filter: Vec<(&str, &str)> = site.map(|s| ("site", s.as_str())).into_iter().collect();
        let mut rows_by: BTreeMap<(&str, String, String), u64> = BTreeMap::new();
        for spec in ALL_TABLES {
            let (table, list) = self.block_on(async {
                let t = self.load(spec, None).await?;
                let l = files::list_files(spec.name, &t, &filter).await?;
                Ok::<_, crate::LakeError>((t, l))
            })?;
            let checks = self.check_files(spec, &table, &list, depth);
            for (f, check) in list.iter().zip(checks) {
                rep.files += 1;
                rep.bytes += f.size.max(0) as u64;
                let rows = f.num_records.map(|n| n as u64);
                match check {
                    FileCheck::Sound { checksummed } => {
                        if checksummed {
                            rep.checksummed += 1;
                        } else if depth == VerifyDepth::Full {
                            rep.unverifiable.push(format!("{}/{}", spec.name, f.path));
                        }
                    }
                    FileCheck::Damaged(problem) => {
                        let d = DamagedFile {
                            table: spec.name.to_owned(),
                            path: f.path.clone(),
                            site: f.partition.get("site").cloned(),
                            session: f.partition.get("session").cloned(),
                            rows,
                            problem,
                        };
                        rep.problems.push(d.line());
                        rep.damaged.push(d);
                    }
                }
                let n = rows.unwrap_or(0);
                rep.rows += n;
                if let (Some(s), Some(x)) = (f.partition.get("site"), f.partition.get("session")) {
                    *rows_by
                        .entry((spec.name, s.clone(), x.clone()))
                        .or_default() += n;
                }
            }
        }
        if !rep.unverifiable.is_empty() {
            rep.notes.push(format!(
                "{} data files were written before lts recorded checksums: they decode, but a \
                 changed value in them cannot be found (rewriting them, e.g. by running the stage \
                 again, makes them verifiable)",
                rep.unverifiable.len()
            ));
        }
        // A damaged catalog file cannot be read: say so instead of failing.
        let sessions = match self.sessions(site) {
            Ok(s) => s,
            Err(e) => {
                rep.problems
                    .push(format!("the catalog cannot be read: {e}"));
                return Ok(rep);
            }
        };
        for r in sessions {
            let key = |t: &'static str| (t, r.site.to_string(), r.session.to_string());
            let points = rows_by.get(&key(POINTS.name)).copied().unwrap_or(0);
            if points != r.num_points {
                rep.problems.push(format!(
                    "session {}/{}: {points} points in the points table, the catalog says {}",
                    r.site, r.session, r.num_points
                ));
            }
            let poses = rows_by.get(&key(POSES.name)).copied().unwrap_or(0);
            if poses != r.num_scans as u64 {
                rep.problems.push(format!(
                    "session {}/{}: {poses} poses, the catalog says {} scans",
                    r.site, r.session, r.num_scans
                ));
            }
            if !check_sources || depth == VerifyDepth::Quick {
                continue;
            }
            for src in &r.sources {
                let path = std::path::Path::new(&src.path);
                if !path.exists() {
                    rep.notes.push(format!(
                        "session {}/{}: source {} is not there to check",
                        r.site, r.session, src.path
                    ));
                    continue;
                }
                rep.sources_checked += 1;
                match crate::hash::sha256_file(path) {
                    Ok(h) if h == src.sha256 => {}
                    Ok(h) => rep.problems.push(format!(
                        "session {}/{}: source {} has SHA-256 {h}, the catalog says {}",
                        r.site, r.session, src.path, src.sha256
                    )),
                    Err(e) => rep.problems.push(format!(
                        "session {}/{}: source {}: {e}",
                        r.site, r.session, src.path
                    )),
                }
            }
        }
        Ok(rep)
    }

    /// Checks `list`'s files of `spec` in parallel: from the folder with rayon on a local lake,
    /// streamed from the object store otherwise.
    fn check_files(
        &self,
        spec: &TableSpec,
        table: &deltalake::DeltaTable,
        list: &[DataFile],
        depth: VerifyDepth,
    ) -> Vec<FileCheck> {
        if let Some(root) = self.local_root() {
            let dir = root.join(spec.name);
            return list
                .par_iter()
                .map(|f| check_local(spec.name, &dir, f, depth))
                .collect();
        }
        let store = table.object_store();
        self.block_on(
            futures::stream::iter(list.iter().map(|f| {
                let store = store.clone();
                async move { check_remote(spec.name, &store, f, depth).await }
            }))
            .buffered(8)
            .collect::<Vec<_>>(),
        )
    }
}

/// The size check, then the bytes' check, of one file of a local lake.
fn check_local(table: &str, dir: &Path, f: &DataFile, depth: VerifyDepth) -> FileCheck {
    let path = dir.join(&f.path);
    let len = match std::fs::metadata(&path) {
        Ok(m) => m.len(),
        Err(e) => return FileCheck::Damaged(format!("missing or unreadable: {e}")),
    };
    if let Some(p) = wrong_size(len, f) {
        return FileCheck::Damaged(p);
    }
    if depth == VerifyDepth::Quick {
        return FileCheck::Sound { checksummed: false };
    }
    let Some(want) = crate::checksum::recorded(&f.path) else {
        return match std::fs::read(&path) {
            Ok(b) => decodes(table, f, bytes::Bytes::from(b)),
            Err(e) => FileCheck::Damaged(format!("unreadable: {e}")),
        };
    };
    match crate::hash::sha256_file(&path) {
        Ok(got) => compare(&got, want),
        Err(e) => FileCheck::Damaged(format!("unreadable: {e}")),
    }
}

/// The size check, then the bytes' check, of one file of a lake on object storage.
async fn check_remote(
    table: &str,
    store: &deltalake::logstore::ObjectStoreRef,
    f: &DataFile,
    depth: VerifyDepth,
) -> FileCheck {
    let location = match deltalake::Path::parse(&f.path) {
        Ok(l) => l,
        Err(e) => return FileCheck::Damaged(format!("not a valid object path: {e}")),
    };
    if depth == VerifyDepth::Quick {
        return match store.head(&location).await {
            Ok(meta) => match wrong_size(meta.size, f) {
                Some(p) => FileCheck::Damaged(p),
                None => FileCheck::Sound { checksummed: false },
            },
            Err(e) => FileCheck::Damaged(format!("missing or unreadable: {e}")),
        };
    }
    let got = match store.get(&location).await {
        Ok(g) => g,
        Err(e) => return FileCheck::Damaged(format!("missing or unreadable: {e}")),
    };
    if let Some(p) = wrong_size(got.meta.size, f) {
        return FileCheck::Damaged(p);
    }
    let Some(want) = crate::checksum::recorded(&f.path) else {
        return match got.bytes().await {
            Ok(b) => decodes(table, f, b),
            Err(e) => FileCheck::Damaged(format!("unreadable: {e}")),
        };
    };
    let mut h = Sha256::new();
    let mut stream = got.into_stream();
    while let Some(chunk) = stream.next().await {
        match chunk {
            Ok(c) => h.update(&c),
            Err(e) => return FileCheck::Damaged(format!("unreadable: {e}")),
        }
    }
    compare(&hex(&h.finalize()), want)
}

fn wrong_size(len: u64, f: &DataFile) -> Option<String> {
    (len as i64 != f.size).then(|| format!("{len} bytes, the log says {}", f.size))
}

fn compare(got: &str, want: &str) -> FileCheck {
    if got == want {
        FileCheck::Sound { checksummed: true }
    } else {
        FileCheck::Damaged(format!(
            "damaged: its SHA-256 is {got}, it was written as {want}"
        ))
    }
}

/// The check of a file without a recorded hash: it decodes, with the rows the log records.
fn decodes(table: &str, f: &DataFile, bytes: bytes::Bytes) -> FileCheck {
    match files::decode(table, vec![(f.clone(), bytes)]) {
        Ok(d) => {
            let decoded: u64 = d
                .iter()
                .flat_map(|(_, b)| b.iter())
                .map(|b| b.num_rows() as u64)
                .sum();
            match f.num_records {
                Some(want) if want as u64 != decoded => {
                    FileCheck::Damaged(format!("decoded {decoded} rows, the log says {want}"))
                }
                _ => FileCheck::Sound { checksummed: false },
            }
        }
        Err(e) => FileCheck::Damaged(format!("not a readable Parquet file: {e}")),
    }
}
