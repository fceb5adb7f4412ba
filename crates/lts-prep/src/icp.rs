//! Registration of a session to the site's reference session.
//!
//! [`register`]: coarse-to-fine (voxel pyramid) point-to-plane ICP or GICP, Gauss-Newton on SE(3)
//! with a robust kernel, correspondences by nearest neighbour in parallel. [`global_align`]: a
//! yaw + translation search over 2-D occupancy images, for sessions that start far apart.
//! [`register_with_fallback`]: ICP from the recording's own guess, or from the global search's
//! when the recording's frame lays little of the session on the reference ([`overlay`]), the
//! other start when the first result is poor. [`register_levelled`]: the same for clouds whose
//! frames' z is not up, turned level first ([`crate::level`]).

use nalgebra::{Matrix3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use lts_core::Pose;
use lts_core::pose::{levelling, transform_points};
use lts_core::voxel::KeyHasher;

use crate::knn::Tree;
use crate::normals::{covariance, pca_normal};
use crate::voxel::downsample;
use crate::{PrepError, Result, check_finite};

/// A robust kernel on the residuals; its scale is in multiples of the level's voxel size.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum RobustKernel {
    /// Plain least squares.
    None,
    /// Huber: weight 1 below the scale, scale / |r| above.
    Huber {
        /// Scale, in voxels of the current level.
        scale_voxels: f64,
    },
    /// Geman-McClure: weight (c^2 / (c^2 + r^2))^2.
    GemanMcClure {
        /// Scale, in voxels of the current level.
        scale_voxels: f64,
    },
}

impl RobustKernel {
    fn weight(self, r: f64, voxel: f64) -> f64 {
        match self {
            RobustKernel::None => 1.0,
            RobustKernel::Huber { scale_voxels } => {
                let c = scale_voxels * voxel;
                if r.abs() <= c { 1.0 } else { c / r.abs() }
            }
            RobustKernel::GemanMcClure { scale_voxels } => {
                let c2 = (scale_voxels * voxel).powi(2);
                (c2 / (c2 + r * r)).powi(2)
            }
        }
    }
}

/// The error that ICP minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum IcpMethod {
    /// Point-to-plane, reference normals by PCA.
    PointToPlane,
    /// Generalized ICP (plane-to-plane, both clouds' covariances).
    Gicp,
}

/// Parameters of [`register`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct IcpParams {
    /// Voxel size of every level, coarse to fine, metres.
    pub voxel_pyramid_m: Vec<f64>,
    /// Correspondences farther than this many voxels of the level are dropped.
    pub max_correspondence_voxels: f64,
    /// Most Gauss-Newton iterations per level.
    pub max_iterations: usize,
    /// Robust kernel.
    pub kernel: RobustKernel,
    /// Point-to-plane or GICP.
    pub method: IcpMethod,
    /// Neighbours for normals / covariances on each level.
    pub normal_k: usize,
    /// A level has converged when an update translates less than this, metres...
    pub translation_eps_m: f64,
    /// ...and rotates less than this, radians.
    pub rotation_eps_rad: f64,
    /// Finest-level session points within this distance of the reference are inliers, metres.
    pub inlier_distance_m: f64,
    /// The registration succeeds only with at least this inlier ratio.
    pub min_inlier_ratio: f64,
    /// Levels of twice the coarsest voxel are put in front of the pyramid while the coarsest
    /// level's reach (`max_correspondence_voxels` voxels) is shorter than the distance a turn
    /// of this many degrees moves the reference's farthest points (half its plan diagonal): on
    /// a large site a few degrees between two sessions move its edges beyond a 1 m level's
    /// reach, and ICP creeps (0 keeps the pyramid as given).
    pub coarse_reach_deg: f64,
    /// Session points used on a level at most: an even sample of the level's voxels when it
    /// has more (a pose has six numbers, and a large site's millions of points would make
    /// every iteration and the reference's normals cost as many searches; 0 uses them all).
    /// The inlier ratio and RMSE are taken on the finest level's sample too.
    pub max_level_points: usize,
}

impl Default for IcpParams {
    fn default() -> Self {
        Self {
            voxel_pyramid_m: vec![1.0, 0.5, 0.25, 0.1],
            max_correspondence_voxels: 3.0,
            max_iterations: 50,
            kernel: RobustKernel::GemanMcClure { scale_voxels: 1.0 },
            method: IcpMethod::PointToPlane,
            normal_k: 10,
            translation_eps_m: 1e-4,
            rotation_eps_rad: 1e-5,
            inlier_distance_m: 0.3,
            min_inlier_ratio: 0.3,
            coarse_reach_deg: 2.5,
            max_level_points: 500_000,
        }
    }
}

/// The result of a registration.
#[derive(Debug, Clone, PartialEq)]
pub struct Registration {
    /// The session's points in the reference frame: `reference_from_session * p`.
    pub reference_from_session: Pose,
    /// Fraction of the (finest-level) session points within `inlier_distance_m` of the reference.
    pub inlier_ratio: f64,
    /// Root mean square point-to-plane residual of the inliers, metres.
    pub rmse_m: f64,
    /// Gauss-Newton iterations over all levels.
    pub iterations: usize,
    /// The last level converged and the inlier ratio reached `min_inlier_ratio`.
    pub converged: bool,
    /// Where the ICP that gave this result started.
    pub start: Start,
    /// The voxel sizes of the levels it ran, coarse to fine, metres (the parameters' pyramid
    /// with any coarser levels [`IcpParams::coarse_reach_deg`] put in front).
    pub pyramid_m: Vec<f64>,
}

/// Where a registration's ICP started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Start {
    /// The guess it was given: the session's own frame, for `lts register`.
    Initial,
    /// The guess of the global search ([`global_align`]).
    GlobalSearch,
}

impl Start {
    /// How the catalog writes it.
    pub fn as_str(self) -> &'static str {
        match self {
            Start::Initial => "initial",
            Start::GlobalSearch => "global-search",
        }
    }
}

fn validate(p: &IcpParams) -> Result<()> {
    let bad = |m: String| Err(PrepError::InvalidParam(m));
    if p.voxel_pyramid_m.is_empty() {
        return bad("empty voxel pyramid".into());
    }
    if let Some(v) = p
        .voxel_pyramid_m
        .iter()
        .find(|v| !(**v > 0.0 && v.is_finite()))
    {
        return bad(format!("voxel size {v}"));
    }
    if !(p.max_correspondence_voxels > 0.0 && p.inlier_distance_m > 0.0) {
        return bad("correspondence and inlier distances must be positive".into());
    }
    if p.normal_k < 3 {
        return bad("normal_k must be at least 3".into());
    }
    if !(0.0..45.0).contains(&p.coarse_reach_deg) {
        return bad(format!(
            "coarse_reach_deg {}: want 0 to 45 degrees",
            p.coarse_reach_deg
        ));
    }
    if p.max_level_points != 0 && p.max_level_points < MIN_LEVEL_POINTS {
        return bad(format!(
            "max_level_points {}: want 0 (every point) or at least {MIN_LEVEL_POINTS}",
            p.max_level_points
        ));
    }
    Ok(())
}

/// The smallest [`IcpParams::max_level_points`] other than 0.
const MIN_LEVEL_POINTS: usize = 100;

/// Most levels [`pyramid_for`] puts in front.
const MAX_ADDED_LEVELS: usize = 6;

/// The pyramid of `p` for `reference`: with levels of twice the coarsest voxel in front while
/// the coarsest level's reach is shorter than a turn of `p.coarse_reach_deg` moves the
/// reference's farthest points (half its plan diagonal).
fn pyramid_for(reference: &[[f32; 3]], p: &IcpParams) -> Vec<f64> {
    pyramid_levels(reference, p, true)
}

/// [`pyramid_for`]; says what it added when `say`.
fn pyramid_levels(reference: &[[f32; 3]], p: &IcpParams, say: bool) -> Vec<f64> {
    let mut levels = p.voxel_pyramid_m.clone();
    if p.coarse_reach_deg <= 0.0 || reference.is_empty() {
        return levels;
    }
    let b = reference
        .par_iter()
        .fold(lts_core::Aabb32::empty, |mut b, q| {
            b.grow(*q);
            b
        })
        .reduce(lts_core::Aabb32::empty, lts_core::Aabb32::union);
    let half_diagonal = 0.5 * f64::from(b.max[0] - b.min[0]).hypot(f64::from(b.max[1] - b.min[1]));
    let needed = half_diagonal * p.coarse_reach_deg.to_radians().tan();
    let mut added = 0;
    while levels[0] * p.max_correspondence_voxels < needed && added < MAX_ADDED_LEVELS {
        levels.insert(0, 2.0 * levels[0]);
        added += 1;
    }
    if added > 0 && say {
        tracing::info!(
            "a {:.0} m wide reference: ICP starts at {} m voxels (pyramid {:?})",
            2.0 * half_diagonal,
            levels[0],
            levels
        );
    }
    levels
}

/// One level's reference: points, tree, normals (point-to-plane, computed as session points
/// are matched to them) or covariances (GICP), and the cells its points occupy.
struct RefLevel {
    points: Vec<[f32; 3]>,
    tree: Tree,
    normals: LazyNormals,
    covs: Vec<Matrix3<f64>>,
    cells: Cells,
}

/// No reference point within reach (a session point without a correspondence).
const UNMATCHED: u32 = u32::MAX;

/// The PCA normals of a level's reference points, each computed the first time a session point
/// is matched to it: on a large site the session's sample meets a small part of a fine level's
/// reference, whose normals would otherwise cost one k-nearest search each. A normal that PCA
/// cannot give is zero (its point is not used), as when every normal was computed up front.
struct LazyNormals {
    k: usize,
    value: Vec<[f64; 3]>,
    known: Vec<bool>,
}

impl LazyNormals {
    fn new(len: usize, k: usize) -> Self {
        Self {
            k,
            value: vec![[0.0; 3]; len],
            known: vec![false; len],
        }
    }

    /// Computes the normals of the matched points that have none yet.
    fn cover(&mut self, points: &[[f32; 3]], tree: &Tree, matches: &[u32]) {
        let mut missing: Vec<u32> = matches
            .par_iter()
            .copied()
            .filter(|&j| j != UNMATCHED && !self.known[j as usize])
            .collect();
        missing.par_sort_unstable();
        missing.dedup();
        let k = self.k;
        let found: Vec<[f64; 3]> = missing
            .par_iter()
            .map(|&j| {
                let nn = tree.knn(&points[j as usize], k);
                pca_normal(points, nn.iter().map(|&(i, _)| i))
                    .map_or([0.0; 3], |(n, _)| [n.x, n.y, n.z])
            })
            .collect();
        for (&j, n) in missing.iter().zip(found) {
            self.value[j as usize] = n;
            self.known[j as usize] = true;
        }
    }

    /// The normal of reference point `j` (zero when PCA gave none); [`LazyNormals::cover`]
    /// must have seen `j`.
    fn get(&self, j: usize) -> Vector3<f64> {
        debug_assert!(self.known[j]);
        Vector3::from(self.value[j])
    }
}

/// The cubic cells of side `size` that a cloud's points occupy. A query whose own cell and 26
/// neighbours are empty has no point within `size`: its nearest-neighbour search, which is
/// slowest exactly there (a session far from the reference, before the global search), can be
/// skipped, with the same result as a search whose answer is rejected for its distance.
struct Cells {
    size: f64,
    set: std::collections::HashSet<u64, std::hash::BuildHasherDefault<KeyHasher>>,
}

impl Cells {
    fn new(points: &[[f32; 3]], size: f64) -> Self {
        let mut c = Cells {
            size,
            set: Default::default(),
        };
        c.set.reserve(points.len() / 4);
        for q in points {
            c.set.insert(pack(c.key(q)));
        }
        c
    }

    fn key(&self, q: &[f32; 3]) -> [i64; 3] {
        q.map(|v| (f64::from(v) / self.size).floor() as i64)
    }

    /// Whether a point of the cloud may lie within `size` of `q`.
    fn may_have_near(&self, q: &[f32; 3]) -> bool {
        let k = self.key(q);
        if self.set.contains(&pack(k)) {
            return true;
        }
        (-1..=1).any(|dx| {
            (-1..=1).any(|dy| {
                (-1..=1).any(|dz| self.set.contains(&pack([k[0] + dx, k[1] + dy, k[2] + dz])))
            })
        })
    }
}

/// A cell index as one number (21 bits an axis; indices that wrap can only collide, which
/// makes [`Cells::may_have_near`] say "maybe", never a wrong "no").
fn pack(k: [i64; 3]) -> u64 {
    let b = |v: i64| (v as u64) & 0x1f_ffff;
    (b(k[0]) << 42) | (b(k[1]) << 21) | b(k[2])
}

fn v3(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
}

/// Plane-regularised covariance (GICP): eigenvalues replaced by (1, 1, 1e-3), scaled by `s2`.
fn regularised_cov(points: &[[f32; 3]], idx: &[(usize, f32)]) -> Matrix3<f64> {
    match covariance(points, idx.iter().map(|&(j, _)| j)) {
        Some(c) => {
            let e = c.symmetric_eigen();
            let mut order = [0usize, 1, 2];
            order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
            let mut d = Vector3::zeros();
            d[order[0]] = 1e-3;
            d[order[1]] = 1.0;
            d[order[2]] = 1.0;
            e.eigenvectors * Matrix3::from_diagonal(&d) * e.eigenvectors.transpose()
        }
        None => Matrix3::identity(),
    }
}

/// The reference of one level whose correspondences reach `reach` metres at most.
fn build_ref(points: Vec<[f32; 3]>, p: &IcpParams, reach: f64) -> Result<RefLevel> {
    // A little wider than the reach, so that a point exactly at it is still searched.
    let cells = Cells::new(&points, reach.max(p.inlier_distance_m) * 1.001);
    let tree = Tree::new(&points)?;
    let k = p.normal_k;
    let covs = match p.method {
        IcpMethod::PointToPlane => Vec::new(),
        IcpMethod::Gicp => points
            .par_iter()
            .map(|q| regularised_cov(&points, &tree.knn(q, k)))
            .collect(),
    };
    let normals = match p.method {
        IcpMethod::PointToPlane => LazyNormals::new(points.len(), k),
        IcpMethod::Gicp => LazyNormals::new(0, k),
    };
    Ok(RefLevel {
        points,
        tree,
        normals,
        covs,
        cells,
    })
}

/// The reference point nearest to each session point moved by `t`, when within `reach`
/// metres ([`UNMATCHED`] otherwise); normals of the matched points are computed if needed.
fn correspond(
    rf: &mut RefLevel,
    src: &[[f32; 3]],
    t: &Pose,
    reach: f64,
    method: IcpMethod,
) -> Vec<u32> {
    let max_d2 = reach * reach;
    let matches: Vec<u32> = src
        .par_iter()
        .map(|s| {
            let x = t * Point3::from(v3(s));
            let q32 = [x.x as f32, x.y as f32, x.z as f32];
            if reach <= rf.cells.size && !rf.cells.may_have_near(&q32) {
                return UNMATCHED;
            }
            let (j, d2) = rf.tree.nearest(&q32);
            if f64::from(d2) > max_d2 {
                UNMATCHED
            } else {
                j as u32
            }
        })
        .collect();
    if method == IcpMethod::PointToPlane {
        rf.normals.cover(&rf.points, &rf.tree, &matches);
    }
    matches
}

fn session_covs(points: &[[f32; 3]], k: usize) -> Result<Vec<Matrix3<f64>>> {
    let tree = Tree::new(points)?;
    Ok(points
        .par_iter()
        .map(|q| regularised_cov(points, &tree.knn(q, k)))
        .collect())
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Normal equations of one iteration: H, g, count, sum of squared residuals.
type Normal = (Matrix6<f64>, Vector6<f64>, usize, f64);

fn zero() -> Normal {
    (Matrix6::zeros(), Vector6::zeros(), 0, 0.0)
}

fn add(a: Normal, b: Normal) -> Normal {
    (a.0 + b.0, a.1 + b.1, a.2 + b.2, a.3 + b.3)
}

fn linearise(
    rf: &RefLevel,
    src: &[[f32; 3]],
    matches: &[u32],
    src_covs: &[Matrix3<f64>],
    t: &Pose,
    voxel: f64,
    p: &IcpParams,
) -> Normal {
    let rot = t.rotation.to_rotation_matrix().into_inner();
    src.par_iter()
        .zip(matches.par_iter())
        .enumerate()
        .fold(zero, |mut acc, (i, (s, &j))| {
            if j == UNMATCHED {
                return acc;
            }
            let j = j as usize;
            let x = (t * Point3::from(v3(s))).coords;
            let q = v3(&rf.points[j]);
            match p.method {
                IcpMethod::PointToPlane => {
                    let n = rf.normals.get(j);
                    if n == Vector3::zeros() {
                        return acc;
                    }
                    let r = n.dot(&(x - q));
                    let w = p.kernel.weight(r, voxel);
                    let mut jac = Vector6::zeros();
                    jac.fixed_rows_mut::<3>(0).copy_from(&x.cross(&n));
                    jac.fixed_rows_mut::<3>(3).copy_from(&n);
                    acc.0 += w * jac * jac.transpose();
                    acc.1 += w * r * jac;
                    acc.2 += 1;
                    acc.3 += r * r;
                }
                IcpMethod::Gicp => {
                    let c = rf.covs[j] + rot * src_covs[i] * rot.transpose();
                    let Some(m) = c.try_inverse() else {
                        return acc;
                    };
                    let e = x - q;
                    let w = p.kernel.weight(e.norm(), voxel);
                    // d(x)/d(xi) = [-[x]x | I]
                    let mut jac = nalgebra::Matrix3x6::zeros();
                    jac.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&x)));
                    jac.fixed_view_mut::<3, 3>(0, 3)
                        .copy_from(&Matrix3::identity());
                    acc.0 += w * jac.transpose() * m * jac;
                    acc.1 += w * jac.transpose() * m * e;
                    acc.2 += 1;
                    acc.3 += e.norm_squared();
                }
            }
            acc
        })
        .reduce(zero, add)
}

fn exp_update(delta: &Vector6<f64>) -> Pose {
    let w = Vector3::new(delta[0], delta[1], delta[2]);
    let v = Vector3::new(delta[3], delta[4], delta[5]);
    Pose::from_parts(Translation3::from(v), UnitQuaternion::from_scaled_axis(w))
}

/// Registers `session` to `reference` starting from `initial` (a guess of
/// `reference_from_session`). A registration that does not converge comes back with
/// `converged: false`; errors are for inputs that cannot be registered at all.
pub fn register(
    reference: &[[f32; 3]],
    session: &[[f32; 3]],
    initial: Pose,
    p: &IcpParams,
) -> Result<Registration> {
    validate(p)?;
    // Far from their frame's origin (a world-frame map), a small rotation about the origin is
    // a large translation at the points, the two barely separate and the iterations creep
    // without converging: register in a frame at the reference's centroid instead.
    if let Some(c) = far_centroid(reference) {
        let shift = |cloud: &[[f32; 3]]| -> Vec<[f32; 3]> {
            cloud
                .par_iter()
                .map(|q| {
                    [
                        (f64::from(q[0]) - c[0]) as f32,
                        (f64::from(q[1]) - c[1]) as f32,
                        (f64::from(q[2]) - c[2]) as f32,
                    ]
                })
                .collect()
        };
        let to_c = Pose::from_parts(
            Translation3::new(-c[0], -c[1], -c[2]),
            UnitQuaternion::identity(),
        );
        let r = register_near_origin(
            &shift(reference),
            &shift(session),
            to_c * initial * to_c.inverse(),
            p,
        )?;
        return Ok(Registration {
            reference_from_session: to_c.inverse() * r.reference_from_session * to_c,
            ..r
        });
    }
    register_near_origin(reference, session, initial, p)
}

/// Clouds farther than this from their frame's origin are registered about their centroid.
const FAR_FROM_ORIGIN_M: f64 = 250.0;

/// The centroid of `cloud` when it lies farther than [`FAR_FROM_ORIGIN_M`] from the origin.
fn far_centroid(cloud: &[[f32; 3]]) -> Option<[f64; 3]> {
    if cloud.is_empty() {
        return None;
    }
    let sum = cloud
        .par_iter()
        .map(|q| [f64::from(q[0]), f64::from(q[1]), f64::from(q[2])])
        .reduce(|| [0.0; 3], |a, b| [a[0] + b[0], a[1] + b[1], a[2] + b[2]]);
    let n = cloud.len() as f64;
    let c = [sum[0] / n, sum[1] / n, sum[2] / n];
    let far = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt() > FAR_FROM_ORIGIN_M;
    (far && c.iter().all(|v| v.is_finite())).then_some(c)
}

/// [`register`] in the clouds' own frame.
fn register_near_origin(
    reference: &[[f32; 3]],
    session: &[[f32; 3]],
    initial: Pose,
    p: &IcpParams,
) -> Result<Registration> {
    for (what, c) in [("reference", reference), ("session", session)] {
        if c.len() < 6 {
            return Err(PrepError::TooFewPoints {
                got: c.len(),
                need: 6,
                what,
            });
        }
        check_finite(c)?;
    }
    let mut t = initial;
    let mut iterations = 0usize;
    let mut last_converged = false;
    let mut finest: Option<(RefLevel, Vec<[f32; 3]>, f64)> = None;
    let pyramid = pyramid_for(reference, p);
    let levels = pyramid.len();
    for (li, &voxel) in pyramid.iter().enumerate() {
        let started = std::time::Instant::now();
        let src = capped(downsample(session, voxel), p.max_level_points);
        let rpts = downsample(reference, voxel);
        if (src.len() < 6 || rpts.len() < p.normal_k) && li + 1 < levels {
            continue;
        }
        if src.len() < 6 || rpts.len() < 3 {
            return Err(PrepError::TooFewPoints {
                got: src.len().min(rpts.len()),
                need: 6,
                what: "ICP finest level",
            });
        }
        let reach = p.max_correspondence_voxels * voxel;
        drop(finest.take());
        let mut rf = build_ref(rpts, p, reach)?;
        let src_covs = match p.method {
            IcpMethod::Gicp => session_covs(&src, p.normal_k)?,
            IcpMethod::PointToPlane => Vec::new(),
        };
        let built_s = started.elapsed().as_secs_f64();
        last_converged = false;
        for _ in 0..p.max_iterations {
            iterations += 1;
            let it = std::time::Instant::now();
            let matches = correspond(&mut rf, &src, &t, reach, p.method);
            let matched_s = it.elapsed().as_secs_f64();
            let (h, g, n, _) = linearise(&rf, &src, &matches, &src_covs, &t, voxel, p);
            tracing::trace!(
                matched_s,
                linearised_s = it.elapsed().as_secs_f64() - matched_s,
                "ICP iteration's cost"
            );
            if n < 6 {
                break;
            }
            let hd = h + Matrix6::identity() * 1e-9 * h.trace().max(1e-12);
            let Some(delta) = hd.cholesky().map(|c| c.solve(&(-g))) else {
                break;
            };
            if !delta.iter().all(|v| v.is_finite()) {
                break;
            }
            t = exp_update(&delta) * t;
            let dr = Vector3::new(delta[0], delta[1], delta[2]).norm();
            let dt = Vector3::new(delta[3], delta[4], delta[5]).norm();
            tracing::trace!(voxel, dr, dt, n, "ICP iteration");
            if dr < p.rotation_eps_rad && dt < p.translation_eps_m {
                last_converged = true;
                break;
            }
        }
        tracing::debug!(
            voxel,
            iterations,
            points = src.len(),
            reference = rf.points.len(),
            seconds = started.elapsed().as_secs_f64(),
            built_s,
            "ICP level done"
        );
        finest = Some((rf, src, voxel));
    }
    let Some((mut rf, src, _)) = finest else {
        return Err(PrepError::TooFewPoints {
            got: session.len(),
            need: 6,
            what: "ICP: no usable level",
        });
    };
    let (inlier_ratio, rmse_m) = fitness(&mut rf, &src, &t, p.inlier_distance_m, p.method);
    let converged = last_converged && inlier_ratio >= p.min_inlier_ratio && rmse_m.is_finite();
    Ok(Registration {
        reference_from_session: t,
        inlier_ratio,
        rmse_m,
        iterations,
        converged,
        start: Start::Initial,
        pyramid_m: pyramid,
    })
}

fn fitness(
    rf: &mut RefLevel,
    src: &[[f32; 3]],
    t: &Pose,
    dist: f64,
    method: IcpMethod,
) -> (f64, f64) {
    let matches = correspond(rf, src, t, dist, method);
    let rf = &*rf;
    let (inl, sq) = src
        .par_iter()
        .zip(matches.par_iter())
        .map(|(s, &j)| {
            if j == UNMATCHED {
                return (0usize, 0.0);
            }
            let j = j as usize;
            let x = t * Point3::from(v3(s));
            let e = x.coords - v3(&rf.points[j]);
            let r2 = match method {
                IcpMethod::PointToPlane if rf.normals.get(j) != Vector3::zeros() => {
                    rf.normals.get(j).dot(&e).powi(2)
                }
                _ => e.norm_squared(),
            };
            (1usize, r2)
        })
        .reduce(|| (0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    let ratio = inl as f64 / src.len().max(1) as f64;
    let rmse = if inl > 0 {
        (sq / inl as f64).sqrt()
    } else {
        f64::INFINITY
    };
    (ratio, rmse)
}

/// Parameters of [`global_align`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct GlobalParams {
    /// Cell of the coarse occupancy images (the exhaustive yaw x translation vote), metres.
    pub coarse_cell_m: f64,
    /// Cell of the refinement images, metres.
    pub fine_cell_m: f64,
    /// Yaw step of the coarse search, degrees.
    pub yaw_step_deg: f64,
    /// Best coarse hypotheses refined.
    pub candidates: usize,
    /// Session cells that vote in the coarse search (an even subsample when there are more).
    pub max_voting_cells: usize,
    /// Session points scored in the refinement (an even subsample when there are more).
    pub max_refine_points: usize,
    /// [`register_with_fallback`] starts ICP from its initial guess as given when that guess
    /// lays at least this share of the session's structure on the reference's ([`overlay`]);
    /// below it, the global search runs first.
    pub overlay_enough: f64,
    /// ...and the global search's guess becomes ICP's start when it lays at least this many
    /// times the initial guess's share on the reference (and at least `overlay_enough`).
    pub overlay_gain: f64,
}

impl Default for GlobalParams {
    fn default() -> Self {
        Self {
            coarse_cell_m: 2.0,
            fine_cell_m: 0.5,
            yaw_step_deg: 2.0,
            candidates: 6,
            max_voting_cells: 600,
            max_refine_points: 3000,
            overlay_enough: 0.5,
            overlay_gain: 1.5,
        }
    }
}

/// A dense occupancy image of points in plan.
struct Occupancy {
    min: [i64; 2],
    w: i64,
    h: i64,
    occ: Vec<bool>,
}

fn cell_of(x: f64, cell: f64) -> i64 {
    (x / cell).floor() as i64
}

impl Occupancy {
    fn new(points: &[[f32; 3]], cell: f64, dilate: i64) -> Self {
        let cells: Vec<[i64; 2]> = points
            .iter()
            .map(|q| {
                [
                    cell_of(f64::from(q[0]), cell),
                    cell_of(f64::from(q[1]), cell),
                ]
            })
            .collect();
        let mut min = [i64::MAX; 2];
        let mut max = [i64::MIN; 2];
        for c in &cells {
            for k in 0..2 {
                min[k] = min[k].min(c[k]);
                max[k] = max[k].max(c[k]);
            }
        }
        min = [min[0] - dilate, min[1] - dilate];
        let w = max[0] + dilate - min[0] + 1;
        let h = max[1] + dilate - min[1] + 1;
        let mut occ = vec![false; (w * h) as usize];
        for c in &cells {
            for dy in -dilate..=dilate {
                for dx in -dilate..=dilate {
                    let (x, y) = (c[0] + dx - min[0], c[1] + dy - min[1]);
                    occ[(y * w + x) as usize] = true;
                }
            }
        }
        Self { min, w, h, occ }
    }

    fn get(&self, c: [i64; 2]) -> bool {
        let (x, y) = (c[0] - self.min[0], c[1] - self.min[1]);
        x >= 0 && y >= 0 && x < self.w && y < self.h && self.occ[(y * self.w + x) as usize]
    }

    fn cells(&self) -> Vec<[i64; 2]> {
        let mut v = Vec::new();
        for y in 0..self.h {
            for x in 0..self.w {
                if self.occ[(y * self.w + x) as usize] {
                    v.push([x + self.min[0], y + self.min[1]]);
                }
            }
        }
        v
    }
}

fn even_subsample<T: Copy>(v: &[T], n: usize) -> Vec<T> {
    if v.len() <= n || n == 0 {
        return v.to_vec();
    }
    (0..n).map(|i| v[i * v.len() / n]).collect()
}

/// `v` as it is when it holds at most `n` items (or `n` is 0), else [`even_subsample`]'s `n`.
fn capped<T: Copy>(v: Vec<T>, n: usize) -> Vec<T> {
    if n == 0 || v.len() <= n {
        v
    } else {
        even_subsample(&v, n)
    }
}

fn median_z(points: &[[f32; 3]]) -> f64 {
    let mut z: Vec<f32> = points.iter().map(|p| p[2]).collect();
    let mid = z.len() / 2;
    z.select_nth_unstable_by(mid, f32::total_cmp);
    f64::from(z[mid])
}

/// A coarse `reference_from_session` with no prior: the yaw and plan translation that best
/// overlay the session's occupancy image on the reference's (an exhaustive yaw x translation vote
/// on coarse cells, then a local refinement of the best hypotheses on fine cells); z from the
/// medians. Give it off-ground points (the ground's occupancy carries no shape). Refine with
/// [`register`].
pub fn global_align(
    reference: &[[f32; 3]],
    session: &[[f32; 3]],
    p: &GlobalParams,
) -> Result<Pose> {
    if !(p.coarse_cell_m > 0.0 && p.fine_cell_m > 0.0 && p.yaw_step_deg > 0.0) {
        return Err(PrepError::InvalidParam(
            "global search cells and yaw step must be positive".into(),
        ));
    }
    for (what, c) in [("reference", reference), ("session", session)] {
        if c.is_empty() {
            return Err(PrepError::Empty { what });
        }
        check_finite(c)?;
    }
    let cc = p.coarse_cell_m;
    let rcoarse = Occupancy::new(reference, cc, 0);
    let rcells = rcoarse.cells();
    let sess_pts = downsample(session, cc / 2.0);
    let n_yaw = (360.0 / p.yaw_step_deg).round().max(1.0) as usize;
    // coarse: per yaw, vote over translations (cell units) of session cells onto reference cells
    let mut hyps: Vec<(f64, f64, [i64; 2])> = (0..n_yaw)
        .into_par_iter()
        .map(|k| {
            let yaw = (k as f64 * 360.0 / n_yaw as f64).to_radians();
            let (s, c) = yaw.sin_cos();
            let rotated: Vec<[f32; 3]> = sess_pts
                .iter()
                .map(|q| {
                    let (x, y) = (f64::from(q[0]), f64::from(q[1]));
                    [(c * x - s * y) as f32, (s * x + c * y) as f32, q[2]]
                })
                .collect();
            let socc = Occupancy::new(&rotated, cc, 0);
            let scells = even_subsample(&socc.cells(), p.max_voting_cells);
            // shift t = r - s lies in [rmin - smax, rmax - smin]
            let tmin = [
                rcoarse.min[0] - (socc.min[0] + socc.w - 1),
                rcoarse.min[1] - (socc.min[1] + socc.h - 1),
            ];
            let tw = rcoarse.w + socc.w - 1;
            let th = rcoarse.h + socc.h - 1;
            let mut votes = vec![0u32; (tw * th) as usize];
            for sc in &scells {
                for rc in &rcells {
                    let x = rc[0] - sc[0] - tmin[0];
                    let y = rc[1] - sc[1] - tmin[1];
                    votes[(y * tw + x) as usize] += 1;
                }
            }
            // 3x3 box smoothing tolerates the yaw quantisation; take the peak
            let mut best = (0u32, [0i64; 2]);
            for y in 1..th - 1 {
                for x in 1..tw - 1 {
                    let mut sum = 0;
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            sum += votes[((y + dy) * tw + x + dx) as usize];
                        }
                    }
                    if sum > best.0 {
                        best = (sum, [x + tmin[0], y + tmin[1]]);
                    }
                }
            }
            (f64::from(best.0), yaw, best.1)
        })
        .collect();
    hyps.sort_by(|a, b| b.0.total_cmp(&a.0));
    hyps.truncate(p.candidates.max(1));

    // fine: local yaw x translation search scoring hits in a dilated fine image
    let fc = p.fine_cell_m;
    let rfine = Occupancy::new(reference, fc, 1);
    let sample = even_subsample(&downsample(session, fc), p.max_refine_points);
    let step = p.yaw_step_deg.to_radians();
    let reach = (1.5 * cc / fc).ceil() as i64;
    let best = hyps
        .par_iter()
        .map(|&(_, yaw0, shift)| {
            let t0 = [shift[0] as f64 * cc, shift[1] as f64 * cc];
            let mut best = (0usize, yaw0, t0);
            for ky in -4i32..=4 {
                let yaw = yaw0 + f64::from(ky) * step / 4.0;
                let (s, c) = yaw.sin_cos();
                let rot: Vec<[f64; 2]> = sample
                    .iter()
                    .map(|q| {
                        let (x, y) = (f64::from(q[0]), f64::from(q[1]));
                        [c * x - s * y, s * x + c * y]
                    })
                    .collect();
                for dy in -reach..=reach {
                    for dx in -reach..=reach {
                        let t = [t0[0] + dx as f64 * fc, t0[1] + dy as f64 * fc];
                        let score = rot
                            .iter()
                            .filter(|r| {
                                rfine.get([cell_of(r[0] + t[0], fc), cell_of(r[1] + t[1], fc)])
                            })
                            .count();
                        if score > best.0 {
                            best = (score, yaw, t);
                        }
                    }
                }
            }
            best
        })
        .reduce(|| (0, 0.0, [0.0; 2]), |a, b| if b.0 > a.0 { b } else { a });
    let tz = median_z(reference) - median_z(session);
    tracing::debug!(
        score = best.0,
        yaw_deg = best.1.to_degrees(),
        "global alignment"
    );
    Ok(Pose::from_parts(
        Translation3::new(best.2[0], best.2[1], tz),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), best.1),
    ))
}

/// How well `session`, moved by `reference_from_session`, fits `reference` at the finest level
/// of the pyramid: the inlier ratio and RMSE that [`register`] reports, without moving it. For
/// sessions whose frames are trusted (`lts register --trust-poses`).
pub fn residual(
    reference: &[[f32; 3]],
    session: &[[f32; 3]],
    reference_from_session: &Pose,
    p: &IcpParams,
) -> Result<(f64, f64)> {
    validate(p)?;
    check_finite(reference)?;
    check_finite(session)?;
    let voxel = p.voxel_pyramid_m.last().copied().unwrap_or(0.1);
    let (src, rpts) = (downsample(session, voxel), downsample(reference, voxel));
    if src.len() < 6 || rpts.len() < 3 {
        return Err(PrepError::TooFewPoints {
            got: src.len().min(rpts.len()),
            need: 6,
            what: "residual at the finest level",
        });
    }
    let mut rf = build_ref(rpts, p, p.max_correspondence_voxels * voxel)?;
    Ok(fitness(
        &mut rf,
        &src,
        reference_from_session,
        p.inlier_distance_m,
        p.method,
    ))
}

/// The reference's and the session's points that did not move (see [`stable_points`]).
pub type StablePoints = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// The points of each cloud that the other explains under `reference_from_session`: session
/// points within `dist` of a reference point once moved, and reference points within `dist`
/// of a moved session point. What moved between the recordings (a car that drove on, a
/// pedestrian) is left out of both.
pub fn stable_points(
    reference: &[[f32; 3]],
    session: &[[f32; 3]],
    reference_from_session: &Pose,
    dist: f64,
) -> Result<StablePoints> {
    let moved: Vec<[f32; 3]> = session
        .par_iter()
        .map(|s| {
            let x = reference_from_session * Point3::from(v3(s));
            [x.x as f32, x.y as f32, x.z as f32]
        })
        .collect();
    let d2 = (dist * dist) as f32;
    let near = |cloud: &[[f32; 3]], tree: &Tree, keep: &[[f32; 3]]| -> Vec<[f32; 3]> {
        cloud
            .par_iter()
            .zip(keep.par_iter())
            .filter(|(q, _)| tree.nearest(q).1 <= d2)
            .map(|(_, k)| *k)
            .collect()
    };
    let ref_tree = Tree::new(reference)?;
    let ses_tree = Tree::new(&moved)?;
    Ok((
        near(reference, &ses_tree, reference),
        near(&moved, &ref_tree, session),
    ))
}

/// Plan columns in which [`structure`] finds the ground, metres.
const GROUND_COLUMN_M: f64 = 2.0;
/// Points up to this height above the lowest point of their column are taken for ground.
const GROUND_BAND_M: f32 = 0.5;

/// The points of `cloud` that stand out of the ground: higher than [`GROUND_BAND_M`] above the
/// lowest point of their [`GROUND_COLUMN_M`] column (facades, poles, trees, cars).
fn structure(cloud: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let column = |q: &[f32; 3]| {
        [
            cell_of(f64::from(q[0]), GROUND_COLUMN_M),
            cell_of(f64::from(q[1]), GROUND_COLUMN_M),
        ]
    };
    let mut lowest: std::collections::HashMap<[i64; 2], f32> = Default::default();
    for q in cloud {
        let z = lowest.entry(column(q)).or_insert(q[2]);
        *z = z.min(q[2]);
    }
    cloud
        .iter()
        .filter(|q| q[2] > lowest[&column(q)] + GROUND_BAND_M)
        .copied()
        .collect()
}

/// How much of a session a transform lays on the reference, in plan: the reference's
/// structure ([`structure`]: the ground left out, since it covers the whole footprint and so
/// overlays wherever two footprints overlap) as an image of cells as wide as the reach of
/// ICP's coarsest level ([`overlay_cell`]) dilated by one, so that a guess that ICP can still
/// correct overlays, and an even sample of the session's structure.
struct Overlay {
    image: Occupancy,
    sample: Vec<[f32; 3]>,
    cell: f64,
}

impl Overlay {
    fn new(
        reference: &[[f32; 3]],
        session: &[[f32; 3]],
        cell: f64,
        p: &GlobalParams,
    ) -> Option<Overlay> {
        let (r, s) = (
            structure(&downsample(reference, cell / 2.0)),
            structure(&downsample(session, cell / 2.0)),
        );
        if r.is_empty() || s.is_empty() {
            return None;
        }
        Some(Overlay {
            image: Occupancy::new(&r, cell, 1),
            sample: even_subsample(&downsample(&s, cell), p.max_refine_points),
            cell,
        })
    }

    /// The share of the session's sample that `reference_from_session` lays on the
    /// reference's image.
    fn share(&self, reference_from_session: &Pose) -> f64 {
        let hits = self
            .sample
            .iter()
            .filter(|q| {
                let m = reference_from_session * Point3::from(v3(q));
                self.image
                    .get([cell_of(m.x, self.cell), cell_of(m.y, self.cell)])
            })
            .count();
        hits as f64 / self.sample.len().max(1) as f64
    }
}

/// The cell of [`overlay`]: the reach of ICP's coarsest level on `reference` (its voxel times
/// `max_correspondence_voxels`, the pyramid grown for large sites as [`register`] grows it),
/// at least the global search's coarse cell.
fn overlay_cell(reference: &[[f32; 3]], icp: &IcpParams, global: &GlobalParams) -> f64 {
    overlay_cell_of(&pyramid_levels(reference, icp, false), icp, global)
}

/// [`overlay_cell`] for the pyramid `levels` (coarse to fine).
fn overlay_cell_of(levels: &[f64], icp: &IcpParams, global: &GlobalParams) -> f64 {
    (levels[0] * icp.max_correspondence_voxels).max(global.coarse_cell_m)
}

/// How much of `session`'s structure (what stands out of the ground) `reference_from_session`
/// lays on `reference`'s, in plan, as a share of the session's (0 to 1; 0 when either has none),
/// on cells as wide as the reach of ICP's coarsest level: what [`register_with_fallback`]
/// compares its initial guess and the global search's by.
pub fn overlay(
    reference: &[[f32; 3]],
    session: &[[f32; 3]],
    reference_from_session: &Pose,
    icp: &IcpParams,
    global: &GlobalParams,
) -> f64 {
    let cell = overlay_cell(reference, icp, global);
    Overlay::new(reference, session, cell, global).map_or(0.0, |o| o.share(reference_from_session))
}

/// On a large site, how much more of the session's structure the global search's guess must
/// lay on the reference's than the initial guess for ICP to start from it (a share of 0 to 1).
const LARGE_SITE_MARGIN: f64 = 0.05;

/// Registers `session` to `reference`: ICP ([`register`]) from `initial` when that guess lays
/// enough of the session on the reference ([`GlobalParams::overlay_enough`]); otherwise the
/// global search ([`global_align`]) runs first, and ICP starts from its guess when it lays
/// clearly more on the reference ([`GlobalParams::overlay_gain`]). An ICP from `initial`
/// that does not converge but fits (inlier ratio at least `icp.min_inlier_ratio`) runs again
/// from `initial` on the points that its result finds stable ([`stable_points`] within
/// `icp.inlier_distance_m`: what moved between the recordings no longer pulls, which is what
/// keeps a near-identity pair with a car driving along a street at identity); when that fails
/// too, ICP from the other start (the global guess, or `initial` when the guess came first),
/// keeping the better (a converged one first, then the higher inlier ratio).
///
/// A session recorded in a frame of its own (another SLAM run: any yaw, tens of metres away)
/// thus costs the global search and one ICP, not a failed ICP first. On a large site (one
/// whose pyramid [`register`] grows) the global search runs even when the initial guess lays
/// enough on the reference, and ICP starts from its guess when that lays clearly more on the
/// search's coarse cells: there a turn of a few degrees defeats ICP's coarse levels.
pub fn register_with_fallback(
    reference: &[[f32; 3]],
    session: &[[f32; 3]],
    initial: Pose,
    icp: &IcpParams,
    global: &GlobalParams,
) -> Result<Registration> {
    if !((0.0..=1.0).contains(&global.overlay_enough) && global.overlay_gain >= 1.0) {
        return Err(PrepError::InvalidParam(format!(
            "overlay_enough {} (want 0 to 1) and overlay_gain {} (want at least 1)",
            global.overlay_enough, global.overlay_gain
        )));
    }
    validate(icp)?;
    let levels = pyramid_levels(reference, icp, false);
    let overlay = Overlay::new(
        reference,
        session,
        overlay_cell_of(&levels, icp, global),
        global,
    );
    let initial_share = overlay.as_ref().map_or(1.0, |o| o.share(&initial));
    tracing::debug!(
        initial = initial_share,
        "share of the session's structure the initial guess lays on the reference's"
    );
    // The global search's guess, when it ran, and whether ICP starts from it.
    let searched = if initial_share < global.overlay_enough {
        let g = global_align(reference, session, global)?;
        let guess_share = overlay.as_ref().map_or(0.0, |o| o.share(&g));
        tracing::info!(
            initial = initial_share,
            global = guess_share,
            "share of the session's structure laid on the reference's"
        );
        let take = guess_share >= global.overlay_enough
            && guess_share >= global.overlay_gain * initial_share;
        Some((g, take))
    } else if levels.len() > icp.voxel_pyramid_m.len() {
        // A large site (its pyramid grown for a turn of `coarse_reach_deg`): a turn of a few
        // degrees more moves its edges beyond the coarsest level's reach, where ICP settles
        // in a wrong minimum after minutes of iterations, yet the coarse overlay above still
        // looks full. The global search costs a few seconds there: ICP starts from whichever
        // guess lays more of the session's structure on the reference's on the search's
        // coarse cells.
        let g = global_align(reference, session, global)?;
        let close = Overlay::new(reference, session, global.coarse_cell_m, global);
        let (initial_close, guess_close) = close
            .as_ref()
            .map_or((1.0, 0.0), |o| (o.share(&initial), o.share(&g)));
        tracing::info!(
            initial = initial_close,
            global = guess_close,
            cell_m = global.coarse_cell_m,
            "a large site: share of the session's structure laid on the reference's"
        );
        Some((g, guess_close > initial_close + LARGE_SITE_MARGIN))
    } else {
        None
    };
    let mut from_guess: Option<Registration> = None;
    if let Some((g, true)) = searched {
        let r = Registration {
            start: Start::GlobalSearch,
            ..register(reference, session, g, icp)?
        };
        if r.converged {
            return Ok(r);
        }
        from_guess = Some(r);
    }
    let guess = searched.map(|(g, _)| g);
    let first = register(reference, session, initial, icp)?;
    if first.converged {
        return Ok(first);
    }
    // Only a first result that fits (it stopped short of the step tolerance, not far off) says
    // which points are stable; a poor one goes straight to the global search.
    let fits = first.inlier_ratio >= icp.min_inlier_ratio;
    let (ref_stable, ses_stable) = if fits {
        stable_points(
            reference,
            session,
            &first.reference_from_session,
            icp.inlier_distance_m,
        )?
    } else {
        (Vec::new(), Vec::new())
    };
    if ref_stable.len() >= 6 && ses_stable.len() >= 6 {
        let on_stable = register(&ref_stable, &ses_stable, initial, icp)?;
        if on_stable.converged {
            tracing::info!(
                stable = ses_stable.len(),
                of = session.len(),
                "registration converged on the points that did not move"
            );
            // Its fit over every point, as the other registrations report it.
            let (inlier_ratio, rmse_m) =
                residual(reference, session, &on_stable.reference_from_session, icp)?;
            return Ok(Registration {
                inlier_ratio,
                rmse_m,
                ..on_stable
            });
        }
    }
    let second = match from_guess {
        Some(r) => r,
        None => {
            tracing::info!(
                inlier_ratio = first.inlier_ratio,
                "registration from the initial guess failed, trying the global search"
            );
            let g = match guess {
                Some(g) => g,
                None => global_align(reference, session, global)?,
            };
            Registration {
                start: Start::GlobalSearch,
                ..register(reference, session, g, icp)?
            }
        }
    };
    let better = match (first.converged, second.converged) {
        (false, true) => second,
        (true, false) => first,
        _ if second.inlier_ratio > first.inlier_ratio => second,
        _ => first,
    };
    Ok(better)
}

/// [`register_with_fallback`] for clouds whose frames' z is not up: each is turned level by
/// the ground's vertical that prep found in it (`None`: its z is up), registered so, and the
/// result given back between the clouds' own frames. Only a levelled pair meets the global
/// search's and the overlay's assumptions (a turn about the vertical, the ground lowest).
pub fn register_levelled(
    reference: &[[f32; 3]],
    reference_up: Option<[f64; 3]>,
    session: &[[f32; 3]],
    session_up: Option<[f64; 3]>,
    initial: Pose,
    icp: &IcpParams,
    global: &GlobalParams,
) -> Result<Registration> {
    if reference_up.is_none() && session_up.is_none() {
        return register_with_fallback(reference, session, initial, icp, global);
    }
    let level = |up: Option<[f64; 3]>| up.map_or_else(Pose::identity, levelling);
    let (level_ref, level_ses) = (level(reference_up), level(session_up));
    let reg = register_with_fallback(
        &transform_points(&level_ref, reference),
        &transform_points(&level_ses, session),
        level_ref * initial * level_ses.inverse(),
        icp,
        global,
    )?;
    Ok(Registration {
        reference_from_session: level_ref.inverse() * reg.reference_from_session * level_ses,
        ..reg
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_references_start_at_coarser_levels() {
        let p = IcpParams::default();
        let square = |side: f32| -> Vec<[f32; 3]> {
            (0..=10)
                .flat_map(|i| {
                    (0..=10).map(move |j| [side * i as f32 / 10.0, side * j as f32 / 10.0, 0.0])
                })
                .collect()
        };
        // The demo's lots keep the pyramid as given.
        assert_eq!(pyramid_for(&square(70.0), &p), p.voxel_pyramid_m);
        // 129 x 166 m: a 2.5 degree turn moves the corners 4.6 m, beyond a 1 m level's 3 m.
        let lot: Vec<[f32; 3]> = square(1.0)
            .iter()
            .map(|q| [q[0] * 129.0, q[1] * 166.0, 0.0])
            .collect();
        assert_eq!(pyramid_for(&lot, &p), [2.0, 1.0, 0.5, 0.25, 0.1]);
        // 2 km: the coarsest level reaches what the turn moves.
        let big = pyramid_for(&square(2000.0), &p);
        let needed = 0.5 * 2000.0 * std::f64::consts::SQRT_2 * 2.5f64.to_radians().tan();
        assert!(big[0] * p.max_correspondence_voxels >= needed, "{big:?}");
        assert!(big[1] * p.max_correspondence_voxels < needed, "{big:?}");
        assert!(big.ends_with(&p.voxel_pyramid_m));
        let off = IcpParams {
            coarse_reach_deg: 0.0,
            ..IcpParams::default()
        };
        assert_eq!(pyramid_for(&square(2000.0), &off), off.voxel_pyramid_m);
        let bad = IcpParams {
            coarse_reach_deg: 60.0,
            ..IcpParams::default()
        };
        assert!(validate(&bad).is_err());
    }

    #[test]
    fn empty_neighbour_cells_mean_no_point_within_reach() {
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % 20_000) as f32 / 100.0 - 100.0
        };
        let points: Vec<[f32; 3]> = (0..2000).map(|_| [next(), next(), next() / 10.0]).collect();
        let cells = Cells::new(&points, 1.5);
        let (mut skipped, mut searched) = (0, 0);
        for _ in 0..5000 {
            let q = [next(), next(), next() / 10.0];
            let nearest = points
                .iter()
                .map(|p| (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f32>().sqrt())
                .fold(f32::INFINITY, f32::min);
            if cells.may_have_near(&q) {
                searched += 1;
            } else {
                skipped += 1;
                assert!(f64::from(nearest) > 1.5, "{q:?}: a point {nearest} m away");
            }
        }
        assert!(skipped > 100 && searched > 100, "{skipped} {searched}");
    }
    use crate::synth::{SceneParams, scene};

    fn errors(est: &Pose, truth: &Pose) -> (f64, f64) {
        let d = est.inverse() * truth;
        (d.translation.vector.norm(), d.rotation.angle().to_degrees())
    }

    fn pose(x: f64, y: f64, z: f64, yaw_deg: f64) -> Pose {
        Pose::from_parts(
            Translation3::new(x, y, z),
            UnitQuaternion::from_euler_angles(0.01, -0.008, yaw_deg.to_radians()),
        )
    }

    fn sessions(truth: &Pose, n: usize) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let sp = SceneParams {
            points: n,
            ..SceneParams::default()
        };
        let a = scene(&sp, 1);
        let b = scene(&sp, 2);
        // session points: the scene seen from the session's frame
        let sess = transform_points(&truth.inverse(), &b.points);
        (a.points, sess)
    }

    /// [`register`] from the identity, which must not fail.
    fn from_identity(reference: &[[f32; 3]], session: &[[f32; 3]], p: &IcpParams) -> Registration {
        register(reference, session, Pose::identity(), p).unwrap()
    }

    #[test]
    fn point_to_plane_recovers_a_known_offset() {
        for truth in [pose(1.4, -1.2, 0.3, 10.0), pose(-0.5, 0.8, -0.2, -7.0)] {
            let (reference, session) = sessions(&truth, 80_000);
            let r = from_identity(&reference, &session, &IcpParams::default());
            let (et, er) = errors(&r.reference_from_session, &truth);
            println!(
                "ICP synthetic: {:.2} mm, {:.4} deg, inliers {:.3}, rmse {:.4} m, {} iterations",
                et * 1000.0,
                er,
                r.inlier_ratio,
                r.rmse_m,
                r.iterations
            );
            assert!(r.converged);
            assert!(et < 0.01 && er < 0.05, "{et} m {er} deg");
        }
    }

    #[test]
    fn a_capped_sample_recovers_the_same_offset() {
        let truth = pose(1.4, -1.2, 0.3, 10.0);
        let (reference, session) = sessions(&truth, 80_000);
        let all = from_identity(&reference, &session, &IcpParams::default());
        // 3000 session points a level: every level is sampled.
        let p = IcpParams {
            max_level_points: 3000,
            ..IcpParams::default()
        };
        let r = from_identity(&reference, &session, &p);
        let (et, er) = errors(&r.reference_from_session, &truth);
        let (dt, dr) = errors(&r.reference_from_session, &all.reference_from_session);
        println!(
            "ICP on 3000 points a level: {:.2} mm, {:.4} deg from the truth, {:.2} mm from all points",
            et * 1000.0,
            er,
            dt * 1000.0
        );
        assert!(r.converged);
        assert!(et < 0.01 && er < 0.05, "{et} m {er} deg");
        assert!(dt < 0.01 && dr < 0.05, "{dt} m {dr} deg from every point's");
        assert!((r.inlier_ratio - all.inlier_ratio).abs() < 0.03);
        let too_few = IcpParams {
            max_level_points: 10,
            ..IcpParams::default()
        };
        let e = register(&reference, &session, Pose::identity(), &too_few).unwrap_err();
        assert!(e.to_string().contains("max_level_points 10"), "{e}");
    }

    #[test]
    fn normals_computed_when_matched_equal_every_point_s_own() {
        let sp = SceneParams {
            points: 5000,
            ..SceneParams::default()
        };
        let points = scene(&sp, 3).points;
        let tree = Tree::new(&points).unwrap();
        let mut lazy = LazyNormals::new(points.len(), 10);
        // Every third point matched, twice over, and some unmatched.
        let matches: Vec<u32> = (0..points.len() as u32)
            .map(|j| if j % 3 == 0 { j } else { UNMATCHED })
            .chain((0..points.len() as u32).step_by(6))
            .collect();
        lazy.cover(&points, &tree, &matches);
        for (j, q) in points.iter().enumerate() {
            assert_eq!(lazy.known[j], j % 3 == 0, "point {j}");
            if j % 3 != 0 {
                continue;
            }
            let nn = tree.knn(q, 10);
            let eager = pca_normal(&points, nn.iter().map(|&(i, _)| i))
                .map_or(Vector3::zeros(), |(n, _)| n);
            assert_eq!(lazy.get(j), eager, "point {j}");
        }
    }

    #[test]
    fn gicp_recovers_a_known_offset() {
        let truth = pose(1.0, 0.5, 0.1, 5.0);
        let (reference, session) = sessions(&truth, 50_000);
        let p = IcpParams {
            method: IcpMethod::Gicp,
            ..IcpParams::default()
        };
        let r = register(&reference, &session, Pose::identity(), &p).unwrap();
        let (et, er) = errors(&r.reference_from_session, &truth);
        println!("GICP synthetic: {:.2} mm, {:.4} deg", et * 1000.0, er);
        assert!(r.converged);
        assert!(et < 0.01 && er < 0.05, "{et} m {er} deg");
    }

    #[test]
    fn global_fallback_recovers_a_large_offset() {
        let truth = pose(8.0, -3.0, 0.2, 30.0);
        let (reference, session) = sessions(&truth, 60_000);
        let off = |c: &[[f32; 3]]| c.iter().filter(|p| p[2] > 0.5).copied().collect::<Vec<_>>();
        // off-ground in the session frame: the truth's tilt is tiny, z offset 0.2 m
        let (r_off, s_off) = (off(&reference), off(&session));
        let g = global_align(&r_off, &s_off, &GlobalParams::default()).unwrap();
        let (gt, gr) = errors(&g, &truth);
        println!("global search: {gt:.3} m, {gr:.3} deg");
        let r = register_with_fallback(
            &r_off,
            &s_off,
            Pose::identity(),
            &IcpParams::default(),
            &GlobalParams::default(),
        )
        .unwrap();
        let (et, er) = errors(&r.reference_from_session, &truth);
        println!(
            "fallback: {:.2} mm, {:.4} deg, inliers {:.3}",
            et * 1000.0,
            er,
            r.inlier_ratio
        );
        assert!(r.converged);
        assert!(et < 0.01 && er < 0.05, "{et} m {er} deg");
    }

    #[test]
    fn a_large_site_turned_a_few_degrees_starts_from_the_global_search() {
        // A 300 m site: its pyramid grows to 4 m voxels (12 m of reach), and a 6 degree turn
        // moves its corners 22 m, while the coarse overlay of the recorded frame looks full.
        let sp = SceneParams {
            size_m: 300.0,
            points: 300_000,
            ..SceneParams::default()
        };
        let truth = pose(1.2, -0.8, 0.1, 6.0);
        let reference = scene(&sp, 1).points;
        let session = transform_points(&truth.inverse(), &scene(&sp, 2).points);
        let (icp, g) = (IcpParams::default(), GlobalParams::default());
        assert!(pyramid_for(&reference, &icp).len() > icp.voxel_pyramid_m.len());
        let at_start = overlay(&reference, &session, &Pose::identity(), &icp, &g);
        assert!(at_start >= g.overlay_enough, "{at_start}");
        let r = register_with_fallback(&reference, &session, Pose::identity(), &icp, &g).unwrap();
        let (et, er) = errors(&r.reference_from_session, &truth);
        println!(
            "large site: {:.2} mm, {:.4} deg, {} iterations, from {:?}",
            et * 1000.0,
            er,
            r.iterations,
            r.start
        );
        assert!(r.converged && r.start == Start::GlobalSearch, "{r:?}");
        assert!(et < 0.03 && er < 0.1, "{et} m {er} deg");
    }

    #[test]
    fn a_far_start_runs_the_global_search_before_icp() {
        let fallback = |truth: &Pose, g: &GlobalParams| {
            let (reference, session) = sessions(truth, 60_000);
            let icp = IcpParams::default();
            let at_start = overlay(&reference, &session, &Pose::identity(), &icp, g);
            let at_truth = overlay(&reference, &session, truth, &icp, g);
            println!("overlay: {at_start:.3} from the recorded frame, {at_truth:.3} at the truth");
            let r = register_with_fallback(
                &reference,
                &session,
                Pose::identity(),
                &IcpParams::default(),
                g,
            );
            (at_start, at_truth, r)
        };
        let g = GlobalParams::default();
        // Any yaw, tens of metres: the recorded frame lays almost nothing on the reference, so
        // ICP starts from the global search's guess (one ICP, not a failed one first).
        let truth = pose(45.0, -30.0, 1.5, 137.0);
        let (at_start, at_truth, r) = fallback(&truth, &g);
        assert!(at_start < 0.2 && at_truth > 0.8, "{at_start} {at_truth}");
        let r = r.unwrap();
        let (et, er) = errors(&r.reference_from_session, &truth);
        assert!(r.converged && r.start == Start::GlobalSearch, "{r:?}");
        assert!(et < 0.01 && er < 0.05, "{et} m {er} deg");
        assert_eq!(r.pyramid_m, IcpParams::default().voxel_pyramid_m);

        // A small offset starts from the recorded frame, as before.
        let (at_start, _, r) = fallback(&pose(1.4, -1.2, 0.3, 10.0), &g);
        assert!(at_start >= g.overlay_enough, "{at_start}");
        let r = r.unwrap();
        assert!(r.converged && r.start == Start::Initial, "{r:?}");
        let bad = GlobalParams {
            overlay_gain: 0.5,
            ..GlobalParams::default()
        };
        let err = fallback(&pose(1.4, -1.2, 0.3, 10.0), &bad).2.unwrap_err();
        assert!(err.to_string().contains("overlay_gain 0.5"), "{err}");
    }

    #[test]
    fn far_start_without_fallback_is_reported_failed() {
        let truth = pose(8.0, -3.0, 0.2, 30.0);
        let (reference, session) = sessions(&truth, 30_000);
        let r = from_identity(&reference, &session, &IcpParams::default());
        let (et, _) = errors(&r.reference_from_session, &truth);
        assert!(
            !r.converged || et < 0.05,
            "a wrong result reported converged"
        );
    }

    #[test]
    fn bad_inputs_are_errors() {
        let p = IcpParams::default();
        assert!(register(&[], &[[0.0; 3]; 10], Pose::identity(), &p).is_err());
        let bad = IcpParams {
            voxel_pyramid_m: vec![],
            ..IcpParams::default()
        };
        assert!(register(&[[0.0; 3]; 10], &[[0.0; 3]; 10], Pose::identity(), &bad).is_err());
        assert!(global_align(&[], &[[0.0; 3]], &GlobalParams::default()).is_err());
    }
}
