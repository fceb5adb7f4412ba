//! `lts train`, `lts predict` and `lts export --what prediction` on a tiny simulated site: a
//! model folder with weights, config, threshold and log; predictions in the lake for every
//! labelled point; a file scored with `--input`; clear errors for missing inputs.

use crate::util::{Env, s, simulated_site};

#[test]
fn train_predict_export_on_a_tiny_site() {
    let env = Env::new();
    let out = simulated_site(&env, serde_json::json!({}), 3, 5);
    env.ok(&["prep", "--site", "lot"]);
    env.ok(&["register", "--site", "lot"]);
    env.ok(&["label", "--site", "lot"]);
    let model = env.path("model");
    let msg = env.ok(&[
        "train",
        "--site",
        "lot",
        "--sessions",
        "s00",
        "--validate",
        "lot/s01",
        "--config",
        "tiny",
        "--epochs",
        "2",
        "--out",
        s(&model),
    ]);
    assert!(msg.contains("trained regression"), "{msg}");
    for f in [
        "weights.safetensors",
        "config.json",
        "model.json",
        "train_log.jsonl",
        "state.json",
    ] {
        assert!(model.join(f).is_file(), "{f} missing");
    }
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(model.join("model.json")).unwrap()).unwrap();
    let thr = info["threshold"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&thr));
    assert_eq!(info["trained_on"], serde_json::json!(["lot/s00"]));
    let log = std::fs::read_to_string(model.join("train_log.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2);
    assert!(log.contains("val_auc"));

    // Resuming a finished training with more epochs continues from epoch 2.
    let msg = env.ok(&[
        "train",
        "--site",
        "lot",
        "--sessions",
        "s00",
        "--config",
        "tiny",
        "--epochs",
        "3",
        "--resume",
        "--out",
        s(&model),
    ]);
    assert!(msg.contains("for 3 epochs"), "{msg}");
    assert_eq!(
        std::fs::read_to_string(model.join("train_log.jsonl"))
            .unwrap()
            .lines()
            .count(),
        3
    );

    // Into the lake, then out as PLY: one row per labelled point.
    env.ok(&[
        "predict",
        "--model",
        s(&model),
        "--site",
        "lot",
        "--session",
        "s02",
    ]);
    let lake = env.open_lake();
    let site = lts_core::SiteId::new("lot").unwrap();
    let s02 = lts_core::SessionId::new("s02").unwrap();
    let labels = lake.read_labels(&site, &s02, &[], None).unwrap();
    let models = lake.prediction_models(&site, &s02).unwrap();
    assert_eq!(models.len(), 1);
    let p = lake.read_predictions(&site, &s02, &models[0]).unwrap();
    assert_eq!(p.len(), labels.len());
    assert!(p.votes.iter().all(|&v| v >= 1));
    assert!(p.score.iter().all(|v| (0.0..=1.0).contains(v)));
    let ply = env.path("pred.ply");
    env.ok(&[
        "export",
        "--site",
        "lot",
        "--session",
        "s02",
        "--what",
        "prediction",
        "--out",
        s(&ply),
    ]);
    let set = lts_formats::ply::read_ply(&ply).unwrap();
    assert_eq!(set.len(), labels.len());
    assert!(set.scalar("scalar_stability").is_some());

    // A session's own recording scored with --input gets the scores the session gets: the
    // file is read, prepared and tiled as ingest and prep made the session.
    env.ok(&[
        "predict",
        "--model",
        s(&model),
        "--site",
        "lot",
        "--session",
        "s00",
    ]);
    let s00 = lts_core::SessionId::new("s00").unwrap();
    let lake = env.open_lake();
    let stored = lake.read_predictions(&site, &s00, &models[0]).unwrap();
    let own = env.path("s00-input.ply");
    env.ok(&[
        "predict",
        "--model",
        s(&model),
        "--input",
        s(&out.join("s00.mcap")),
        "--out",
        s(&own),
    ]);
    let set = lts_formats::ply::read_ply(&own).unwrap();
    let from_file = &set.scalar("scalar_stability").unwrap().values;
    assert_eq!(from_file.len(), stored.len());
    let worst = from_file
        .iter()
        .zip(&stored.score)
        .map(|(a, b)| (a - *b as f64).abs())
        .fold(0.0f64, f64::max);
    assert!(
        worst < 1e-6,
        "--input scores differ from the session's by {worst}"
    );

    // A file of points scored directly.
    let scored = env.path("truth-scored.ply");
    let msg = env.ok(&[
        "predict",
        "--model",
        s(&model),
        "--input",
        s(&out.join("s01.truth.ply")),
        "--out",
        s(&scored),
    ]);
    assert!(msg.contains("off-ground points"), "{msg}");
    assert!(lts_formats::ply::read_ply(&scored).unwrap().len() > 100);

    // An ensemble: each point's score is the mean of the models' own scores of it.
    let other = env.path("model-b");
    env.ok(&[
        "train",
        "--site",
        "lot",
        "--sessions",
        "s01",
        "--config",
        "tiny",
        "--epochs",
        "1",
        "--out",
        s(&other),
    ]);
    let scored_b = env.path("truth-scored-b.ply");
    let input = out.join("s01.truth.ply");
    env.ok(&[
        "predict",
        "--model",
        s(&other),
        "--input",
        s(&input),
        "--out",
        s(&scored_b),
    ]);
    let both = env.path("truth-scored-ensemble.ply");
    let pair = format!("{},{}", s(&model), s(&other));
    let msg = env.ok(&[
        "predict",
        "--model",
        &pair,
        "--input",
        s(&input),
        "--out",
        s(&both),
    ]);
    assert!(msg.contains("ensemble of 2 models"), "{msg}");
    let read = |p: &std::path::Path| {
        let set = lts_formats::ply::read_ply(p).unwrap();
        set.scalar("scalar_stability").unwrap().values.clone()
    };
    let (a, b, mean) = (read(&scored), read(&scored_b), read(&both));
    assert_eq!(mean.len(), a.len());
    assert!(
        a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-3),
        "two models, one function"
    );
    for ((x, y), m) in a.iter().zip(&b).zip(&mean) {
        assert!(
            (m - (x + y) / 2.0).abs() < 1e-6,
            "{m} is not the mean of {x} and {y}"
        );
    }
    let err = env.fails(&[
        "predict",
        "--model",
        &pair,
        "--site",
        "lot",
        "--session",
        "s02",
    ]);
    assert!(err.contains("--out"), "{err}");

    // Errors name what is wrong.
    let err = env.fails(&[
        "predict",
        "--model",
        s(&env.path("nope")),
        "--site",
        "lot",
        "--session",
        "s02",
    ]);
    assert!(
        err.contains("nope") && err.contains("weights.safetensors"),
        "{err}"
    );
    let err = env.fails(&[
        "train",
        "--site",
        "lot",
        "--sessions",
        "s09",
        "--config",
        "tiny",
        "--out",
        s(&env.path("m2")),
    ]);
    assert!(err.contains("s09"), "{err}");
    let err = env.fails(&[
        "train",
        "--site",
        "lot",
        "--config",
        s(&env.path("missing.toml")),
        "--out",
        s(&env.path("m3")),
    ]);
    assert!(err.contains("missing.toml"), "{err}");
}
