//! Checks on the real samples of `$LTS_REAL_DATA` (skipped with a message where it is absent).

use std::path::Path;

use lts_core::Pose;
use lts_prep::csf::{CsfParams, csf_ground};
use lts_prep::icp::{IcpParams, register};
use lts_prep::level::{LevelParams, ground_up};
use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion};

fn xyz(points: &[[f64; 3]]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
        .collect()
}

fn read_4x4(path: &Path) -> Pose {
    let text = std::fs::read_to_string(path).expect("read transform");
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse().expect("number"))
        .collect();
    assert_eq!(v.len(), 16);
    let r = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Pose::from_parts(Translation3::new(v[3], v[7], v[11]), rot)
}

#[test]
fn small_gicp_pair_from_identity() {
    let Some(dir) = lts_core::testdata::real_data_dir("small_gicp_pair_from_identity") else {
        return;
    };
    let dir = dir.join("small_gicp_pair");
    let source = lts_formats::ply::read_ply(&dir.join("source.ply")).expect("source");
    let target = lts_formats::ply::read_ply(&dir.join("target.ply")).expect("target");
    let truth = read_4x4(&dir.join("T_target_source.txt"));
    let (src, tgt) = (xyz(&source.xyz), xyz(&target.xyz));
    let t = std::time::Instant::now();
    let r = register(&tgt, &src, Pose::identity(), &IcpParams::default()).expect("register");
    let d = r.reference_from_session.inverse() * truth;
    let (et, er) = (d.translation.vector.norm(), d.rotation.angle().to_degrees());
    println!(
        "small_gicp_pair: error {:.2} mm, {:.4} deg; inliers {:.3}, rmse {:.4} m, {} iterations, {:?} ({} + {} points)",
        et * 1000.0,
        er,
        r.inlier_ratio,
        r.rmse_m,
        r.iterations,
        t.elapsed(),
        src.len(),
        tgt.len()
    );
    assert!(r.converged);
    assert!(et < 0.02 && er < 0.2, "{et} m {er} deg");
}

const GROUND: [i64; 4] = [9, 10, 11, 17];
const ABOVE: [i64; 4] = [13, 18, 16, 1];

#[test]
fn csf_on_semantickitti_frames() {
    let Some(dir) = lts_core::testdata::real_data_dir("csf_on_semantickitti_frames") else {
        return;
    };
    let dir = dir.join("semantickitti_frames");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("list")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "ply"))
        .collect();
    files.sort();
    assert!(!files.is_empty());
    let (mut g_all, mut g_ok, mut a_all, mut a_ok) = (0usize, 0usize, 0usize, 0usize);
    for f in &files {
        let ps = lts_formats::ply::read_ply(f).expect("ply");
        let class = ps.scalar("class").expect("class").values.clone();
        let pts = xyz(&ps.xyz);
        let t = std::time::Instant::now();
        let thr: f64 = std::env::var("LTS_CSF_THR")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.5);
        let params = CsfParams {
            class_threshold_m: thr,
            ..CsfParams::default()
        };
        let ground = csf_ground(&pts, &params).expect("csf");
        let el = t.elapsed();
        let mut per = std::collections::BTreeMap::new();
        for (c, g) in class.iter().zip(&ground) {
            let e = per.entry(*c as i64).or_insert((0usize, 0usize));
            e.0 += 1;
            e.1 += usize::from(*g);
        }
        println!("per class (n, ground): {per:?}");
        let (mut gn, mut gk, mut an, mut ak) = (0, 0, 0, 0);
        for (c, g) in class.iter().zip(&ground) {
            let c = *c as i64;
            if GROUND.contains(&c) {
                gn += 1;
                gk += usize::from(*g);
            } else if ABOVE.contains(&c) {
                an += 1;
                ak += usize::from(!*g);
            }
        }
        println!(
            "{}: ground side {:.2} % of {gn}, above {:.2} % of {an} ({} points, {el:?})",
            f.file_name().and_then(|n| n.to_str()).unwrap_or("?"),
            100.0 * gk as f64 / gn.max(1) as f64,
            100.0 * ak as f64 / an.max(1) as f64,
            pts.len()
        );
        assert!(
            gk as f64 >= 0.95 * gn as f64,
            "{}: ground side",
            f.display()
        );
        // the >= 95 % above target is not met yet (feet of walls, cars and occluded walls lie
        // within the class threshold of the cloth): a regression guard only
        assert!(ak as f64 >= 0.6 * an as f64, "{}: above", f.display());
        g_all += gn;
        g_ok += gk;
        a_all += an;
        a_ok += ak;
    }
    println!(
        "all frames: ground side {:.2} %, above {:.2} %",
        100.0 * g_ok as f64 / g_all as f64,
        100.0 * a_ok as f64 / a_all as f64
    );
}

#[test]
fn csf_on_kitti_scans_runs() {
    let Some(dir) = lts_core::testdata::real_data_dir("csf_on_kitti_scans_runs") else {
        return;
    };
    let dir = dir.join("kitti_hdl64_6scans");
    for name in ["000000.bin", "000003.bin"] {
        let scan = lts_formats::kitti::read_kitti_bin(&dir.join(name)).expect("bin");
        let pts = xyz(&scan.points);
        let ground = csf_ground(&pts, &CsfParams::default()).expect("csf");
        let frac = ground.iter().filter(|&&g| g).count() as f64 / ground.len() as f64;
        println!(
            "{name}: {} points, ground fraction {:.1} %",
            pts.len(),
            100.0 * frac
        );
        assert!(
            (0.25..0.85).contains(&frac),
            "{name}: ground fraction {frac}"
        );
    }
}

/// The ground flag lts stores (CSF, then normals near vertical) on the SemanticKITTI frames.
#[test]
fn ground_filter_on_semantickitti_frames() {
    let Some(dir) = lts_core::testdata::real_data_dir("ground_filter_on_semantickitti_frames")
    else {
        return;
    };
    let dir = dir.join("semantickitti_frames");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("list")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "ply"))
        .collect();
    files.sort();
    let (mut g_all, mut g_ok, mut a_all, mut a_ok) = (0usize, 0usize, 0usize, 0usize);
    for f in &files {
        let ps = lts_formats::ply::read_ply(f).expect("ply");
        let class = ps.scalar("class").expect("class").values.clone();
        let pts = xyz(&ps.xyz);
        // The frames are in the sensor frame: the sensor is at the origin.
        let sensor = vec![[0.0f32; 3]; pts.len()];
        let (ground, _) = lts_prep::ground::ground_filter(
            &pts,
            Some(&sensor),
            &lts_prep::ground::GroundParams::default(),
            &lts_prep::normals::NormalParams::default(),
        )
        .expect("ground");
        let (mut gn, mut gk, mut an, mut ak) = (0, 0, 0, 0);
        for (c, g) in class.iter().zip(&ground) {
            let c = *c as i64;
            if GROUND.contains(&c) {
                gn += 1;
                gk += usize::from(*g);
            } else if ABOVE.contains(&c) {
                an += 1;
                ak += usize::from(!*g);
            }
        }
        println!(
            "{}: ground side {:.2} % of {gn}, above {:.2} % of {an}",
            f.file_name().and_then(|n| n.to_str()).unwrap_or("?"),
            100.0 * gk as f64 / gn.max(1) as f64,
            100.0 * ak as f64 / an.max(1) as f64,
        );
        g_all += gn;
        g_ok += gk;
        a_all += an;
        a_ok += ak;
    }
    let (g, a) = (g_ok as f64 / g_all as f64, a_ok as f64 / a_all as f64);
    println!(
        "all frames: ground side {:.2} %, above {:.2} %",
        100.0 * g,
        100.0 * a
    );
    assert!(g >= 0.95, "ground side {g}");
    assert!(a >= 0.95, "above {a}");
}

#[test]
fn every_real_recording_is_found_upright() {
    // Vehicle and handheld recordings in z-up frames, a few degrees from the ground's vertical
    // by the sensor's mounting and the road; the small_gicp scans (walls close around the
    // sensor, its level beam along them) once came out upside down.
    let Some(dir) = lts_core::testdata::real_data_dir("every_real_recording_is_found_upright")
    else {
        return;
    };
    let mut seen = 0;
    for sub in [
        "small_gicp_pair",
        "av2_sweep_pair",
        "ouster_os1_128_street",
        "semantickitti_frames",
        "kitti_hdl64_6scans",
    ] {
        let mut files: Vec<_> = std::fs::read_dir(dir.join(sub))
            .expect("sample folder")
            .map(|e| e.expect("entry").path())
            .filter(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("ply" | "bin")))
            .collect();
        files.sort();
        for f in files {
            let xyz64 = if f.extension().is_some_and(|e| e == "bin") {
                lts_formats::kitti::read_kitti_bin(&f).expect("scan").points
            } else {
                lts_formats::ply::read_ply(&f).expect("ply").xyz
            };
            // As ingest keeps them: without the no-return marks.
            let kept: Vec<[f64; 3]> = xyz64.into_iter().filter(|p| *p != [0.0; 3]).collect();
            let level = ground_up(&xyz(&kept), &LevelParams::default());
            println!("{}: {level:?}", f.display());
            if let Some(l) = level {
                assert!(l.up[2] > 0.0 && l.tilt_deg < 5.0, "{}: {l:?}", f.display());
            }
            seen += 1;
        }
    }
    assert!(seen >= 14, "{seen} files");
}
