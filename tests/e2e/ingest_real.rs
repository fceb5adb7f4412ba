//! Ingest of the real recordings in `shared/data/real` (skipped when the folder is absent).

use std::path::Path;

use crate::util::{Env, assert_same_points, s};
use lts_core::{Aabb, SessionId, SiteId};

fn real(test: &str) -> Option<std::path::PathBuf> {
    lts_core::testdata::real_data_dir(test)
}

/// World-frame points of a stored session (f64), grouped by scan.
fn world_points(
    env: &Env,
    site: &str,
    session: &str,
) -> (Vec<[f64; 3]>, Vec<u32>, lts_lake::SessionRecord) {
    let lake = env.open_lake();
    let (site, session) = (SiteId::new(site).unwrap(), SessionId::new(session).unwrap());
    let rec = lake
        .session(&site, &session)
        .unwrap()
        .expect("session in catalog");
    let map = lake.read_points(&site, &session, None).unwrap();
    let frame = rec.local_frame();
    let pts = map.xyz.iter().map(|p| frame.to_world(*p)).collect();
    (pts, map.scan, rec)
}

#[test]
fn av2_mcap_world_points_equal_the_ply_sweeps_transformed() {
    let Some(dir) = real("av2_sweep_pair") else {
        return;
    };
    let dir = dir.join("av2_sweep_pair");
    let env = Env::new();
    env.ok(&[
        "ingest",
        "--site",
        "av2",
        "--session",
        "pair",
        s(&dir.join("sweep_pair.mcap")),
    ]);
    let (got, scans, rec) = world_points(&env, "av2", "pair");
    assert_eq!(rec.num_scans, 2);
    assert_eq!(rec.frame_id, "city");
    assert_eq!(rec.sensor_frame_id, "ego_vehicle");
    assert!(rec.has_intensity);
    let poses = lts_formats::kitti::read_kitti_poses(&dir.join("poses_city_from_ego.txt")).unwrap();
    let mut all_expected = Vec::new();
    for (k, name) in ["sweep0.ply", "sweep1.ply"].iter().enumerate() {
        let ply = lts_formats::ply::read_ply(&dir.join(name)).unwrap();
        let expected: Vec<[f64; 3]> = ply
            .xyz
            .iter()
            .map(|p| {
                let w = poses[k] * nalgebra::Point3::new(p[0], p[1], p[2]);
                [w.x, w.y, w.z]
            })
            .collect();
        let stored: Vec<[f64; 3]> = got
            .iter()
            .zip(&scans)
            .filter(|(_, sc)| **sc == k as u32)
            .map(|(p, _)| *p)
            .collect();
        assert_same_points(&expected, &stored, 1e-3);
        all_expected.extend(expected);
    }
    let bbox = Aabb::of(all_expected.iter().copied());
    for k in 0..3 {
        assert!((bbox.min[k] - rec.bbox.min[k]).abs() < 1e-6);
        assert!((bbox.max[k] - rec.bbox.max[k]).abs() < 1e-6);
    }
    // The pose table holds the city_from_ego poses (in the local frame).
    let lake = env.open_lake();
    let poses_rows = lake
        .read_poses(
            &SiteId::new("av2").unwrap(),
            &SessionId::new("pair").unwrap(),
            None,
        )
        .unwrap();
    assert_eq!(poses_rows.len(), 2);
    for (row, pose) in poses_rows.iter().zip(&poses) {
        let t = row.local_from_sensor.translation.vector;
        for k in 0..3 {
            assert!((t[k] + rec.origin[k] - pose.translation.vector[k]).abs() < 1e-6);
        }
        assert!(row.local_from_sensor.rotation.angle_to(&pose.rotation) < 1e-9);
    }
}

fn check_map_file(env: &Env, site: &str, session: &str, file: &Path) {
    env.ok(&["ingest", "--site", site, "--session", session, s(file)]);
    let (got, _, rec) = world_points(env, site, session);
    let set = match file.extension().and_then(|e| e.to_str()) {
        Some("ply") => lts_formats::ply::read_ply(file).unwrap(),
        Some("pcd") => lts_formats::pcd::read_pcd(file).unwrap().points,
        _ => unreachable!(),
    };
    // Every point but the drivers' no-return marks at (0, 0, 0) (a seventh of the Ouster PCD).
    let xyz: Vec<[f64; 3]> = set.xyz.iter().copied().filter(|p| *p != [0.0; 3]).collect();
    assert_eq!(rec.num_points as usize, xyz.len(), "{}", file.display());
    assert_eq!(got.len(), xyz.len());
    let bbox = Aabb::of(xyz.iter().copied());
    for k in 0..3 {
        assert!(
            (bbox.min[k] - rec.bbox.min[k]).abs() < 1e-9,
            "{}",
            file.display()
        );
        assert!(
            (bbox.max[k] - rec.bbox.max[k]).abs() < 1e-9,
            "{}",
            file.display()
        );
    }
    let stored = Aabb::of(got.iter().copied());
    for k in 0..3 {
        assert!((bbox.min[k] - stored.min[k]).abs() < 1e-3);
        assert!((bbox.max[k] - stored.max[k]).abs() < 1e-3);
    }
    eprintln!(
        "{}: {} points, {} without a return",
        file.display(),
        xyz.len(),
        set.len() - xyz.len()
    );
}

#[test]
fn every_ply_and_pcd_file_ingests_with_matching_counts_and_boxes() {
    let Some(dir) = real("every_ply_and_pcd_file") else {
        return;
    };
    let env = Env::new();
    let mut n = 0;
    for sub in [
        "pcd_binary_compressed",
        "small_gicp_pair",
        "semantickitti_frames",
        "av2_sweep_pair",
        "ouster_os1_128_street",
    ] {
        let mut files: Vec<_> = std::fs::read_dir(dir.join(sub))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("ply" | "pcd")))
            .collect();
        files.sort();
        for f in files {
            n += 1;
            check_map_file(&env, sub.replace('_', "-").as_str(), &format!("f{n}"), &f);
        }
    }
    assert!(n >= 14, "expected every sample file, saw {n}");
}

#[test]
fn kitti_scans_with_a_pose_file() {
    let Some(dir) = real("kitti_scans") else {
        return;
    };
    let dir = dir.join("kitti_hdl64_6scans");
    let env = Env::new();
    let mut files: Vec<_> = (0..6).map(|i| dir.join(format!("{i:06}.bin"))).collect();
    files.retain(|f| f.exists());
    // A pose file that moves the sensor 1 m along x per scan.
    let poses: String = (0..files.len())
        .map(|i| format!("1 0 0 {i} 0 1 0 0 0 0 1 0\n"))
        .collect();
    let pose_file = env.path("poses.txt");
    std::fs::write(&pose_file, poses).unwrap();
    let mut args = vec![
        "ingest",
        "--site",
        "kitti",
        "--session",
        "s0",
        "--poses",
        s(&pose_file),
    ];
    args.extend(files.iter().map(|f| s(f)));
    env.ok(&args);
    let (got, scans, rec) = world_points(&env, "kitti", "s0");
    let mut expected_total = 0;
    for (i, f) in files.iter().enumerate() {
        let scan = lts_formats::kitti::read_kitti_bin(f).unwrap();
        assert_eq!(scan.len() as u64, std::fs::metadata(f).unwrap().len() / 16);
        let stored = scans.iter().filter(|s| **s == i as u32).count();
        assert_eq!(stored, scan.len(), "scan {i}");
        expected_total += scan.len();
        let want = Aabb::of(scan.points.iter().map(|p| [p[0] + i as f64, p[1], p[2]]));
        let have = Aabb::of(
            got.iter()
                .zip(&scans)
                .filter(|(_, s)| **s == i as u32)
                .map(|(p, _)| *p),
        );
        for k in 0..3 {
            assert!((want.min[k] - have.min[k]).abs() < 1e-3);
            assert!((want.max[k] - have.max[k]).abs() < 1e-3);
        }
    }
    assert_eq!(rec.num_points as usize, expected_total);
    assert_eq!(rec.num_scans as usize, files.len());
}

#[test]
fn ouster_mcap_counts_match_the_frames() {
    let Some(dir) = real("ouster_mcap") else {
        return;
    };
    let dir = dir.join("ouster_os1_128_street");
    let env = Env::new();
    env.ok(&[
        "ingest",
        "--site",
        "street",
        "--session",
        "a",
        s(&dir.join("street.mcap")),
    ]);
    let (_, scans, rec) = world_points(&env, "street", "a");
    assert_eq!(rec.frame_id, "map");
    for k in 0..3 {
        let ply = lts_formats::ply::read_ply(&dir.join(format!("frame{k}.ply"))).unwrap();
        let stored = scans.iter().filter(|s| **s == k as u32).count();
        assert_eq!(stored, ply.len(), "frame {k}");
    }
}

#[test]
fn voxel_downsampling_keeps_one_point_per_voxel() {
    let Some(dir) = real("voxel") else { return };
    let f = dir.join("av2_sweep_pair/sweep_pair.mcap");
    let env = Env::new();
    env.ok(&[
        "ingest",
        "--site",
        "av2",
        "--session",
        "v",
        "--voxel",
        "0.5",
        s(&f),
    ]);
    let (got, _, rec) = world_points(&env, "av2", "v");
    assert!(rec.num_points < rec.num_input_points);
    assert_eq!(rec.voxel_m, Some(0.5));
    let frame = rec.local_frame();
    let mut cells = std::collections::HashSet::new();
    for p in &got {
        let l = frame.to_local(*p);
        let c = |v: f32| (v as f64 / 0.5).floor() as i64;
        assert!(
            cells.insert((c(l[0]), c(l[1]), c(l[2]))),
            "two points in one voxel"
        );
    }
}
