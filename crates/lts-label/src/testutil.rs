//! Test clouds.

pub use crate::bench::Rng;

/// Points on a few planes and a pole (a 10 m site), with `noise` metres of jitter.
pub fn surface_cloud(n: usize, seed: u64, noise: f32) -> Vec<[f32; 3]> {
    let mut r = Rng::new(seed);
    (0..n)
        .map(|i| {
            let (a, b) = (r.range(0.0, 10.0), r.range(0.0, 6.0));
            let p = match i % 4 {
                0 => [a, 0.0, b],           // facade
                1 => [0.0, a, b],           // facade
                2 => [a, b, 3.0 + 0.1 * a], // sloped roof
                _ => {
                    let t = a * 0.6283;
                    [5.0 + 0.15 * t.cos(), 5.0 + 0.15 * t.sin(), b] // pole
                }
            };
            [
                p[0] + r.noise(noise),
                p[1] + r.noise(noise),
                p[2] + r.noise(noise),
            ]
        })
        .collect()
}

use lts_core::{Pose, PreparedMap, SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::stages::{PrepStage, RegisterStage};

/// Adds session `k` of `site` to `lake`: a few facades, a roof and a pole, a car that moves from
/// session to session and some ground, repeated at every offset of `copies` (x, y metres: a
/// larger site of the same density); prepared (ground below 5 cm) and registered (identity).
pub fn add_session(lake: &Lake, site: &SiteId, k: usize, copies: &[[f32; 2]]) -> SessionId {
    let session = SessionId::new(format!("s{k:02}")).expect("session id");
    let mut one = surface_cloud(3000, 100 + k as u64, 0.01);
    let car_x = 2.0 + 1.5 * k as f32;
    one.extend((0..300).map(|i| {
        let (u, v) = ((i % 20) as f32 / 20.0, (i / 20) as f32 / 15.0);
        [car_x + 1.8 * u, 3.0 + 0.05 * v, 0.2 + 1.3 * v]
    }));
    one.extend((0..400).map(|i| [(i % 20) as f32 * 0.5, (i / 20) as f32 * 0.5, 0.0]));
    let xyz: Vec<[f32; 3]> = copies
        .iter()
        .flat_map(|o| one.iter().map(move |p| [p[0] + o[0], p[1] + o[1], p[2]]))
        .collect();
    let n = xyz.len();
    lts_lake::testing::commit_points_session(
        lake,
        site,
        &session,
        xyz.clone(),
        k as i64,
        [5.0, 3.0, 1.8],
        false,
    )
    .expect("session");
    let prepared = PreparedMap {
        ground: xyz.iter().map(|p| p[2] < 0.05).collect(),
        outlier: vec![false; n],
        normal: vec![[0.0, 0.0, 1.0]; n],
        xyz,
    };
    let version = lake
        .write_prepared(site, &session, &prepared)
        .expect("prepared");
    lake.update_sessions(site, std::slice::from_ref(&session), |r| {
        r.set_stage(
            "prep",
            &PrepStage {
                done_at: String::new(),
                points_version: r.points_version,
                prepared_version: version,
                ground_points: 0,
                outliers: 0,
                params: serde_json::Value::Null,
                density: lts_core::density::Density::of(&prepared.xyz),
                chosen: Default::default(),
                level_up: None,
            },
        );
        r.set_stage(
            "register",
            &RegisterStage {
                done_at: String::new(),
                reference: "s00".into(),
                reference_from_session: RegisterStage::matrix_of(&Pose::identity()),
                inlier_ratio: 1.0,
                rmse_m: 0.0,
                converged: true,
                prepared_version: version,
                method: "reference".into(),
                reason: None,
                start: None,
                pyramid_m: Vec::new(),
            },
        );
    })
    .expect("stages");
    session
}

/// Every session's labels at `version`, as bits (xyz, label, max_d, argmax, n_sessions).
pub fn bits(lake: &Lake, site: &SiteId, ids: &[SessionId], version: i64) -> Vec<Vec<u32>> {
    ids.iter()
        .map(|id| {
            map_bits(
                &lake
                    .read_labels(site, id, ids, Some(version))
                    .expect("labels"),
            )
        })
        .collect()
}

/// One session's labels as bits (xyz, label, max_d, argmax, n_sessions).
pub fn map_bits(m: &lts_core::LabelMap) -> Vec<u32> {
    let mut b: Vec<u32> = m.xyz.iter().flatten().map(|v| v.to_bits()).collect();
    b.extend(m.label.iter().chain(&m.max_d).map(|v| v.to_bits()));
    b.extend(m.argmax.iter().map(|v| *v as u32));
    b.extend(m.n_sessions.iter().map(|v| *v as u32));
    b
}
