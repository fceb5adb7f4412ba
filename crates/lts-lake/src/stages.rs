//! What the catalog records about the stages done on a session (`sessions.stages`, JSON).

use lts_core::Pose;
use nalgebra::{Matrix4, Rotation3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use crate::sessions::SessionRecord;

/// `stages.prep`: the session was prepared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrepStage {
    /// When.
    pub done_at: String,
    /// The points version it was computed from (a replaced session needs preparing again).
    pub points_version: i64,
    /// The prepared table's version holding the result.
    pub prepared_version: i64,
    /// Ground points.
    pub ground_points: u64,
    /// Outliers.
    pub outliers: u64,
    /// The parameters asked for (JSON of the stage's parameter struct; unset ones are null).
    pub params: serde_json::Value,
    /// The session's density, which the unset parameters were chosen from (none in records
    /// written before it was kept).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub density: Option<lts_core::density::Density>,
    /// The parameters chosen from the data, by configuration key (`ground.csf.cloth_resolution_m`,
    /// `sor.k`).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub chosen: std::collections::BTreeMap<String, f64>,
    /// The ground's unit vertical in the session's frame, when that frame's z was tilted from
    /// it and prep worked on the session levelled (registration levels it too).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level_up: Option<[f64; 3]>,
}

/// `stages.register`: the session's transform to the site's reference session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisterStage {
    /// When.
    pub done_at: String,
    /// The reference session.
    pub reference: String,
    /// `reference_from_session`, 4x4 row-major, in the site's local frame.
    pub reference_from_session: [f64; 16],
    /// Fraction of points with a correspondence within the final distance.
    pub inlier_ratio: f64,
    /// RMSE of the inlier distances, metres.
    pub rmse_m: f64,
    /// Whether it converged and passed the fitness check; a failed one must not be used.
    pub converged: bool,
    /// The prepared version it was computed from.
    pub prepared_version: i64,
    /// How it was found (`icp`, `reference`, `trusted`: the session's own frame kept and only
    /// its residual measured, `failed`: nothing could be computed).
    pub method: String,
    /// Why it failed, and what to try, for a registration that is not usable.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Where ICP started (`initial`: the session's own frame; `global-search`: the global
    /// search's guess, for a session recorded in a frame of its own); none for the reference
    /// and trusted frames, and in records written before it was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start: Option<String>,
    /// The voxel sizes of ICP's levels, coarse to fine, metres, as chosen for the site (see
    /// `coarse_reach_deg`); empty where no ICP ran.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pyramid_m: Vec<f64>,
}

impl RegisterStage {
    /// The transform as a pose.
    pub fn pose(&self) -> Pose {
        let m = Matrix4::from_row_slice(&self.reference_from_session);
        let r = m.fixed_view::<3, 3>(0, 0).into_owned();
        // Written from a rotation, so orthonormal to rounding: no re-orthonormalisation needed.
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        Pose::from_parts(
            Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
            UnitQuaternion::new_normalize(q.into_inner()),
        )
    }

    /// The 16 numbers of a pose.
    pub fn matrix_of(p: &Pose) -> [f64; 16] {
        let m = p.to_homogeneous();
        let mut out = [0.0; 16];
        for r in 0..4 {
            for c in 0..4 {
                out[r * 4 + c] = m[(r, c)];
            }
        }
        out
    }
}

/// `stages.label`: the session's labels are in the labels table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelStage {
    /// When.
    pub done_at: String,
    /// The labels version after the run that last wrote them.
    pub labels_version: i64,
    /// The sessions the run used.
    pub sessions: Vec<String>,
    /// lambda.
    pub lambda: f64,
    /// Points labelled in this session.
    pub points: u64,
}

impl SessionRecord {
    /// A stage's record, if present and readable.
    pub fn stage<T: for<'de> Deserialize<'de>>(&self, name: &str) -> Option<T> {
        self.stages
            .get(name)
            .and_then(|v| serde_json::from_value(v.clone()).ok())
    }

    /// Sets a stage's record.
    pub fn set_stage<T: Serialize>(&mut self, name: &str, value: &T) {
        if let Ok(v) = serde_json::to_value(value) {
            self.stages.insert(name.to_owned(), v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transform_round_trip() {
        let p = Pose::new(
            nalgebra::Vector3::new(1.0, -2.0, 0.5),
            nalgebra::Vector3::z() * 0.3,
        );
        let s = RegisterStage {
            done_at: String::new(),
            reference: "a".into(),
            reference_from_session: RegisterStage::matrix_of(&p),
            inlier_ratio: 1.0,
            rmse_m: 0.0,
            converged: true,
            prepared_version: 0,
            method: "icp".into(),
            reason: None,
            start: None,
            pyramid_m: Vec::new(),
        };
        assert!((s.pose().to_homogeneous() - p.to_homogeneous()).norm() < 1e-12);
    }
}
