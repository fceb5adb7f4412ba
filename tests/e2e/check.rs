//! `lts check`: what lts sees in a recording before ingesting it, with warnings for what usually
//! goes wrong; and, for a site, each session's overlap and registration residual.

use std::path::Path;

use lts_core::{PointSet, Pose};
use lts_formats::mcap_ros2::{McapRos2Writer, Ros2Kind};
use lts_formats::pcd::{PcdEncoding, write_pcd};

use crate::util::{Env, ingest_prepare, s, simulate_tiny};

#[test]
fn check_summarises_every_real_recording() {
    let Some(dir) = lts_core::testdata::real_data_dir("check_real") else {
        return;
    };
    let env = Env::new();
    let mut files = Vec::new();
    let mut stack = vec![dir];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if matches!(
                p.extension().and_then(|x| x.to_str()),
                Some("mcap" | "pcd" | "ply" | "bin")
            ) {
                files.push(p);
            }
        }
    }
    assert!(files.len() >= 10, "{files:?}");
    for f in &files {
        let out = env.ok(&["check", s(f)]);
        assert!(
            out.contains(" points") && out.contains("box x"),
            "{}:\n{out}",
            f.display()
        );
        if f.extension().and_then(|x| x.to_str()) == Some("mcap") {
            assert!(
                out.contains("topic ") && out.contains("clouds with a pose"),
                "{out}"
            );
        }
    }
    let json = env.ok(&["check", "--json", s(&files[0])]);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert!(v[0]["points"].as_u64().unwrap() > 1000, "{json}");
}

#[test]
fn check_warns_of_a_zero_viewpoint_on_a_map_and_of_unposed_clouds() {
    let env = Env::new();
    // A map of a 400 x 300 m area 2 km from the origin, saved with VIEWPOINT 0 0 0.
    let map = PointSet {
        xyz: (0..40_000)
            .map(|i| {
                let (a, b) = ((i % 200) as f64, (i / 200) as f64);
                [2000.0 + a * 2.0, 1000.0 + b * 1.5, (a * 0.1).sin()]
            })
            .collect(),
        scalars: Vec::new(),
    };
    let pcd = env.path("map.pcd");
    write_pcd(&pcd, &map, PcdEncoding::Binary).unwrap();
    let out = env.ok(&["check", s(&pcd)]);
    assert!(
        out.contains("WARNING VIEWPOINT is zero on what looks like a map"),
        "{out}"
    );

    // Three clouds, the last 10 s after the last pose; and the poses all the identity.
    let mcap = env.path("late.mcap");
    write_mcap(&mcap, &[Pose::identity(), Pose::identity()]);
    let out = env.ok(&["check", s(&mcap)]);
    assert!(out.contains("2 of 3 clouds with a pose"), "{out}");
    assert!(
        out.contains("WARNING 1 of 3 clouds have no usable pose"),
        "{out}"
    );
    assert!(out.contains("without a pose: cloud 2: no pose"), "{out}");
    assert!(
        out.contains("WARNING every one of the 2 poses is the identity"),
        "{out}"
    );
    // With moving poses, no identity warning.
    let moving = env.path("moving.mcap");
    write_mcap(
        &moving,
        &[Pose::identity(), Pose::translation(2.0, 0.0, 0.0)],
    );
    let out = env.ok(&["check", s(&moving)]);
    assert!(!out.contains("is the identity"), "{out}");
    // A file that cannot be read is named, and the others are still checked.
    let bad = env.path("bad.pcd");
    std::fs::write(&bad, b"not a pcd").unwrap();
    let out = env.lts(&["check", s(&moving), s(&bad)]);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(!out.status.success());
    assert!(stdout.contains("moving.mcap"), "{stdout}");
    assert!(stderr.contains("bad.pcd"), "{stderr}");
}

/// Clouds at 0, 0.1 and 10 s; poses (in `map`) at 0 and 0.2 s.
fn write_mcap(path: &Path, poses: &[Pose; 2]) {
    let mut w = McapRos2Writer::create(path).unwrap();
    let cloud = w
        .add_channel("/lidar/points", Ros2Kind::PointCloud2)
        .unwrap();
    let pose = w.add_channel("/lidar/pose", Ros2Kind::PoseStamped).unwrap();
    let t0 = 1_700_000_000_000_000_000i64;
    w.write_pose(pose, t0, "map", &poses[0]).unwrap();
    w.write_pose(pose, t0 + 200_000_000, "map", &poses[1])
        .unwrap();
    let pts: Vec<[f32; 3]> = (0..50).map(|i| [i as f32 * 0.1, 1.0, 0.5]).collect();
    for dt in [0, 100_000_000, 10_000_000_000] {
        w.write_cloud(cloud, t0 + dt, "velodyne", &pts, None)
            .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn check_of_a_site_gives_overlap_and_residual() {
    let env = Env::new();
    let sim = simulate_tiny(&env, serde_json::json!({}), 2, 3);
    ingest_prepare(&env, &sim, 0..2);
    let out = env.ok(&["check", "--site", "lot"]);
    assert!(
        out.contains("lot/s00: ") && out.contains("-> s00 (reference)"),
        "{out}"
    );
    assert!(
        out.contains("lot/s01: ") && out.contains("(icp): overlap"),
        "{out}"
    );
    let json = env.ok(&["check", "--site", "lot", "--json"]);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert!(v[1]["overlap"].as_f64().unwrap() > 0.5, "{json}");
    assert_eq!(v[1]["registered"], true);
    // What prep measured and chose, as recorded with its stage.
    let spacing = v[1]["spacing_m"].as_f64().unwrap();
    assert!(spacing > 0.0 && spacing < 0.2, "{json}");
    assert!(
        out.contains(&format!("spacing {:.1} cm", spacing * 100.0)),
        "{out}"
    );
    let k = v[1]["chosen"]["sor.k"].as_f64().unwrap();
    assert!((8.0..=20.0).contains(&k), "{json}");
    assert!(
        v[1]["chosen"]["ground.csf.cloth_resolution_m"]
            .as_f64()
            .unwrap()
            >= 0.5
    );
}
