//! The network's maps read from the lake: a session's off-ground, non-outlier points in the
//! reference session's frame (levelled where prep found that frame tilted), their normals
//! rotated with them, the ground points, and the labels where the session is labelled.

use lts_core::{Pose, SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::stages::{PrepStage, RegisterStage};
use nalgebra::{Point3, Vector3};

use crate::data::MapInput;
use crate::error::{ModelError, Result};

/// Ground points kept per map for the height above ground (every n-th).
const GROUND_STRIDE: usize = 4;

/// Reads one prepared session as a map; with `labels`, its labels too (an error when it has
/// none). The registration's transform takes it to the reference frame (identity for the
/// reference session, or with a warning for a session that was never registered), levelled
/// where prep found that frame tilted ([`read_session`], [`level_map`]): the network learns
/// and scores upright submaps.
pub fn load_session(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    labels: bool,
) -> Result<MapInput> {
    let (map, levelling) = read_session(lake, site, session, labels)?;
    Ok(match levelling {
        Some(l) => level_map(&map, &l),
        None => map,
    })
}

/// The map the network is given: `map` turned by `levelling` ([`level_map`]), or `map` itself
/// where its frame needs none.
pub fn levelled<'a>(map: &'a MapInput, levelling: Option<&Pose>) -> std::borrow::Cow<'a, MapInput> {
    match levelling {
        Some(l) => std::borrow::Cow::Owned(level_map(map, l)),
        None => std::borrow::Cow::Borrowed(map),
    }
}

/// A map turned by `levelling` (its points, normals and ground points).
pub fn level_map(map: &MapInput, levelling: &Pose) -> MapInput {
    use lts_core::pose::transform_points;
    let turn = Pose::from_parts(nalgebra::Translation3::identity(), levelling.rotation);
    MapInput {
        name: map.name.clone(),
        xyz: transform_points(levelling, &map.xyz),
        normal: transform_points(&turn, &map.normal),
        ground: transform_points(levelling, &map.ground),
        target: map.target.clone(),
    }
}

/// [`load_session`] without the levelling: the map in the reference frame, and the pose that
/// levels that frame when prep found it tilted (the reference's vertical for a registered
/// session, the session's own otherwise).
pub fn read_session(
    lake: &Lake,
    site: &SiteId,
    session: &SessionId,
    labels: bool,
) -> Result<(MapInput, Option<Pose>)> {
    let name = format!("{site}/{session}");
    let record = lake
        .session(site, session)?
        .ok_or_else(|| ModelError::Data(format!("{name}: no such session in the lake")))?;
    let up_of = |r: &lts_lake::SessionRecord| r.stage::<PrepStage>("prep").and_then(|p| p.level_up);
    let (pose, up): (Pose, Option<[f64; 3]>) = match record.stage::<RegisterStage>("register") {
        Some(r) if r.converged => {
            let reference = SessionId::new(&r.reference)
                .ok()
                .and_then(|id| lake.session(site, &id).ok().flatten());
            (r.pose(), reference.as_ref().and_then(up_of))
        }
        Some(_) => {
            return Err(ModelError::Data(format!(
                "{name}: its registration failed; register it again before using it"
            )));
        }
        None => {
            tracing::warn!("{name}: not registered; its own frame is used");
            (Pose::identity(), up_of(&record))
        }
    };
    let prepared = lake.read_prepared(site, session)?;
    if prepared.is_empty() {
        return Err(ModelError::Data(format!(
            "{name}: not prepared (run `lts prep --site {site}` first)"
        )));
    }
    let mut map = map_input(name.clone(), &prepared, &pose);
    if labels {
        let l = lake.read_labels(site, session, &[], None)?;
        if l.is_empty() {
            return Err(ModelError::Data(format!(
                "{name}: not labelled (run `lts label --site {site}` first)"
            )));
        }
        if l.len() != map.xyz.len() {
            return Err(ModelError::Data(format!(
                "{name}: {} labels for {} prepared points; the labels are stale (run `lts label --site {site}`)",
                l.len(),
                map.xyz.len()
            )));
        }
        map.target = Some(l.label);
    }
    Ok((map, up.map(lts_core::pose::levelling)))
}

/// A prepared map as the network reads it, moved by `pose` (into the reference frame): the
/// scored points (off-ground, not outliers) with their normals, and every `GROUND_STRIDE`-th
/// ground point. A session of the lake and a file given to `lts predict --input` go through
/// this one function.
pub fn map_input(name: String, prepared: &lts_core::PreparedMap, pose: &Pose) -> MapInput {
    let to_ref = |p: [f32; 3]| {
        let q = pose * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        [q.x as f32, q.y as f32, q.z as f32]
    };
    let rot = |n: [f32; 3]| {
        let v = pose.rotation * Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        [v.x as f32, v.y as f32, v.z as f32]
    };
    let kept = prepared.kept();
    MapInput {
        name,
        xyz: kept.iter().map(|&i| to_ref(prepared.xyz[i])).collect(),
        normal: kept.iter().map(|&i| rot(prepared.normal[i])).collect(),
        ground: (0..prepared.len())
            .filter(|&i| prepared.ground[i] && !prepared.outlier[i])
            .step_by(GROUND_STRIDE)
            .map(|i| to_ref(prepared.xyz[i]))
            .collect(),
        target: None,
    }
}

/// The sessions of a site that its latest labelling run labelled, in the run's order
/// (recording order), read from the labels table's commit info.
pub fn labelled_sessions(lake: &Lake, site: &SiteId) -> Result<Vec<SessionId>> {
    let commits = lake.label_commits()?;
    let last = commits
        .iter()
        .rev()
        .find(|(_, m)| m.get("lts.site").and_then(|v| v.as_str()) == Some(site.as_str()));
    let Some((_, meta)) = last else {
        return Ok(Vec::new());
    };
    let ids = meta
        .get("lts.sessions")
        .and_then(|v| v.as_array())
        .map(|a| {
            a.iter()
                .filter_map(|s| s.as_str())
                .filter_map(|s| SessionId::new(s).ok())
                .collect()
        })
        .unwrap_or_default();
    Ok(ids)
}
