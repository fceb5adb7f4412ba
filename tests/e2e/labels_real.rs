//! Labels of a real recording: the two Argoverse 2 sweeps (0.1 s apart) ingested as two
//! sessions, prepared, registered and labelled by lts, against the per-point `dynamic` truth;
//! once as scans with their poses, once as a world-frame map (the sweeps moved into the city
//! frame and saved as PLY, as SLAM tools export maps), which must register at the identity.
//! Skipped when the real data folder is absent. Argoverse 2 data, CC BY-NC-SA 4.0.

use lts_core::{PointSet, ScalarKind, SessionId, SiteId};
use lts_lake::stages::RegisterStage;

use crate::util::{Env, s};
use lts_eval::RocCurve;
use lts_eval::matching::match_nearest;

#[test]
fn av2_sweep_labels_separate_moving_from_static_points() {
    let Some(dir) = lts_core::testdata::real_data_dir("av2_sweep_labels") else {
        return;
    };
    let (auc_all, auc_near) = av2_labels(&dir.join("av2_sweep_pair"), false);
    assert!(auc_all >= 0.87, "{auc_all}");
    assert!(auc_near >= 0.93, "{auc_near}");
}

#[test]
fn av2_sweeps_as_world_frame_maps_register_at_the_identity() {
    let Some(dir) = lts_core::testdata::real_data_dir("av2_world_frame") else {
        return;
    };
    let (auc_all, auc_near) = av2_labels(&dir.join("av2_sweep_pair"), true);
    assert!(auc_all >= 0.87, "{auc_all}");
    assert!(auc_near >= 0.93, "{auc_near}");
}

/// Ingests the pair (with `--poses`, or as world-frame PLYs), prepares, registers (checking a
/// world-frame pair stays within 2 cm and 0.1 degree of the identity at its points), labels,
/// and returns the labels' ROC AUC on sweep 0's off-ground points, all and within 20 m.
fn av2_labels(dir: &std::path::Path, world_frame: bool) -> (f64, f64) {
    let env = Env::new();
    let poses_text = std::fs::read_to_string(dir.join("poses_city_from_ego.txt")).unwrap();
    let lines: Vec<&str> = poses_text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .collect();
    assert_eq!(lines.len(), 2);
    let poses = lts_formats::kitti::read_kitti_poses(&dir.join("poses_city_from_ego.txt")).unwrap();
    for (k, line) in lines.iter().enumerate() {
        let pose_file = env.path(&format!("pose{k}.txt"));
        std::fs::write(&pose_file, format!("{line}\n")).unwrap();
        let ply = dir.join(format!("sweep{k}.ply"));
        let session = format!("t{k}");
        if world_frame {
            let sweep = lts_formats::ply::read_ply(&ply).unwrap();
            let world = PointSet {
                xyz: sweep
                    .xyz
                    .iter()
                    .map(|p| {
                        let w = poses[k] * nalgebra::Point3::new(p[0], p[1], p[2]);
                        [w.x, w.y, w.z]
                    })
                    .collect(),
                scalars: Vec::new(),
            };
            let out = env.path(&format!("world{k}.ply"));
            let opts = lts_formats::ply::PlyWriteOptions {
                xyz_kind: ScalarKind::F64,
                ..Default::default()
            };
            lts_formats::ply::write_ply(&out, &world, &opts).unwrap();
            env.ok(&["ingest", "--site", "av2", "--session", &session, s(&out)]);
        } else {
            env.ok(&[
                "ingest",
                "--site",
                "av2",
                "--session",
                &session,
                "--poses",
                s(&pose_file),
                s(&ply),
            ]);
        }
    }
    env.ok(&["prep", "--site", "av2"]);
    env.ok(&["register", "--site", "av2", "--reference", "t0"]);
    if world_frame {
        // Already aligned to within centimetres: the registration must stay there. Measured
        // where the points are (the frame's origin is kilometres away, where a rotation of a
        // hundredth of a degree is a translation of decimetres).
        let lake = env.open_lake();
        let site = SiteId::new("av2").unwrap();
        let rec = lake
            .session(&site, &SessionId::new("t1").unwrap())
            .unwrap()
            .unwrap();
        let reg: RegisterStage = rec.stage("register").unwrap();
        assert!(reg.converged, "{reg:?}");
        let c = rec.local_frame().to_local([
            (rec.bbox.min[0] + rec.bbox.max[0]) / 2.0,
            (rec.bbox.min[1] + rec.bbox.max[1]) / 2.0,
            (rec.bbox.min[2] + rec.bbox.max[2]) / 2.0,
        ]);
        let c = nalgebra::Point3::new(f64::from(c[0]), f64::from(c[1]), f64::from(c[2]));
        let t = reg.pose();
        let moved_m = (t * c - c).norm();
        let angle_deg = t.rotation.angle().to_degrees();
        eprintln!(
            "AV2 world-frame pair: registration moves the points' centre by {moved_m:.4} m, rotates by {angle_deg:.4} deg"
        );
        assert!(moved_m <= 0.02, "{moved_m} m");
        assert!(angle_deg <= 0.1, "{angle_deg} deg");
    }
    env.ok(&["label", "--site", "av2"]);
    let out = env.path("t0.ply");
    env.ok(&[
        "export",
        "--site",
        "av2",
        "--session",
        "t0",
        "--frame",
        "session",
        "--out",
        s(&out),
    ]);

    // Truth: sweep 0 in the city frame, with the CSV's columns in file order.
    let sweep = lts_formats::ply::read_ply(&dir.join("sweep0.ply")).unwrap();
    let truth_xyz: Vec<[f64; 3]> = sweep
        .xyz
        .iter()
        .map(|p| {
            let w = poses[0] * nalgebra::Point3::new(p[0], p[1], p[2]);
            [w.x, w.y, w.z]
        })
        .collect();
    let csv = std::fs::read_to_string(dir.join("sweep0_labels.csv")).unwrap();
    let mut rows = csv.lines();
    let header: Vec<&str> = rows.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| h.trim() == name).unwrap();
    let (cd, cg) = (col("dynamic"), col("is_ground"));
    let truth: Vec<(bool, bool)> = rows
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (f[cd].trim() == "1", f[cg].trim() == "1")
        })
        .collect();
    assert_eq!(truth.len(), truth_xyz.len());

    let labels = lts_formats::ply::read_ply(&out).unwrap();
    let score = &labels.scalar("scalar_stability").unwrap().values;
    let m = match_nearest(&truth_xyz, &labels.xyz, 0.01).unwrap();
    let sensor = poses[0].translation.vector;
    let (mut all_s, mut all_t, mut near_s, mut near_t) = (vec![], vec![], vec![], vec![]);
    let mut unmatched = 0;
    for (k, mm) in m.iter().enumerate() {
        let Some(i) = mm else {
            unmatched += 1;
            continue;
        };
        let (dynamic, ground) = truth[*i];
        if ground {
            continue;
        }
        all_s.push(score[k] as f32);
        all_t.push(dynamic);
        let p = truth_xyz[*i];
        if ((p[0] - sensor.x).powi(2) + (p[1] - sensor.y).powi(2)).sqrt() <= 20.0 {
            near_s.push(score[k] as f32);
            near_t.push(dynamic);
        }
    }
    let auc_all = RocCurve::new(&all_s, &all_t).unwrap().auc();
    let auc_near = RocCurve::new(&near_s, &near_t).unwrap().auc();
    eprintln!(
        "AV2 sweep 0: {} labelled points ({unmatched} unmatched); ROC AUC {auc_all:.4} on {} off-ground points, {auc_near:.4} on {} within 20 m",
        labels.len(),
        all_s.len(),
        near_s.len()
    );
    assert_eq!(unmatched, 0);
    (auc_all, auc_near)
}
