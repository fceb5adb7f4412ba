//! Long-term stability labels, computed in full or kept up to date session by session.
//!
//! For a point p of session k: `d_j = min(distance from p to the nearest point of session j,
//! max_distance_m)` for every other session j whose [`Coverage`] covers p; the label is
//! `1 - exp(-lambda * max_j d_j)`. [`SessionLabels`] keeps, per point, the running maximum, the
//! session that gave it and how many sessions covered the point, which is all that adding,
//! removing or replacing a session needs.
//!
//! Ties: the state is the maximum of `(d_j, -j)` in lexicographic order (on equal distance the
//! lowest session index wins). That maximum does not depend on the order sessions are merged
//! in, and each `d_j` is a deterministic function of (point, session j), so the incremental paths
//! give the full recompute's result bit for bit.

use crate::coverage::Coverage;
use crate::nn::GridIndex;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Points per parallel task.
const CHUNK: usize = 4096;
/// Most sessions a site may hold (`n_sessions` is a u16).
pub const MAX_SESSIONS: usize = u16::MAX as usize;

/// Why labelling refused its input.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LabelError {
    /// A parameter is out of range.
    #[error("invalid label parameter: {0}")]
    BadParams(String),
    /// Two inputs that must have the same length do not.
    #[error("{what}: expected {expected}, got {got}")]
    Mismatch {
        /// What was compared.
        what: &'static str,
        /// The length required.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// A session index is not in the list.
    #[error("session index {index} out of range ({len} sessions)")]
    OutOfRange {
        /// The index given.
        index: usize,
        /// Number of sessions.
        len: usize,
    },
    /// More sessions than [`MAX_SESSIONS`].
    #[error("{0} sessions; at most {MAX_SESSIONS} are supported")]
    TooMany(usize),
}

/// Parameters of the labelling.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LabelParams {
    /// Decay per metre of the label `1 - exp(-lambda * d)`. Default 5.0: a displacement of
    /// 0.14 m gives 0.5, 0.5 m gives 0.92 (clearly dynamic), registration noise of 2 cm gives
    /// 0.1. LTS-NET's labels use such a decay so that about half a metre is clearly dynamic.
    pub lambda: f32,
    /// Distances are capped here (metres): beyond it the label is within 1e-4 of 1 anyway.
    /// Default 2.0 (exp(-5 * 2) = 4.5e-5).
    pub max_distance_m: f32,
    /// Edge of the 2-D coverage cells (metres). Default 1.0.
    pub coverage_cell_m: f32,
    /// Coverage cells are grown by this many cells around every observed one. Default 1.
    pub coverage_dilate_cells: u32,
    /// With sensor positions, coverage is also limited to this range (x, y) around them
    /// (metres). Default 80.0.
    pub sensor_range_m: f32,
    /// Nearest-neighbour grid cell edge (metres); `None` picks it from the point density.
    pub nn_cell_m: Option<f32>,
}

impl Default for LabelParams {
    fn default() -> Self {
        Self {
            lambda: 5.0,
            max_distance_m: 2.0,
            coverage_cell_m: 1.0,
            coverage_dilate_cells: 1,
            sensor_range_m: 80.0,
            nn_cell_m: None,
        }
    }
}

impl LabelParams {
    /// Checks that every parameter is finite and positive.
    pub fn validate(&self) -> Result<(), LabelError> {
        let pos = |v: f32, name: &str| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(LabelError::BadParams(format!(
                    "{name} must be finite and > 0, got {v}"
                )))
            }
        };
        pos(self.lambda, "lambda")?;
        pos(self.max_distance_m, "max_distance_m")?;
        pos(self.coverage_cell_m, "coverage_cell_m")?;
        pos(self.sensor_range_m, "sensor_range_m")?;
        if let Some(c) = self.nn_cell_m {
            pos(c, "nn_cell_m")?;
        }
        Ok(())
    }

    /// A `max_distance_m` such that `exp(-lambda * d) < tolerance` beyond it.
    pub fn cap_for(lambda: f32, tolerance: f32) -> f32 {
        -tolerance.ln() / lambda
    }
}

/// The label of a maximum distance: `1 - exp(-lambda * d)`.
#[inline]
pub fn label_value(max_d: f32, lambda: f32) -> f32 {
    1.0 - (-lambda * max_d).exp()
}

/// One session as the labelling sees it; all coordinates in the site's reference frame.
#[derive(Debug, Clone, Copy)]
pub struct SessionInput<'a> {
    /// The session's name (for logs).
    pub id: &'a str,
    /// The points to label (off-ground, non-outlier), ideally in Morton order.
    pub points: &'a [[f32; 3]],
    /// All its off-ground points: the nearest-neighbour targets and the coverage.
    pub coverage_points: &'a [[f32; 3]],
    /// Sensor positions along its trajectory; empty when unknown (coverage is then the
    /// occupancy alone).
    pub sensor_positions: &'a [[f32; 3]],
}

/// The labelling state of one session's points.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionLabels {
    /// Per point, the largest capped distance to a covering session (0 when none covers it).
    pub max_d: Vec<f32>,
    /// Per point, the session index that gave `max_d` (lowest index on ties); -1 when no other
    /// session covered the point.
    pub argmax: Vec<i32>,
    /// Per point, how many other sessions covered it (the label rests on these).
    pub n_sessions: Vec<u16>,
}

impl SessionLabels {
    /// The state before any other session: every point uncovered.
    pub fn new(n: usize) -> Self {
        Self {
            max_d: vec![0.0; n],
            argmax: vec![-1; n],
            n_sessions: vec![0; n],
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.max_d.len()
    }

    /// True when the session has no point.
    pub fn is_empty(&self) -> bool {
        self.max_d.is_empty()
    }

    /// The labels `1 - exp(-lambda * max_d)`, 0 where no session covered the point.
    pub fn label(&self, lambda: f32) -> Vec<f32> {
        self.max_d
            .par_iter()
            .map(|d| label_value(*d, lambda))
            .collect()
    }

    /// True when both states are equal bit for bit (f32 compared by bits).
    pub fn bit_eq(&self, other: &Self) -> bool {
        self.argmax == other.argmax
            && self.n_sessions == other.n_sessions
            && self.max_d.len() == other.max_d.len()
            && self
                .max_d
                .iter()
                .zip(&other.max_d)
                .all(|(a, b)| a.to_bits() == b.to_bits())
    }
}

/// One session's search structures: its nearest-neighbour index and its coverage.
#[derive(Debug, Clone)]
pub struct PreparedSession {
    /// Index over its `coverage_points`.
    pub index: GridIndex,
    /// Where it looked.
    pub coverage: Coverage,
}

impl PreparedSession {
    /// Builds both structures for `s`.
    pub fn new(s: &SessionInput<'_>, p: &LabelParams) -> Self {
        let (index, coverage) = rayon::join(
            || GridIndex::build(s.coverage_points, p.max_distance_m, p.nn_cell_m),
            || coverage_of(s, p),
        );
        Self { index, coverage }
    }
}

impl PreparedSession {
    /// Like [`PreparedSession::new`], with the coverage taken from `observed` (for example every
    /// point the session saw, ground included) instead of the nearest-neighbour targets: a
    /// structure that is new in another session stands where this one saw only ground, and this
    /// session did observe that place.
    pub fn with_observed(s: &SessionInput<'_>, observed: &[[f32; 3]], p: &LabelParams) -> Self {
        let (index, coverage) = rayon::join(
            || GridIndex::build(s.coverage_points, p.max_distance_m, p.nn_cell_m),
            || observed_coverage(s, observed, p),
        );
        Self { index, coverage }
    }
}

/// The coverage of `s` taken from `observed` (see [`PreparedSession::with_observed`]).
pub fn observed_coverage(s: &SessionInput<'_>, observed: &[[f32; 3]], p: &LabelParams) -> Coverage {
    let sensors =
        (!s.sensor_positions.is_empty()).then_some((s.sensor_positions, p.sensor_range_m));
    Coverage::from_points(
        observed,
        p.coverage_cell_m,
        p.coverage_dilate_cells,
        sensors,
    )
}

fn coverage_of(s: &SessionInput<'_>, p: &LabelParams) -> Coverage {
    let sensors =
        (!s.sensor_positions.is_empty()).then_some((s.sensor_positions, p.sensor_range_m));
    Coverage::from_points(
        s.coverage_points,
        p.coverage_cell_m,
        p.coverage_dilate_cells,
        sensors,
    )
}

/// Merges `target`'s capped distances from `pts` (the points of `state`) into `state`, as
/// session `j`.
fn merge_pair(state: &mut SessionLabels, target: &PreparedSession, pts: &[[f32; 3]], j: i32) {
    merge_distances(state, &target.index, &target.coverage, pts, j);
}

#[inline]
fn merge(cur_d: &mut f32, cur_a: &mut i32, d: f32, j: i32) {
    if *cur_a < 0 || d > *cur_d || (d == *cur_d && j < *cur_a) {
        *cur_d = d;
        *cur_a = j;
    }
}

/// Merges session `j`'s capped distances from `pts` (the points of `state`, in order) to the
/// points of `index` into `state`, for the points that `coverage` covers. One pass: each chunk
/// of points is searched and merged at once, with buffers kept across the chunks of a task.
pub(crate) fn merge_distances(
    state: &mut SessionLabels,
    index: &GridIndex,
    coverage: &Coverage,
    pts: &[[f32; 3]],
    j: i32,
) {
    debug_assert_eq!(state.len(), pts.len());
    state
        .max_d
        .par_chunks_mut(CHUNK)
        .zip(state.argmax.par_chunks_mut(CHUNK))
        .zip(state.n_sessions.par_chunks_mut(CHUNK))
        .zip(pts.par_chunks(CHUNK))
        .for_each_init(
            || (index.blocks(), Vec::new(), Vec::new(), Vec::new()),
            |(blocks, pos, sel, d), (((md, am), ns), q)| {
                pos.clear();
                sel.clear();
                for (i, p) in q.iter().enumerate() {
                    if coverage.covers(*p) {
                        pos.push(i);
                        sel.push(*p);
                    }
                }
                d.clear();
                d.resize(sel.len(), 0.0f32);
                blocks.nearest_into(sel, d);
                for (&i, &dv) in pos.iter().zip(d.iter()) {
                    if !dv.is_nan() {
                        ns[i] += 1;
                        merge(&mut md[i], &mut am[i], dv, j);
                    }
                }
            },
        );
}

fn check_sessions(n: usize) -> Result<(), LabelError> {
    if n > MAX_SESSIONS {
        Err(LabelError::TooMany(n))
    } else {
        Ok(())
    }
}

fn check_state(
    existing: &[SessionLabels],
    sessions: &[SessionInput<'_>],
) -> Result<(), LabelError> {
    if existing.len() != sessions.len() {
        return Err(LabelError::Mismatch {
            what: "labelled sessions vs sessions given",
            expected: sessions.len(),
            got: existing.len(),
        });
    }
    for (e, s) in existing.iter().zip(sessions) {
        if e.len() != s.points.len() || e.argmax.len() != e.len() || e.n_sessions.len() != e.len() {
            return Err(LabelError::Mismatch {
                what: "labels vs points of a session",
                expected: s.points.len(),
                got: e.len(),
            });
        }
    }
    Ok(())
}

/// Labels every session against every other one.
pub fn label_all(
    sessions: &[SessionInput<'_>],
    p: &LabelParams,
) -> Result<Vec<SessionLabels>, LabelError> {
    p.validate()?;
    check_sessions(sessions.len())?;
    let prep: Vec<PreparedSession> = sessions
        .par_iter()
        .map(|s| PreparedSession::new(s, p))
        .collect();
    Ok(label_all_prepared(sessions, &prep))
}

/// [`label_all`] with the sessions' structures already built (`prep[i]` from `sessions[i]`).
pub fn label_all_prepared(
    sessions: &[SessionInput<'_>],
    prep: &[PreparedSession],
) -> Vec<SessionLabels> {
    let _span = tracing::debug_span!("label_all", sessions = sessions.len()).entered();
    sessions
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let mut state = SessionLabels::new(s.points.len());
            for (j, pj) in prep.iter().enumerate() {
                if j != k {
                    merge_pair(&mut state, pj, s.points, j as i32);
                }
            }
            state
        })
        .collect()
}

/// Adds a session: queries only the old points against `new` and `new`'s points against the
/// old sessions, then appends `new`'s labels to `existing` (its index is `sessions_before.len()`).
///
/// `existing[i]` must be the state of `sessions_before[i]`. The result equals
/// [`label_all`] over `sessions_before` followed by `new`, bit for bit.
pub fn add_session(
    existing: &mut Vec<SessionLabels>,
    sessions_before: &[SessionInput<'_>],
    new: &SessionInput<'_>,
    p: &LabelParams,
) -> Result<(), LabelError> {
    p.validate()?;
    check_sessions(sessions_before.len() + 1)?;
    check_state(existing, sessions_before)?;
    let _span = tracing::debug_span!("add_session", id = new.id).entered();
    // Every structure is built at once, across the sessions, as `label_all` builds them: one
    // index build alone does not keep all cores busy.
    let (new_prep, prep_before): (PreparedSession, Vec<PreparedSession>) = rayon::join(
        || PreparedSession::new(new, p),
        || {
            sessions_before
                .par_iter()
                .map(|s| PreparedSession::new(s, p))
                .collect()
        },
    );
    add_session_prepared(existing, sessions_before, &prep_before, new, &new_prep)
}

/// [`add_session`] with every structure already built (`prep_before[i]` from
/// `sessions_before[i]`, `new_prep` from `new`).
pub fn add_session_prepared(
    existing: &mut Vec<SessionLabels>,
    sessions_before: &[SessionInput<'_>],
    prep_before: &[PreparedSession],
    new: &SessionInput<'_>,
    new_prep: &PreparedSession,
) -> Result<(), LabelError> {
    check_sessions(sessions_before.len() + 1)?;
    check_state(existing, sessions_before)?;
    if prep_before.len() != sessions_before.len() {
        return Err(LabelError::Mismatch {
            what: "prepared sessions vs sessions",
            expected: sessions_before.len(),
            got: prep_before.len(),
        });
    }
    let j_new = sessions_before.len() as i32;
    for (state, s) in existing.iter_mut().zip(sessions_before) {
        merge_pair(state, new_prep, s.points, j_new);
    }
    let mut state = SessionLabels::new(new.points.len());
    for (j, pj) in prep_before.iter().enumerate() {
        merge_pair(&mut state, pj, new.points, j as i32);
    }
    existing.push(state);
    Ok(())
}

/// Lazily built structures of the sessions.
struct Lazy<'s, 'a> {
    sessions: &'s [SessionInput<'a>],
    p: LabelParams,
    prep: Vec<Option<PreparedSession>>,
}

impl<'s, 'a> Lazy<'s, 'a> {
    fn new(sessions: &'s [SessionInput<'a>], p: &LabelParams) -> Self {
        Self {
            sessions,
            p: *p,
            prep: (0..sessions.len()).map(|_| None).collect(),
        }
    }

    fn get(&mut self, j: usize) -> &PreparedSession {
        let (s, p) = (&self.sessions[j], &self.p);
        self.prep[j].get_or_insert_with(|| PreparedSession::new(s, p))
    }
}

/// For session `k`'s points whose maximum came from session `r`: forgets `r`'s covering, resets
/// them and recomputes their maximum over every session but `k` and `r`. Points whose maximum
/// came from elsewhere keep it (their maximum over the remaining sessions is unchanged).
fn drop_session_from(
    state: &mut SessionLabels,
    k: usize,
    r: usize,
    pts: &[[f32; 3]],
    cov_r: &Coverage,
    lazy: &mut Lazy<'_, '_>,
) {
    state
        .n_sessions
        .par_iter_mut()
        .zip(pts.par_iter())
        .for_each(|(n, q)| {
            if cov_r.covers(*q) {
                *n = n.saturating_sub(1);
            }
        });
    let affected: Vec<u32> = state
        .argmax
        .iter()
        .enumerate()
        .filter(|(_, a)| **a == r as i32)
        .map(|(i, _)| i as u32)
        .collect();
    if affected.is_empty() {
        return;
    }
    let sub: Vec<[f32; 3]> = affected.iter().map(|&i| pts[i as usize]).collect();
    let mut sub_state = SessionLabels::new(sub.len());
    for j in 0..lazy.sessions.len() {
        if j != k && j != r {
            merge_pair(&mut sub_state, lazy.get(j), &sub, j as i32);
        }
    }
    for (t, &i) in affected.iter().enumerate() {
        state.max_d[i as usize] = sub_state.max_d[t];
        state.argmax[i as usize] = sub_state.argmax[t];
    }
    tracing::debug!(
        session = k,
        recomputed = affected.len(),
        "points whose maximum came from the dropped session"
    );
}

/// Removes session `r`: `sessions` are the sessions as labelled (the removed one included) and
/// `existing[i]` their states. Recomputes only the points whose maximum came from `r` (against
/// the remaining sessions), decrements `n_sessions` where `r` covered, drops `r`'s state and
/// renumbers the later sessions. Equals [`label_all`] without `r`, bit for bit.
pub fn remove_session(
    existing: &mut Vec<SessionLabels>,
    sessions: &[SessionInput<'_>],
    r: usize,
    p: &LabelParams,
) -> Result<(), LabelError> {
    p.validate()?;
    check_state(existing, sessions)?;
    if r >= sessions.len() {
        return Err(LabelError::OutOfRange {
            index: r,
            len: sessions.len(),
        });
    }
    let _span = tracing::debug_span!("remove_session", id = sessions[r].id).entered();
    let cov_r = coverage_of(&sessions[r], p);
    let mut lazy = Lazy::new(sessions, p);
    for (k, state) in existing.iter_mut().enumerate() {
        if k != r {
            drop_session_from(state, k, r, sessions[k].points, &cov_r, &mut lazy);
        }
    }
    existing.remove(r);
    let r = r as i32;
    existing.par_iter_mut().for_each(|s| {
        for a in s.argmax.iter_mut() {
            if *a > r {
                *a -= 1;
            }
        }
    });
    Ok(())
}

/// Replaces session `r` by `new` (same index): `sessions` are the sessions as labelled (the old
/// `r` included). Recomputes the points whose maximum came from the old `r` against the others,
/// merges every point with the new session, and labels `new` against all others. Equals
/// [`label_all`] with `sessions[r]` replaced by `new`, bit for bit.
pub fn replace_session(
    existing: &mut [SessionLabels],
    sessions: &[SessionInput<'_>],
    r: usize,
    new: &SessionInput<'_>,
    p: &LabelParams,
) -> Result<(), LabelError> {
    p.validate()?;
    check_state(existing, sessions)?;
    if r >= sessions.len() {
        return Err(LabelError::OutOfRange {
            index: r,
            len: sessions.len(),
        });
    }
    let _span =
        tracing::debug_span!("replace_session", old = sessions[r].id, new = new.id).entered();
    let cov_old = coverage_of(&sessions[r], p);
    let new_prep = PreparedSession::new(new, p);
    let mut lazy = Lazy::new(sessions, p);
    for (k, state) in existing.iter_mut().enumerate() {
        if k != r {
            drop_session_from(state, k, r, sessions[k].points, &cov_old, &mut lazy);
            merge_pair(state, &new_prep, sessions[k].points, r as i32);
        }
    }
    let mut state = SessionLabels::new(new.points.len());
    for j in 0..sessions.len() {
        if j != r {
            merge_pair(&mut state, lazy.get(j), new.points, j as i32);
        }
    }
    existing[r] = state;
    Ok(())
}

/// The reference: labels by brute-force nearest neighbours (O(n^2); for tests on small clouds).
pub fn label_all_brute_force(
    sessions: &[SessionInput<'_>],
    p: &LabelParams,
) -> Result<Vec<SessionLabels>, LabelError> {
    p.validate()?;
    let covs: Vec<Coverage> = sessions.iter().map(|s| coverage_of(s, p)).collect();
    Ok(sessions
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let mut st = SessionLabels::new(s.points.len());
            for (i, q) in s.points.iter().enumerate() {
                for (j, sj) in sessions.iter().enumerate() {
                    if j != k && covs[j].covers(*q) {
                        let d = crate::nn::brute_force_nearest(
                            *q,
                            sj.coverage_points,
                            p.max_distance_m,
                        );
                        st.n_sessions[i] += 1;
                        merge(&mut st.max_d[i], &mut st.argmax[i], d, j as i32);
                    }
                }
            }
            st
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::surface_cloud;

    struct Owned {
        id: String,
        pts: Vec<[f32; 3]>,
        cov: Vec<[f32; 3]>,
    }

    fn sessions(n: usize, per: usize) -> Vec<Owned> {
        (0..n)
            .map(|k| {
                let mut cov = surface_cloud(per, 100 + k as u64, 0.01);
                // session-specific change: a box moved by k metres
                let mut r = crate::bench::Rng::new(7 + k as u64);
                for _ in 0..per / 20 {
                    let p = r.point(0.5);
                    cov.push([p[0] + 2.0 + k as f32 * 1.5, p[1] + 3.0, p[2] + 1.0]);
                }
                crate::bench::morton_sort(&mut cov);
                let pts: Vec<[f32; 3]> = cov.iter().step_by(2).copied().collect();
                Owned {
                    id: format!("s{k}"),
                    pts,
                    cov,
                }
            })
            .collect()
    }

    fn inputs(o: &[Owned]) -> Vec<SessionInput<'_>> {
        o.iter()
            .map(|s| SessionInput {
                id: &s.id,
                points: &s.pts,
                coverage_points: &s.cov,
                sensor_positions: &[],
            })
            .collect()
    }

    fn assert_bit_eq(a: &[SessionLabels], b: &[SessionLabels]) {
        assert_eq!(a.len(), b.len());
        for (k, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(x.bit_eq(y), "session {k} differs");
        }
    }

    #[test]
    fn label_all_matches_brute_force() {
        let o = sessions(3, 1500);
        let s = inputs(&o);
        let p = LabelParams::default();
        let got = label_all(&s, &p).unwrap();
        let want = label_all_brute_force(&s, &p).unwrap();
        assert_bit_eq(&got, &want);
        // the moved boxes are dynamic, the surfaces are not
        let l = got[0].label(p.lambda);
        let high = l.iter().filter(|v| **v > 0.9).count();
        assert!(high > 0 && high < l.len() / 5, "{high} of {}", l.len());
        assert!(got[0].n_sessions.iter().all(|n| *n == 2));
    }

    #[test]
    fn incremental_add_equals_full_recompute() {
        let o = sessions(4, 1200);
        let s = inputs(&o);
        let p = LabelParams::default();
        let mut state = label_all(&s[..1], &p).unwrap();
        for k in 1..s.len() {
            add_session(&mut state, &s[..k], &s[k], &p).unwrap();
            assert_bit_eq(&state, &label_all(&s[..=k], &p).unwrap());
        }
        // with prepared structures
        let prep: Vec<PreparedSession> = s.iter().map(|x| PreparedSession::new(x, &p)).collect();
        let mut st2 = label_all_prepared(&s[..2], &prep[..2]);
        add_session_prepared(&mut st2, &s[..2], &prep[..2], &s[2], &prep[2]).unwrap();
        assert_bit_eq(&st2, &label_all(&s[..3], &p).unwrap());
    }

    #[test]
    fn remove_and_replace_equal_recompute() {
        let o = sessions(4, 1000);
        let s = inputs(&o);
        let p = LabelParams::default();
        let full = label_all(&s, &p).unwrap();
        for r in 0..s.len() {
            let mut st = full.clone();
            remove_session(&mut st, &s, r, &p).unwrap();
            let mut rest = s.clone();
            rest.remove(r);
            assert_bit_eq(&st, &label_all(&rest, &p).unwrap());
        }
        let extra = sessions(5, 1000);
        let new = inputs(&extra)[4];
        for r in [0, 2, 3] {
            let mut st = full.clone();
            replace_session(&mut st, &s, r, &new, &p).unwrap();
            let mut with = s.clone();
            with[r] = new;
            assert_bit_eq(&st, &label_all(&with, &p).unwrap());
        }
    }

    #[test]
    fn ties_go_to_the_lowest_session() {
        let a = vec![[0.0f32, 0.0, 0.0]];
        let b = vec![[1.0f32, 0.0, 0.0]];
        let c = vec![[0.0f32, 1.0, 0.0]];
        let mk = |v: &'static [[f32; 3]]| SessionInput {
            id: "x",
            points: v,
            coverage_points: v,
            sensor_positions: &[],
        };
        let (a, b, c) = (a.leak(), b.leak(), c.leak());
        let p = LabelParams::default();
        let s = [mk(a), mk(b), mk(c)];
        let full = label_all(&s, &p).unwrap();
        assert_eq!(full[0].argmax, vec![1]);
        assert_eq!(full[0].max_d, vec![1.0]);
        let mut inc = label_all(&s[..1], &p).unwrap();
        add_session(&mut inc, &s[..1], &s[1], &p).unwrap();
        add_session(&mut inc, &s[..2], &s[2], &p).unwrap();
        assert_bit_eq(&inc, &full);
        let rev = [mk(a), mk(c), mk(b)];
        assert_eq!(label_all(&rev, &p).unwrap()[0].argmax, vec![1]);
    }

    #[test]
    fn partial_overlap_respects_coverage() {
        // Two sessions of a 40 m x 10 m wall: A sees x in [0, 20], B sees x in [10, 40].
        let wall = |x0: f32, x1: f32, seed: u64| {
            let mut r = crate::bench::Rng::new(seed);
            let mut v: Vec<[f32; 3]> = (0..6000)
                .map(|_| {
                    [
                        x0 + r.f32() * (x1 - x0),
                        5.0 + r.f32() * 0.02,
                        r.f32() * 10.0,
                    ]
                })
                .collect();
            crate::bench::morton_sort(&mut v);
            v
        };
        let a = wall(0.0, 20.0, 1);
        let b = wall(10.0, 40.0, 2);
        let s = [
            SessionInput {
                id: "a",
                points: &a,
                coverage_points: &a,
                sensor_positions: &[],
            },
            SessionInput {
                id: "b",
                points: &b,
                coverage_points: &b,
                sensor_positions: &[],
            },
        ];
        let p = LabelParams::default();
        let st = label_all(&s, &p).unwrap();
        assert_bit_eq(&st, &label_all_brute_force(&s, &p).unwrap());
        let la = st[0].label(p.lambda);
        for (i, q) in a.iter().enumerate() {
            if q[0] < 8.5 {
                // outside B's coverage (observed cells dilated by one 1 m cell)
                assert_eq!(st[0].n_sessions[i], 0);
                assert_eq!(st[0].argmax[i], -1);
                assert_eq!(la[i], 0.0);
            } else if q[0] > 10.5 {
                assert_eq!(st[0].n_sessions[i], 1);
            }
        }
        let overlap: Vec<f32> = (0..a.len())
            .filter(|&i| a[i][0] > 10.5)
            .map(|i| la[i])
            .collect();
        let mean = overlap.iter().sum::<f32>() / overlap.len() as f32;
        assert!(mean < 0.5, "mean label on the overlap {mean}");
        let high = overlap.iter().filter(|v| **v > 0.9).count();
        assert!(
            high * 50 < overlap.len(),
            "{high} of {} static points high",
            overlap.len()
        );
        // Without the coverage rule the uncovered half would look dynamic.
        let far = a.iter().filter(|q| q[0] < 5.0).count();
        assert!(far > 1000);
        let lb = st[1].label(p.lambda);
        for (i, q) in b.iter().enumerate() {
            if q[0] > 21.5 {
                assert_eq!(st[1].n_sessions[i], 0);
                assert_eq!(lb[i], 0.0);
            }
        }
        // A sensor range limit removes coverage beyond it.
        let traj = [[15.0f32, 0.0, 1.5]];
        let s2 = [
            s[0],
            SessionInput {
                sensor_positions: &traj,
                ..s[1]
            },
        ];
        let p2 = LabelParams {
            sensor_range_m: 6.0,
            ..p
        };
        let st2 = label_all(&s2, &p2).unwrap();
        assert_bit_eq(&st2, &label_all_brute_force(&s2, &p2).unwrap());
        for (i, q) in a.iter().enumerate() {
            if q[0] > 19.0 {
                assert_eq!(st2[0].n_sessions[i], 0, "{q:?}");
            }
        }
    }

    #[test]
    fn deterministic_across_thread_counts() {
        let o = sessions(3, 3000);
        let s = inputs(&o);
        let p = LabelParams::default();
        let run = |t: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
                .install(|| label_all(&s, &p).unwrap())
        };
        let one = run(1);
        assert_bit_eq(&one, &run(2));
        assert_bit_eq(&one, &run(5));
    }

    #[test]
    fn rejects_bad_input() {
        let p = LabelParams {
            lambda: -1.0,
            ..LabelParams::default()
        };
        assert!(matches!(label_all(&[], &p), Err(LabelError::BadParams(_))));
        let mut st = vec![SessionLabels::new(3)];
        let pts = [[0.0f32; 3]; 2];
        let s = SessionInput {
            id: "a",
            points: &pts,
            coverage_points: &pts,
            sensor_positions: &[],
        };
        let e = add_session(&mut st, &[s], &s, &LabelParams::default()).unwrap_err();
        assert!(matches!(e, LabelError::Mismatch { .. }));
        let mut st = vec![SessionLabels::new(2)];
        let e = remove_session(&mut st, &[s], 1, &LabelParams::default()).unwrap_err();
        assert_eq!(e, LabelError::OutOfRange { index: 1, len: 1 });
        assert!((LabelParams::cap_for(5.0, 1e-4) - 1.842).abs() < 1e-3);
    }
}
