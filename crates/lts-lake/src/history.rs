//! The stability history of an area: per tile and session, in time order.

use std::collections::BTreeMap;

use lts_core::{SessionId, SiteId};

use crate::error::Result;
use crate::lake::Lake;
use crate::stages::LabelStage;

/// One tile of one session.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HistoryRow {
    /// Tile's south-west corner, reference frame (world coordinates of the reference session).
    pub tile_x: f64,
    /// As tile_x.
    pub tile_y: f64,
    /// Session.
    pub session: String,
    /// When it was recorded (RFC 3339).
    pub recorded_at: String,
    /// Labelled points of the session in the tile.
    pub points: u64,
    /// Mean label now.
    pub mean_label: f64,
    /// Fraction of points with a label at or above the threshold.
    pub unstable_fraction: f64,
    /// Mean number of other sessions the labels rest on.
    pub mean_sessions: f64,
    /// Mean label as it stood after the labelling run that first included the session.
    pub mean_label_at_arrival: Option<f64>,
    /// The labels table version of that run.
    pub arrival_version: Option<i64>,
}

/// What to aggregate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HistoryQuery {
    /// Tile side, metres.
    pub tile_m: f64,
    /// Area (xmin, ymin, xmax, ymax) in world coordinates of the reference frame; all when None.
    pub bbox: Option<[f64; 4]>,
    /// Threshold of "unstable".
    pub threshold: f64,
}

#[derive(Default)]
struct Acc {
    n: u64,
    sum: f64,
    unstable: u64,
    sessions: u64,
}

impl Lake {
    /// Per tile of the area and per labelled session of `site`, in time order.
    pub fn label_history(&self, site: &SiteId, q: &HistoryQuery) -> Result<Vec<HistoryRow>> {
        let records = self.sessions(Some(site))?;
        let commits = self.label_commits()?;
        let site_commits: Vec<(i64, Vec<String>)> = commits
            .iter()
            .filter(|(_, m)| m.get("lts.site").and_then(|v| v.as_str()) == Some(site.as_str()))
            .map(|(v, m)| {
                let ids = m
                    .get("lts.sessions")
                    .and_then(|x| x.as_array())
                    .map(|a| {
                        a.iter()
                            .filter_map(|s| s.as_str().map(str::to_owned))
                            .collect()
                    })
                    .unwrap_or_default();
                (*v, ids)
            })
            .collect();
        let mut out = Vec::new();
        for r in &records {
            let Some(stage) = r.stage::<LabelStage>("label") else {
                continue;
            };
            let ids: Vec<SessionId> = stage
                .sessions
                .iter()
                .filter_map(|s| SessionId::new(s).ok())
                .collect();
            let origin = r.origin;
            let tile = |p: [f32; 3]| -> Option<(i64, i64)> {
                let (x, y) = (p[0] as f64 + origin[0], p[1] as f64 + origin[1]);
                if let Some(b) = q.bbox
                    && (x < b[0] || y < b[1] || x > b[2] || y > b[3])
                {
                    return None;
                }
                Some(((x / q.tile_m).floor() as i64, (y / q.tile_m).floor() as i64))
            };
            let now = self.read_labels(site, &r.session, &ids, None)?;
            let mut tiles: BTreeMap<(i64, i64), Acc> = BTreeMap::new();
            for k in 0..now.len() {
                if let Some(t) = tile(now.xyz[k]) {
                    let a = tiles.entry(t).or_default();
                    a.n += 1;
                    a.sum += now.label[k] as f64;
                    a.unstable += u64::from(now.label[k] as f64 >= q.threshold);
                    a.sessions += now.n_sessions[k] as u64;
                }
            }
            // The labels as they stood after the first run that included this session.
            let arrival = site_commits
                .iter()
                .find(|(_, s)| s.iter().any(|x| x == r.session.as_str()))
                .map(|(v, s)| (*v, s.clone()));
            let mut at_arrival: BTreeMap<(i64, i64), (u64, f64)> = BTreeMap::new();
            if let Some((v, s_ids)) = &arrival {
                let ids_then: Vec<SessionId> = s_ids
                    .iter()
                    .filter_map(|s| SessionId::new(s).ok())
                    .collect();
                let then = self.read_labels(site, &r.session, &ids_then, Some(*v))?;
                for k in 0..then.len() {
                    if let Some(t) = tile(then.xyz[k]) {
                        let e = at_arrival.entry(t).or_default();
                        e.0 += 1;
                        e.1 += then.label[k] as f64;
                    }
                }
            }
            for (t, a) in tiles {
                let n = a.n.max(1) as f64;
                out.push(HistoryRow {
                    tile_x: t.0 as f64 * q.tile_m,
                    tile_y: t.1 as f64 * q.tile_m,
                    session: r.session.to_string(),
                    recorded_at: r.recorded_at.to_rfc3339(),
                    points: a.n,
                    mean_label: a.sum / n,
                    unstable_fraction: a.unstable as f64 / n,
                    mean_sessions: a.sessions as f64 / n,
                    mean_label_at_arrival: at_arrival.get(&t).map(|(c, s)| s / (*c).max(1) as f64),
                    arrival_version: arrival.as_ref().map(|(v, _)| *v),
                });
            }
        }
        // Tile by tile, sessions in time order within a tile.
        out.sort_by(|a, b| {
            (a.tile_x, a.tile_y, &a.recorded_at)
                .partial_cmp(&(b.tile_x, b.tile_y, &b.recorded_at))
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        Ok(out)
    }
}
