//! Labelling as a sharded job: `lts plan label` splits a 5-session site into tasks (one per
//! session and tile), three `lts task` workers run as processes, one of them is killed in the
//! middle and run again, `lts commit` publishes everything: the labels equal those of a
//! single-process `lts label` bit for bit, the labels table advanced by exactly one version, and
//! the version before still reads the old labels. A commit with tasks missing is refused, naming
//! them; a job of a site that changed since its plan is refused. Prep as a sharded job equals
//! `lts prep`.

use lts_core::{SessionId, SiteId};

use std::process::{Command, Stdio};
use std::time::Instant;

use crate::util::{
    Env, ingest_prepare, ingest_voxelised, label_bits, labels_version, s, simulate_tiny,
};

#[test]
fn sharded_labels_equal_a_single_process_run() {
    let env = Env::new();
    let clean = Env::new();
    let sim = simulate_tiny(&env, serde_json::json!({}), 5, 11);
    // Four sessions labelled, then a fifth arrives: the single-process run is incremental.
    for e in [&env, &clean] {
        ingest_prepare(e, &sim, 0..4);
        e.ok(&["label", "--site", "lot"]);
        ingest_prepare(e, &sim, 4..5);
    }
    clean.ok(&["label", "--site", "lot"]);
    let want = label_bits(&clean.open_lake(), 5, None);
    let before_version = labels_version(&env);
    let before = label_bits(&env.open_lake(), 4, None);

    let planned = env.ok(&[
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
        planned.contains("planned job relabel: labels of 5 sessions"),
        "{planned}"
    );
    let plan: serde_json::Value = serde_json::from_slice(
        &std::fs::read(env.lake().join("_lts/jobs/relabel/plan.json")).unwrap(),
    )
    .unwrap();
    let tasks = plan["tasks"].as_array().unwrap().len();
    assert!(tasks >= 10, "only {tasks} tasks");

    // Nothing run yet: the commit names what is missing, and changes nothing.
    let err = env.fails(&["commit", "relabel"]);
    assert!(
        err.contains(&format!("{tasks} of {tasks} tasks are missing")),
        "{err}"
    );
    assert_eq!(labels_version(&env), before_version);

    // Three workers as processes; worker 1 is killed part way and run again.
    let t = Instant::now();
    env.ok(&["task", "relabel", "--index", "0", "--count", "3"]);
    let one_worker = t.elapsed();
    let mut child = Command::new(env!("CARGO_BIN_EXE_lts"))
        .args(["--quiet", "--lake", s(&env.lake())])
        .args(["task", "relabel", "--index", "1", "--count", "3"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(one_worker.mul_f64(0.6));
    let killed = child.try_wait().unwrap().is_none();
    child.kill().unwrap();
    child.wait().unwrap();
    env.ok(&["task", "relabel", "--index", "2", "--count", "3"]);
    let err = env.fails(&["commit", "relabel"]);
    assert!(err.contains("tasks are missing or damaged"), "{err}");
    let again = env.ok(&["task", "relabel", "--index", "1", "--count", "3"]);
    eprintln!("worker 1 killed part way: {killed}; run again: {again}");
    let committed = env.ok(&["commit", "relabel"]);
    assert!(
        committed.contains("sharded labelling of 5 sessions"),
        "{committed}"
    );

    assert_eq!(labels_version(&env), before_version + 1, "one commit");
    assert!(
        label_bits(&env.open_lake(), 5, None) == want,
        "sharded labels differ from the single-process run"
    );
    assert!(
        label_bits(&env.open_lake(), 4, Some(before_version)) == before,
        "the version before the commit reads the old labels"
    );
    // A job is committed once; the catalog says every session is labelled by it.
    let err = env.fails(&["commit", "relabel"]);
    assert!(err.contains("already committed"), "{err}");
    let list = env.ok(&["sessions", "--site", "lot", "--json"]);
    assert_eq!(list.matches("\"label\"").count(), 5, "{list}");
    // A later lts label run finds nothing to add.
    let relabel = env.ok(&["label", "--site", "lot"]);
    assert!(relabel.contains("5 sessions"), "{relabel}");
    // vacuum removes the committed job's folder.
    let job = env.lake().join("_lts/jobs/relabel");
    let out = env.ok(&["vacuum"]);
    assert!(out.contains("_lts/jobs/relabel"), "{out}");
    assert!(!job.exists());
}

#[test]
fn a_job_of_a_changed_site_is_refused() {
    let env = Env::new();
    let sim = simulate_tiny(&env, serde_json::json!({}), 3, 12);
    ingest_prepare(&env, &sim, 0..2);
    env.ok(&[
        "plan",
        "label",
        "--site",
        "lot",
        "--tile-size",
        "10",
        "--out",
        "j1",
    ]);
    let err = env.fails(&["plan", "label", "--site", "lot", "--out", "j1"]);
    assert!(err.contains("already planned"), "{err}");
    ingest_prepare(&env, &sim, 2..3);
    let err = env.fails(&["task", "j1", "--index", "0", "--count", "1"]);
    assert!(err.contains("changed since the job was planned"), "{err}");
    let err = env.fails(&["task", "../x", "--index", "0", "--count", "1"]);
    assert!(err.contains("JOB"), "{err}");
    let err = env.fails(&["task", "nope", "--index", "0", "--count", "1"]);
    assert!(err.contains("no such job"), "{err}");
    let err = env.fails(&["task", "j1", "--index", "3", "--count", "2"]);
    assert!(err.contains("want 0 <= index < count"), "{err}");
}

/// Prep as a sharded job: two workers, one commit of the prepared table; equal to `lts prep`.
#[test]
fn sharded_prep_equals_lts_prep() {
    let env = Env::new();
    let clean = Env::new();
    let sim = simulate_tiny(&env, serde_json::json!({}), 3, 13);
    for e in [&env, &clean] {
        ingest_voxelised(e, &sim, 0..3);
    }
    clean.ok(&["prep", "--site", "lot"]);
    let before = env
        .open_lake()
        .table_version(&lts_lake::schema::PREPARED)
        .unwrap();
    let planned = env.ok(&["plan", "prep", "--site", "lot", "--out", "prep1"]);
    assert!(planned.contains("prep of 3 sessions"), "{planned}");
    env.ok(&["task", "prep1", "--index", "1", "--count", "2"]);
    let err = env.fails(&["commit", "prep1"]);
    assert!(err.contains("2 of 3 tasks are missing"), "{err}");
    env.ok(&["task", "prep1", "--index", "0", "--count", "2"]);
    let again = env.ok(&["task", "prep1", "--index", "0", "--count", "2"]);
    assert!(
        again.contains("0 sessions prepared, 2 already done"),
        "{again}"
    );
    let done = env.ok(&["commit", "prep1"]);
    assert!(done.contains("3 sessions prepared"), "{done}");
    let (a, b) = (env.open_lake(), clean.open_lake());
    assert_eq!(
        a.table_version(&lts_lake::schema::PREPARED).unwrap(),
        before + 1,
        "one commit"
    );
    let site = SiteId::new("lot").unwrap();
    for k in 0..3 {
        let id = SessionId::new(format!("s{k:02}")).unwrap();
        let (pa, pb) = (
            a.read_prepared(&site, &id).unwrap(),
            b.read_prepared(&site, &id).unwrap(),
        );
        assert!(
            pa.xyz == pb.xyz && pa.normal == pb.normal,
            "{id}: points or normals differ"
        );
        assert!(
            pa.ground == pb.ground && pa.outlier == pb.outlier,
            "{id}: flags differ"
        );
    }
    let out = env.ok(&["prep", "--site", "lot"]);
    assert!(out.contains("3 sessions already prepared"), "{out}");
}
