//! The prep and register stages on the lake: read a session, run the algorithms, store the
//! derived table and the catalog record, each as one commit.

use lts_core::{Pose, PreparedMap, SessionId, SiteId};
use lts_lake::stages::{PrepStage, RegisterStage};
use lts_lake::{Lake, SessionRecord};
use serde::{Deserialize, Serialize};

use crate::derived::{Derived, SOR_K};
use crate::ground::{GroundParams, ground_filter, ground_filter_in};
use crate::icp::{GlobalParams, IcpParams, Registration, Start, register_levelled, residual};
use crate::level::{LevelParams, tilted};
use crate::normals::{NormalParams, Sensors};
use crate::sor::{SorParams, sor_outliers};
use lts_core::pose::transform_points;

/// Why a stage could not run.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The lake refused.
    #[error(transparent)]
    Lake(#[from] lts_lake::LakeError),
    /// An algorithm refused its input.
    #[error("session {session}: {source}")]
    Prep {
        /// The session.
        session: SessionId,
        /// What went wrong.
        source: crate::PrepError,
    },
    /// The inputs are not ready or not usable.
    #[error("{0}")]
    Input(String),
}

/// Parameters of `lts prep`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PrepConfig {
    /// Cloth Simulation Filter and the upright-surface check after it.
    pub ground: GroundParams,
    /// Statistical outlier removal.
    pub sor: SorParams,
    /// Normals.
    pub normals: NormalParams,
    /// The levelling of frames whose z is not up.
    #[serde(default, skip_serializing_if = "LevelParams::is_default")]
    pub level: LevelParams,
}

/// Parameters of `lts register`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RegisterConfig {
    /// Coarse-to-fine ICP.
    pub icp: IcpParams,
    /// The global search used when ICP from the initial guess fails.
    pub global: GlobalParams,
    /// Keep every session's own frame (they are already common: GNSS, a multi-session SLAM)
    /// and only measure and record the residual; a session whose residual fails the fitness
    /// check is recorded as failed.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub trust_poses: bool,
}

/// What prep did for one session.
#[derive(Debug, Clone, Serialize)]
pub struct PrepReport {
    /// Session.
    pub session: SessionId,
    /// Points.
    pub points: usize,
    /// Ground points.
    pub ground: usize,
    /// Outliers.
    pub outliers: usize,
    /// The parameters chosen from the session's points, and its density.
    pub derived: Derived,
    /// Seconds.
    pub seconds: f64,
}

/// A prepared map and what prep chose from its points.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// Ground, outliers and normals of every point.
    pub map: PreparedMap,
    /// The parameters chosen from the points (those the configuration left unset), and the
    /// density they were chosen from.
    pub derived: Derived,
}

fn now() -> String {
    chrono::Utc::now().to_rfc3339()
}

/// Whether a session needs preparing: never prepared, or prepared from older points, or with
/// other parameters.
pub fn needs_prep(r: &SessionRecord, cfg: &PrepConfig) -> bool {
    match r.stage::<PrepStage>("prep") {
        Some(p) => {
            p.points_version != r.points_version
                || p.params != serde_json::to_value(cfg).unwrap_or_default()
        }
        None => true,
    }
}

/// Prepares a point cloud in memory: the parameters the configuration leaves unset chosen from
/// the points' spacing and extent ([`crate::derived`]), normals (oriented towards `sensor[i]`
/// when given, else upwards), the ground (CSF plus the upright-normal check), SOR outliers among
/// the off-ground points. What [`prep_session`] does to a session, for clouds that are not in
/// the lake.
///
/// A cloud whose ground is tilted more than `cfg.level.min_tilt_deg` from its frame's z
/// ([`crate::level`]) is prepared turned level, and its normals turned back: the ground, the
/// outliers and the normals are the session's own, in its own frame, and the levelling is
/// recorded in [`Derived::level`].
pub fn prepare_points(
    xyz: Vec<[f32; 3]>,
    sensor: Option<&[[f32; 3]]>,
    cfg: &PrepConfig,
) -> Result<Prepared, crate::error::PrepError> {
    prepare_points_seen(xyz, sensor.map(Sensors::PerPoint), cfg)
}

/// [`prepare_points`] with the sensor positions given in either form ([`Sensors`]).
pub fn prepare_points_seen(
    xyz: Vec<[f32; 3]>,
    sensor: Option<Sensors>,
    cfg: &PrepConfig,
) -> Result<Prepared, crate::error::PrepError> {
    crate::check_finite(&xyz)?;
    let Some(level) = tilted(&xyz, &cfg.level) else {
        return prepare_upright(xyz, sensor, cfg);
    };
    let turn = level.levelling();
    tracing::info!(
        tilt_deg = level.tilt_deg,
        "the ground is tilted from the frame's z: prepared levelled"
    );
    let levelled = transform_points(&turn, &xyz);
    let sensor = sensor.map(|s| transform_points(&turn, &s.per_point(&xyz)));
    let mut out = prepare_upright(levelled, sensor.as_deref().map(Sensors::PerPoint), cfg)?;
    out.map.normal = transform_points(&turn.inverse(), &out.map.normal);
    out.map.xyz = xyz;
    out.derived.level = Some(level);
    Ok(out)
}

/// What [`prepare_points`] chose from `xyz` under `cfg` (a function of the points and the
/// parameters), measured again: for a sharded job's commit, whose workers send back maps.
pub(crate) fn derived_of(xyz: &[[f32; 3]], cfg: &PrepConfig) -> Derived {
    let level = tilted(xyz, &cfg.level);
    let density = match &level {
        Some(l) => lts_core::density::Density::of(&transform_points(&l.levelling(), xyz)),
        None => lts_core::density::Density::of(xyz),
    };
    let (_, derived) = cfg.resolve(density.as_ref());
    Derived { level, ..derived }
}

/// [`prepare_points`] for a cloud whose z is up.
fn prepare_upright(
    xyz: Vec<[f32; 3]>,
    sensor: Option<Sensors>,
    cfg: &PrepConfig,
) -> Result<Prepared, crate::error::PrepError> {
    let start = std::time::Instant::now();
    // One tree over every point, for the density and the normals.
    let tree = if xyz.len() >= 2 {
        Some(crate::knn::Tree::new(&xyz)?)
    } else {
        None
    };
    let density = tree
        .as_ref()
        .and_then(|t| lts_core::density::Density::with_tree(&xyz, t));
    let (cfg, derived) = cfg.resolve(density.as_ref());
    // The tree goes with the normals, before the cloth is hung.
    let (ground, normal) = match tree {
        Some(t) if xyz.len() > cfg.normals.k => {
            ground_filter_in(&xyz, t, sensor, &cfg.ground, &cfg.normals)?
        }
        _ => {
            let per_point = sensor.map(|s| s.per_point(&xyz));
            ground_filter(&xyz, per_point.as_deref(), &cfg.ground, &cfg.normals)?
        }
    };
    let ground_s = start.elapsed().as_secs_f64();
    let k_needed = cfg.sor.k.unwrap_or(SOR_K).max(cfg.normals.k);
    // Outliers among the off-ground points: the ground is not labelled.
    let off: Vec<usize> = (0..xyz.len()).filter(|&i| !ground[i]).collect();
    let off_pts: Vec<[f32; 3]> = off.iter().map(|&i| xyz[i]).collect();
    let mut outlier = vec![false; xyz.len()];
    if off_pts.len() > k_needed {
        let o = sor_outliers(&off_pts, &cfg.sor)?;
        for (k, &i) in off.iter().enumerate() {
            outlier[i] = o[k];
        }
    }
    tracing::debug!(
        points = xyz.len(),
        tree_density_ground_normals_s = ground_s,
        sor_s = start.elapsed().as_secs_f64() - ground_s,
        "prepared"
    );
    Ok(Prepared {
        map: PreparedMap {
            xyz,
            ground,
            outlier,
            normal,
        },
        derived,
    })
}

/// Prepares one session of the lake in memory: reads its points and poses and runs
/// [`prepare_points`]; returns the prepared map and the points version it was computed from.
pub fn compute_prep(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    cfg: &PrepConfig,
) -> Result<(Prepared, i64), StageError> {
    let record = lake.session(site, session)?.ok_or_else(|| {
        StageError::Input(format!(
            "session {session} of site {site} is not in the lake"
        ))
    })?;
    let map = lake.read_points(site, session, None)?;
    let poses = lake.read_poses(site, session, None)?;
    let err = |source| StageError::Prep {
        session: session.clone(),
        source,
    };
    if map.is_empty() {
        return Err(StageError::Input(format!(
            "session {session} has no points"
        )));
    }
    let prepared = prepare_session_map(map, &poses, cfg).map_err(err)?;
    Ok((prepared, record.points_version))
}

/// Prepares a session's points as `lts prep` does, from the points and scan poses that the lake
/// holds (or that `lts_ingest::read_recording` gives for a file not in the lake): normals of
/// every point oriented towards the sensor of its scan, then [`prepare_points`].
pub fn prepare_session_map(
    map: lts_core::SessionMap,
    poses: &[lts_lake::PoseRow],
    cfg: &PrepConfig,
) -> Result<Prepared, crate::error::PrepError> {
    // Only the points and their scans are needed (the intensities are not kept in memory).
    let lts_core::SessionMap { xyz, scan, .. } = map;
    // Normals of every point (the ground check needs them), oriented towards the sensor of its
    // scan, looked up from its scan index when needed rather than kept a position per point; a
    // point whose scan has no pose, upwards (a sensor 10 m above it). With no pose at all (a map,
    // as SLAM tools export them) that is the orientation without sensors.
    let posed = scan.iter().any(|&s| (s as usize) < poses.len());
    let positions: Vec<[f32; 3]> = poses
        .iter()
        .map(|p| {
            let t = p.local_from_sensor.translation.vector;
            [t.x as f32, t.y as f32, t.z as f32]
        })
        .collect();
    let sensor = posed.then_some(Sensors::PerScan {
        scan: &scan,
        positions: &positions,
    });
    prepare_points_seen(xyz, sensor, cfg)
}

/// Writes the prepared maps of sessions of `site` (each with the points version it was computed
/// from) in one commit of the prepared table, then records the prep stage of each in the
/// sessions table, with the parameters chosen from its points (their registrations and labels
/// are to be redone). The caller holds the site lock; a session whose points changed since is
/// refused.
pub fn publish_prep(
    lake: &Lake,
    site: &SiteId,
    maps: &[(SessionId, &Prepared, i64)],
    cfg: &PrepConfig,
) -> Result<i64, StageError> {
    for (session, _, points_version) in maps {
        let now_version = lake.session(site, session)?.map(|r| r.points_version);
        if now_version != Some(*points_version) {
            return Err(StageError::Input(format!(
                "session {session} of site {site} changed while it was prepared; prepare it again"
            )));
        }
    }
    let list: Vec<(SessionId, &lts_core::PreparedMap)> =
        maps.iter().map(|(s, m, _)| (s.clone(), &m.map)).collect();
    let version = lake.write_prepared_many(site, &list)?;
    let ids: Vec<SessionId> = maps.iter().map(|(s, _, _)| s.clone()).collect();
    let done_at = now();
    lake.update_sessions(site, &ids, |r| {
        if let Some((_, p, pv)) = maps.iter().find(|(s, _, _)| *s == r.session) {
            let stage = PrepStage {
                done_at: done_at.clone(),
                points_version: *pv,
                prepared_version: version,
                ground_points: p.map.ground.iter().filter(|g| **g).count() as u64,
                outliers: p.map.outlier.iter().filter(|o| **o).count() as u64,
                params: serde_json::to_value(cfg).unwrap_or_default(),
                density: p.derived.density,
                chosen: p.derived.chosen.clone(),
                level_up: p.derived.level.map(|l| l.up),
            };
            r.set_stage("prep", &stage);
            // Registration and labels rest on the prepared points: they must be redone.
            r.stages.remove("register");
        }
    })?;
    Ok(version)
}

/// Prepares one session: normals oriented towards the sensor of each point's scan, the ground
/// (CSF, kept only where the normal is near vertical: [`crate::ground`]), SOR outliers among the
/// off-ground points.
pub fn prep_session(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    cfg: &PrepConfig,
) -> Result<PrepReport, StageError> {
    let start = std::time::Instant::now();
    let _lock = lake.lock_site(site)?;
    let (prepared, points_version) = compute_prep(lake, site, session, cfg)?;
    let n_ground = prepared.map.ground.iter().filter(|g| **g).count();
    let n_out = prepared.map.outlier.iter().filter(|o| **o).count();
    publish_prep(
        lake,
        site,
        &[(session.clone(), &prepared, points_version)],
        cfg,
    )?;
    Ok(PrepReport {
        session: session.clone(),
        points: prepared.map.len(),
        ground: n_ground,
        outliers: n_out,
        derived: prepared.derived,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The points registration uses: every point but the outliers. The ground stays in: without it
/// nothing but facades and poles constrains height, roll and pitch (the facades are vertical,
/// roofs are rarely seen from the street), and the ground is long-term stable.
pub fn registration_points(m: &PreparedMap) -> Vec<[f32; 3]> {
    (0..m.len())
        .filter(|&i| !m.outlier[i])
        .map(|i| m.xyz[i])
        .collect()
}

/// What register did for one session.
#[derive(Debug, Clone, Serialize)]
pub struct RegisterReport {
    /// Session.
    pub session: SessionId,
    /// The stored record.
    pub stage: RegisterStage,
    /// True when an earlier registration was kept (nothing changed since).
    pub kept: bool,
}

/// The reference session: `reference` if given, else the first ingested session of the site.
pub fn reference_of(
    records: &[SessionRecord],
    reference: Option<&SessionId>,
) -> Result<SessionRecord, StageError> {
    match reference {
        Some(id) => records
            .iter()
            .find(|r| &r.session == id)
            .cloned()
            .ok_or_else(|| StageError::Input(format!("reference session {id} is not in the lake"))),
        None => records
            .iter()
            .min_by_key(|r| (r.ingested_at, r.session.clone()))
            .cloned()
            .ok_or_else(|| StageError::Input("the site has no session".into())),
    }
}

/// What registration needs of the reference session.
struct Reference<'a> {
    session: &'a SessionId,
    /// Its registration points.
    points: &'a [[f32; 3]],
    /// Its ground's vertical, when prep found its frame tilted.
    up: Option<[f64; 3]>,
}

/// The registration of one session to the reference's points (a failure recorded, not
/// returned: one session that cannot be registered does not stop the others).
fn register_one(
    lake: &Lake,
    site: &SiteId,
    r: &SessionRecord,
    prep: &PrepStage,
    reference: &Reference<'_>,
    cfg: &RegisterConfig,
) -> Result<RegisterStage, StageError> {
    let (ref_pts, ref_up) = (reference.points, reference.up);
    let reference = reference.session;
    let pts = registration_points(&lake.read_prepared(site, &r.session)?);
    // The recordings' own poses put every session in the shared site frame already: the
    // initial guess is the identity there.
    let outcome = if cfg.trust_poses {
        residual(ref_pts, &pts, &Pose::identity(), &cfg.icp).map(|(inlier_ratio, rmse_m)| {
            Registration {
                reference_from_session: Pose::identity(),
                inlier_ratio,
                rmse_m,
                iterations: 0,
                converged: inlier_ratio >= cfg.icp.min_inlier_ratio && rmse_m.is_finite(),
                start: Start::Initial,
                pyramid_m: Vec::new(),
            }
        })
    } else {
        register_levelled(
            ref_pts,
            ref_up,
            &pts,
            prep.level_up,
            Pose::identity(),
            &cfg.icp,
            &cfg.global,
        )
    };
    let method = if cfg.trust_poses { "trusted" } else { "icp" };
    let stage = |reg: &Registration, method: &str, reason: Option<String>| RegisterStage {
        done_at: now(),
        reference: reference.to_string(),
        reference_from_session: RegisterStage::matrix_of(&reg.reference_from_session),
        inlier_ratio: reg.inlier_ratio,
        rmse_m: if reg.rmse_m.is_finite() {
            reg.rmse_m
        } else {
            0.0
        },
        converged: reg.converged,
        prepared_version: prep.prepared_version,
        method: method.into(),
        reason,
        start: (!cfg.trust_poses && !reg.pyramid_m.is_empty()).then(|| reg.start.as_str().into()),
        pyramid_m: reg.pyramid_m.clone(),
    };
    Ok(match outcome {
        Ok(reg) if reg.converged => stage(&reg, method, None),
        Ok(reg) if cfg.trust_poses => {
            let why = format!(
                "in its own frame only {:.1} % of its points lie within {} m of the reference's \
                 (at least {:.0} % needed): its frame is not the reference's; register it without \
                 --trust-poses",
                100.0 * reg.inlier_ratio,
                cfg.icp.inlier_distance_m,
                100.0 * cfg.icp.min_inlier_ratio
            );
            stage(&reg, method, Some(why))
        }
        Ok(reg) => {
            let why = format!(
                "ICP from its own frame and from the global search did not converge (best: {:.1} % \
                 inliers, rmse {:.3} m): it may not overlap the reference; try another \
                 --reference, or --trust-poses if the frames are already common",
                100.0 * reg.inlier_ratio,
                reg.rmse_m
            );
            stage(&reg, method, Some(why))
        }
        Err(e) => {
            let failed = Registration {
                reference_from_session: Pose::identity(),
                inlier_ratio: 0.0,
                rmse_m: 0.0,
                iterations: 0,
                converged: false,
                start: Start::Initial,
                pyramid_m: Vec::new(),
            };
            stage(
                &failed,
                "failed",
                Some(format!("{e}; check its prepared points (lts prep)")),
            )
        }
    })
}

/// Registers every prepared session of `site` to the reference; sessions whose registration
/// does not converge are recorded as failed (and reported), not as good.
///
/// A session already registered to the same reference from the same prepared points keeps its
/// transform unless `force` (registration is deterministic only up to the order of parallel
/// sums, and labels computed from a transform stay valid only while it does not change).
pub fn register_site(
    lake: &Lake,
    site: &SiteId,
    reference: Option<&SessionId>,
    cfg: &RegisterConfig,
    force: bool,
) -> Result<Vec<RegisterReport>, StageError> {
    let _lock = lake.lock_site(site)?;
    let records = lake.sessions(Some(site))?;
    let reference = reference_of(&records, reference)?;
    let ref_prep = reference.stage::<PrepStage>("prep").ok_or_else(|| {
        StageError::Input(format!(
            "reference session {} is not prepared (run lts prep)",
            reference.session
        ))
    })?;
    let ref_pts = registration_points(&lake.read_prepared(site, &reference.session)?);
    let reference_input = Reference {
        session: &reference.session,
        points: &ref_pts,
        up: ref_prep.level_up,
    };
    let mut reports = Vec::new();
    for r in &records {
        let Some(prep) = r.stage::<PrepStage>("prep") else {
            tracing::warn!("session {} is not prepared; run lts prep first", r.session);
            continue;
        };
        if !force
            && let Some(old) = r.stage::<RegisterStage>("register")
            && old.reference == reference.session.as_str()
            && old.prepared_version == prep.prepared_version
            && (old.converged || r.session == reference.session)
            && (r.session == reference.session || (old.method == "trusted") == cfg.trust_poses)
        {
            reports.push(RegisterReport {
                session: r.session.clone(),
                stage: old,
                kept: true,
            });
            continue;
        }
        let stage = if r.session == reference.session {
            RegisterStage {
                done_at: now(),
                reference: reference.session.to_string(),
                reference_from_session: RegisterStage::matrix_of(&Pose::identity()),
                inlier_ratio: 1.0,
                rmse_m: 0.0,
                converged: true,
                prepared_version: ref_prep.prepared_version,
                method: "reference".into(),
                reason: None,
                start: None,
                pyramid_m: Vec::new(),
            }
        } else {
            register_one(lake, site, r, &prep, &reference_input, cfg)?
        };
        if let Some(why) = &stage.reason {
            tracing::warn!(
                "session {}: not registered: {why}; it will not be labelled",
                r.session
            );
        }
        reports.push(RegisterReport {
            session: r.session.clone(),
            stage,
            kept: false,
        });
    }
    let ids: Vec<SessionId> = reports
        .iter()
        .filter(|r| !r.kept)
        .map(|r| r.session.clone())
        .collect();
    if ids.is_empty() {
        return Ok(reports);
    }
    lake.update_sessions(site, &ids, |rec| {
        if let Some(rep) = reports.iter().find(|x| x.session == rec.session) {
            rec.set_stage("register", &rep.stage);
        }
    })?;
    Ok(reports)
}
