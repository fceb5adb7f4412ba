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
    let prepped = env.ok(&["prep", "--site", "lot"]);
    assert_eq!(prepped.matches("(from the data)").count(), 3, "{prepped}");
    let again = env.ok(&["prep", "--site", "lot"]);
    assert!(again.contains("3 sessions already prepared"), "{again}");
    // One session asked for is prepared again; the others were not looked at.
    let single = env.ok(&["prep", "--site", "lot", "--session", "s01"]);
    assert!(
        single.contains("prepared lot/s01") && !single.contains("already prepared"),
        "{single}"
    );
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
    // The parameters prep chose follow each session's recorded spacing, and the labels' decay
    // the reference session's.
    let lake = env.open_lake();
    for r in lake.sessions(Some(&site)).unwrap() {
        let prep: lts_lake::stages::PrepStage = r.stage("prep").unwrap();
        let d = prep.density.expect("a density");
        assert!(d.spacing_m > 0.0 && d.spacing_m < 0.2, "{d:?}");
        let cloth = lts_prep::derived::cloth_resolution_for(Some(&d));
        let k = lts_prep::derived::sor_k_for(Some(&d)) as f64;
        assert_eq!(
            prep.chosen[lts_prep::derived::CLOTH_KEY],
            cloth,
            "{}",
            r.session
        );
        assert_eq!(
            prep.chosen[lts_prep::derived::SOR_K_KEY],
            k,
            "{}",
            r.session
        );
        let label: lts_lake::stages::LabelStage = r.stage("label").unwrap();
        if r.session.as_str() == "s00" {
            let want = lts_label::decay::lambda_for_spacing(d.spacing_m as f32);
            assert_eq!(label.lambda, f64::from(want));
            assert!(first.contains("from the spacing of s00"), "{first}");
        }
    }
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

/// Sessions of independent SLAM runs: the same simulated maps, three of them turned by 90, 137
/// and 179 degrees and moved 40-80 m (and a metre or two in height), register as well as with
/// their small offsets (within 3 cm at their points and 0.1 degree of the small-offset
/// registration moved along) and give the same labels (ROC AUC within 0.005).
#[test]
fn sessions_in_independent_frames_register_as_small_offsets_do() {
    let moves = [
        (90.0f64, [40.0, -25.0, 1.0]),
        (137.0, [-55.0, 35.0, -1.5]),
        (179.0, [60.0, 50.0, 2.0]),
    ];
    let pose = |k: usize| -> nalgebra::Isometry3<f64> {
        if k == 0 {
            return nalgebra::Isometry3::identity();
        }
        let (yaw, t) = moves[k - 1];
        nalgebra::Isometry3::new(
            nalgebra::Vector3::new(t[0], t[1], t[2]),
            nalgebra::Vector3::z() * yaw.to_radians(),
        )
    };
    let names = moves.map(|(yaw, _)| format!("turned {yaw} deg"));
    register_as_small_offsets(&pose, &names);
}

/// Frames whose z is not up (a LiDAR-only odometry's map in its first scan's frame, a handheld
/// run without gravity): the same maps tilted by 8-35 degrees about axes in the plane, on top of
/// the turns and moves above, the reference tilted too, register as well as with their small
/// offsets and give the same labels: prep finds each frame's tilt from its ground and levels it
/// for the ground filter and the global search.
#[test]
fn sessions_in_tilted_frames_register_as_small_offsets_do() {
    let moves = [
        (0.0f64, 12.0, [1.0, 0.3, 0.0], [0.0, 0.0, 0.0]),
        (90.0, 20.0, [1.0, 0.0, 0.0], [40.0, -25.0, 1.0]),
        (137.0, 35.0, [1.0, 1.0, 0.0], [-55.0, 35.0, -1.5]),
        (179.0, 8.0, [0.0, 1.0, 0.0], [60.0, 50.0, 2.0]),
    ];
    let pose = |k: usize| -> nalgebra::Isometry3<f64> {
        let (yaw, tilt, axis, t) = moves[k];
        let tilt = nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Unit::new_normalize(nalgebra::Vector3::new(axis[0], axis[1], axis[2])),
            f64::to_radians(tilt),
        );
        let yaw = nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::z_axis(),
            f64::to_radians(yaw),
        );
        nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(t[0], t[1], t[2]), tilt * yaw)
    };
    let names = [1, 2, 3].map(|k| {
        let (yaw, tilt, _, _) = moves[k];
        format!("turned {yaw} deg and tilted {tilt} deg")
    });
    let turned = register_as_small_offsets(&pose, &names);
    // Each frame's tilt was found and recorded, and `lts check` says so.
    let site = SiteId::new("lot").unwrap();
    let lake = turned.open_lake();
    for (k, (_, tilt, _, _)) in moves.iter().enumerate() {
        let id = SessionId::new(format!("s{k:02}")).unwrap();
        let prep: lts_lake::stages::PrepStage = lake
            .session(&site, &id)
            .unwrap()
            .unwrap()
            .stage("prep")
            .unwrap();
        let up = prep.level_up.expect("a tilted frame is levelled");
        let found = up[2].acos().to_degrees();
        assert!(
            (found - tilt).abs() < 0.2,
            "{id}: found {found}, tilted {tilt}"
        );
    }
    let check = turned.ok(&["check", "--site", "lot"]);
    assert!(check.contains("frame tilted 35.0 deg"), "{check}");
    // The network reads each session in the reference's frame levelled, as it learnt upright
    // submaps: the ground of the map it is given is level, and 12 degrees off without that.
    let ground_tilt_deg = |ground: &[[f32; 3]]| -> f64 {
        let n = ground.len() as f64;
        let mean = ground.iter().fold(nalgebra::Vector3::zeros(), |m, p| {
            m + nalgebra::Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])) / n
        });
        let cov = ground.iter().fold(nalgebra::Matrix3::zeros(), |c, p| {
            let d =
                nalgebra::Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])) - mean;
            c + d * d.transpose()
        });
        let eig = cov.symmetric_eigen();
        let k = eig.eigenvalues.imin();
        eig.eigenvectors
            .column(k)
            .z
            .abs()
            .clamp(0.0, 1.0)
            .acos()
            .to_degrees()
    };
    for id in ["s00", "s02"] {
        let id = SessionId::new(id).unwrap();
        let map = lts_model::dataset::load_session(&lake, &site, &id, true).unwrap();
        let (as_read, levelling) =
            lts_model::dataset::read_session(&lake, &site, &id, true).unwrap();
        assert!(levelling.is_some(), "{id}");
        let (level, off) = (
            ground_tilt_deg(&map.ground),
            ground_tilt_deg(&as_read.ground),
        );
        assert!(
            level < 0.3 && (off - 12.0).abs() < 0.3,
            "{id}: {level} levelled, {off} as read"
        );
        assert_eq!(map.target, as_read.target);
    }
}

/// Simulates four sessions, ingests them as they are and moved by `pose(k)` (into two lakes),
/// prepares, registers and labels both, and checks that each moved session's registration
/// (named by `names[k - 1]`) is the small-offset one moved along, and its labels' ROC AUC the
/// same; returns the moved sessions' environment.
fn register_as_small_offsets(
    pose: &dyn Fn(usize) -> nalgebra::Isometry3<f64>,
    names: &[String; 3],
) -> Env {
    let small = Env::new();
    let sim = small.path("sim");
    let cfg = small.path("config.json");
    std::fs::copy(tiny_config(), &cfg).unwrap();
    small.ok(&[
        "simulate",
        "--out",
        s(&sim),
        "--sessions",
        "4",
        "--seed",
        "6",
        "--config",
        s(&cfg),
        "--format",
        "ply",
        "--no-images",
    ]);
    let turned = Env::new();
    let moved_ply = |src: &std::path::Path, dst: &std::path::Path, m: &nalgebra::Isometry3<f64>| {
        let mut set = lts_formats::ply::read_ply(src).unwrap();
        for p in &mut set.xyz {
            let q = m * nalgebra::Point3::new(p[0], p[1], p[2]);
            *p = [q.x, q.y, q.z];
        }
        let opts = lts_formats::ply::PlyWriteOptions {
            xyz_kind: lts_core::ScalarKind::F64,
            ..Default::default()
        };
        lts_formats::ply::write_ply(dst, &set, &opts).unwrap();
    };
    for k in 0..4 {
        let id = format!("s{k:02}");
        let map = sim.join(format!("{id}.ply"));
        small.ok(&["ingest", "--site", "lot", "--session", &id, s(&map)]);
        let far = turned.path(&format!("{id}.ply"));
        moved_ply(&map, &far, &pose(k));
        moved_ply(
            &sim.join(format!("{id}.truth.ply")),
            &turned.path(&format!("{id}.truth.ply")),
            &pose(k),
        );
        turned.ok(&["ingest", "--site", "lot", "--session", &id, s(&far)]);
    }
    for env in [&small, &turned] {
        env.ok(&["prep", "--site", "lot"]);
        let out = env.ok(&["register", "--site", "lot"]);
        assert!(!out.contains("not registered"), "{out}");
        env.ok(&["label", "--site", "lot"]);
    }
    let check = turned.ok(&["check", "--site", "lot"]);
    assert!(
        check.contains("lot/s02: ") && check.contains("(icp from the global search): overlap"),
        "{check}"
    );
    let site = SiteId::new("lot").unwrap();
    let (a, b) = (small.open_lake(), turned.open_lake());
    for k in 1..4 {
        let id = SessionId::new(format!("s{k:02}")).unwrap();
        let reg = |lake: &lts_lake::Lake| -> (RegisterStage, lts_core::LocalFrame) {
            let r = lake.session(&site, &id).unwrap().unwrap();
            (r.stage("register").unwrap(), r.local_frame())
        };
        let ((ra, fa), (rb, fb)) = (reg(&a), reg(&b));
        assert!(rb.converged, "{id}: {rb:?}");
        // The small offsets start ICP from the recorded frame; the turned sessions from the
        // global search's guess (their own frames lay nothing on the reference), and the
        // catalog says so, with the levels ICP ran.
        assert_eq!(ra.start.as_deref(), Some("initial"), "{id}: {ra:?}");
        assert_eq!(rb.start.as_deref(), Some("global-search"), "{id}: {rb:?}");
        assert_eq!(rb.pyramid_m, [1.0, 0.5, 0.25, 0.1], "{id}: {rb:?}");
        // Where the session's points are, in world coordinates of the small-offset frame.
        let pts = a.read_points(&site, &id, None).unwrap();
        let n = pts.len() as f64;
        let c = pts.xyz.iter().fold([0.0f64; 3], |s, p| {
            let w = fa.to_world(*p);
            [s[0] + w[0] / n, s[1] + w[1] / n, s[2] + w[2] / n]
        });
        // Small-offset registration, in world terms: world_from_local * T * local_from_world.
        let world = |f: &lts_core::LocalFrame, r: &RegisterStage| {
            let o = nalgebra::Translation3::new(f.origin[0], f.origin[1], f.origin[2]);
            nalgebra::Isometry3::from_parts(o, Default::default())
                * r.pose()
                * nalgebra::Isometry3::from_parts(o.inverse(), Default::default())
        };
        let want = pose(0) * world(&fa, &ra) * pose(k).inverse();
        let got = world(&fb, &rb);
        let moved_c = pose(k) * nalgebra::Point3::new(c[0], c[1], c[2]);
        let err_m = (got * moved_c - want * moved_c).norm();
        let err_deg = (got.rotation.inverse() * want.rotation)
            .angle()
            .to_degrees();
        eprintln!(
            "{id}: {}: {err_m:.4} m, {err_deg:.4} deg from the small-offset registration",
            names[k - 1]
        );
        assert!(
            err_m < 0.03 && err_deg < 0.1,
            "{id}: {err_m} m, {err_deg} deg"
        );
    }
    // The labels: the same ranking of the truth's dynamic points.
    for k in 1..4 {
        let id = format!("s{k:02}");
        let auc = |env: &Env, truth: &std::path::Path| -> f64 {
            let lab = env.path(&format!("{id}.labels.ply"));
            env.ok(&[
                "export",
                "--site",
                "lot",
                "--session",
                &id,
                "--frame",
                "session",
                "--out",
                s(&lab),
            ]);
            let ev = env.ok(&["eval", "--truth", s(truth), "--pred", s(&lab), "--json"]);
            let ev: serde_json::Value = serde_json::from_str(&ev).unwrap();
            ev["roc_auc"].as_f64().unwrap()
        };
        let (x, y) = (
            auc(&small, &sim.join(format!("{id}.truth.ply"))),
            auc(&turned, &turned.path(&format!("{id}.truth.ply"))),
        );
        eprintln!(
            "{id}: labels ROC AUC {x:.4} with small offsets, {y:.4} {}",
            names[k - 1]
        );
        assert!((x - y).abs() <= 0.005, "{id}: {x} against {y}");
    }
    turned
}
