//! `lts simulate` end to end: recordings that `lts ingest` stores whole, truth files that match
//! them, and MCAP that the official Rerun tool decodes.

use std::process::Command;

use crate::util::{Env, assert_same_points, s, tiny_config};

fn manifest(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn simulated_mcap_sessions_ingest_with_the_manifest_counts() {
    let env = Env::new();
    let out = env.path("sim");
    let cfg = tiny_config();
    let cfg = s(&cfg);
    env.ok(&[
        "simulate",
        "--out",
        s(&out),
        "--sessions",
        "3",
        "--seed",
        "7",
        "--config",
        cfg,
    ]);
    let m = manifest(&out);
    let sessions = m["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), 3);
    for (k, sess) in sessions.iter().enumerate() {
        let id = sess["id"].as_str().unwrap();
        assert_eq!(id, format!("s{k:02}"));
        let rec = out.join(sess["recording"].as_str().unwrap());
        assert!(rec.extension().unwrap() == "mcap");
        assert!(out.join(format!("{id}.truth.ply")).exists());
        env.ok(&["ingest", "--site", "sim", "--session", id, s(&rec)]);
    }
    let lake = env.open_lake();
    let rows = lake.sessions(None).unwrap();
    assert_eq!(rows.len(), 3);
    for (row, sess) in rows.iter().zip(sessions) {
        assert_eq!(row.session.as_str(), sess["id"].as_str().unwrap());
        assert_eq!(row.num_points, sess["points"].as_u64().unwrap());
        assert_eq!(row.num_scans as u64, sess["scans"].as_u64().unwrap());
        assert_eq!(row.frame_id, "map");
        // Dates one month apart, as the manifest says.
        let want =
            chrono::DateTime::parse_from_rfc3339(sess["recorded_at"].as_str().unwrap()).unwrap();
        assert_eq!(row.recorded_at, want);
        // World-frame points equal the truth file's (same multiset, to float precision).
        let truth =
            lts_formats::ply::read_ply(&out.join(format!("{}.truth.ply", row.session))).unwrap();
        assert_eq!(truth.len() as u64, row.num_points);
        let map = lake.read_points(&row.site, &row.session, None).unwrap();
        let frame = row.local_frame();
        let got: Vec<[f64; 3]> = map.xyz.iter().map(|p| frame.to_world(*p)).collect();
        assert_same_points(&truth.xyz, &got, 1e-3);
    }
    // The site pictures are written.
    for img in ["site.png", "sessions_0_1.png"] {
        let bytes = std::fs::read(out.join(img)).unwrap();
        assert_eq!(&bytes[..4], b"\x89PNG");
    }
}

#[test]
fn same_seed_same_bytes() {
    let env = Env::new();
    let cfg = tiny_config();
    let cfg = s(&cfg);
    let (a, b) = (env.path("a"), env.path("b"));
    for d in [&a, &b] {
        env.ok(&[
            "simulate",
            "--out",
            s(d),
            "--sessions",
            "2",
            "--seed",
            "3",
            "--config",
            cfg,
        ]);
    }
    for f in [
        "s00.mcap",
        "s01.mcap",
        "s00.truth.ply",
        "manifest.json",
        "site.png",
    ] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn the_official_rerun_tool_decodes_the_simulated_mcap() {
    let version = Command::new("rerun").arg("--version").output();
    let Ok(version) = version else {
        eprintln!("skipping: no rerun binary (pip install rerun-sdk==0.36.3)");
        return;
    };
    let v = String::from_utf8_lossy(&version.stdout);
    if !v.contains("0.36.3") {
        eprintln!("skipping: rerun is {v}, not 0.36.3");
        return;
    }
    let env = Env::new();
    let out = env.path("sim");
    env.ok(&[
        "simulate",
        "--out",
        s(&out),
        "--sessions",
        "1",
        "--config",
        s(&tiny_config()),
    ]);
    let rrd = env.path("s00.rrd");
    let conv = Command::new("rerun")
        .args([
            "mcap",
            "convert",
            "-d",
            "ros2msg",
            "--disable-raw-fallback",
            "-o",
        ])
        .arg(&rrd)
        .arg(out.join("s00.mcap"))
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap();
    assert!(
        conv.status.success(),
        "{}",
        String::from_utf8_lossy(&conv.stderr)
    );
    let check = Command::new("rerun")
        .args(["mcap", "check"])
        .arg(out.join("s00.mcap"))
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stdout)
    );
    let verify = Command::new("rerun")
        .args(["rrd", "verify"])
        .arg(&rrd)
        .output()
        .unwrap();
    assert!(
        verify.status.success(),
        "{}",
        String::from_utf8_lossy(&verify.stderr)
    );
    let stats = Command::new("rerun")
        .args(["rrd", "stats"])
        .arg(&rrd)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&stats.stdout);
    assert!(
        text.contains("Points3D:positions"),
        "no decoded points: {text}"
    );
}

#[test]
fn the_street_generator_and_the_sensor_presets_are_reachable_from_the_command_line() {
    let env = Env::new();
    let out = env.path("street");
    let cfg = env.path("street.json");
    std::fs::write(
        &cfg,
        r#"{"generator": "street", "width_m": 40.0, "scan_spacing_m": 8.0}"#,
    )
    .unwrap();
    env.ok(&[
        "simulate",
        "--out",
        s(&out),
        "--sessions",
        "1",
        "--format",
        "ply",
        "--no-images",
        "--sensor",
        "vlp16",
        "--config",
        s(&cfg),
    ]);
    let m = manifest(&out);
    assert_eq!(m["generator"], "lts-sim/street");
    assert_eq!(m["config"]["lidar"]["beams"], 16);
    assert_eq!(m["width_m"], 40.0);
    let counts = &m["sessions"][0]["points_per_class"];
    assert!(counts["furniture"].as_u64().unwrap() > 0, "{counts}");
    assert!(counts["car"].as_u64().unwrap() > 0, "{counts}");
    // A street and a small lot at once is refused (by the argument parser, with its usage).
    let refused = env.lts(&["simulate", "--out", s(&out), "--street", "--small"]);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        err.contains("'--street' cannot be used with '--small'"),
        "{err}"
    );
}
