//! Labels of a real recording: the two Argoverse 2 sweeps (0.1 s apart) ingested as two
//! sessions, prepared, registered and labelled by lts, against the per-point `dynamic` truth.
//! Skipped when the real data folder is absent. Argoverse 2 data, CC BY-NC-SA 4.0.

use crate::util::{Env, s};
use lts_eval::RocCurve;
use lts_eval::matching::match_nearest;

#[test]
fn av2_sweep_labels_separate_moving_from_static_points() {
    let Some(dir) = lts_core::testdata::real_data_dir("av2_sweep_labels") else {
        return;
    };
    let dir = dir.join("av2_sweep_pair");
    let env = Env::new();
    let poses_text = std::fs::read_to_string(dir.join("poses_city_from_ego.txt")).unwrap();
    let lines: Vec<&str> = poses_text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .collect();
    assert_eq!(lines.len(), 2);
    for (k, line) in lines.iter().enumerate() {
        let pose_file = env.path(&format!("pose{k}.txt"));
        std::fs::write(&pose_file, format!("{line}\n")).unwrap();
        let ply = dir.join(format!("sweep{k}.ply"));
        env.ok(&[
            "ingest",
            "--site",
            "av2",
            "--session",
            &format!("t{k}"),
            "--poses",
            s(&pose_file),
            s(&ply),
        ]);
    }
    env.ok(&["prep", "--site", "av2"]);
    env.ok(&["register", "--site", "av2", "--reference", "t0"]);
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
    let poses = lts_formats::kitti::read_kitti_poses(&dir.join("poses_city_from_ego.txt")).unwrap();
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
    assert!(auc_all >= 0.87, "{auc_all}");
    assert!(auc_near >= 0.93, "{auc_near}");
}
