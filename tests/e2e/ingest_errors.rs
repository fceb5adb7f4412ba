//! Bad input gives a one-line error naming the file and the problem, a non-zero exit, no
//! panic, and a lake without a new table version.

use std::path::{Path, PathBuf};

use crate::util::{Env, s, versions};
use lts_core::Pose;
use lts_formats::mcap_ros2::{McapRos2Writer, Ros2Kind};
use lts_formats::ros2::msgs::{Header, PointCloud2, PointField, Ros2Message, Time};

/// A valid little recording: 3 clouds of 50 points with poses 1 m apart.
fn good_mcap(path: &Path, with_poses: bool) {
    let mut w = McapRos2Writer::create(path).unwrap();
    let cloud = w
        .add_channel("/lidar/points", Ros2Kind::PointCloud2)
        .unwrap();
    let pose = w.add_channel("/lidar/pose", Ros2Kind::PoseStamped).unwrap();
    for k in 0..3i64 {
        let stamp = 1_700_000_000_000_000_000 + k * 100_000_000;
        let pts: Vec<[f32; 3]> = (0..50).map(|i| [i as f32 * 0.1, 1.0, 0.5]).collect();
        if with_poses {
            let p = Pose::translation(k as f64, 0.0, 0.0);
            w.write_pose(pose, stamp, "map", &p).unwrap();
        }
        w.write_cloud(cloud, stamp, "velodyne", &pts, None).unwrap();
    }
    w.finish().unwrap();
}

/// An env whose lake already holds one session, so "unchanged" is a real check.
fn env_with_a_session() -> (Env, Vec<i64>) {
    let env = Env::new();
    let f = env.path("good.mcap");
    good_mcap(&f, true);
    env.ok(&["ingest", "--site", "lot", "--session", "good", s(&f)]);
    let v = versions(&env.open_lake());
    (env, v)
}

fn assert_refused(env: &Env, before: &[i64], file: &Path, must_say: &str) -> String {
    let line = env.fails(&["ingest", "--site", "lot", "--session", "bad", s(file)]);
    let name = file.file_name().unwrap().to_str().unwrap();
    assert!(line.contains(name), "error does not name the file: {line}");
    assert!(
        line.to_lowercase().contains(must_say),
        "error does not say {must_say:?}: {line}"
    );
    assert_eq!(versions(&env.open_lake()), before, "the lake changed");
    line
}

fn write(env: &Env, name: &str, bytes: &[u8]) -> PathBuf {
    let p = env.path(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn a_good_recording_ingests() {
    let (env, v) = env_with_a_session();
    assert!(
        v[..3].iter().all(|v| *v >= 1),
        "points, poses and sessions were committed: {v:?}"
    );
    let out = env.ok(&["sessions", "--site", "lot"]);
    assert!(out.contains("good") && out.contains("150"), "{out}");
}

#[test]
fn truncated_mcap() {
    let (env, before) = env_with_a_session();
    let bytes = std::fs::read(env.path("good.mcap")).unwrap();
    // Cut inside the data section (a cut that only loses the summary, after the data end
    // record, leaves every message readable and is ingested with a warning).
    let f = write(&env, "truncated.mcap", &bytes[..bytes.len() / 4]);
    eprintln!("{}", assert_refused(&env, &before, &f, ""));
}

#[test]
fn corrupt_mcap() {
    let (env, before) = env_with_a_session();
    let mut bytes = std::fs::read(env.path("good.mcap")).unwrap();
    let n = bytes.len();
    for b in &mut bytes[40..n - 40] {
        *b ^= 0x5a;
    }
    let f = write(&env, "corrupt.mcap", &bytes);
    eprintln!("{}", assert_refused(&env, &before, &f, ""));
}

#[test]
fn not_an_mcap_at_all() {
    let (env, before) = env_with_a_session();
    let f = write(&env, "garbage.mcap", b"this is not a recording\n");
    assert_refused(&env, &before, &f, "mcap");
}

#[test]
fn empty_file() {
    let (env, before) = env_with_a_session();
    for name in ["empty.mcap", "empty.pcd", "empty.ply", "empty.bin"] {
        let f = write(&env, name, b"");
        assert_refused(&env, &before, &f, "empty");
    }
}

#[test]
fn pcd_whose_header_lies_about_its_size() {
    let (env, before) = env_with_a_session();
    let mut bytes = b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1000000\nDATA binary\n".to_vec();
    bytes.extend_from_slice(&[0u8; 24]);
    let f = write(&env, "liar.pcd", &bytes);
    let line = assert_refused(&env, &before, &f, "1000000");
    eprintln!("{line}");
}

#[test]
fn pointcloud2_whose_fields_do_not_fit_point_step() {
    let (env, before) = env_with_a_session();
    let f = env.path("badfields.mcap");
    let mut w = McapRos2Writer::create(&f).unwrap();
    let cloud = w
        .add_channel("/lidar/points", Ros2Kind::PointCloud2)
        .unwrap();
    let pose = w.add_channel("/lidar/pose", Ros2Kind::PoseStamped).unwrap();
    let stamp = 1_700_000_000_000_000_000;
    w.write_pose(pose, stamp, "map", &Pose::identity()).unwrap();
    let msg = PointCloud2 {
        header: Header {
            stamp: Time::from_ns(stamp).unwrap(),
            frame_id: "velodyne".into(),
        },
        height: 1,
        width: 4,
        fields: vec![
            PointField::new("x", 0, PointField::FLOAT32),
            PointField::new("y", 4, PointField::FLOAT32),
            PointField::new("z", 8, PointField::FLOAT32),
            PointField::new("intensity", 14, PointField::FLOAT32),
        ],
        is_bigendian: false,
        point_step: 16,
        row_step: 64,
        data: vec![0u8; 64],
        is_dense: true,
    };
    w.write_raw(cloud, stamp, &msg.to_cdr()).unwrap();
    w.finish().unwrap();
    let line = assert_refused(&env, &before, &f, "point_step");
    assert!(line.contains("intensity"), "{line}");
}

#[test]
fn pose_topic_with_no_messages() {
    let (env, before) = env_with_a_session();
    let f = env.path("noposes.mcap");
    good_mcap(&f, false);
    let line = assert_refused(&env, &before, &f, "no messages");
    assert!(line.contains("/lidar/pose"), "{line}");
}

#[test]
fn kitti_scan_of_the_wrong_size() {
    let (env, before) = env_with_a_session();
    let f = write(&env, "000000.bin", &[0u8; 30]);
    assert_refused(&env, &before, &f, "16");
}

#[test]
fn unknown_format() {
    let (env, before) = env_with_a_session();
    let f = write(&env, "map.las", b"LASF");
    assert_refused(&env, &before, &f, "format");
}

#[test]
fn identifiers_that_would_escape_the_lake() {
    let (env, before) = env_with_a_session();
    let f = env.path("good.mcap");
    for (site, session) in [
        ("lot", "../x"),
        ("../x", "s"),
        ("a/b", "s"),
        ("lot", ".hidden"),
        ("lot", ""),
    ] {
        let line = env.fails(&["ingest", "--site", site, "--session", session, s(&f)]);
        assert!(line.contains("session") || line.contains("site"), "{line}");
        assert_eq!(versions(&env.open_lake()), before);
    }
    assert!(!env.dir.path().join("x").exists());
}

#[test]
fn several_cloud_topics_need_a_choice() {
    let (env, before) = env_with_a_session();
    let f = env.path("two.mcap");
    let mut w = McapRos2Writer::create(&f).unwrap();
    let a = w
        .add_channel("/front/points", Ros2Kind::PointCloud2)
        .unwrap();
    let b = w
        .add_channel("/rear/points", Ros2Kind::PointCloud2)
        .unwrap();
    let pose = w.add_channel("/pose", Ros2Kind::PoseStamped).unwrap();
    let stamp = 1_700_000_000_000_000_000;
    w.write_pose(pose, stamp, "map", &Pose::identity()).unwrap();
    w.write_cloud(a, stamp, "front", &[[1.0, 2.0, 3.0]], None)
        .unwrap();
    w.write_cloud(b, stamp, "rear", &[[4.0, 5.0, 6.0], [1.0, 1.0, 1.0]], None)
        .unwrap();
    w.finish().unwrap();
    let line = assert_refused(&env, &before, &f, "--cloud-topic");
    assert!(
        line.contains("/front/points") && line.contains("/rear/points"),
        "{line}"
    );
    env.ok(&[
        "ingest",
        "--site",
        "lot",
        "--session",
        "rear",
        "--cloud-topic",
        "/rear/points",
        s(&f),
    ]);
    let lake = env.open_lake();
    let rec = lake
        .session(&"lot".parse().unwrap(), &"rear".parse().unwrap())
        .unwrap()
        .unwrap();
    assert_eq!(rec.num_points, 2);
}

#[test]
fn clouds_without_a_usable_pose_are_reported_not_dropped_silently() {
    let (env, _) = env_with_a_session();
    let f = env.path("late.mcap");
    let mut w = McapRos2Writer::create(&f).unwrap();
    let cloud = w
        .add_channel("/lidar/points", Ros2Kind::PointCloud2)
        .unwrap();
    let pose = w.add_channel("/lidar/pose", Ros2Kind::PoseStamped).unwrap();
    let t0 = 1_700_000_000_000_000_000i64;
    w.write_pose(pose, t0, "map", &Pose::identity()).unwrap();
    w.write_pose(
        pose,
        t0 + 200_000_000,
        "map",
        &Pose::translation(2.0, 0.0, 0.0),
    )
    .unwrap();
    // Bracketed (interpolated), then 10 s after the last pose (no usable pose).
    w.write_cloud(
        cloud,
        t0 + 100_000_000,
        "velodyne",
        &[[0.5, 0.0, 0.0]],
        None,
    )
    .unwrap();
    w.write_cloud(
        cloud,
        t0 + 10_000_000_000,
        "velodyne",
        &[[0.5, 0.0, 0.0]],
        None,
    )
    .unwrap();
    w.finish().unwrap();
    let out = env.ok(&["ingest", "--site", "lot", "--session", "late", s(&f)]);
    assert!(out.contains("1 clouds skipped"), "{out}");
    let lake = env.open_lake();
    let (site, session) = ("lot".parse().unwrap(), "late".parse().unwrap());
    let rec = lake.session(&site, &session).unwrap().unwrap();
    assert_eq!(rec.skipped.len(), 1);
    assert_eq!(rec.num_scans, 1);
    // The interpolated pose (x = 1 m) put the point at x = 1.5 m.
    let m = lake.read_points(&site, &session, None).unwrap();
    let w = rec.local_frame().to_world(m.xyz[0]);
    assert!((w[0] - 1.5).abs() < 1e-6, "{w:?}");
}
