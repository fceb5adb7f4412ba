//! Labelling a site tile by tile, in memory that follows the tile and the chunk of a session
//! read at once rather than the sessions or the archive.
//!
//! Three passes:
//! 1. **Sessions, one at a time, a chunk at a time**: a session's prepared points are read a few
//!    row groups at a time ([`lts_lake::Lake::prepared_chunks`]), moved into the reference
//!    frame, and written to a spill file of the session's own, grouped by tile: each tile's
//!    block holds every point of the session inside the tile grown by the distance cap plus
//!    1 cm (the sharded job's scheme, [`crate::shard`]), in the session's order, with the point's
//!    index and, for an incremental run, its stored state (read in step,
//!    [`lts_lake::Lake::labels_chunks`]). The points it observed go, as x and y, to a second
//!    file, from which its coverage (a bit per 2-D cell) is marked once the whole session's box
//!    is known; the coverage is kept, the rest dropped.
//! 2. **Tiles, one at a time**: every session's block of the tile is read; each session's points
//!    inside the tile proper are the queries, the other sessions' blocks the targets (every
//!    nearest neighbour within the cap of a point of the tile lies in its grown box), each
//!    target's index built once for the tile. Full: every session against every other one.
//!    Incremental: the stored sessions' points against the added sessions only, the added ones
//!    against all. The results go to a third file per session, each point at its index.
//! 3. **Sessions again**: each session's results are read back in its own order a labels file
//!    at a time ([`lts_lake::LABELS_FILE_ROWS`] points) and written; one commit publishes them.
//!
//! A point's distance to session j is the exact capped nearest-neighbour distance, whatever the
//! index holds beyond the cap, so the labels equal the whole-site computation bit for bit.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Seek, SeekFrom, Write};

use lts_core::{LabelMap, SessionId, SiteId};
use lts_lake::Lake;
use rayon::prelude::*;

use crate::coverage::{Box2, Coverage, CoverageBuilder, finite_box, union};
use crate::labels::{LabelParams, SessionLabels, label_value, merge_distances};
use crate::nn::GridIndex;
use crate::stage::{LabelMode, LabelStageError, RunSessions, extend_box};

/// Bytes of one spilled point: x, y, z, its index in the session, max_d, argmax, n_sessions.
const REC: usize = 4 * 3 + 4 + 4 + 4 + 2;

/// How a site is cut into tiles, and how much of a session is read at once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileOptions {
    /// Tile edge, metres, in the reference frame's x and y.
    pub tile_size_m: f32,
    /// Prepared points of a session read at once (whole row groups: at least one, 64 k points).
    pub chunk_points: usize,
}

impl Default for TileOptions {
    fn default() -> Self {
        Self {
            tile_size_m: 50.0,
            chunk_points: 1 << 20,
        }
    }
}

/// What the tiled run did, beside the labels.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct TileStats {
    /// Tiles that held points to label.
    pub tiles: usize,
    /// Tile edge, metres.
    pub tile_size_m: f32,
    /// Most points one tile held at once, over all sessions' grown blocks.
    pub most_tile_points: u64,
    /// Labelled points (off-ground, non-outlier) of the largest session.
    pub largest_session_points: u64,
    /// Most prepared points of a session held at once (a chunk): with the tile's points, what
    /// the run's memory follows.
    pub most_chunk_points: u64,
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

/// One session's points grouped by grown tile, in an anonymous temporary file, written a chunk
/// of the session at a time.
struct Spill {
    file: File,
    /// Per tile: its runs of records (first record, number of records), in the session's order.
    blocks: BTreeMap<[i64; 2], Vec<(u64, u64)>>,
    /// Records written.
    records: u64,
    /// Points appended: the index of the next one in the session.
    points: u64,
}

impl Spill {
    fn empty() -> Result<Spill, LabelStageError> {
        Ok(Spill {
            file: tempfile::tempfile().map_err(spill_error)?,
            blocks: BTreeMap::new(),
            records: 0,
            points: 0,
        })
    }

    /// Appends the session's next points, `points` (with `state`, when given, as their stored
    /// labels), under every tile whose grown box holds them, in the session's order within a
    /// tile.
    fn append(
        &mut self,
        points: &[[f32; 3]],
        state: Option<&SessionLabels>,
        size: f32,
        margin: f32,
    ) -> Result<(), LabelStageError> {
        let first = u32::try_from(self.points + points.len() as u64)
            .map(|_| self.points as u32)
            .map_err(|_| {
                LabelStageError::Spill(format!(
                    "a session of more than {} points cannot be labelled",
                    u32::MAX
                ))
            })?;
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
        let mut out = BufWriter::with_capacity(1 << 20, &self.file);
        let mut buf = Vec::with_capacity(REC);
        for (n, &(t, i)) in pairs.iter().enumerate() {
            let at = self.records + n as u64;
            let runs = self.blocks.entry(t).or_default();
            match runs.last_mut() {
                Some(run) if run.0 + run.1 == at => run.1 += 1,
                _ => runs.push((at, 1)),
            }
            let i_us = i as usize;
            let rec = match state {
                Some(s) => Rec {
                    p: points[i_us],
                    idx: first + i,
                    max_d: s.max_d[i_us],
                    argmax: s.argmax[i_us],
                    n: s.n_sessions[i_us],
                },
                None => Rec {
                    p: points[i_us],
                    idx: first + i,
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
        self.records += pairs.len() as u64;
        self.points += points.len() as u64;
        Ok(())
    }

    /// The records of tile `t`'s block (none when the session has no point near it).
    fn read(&mut self, t: [i64; 2]) -> Result<Vec<Rec>, LabelStageError> {
        let Some(runs) = self.blocks.get(&t) else {
            return Ok(Vec::new());
        };
        let total: u64 = runs.iter().map(|r| r.1).sum();
        let mut bytes = vec![0u8; total as usize * REC];
        let mut at = 0;
        for &(first, count) in runs {
            let len = count as usize * REC;
            self.file
                .seek(SeekFrom::Start(first * REC as u64))
                .map_err(spill_error)?;
            self.file
                .read_exact(&mut bytes[at..at + len])
                .map_err(spill_error)?;
            at += len;
        }
        Ok(bytes.chunks_exact(REC).map(Rec::get).collect())
    }
}

/// The x, y of a session's observed points, in an anonymous temporary file: its coverage is
/// marked from them once the session's box is known.
struct Observed {
    out: BufWriter<File>,
    points: u64,
}

impl Observed {
    fn new() -> Result<Observed, LabelStageError> {
        Ok(Observed {
            out: BufWriter::with_capacity(1 << 20, tempfile::tempfile().map_err(spill_error)?),
            points: 0,
        })
    }

    fn append(&mut self, points: &[[f32; 3]]) -> Result<(), LabelStageError> {
        let mut buf = Vec::with_capacity(points.len() * 8);
        for p in points {
            buf.extend_from_slice(&p[0].to_le_bytes());
            buf.extend_from_slice(&p[1].to_le_bytes());
        }
        self.out.write_all(&buf).map_err(spill_error)?;
        self.points += points.len() as u64;
        Ok(())
    }

    /// Marks every point written into `coverage`, `chunk` points at a time.
    fn mark(self, coverage: &mut CoverageBuilder, chunk: usize) -> Result<(), LabelStageError> {
        let mut file = self
            .out
            .into_inner()
            .map_err(|e| spill_error(e.into_error()))?;
        file.seek(SeekFrom::Start(0)).map_err(spill_error)?;
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let chunk = chunk.max(1) as u64;
        let mut left = self.points;
        let mut bytes = Vec::new();
        while left > 0 {
            let n = left.min(chunk) as usize;
            bytes.resize(n * 8, 0);
            reader.read_exact(&mut bytes).map_err(spill_error)?;
            let f = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            let pts: Vec<[f32; 3]> = bytes
                .chunks_exact(8)
                .map(|b| [f(&b[..4]), f(&b[4..]), 0.0])
                .collect();
            coverage.mark(&pts);
            left -= n as u64;
        }
        Ok(())
    }
}

/// Bytes of one result: the point's record ([`Rec`], with its labels' state) and a byte set once
/// written.
const RESULT: usize = REC + 1;

/// Results of one session, each point's at its index in an anonymous temporary file.
struct Results {
    file: File,
    /// The session's points.
    n: u64,
    /// Results written.
    written: u64,
}

impl Results {
    fn new(n: u64) -> Result<Results, LabelStageError> {
        let file = tempfile::tempfile().map_err(spill_error)?;
        file.set_len(n * RESULT as u64).map_err(spill_error)?;
        Ok(Results {
            file,
            n,
            written: 0,
        })
    }

    /// Writes the results of `query` (whose states `state` holds, in order), a run of
    /// consecutive indices at a time.
    fn put(
        &mut self,
        query: &[Rec],
        state: &SessionLabels,
        id: &SessionId,
    ) -> Result<(), LabelStageError> {
        let mut buf = Vec::new();
        let mut i = 0;
        while i < query.len() {
            let start = query[i].idx as u64;
            if start >= self.n {
                return Err(LabelStageError::Spill(format!(
                    "session {id}: point {start} of {} labelled",
                    self.n
                )));
            }
            let mut j = i;
            buf.clear();
            while j < query.len() && query[j].idx as u64 == start + (j - i) as u64 {
                Rec {
                    max_d: state.max_d[j],
                    argmax: state.argmax[j],
                    n: state.n_sessions[j],
                    ..query[j]
                }
                .put(&mut buf);
                buf.push(1);
                j += 1;
            }
            if start + (j - i) as u64 > self.n {
                return Err(LabelStageError::Spill(format!(
                    "session {id}: points past its {} labelled",
                    self.n
                )));
            }
            self.file
                .seek(SeekFrom::Start(start * RESULT as u64))
                .map_err(spill_error)?;
            self.file.write_all(&buf).map_err(spill_error)?;
            i = j;
        }
        self.written += query.len() as u64;
        Ok(())
    }

    /// The session's labels in its own order, `part` points at a time, each given to `f`.
    /// Every point must have been labelled exactly once: as many results as points, none
    /// missing.
    fn for_each_part(
        self,
        part: usize,
        lambda: f32,
        id: &SessionId,
        f: &mut dyn FnMut(&LabelMap) -> Result<(), LabelStageError>,
    ) -> Result<(), LabelStageError> {
        if self.written != self.n {
            return Err(LabelStageError::Spill(format!(
                "session {id}: {} results for {} points",
                self.written, self.n
            )));
        }
        let mut file = self.file;
        file.seek(SeekFrom::Start(0)).map_err(spill_error)?;
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let part = part.max(1) as u64;
        let (mut done, mut bytes) = (0u64, Vec::new());
        while done < self.n {
            let n = part.min(self.n - done) as usize;
            bytes.resize(n * RESULT, 0);
            reader.read_exact(&mut bytes).map_err(spill_error)?;
            let mut m = LabelMap {
                xyz: Vec::with_capacity(n),
                label: Vec::with_capacity(n),
                max_d: Vec::with_capacity(n),
                argmax: Vec::with_capacity(n),
                n_sessions: Vec::with_capacity(n),
            };
            for (i, b) in bytes.chunks_exact(RESULT).enumerate() {
                let at = done + i as u64;
                if b[REC] != 1 {
                    return Err(LabelStageError::Spill(format!(
                        "session {id}: point {at} was labelled by no tile"
                    )));
                }
                let r = Rec::get(&b[..REC]);
                if r.idx as u64 != at {
                    return Err(LabelStageError::Spill(format!(
                        "session {id}: the result of point {} found at {at}",
                        r.idx
                    )));
                }
                m.xyz.push(r.p);
                m.label.push(label_value(r.max_d, lambda));
                m.max_d.push(r.max_d);
                m.argmax.push(r.argmax);
                m.n_sessions.push(r.n);
            }
            f(&m)?;
            done += n as u64;
        }
        Ok(())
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

    // Pass 1: each session, alone and a chunk at a time, into its spill file.
    progress.phase("sessions", Some(n as u64), lts_core::Unit::Items);
    let mut spilled: Vec<Spilled> = Vec::with_capacity(n);
    let mut most_chunk_points = 0u64;
    for k in 0..n {
        let mut stored = match n_old {
            Some(n0) if k < n0 => Some(lake.labels_chunks(site, &ids[k], &ids[..n0])?),
            _ => None,
        };
        let stored_rows = stored.as_ref().map_or(0, |s| s.rows());
        let (mut taken, mut mismatch) = (0u64, false);
        let (mut kept_box, mut seen_box): (Option<Box2>, Option<Box2>) = (None, None);
        let mut spill = Spill::empty()?;
        let mut observed = Observed::new()?;
        for chunk in run.chunks(lake, k, options.chunk_points)? {
            let chunk = chunk?;
            most_chunk_points = most_chunk_points.max(chunk.read as u64);
            kept_box = extend_box(kept_box, &chunk.kept);
            seen_box = match (seen_box, finite_box(&chunk.observed)) {
                (Some(a), Some(b)) => Some(union(a, b)),
                (a, b) => a.or(b),
            };
            let want = chunk.kept.len() as u64;
            let state = match stored.as_mut() {
                Some(s) if taken + want <= s.rows() => {
                    taken += want;
                    let m = s.take(chunk.kept.len())?;
                    Some(SessionLabels {
                        max_d: m.max_d,
                        argmax: m.argmax,
                        n_sessions: m.n_sessions,
                    })
                }
                Some(_) => {
                    mismatch = true;
                    stored = None;
                    None
                }
                None => None,
            };
            let (a, b) = rayon::join(
                || spill.append(&chunk.kept, state.as_ref(), size, margin),
                || observed.append(&chunk.observed),
            );
            a?;
            b?;
        }
        if let Some(s) = &stored
            && taken != s.rows()
        {
            mismatch = true;
        }
        if mismatch {
            tracing::warn!(
                "session {}: {stored_rows} stored labels for {} points; recomputing everything",
                ids[k],
                spill.points
            );
            n_old = None;
        }
        let sensors = run.viewpoints(lake, k, kept_box, params)?;
        let mut coverage = CoverageBuilder::new(
            seen_box,
            params.coverage_cell_m,
            params.coverage_dilate_cells,
        );
        observed.mark(&mut coverage, options.chunk_points)?;
        let coverage =
            coverage.finish((!sensors.is_empty()).then_some((&sensors[..], params.sensor_range_m)));
        let points = spill.points as usize;
        spilled.push(Spilled {
            spill,
            coverage,
            points,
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
        most_chunk_points,
        ..TileStats::default()
    };
    let mut results: Vec<Results> = spilled
        .iter()
        .map(|s| Results::new(s.points as u64))
        .collect::<Result<_, _>>()?;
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
            results[k].put(query, &state, &ids[k])?;
        }
        progress.position(done as u64 + 1);
    }
    let counts: Vec<usize> = spilled.iter().map(|s| s.points).collect();
    drop(spilled);

    // Pass 3: each session's labels, in its own order, into its labels files.
    progress.phase("labels", Some(n as u64), lts_core::Unit::Items);
    let mut points = Vec::with_capacity(n);
    for (k, r) in results.into_iter().enumerate() {
        r.for_each_part(
            lts_lake::LABELS_FILE_ROWS,
            params.lambda,
            &ids[k],
            &mut |part| Ok(writer.write(k, part)?),
        )?;
        points.push(counts[k] as u64);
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
        run_chunked(lake, site, full, tile, TileOptions::default().chunk_points)
    }

    fn run_chunked(lake: &Lake, site: &SiteId, full: bool, tile: f32, chunk: usize) -> LabelReport {
        label_site_tiled(
            lake,
            site,
            &LabelParams::default(),
            full,
            &TileOptions {
                tile_size_m: tile,
                chunk_points: chunk,
            },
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
            &TileOptions {
                tile_size_m: 1.5,
                ..TileOptions::default()
            },
            &lts_core::NoProgress,
        )
        .expect_err("too small");
        assert!(err.to_string().contains("tile size 1.5 m"), "{err}");
    }

    /// A site of `copies` x `copies` lots 20 m apart: sessions of several row groups.
    fn grid(copies: usize) -> Vec<[f32; 2]> {
        (0..copies * copies)
            .map(|i| [(i % copies) as f32 * 20.0, (i / copies) as f32 * 20.0])
            .collect()
    }

    /// A lake in `dir` whose site "lots" has three sessions of the lots at `copies`.
    fn three_sessions(
        dir: &std::path::Path,
        copies: &[[f32; 2]],
    ) -> (Lake, SiteId, Vec<SessionId>) {
        let lake = Lake::open(dir.join("lake").to_str().expect("utf-8")).expect("lake");
        let site = SiteId::new("lots").expect("site");
        let ids = (0..3)
            .map(|k| add_session(&lake, &site, k, copies))
            .collect();
        (lake, site, ids)
    }

    #[test]
    fn sessions_read_a_row_group_at_a_time_give_the_same_labels() {
        let dir = tempfile::tempdir().expect("tempdir");
        let copies = grid(6);
        let (lake, site, mut ids) = three_sessions(dir.path(), &copies);
        let rows = lts_lake::ROW_GROUP_ROWS;
        let groups = lake.prepared_row_groups(&site, &ids[0]).expect("groups");
        assert!(groups.len() >= 2, "{} row groups", groups.len());

        // One row group at a time against the whole session at once.
        let small = run_chunked(&lake, &site, true, 30.0, 1);
        let t = small.tiles.expect("tiles");
        assert!(
            t.most_chunk_points <= rows as u64,
            "{} points read at once",
            t.most_chunk_points
        );
        let whole = run_chunked(&lake, &site, true, 30.0, usize::MAX);
        let largest = ids
            .iter()
            .map(|s| lake.prepared_chunks(&site, s, 1).expect("chunks").rows())
            .max();
        assert_eq!(
            whole.tiles.expect("tiles").most_chunk_points,
            largest.expect("sessions")
        );
        let small_bits = bits(&lake, &site, &ids, small.labels_version);
        assert_eq!(small_bits, bits(&lake, &site, &ids, whole.labels_version));
        assert_eq!(small_bits, whole_site(&lake, &site));

        // A month more, its stored labels read in step with the points.
        ids.push(add_session(&lake, &site, 3, &copies));
        let inc = run_chunked(&lake, &site, false, 30.0, 1);
        assert_eq!(inc.mode, LabelMode::Incremental);
        assert_eq!(
            bits(&lake, &site, &ids, inc.labels_version),
            whole_site(&lake, &site)
        );
    }

    #[test]
    fn stored_labels_of_other_points_than_the_session_make_the_run_full() {
        let dir = tempfile::tempdir().expect("tempdir");
        let copies = grid(3);
        let (lake, site, mut ids) = three_sessions(dir.path(), &copies);
        run_chunked(&lake, &site, true, 30.0, 1);
        ids.push(add_session(&lake, &site, 3, &copies));
        // The stored labels of the first session lose their last point, or gain one, and are
        // committed again with the run's own record, as if nothing had changed.
        let stored: Vec<LabelMap> = ids[..3]
            .iter()
            .map(|s| lake.read_labels(&site, s, &ids[..3], None).expect("labels"))
            .collect();
        let (_, meta) = lake
            .label_commits()
            .expect("commits")
            .pop()
            .expect("a labels commit");
        let meta: std::collections::HashMap<String, serde_json::Value> = meta.into_iter().collect();
        // Unchanged, they are reused; a point fewer or more, the run is a full one.
        for change in [None, Some(-1), Some(1)] {
            let mut maps = stored.clone();
            let n = maps[0].len();
            match change {
                Some(-1) => drop(maps[0].split_off(n - 1)),
                Some(_) => {
                    let extra = maps[0].clone().split_off(n - 1);
                    maps[0].append(extra);
                }
                None => {}
            }
            lake.write_labels(&site, &ids[..3], &maps, &meta)
                .expect("write");
            let rep = run_chunked(&lake, &site, false, 30.0, 1);
            let want = match change {
                None => LabelMode::Incremental,
                Some(_) => LabelMode::Full,
            };
            assert_eq!(rep.mode, want, "{change:?} points");
            assert_eq!(
                bits(&lake, &site, &ids, rep.labels_version),
                whole_site(&lake, &site),
                "{change:?} points"
            );
        }
    }

    #[test]
    fn what_is_held_at_once_stays_the_same_when_the_site_grows_fourfold() {
        let dir = tempfile::tempdir().expect("tempdir");
        let lake = Lake::open(dir.path().join("lake").to_str().expect("utf-8")).expect("lake");
        let (one, four) = (
            SiteId::new("one").expect("site"),
            SiteId::new("four").expect("site"),
        );
        for k in 0..3 {
            add_session(&lake, &one, k, &grid(5));
            add_session(&lake, &four, k, &grid(10));
        }
        let a = run_chunked(&lake, &one, true, 5.0, 1).tiles.expect("tiles");
        let b = run_chunked(&lake, &four, true, 5.0, 1)
            .tiles
            .expect("tiles");
        assert_eq!(b.largest_session_points, 4 * a.largest_session_points);
        assert!(
            b.tiles >= 4 * a.tiles - 4,
            "{} vs {} tiles",
            b.tiles,
            a.tiles
        );
        // A session is read a row group at a time on both sites.
        assert!(a.largest_session_points > lts_lake::ROW_GROUP_ROWS as u64);
        assert_eq!(a.most_chunk_points, lts_lake::ROW_GROUP_ROWS as u64);
        assert_eq!(b.most_chunk_points, a.most_chunk_points);
        // The tile's working set (every session's grown block) stays that of the small site.
        assert!(
            b.most_tile_points as f64 <= 1.02 * a.most_tile_points as f64,
            "{} points in a tile of the large site, {} in the small one",
            b.most_tile_points,
            a.most_tile_points
        );
    }
}
