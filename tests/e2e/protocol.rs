//! `lts run` on a `[protocol]` pipeline (the paper's protocol, as `pipelines/paper.toml`): two
//! tiny simulated areas are built, both networks of two experiments trained and run, the report
//! written from the lake; a second run does nothing; other epochs retrain and report again
//! without rebuilding the areas; bad protocol tables fail with one line naming the key.

use crate::util::{Env, s, tiny_config};
use lts_core::{ModelId, SessionId, SiteId};

fn protocol(epochs: usize) -> String {
    format!(
        r#"name = "paper-test"
lake = "lake"

[protocol]
out = "out"
config = "tiny"
epochs = {epochs}
maps_per_area = 1

[[protocol.areas]]
site = "a1"
seed = 3
config = "area.json"
sessions = 3

[[protocol.areas]]
site = "a2"
seed = 4
config = "area.json"
sessions = 3
"#
    )
}

#[test]
fn a_protocol_pipeline_reports_and_reruns_only_what_changed() {
    let env = Env::new();
    std::fs::copy(tiny_config(), env.path("area.json")).unwrap();
    let file = env.path("paper.toml");
    std::fs::write(&file, protocol(1)).unwrap();

    let first = env.ok(&["run", s(&file)]);
    for stage in [
        "area a1: running",
        "area a2: running",
        "experiment exp1: running",
        "experiment exp2: running",
        "report: running",
    ] {
        assert!(first.contains(stage), "{stage}:\n{first}");
    }
    assert!(first.contains("5 stages ran, 0 skipped"), "{first}");
    let out = env.path("out");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let labels = report["labels"].as_array().unwrap();
    assert_eq!(labels.len(), 6, "a row per session of both areas");
    for r in labels {
        for k in ["roc_auc", "roc_auc_moved"] {
            let auc = r[k].as_f64().unwrap();
            assert!(auc > 0.5 && auc <= 1.0, "{k}: {r}");
        }
    }
    // One map of each area besides the training map, for each experiment.
    let preds = report["predictions"].as_array().unwrap();
    assert_eq!(preds.len(), 4, "{preds:?}");
    for r in preds {
        assert!(r["points"].as_u64().unwrap() > 0, "{r}");
        assert!(!r["trained_on_it"].as_bool().unwrap(), "{r}");
        for k in ["lts_net_miou", "baseline_miou"] {
            let v = r[k].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&v), "{k}: {r}");
        }
    }
    // Table 3: every area's localisation rows, both targets, with successes no more than trials.
    let loc = report["localisation"].as_array().unwrap();
    for area in ["a1", "a2"] {
        for target in ["reference session", "stable layer"] {
            let rows: Vec<_> = loc
                .iter()
                .filter(|r| r["site"] == area && r["target"] == target)
                .collect();
            assert!(!rows.is_empty(), "{area} {target}: {loc:?}");
            for r in rows {
                assert!(r["successes"].as_u64() <= r["trials"].as_u64(), "{r}");
                assert!(r["trials"].as_u64().unwrap() > 0, "{r}");
            }
        }
    }
    // Table 4: the labels' and the map's rows always; DUFOMap's where the Python has it.
    let peers = report["peers"].as_array().unwrap();
    let has = |m: &str| {
        peers
            .iter()
            .any(|r| r["method"].as_str().unwrap().starts_with(m))
    };
    assert!(
        has("labels >= 0.5") && has("outside the map's stable layer"),
        "{peers:?}"
    );
    for r in peers {
        for k in ["sa", "da"] {
            let v = r[k].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&v), "{k}: {r}");
        }
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert_eq!(
        has("DUFOMap"),
        lts_pipeline::protocol::dufomap::unavailable().is_none(),
        "DUFOMap rows exactly when it can run:\n{md}"
    );
    assert!(
        md.contains("## Table 1")
            && md.contains("cars that never move left out")
            && md.contains("## Table 2")
            && md.contains("## Table 3")
            && md.contains("## Table 4"),
        "{md}"
    );
    for f in [
        "figures/roc_labels_a1.png",
        "figures/roc_labels_a2.png",
        "figures/roc_predictions_a2.png",
        "a1.rrd",
        "a2.rrd",
        "models/exp1/lts-net/model.json",
        "models/exp2/baseline/model.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // The report's predictions are the lake's.
    let lake = lts_lake::Lake::open(s(&env.path("lake"))).unwrap();
    let p = lake
        .read_predictions(
            &SiteId::new("a2").unwrap(),
            &SessionId::new(preds[1]["session"].as_str().unwrap()).unwrap(),
            &ModelId::new("exp1-lts-net").unwrap(),
        )
        .unwrap();
    assert!(!p.is_empty());

    let again = env.ok(&["run", s(&file)]);
    assert!(again.contains("0 stages ran, 5 skipped"), "{again}");

    // Other epochs: the areas stay, both experiments and the report run again.
    std::fs::write(&file, protocol(2)).unwrap();
    let third = env.ok(&["run", s(&file)]);
    for stage in ["area a1: skipped", "area a2: skipped"] {
        assert!(third.contains(stage), "{stage}:\n{third}");
    }
    assert!(third.contains("3 stages ran, 2 skipped"), "{third}");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("models/exp1/lts-net/model.json")).unwrap())
            .unwrap();
    assert_eq!(info["epochs"].as_u64(), Some(2));
}

#[test]
fn bad_protocol_tables_fail_with_one_line_naming_the_key() {
    let env = Env::new();
    std::fs::copy(tiny_config(), env.path("area.json")).unwrap();
    let file = env.path("bad.toml");
    for (text, key) in [
        (
            format!("site = \"x\"\n{}", protocol(1)),
            "bad.toml: site: a [protocol] pipeline names its sites",
        ),
        (
            format!(
                "{}\n[[protocol.experiments]]\nname = \"e\"\ntrain = \"a9/s00\"\n",
                protocol(1)
            ),
            "bad.toml: protocol.experiments[0].train: a9 is not one of the areas",
        ),
        (
            protocol(1).replace("seed = 4\n", "seed = 4\nsize = \"small\"\n"),
            "bad.toml: protocol.areas[1]: give `size` or `config`, not both",
        ),
        (
            protocol(1).replace("[protocol]", "[prep]\n\n[protocol]"),
            "bad.toml: prep: a [protocol] pipeline has no site stages",
        ),
    ] {
        std::fs::write(&file, &text).unwrap();
        let err = env.fails(&["run", s(&file)]);
        assert!(err.contains(key), "want {key:?}, got {err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
    }
}
