//! The lake read by other tools (the official Python `deltalake` package, DuckDB), replacement
//! and time travel, interrupted ingests, and concurrent writers.

use std::process::Command;
use std::time::Duration;

use crate::util::{self, Env, s, versions};
use lts_core::{PointSet, ScalarKind, SessionId, SiteId};

/// A small deterministic map: a 20 x 20 grid of points on a tilted plane.
fn grid_ply(env: &Env, name: &str, offset: f64) -> std::path::PathBuf {
    let mut set = PointSet::default();
    for i in 0..20 {
        for j in 0..20 {
            set.xyz.push([
                i as f64 * 0.5 + offset,
                j as f64 * 0.5,
                0.1 * i as f64 + 0.05,
            ]);
        }
    }
    let intensity = (0..set.len()).map(|k| (k % 7) as f64).collect();
    set.set_scalar("intensity", ScalarKind::F32, intensity);
    let path = env.path(name);
    lts_formats::ply::write_ply(&path, &set, &Default::default()).unwrap();
    path
}

fn python_with_deltalake() -> bool {
    Command::new("python3")
        .args(["-c", "import deltalake, pyarrow"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

fn read_with_python(
    env: &Env,
    site: &str,
    session: &str,
    version: Option<i64>,
) -> serde_json::Value {
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/e2e/python/read_lake.py"
    );
    let mut cmd = Command::new("python3");
    cmd.arg(script).arg(env.lake()).arg(site).arg(session);
    if let Some(v) = version {
        cmd.arg(v.to_string());
    }
    let out = cmd.output().expect("python3");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("json")
}

fn sorted_xyz(v: &serde_json::Value) -> Vec<[u32; 3]> {
    let col = |k: &str| -> Vec<f32> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    let (x, y, z) = (col("x"), col("y"), col("z"));
    let mut out: Vec<[u32; 3]> = (0..x.len())
        .map(|i| [x[i].to_bits(), y[i].to_bits(), z[i].to_bits()])
        .collect();
    out.sort_unstable();
    out
}

fn lts_xyz(env: &Env, site: &str, session: &str, version: Option<i64>) -> Vec<[u32; 3]> {
    let lake = env.open_lake();
    let m = lake
        .read_points(
            &SiteId::new(site).unwrap(),
            &SessionId::new(session).unwrap(),
            version,
        )
        .unwrap();
    let mut out: Vec<[u32; 3]> = m
        .xyz
        .iter()
        .map(|p| [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()])
        .collect();
    out.sort_unstable();
    out
}

#[test]
fn python_deltalake_reads_what_lts_wrote_including_time_travel() {
    if !python_with_deltalake() {
        eprintln!(
            "skipping: python3 with the deltalake and pyarrow packages not found (pip install deltalake pyarrow)"
        );
        return;
    }
    let env = Env::new();
    let a = grid_ply(&env, "a.ply", 0.0);
    let b = grid_ply(&env, "b.ply", 100.0);
    env.ok(&[
        "ingest",
        "--site",
        "lot",
        "--session",
        "s1",
        "--recorded-at",
        "2024-01-05T10:00:00Z",
        s(&a),
    ]);
    env.ok(&["ingest", "--site", "lot", "--session", "s2", s(&a)]);
    let before = env
        .open_lake()
        .table_version(&lts_lake::schema::POINTS)
        .unwrap();
    let v = read_with_python(&env, "lot", "s1", None);
    assert_eq!(v["count"], 400);
    assert_eq!(v["sites"], serde_json::json!(["lot"]));
    assert_eq!(sorted_xyz(&v), lts_xyz(&env, "lot", "s1", None));
    assert_eq!(v["catalog"].as_array().unwrap().len(), 1);
    assert_eq!(v["catalog"][0]["num_points"], 400);
    assert!(
        v["catalog"][0]["recorded_at"]
            .as_str()
            .unwrap()
            .starts_with("2024-01-05T10:00:00")
    );
    if v.get("duckdb_count").is_some() {
        assert_eq!(v["duckdb_count"], 400);
    }

    // Replace s1 by another map: the latest version reads the new one, the one before the old.
    env.fails(&["ingest", "--site", "lot", "--session", "s1", s(&b)]);
    env.ok(&[
        "ingest",
        "--site",
        "lot",
        "--session",
        "s1",
        "--replace",
        s(&b),
    ]);
    let after = read_with_python(&env, "lot", "s1", None);
    assert_eq!(after["count"], 400);
    assert_eq!(sorted_xyz(&after), lts_xyz(&env, "lot", "s1", None));
    assert_ne!(sorted_xyz(&after), sorted_xyz(&v));
    let old = read_with_python(&env, "lot", "s1", Some(before));
    assert_eq!(sorted_xyz(&old), sorted_xyz(&v));
    assert_eq!(lts_xyz(&env, "lot", "s1", Some(before)), sorted_xyz(&v));
    // The other session is untouched, and the catalog still has one row per session.
    assert_eq!(read_with_python(&env, "lot", "s2", None)["count"], 400);
    let lake = env.open_lake();
    assert_eq!(lake.sessions(None).unwrap().len(), 2);
}

#[test]
fn replace_is_one_commit_per_table_and_old_files_are_kept_for_time_travel() {
    let env = Env::new();
    let a = grid_ply(&env, "a.ply", 0.0);
    let b = grid_ply(&env, "b.ply", 3.0);
    env.ok(&["ingest", "--site", "lot", "--session", "s1", s(&a)]);
    let v1 = versions(&env.open_lake());
    env.ok(&[
        "ingest",
        "--site",
        "lot",
        "--session",
        "s1",
        "--replace",
        s(&b),
    ]);
    let v2 = versions(&env.open_lake());
    // points, poses, sessions: one commit each; the derived tables are untouched.
    assert_eq!(
        &v2[..3],
        &v1[..3].iter().map(|v| v + 1).collect::<Vec<_>>()[..]
    );
    assert_eq!(&v2[3..], &v1[3..]);
    let lake = env.open_lake();
    let rec = lake
        .session(&SiteId::new("lot").unwrap(), &SessionId::new("s1").unwrap())
        .unwrap()
        .unwrap();
    assert_eq!(rec.points_version, v2[0]);
    // Nothing is unreferenced: the replaced files belong to the older version.
    assert!(
        lake.vacuum(true, Duration::ZERO)
            .unwrap()
            .unreferenced
            .is_empty()
    );
}

#[test]
fn files_of_an_uncommitted_ingest_are_invisible_and_vacuumed() {
    let env = Env::new();
    let a = grid_ply(&env, "a.ply", 0.0);
    env.ok(&["ingest", "--site", "lot", "--session", "s1", s(&a)]);
    let lake = env.open_lake();
    let before = versions(&lake);
    // Write data files for a session and never commit them, as a killed ingest would.
    let (site, session) = (SiteId::new("lot").unwrap(), SessionId::new("s9").unwrap());
    let mut w = lake.points_writer(&site, &session).unwrap();
    let map = lake
        .read_points(&site, &SessionId::new("s1").unwrap(), None)
        .unwrap();
    w.write_chunk(&map).unwrap();
    w.finish().unwrap();
    assert_eq!(versions(&lake), before);
    assert!(lake.session(&site, &session).unwrap().is_none());
    assert!(lake.read_points(&site, &session, None).unwrap().is_empty());
    // Young files may belong to a write under way: the default retention leaves them.
    let out = env.ok(&["vacuum", "--dry-run"]);
    assert!(out.contains("found 0 unreferenced"), "{out}");
    assert!(out.contains("left 1 unreferenced files younger"), "{out}");
    let found = lake.vacuum(true, Duration::ZERO).unwrap();
    assert_eq!(found.unreferenced.len(), 1, "{found:?}");
    let orphan = std::path::PathBuf::from(&found.unreferenced[0]);
    assert!(orphan.exists());
    let out = env.ok(&["vacuum", "--retention-hours", "0"]);
    assert!(out.contains("removed 1 unreferenced"), "{out}");
    assert!(!orphan.exists());
    assert_eq!(versions(&lake), before);
    // And the session can be ingested for real afterwards.
    env.ok(&["ingest", "--site", "lot", "--session", "s9", s(&a)]);
}

#[test]
fn a_sessions_point_files_read_back_in_the_order_they_were_written() {
    // File names are random; the order must come from the writer, not the names.
    let env = Env::new();
    let a = grid_ply(&env, "a.ply", 0.0);
    env.ok(&["ingest", "--site", "lot", "--session", "s1", s(&a)]);
    let lake = env.open_lake();
    let site = SiteId::new("lot").unwrap();
    let s1 = SessionId::new("s1").unwrap();
    let template = lake.session(&site, &s1).unwrap().unwrap();
    let poses = lake.read_poses(&site, &s1, None).unwrap();
    // Eight one-point chunks, each its own file, written in a known order.
    let chunks: Vec<lts_core::SessionMap> = (0..8)
        .map(|k| lts_core::SessionMap {
            xyz: vec![[k as f32, (7 - k) as f32, 0.5]],
            scan: vec![0],
            intensity: None,
        })
        .collect();
    for name in ["s2", "s3", "s4"] {
        let session = SessionId::new(name).unwrap();
        let mut w = lake.points_writer(&site, &session).unwrap();
        for c in &chunks {
            w.write_chunk(c).unwrap();
        }
        let pending = w.finish().unwrap();
        assert_eq!(pending.files(), 8);
        let record = lts_lake::SessionRecord {
            session: session.clone(),
            ..template.clone()
        };
        lake.commit_session(record, pending, &poses, false).unwrap();
        let back = lake.read_points(&site, &session, None).unwrap();
        let want: Vec<[f32; 3]> = chunks.iter().map(|c| c.xyz[0]).collect();
        assert_eq!(back.xyz, want, "{name}");
    }
}

#[test]
fn concurrent_ingests_of_different_sessions_all_land() {
    let env = Env::new();
    let a = grid_ply(&env, "a.ply", 0.0);
    env.ok(&["sessions"]);
    let children: Vec<_> = (0..4)
        .map(|i| {
            let site = if i % 2 == 0 { "north" } else { "south" };
            Command::new(env!("CARGO_BIN_EXE_lts"))
                .args([
                    "--quiet",
                    "--lake",
                    s(&env.lake()),
                    "ingest",
                    "--site",
                    site,
                ])
                .args(["--session", &format!("s{i}"), s(&a)])
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for c in children {
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let lake = env.open_lake();
    let rows = lake.sessions(None).unwrap();
    assert_eq!(rows.len(), 4, "{rows:?}");
    for r in &rows {
        assert_eq!(
            lake.read_points(&r.site, &r.session, None).unwrap().len(),
            400
        );
    }
}

#[test]
fn concurrent_ingests_of_the_same_session_land_once() {
    let env = Env::new();
    let a = grid_ply(&env, "a.ply", 0.0);
    env.ok(&["sessions"]);
    let children: Vec<_> = (0..3)
        .map(|_| {
            Command::new(env!("CARGO_BIN_EXE_lts"))
                .args([
                    "--quiet",
                    "--lake",
                    s(&env.lake()),
                    "ingest",
                    "--site",
                    "x",
                    "--session",
                    "same",
                    s(&a),
                ])
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let outs: Vec<_> = children
        .into_iter()
        .map(|c| c.wait_with_output().unwrap())
        .collect();
    let ok = outs.iter().filter(|o| o.status.success()).count();
    assert_eq!(ok, 1, "exactly one ingest of the same session lands");
    for o in outs.iter().filter(|o| !o.status.success()) {
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("already exists"), "{e}");
    }
    let lake = env.open_lake();
    assert_eq!(lake.sessions(None).unwrap().len(), 1);
    let m = lake
        .read_points(
            &SiteId::new("x").unwrap(),
            &SessionId::new("same").unwrap(),
            None,
        )
        .unwrap();
    assert_eq!(m.len(), 400);
}

#[test]
fn verify_names_damaged_files_and_changed_sources() {
    let env = Env::new();
    let a = grid_ply(&env, "a.ply", 0.0);
    env.ok(&["ingest", "--site", "lot", "--session", "s1", s(&a)]);
    let out = env.ok(&["verify"]);
    assert!(
        out.contains("0 problems") && out.contains("1 source recordings"),
        "{out}"
    );
    // A source recording changed after ingest.
    std::fs::write(&a, b"changed").unwrap();
    let line = env.fails(&["verify"]);
    assert!(line.contains("SHA-256") && line.contains("a.ply"), "{line}");
    assert!(env.ok(&["verify", "--no-sources"]).contains("0 problems"));
    // A data file cut short.
    let dir = env.lake().join("points/site=lot/session=s1");
    let file = std::fs::read_dir(&dir)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
    let line = env.fails(&["verify", "--no-sources"]);
    let name = file.file_name().unwrap().to_str().unwrap();
    assert!(line.contains(name), "{line}");
}

/// Two labelling runs, a prep and an ingest of the same site at once: all land (the site lock
/// serialises them), the catalog loses no session, and the labels equal those of a lake where
/// the same work ran one job after the other.
#[test]
fn concurrent_labels_prep_and_ingest_of_one_site_all_land() {
    let env = Env::new();
    let clean = Env::new();
    let sim = util::simulate_tiny(&env, serde_json::json!({}), 4, 21);
    for e in [&env, &clean] {
        util::ingest_voxelised(e, &sim, 0..3);
        e.ok(&["prep", "--site", "lot"]);
        e.ok(&["register", "--site", "lot"]);
    }
    let spawn = |args: Vec<String>| {
        Command::new(env!("CARGO_BIN_EXE_lts"))
            .args(["--quiet", "--lake", s(&env.lake())])
            .args(args)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let label = || vec!["label".to_string(), "--site".into(), "lot".into()];
    let s3 = sim.join("s03.mcap");
    let children = vec![
        spawn(label()),
        spawn(
            [
                "ingest",
                "--site",
                "lot",
                "--session",
                "s03",
                "--voxel",
                "0.05",
                s(&s3),
            ]
            .map(String::from)
            .to_vec(),
        ),
        spawn(label()),
        spawn(["prep", "--site", "lot"].map(String::from).to_vec()),
    ];
    for c in children {
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // The same work one after the other; s03 is then prepared and labelled everywhere.
    util::ingest_voxelised(&clean, &sim, 3..4);
    for e in [&env, &clean] {
        e.ok(&["prep", "--site", "lot"]);
        e.ok(&["register", "--site", "lot"]);
        e.ok(&["label", "--site", "lot"]);
    }
    let site = SiteId::new("lot").unwrap();
    let (a, b) = (env.open_lake(), clean.open_lake());
    assert_eq!(
        a.sessions(Some(&site)).unwrap().len(),
        4,
        "a session was lost"
    );
    let ids: Vec<SessionId> = (0..4)
        .map(|k| SessionId::new(format!("s{k:02}")).unwrap())
        .collect();
    for id in &ids {
        let (la, lb) = (
            a.read_labels(&site, id, &ids, None).unwrap(),
            b.read_labels(&site, id, &ids, None).unwrap(),
        );
        assert_eq!(la.xyz, lb.xyz, "{id}");
        assert!(
            la.label
                .iter()
                .zip(&lb.label)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{id}: labels differ"
        );
    }
    env.ok(&["verify"]);
}

/// Damaged derived tables are rebuilt from the raw points: a prepared file and a labels file
/// deleted, `lts verify` names them, `lts prep --force` and `lts label --full` write them again,
/// and the labels equal those before the damage.
#[test]
fn damaged_derived_tables_are_rebuilt_from_the_raw_points() {
    let env = Env::new();
    let sim = util::simulate_tiny(&env, serde_json::json!({}), 2, 22);
    util::ingest_voxelised(&env, &sim, 0..2);
    env.ok(&["prep", "--site", "lot"]);
    env.ok(&["register", "--site", "lot"]);
    env.ok(&["label", "--site", "lot"]);
    let site = SiteId::new("lot").unwrap();
    let ids: Vec<SessionId> = ["s00", "s01"].map(|x| SessionId::new(x).unwrap()).to_vec();
    let before = env
        .open_lake()
        .read_labels(&site, &ids[1], &ids, None)
        .unwrap();
    let first_file = |table: &str, session: &str| {
        let dir = env
            .lake()
            .join(format!("{table}/site=lot/session={session}"));
        std::fs::read_dir(&dir)
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path()
    };
    let (prepared, labels) = (first_file("prepared", "s01"), first_file("labels", "s01"));
    std::fs::remove_file(&prepared).unwrap();
    std::fs::remove_file(&labels).unwrap();
    let line = env.fails(&["verify", "--no-sources"]);
    assert!(line.contains("2 problems"), "{line}");
    env.ok(&["prep", "--site", "lot", "--force"]);
    env.ok(&["register", "--site", "lot"]);
    env.ok(&["label", "--site", "lot", "--full"]);
    assert!(env.ok(&["verify"]).contains("0 problems"));
    let after = env
        .open_lake()
        .read_labels(&site, &ids[1], &ids, None)
        .unwrap();
    assert_eq!(before.xyz, after.xyz);
    assert!(
        before
            .label
            .iter()
            .zip(&after.label)
            .all(|(a, b)| a.to_bits() == b.to_bits())
    );
}
