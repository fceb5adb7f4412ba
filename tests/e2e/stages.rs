//! prep, register and label end to end on a simulated site: registration recovers the
//! simulator's offsets, the ground flag agrees with the truth, incremental labels equal a full
//! recompute bit for bit, and labels rank dynamic points above stable ones.

use std::collections::HashMap;

use crate::util::{Env, manifest_transforms, s, simulated_site, tiny_config, transform_error};
use lts_core::{SessionId, SiteId};
use lts_lake::stages::RegisterStage;

#[test]
fn prep_register_label_on_a_simulated_site() {
    let env = Env::new();
    let out = env.path("sim");
    env.ok(&[
        "simulate",
        "--out",
        s(&out),
        "--sessions",
        "4",
        "--seed",
        "11",
        "--config",
        s(&tiny_config()),
    ]);
    for id in ["s00", "s01", "s02"] {
        env.ok(&[
            "ingest",
            "--site",
            "lot",
            "--session",
            id,
            s(&out.join(format!("{id}.mcap"))),
        ]);
    }
    let one = env.fails(&["label", "--site", "lot"]);
    assert!(one.contains("at least two"), "{one}");
    env.ok(&["prep", "--site", "lot"]);
    let again = env.ok(&["prep", "--site", "lot"]);
    assert!(again.contains("3 sessions already prepared"), "{again}");
    env.ok(&["register", "--site", "lot"]);

    let lake = env.open_lake();
    let site = SiteId::new("lot").unwrap();
    let truth_t = manifest_transforms(&out);
    let check_registration = |lake: &lts_lake::Lake| {
        for r in lake.sessions(Some(&site)).unwrap() {
            let reg: RegisterStage = r.stage("register").unwrap();
            assert!(reg.converged, "{}", r.session);
            // The local frames share their origin, so reference_from_session = W_ref * W_s^-1.
            let want = truth_t["s00"] * truth_t[r.session.as_str()].try_inverse().unwrap();
            let (dt, angle) = transform_error(&reg.pose().to_homogeneous(), &want);
            eprintln!(
                "{}: registration error {:.4} m, {:.4} deg",
                r.session, dt, angle
            );
            assert!(
                dt < 0.03 && angle < 0.1,
                "{}: {dt} m {angle} deg",
                r.session
            );
        }
    };
    check_registration(&lake);

    // Ground flags against the truth: the ground class, and the 15 cm kerbs on it (a curb is
    // ground-side for a ground filter, as SemanticKITTI counts sidewalks).
    for id in ["s00", "s01"] {
        let session = SessionId::new(id).unwrap();
        let rec = lake.session(&site, &session).unwrap().unwrap();
        let prepared = lake.read_prepared(&site, &session).unwrap();
        let truth = lts_formats::ply::read_ply(&out.join(format!("{id}.truth.ply"))).unwrap();
        let class = &truth.scalar("class").unwrap().values;
        let mut by_pos: HashMap<[i64; 3], f64> = HashMap::new();
        for (p, c) in truth.xyz.iter().zip(class) {
            by_pos.insert(
                [
                    (p[0] * 1e3).round() as i64,
                    (p[1] * 1e3).round() as i64,
                    (p[2] * 1e3).round() as i64,
                ],
                *c,
            );
        }
        let frame = rec.local_frame();
        let (mut agree, mut n) = (0, 0);
        for (p, g) in prepared.xyz.iter().zip(&prepared.ground) {
            let w = frame.to_world(*p);
            let key = [
                (w[0] * 1e3).round() as i64,
                (w[1] * 1e3).round() as i64,
                (w[2] * 1e3).round() as i64,
            ];
            if let Some(c) = by_pos.get(&key) {
                n += 1;
                if (*c == 0.0 || *c == 6.0) == *g {
                    agree += 1;
                }
            }
        }
        let frac = agree as f64 / n as f64;
        eprintln!(
            "{id}: ground flag agrees with the truth on {:.2} % of {n} points",
            100.0 * frac
        );
        assert!(n as f64 > 0.95 * prepared.len() as f64);
        assert!(frac >= 0.98, "{frac}");
    }

    // Full labels of three sessions, then a fourth: incremental == full, bit for bit.
    let first = env.ok(&["label", "--site", "lot"]);
    assert!(first.contains("full labelling of 3 sessions"), "{first}");
    env.ok(&[
        "ingest",
        "--site",
        "lot",
        "--session",
        "s03",
        s(&out.join("s03.mcap")),
    ]);
    env.ok(&["prep", "--site", "lot"]);
    env.ok(&["register", "--site", "lot"]);
    let inc = env.ok(&["label", "--site", "lot"]);
    assert!(
        inc.contains("incremental labelling of 4 sessions") && inc.contains("added s03"),
        "{inc}"
    );
    let lake = env.open_lake();
    check_registration(&lake);
    let v_inc = lake.table_version(&lts_lake::schema::LABELS).unwrap();
    let full = env.ok(&["label", "--site", "lot", "--full"]);
    assert!(full.contains("full labelling of 4 sessions"), "{full}");
    let v_full = lake.table_version(&lts_lake::schema::LABELS).unwrap();
    assert_eq!(v_full, v_inc + 1);
    let ids: Vec<SessionId> = ["s00", "s01", "s02", "s03"]
        .iter()
        .map(|s| SessionId::new(*s).unwrap())
        .collect();
    for id in &ids {
        let a = lake.read_labels(&site, id, &ids, Some(v_inc)).unwrap();
        let b = lake.read_labels(&site, id, &ids, Some(v_full)).unwrap();
        assert_eq!(a.len(), b.len());
        assert!(!a.is_empty());
        let bits = |m: &lts_core::LabelMap| {
            m.label
                .iter()
                .zip(&m.max_d)
                .map(|(l, d)| (l.to_bits(), d.to_bits()))
                .collect::<Vec<_>>()
        };
        assert_eq!(
            bits(&a),
            bits(&b),
            "{id}: incremental labels differ from the full recompute"
        );
        assert_eq!(a.argmax, b.argmax);
        assert_eq!(a.n_sessions, b.n_sessions);
    }
    // The labels as they stood after three sessions are still readable (time travel).
    let commits = lake.label_commits().unwrap();
    assert_eq!(commits.len(), 4, "{commits:?}"); // table creation + 3 runs
    assert_eq!(
        commits[1].1["lts.sessions"],
        serde_json::json!(["s00", "s01", "s02"])
    );
    assert_eq!(commits[2].1["lts.mode"], "incremental");

    // The labels rank the simulator's dynamic points above its stable ones.
    let lab = env.path("s01.labels.ply");
    env.ok(&[
        "export",
        "--site",
        "lot",
        "--session",
        "s01",
        "--frame",
        "session",
        "--out",
        s(&lab),
    ]);
    let truth = out.join("s01.truth.ply");
    let ev = env.ok(&["eval", "--truth", s(&truth), "--pred", s(&lab), "--json"]);
    let ev: serde_json::Value = serde_json::from_str(&ev).unwrap();
    eprintln!("labels of s01 against the truth: {ev}");
    assert_eq!(ev["unmatched"], 0);
    assert!(ev["roc_auc"].as_f64().unwrap() > 0.85, "{ev}");
}

#[test]
fn registration_recovers_offsets_of_up_to_2_m_and_10_degrees() {
    let env = Env::new();
    let changes = serde_json::json!({"max_offset_yaw_deg": 10.0, "max_offset_translation_m": 2.0});
    let out = simulated_site(&env, changes, 5, 4);
    env.ok(&["prep", "--site", "lot"]);
    env.ok(&["register", "--site", "lot"]);
    let truth_t = manifest_transforms(&out);
    let lake = env.open_lake();
    let mut largest_yaw: f64 = 0.0;
    for r in lake.sessions(Some(&SiteId::new("lot").unwrap())).unwrap() {
        let reg: RegisterStage = r.stage("register").unwrap();
        let want = truth_t["s00"] * truth_t[r.session.as_str()].try_inverse().unwrap();
        largest_yaw = largest_yaw.max(want[(1, 0)].atan2(want[(0, 0)]).to_degrees().abs());
        let (dt, angle) = transform_error(&reg.pose().to_homogeneous(), &want);
        eprintln!(
            "{}: registration error {:.4} m, {:.4} deg",
            r.session, dt, angle
        );
        assert!(
            reg.converged && dt < 0.03 && angle < 0.1,
            "{}: {dt} m {angle} deg",
            r.session
        );
    }
    assert!(
        largest_yaw > 5.0,
        "the offsets were meant to be large: {largest_yaw} deg"
    );
}

/// Sessions already in a common frame: `--trust-poses` keeps their frames and records the
/// residual; a session in another frame fails the check, is recorded as failed with the reason
/// and what to try, and the others are labelled without it; registered without the flag, it
/// is found.
#[test]
fn trusted_frames_are_kept_and_a_session_that_fails_leaves_the_others_labelled() {
    let env = Env::new();
    let still = serde_json::json!({
        "max_offset_translation_m": 0.0,
        "max_offset_yaw_deg": 0.0,
        "max_offset_z_m": 0.0
    });
    let sim = crate::util::simulate_tiny(&env, still, 3, 9);
    crate::util::ingest_voxelised(&env, &sim, 0..3);
    // s02's points, 6 m and 30 degrees away, as a world-frame map of a fourth session.
    let lake = env.open_lake();
    let site = SiteId::new("lot").unwrap();
    let s02 = SessionId::new("s02").unwrap();
    let frame = lake.session(&site, &s02).unwrap().unwrap().local_frame();
    let moved = nalgebra::Isometry3::new(
        nalgebra::Vector3::new(6.0, -2.0, 0.3),
        nalgebra::Vector3::z() * 30f64.to_radians(),
    );
    let set = lts_core::PointSet {
        xyz: lake
            .read_points(&site, &s02, None)
            .unwrap()
            .xyz
            .iter()
            .map(|p| {
                let w = frame.to_world(*p);
                let q = moved * nalgebra::Point3::new(w[0], w[1], w[2]);
                [q.x, q.y, q.z]
            })
            .collect(),
        scalars: Vec::new(),
    };
    let ply = env.path("s03.ply");
    lts_formats::ply::write_ply(&ply, &set, &Default::default()).unwrap();
    env.ok(&["ingest", "--site", "lot", "--session", "s03", s(&ply)]);
    env.ok(&["prep", "--site", "lot"]);

    let out = env.ok(&["register", "--site", "lot", "--trust-poses"]);
    assert!(
        out.contains("lot/s03 not registered") && out.contains("without --trust-poses"),
        "{out}"
    );
    assert!(out.contains("3 of 4 sessions registered"), "{out}");
    let lake = env.open_lake();
    for id in ["s01", "s02"] {
        let rec = lake
            .session(&site, &SessionId::new(id).unwrap())
            .unwrap()
            .unwrap();
        let reg: RegisterStage = rec.stage("register").unwrap();
        assert_eq!(reg.method, "trusted");
        assert!(reg.converged && reg.inlier_ratio > 0.8, "{id}: {reg:?}");
        assert!(
            (reg.pose().to_homogeneous() - nalgebra::Matrix4::identity()).norm() == 0.0,
            "{id}: a trusted frame was moved"
        );
    }
    let failed: RegisterStage = lake
        .session(&site, &SessionId::new("s03").unwrap())
        .unwrap()
        .unwrap()
        .stage("register")
        .unwrap();
    assert!(!failed.converged && failed.reason.is_some(), "{failed:?}");
    let labels = env.ok(&["label", "--site", "lot"]);
    assert!(labels.contains("3 sessions"), "{labels}");

    // Registered as an independent frame, it is found (the global search), and labelled.
    let out = env.ok(&["register", "--site", "lot"]);
    assert!(!out.contains("not registered"), "{out}");
    let rec = env
        .open_lake()
        .session(&site, &SessionId::new("s03").unwrap())
        .unwrap()
        .unwrap();
    let reg: RegisterStage = rec.stage("register").unwrap();
    assert!(reg.converged, "{reg:?}");
    // reference_from_s03 undoes the move (in the site frame, whose origin both share).
    let to_local = |w: [f64; 3]| {
        let l = frame.to_local(w);
        nalgebra::Point3::new(f64::from(l[0]), f64::from(l[1]), f64::from(l[2]))
    };
    let probe = [frame.origin[0] + 20.0, frame.origin[1] + 15.0, 1.0];
    let q = moved * nalgebra::Point3::new(probe[0], probe[1], probe[2]);
    let back = reg.pose() * to_local([q.x, q.y, q.z]);
    let err = (back - to_local(probe)).norm();
    assert!(err < 0.03, "the moved session registered {err} m off");
    let labels = env.ok(&["label", "--site", "lot"]);
    assert!(labels.contains("4 sessions"), "{labels}");
}
