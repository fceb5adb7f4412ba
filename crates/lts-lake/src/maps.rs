//! The maps table: each site's long-term map, one row per kept voxel, one commit per update.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, Int32Array, RecordBatch, StringArray};
use lts_core::{LongTermMap, MapLayer, SessionId, SiteId};
use serde_json::Value;

use crate::derived::column;
use crate::error::{LakeError, Result};
use crate::lake::Lake;
use crate::schema::MAPS;

/// One commit of a site's map: its table version and the `lts.*` entries of its commit info.
#[derive(Debug, Clone, PartialEq)]
pub struct MapCommit {
    /// The maps table version the commit made.
    pub version: i64,
    /// The sessions fused, in time order.
    pub sessions: Vec<SessionId>,
    /// The `lts.*` entries of the commit info.
    pub info: serde_json::Map<String, Value>,
}

pub(crate) fn map_batch(site: &SiteId, m: &LongTermMap) -> Result<RecordBatch> {
    let n = m.len();
    if m.stability.len() != n
        || m.n_points.len() != n
        || m.layer.len() != n
        || m.seen.len() != n * m.words()
    {
        return Err(LakeError::corrupt(
            MAPS.name,
            "map columns differ in length",
        ));
    }
    let mut first = Vec::with_capacity(n);
    let mut last = Vec::with_capacity(n);
    let mut listed = Vec::with_capacity(n);
    let mut count = Vec::with_capacity(n);
    for i in 0..n {
        let seen: Vec<&str> = m.sessions_of(i).map(|s| m.sessions[s].as_str()).collect();
        let (Some(a), Some(b)) = (seen.first(), seen.last()) else {
            return Err(LakeError::corrupt(
                MAPS.name,
                format!("voxel {i} of the map of {site} was seen by no session"),
            ));
        };
        first.push(*a);
        last.push(*b);
        count.push(seen.len() as i32);
        listed.push(seen.join(","));
    }
    let f = |it: Vec<f32>| -> ArrayRef { Arc::new(Float32Array::from(it)) };
    let s = |it: Vec<&str>| -> ArrayRef { Arc::new(StringArray::from(it)) };
    RecordBatch::try_new(
        MAPS.arrow_schema(),
        vec![
            s(vec![site.as_str(); n]),
            f(m.xyz.iter().map(|p| p[0]).collect()),
            f(m.xyz.iter().map(|p| p[1]).collect()),
            f(m.xyz.iter().map(|p| p[2]).collect()),
            f(m.stability.clone()),
            s(m.layer.iter().map(|l| l.as_str()).collect()),
            Arc::new(Int32Array::from_iter_values(
                m.n_points.iter().map(|&v| v.min(i32::MAX as u32) as i32),
            )),
            Arc::new(Int32Array::from(count)),
            s(first),
            s(last),
            Arc::new(StringArray::from_iter_values(listed)),
        ],
    )
    .map_err(|e| LakeError::arrow(MAPS.name, e))
}

impl Lake {
    /// Replaces the map of `site` by `map` in one commit; `meta` goes into the commit info,
    /// beside the site and the sessions fused.
    pub fn write_map(
        &self,
        site: &SiteId,
        map: &LongTermMap,
        meta: &HashMap<String, Value>,
    ) -> Result<i64> {
        let batch = map_batch(site, map)?;
        let mut meta = meta.clone();
        meta.insert("lts.site".into(), Value::from(site.as_str()));
        meta.insert(
            "lts.sessions".into(),
            Value::from(
                map.sessions
                    .iter()
                    .map(|s| s.as_str().to_owned())
                    .collect::<Vec<_>>(),
            ),
        );
        let doomed = |f: &crate::files::DataFile| {
            f.partition.get("site").map(String::as_str) == Some(site.as_str())
        };
        self.replace_files(
            &MAPS,
            doomed,
            format!("site = '{site}'"),
            vec![batch],
            "map",
            &meta,
        )
    }

    /// The commits of the map of `site`, oldest first.
    pub fn map_commits(&self, site: &SiteId) -> Result<Vec<MapCommit>> {
        let mut out = Vec::new();
        for c in self.log_commits(&MAPS)? {
            let Some(info) = c.info else { continue };
            if info.get("lts.site").and_then(Value::as_str) != Some(site.as_str()) {
                continue;
            }
            let sessions = crate::log::listed_sessions(&info);
            out.push(MapCommit {
                version: c.version,
                sessions,
                info,
            });
        }
        Ok(out)
    }

    /// The map of `site` as it stood at maps table `version` (the latest when `None`), with the
    /// commit that made it; `None` when the site had no map then.
    pub fn read_map(
        &self,
        site: &SiteId,
        version: Option<i64>,
    ) -> Result<Option<(MapCommit, LongTermMap)>> {
        let Some(commit) = self
            .map_commits(site)?
            .into_iter()
            .rev()
            .find(|c| version.is_none_or(|v| c.version <= v))
        else {
            return Ok(None);
        };
        let decoded = self.block_on(self.read_partition(
            &MAPS,
            &[("site", site.as_str())],
            Some(commit.version),
        ))?;
        let index: HashMap<&str, usize> = commit
            .sessions
            .iter()
            .enumerate()
            .map(|(k, s)| (s.as_str(), k))
            .collect();
        let mut m = LongTermMap {
            sessions: commit.sessions.clone(),
            ..Default::default()
        };
        let words = m.words();
        for (file, batches) in &decoded {
            for b in batches {
                let f = |n: &str| column::<Float32Array>(&MAPS, file, b, n);
                let (x, y, z, st) = (f("x")?, f("y")?, f("z")?, f("stability")?);
                let np = column::<Int32Array>(&MAPS, file, b, "n_points")?;
                let layer = column::<StringArray>(&MAPS, file, b, "layer")?;
                let listed = column::<StringArray>(&MAPS, file, b, "sessions")?;
                let bad = |message: String| LakeError::DataFile {
                    table: MAPS.name.into(),
                    file: file.path.clone(),
                    message,
                };
                for r in 0..b.num_rows() {
                    m.xyz.push([x.value(r), y.value(r), z.value(r)]);
                    m.stability.push(st.value(r));
                    m.n_points.push(np.value(r).max(0) as u32);
                    m.layer.push(MapLayer::parse(layer.value(r)).ok_or_else(|| {
                        bad(format!(
                            "row {r}: layer {:?} is not stable or latest",
                            layer.value(r)
                        ))
                    })?);
                    let at = m.seen.len();
                    m.seen.resize(at + words, 0);
                    for s in listed.value(r).split(',') {
                        let k = *index.get(s).ok_or_else(|| {
                            bad(format!(
                                "row {r}: session {s:?} is not one of the commit's sessions"
                            ))
                        })?;
                        m.seen[at + k / 64] |= 1 << (k % 64);
                    }
                }
            }
        }
        Ok(Some((commit, m)))
    }
}
