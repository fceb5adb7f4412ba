//! The `ingest` stage: every source of the pipeline that is new or changed since it was
//! ingested becomes a session (recorded after each session, so a killed run goes on where it
//! stopped).

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::Context as _;
use lts_ingest::IngestOptions;
use lts_lake::SessionRecord;
use serde_json::{Value, json};

use super::{Runner, Stage, list, say, sha_of, stat};
use crate::plans::ingest::{IngestPlan, ingest};

/// `[ingest]`.
pub struct IngestStage;

/// One source's fingerprint without its content hash: the files' sizes and times, and the
/// parameters.
fn ingest_item(r: &Runner<'_>, k: usize) -> anyhow::Result<(Value, Value)> {
    let src = &r.p.sources[k];
    let mut files = Vec::new();
    for f in &src.files {
        let s = stat(f);
        if s.is_null() {
            return Err(r.err(
                &format!("{}.path", src.key),
                format!("{}: no such file", f.display()),
            ));
        }
        files.push(s);
    }
    let voxel = r.p.file.ingest.as_ref().and_then(|i| i.voxel);
    let params = json!({
        "recorded_at": src.recorded_at,
        "cloud_topic": src.cloud_topic,
        "pose_topic": src.pose_topic,
        "poses": src.poses.as_deref().map(stat),
        "voxel": voxel,
    });
    Ok((Value::from(files), params))
}

impl Stage for IngestStage {
    fn name(&self) -> String {
        "ingest".into()
    }

    /// The sources' files (size and time) and parameters, before their content is hashed.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let mut items = serde_json::Map::new();
        for (k, src) in r.p.sources.iter().enumerate() {
            let (files, params) = ingest_item(r, k)?;
            items.insert(
                src.session.to_string(),
                json!({"files": files, "params": params}),
            );
        }
        Ok(json!({ "sessions": items }))
    }

    /// Decides source by source: a session whose files, parameters and content are as
    /// recorded is left alone; the others are ingested, and recorded one by one.
    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let name = "ingest";
        let started = Instant::now();
        let p = r.p;
        let replace_changed = p
            .file
            .ingest
            .as_ref()
            .and_then(|i| i.replace_changed)
            .unwrap_or(true);
        let voxel = p.file.ingest.as_ref().and_then(|i| i.voxel);
        let records = r.records()?;
        let old_items = r.old_items(name);
        let mut items: BTreeMap<String, Value> = BTreeMap::new();
        let mut todo: Vec<(usize, String, Value, bool)> = Vec::new();
        let (mut unchanged, mut same_content) = (0, 0);
        for (k, src) in p.sources.iter().enumerate() {
            let id = src.session.to_string();
            let (files, params) = ingest_item(r, k)?;
            let rec = records.iter().find(|r| r.session == src.session);
            let lake_sha: Option<Vec<String>> = rec.map(|r| {
                let mut v: Vec<String> = r.sources.iter().map(|s| s.sha256.clone()).collect();
                v.sort();
                v
            });
            let old = old_items.get(&id);
            if let (Some(ls), Some(o)) = (&lake_sha, old)
                && o["files"] == files
                && o["params"] == params
                && o["sha256"] == json!(ls)
            {
                items.insert(id, o.clone());
                unchanged += 1;
                continue;
            }
            // Hash the content (again only when a file's size or time changed).
            let mut sha: Vec<String> = if let Some(o) = old.filter(|o| o["files"] == files)
                && let Some(a) = o["sha256"].as_array()
            {
                a.iter()
                    .filter_map(|v| v.as_str().map(str::to_owned))
                    .collect()
            } else {
                let mut v = Vec::new();
                for f in &src.files {
                    let h = sha_of(f);
                    let Some(h) = h.as_str() else {
                        return Err(r.err(
                            &format!("{}.path", src.key),
                            format!("{}: cannot be read", f.display()),
                        ));
                    };
                    v.push(h.to_owned());
                }
                v
            };
            sha.sort();
            let item = json!({"files": files, "params": params, "sha256": sha});
            let recorded_ok = |r: &SessionRecord| match &src.recorded_at {
                None => true,
                Some(t) => chrono::DateTime::parse_from_rfc3339(t)
                    .is_ok_and(|t| t.with_timezone(&chrono::Utc) == r.recorded_at),
            };
            let why = match rec {
                None => "new".to_owned(),
                Some(_) if lake_sha.as_ref() != Some(&sha) => {
                    if !replace_changed {
                        return Err(r.err(
                            &src.key,
                            format!(
                                "session {id}: its recording differs from the one in the lake (SHA-256); set [ingest] replace_changed = true to replace it"
                            ),
                        ));
                    }
                    "its recording changed".to_owned()
                }
                Some(r) if r.voxel_m != voxel => "its voxel size changed".to_owned(),
                Some(r) if !recorded_ok(r) => "its recorded_at changed".to_owned(),
                Some(_) if old.is_some_and(|o| o["params"] != params) => {
                    "its ingest parameters changed".to_owned()
                }
                Some(_) => {
                    items.insert(id, item);
                    same_content += 1;
                    continue;
                }
            };
            todo.push((k, why, item, rec.is_some()));
        }
        let gone: Vec<String> = records
            .iter()
            .filter(|r| !p.sources.iter().any(|s| s.session == r.session))
            .map(|r| r.session.to_string())
            .collect();
        let mut kept = Vec::new();
        if unchanged > 0 {
            kept.push(format!("{unchanged} sessions unchanged since the last run"));
        }
        if same_content > 0 {
            kept.push(format!(
                "{same_content} already in the lake with the same content (SHA-256)"
            ));
        }
        if !gone.is_empty() {
            kept.push(format!(
                "{} in the lake but not in the sources, left as they are",
                list(&gone)
            ));
        }
        let inputs = json!({"sessions": items.clone()});
        if todo.is_empty() {
            let why = kept.join("; ");
            if same_content > 0 || r.old.stages.get(name).is_none_or(|r| r.items != items) {
                r.record(name, inputs, items, &why)?;
            }
            r.skipped(name, &why)?;
            return Ok(());
        }
        let why = todo
            .iter()
            .map(|(k, w, _, _)| format!("{} {w}", p.sources[*k].session))
            .collect::<Vec<_>>()
            .join(", ");
        if !r.begin(name, &why)? {
            return Ok(());
        }
        let mut did = Vec::new();
        for (k, _, item, replace) in todo {
            let src = &p.sources[k];
            let mut options = IngestOptions::new(p.site.clone(), src.session.clone());
            options.recorded_at = src
                .recorded_at
                .as_deref()
                .map(|t| {
                    chrono::DateTime::parse_from_rfc3339(t).map(|t| t.with_timezone(&chrono::Utc))
                })
                .transpose()
                .with_context(|| format!("{}: {}.recorded_at", p.path.display(), src.key))?;
            options.cloud_topic = src.cloud_topic.clone();
            options.pose_topic = src.pose_topic.clone();
            options.poses_file = src.poses.clone();
            options.voxel_m = voxel;
            options.replace = replace;
            let plan = IngestPlan {
                options,
                files: src.files.clone(),
            };
            let sum = ingest(&r.lake, &plan, r.progress).with_context(|| {
                format!(
                    "{}: {}: ingesting {}",
                    p.path.display(),
                    src.key,
                    src.files[0].display()
                )
            })?;
            say!(
                r,
                "  ingested {}/{}: {} points ({}) from {} scans{}",
                sum.site,
                sum.session,
                sum.points,
                sum.read_text(),
                sum.scans,
                if sum.skipped.is_empty() {
                    String::new()
                } else {
                    format!("; {} clouds skipped (no usable pose)", sum.skipped.len())
                }
            )?;
            did.push(src.session.to_string());
            items.insert(src.session.to_string(), item);
            // Recorded after every session: a killed run does not ingest it again.
            let partial = json!({"sessions": items.clone()});
            r.record(name, partial, items.clone(), "interrupted")?;
        }
        let mut summary = format!("ingested {}", list(&did));
        if !kept.is_empty() {
            summary.push_str("; ");
            summary.push_str(&kept.join("; "));
        }
        let inputs = json!({"sessions": items.clone()});
        r.record(name, inputs, items, &summary)?;
        r.done(name, &summary, started)?;
        Ok(())
    }
}
