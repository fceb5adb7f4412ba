//! Checking that every data file the tables reference is there and whole.

use std::collections::BTreeMap;

use lts_core::SiteId;
use parquet::file::reader::{FileReader, SerializedFileReader};

use crate::error::Result;
use crate::files;
use crate::lake::Lake;
use crate::schema::{ALL_TABLES, POINTS, POSES};

/// What [`Lake::verify`] found.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct VerifyReport {
    /// Data files checked.
    pub files: usize,
    /// Rows read.
    pub rows: u64,
    /// Source recordings whose hash was checked.
    pub sources_checked: usize,
    /// Problems, one line each, naming the table and file or the session.
    pub problems: Vec<String>,
    /// Things that could not be checked (a source file moved away), one line each.
    pub notes: Vec<String>,
}

impl Lake {
    /// Checks every data file of the latest version of every table (restricted to `site`):
    /// present, of the size the log records, a readable Parquet file with the rows the log
    /// records; then, per session, that the points and poses add up to the catalog's counts and
    /// that the source files still present hash as recorded.
    pub fn verify(&self, site: Option<&SiteId>, check_sources: bool) -> Result<VerifyReport> {
        let mut rep = VerifyReport::default();
        let filter: Vec<(&str, &str)> = site.map(|s| ("site", s.as_str())).into_iter().collect();
        let mut rows_by: BTreeMap<(&str, String, String), u64> = BTreeMap::new();
        for spec in ALL_TABLES {
            let (table, list) = self.block_on(async {
                let t = self.load(spec, None).await?;
                let l = files::list_files(spec.name, &t, &filter).await?;
                Ok::<_, crate::LakeError>((t, l))
            })?;
            for f in &list {
                rep.files += 1;
                let fetched =
                    self.block_on(files::fetch(spec.name, &table, std::slice::from_ref(f)));
                let bytes = match fetched {
                    Ok(mut v) => v.pop().map(|(_, b)| b),
                    Err(e) => {
                        rep.problems.push(format!(
                            "{}/{}: missing or unreadable: {e}",
                            spec.name, f.path
                        ));
                        continue;
                    }
                };
                let Some(bytes) = bytes else { continue };
                if bytes.len() as i64 != f.size {
                    rep.problems.push(format!(
                        "{}/{}: {} bytes, the log says {}",
                        spec.name,
                        f.path,
                        bytes.len(),
                        f.size
                    ));
                    continue;
                }
                let reader = match SerializedFileReader::new(bytes.clone()) {
                    Ok(r) => r,
                    Err(e) => {
                        rep.problems.push(format!(
                            "{}/{}: not a readable Parquet file: {e}",
                            spec.name, f.path
                        ));
                        continue;
                    }
                };
                let n = reader.metadata().file_metadata().num_rows().max(0) as u64;
                if let Some(want) = f.num_records
                    && want as u64 != n
                {
                    rep.problems.push(format!(
                        "{}/{}: {n} rows, the log says {want}",
                        spec.name, f.path
                    ));
                }
                // Decode every row group: a flipped byte inside a page shows up here.
                match files::decode(spec.name, vec![(f.clone(), bytes)]) {
                    Ok(d) => {
                        let decoded: u64 = d
                            .iter()
                            .flat_map(|(_, b)| b.iter())
                            .map(|b| b.num_rows() as u64)
                            .sum();
                        if decoded != n {
                            rep.problems.push(format!(
                                "{}/{}: decoded {decoded} rows of {n}",
                                spec.name, f.path
                            ));
                        }
                    }
                    Err(e) => {
                        rep.problems.push(format!("{}/{}: {e}", spec.name, f.path));
                        continue;
                    }
                }
                rep.rows += n;
                if let (Some(s), Some(x)) = (f.partition.get("site"), f.partition.get("session")) {
                    *rows_by
                        .entry((spec.name, s.clone(), x.clone()))
                        .or_default() += n;
                }
            }
        }
        for r in self.sessions(site)? {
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
            if !check_sources {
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
}
