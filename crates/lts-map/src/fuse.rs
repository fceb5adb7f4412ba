//! Fusing sessions' scored points on a voxel grid into a long-term map.
//!
//! Each session's points are binned into voxels (a code per point, sorted in parallel; the
//! points of a voxel summed in their stored order) and merged into the map's voxels, sessions in
//! time order. Sums are f64 and added in that order whatever the batching, so fusing the same
//! sessions always gives the same map, bit for bit. Memory holds every voxel seen so far (a
//! transient one is dropped only at the end: until then it may still turn out stable) and one
//! session.

use std::cmp::Ordering;

use lts_core::voxel::{VoxelGrid, VoxelRounding};
use lts_core::{LongTermMap, MapLayer, SessionId};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Voxel indices are kept in 21 bits each, centred on the site origin.
const OFFSET: i64 = 1 << 20;

/// Why a map could not be fused.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// A parameter is out of range.
    #[error("map parameter {name}: {message}")]
    Param {
        /// The parameter.
        name: &'static str,
        /// Why.
        message: String,
    },
    /// A point is not finite or too far from the site origin for the grid.
    #[error("session {session}: point {index} at {point:?} {message}")]
    Point {
        /// The session.
        session: SessionId,
        /// The point's index in the session.
        index: usize,
        /// The point.
        point: [f32; 3],
        /// What is wrong.
        message: String,
    },
    /// Points and scores differ in number, or more sessions than announced.
    #[error("session {session}: {message}")]
    Input {
        /// The session.
        session: SessionId,
        /// What is wrong.
        message: String,
    },
}

/// How the map is built.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapParams {
    /// Voxel edge, metres.
    pub voxel_m: f64,
    /// A voxel is long-term stable when its mean stability is below this.
    pub stable_below: f32,
    /// ...and at least this many sessions observed it.
    pub min_sessions: u32,
}

impl Default for MapParams {
    fn default() -> Self {
        Self {
            voxel_m: 0.2,
            stable_below: 0.5,
            min_sessions: 2,
        }
    }
}

impl MapParams {
    /// Checks the ranges: a voxel of 1 mm to 10 m, a threshold in (0, 1], one session or more.
    pub fn validate(&self) -> Result<(), MapError> {
        if !(0.001..=10.0).contains(&self.voxel_m) {
            return Err(MapError::Param {
                name: "voxel",
                message: format!("{} m is outside 0.001-10 m", self.voxel_m),
            });
        }
        if !(self.stable_below > 0.0 && self.stable_below <= 1.0) {
            return Err(MapError::Param {
                name: "threshold",
                message: format!("{} is outside (0, 1]", self.stable_below),
            });
        }
        if self.min_sessions == 0 {
            return Err(MapError::Param {
                name: "min-sessions",
                message: "must be at least 1".into(),
            });
        }
        Ok(())
    }
}

/// The points of one voxel in one session, or in all sessions so far.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Cell {
    code: u64,
    sum: [f64; 3],
    score: f64,
    n: u32,
}

impl Cell {
    fn centroid(&self) -> [f32; 3] {
        let n = f64::from(self.n);
        self.sum.map(|s| (s / n) as f32)
    }

    fn mean(&self) -> f32 {
        (self.score / f64::from(self.n)) as f32
    }
}

/// Builds a long-term map from sessions given one at a time, in time order.
#[derive(Debug)]
pub struct Fuser {
    params: MapParams,
    grid: VoxelGrid,
    sessions: Vec<SessionId>,
    capacity: usize,
    words: usize,
    /// Every voxel so far, by code.
    cells: Vec<Cell>,
    /// `words` per cell: the sessions that observed it.
    seen: Vec<u64>,
    /// The last session's own voxels, by code.
    last: Vec<Cell>,
}

impl Fuser {
    /// A fuser for at most `sessions` sessions.
    pub fn new(params: MapParams, sessions: usize) -> Result<Self, MapError> {
        params.validate()?;
        Ok(Self {
            params,
            grid: VoxelGrid::new(params.voxel_m, VoxelRounding::Divided),
            sessions: Vec::with_capacity(sessions),
            capacity: sessions,
            words: LongTermMap::words_for(sessions),
            cells: Vec::new(),
            seen: Vec::new(),
            last: Vec::new(),
        })
    }

    /// Adds the next session (later than every session added before): its points in the
    /// reference frame and their stability (0 stable, 1 dynamic).
    pub fn add(
        &mut self,
        session: &SessionId,
        xyz: &[[f32; 3]],
        score: &[f32],
    ) -> Result<(), MapError> {
        let input = |message: String| MapError::Input {
            session: session.clone(),
            message,
        };
        if xyz.len() != score.len() {
            return Err(input(format!(
                "{} points but {} scores",
                xyz.len(),
                score.len()
            )));
        }
        if self.sessions.len() == self.capacity {
            return Err(input(format!(
                "more sessions than the {} the map was started for",
                self.capacity
            )));
        }
        if self.sessions.contains(session) {
            return Err(input("added twice".into()));
        }
        let cells = self.cells_of(session, xyz, score)?;
        self.merge(&cells, self.sessions.len());
        self.sessions.push(session.clone());
        self.last = cells;
        Ok(())
    }

    /// A session's voxels, sorted by code; each voxel's points summed in their order.
    fn cells_of(
        &self,
        session: &SessionId,
        xyz: &[[f32; 3]],
        score: &[f32],
    ) -> Result<Vec<Cell>, MapError> {
        let grid = self.grid;
        let mut coded: Vec<(u64, u32)> = xyz
            .par_iter()
            .enumerate()
            .map(|(i, p)| code(grid, *p).map(|c| (c, i as u32)).map_err(|m| (i, m)))
            .collect::<Result<_, _>>()
            .map_err(|(index, message)| MapError::Point {
                session: session.clone(),
                index,
                point: xyz[index],
                message,
            })?;
        coded.par_sort_unstable();
        let mut cells: Vec<Cell> = Vec::new();
        for &(c, i) in &coded {
            let (p, s) = (xyz[i as usize], score[i as usize]);
            match cells.last_mut() {
                Some(cell) if cell.code == c => {
                    for (sum, v) in cell.sum.iter_mut().zip(p) {
                        *sum += f64::from(v);
                    }
                    cell.score += f64::from(s);
                    cell.n += 1;
                }
                _ => cells.push(Cell {
                    code: c,
                    sum: p.map(f64::from),
                    score: f64::from(s),
                    n: 1,
                }),
            }
        }
        Ok(cells)
    }

    /// Merges a session's voxels (session index `s`) into the map's.
    fn merge(&mut self, new: &[Cell], s: usize) {
        let w = self.words;
        let bit = |seen: &mut [u64]| seen[s / 64] |= 1 << (s % 64);
        let mut cells = Vec::with_capacity(self.cells.len() + new.len());
        let mut seen = Vec::with_capacity((self.cells.len() + new.len()) * w);
        let (mut a, mut b) = (0, 0);
        loop {
            let order = match (self.cells.get(a), new.get(b)) {
                (None, None) => break,
                (Some(_), None) => Ordering::Less,
                (None, Some(_)) => Ordering::Greater,
                (Some(x), Some(y)) => x.code.cmp(&y.code),
            };
            let at = seen.len();
            match order {
                // A voxel only the map had.
                Ordering::Less => {
                    cells.push(self.cells[a]);
                    seen.extend_from_slice(&self.seen[a * w..(a + 1) * w]);
                    a += 1;
                }
                // A voxel only this session has.
                Ordering::Greater => {
                    cells.push(new[b]);
                    seen.resize(at + w, 0);
                    bit(&mut seen[at..]);
                    b += 1;
                }
                // Both: the session's sums added to the map's.
                Ordering::Equal => {
                    let mut c = self.cells[a];
                    for (sum, v) in c.sum.iter_mut().zip(new[b].sum) {
                        *sum += v;
                    }
                    c.score += new[b].score;
                    c.n += new[b].n;
                    cells.push(c);
                    seen.extend_from_slice(&self.seen[a * w..(a + 1) * w]);
                    bit(&mut seen[at..]);
                    a += 1;
                    b += 1;
                }
            }
        }
        self.cells = cells;
        self.seen = seen;
    }

    /// Sessions added so far.
    pub fn sessions(&self) -> &[SessionId] {
        &self.sessions
    }

    /// The map: the long-term stable voxels (all sessions' points) and, of the others, those
    /// the last session observed (its points only); voxels in neither are left out.
    pub fn finish(self) -> LongTermMap {
        let w = self.words;
        let words = LongTermMap::words_for(self.sessions.len());
        let mut m = LongTermMap {
            sessions: self.sessions,
            ..Default::default()
        };
        let last = m.sessions.len().wrapping_sub(1);
        let mut l = 0;
        for (i, c) in self.cells.iter().enumerate() {
            let seen = &self.seen[i * w..i * w + words];
            let n_sessions: u32 = seen.iter().map(|x| x.count_ones()).sum();
            while l < self.last.len() && self.last[l].code < c.code {
                l += 1;
            }
            let (cell, layer) =
                if c.mean() < self.params.stable_below && n_sessions >= self.params.min_sessions {
                    (c, MapLayer::Stable)
                } else if l < self.last.len() && self.last[l].code == c.code {
                    debug_assert!(seen[last / 64] >> (last % 64) & 1 == 1);
                    (&self.last[l], MapLayer::Latest)
                } else {
                    continue;
                };
            m.xyz.push(cell.centroid());
            m.stability.push(cell.mean());
            m.n_points.push(cell.n);
            m.layer.push(layer);
            m.seen.extend_from_slice(seen);
        }
        m
    }
}

/// The voxel code of a point: the 3-D Morton code of its voxel indices, offset to be positive.
fn code(grid: VoxelGrid, p: [f32; 3]) -> Result<u64, String> {
    if !p.iter().all(|c| c.is_finite()) {
        return Err("is not finite".into());
    }
    let k = grid.key(p);
    if k.iter().any(|&i| !(-OFFSET..OFFSET).contains(&i)) {
        return Err(format!(
            "is more than {:.0} m from the site origin: too far for a {} m grid",
            OFFSET as f64 * grid.edge(),
            grid.edge()
        ));
    }
    let u = k.map(|i| (i + OFFSET) as u32);
    Ok(lts_core::spatial::morton3(u[0], u[1], u[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(s: &str) -> SessionId {
        SessionId::new(s).unwrap()
    }

    /// Three hand-made sessions on a 1 m grid: a wall voxel seen by all three, a car voxel seen
    /// by the first two, a bench seen by the last only, a post seen by the first only.
    #[test]
    fn three_sessions_by_hand() {
        let params = MapParams {
            voxel_m: 1.0,
            stable_below: 0.5,
            min_sessions: 2,
        };
        let mut f = Fuser::new(params, 3).unwrap();
        let wall = [0.5, 0.5, 0.5];
        let car = [3.5, 0.5, 0.5];
        let post = [-1.5, 0.5, 0.5];
        let bench = [0.5, 3.5, 0.5];
        f.add(
            &id("a"),
            &[wall, car, post, [0.25, 0.5, 0.5]],
            &[0.0, 0.9, 0.1, 0.2],
        )
        .unwrap();
        f.add(&id("b"), &[car, wall], &[0.7, 0.1]).unwrap();
        f.add(&id("c"), &[wall, bench, bench], &[0.3, 0.8, 0.6])
            .unwrap();
        let m = f.finish();
        assert_eq!(m.sessions, vec![id("a"), id("b"), id("c")]);
        // Morton order: the post (x index -2) after the wall? Find each by position.
        let find = |p: [f32; 3]| {
            (0..m.len())
                .find(|&i| (0..3).all(|k| (m.xyz[i][k] - p[k]).abs() < 0.3))
                .unwrap_or_else(|| panic!("no voxel near {p:?}: {:?}", m.xyz))
        };
        // Wall: 4 points (two from a), mean score (0 + 0.2 + 0.1 + 0.3) / 4 = 0.15: stable.
        let w = find(wall);
        assert_eq!(m.layer[w], MapLayer::Stable);
        assert_eq!(m.n_points[w], 4);
        assert!((m.stability[w] - 0.15).abs() < 1e-6);
        assert!((m.xyz[w][0] - (0.5 + 0.25 + 0.5 + 0.5) / 4.0).abs() < 1e-6);
        assert_eq!(m.sessions_of(w).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert_eq!((m.first_seen(w), m.last_seen(w)), (Some(0), Some(2)));
        assert_eq!(m.n_sessions(w), 3);
        // Bench: only the last session, unstable: the latest layer with c's two points.
        let b = find(bench);
        assert_eq!(m.layer[b], MapLayer::Latest);
        assert_eq!(m.n_points[b], 2);
        assert!((m.stability[b] - 0.7).abs() < 1e-6);
        assert_eq!(m.sessions_of(b).collect::<Vec<_>>(), vec![2]);
        assert_eq!((m.first_seen(b), m.last_seen(b)), (Some(2), Some(2)));
        // The car (a, b; mean 0.8) and the post (a only, stable but one session) are gone:
        // neither long-term stable nor seen by the last session.
        assert_eq!(m.len(), 2, "{:?}", m.xyz);
    }

    /// A voxel stable on average but last seen long ago stays; one seen by the last session
    /// and stable is in the stable layer with every session's points.
    #[test]
    fn layers_are_disjoint() {
        let params = MapParams {
            voxel_m: 0.5,
            ..Default::default()
        };
        let mut f = Fuser::new(params, 3).unwrap();
        let p = [1.1f32, 1.1, 1.1];
        let q = [5.1f32, 1.1, 1.1];
        f.add(&id("s1"), &[p, q], &[0.1, 0.2]).unwrap();
        f.add(&id("s2"), &[p, q], &[0.1, 0.2]).unwrap();
        f.add(&id("s3"), &[p], &[0.9]).unwrap();
        let m = f.finish();
        assert_eq!(m.len(), 2);
        // p: mean (0.1 + 0.1 + 0.9) / 3 = 0.367 < 0.5 and three sessions: stable.
        // q: mean 0.2, two sessions, not seen by s3: still stable.
        assert!(m.layer.iter().all(|l| *l == MapLayer::Stable));
        assert_eq!(m.n_points, vec![3, 2]);
    }

    #[test]
    fn sessions_beyond_sixty_four_keep_their_bits() {
        let mut f = Fuser::new(MapParams::default(), 70).unwrap();
        for s in 0..70 {
            let pts: Vec<[f32; 3]> = if s % 2 == 0 {
                vec![[0.05, 0.05, 0.05]]
            } else {
                vec![[0.05, 0.05, 0.05], [9.05, 0.05, 0.05]]
            };
            f.add(&id(&format!("s{s:02}")), &pts, &vec![0.0; pts.len()])
                .unwrap();
        }
        assert!(
            f.add(&id("late"), &[[0.0; 3]], &[0.0]).is_err(),
            "a 71st session must be refused"
        );
        let m = f.finish();
        assert_eq!(m.words(), 2);
        let far = (0..m.len()).find(|&i| m.xyz[i][0] > 5.0).unwrap();
        let odd: Vec<usize> = (0..70).filter(|s| s % 2 == 1).collect();
        assert_eq!(m.sessions_of(far).collect::<Vec<_>>(), odd);
        assert_eq!(m.last_seen(far), Some(69));
        assert_eq!(m.n_sessions(1 - far), 70);
    }

    #[test]
    fn bad_points_and_parameters_are_named() {
        let mut f = Fuser::new(MapParams::default(), 2).unwrap();
        let e = f
            .add(&id("a"), &[[0.0; 3], [f32::NAN, 0.0, 0.0]], &[0.0, 0.0])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("session a: point 1") && e.contains("not finite"),
            "{e}"
        );
        let e = f.add(&id("a"), &[[1e6, 0.0, 0.0]], &[0.0]).unwrap_err();
        assert!(e.to_string().contains("from the site origin"), "{e}");
        let e = f.add(&id("a"), &[[0.0; 3]], &[]).unwrap_err();
        assert!(e.to_string().contains("1 points but 0 scores"), "{e}");
        let bad = MapParams {
            voxel_m: 0.0,
            ..Default::default()
        };
        assert!(
            Fuser::new(bad, 1)
                .unwrap_err()
                .to_string()
                .contains("voxel")
        );
    }

    /// Fusing a session's points in any batching of sessions gives the same sums: the map of
    /// the same sessions is the same, bit for bit, and each voxel's sums equal a brute-force
    /// grouping of the points.
    #[test]
    fn matches_a_brute_force_grouping() {
        let mut rng = lts_core::rng::SplitMix64::new(7);
        let sessions: Vec<(SessionId, Vec<[f32; 3]>, Vec<f32>)> = (0..4)
            .map(|s| {
                let n = 2000;
                let xyz: Vec<[f32; 3]> = (0..n)
                    .map(|_| {
                        [
                            rng.range_f32(-3.0, 3.0),
                            rng.range_f32(-3.0, 3.0),
                            rng.range_f32(0.0, 2.0),
                        ]
                    })
                    .collect();
                let sc: Vec<f32> = (0..n).map(|_| rng.f32()).collect();
                (id(&format!("s{s}")), xyz, sc)
            })
            .collect();
        let params = MapParams {
            voxel_m: 0.5,
            stable_below: 1.0,
            min_sessions: 1,
        };
        let build = || {
            let mut f = Fuser::new(params, sessions.len()).unwrap();
            for (id, xyz, sc) in &sessions {
                f.add(id, xyz, sc).unwrap();
            }
            f.finish()
        };
        let m = build();
        assert_eq!(m, build());
        // Brute force: every voxel with its points, in session then point order.
        let mut groups: std::collections::BTreeMap<[i64; 3], (Vec<f64>, f64, u32, u64)> =
            Default::default();
        let grid = VoxelGrid::new(0.5, VoxelRounding::Divided);
        for (s, (_, xyz, sc)) in sessions.iter().enumerate() {
            for (p, v) in xyz.iter().zip(sc) {
                let g = groups
                    .entry(grid.key(*p))
                    .or_insert((vec![0.0; 3], 0.0, 0, 0));
                for (sum, v) in g.0.iter_mut().zip(p) {
                    *sum += f64::from(*v);
                }
                g.1 += f64::from(*v);
                g.2 += 1;
                g.3 |= 1 << s;
            }
        }
        // With a threshold of 1, every voxel below it is stable; the rest the last session
        // may hold. Check the stable ones exactly.
        let stable: Vec<usize> = (0..m.len())
            .filter(|&i| m.layer[i] == MapLayer::Stable)
            .collect();
        let expected = groups
            .values()
            .filter(|g| g.1 / f64::from(g.2) < 1.0)
            .count();
        assert_eq!(stable.len(), expected);
        for i in stable {
            let key = grid.key(m.xyz[i]);
            let g = &groups[&key];
            assert_eq!(m.n_points[i], g.2);
            assert_eq!(m.seen[i], g.3);
            assert!((m.stability[i] - (g.1 / f64::from(g.2)) as f32).abs() < 1e-6);
        }
    }
}
