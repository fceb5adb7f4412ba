//! `lts view` on a simulated site: the `.rrd` it saves holds every session's labels, ground,
//! outliers and trajectory on the session timeline with the lake's point counts and the label
//! colours, the per-tile history and the job logs; the official `rerun` binary of the same
//! version accepts the file (skipped with a note when it is not on PATH); decimation, `--session`,
//! `--png`, an unlabelled site and the errors behave.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::util::{Env, s, simulated_site};
use lts_core::{ModelId, PredictionMap, SessionId, SiteId};
use lts_lake::stages::LabelStage;

/// Runs `rerun rrd verify FILE` when the binary is on PATH; false (with a note) when it is not.
fn rerun_verifies(file: &Path) -> bool {
    let Ok(out) = Command::new("rerun")
        .args(["rrd", "verify"])
        .arg(file)
        .output()
    else {
        eprintln!("note: the rerun binary is not on PATH; skipping `rerun rrd verify`");
        return false;
    };
    assert!(
        out.status.success(),
        "rerun rrd verify {} failed: {}{}",
        file.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let stats = Command::new("rerun")
        .args(["rrd", "stats"])
        .arg(file)
        .output()
        .unwrap();
    assert!(
        stats.status.success(),
        "rerun rrd stats failed: {}",
        String::from_utf8_lossy(&stats.stderr)
    );
    true
}

#[test]
fn view_saves_a_recording_that_rerun_reads() {
    let env = Env::new();
    simulated_site(&env, serde_json::json!({}), 3, 5);
    env.ok(&["prep", "--site", "lot"]);
    env.ok(&["register", "--site", "lot"]);
    env.ok(&["label", "--site", "lot"]);
    // A model's predictions for s01 (as `lts predict` stores them): shown per model.
    let lake = env.open_lake();
    let site = SiteId::new("lot").unwrap();
    let s01 = SessionId::new("s01").unwrap();
    let ids: Vec<SessionId> = ["s00", "s01", "s02"]
        .iter()
        .map(|s| SessionId::new(*s).unwrap())
        .collect();
    let l01 = lake.read_labels(&site, &s01, &ids, None).unwrap();
    let prediction = PredictionMap {
        xyz: l01.xyz.clone(),
        score: l01.label.iter().map(|v| 1.0 - v).collect(),
        votes: vec![1; l01.len()],
    };
    let model = ModelId::new("m1").unwrap();
    lake.write_predictions(&site, &s01, &model, &prediction, &HashMap::new())
        .unwrap();

    let rrd = env.path("out.rrd");
    let png = env.path("top.png");
    let t0 = Instant::now();
    let stdout = env.ok(&["view", "--site", "lot", "--save", s(&rrd), "--png", s(&png)]);
    eprintln!(
        "lts view --save took {:.2} s: {stdout}",
        t0.elapsed().as_secs_f64()
    );
    assert!(stdout.contains("3 sessions"), "{stdout}");
    // Atomic: the file and the picture, no temporary left beside them.
    let names: Vec<String> = std::fs::read_dir(env.dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        !names.iter().any(|n| n.contains(".tmp-")),
        "temporary files left: {names:?}"
    );
    let png_bytes = std::fs::read(&png).unwrap();
    assert_eq!(&png_bytes[1..4], b"PNG");

    let verified = rerun_verifies(&rrd);
    eprintln!(
        "rerun rrd verify: {}",
        if verified { "ok" } else { "skipped" }
    );

    // Read it back and compare with the lake.
    let sum = lts_viz::inspect::read_rrd(&rrd).unwrap();
    assert_eq!(sum.application_id.as_deref(), Some("lts"));
    assert!(sum.timelines.contains("session"), "{:?}", sum.timelines);
    assert!(sum.timelines.contains("session_index"));
    assert!(
        sum.blueprint_activated && !sum.blueprint_entities.is_empty(),
        "no blueprint"
    );
    let records = lake.sessions(Some(&site)).unwrap();
    assert_eq!(records.len(), 3);
    let mut times = Vec::new();
    for r in &records {
        let id = r.session.as_str();
        let stage: LabelStage = r.stage("label").unwrap();
        let ids: Vec<SessionId> = stage
            .sessions
            .iter()
            .map(|s| SessionId::new(s).unwrap())
            .collect();
        let labels = lake.read_labels(&site, &r.session, &ids, None).unwrap();
        let prepared = lake.read_prepared(&site, &r.session).unwrap();
        let ground = prepared.ground.iter().filter(|g| **g).count();
        let outliers = (0..prepared.len())
            .filter(|&i| !prepared.ground[i] && prepared.outlier[i])
            .count();
        let e = sum
            .entity(&format!("site/{id}/labels"))
            .unwrap_or_else(|| panic!("no labels entity for {id}: {:?}", sum.entities.keys()));
        assert_eq!(e.points.len(), labels.len(), "{id} labels");
        assert!(e.archetypes.contains("rerun.archetypes.Points3D"));
        assert!(e.timelines.contains("session") && e.timelines.contains("session_index"));
        let t = r.recorded_at.timestamp_nanos_opt().unwrap();
        assert_eq!(
            e.session_times,
            vec![t],
            "{id} logged at its recording time"
        );
        times.push(t);
        // Colours: the label colormap, point by point, on the reference-frame positions.
        assert_eq!(e.colors.len(), labels.len());
        for k in 0..labels.len() {
            assert_eq!(
                e.colors[k],
                lts_report::colormap::stability_color(labels.label[k]),
                "{id} point {k}"
            );
            assert_eq!(e.points[k], labels.xyz[k], "{id} point {k}");
        }
        let g = sum.entity(&format!("site/{id}/ground")).unwrap();
        assert_eq!(g.points.len(), ground, "{id} ground");
        assert!(g.colors.iter().all(|c| *c == lts_viz::GROUND_COLOR));
        let o = sum.entity(&format!("site/{id}/outliers")).unwrap();
        assert_eq!(o.points.len(), outliers, "{id} outliers");
        let poses = lake.read_poses(&site, &r.session, None).unwrap();
        let tr = sum.entity(&format!("site/{id}/trajectory")).unwrap();
        assert_eq!(tr.line_vertices, poses.len(), "{id} trajectory");
        assert!(tr.archetypes.contains("rerun.archetypes.LineStrips3D"));
    }
    assert!(
        times.windows(2).all(|w| w[0] < w[1]),
        "sessions in time order"
    );
    let p = sum.entity("site/s01/prediction/m1").unwrap();
    assert_eq!(p.points.len(), prediction.len());
    for k in 0..prediction.len() {
        assert_eq!(
            p.colors[k],
            lts_report::colormap::stability_color(prediction.score[k])
        );
    }
    assert!(sum.entity("site/s00/prediction/m1").is_none());
    // Each session is cleared when the next one starts.
    let clear = sum.entity("site/s00").unwrap();
    assert!(clear.archetypes.contains("rerun.archetypes.Clear"));
    assert_eq!(clear.session_times, vec![times[1]]);

    // The history: one series per tile, one value per labelled session.
    let history: Vec<_> = sum
        .entities
        .iter()
        .filter(|(k, _)| k.starts_with("/history/tile_") && k.ends_with("/mean_label"))
        .collect();
    assert!(!history.is_empty());
    for (k, e) in &history {
        assert!(!e.scalars.is_empty(), "{k}");
        assert!(e.scalars.iter().all(|v| (0.0..=1.0).contains(v)), "{k}");
        assert!(e.session_times.iter().all(|t| times.contains(t)), "{k}");
    }
    let rows = lake
        .label_history(
            &site,
            &lts_lake::HistoryQuery {
                tile_m: 10.0,
                bbox: None,
                threshold: 0.5,
            },
        )
        .unwrap();
    let values: usize = history.iter().map(|(_, e)| e.scalars.len()).sum();
    assert_eq!(values, rows.len());

    // What each job did.
    let jobs = sum.entity("jobs").unwrap();
    assert!(jobs.archetypes.contains("rerun.archetypes.TextLog"));
    for needle in [
        "s00 ingest",
        "s01 prep",
        "s02 register to s00",
        "s02 label",
        "s01 predict with model m1",
        "label run",
    ] {
        assert!(
            jobs.texts.iter().any(|t| t.contains(needle)),
            "no job line with {needle:?}: {:?}",
            jobs.texts
        );
    }

    // Decimation: at most N points per entity, evenly; --full sends all.
    let small = env.path("small.rrd");
    let said = env.ok(&[
        "view",
        "--site",
        "lot",
        "--save",
        s(&small),
        "--max-points",
        "1000",
    ]);
    assert!(said.contains("decimated to 1000 points"), "{said}");
    let dec = lts_viz::inspect::read_rrd(&small).unwrap();
    for (k, e) in &dec.entities {
        assert!(e.points.len() <= 1000, "{k}: {} points", e.points.len());
    }
    let full_labels = sum.entity("site/s01/labels").unwrap();
    let dec_labels = dec.entity("site/s01/labels").unwrap();
    assert_eq!(dec_labels.points.len(), 1000.min(full_labels.points.len()));
    let full = env.path("full.rrd");
    env.ok(&[
        "view",
        "--site",
        "lot",
        "--save",
        s(&full),
        "--max-points",
        "10",
        "--full",
    ]);
    let all = lts_viz::inspect::read_rrd(&full).unwrap();
    assert_eq!(all.points_under("site"), sum.points_under("site"));

    // One session.
    let one = env.path("one.rrd");
    env.ok(&[
        "view",
        "--site",
        "lot",
        "--session",
        "s01",
        "--save",
        s(&one),
    ]);
    let one = lts_viz::inspect::read_rrd(&one).unwrap();
    assert!(one.entity("site/s01/labels").is_some());
    assert!(
        !one.entities
            .keys()
            .any(|k| k.starts_with("/site/s00") || k.starts_with("/site/s02")),
        "{:?}",
        one.entities.keys()
    );

    // Errors: one line naming the problem; nothing written.
    let bad = env.path("bad.rrd");
    let e = env.fails(&["view", "--site", "nope", "--save", s(&bad)]);
    assert!(e.contains("site nope"), "{e}");
    let e = env.fails(&[
        "view",
        "--site",
        "lot",
        "--session",
        "s09",
        "--save",
        s(&bad),
    ]);
    assert!(e.contains("s09"), "{e}");
    let e = env.fails(&[
        "view",
        "--site",
        "lot",
        "--save",
        s(&env.path("no/such/folder/x.rrd")),
    ]);
    assert!(e.contains("does not exist"), "{e}");
    assert!(!bad.exists());
}

#[test]
fn a_site_without_labels_is_shown_in_a_neutral_colour_with_a_warning() {
    let env = Env::new();
    simulated_site(&env, serde_json::json!({}), 1, 6);
    env.ok(&["prep", "--site", "lot"]);
    let rrd = env.path("raw.rrd");
    let out = env.lts(&["view", "--site", "lot", "--save", s(&rrd)]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("no labels yet"), "{stderr}");
    let sum = lts_viz::inspect::read_rrd(&rrd).unwrap();
    let p = sum.entity("site/s00/points").unwrap();
    assert!(!p.points.is_empty());
    assert!(p.colors.iter().all(|c| *c == lts_viz::UNLABELLED_COLOR));
    assert!(sum.entity("site/s00/labels").is_none());
    assert!(sum.entity("site/s00/ground").is_some());
    rerun_verifies(&rrd);
}

#[test]
fn connect_streams_to_a_running_rerun_server() {
    if Command::new("rerun").arg("--version").output().is_err() {
        eprintln!("note: the rerun binary is not on PATH; skipping the --connect test");
        return;
    }
    let env = Env::new();
    simulated_site(&env, serde_json::json!({}), 1, 7);
    env.ok(&["prep", "--site", "lot"]);
    // A free port, then `rerun --test-receive` on it: it exits 0 once a client sent data and
    // went away, non-zero when nothing came.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut server = Command::new("rerun")
        .args(["--test-receive", "--bind", "127.0.0.1", "--port"])
        .arg(port.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "rerun never listened"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let out = env.ok(&["view", "--site", "lot", "--connect", &url]);
    assert!(out.contains(&format!("sent to {url}")), "{out}");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = server.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(90) {
            server.kill().unwrap();
            panic!("rerun --test-receive did not finish");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut server.stderr.take().unwrap(), &mut err).unwrap();
    assert!(status.success(), "rerun --test-receive failed: {err}");
    assert!(err.contains("Received first message"), "{err}");

    // Nobody listening any more: one error line, once the SDK gives up (about 5 s).
    let e = env.fails(&["view", "--site", "lot", "--connect", &url]);
    assert!(
        e.contains("--connect") && e.contains("unable to connect"),
        "{e}"
    );
}
