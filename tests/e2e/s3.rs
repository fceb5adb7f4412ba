//! The lake on object storage: a local S3 server (moto) holds a lake that ingest, prep, register,
//! label and history use exactly as they use a folder, with the same results bit for bit; two
//! writers of one site at once both land (the site lock is a lease object, the Delta commits
//! conditional puts); and labelling as a sharded job runs three worker processes against the
//! server, one killed part way and run again, and commits once. Skipped, saying so, where
//! `moto_server` is not installed (`.ci/run` installs it and sets `LTS_REQUIRE_S3=1`).

use std::process::Stdio;
use std::time::Instant;

use lts_lake::VerifyDepth;
use lts_lake::schema::{LABELS, POINTS, PREPARED};

use crate::util::{Env, S3Server, ingest_prepare, label_bits, labels_version, simulate_tiny};

#[test]
fn a_lake_on_s3_gives_what_a_folder_gives() {
    let Some(server) = S3Server::start() else {
        return;
    };
    let local = Env::new();
    let remote = Env::on_s3(&server, "lts-lake");
    let sim = simulate_tiny(&local, serde_json::json!({}), 4, 7);
    let mut history = Vec::new();
    for env in [&local, &remote] {
        ingest_prepare(env, &sim, 0..3);
        env.ok(&["label", "--site", "lot"]);
        // A fourth session arrives: labelled incrementally.
        ingest_prepare(env, &sim, 3..4);
        let out = env.ok(&["label", "--site", "lot"]);
        assert!(out.contains("4 sessions"), "{out}");
        env.ok(&["verify"]);
        history.push(env.ok(&[
            "history",
            "--site",
            "lot",
            "--tile-size",
            "5",
            "--format",
            "csv",
        ]));
    }
    assert!(history[0].lines().count() > 10, "{}", history[0]);
    assert_eq!(
        history[0], history[1],
        "history differs between S3 and a folder"
    );
    let (a, b) = (local.open_lake(), remote.open_lake());
    assert!(
        label_bits(&a, 4, None) == label_bits(&b, 4, None),
        "labels differ between S3 and a folder"
    );
    // Time travel reads the same past on both: the labels as they stood after three sessions.
    let before = |env: &Env| {
        let v = labels_version(env) - 1;
        label_bits(&env.open_lake(), 3, Some(v))
    };
    assert!(before(&local) == before(&remote));
    // The lake's objects are where they should be, under the prefix.
    let sessions = remote.ok(&["sessions", "--site", "lot"]);
    assert_eq!(sessions.matches("s0").count(), 4, "{sessions}");
}

#[test]
fn verify_repair_and_vacuum_on_a_bucket() {
    let Some(server) = S3Server::start() else {
        return;
    };
    let local = Env::new();
    let remote = Env::on_s3(&server, "lts-verify");
    let sim = simulate_tiny(&local, serde_json::json!({}), 3, 7);
    ingest_prepare(&remote, &sim, 0..3);
    remote.ok(&["label", "--site", "lot"]);
    let lake = remote.open_lake();
    let files = crate::integrity::data_files(&lake);
    // Any changed byte of any object is found, and put back from what rebuilds it.
    let mut damaged = Vec::new();
    for table in [POINTS, PREPARED, LABELS] {
        let (t, p) = files.iter().find(|(t, _)| t.name == table.name).unwrap();
        for offset in [0, 77, 1000] {
            lts_lake::testing::flip_byte(&lake, t, p, offset, 0x20).unwrap();
            let rep = lake.verify(None, VerifyDepth::Full, false).unwrap();
            assert!(
                rep.damaged.iter().any(|d| &d.path == p),
                "{}/{p} @ {offset}: {:?}",
                t.name,
                rep.problems
            );
            lts_lake::testing::flip_byte(&lake, t, p, offset, 0x20).unwrap();
        }
        lts_lake::testing::flip_byte(&lake, t, p, 500, 0x01).unwrap();
        damaged.push(format!("{}/{p}", t.name));
    }
    let err = remote.fails(&["label", "--site", "lot", "--full"]);
    assert!(err.contains("damaged"), "{err}");
    let out = remote.ok(&["verify", "--repair"]);
    for d in &damaged {
        assert!(out.contains(&format!("REPAIRED {d}")), "{d}:\n{out}");
    }
    remote.ok(&["verify"]);
    // An object no version references, older than the retention, goes; the rest stays.
    let (site, session) = (
        lts_core::SiteId::new("lot").unwrap(),
        lts_core::SessionId::new("s09").unwrap(),
    );
    let map = lake
        .read_points(&site, &lts_core::SessionId::new("s00").unwrap(), None)
        .unwrap();
    let mut w = lake.points_writer(&site, &session).unwrap();
    w.write_chunk(&map).unwrap();
    w.finish().unwrap();
    let young = remote.ok(&["vacuum", "--dry-run"]);
    assert!(young.contains("found 0 unreferenced"), "{young}");
    let found = lake.vacuum(true, std::time::Duration::ZERO).unwrap();
    assert_eq!(found.unreferenced.len(), 1, "{found:?}");
    assert!(
        found.unreferenced[0].starts_with("s3://lts-verify/"),
        "{found:?}"
    );
    assert!(found.unreferenced[0].contains("session=s09/"), "{found:?}");
    let out = remote.ok(&["vacuum", "--retention-hours", "0"]);
    assert!(out.contains("removed 1 unreferenced"), "{out}");
    assert!(
        lake.vacuum(true, std::time::Duration::ZERO)
            .unwrap()
            .unreferenced
            .is_empty()
    );
    remote.ok(&["verify"]);
    let again = remote.ok(&["label", "--site", "lot", "--full"]);
    assert!(again.contains("3 sessions"), "{again}");
}

#[test]
fn two_writers_of_one_site_on_s3_both_land() {
    let Some(server) = S3Server::start() else {
        return;
    };
    let remote = Env::on_s3(&server, "lts-writers");
    let sim = simulate_tiny(&remote, serde_json::json!({}), 3, 5);
    ingest_prepare(&remote, &sim, 0..1);
    // Two ingests of the same site at once: one waits for the other's lease.
    let spawn = |k: usize| {
        let id = format!("s{k:02}");
        remote
            .command()
            .args([
                "ingest",
                "--site",
                "lot",
                "--session",
                &id,
                "--voxel",
                "0.05",
            ])
            .arg(sim.join(format!("{id}.mcap")))
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let children = [spawn(1), spawn(2)];
    for c in children {
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let list = remote.ok(&["sessions", "--site", "lot", "--json"]);
    for id in ["s00", "s01", "s02"] {
        assert!(list.contains(&format!("\"{id}\"")), "{id} lost: {list}");
    }
    remote.ok(&["verify"]);
    // The lease is gone once its holders are: a third writer does not wait.
    let t = Instant::now();
    remote.ok(&["prep", "--site", "lot"]);
    assert!(t.elapsed().as_secs_f64() < 25.0, "waited for a stale lease");
}

#[test]
fn sharded_labels_on_s3_equal_a_single_process_run() {
    let Some(server) = S3Server::start() else {
        return;
    };
    let remote = Env::on_s3(&server, "lts-jobs");
    let clean = Env::new();
    let sim = simulate_tiny(&clean, serde_json::json!({}), 5, 11);
    for e in [&remote, &clean] {
        ingest_prepare(e, &sim, 0..4);
        e.ok(&["label", "--site", "lot"]);
        ingest_prepare(e, &sim, 4..5);
    }
    clean.ok(&["label", "--site", "lot"]);
    let want = label_bits(&clean.open_lake(), 5, None);
    let before_version = labels_version(&remote);
    let before = label_bits(&remote.open_lake(), 4, None);

    let planned = remote.ok(&[
        "plan",
        "label",
        "--site",
        "lot",
        "--tile-size",
        "4",
        "--out",
        "relabel",
    ]);
    assert!(
        planned.contains("s3://lts-jobs/lake/_lts/jobs/relabel"),
        "{planned}"
    );
    let err = remote.fails(&["commit", "relabel"]);
    assert!(err.contains("tasks are missing"), "{err}");

    // Three workers as processes; worker 1 is killed part way and run again.
    let t = Instant::now();
    remote.ok(&["task", "relabel", "--index", "0", "--count", "3"]);
    let one_worker = t.elapsed();
    let mut child = remote
        .command()
        .args(["task", "relabel", "--index", "1", "--count", "3"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(one_worker.mul_f64(0.6));
    let killed = child.try_wait().unwrap().is_none();
    child.kill().unwrap();
    child.wait().unwrap();
    remote.ok(&["task", "relabel", "--index", "2", "--count", "3"]);
    let again = remote.ok(&["task", "relabel", "--index", "1", "--count", "3"]);
    eprintln!("worker 1 killed part way: {killed}; run again: {again}");
    let committed = remote.ok(&["commit", "relabel"]);
    assert!(
        committed.contains("sharded labelling of 5 sessions"),
        "{committed}"
    );
    assert_eq!(labels_version(&remote), before_version + 1, "one commit");
    assert!(
        label_bits(&remote.open_lake(), 5, None) == want,
        "sharded labels on S3 differ from the single-process run"
    );
    assert!(
        label_bits(&remote.open_lake(), 4, Some(before_version)) == before,
        "the version before the commit reads the old labels"
    );
    let err = remote.fails(&["commit", "relabel"]);
    assert!(err.contains("already committed"), "{err}");
}
