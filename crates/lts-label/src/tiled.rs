//! Labelling a site tile by tile, in memory that follows the tile and the largest session rather
//! than the archive.
//!
//! Three passes:
//! 1. **Sessions, one at a time**: a session's prepared points are read, moved into the reference
//!    frame, its coverage computed (kept: a bit per 2-D cell), and its points written to a spill
//!    file of its own, grouped by tile: each tile's block holds every point of the session inside
//!    the tile grown by the distance cap plus 1 cm (the sharded job's scheme, [`crate::shard`]),
//!    in the session's order, with the point's index and, for an incremental run, its stored
//!    state. Then the session is dropped.
//! 2. **Tiles, one at a time**: every session's block of the tile is read; each session's points
//!    inside the tile proper are the queries, the other sessions' blocks the targets (every
//!    nearest neighbour within the cap of a point of the tile lies in its grown box), each
//!    target's index built once for the tile. Full: every session against every other one.
//!    Incremental: the stored sessions' points against the added sessions only, the added ones
//!    against all. The results go to a second spill file per session.
//! 3. **Sessions again**: each session's results are put back in its own order and written as its
//!    labels file; one commit publishes them all.
//!
//! A point's distance to session j is the exact capped nearest-neighbour distance, whatever the
//! index holds beyond the cap, so the labels equal the whole-site computation bit for bit.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};

use lts_core::{LabelMap, SessionId, SiteId};
use lts_lake::Lake;
use rayon::prelude::*;

use crate::coverage::Coverage;
use crate::labels::{
    LabelParams, SessionInput, SessionLabels, label_value, merge_distances, observed_coverage,
};
use crate::nn::GridIndex;
use crate::stage::{LabelMode, LabelStageError, RunSessions};

/// Bytes of one spilled point: x, y, z, its index in the session, max_d, argmax, n_sessions.
const REC: usize = 4 * 3 + 4 + 4 + 4 + 2;

/// How a site is cut into tiles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileOptions {
    /// Tile edge, metres, in the reference frame's x and y.
    pub tile_size_m: f32,
}

impl Default for TileOptions {
    fn default() -> Self {
        Self { tile_size_m: 50.0 }
    }
}

/// What the tiled run did, beside the labels.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct TileStats {
    /// Tiles that held points to label.
    pub tiles: usize,
    /// Tile edge, metres.
    pub tile_size_m: f32,
    /// Most points one tile held at once, over all sessions' grown blocks: with the largest
    /// session, what the run's memory follows.
    pub most_tile_points: u64,
    /// Points of the largest session.
    pub largest_session_points: u64,
}

/// One spilled point.
#[derive(Debug, Clone, Copy)]
struct Rec {
    p: [f32; 3],
    idx: u32,
    max_d: f32,
    argmax: i32,
    n: u16,
}

impl Rec {
    fn put(&self, out: &mut Vec<u8>) {
        for v in self.p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.idx.to_le_bytes());
        out.extend_from_slice(&self.max_d.to_le_bytes());
        out.extend_from_slice(&self.argmax.to_le_bytes());
        out.extend_from_slice(&self.n.to_le_bytes());
    }

    fn get(b: &[u8]) -> Rec {
        let f4 = |o: usize| [b[o], b[o + 1], b[o + 2], b[o + 3]];
        Rec {
            p: [
                f32::from_le_bytes(f4(0)),
                f32::from_le_bytes(f4(4)),
                f32::from_le_bytes(f4(8)),
            ],
            idx: u32::from_le_bytes(f4(12)),
            max_d: f32::from_le_bytes(f4(16)),
            argmax: i32::from_le_bytes(f4(20)),
            n: u16::from_le_bytes([b[24], b[25]]),
        }
    }
}

fn spill_error(e: std::io::Error) -> LabelStageError {
    LabelStageError::Spill(e.to_string())
}

/// The tile of a point, `size` metres a side (this run's and the sharded job's rule).
pub(crate) fn tile_of(p: [f32; 3], size: f32) -> [i64; 2] {
    [(p[0] / size).floor() as i64, (p[1] / size).floor() as i64]
}

/// How far around its tile a tile's targets are read: the distance cap plus 1 cm, so that every
/// nearest neighbour within the cap of a point of the tile lies inside.
pub(crate) fn margin_for(params: &LabelParams) -> f32 {
    params.max_distance_m + 0.01
}

/// Whether `p` lies in tile `t` grown by `m` (in f32, the same test for this run and the
/// sharded job).
pub(crate) fn in_grown(p: [f32; 3], t: [i64; 2], size: f32, m: f32) -> bool {
    let (x0, y0) = (t[0] as f32 * size, t[1] as f32 * size);
    p[0] >= x0 - m && p[0] <= x0 + size + m && p[1] >= y0 - m && p[1] <= y0 + size + m
}

/// One session's points grouped by grown tile, in an anonymous temporary file.
struct Spill {
    file: File,
    /// Per tile: first record and number of records.
    blocks: BTreeMap<[i64; 2], (u64, u64)>,
}

impl Spill {
    fn empty() -> Result<Spill, LabelStageError> {
        Ok(Spill {
            file: tempfile::tempfile().map_err(spill_error)?,
            blocks: BTreeMap::new(),
        })
    }

    /// Writes `points` (with `state`, when given, as their stored labels) grouped by every tile
    /// whose grown box holds them, in the session's order within a tile.
    fn write(
        points: &[[f32; 3]],
        state: Option<&SessionLabels>,
        size: f32,
        margin: f32,
    ) -> Result<Spill, LabelStageError> {
        let mut pairs: Vec<([i64; 2], u32)> = points
            .par_iter()
            .enumerate()
            .fold(Vec::new, |mut acc, (i, &p)| {
                let [ix, iy] = tile_of(p, size);
                for dx in -1..=1 {
                    for dy in -1..=1 {
                        let t = [ix + dx, iy + dy];
                        if (dx == 0 && dy == 0) || in_grown(p, t, size, margin) {
                            acc.push((t, i as u32));
                        }
                    }
                }
                acc
            })
            .reduce(Vec::new, |mut a, mut b| {
                a.append(&mut b);
                a
            });
        pairs.par_sort_unstable();
        let mut spill = Spill::empty()?;
        let mut out = BufWriter::with_capacity(1 << 20, &spill.file);
        let mut buf = Vec::with_capacity(REC);
        for (n, &(t, i)) in pairs.iter().enumerate() {
            let e = spill.blocks.entry(t).or_insert((n as u64, 0));
            e.1 += 1;
            let i_us = i as usize;
            let rec = match state {
                Some(s) => Rec {
                    p: points[i_us],
                    idx: i,
                    max_d: s.max_d[i_us],
                    argmax: s.argmax[i_us],
                    n: s.n_sessions[i_us],
                },
                None => Rec {
                    p: points[i_us],
                    idx: i,
                    max_d: 0.0,
                    argmax: -1,
                    n: 0,
                },
            };
            buf.clear();
            rec.put(&mut buf);
            out.write_all(&buf).map_err(spill_error)?;
        }
        out.flush().map_err(spill_error)?;
        drop(out);
        Ok(spill)
    }

    /// The records of tile `t`'s block (none when the session has no point near it).
    fn read(&mut self, t: [i64; 2]) -> Result<Vec<Rec>, LabelStageError> {
        let Some(&(first, count)) = self.blocks.get(&t) else {
            return Ok(Vec::new());
        };
        self.read_range(first, count)
    }

    fn read_range(&mut self, first: u64, count: u64) -> Result<Vec<Rec>, LabelStageError> {
        let mut bytes = vec![0u8; count as usize * REC];
        self.file
            .seek(SeekFrom::Start(first * REC as u64))
            .map_err(spill_error)?;
        self.file.read_exact(&mut bytes).map_err(spill_error)?;
        Ok(bytes.chunks_exact(REC).map(Rec::get).collect())
    }
}

/// Results of one session, appended tile after tile.
struct Results {
    out: BufWriter<File>,
    records: u64,
}

impl Results {
    fn new() -> Result<Results, LabelStageError> {
        Ok(Results {
            out: BufWriter::with_capacity(1 << 20, tempfile::tempfile().map_err(spill_error)?),
            records: 0,
        })
    }

    fn append(&mut self, query: &[Rec], state: &SessionLabels) -> Result<(), LabelStageError> {
        let mut buf = Vec::with_capacity(query.len() * REC);
        for (i, q) in query.iter().enumerate() {
            Rec {
                p: q.p,
                idx: q.idx,
                max_d: state.max_d[i],
                argmax: state.argmax[i],
                n: state.n_sessions[i],
            }
            .put(&mut buf);
        }
        self.out.write_all(&buf).map_err(spill_error)?;
        self.records += query.len() as u64;
        Ok(())
    }

    /// The session's labels in its own order: `n` points, each exactly once.
    fn into_map(self, n: usize, lambda: f32, id: &SessionId) -> Result<LabelMap, LabelStageError> {
        let mut file = self
            .out
            .into_inner()
            .map_err(|e| spill_error(e.into_error()))?;
        file.seek(SeekFrom::Start(0)).map_err(spill_error)?;
        let mut m = LabelMap {
            xyz: vec![[0.0; 3]; n],
            label: vec![0.0; n],
            max_d: vec![0.0; n],
            argmax: vec![-1; n],
            n_sessions: vec![0; n],
        };
        let mut seen = vec![false; n];
        let mut reader = std::io::BufReader::with_capacity(1 << 20, file);
        let mut b = [0u8; REC];
        for _ in 0..self.records {
            reader.read_exact(&mut b).map_err(spill_error)?;
            let r = Rec::get(&b);
            let i = r.idx as usize;
            if i >= n || seen[i] {
                return Err(LabelStageError::Spill(format!(
                    "session {id}: point {i} labelled twice or out of range"
                )));
            }
            seen[i] = true;
            m.xyz[i] = r.p;
            m.label[i] = label_value(r.max_d, lambda);
            m.max_d[i] = r.max_d;
            m.argmax[i] = r.argmax;
            m.n_sessions[i] = r.n;
        }
        if seen.iter().any(|s| !s) {
            return Err(LabelStageError::Spill(format!(
                "session {id}: points no tile labelled"
            )));
        }
        Ok(m)
    }
}

/// What pass 1 keeps of a session.
struct Spilled {
    spill: Spill,
    coverage: Coverage,
    points: usize,
}

/// What a tiled run computed.
pub(crate) struct Tiled {
    /// Full, or incremental when the stored labels could be reused.
    pub(crate) mode: LabelMode,
    /// Leading sessions whose stored labels were reused (0 for a full run).
    pub(crate) kept: usize,
    /// Points labelled per session.
    pub(crate) points: Vec<u64>,
    /// The tiles' figures.
    pub(crate) stats: TileStats,
}

/// Labels the sessions of `run` tile by tile and writes them with `writer`: incremental when
/// `run` allows it (the stored labels of its leading sessions are reused; stored labels that
/// do not match their points make it a full run), full otherwise.
pub(crate) fn label_tiled(
    lake: &Lake,
    site: &SiteId,
    run: &RunSessions,
    params: &LabelParams,
    options: &TileOptions,
    writer: &mut lts_lake::LabelsWriter<'_>,
    progress: &dyn lts_core::Progress,
) -> Result<Tiled, LabelStageError> {
    let size = options.tile_size_m;
    let margin = margin_for(params);
    if !(size.is_finite() && size > margin) {
        return Err(LabelStageError::NotReady {
            site: site.clone(),
            message: format!(
                "tile size {size} m: want more than the distance cap plus 1 cm ({margin} m)"
            ),
        });
    }
    let ids = run.ids();
    let n = ids.len();
    let mut n_old = run.reusable();

    // Pass 1: each session, alone, into its spill file.
    progress.phase("sessions", Some(n as u64), lts_core::Unit::Items);
    let mut spilled: Vec<Spilled> = Vec::with_capacity(n);
    for k in 0..n {
        let input = run.load(lake, k, params)?;
        let stored = match n_old {
            Some(n0) if k < n0 => {
                let m = lake.read_labels(site, &ids[k], &ids[..n0], None)?;
                if m.len() == input.points.len() {
                    Some(SessionLabels {
                        max_d: m.max_d,
                        argmax: m.argmax,
                        n_sessions: m.n_sessions,
                    })
                } else {
                    tracing::warn!(
                        "session {}: {} stored labels for {} points; recomputing everything",
                        ids[k],
                        m.len(),
                        input.points.len()
                    );
                    n_old = None;
                    None
                }
            }
            _ => None,
        };
        let s = SessionInput {
            id: input.id.as_str(),
            points: &input.points,
            coverage_points: &input.points,
            sensor_positions: &input.sensors,
        };
        let (coverage, spill) = rayon::join(
            || observed_coverage(&s, &input.observed, params),
            || Spill::write(&input.points, stored.as_ref(), size, margin),
        );
        spilled.push(Spilled {
            spill: spill?,
            coverage,
            points: input.points.len(),
        });
        progress.position(k as u64 + 1);
    }
    // A fall-back to full decided after some sessions were spilled with their stored state:
    // a full run starts every state anew (below), so those states are simply not read.
    let incremental = n_old.filter(|&n0| n0 > 0 && n0 < n);
    let fresh = |k: usize| incremental.is_none_or(|n0| k >= n0);

    // Pass 2: tile by tile.
    let mut tiles: Vec<[i64; 2]> = spilled
        .iter()
        .flat_map(|s| s.spill.blocks.keys().copied())
        .collect();
    tiles.sort_unstable();
    tiles.dedup();
    let mut stats = TileStats {
        tile_size_m: size,
        largest_session_points: spilled.iter().map(|s| s.points as u64).max().unwrap_or(0),
        ..TileStats::default()
    };
    let mut results: Vec<Results> = (0..n).map(|_| Results::new()).collect::<Result<_, _>>()?;
    progress.phase("tiles", Some(tiles.len() as u64), lts_core::Unit::Items);
    for (done, &t) in tiles.iter().enumerate() {
        let blocks: Vec<Vec<Rec>> = spilled
            .par_iter_mut()
            .map(|s| s.spill.read(t))
            .collect::<Result<_, _>>()?;
        // Each session's points inside the tile proper: the queries.
        let queries: Vec<Vec<Rec>> = blocks
            .par_iter()
            .map(|b| {
                b.iter()
                    .copied()
                    .filter(|r| tile_of(r.p, size) == t)
                    .collect()
            })
            .collect();
        if queries.iter().all(Vec::is_empty) {
            progress.position(done as u64 + 1);
            continue;
        }
        stats.tiles += 1;
        stats.most_tile_points = stats
            .most_tile_points
            .max(blocks.iter().map(|b| b.len() as u64).sum());
        // Session j's targets are needed when a session that queries it has points here: every
        // other session in a full run; in an incremental one, the stored sessions query only
        // the added ones, the added ones every other.
        let queried_by = |j: usize, k: usize| k != j && (fresh(k) || fresh(j));
        let needed: Vec<bool> = (0..n)
            .map(|j| (0..n).any(|k| !queries[k].is_empty() && queried_by(j, k)))
            .collect();
        let indices: Vec<Option<GridIndex>> = blocks
            .par_iter()
            .zip(needed.par_iter())
            .map(|(b, &need)| {
                need.then(|| {
                    let pts: Vec<[f32; 3]> = b.iter().map(|r| r.p).collect();
                    GridIndex::build(&pts, params.max_distance_m, params.nn_cell_m)
                })
            })
            .collect();
        for (k, query) in queries.iter().enumerate() {
            if query.is_empty() {
                continue;
            }
            let pts: Vec<[f32; 3]> = query.iter().map(|r| r.p).collect();
            let mut state = if fresh(k) {
                SessionLabels::new(query.len())
            } else {
                SessionLabels {
                    max_d: query.iter().map(|r| r.max_d).collect(),
                    argmax: query.iter().map(|r| r.argmax).collect(),
                    n_sessions: query.iter().map(|r| r.n).collect(),
                }
            };
            for (j, index) in indices.iter().enumerate() {
                if !queried_by(j, k) {
                    continue;
                }
                if let Some(index) = index {
                    merge_distances(&mut state, index, &spilled[j].coverage, &pts, j as i32);
                }
            }
            results[k].append(query, &state)?;
        }
        progress.position(done as u64 + 1);
    }
    let counts: Vec<usize> = spilled.iter().map(|s| s.points).collect();
    drop(spilled);

    // Pass 3: each session's labels, in its own order, into its labels file.
    progress.phase("labels", Some(n as u64), lts_core::Unit::Items);
    let mut points = Vec::with_capacity(n);
    for (k, r) in results.into_iter().enumerate() {
        let map = r.into_map(counts[k], params.lambda, &ids[k])?;
        points.push(map.len() as u64);
        writer.write(k, &map)?;
        progress.position(k as u64 + 1);
    }
    progress.finish();
    Ok(Tiled {
        mode: if incremental.is_some() {
            LabelMode::Incremental
        } else {
            LabelMode::Full
        },
        kept: incremental.unwrap_or(0),
        points,
        stats,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage::{LabelReport, label_site_tiled, recompute_stored_labels};
    use crate::testutil::{add_session, bits, map_bits};

    fn run(lake: &Lake, site: &SiteId, full: bool, tile: f32) -> LabelReport {
        label_site_tiled(
            lake,
            site,
            &LabelParams::default(),
            full,
            &TileOptions { tile_size_m: tile },
            &lts_core::NoProgress,
        )
        .expect("labels")
    }

    /// The labels of the site's last run computed again over the whole site at once, in
    /// memory (no tiles), as bits.
    fn whole_site(lake: &Lake, site: &SiteId) -> Vec<Vec<u32>> {
        let (_, maps) = recompute_stored_labels(lake, site)
            .expect("recompute")
            .expect("labelled");
        maps.iter().map(map_bits).collect()
    }

    #[test]
    fn tiled_labels_equal_the_whole_site_bit_for_bit_full_and_incremental() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().join("lake").to_str().expect("utf-8")).expect("lake");
        let site = SiteId::new("lot").expect("site");
        let mut ids: Vec<SessionId> = (0..3)
            .map(|k| add_session(&lake, &site, k, &[[0.0, 0.0]]))
            .collect();

        let mut versions = Vec::new();
        for tile in [2.5, 4.0, 1000.0] {
            let rep = run(&lake, &site, true, tile);
            assert_eq!(rep.mode, LabelMode::Full);
            let t = rep.tiles.expect("tiles");
            assert!(tile > 100.0 || t.tiles > 8, "{} tiles of {tile} m", t.tiles);
            assert_eq!(
                bits(&lake, &site, &ids, rep.labels_version),
                whole_site(&lake, &site),
                "tiles of {tile} m"
            );
            versions.push(rep.labels_version);
        }
        let m = lake
            .read_labels(&site, &ids[0], &ids, None)
            .expect("labels");
        assert!(
            m.label.iter().any(|l| *l > 0.5) && m.label.iter().any(|l| *l < 0.1),
            "the moved car is dynamic, the facades stable"
        );

        // Two months more: the stored sessions' labels are updated against them only.
        ids.extend((3..5).map(|k| add_session(&lake, &site, k, &[[0.0, 0.0]])));
        let inc = run(&lake, &site, false, 3.0);
        assert_eq!(inc.mode, LabelMode::Incremental);
        assert_eq!(inc.added, ids[3..].to_vec());
        assert_eq!(inc.sessions, ids);
        let inc_bits = bits(&lake, &site, &ids, inc.labels_version);
        assert_eq!(inc_bits, whole_site(&lake, &site));
        let full = run(&lake, &site, true, 7.0);
        assert_eq!(inc_bits, bits(&lake, &site, &ids, full.labels_version));

        // A tile smaller than the distance cap's margin is refused, naming it.
        let err = label_site_tiled(
            &lake,
            &site,
            &LabelParams::default(),
            true,
            &TileOptions { tile_size_m: 1.5 },
            &lts_core::NoProgress,
        )
        .expect_err("too small");
        assert!(err.to_string().contains("tile size 1.5 m"), "{err}");
    }

    #[test]
    fn a_tile_holds_as_many_points_when_the_site_grows_fourfold() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().join("lake").to_str().expect("utf-8")).expect("lake");
        let (one, four) = (
            SiteId::new("one").expect("site"),
            SiteId::new("four").expect("site"),
        );
        let copies = [[0.0, 0.0], [20.0, 0.0], [0.0, 20.0], [20.0, 20.0]];
        for k in 0..3 {
            add_session(&lake, &one, k, &copies[..1]);
            add_session(&lake, &four, k, &copies);
        }
        let a = run(&lake, &one, true, 5.0).tiles.expect("tiles");
        let b = run(&lake, &four, true, 5.0).tiles.expect("tiles");
        assert_eq!(b.largest_session_points, 4 * a.largest_session_points);
        assert!(
            b.tiles >= 4 * a.tiles - 4,
            "{} vs {} tiles",
            b.tiles,
            a.tiles
        );
        // The tile's working set (every session's grown block) stays that of the small site.
        assert!(
            b.most_tile_points as f64 <= 1.02 * a.most_tile_points as f64,
            "{} points in a tile of the large site, {} in the small one",
            b.most_tile_points,
            a.most_tile_points
        );
    }
}
