//! `lts run PIPELINE.toml` on a simulated site: a first run killed (SIGKILL) after its label
//! stage restarts without redoing the stages it completed; a second run skips them all without a
//! new table version; adding a sixth recording to the file list makes only its work run (one
//! ingest, one prep, one registration, incremental labels equal to a full recompute, then
//! training and prediction again); a deleted output is written again alone; and bad pipeline
//! files fail with one line naming the file and the key.

use std::path::Path;
use std::time::Instant;

use crate::util::{Env, s, simulate_tiny, versions};
use lts_core::{ModelId, SessionId, SiteId};
use lts_lake::stages::RegisterStage;

/// `[[sources.files]]` entries for sessions `0..n` of the simulator's manifest.
fn sources(sim: &Path, n: usize) -> String {
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(sim.join("manifest.json")).unwrap()).unwrap();
    let sessions = m["sessions"].as_array().unwrap();
    let mut out = String::new();
    for s in &sessions[..n] {
        out.push_str(&format!(
            "[[sources.files]]\npath = \"sim/{}\"\nsession = \"{}\"\nrecorded_at = \"{}\"\n\n",
            s["recording"].as_str().unwrap(),
            s["id"].as_str().unwrap(),
            s["recorded_at"].as_str().unwrap(),
        ));
    }
    out
}

fn pipeline(sim: &Path, n: usize) -> String {
    format!(
        r#"# a test pipeline
site = "lot"
lake = "lake"

{}
[ingest]

[prep]

[register]

[label]
lambda = 5.0

[train]
kind = "regression"
config = "tiny"
epochs = 1
sessions = ["s00"]
out = "models/m1"

[predict]
sessions = "all"
batch = 16

[[export]]
session = "s01"
out = "out/s01.labels.ply"
"#,
        sources(sim, n)
    )
}

/// The lines of `out` that start with `prefix`.
fn lines<'a>(out: &'a str, prefix: &str) -> Vec<&'a str> {
    out.lines().filter(|l| l.starts_with(prefix)).collect()
}

fn line<'a>(out: &'a str, prefix: &str) -> &'a str {
    let l = lines(out, prefix);
    assert_eq!(l.len(), 1, "want one line starting {prefix:?} in:\n{out}");
    l[0]
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let t = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &t);
        } else {
            std::fs::copy(e.path(), &t).unwrap();
        }
    }
}

fn register_records(lake: &lts_lake::Lake) -> Vec<(String, RegisterStage)> {
    lake.sessions(Some(&SiteId::new("lot").unwrap()))
        .unwrap()
        .iter()
        .filter_map(|r| {
            r.stage::<RegisterStage>("register")
                .map(|g| (r.session.to_string(), g))
        })
        .collect()
}

#[test]
fn a_pipeline_reruns_only_what_changed() {
    let t0 = Instant::now();
    let env = Env::new();
    // Fewer beams and columns than the tiny site: ~5 k points a session.
    let sim = simulate_tiny(
        &env,
        serde_json::json!({"lidar": {"beams": 12, "azimuth_resolution_deg": 3.0}}),
        6,
        7,
    );
    let file = env.path("site.toml");
    std::fs::write(&file, pipeline(&sim, 5)).unwrap();

    // First run, killed (SIGKILL) once the label stage is recorded as done.
    let t = Instant::now();
    let state_file = env.lake().join("_lts_pipelines/site.json");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_lts"))
        .args(["--quiet", "run", s(&file)])
        .env_remove("LTS_LAKE")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let recorded = |name: &str| -> bool {
        std::fs::read(&state_file)
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .is_some_and(|v| v["stages"].get(name).is_some())
    };
    while !recorded("label") {
        assert!(
            child.try_wait().unwrap().is_none(),
            "lts run ended before its label stage was recorded"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        !recorded("train"),
        "killed too late: training was already done"
    );

    // The run again: the completed stages stay done, the rest runs.
    let first = env.ok(&["run", s(&file)]);
    eprintln!("first run {:.1} s:\n{first}", t.elapsed().as_secs_f64());
    assert!(
        line(&first, "ingest: skipped:").contains("5 sessions unchanged since the last run"),
        "{first}"
    );
    for stage in ["prep", "register", "label"] {
        line(&first, &format!("{stage}: skipped: inputs unchanged"));
    }
    assert!(line(&first, "train: done:").contains("trained regression on lot/s00"));
    assert!(line(&first, "predict: done:").contains("scored s00, s01, s02, s03, s04"));
    line(&first, "export[0]: done:");
    assert!(env.path("out/s01.labels.ply").is_file());
    assert!(env.path("models/m1/weights.safetensors").is_file());
    assert!(
        first.contains("pipeline site: 3 stages ran, 4 skipped"),
        "{first}"
    );
    let lake = env.open_lake();
    let site = SiteId::new("lot").unwrap();
    let labels = lake.label_commits().unwrap();
    assert_eq!(labels.len(), 2, "one labelling run: {labels:?}");
    assert_eq!(labels[1].1["lts.mode"], "full");

    // Second run: nothing to do, and no table gets a new version.
    let before = versions(&lake);
    let t = Instant::now();
    let second = env.ok(&["run", s(&file)]);
    eprintln!("second run {:.1} s:\n{second}", t.elapsed().as_secs_f64());
    for stage in [
        "ingest",
        "prep",
        "register",
        "label",
        "train",
        "predict",
        "export[0]",
    ] {
        line(&second, &format!("{stage}: skipped:"));
    }
    assert!(
        second.contains("pipeline site: 0 stages ran, 7 skipped"),
        "{second}"
    );
    assert_eq!(
        versions(&lake),
        before,
        "a run with nothing to do wrote to the lake"
    );

    // A dry run with a sixth recording says what would run and changes nothing.
    std::fs::write(&file, pipeline(&sim, 6)).unwrap();
    let dry = env.ok(&["run", "--dry-run", s(&file)]);
    assert!(
        line(&dry, "ingest: would run:").contains("s05 new"),
        "{dry}"
    );
    assert_eq!(versions(&lake), before, "a dry run wrote to the lake");

    // Third run with the sixth recording: only its work, then what depends on the labels.
    let reg_before = register_records(&lake);
    let t = Instant::now();
    let third = env.ok(&["run", s(&file)]);
    eprintln!("third run {:.1} s:\n{third}", t.elapsed().as_secs_f64());
    assert!(
        line(&third, "ingest: done:")
            .contains("ingested s05; 5 sessions unchanged since the last run"),
        "{third}"
    );
    assert_eq!(lines(&third, "  ingested ").len(), 1, "{third}");
    assert!(
        line(&third, "prep: running:").contains("sessions: s05 new"),
        "{third}"
    );
    assert!(
        line(&third, "prep: done:")
            .contains("prepared s05; 5 sessions already prepared with these parameters"),
        "{third}"
    );
    assert_eq!(lines(&third, "  prepared ").len(), 1, "{third}");
    assert!(
        line(&third, "register: done:").contains("registered s05; 5 registrations unchanged"),
        "{third}"
    );
    assert_eq!(lines(&third, "  registered ").len(), 1, "{third}");
    let reg_after = register_records(&lake);
    assert_eq!(reg_after.len(), 6);
    for (id, r) in &reg_before {
        let now = &reg_after.iter().find(|(x, _)| x == id).unwrap().1;
        assert_eq!(now, r, "{id}: its registration changed");
    }
    assert!(
        line(&third, "label: done:")
            .contains("incremental labelling of 6 sessions (lambda 5), added s05"),
        "{third}"
    );
    assert!(
        line(&third, "train: running:").contains("labels: s00 changed"),
        "{third}"
    );
    line(&third, "train: done:");
    let p = line(&third, "predict: running:");
    assert!(p.contains("s05: not scored by this pipeline yet"), "{p}");
    assert!(p.contains("the model changed"), "{p}");
    assert!(line(&third, "predict: done:").contains("scored s00, s01, s02, s03, s04, s05"));
    // The exported labels changed with the sixth session.
    line(&third, "export[0]: done:");
    let id05 = SessionId::new("s05").unwrap();
    assert!(
        lake.prediction_models(&site, &id05)
            .unwrap()
            .contains(&ModelId::new("m1").unwrap())
    );

    // The incremental labels equal a full recompute on a copy of the lake, bit for bit.
    let copy = env.path("lake-full");
    copy_dir(&env.lake(), &copy);
    let full = std::process::Command::new(env!("CARGO_BIN_EXE_lts"))
        .args([
            "--quiet",
            "--lake",
            s(&copy),
            "label",
            "--site",
            "lot",
            "--lambda",
            "5",
            "--full",
        ])
        .env_remove("LTS_LAKE")
        .output()
        .unwrap();
    assert!(
        full.status.success(),
        "{}",
        String::from_utf8_lossy(&full.stderr)
    );
    let full = String::from_utf8_lossy(&full.stdout);
    assert!(full.contains("full labelling of 6 sessions"), "{full}");
    let lake_full = lts_lake::Lake::open(s(&copy)).unwrap();
    let ids: Vec<SessionId> = (0..6)
        .map(|k| SessionId::new(format!("s{k:02}")).unwrap())
        .collect();
    for id in &ids {
        let a = lake.read_labels(&site, id, &ids, None).unwrap();
        let b = lake_full.read_labels(&site, id, &ids, None).unwrap();
        assert!(!a.is_empty());
        let bits = |m: &lts_core::LabelMap| {
            m.label
                .iter()
                .zip(&m.max_d)
                .map(|(l, d)| (l.to_bits(), d.to_bits()))
                .collect::<Vec<_>>()
        };
        let (x, y) = (bits(&a), bits(&b));
        assert_eq!(x.len(), y.len(), "{id}: label counts differ");
        let differ = x.iter().zip(&y).filter(|(p, q)| p != q).count();
        assert_eq!(
            differ, 0,
            "{id}: {differ} labels differ from the full recompute"
        );
        assert_eq!(a.argmax, b.argmax);
        assert_eq!(a.n_sessions, b.n_sessions);
    }

    // A deleted output is written again, and nothing else runs.
    std::fs::remove_file(env.path("out/s01.labels.ply")).unwrap();
    let before = versions(&lake);
    let fourth = env.ok(&["run", s(&file)]);
    assert!(
        line(&fourth, "export[0]: running:").contains("out changed"),
        "{fourth}"
    );
    assert!(
        fourth.contains("pipeline site: 1 stages ran, 6 skipped"),
        "{fourth}"
    );
    assert!(env.path("out/s01.labels.ply").is_file());
    assert_eq!(versions(&lake), before);
    eprintln!("pipeline test: {:.1} s", t0.elapsed().as_secs_f64());
}

#[test]
fn bad_pipeline_files_fail_with_one_line_naming_file_and_key() {
    let env = Env::new();
    std::fs::write(env.path("a.mcap"), b"not used").unwrap();
    let cases = [
        (
            "site = \"lot\"\n[[sources.files]]\npath = \"a.mcap\"\n[ingest]\n[train]\nout = \"m\"\nepocs = 3\n",
            "line 7: key `train.epocs`: unknown field `epocs`",
        ),
        (
            "site = \"lot\"\n[[sources.files]]\npath = \"a.mcap\"\n[[sources.files]]\npath = \"missing.mcap\"\n[ingest]\n",
            "sources.files[1].path: ",
        ),
        (
            "site = \"lot\"\nbogus = 1\n",
            "line 2: key `bogus`: unknown field `bogus`",
        ),
        (
            "site = \"lot\"\n[[sources.files]]\npath = \"a.mcap\"\nsesion = \"x\"\n",
            "key `sources.files[0].sesion`",
        ),
        (
            "site = \"lot\"\n[[sources.files]]\npath = \"a.mcap\"\nrecorded_at = \"yesterday\"\n",
            "sources.files[0].recorded_at: \"yesterday\" is not an RFC 3339 time",
        ),
        (
            "site = \"lot\"\n[predict]\n",
            "predict.model: needed when the pipeline has no [train] stage",
        ),
    ];
    for (k, (text, want)) in cases.iter().enumerate() {
        let file = env.path(&format!("bad{k}.toml"));
        std::fs::write(&file, text).unwrap();
        let before = std::fs::read_dir(env.dir.path()).unwrap().count();
        let err = env.fails(&["run", s(&file)]);
        assert!(err.contains(&format!("bad{k}.toml")), "{err}");
        assert!(err.contains(want), "want {want:?} in {err}");
        if k == 1 {
            assert!(err.contains("missing.mcap: no such file"), "{err}");
        }
        // A bad file is refused before anything is opened or written.
        assert_eq!(std::fs::read_dir(env.dir.path()).unwrap().count(), before);
        assert!(!env.lake().exists());
    }
}
