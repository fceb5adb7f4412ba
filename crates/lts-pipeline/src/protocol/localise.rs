//! What the long-term map does for localisation: every session's map, and single scans of it,
//! registered from perturbed starts against (a) the reference session's map as it is and (b)
//! the long-term stable layer of the site's map built without that session.
//!
//! The query's points are in the reference frame already (the site's registration), so the
//! right answer is the identity: the error of a registration is its distance from it. Both
//! targets get the same starts. The stable layer is fused from the other sessions' labels as
//! the labels table has them (computed with every session, the query's included: it helped
//! decide which of the other sessions' points are unstable, a mild advantage this leaves in).

use anyhow::Context as _;
use lts_core::rng::SplitMix64;
use lts_core::{LabelMap, MapLayer, Pose, SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::stages::RegisterStage;
use lts_map::{Fuser, MapParams};
use lts_prep::icp::{IcpParams, register};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use serde::Serialize;

/// Within this of the identity a registration counts as a success, metres...
pub const SUCCESS_M: f64 = 0.1;
/// ...and degrees.
pub const SUCCESS_DEG: f64 = 1.0;

/// One line of the localisation table.
#[derive(Debug, Clone, Serialize)]
pub struct LocaliseRow {
    /// The site.
    pub site: String,
    /// `session map` or `single scan`.
    pub query: &'static str,
    /// `small` (0.3 m, 3 degrees) or `large` (1.5 m, 15 degrees) start.
    pub start: &'static str,
    /// `reference session` or `stable layer`.
    pub target: &'static str,
    /// Registrations run.
    pub trials: usize,
    /// Of which within [`SUCCESS_M`] and [`SUCCESS_DEG`] of the truth, and converged.
    pub successes: usize,
    /// Median translation error over all trials, metres.
    pub median_m: f64,
    /// Median rotation error over all trials, degrees.
    pub median_deg: f64,
    /// Points of the target.
    pub target_points: usize,
}

/// The starts: (name, translation metres, yaw degrees).
const STARTS: [(&str, f64, f64); 2] = [("small", 0.3, 3.0), ("large", 1.5, 15.0)];

/// A start `t` metres away in a random horizontal direction, turned by `yaw` degrees (either
/// way) about z and half a degree about a random horizontal axis.
fn perturbation(rng: &mut SplitMix64, t: f64, yaw: f64) -> Pose {
    let a = rng.range(0.0, std::f64::consts::TAU);
    let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
    let tilt_axis = rng.range(0.0, std::f64::consts::TAU);
    let tilt = Vector3::new(tilt_axis.cos(), tilt_axis.sin(), 0.0) * 0.5f64.to_radians();
    let rot = UnitQuaternion::from_scaled_axis(Vector3::z() * (sign * yaw).to_radians())
        * UnitQuaternion::from_scaled_axis(tilt);
    Pose::from_parts(
        Translation3::new(t * a.cos(), t * a.sin(), rng.range(-0.05, 0.05)),
        rot,
    )
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The localisation table of one site: `trials` starts of each kind per query.
pub fn localisation(lake: &Lake, site: &SiteId, trials: usize) -> anyhow::Result<Vec<LocaliseRow>> {
    let (version, ids, records) = super::labelled_sessions(lake, site)?;
    let regs: Vec<RegisterStage> = records
        .iter()
        .map(|r| {
            r.stage::<RegisterStage>("register")
                .with_context(|| format!("session {}: not registered", r.session))
        })
        .collect::<anyhow::Result<_>>()?;
    let reference = regs
        .first()
        .map(|g| g.reference.clone())
        .context("no sessions")?;
    let labels: Vec<LabelMap> = records
        .iter()
        .map(|r| lake.read_labels(site, &r.session, &ids, Some(version)))
        .collect::<Result<_, _>>()?;
    let k_ref = records
        .iter()
        .position(|r| r.session.as_str() == reference)
        .with_context(|| format!("reference session {reference} has no labels"))?;
    let params = MapParams::default();
    let icp = IcpParams::default();
    // Each query session on its own thread, with its own generator: the same starts whatever
    // the scheduling.
    let per_session: Vec<Vec<Trial>> = (0..records.len())
        .into_par_iter()
        .filter(|&k| k != k_ref)
        .map(|k| {
            let mut fuser = Fuser::new(params, records.len() - 1)?;
            for (j, (o, l)) in records.iter().zip(&labels).enumerate() {
                if j != k {
                    fuser.add(&o.session, &l.xyz, &l.label)?;
                }
            }
            let map = fuser.finish();
            let stable: Vec<[f32; 3]> = (0..map.len())
                .filter(|&i| map.layer[i] == MapLayer::Stable)
                .map(|i| map.xyz[i])
                .collect();
            let targets: [(&'static str, &[[f32; 3]]); 2] = [
                ("reference session", &labels[k_ref].xyz),
                ("stable layer", &stable),
            ];
            let mut queries: Vec<(&'static str, Vec<[f32; 3]>)> =
                vec![("session map", labels[k].xyz.clone())];
            queries.extend(
                scans_of(lake, site, &records[k].session, &regs[k])?
                    .into_iter()
                    .map(|s| ("single scan", s)),
            );
            let mut rng = SplitMix64::from_parts(&[0x10ca_11fe, k as u64]);
            let mut out = Vec::new();
            for (query, pts) in &queries {
                for (start, t, yaw) in STARTS {
                    for _ in 0..trials {
                        let guess = perturbation(&mut rng, t, yaw);
                        for (target, tp) in &targets {
                            let reg = register(tp, pts, guess, &icp)?;
                            let e = reg.reference_from_session;
                            let dt = e.translation.vector.norm();
                            let deg = e.rotation.angle().to_degrees();
                            out.push(Trial {
                                key: (query, start, target),
                                dt,
                                deg,
                                ok: reg.converged && dt < SUCCESS_M && deg < SUCCESS_DEG,
                                target_points: tp.len(),
                            });
                        }
                    }
                }
            }
            Ok(out)
        })
        .collect::<anyhow::Result<_>>()?;
    let mut rows: Vec<LocaliseRow> = Vec::new();
    let mut errors: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
    for t in per_session.iter().flatten() {
        let (query, start, target) = t.key;
        let at = match rows
            .iter()
            .position(|r| (r.query, r.start, r.target) == (query, start, target))
        {
            Some(p) => p,
            None => {
                rows.push(LocaliseRow {
                    site: site.to_string(),
                    query,
                    start,
                    target,
                    trials: 0,
                    successes: 0,
                    median_m: f64::NAN,
                    median_deg: f64::NAN,
                    target_points: 0,
                });
                errors.push((Vec::new(), Vec::new()));
                rows.len() - 1
            }
        };
        let r = &mut rows[at];
        r.trials += 1;
        r.successes += usize::from(t.ok);
        r.target_points = r.target_points.max(t.target_points);
        errors[at].0.push(t.dt);
        errors[at].1.push(t.deg);
    }
    for (r, (m, d)) in rows.iter_mut().zip(errors) {
        r.median_m = median(m);
        r.median_deg = median(d);
    }
    Ok(rows)
}

/// One registration of the table.
struct Trial {
    key: (&'static str, &'static str, &'static str),
    dt: f64,
    deg: f64,
    ok: bool,
    target_points: usize,
}

/// Two single scans of a session (a third and two thirds through it): their off-ground,
/// non-outlier points in the reference frame.
fn scans_of(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    reg: &RegisterStage,
) -> anyhow::Result<Vec<Vec<[f32; 3]>>> {
    let Some(p) = super::reference_points(lake, site, session, reg)? else {
        return Ok(Vec::new());
    };
    let n_scans = p.scan.iter().copied().max().map_or(0, |m| m as usize + 1);
    Ok([n_scans / 3, 2 * n_scans / 3]
        .into_iter()
        .filter(|&s| s < n_scans)
        .map(|s| {
            (0..p.xyz.len())
                .filter(|&i| p.scan[i] as usize == s && !p.ground[i] && !p.outlier[i])
                .map(|i| p.xyz[i])
                .collect::<Vec<_>>()
        })
        .filter(|s| s.len() >= 100)
        .collect())
}

/// The table in Markdown.
pub fn markdown(rows: &[LocaliseRow]) -> String {
    let mut md = String::from(
        "| area | query | start | target | target points | success | median error |\n| --- | --- | --- | --- | ---: | ---: | ---: |\n",
    );
    for r in rows {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {}/{} | {:.3} m, {:.2} deg |\n",
            r.site,
            r.query,
            r.start,
            r.target,
            r.target_points,
            r.successes,
            r.trials,
            r.median_m,
            r.median_deg
        ));
    }
    md
}

/// One line per site: successes and median errors of each target, all queries and starts.
pub fn headline(site: &str, rows: &[LocaliseRow]) -> String {
    let part = |target: &str| {
        let of: Vec<&LocaliseRow> = rows
            .iter()
            .filter(|r| r.site == site && r.target == target)
            .collect();
        let ok: usize = of.iter().map(|r| r.successes).sum();
        let n: usize = of.iter().map(|r| r.trials).sum();
        let small: Vec<&&LocaliseRow> = of.iter().filter(|r| r.start == "small").collect();
        format!(
            "{target} {ok}/{n} (small starts: median {:.3} m)",
            median(small.iter().map(|r| r.median_m).collect())
        )
    };
    format!(
        "localisation on {site}: {}; {}",
        part("stable layer"),
        part("reference session")
    )
}
