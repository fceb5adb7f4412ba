//! Nothing silently wrong: every data file carries the SHA-256 it was written with; `lts
//! verify` finds any changed byte of any table's file; a stage reading a damaged file refuses
//! it and commits nothing; `lts verify --repair` puts back, bit for bit, what the raw points, the
//! source recordings and the model reproduce, and says what it cannot.

use std::collections::BTreeMap;

use lts_lake::schema::{ALL_TABLES, LABELS, MAPS, POINTS, POSES, PREDICTIONS, PREPARED, TableSpec};
use lts_lake::{Lake, VerifyDepth, checksum};

use crate::util::{Env, ingest_prepare, s, simulate_tiny, versions};

/// Every active data file of every table, as (table, path inside the table).
pub fn data_files(lake: &Lake) -> Vec<(TableSpec, String)> {
    let mut out = Vec::new();
    for spec in ALL_TABLES {
        let root = lake.table_url(spec).unwrap();
        for (url, _) in lake.table_files(spec, None, None).unwrap().files {
            let rel = url.as_str().strip_prefix(root.as_str()).unwrap().to_owned();
            out.push((*spec, rel));
        }
    }
    out
}

/// The size of every data file of a local lake, by (table, path).
fn sizes(lake: &Lake) -> BTreeMap<(String, String), u64> {
    let root = lake.local_root().unwrap();
    data_files(lake)
        .into_iter()
        .map(|(t, p)| {
            let len = std::fs::metadata(root.join(t.name).join(&p)).unwrap().len();
            ((t.name.to_owned(), p), len)
        })
        .collect()
}

/// A small site with every table written: three sessions ingested, prepared, registered and
/// labelled, its map, a tiny model trained on one and predictions for another.
pub fn site_with_every_table(env: &Env) {
    let sim = simulate_tiny(env, serde_json::json!({}), 3, 11);
    ingest_prepare(env, &sim, 0..3);
    env.ok(&["label", "--site", "lot"]);
    env.ok(&["map", "--site", "lot"]);
    let model = env.path("model");
    env.ok(&[
        "train",
        "--site",
        "lot",
        "--sessions",
        "s00",
        "--config",
        "tiny",
        "--epochs",
        "1",
        "--out",
        s(&model),
    ]);
    env.ok(&[
        "predict",
        "--model",
        s(&model),
        "--site",
        "lot",
        "--session",
        "s02",
    ]);
}

/// A small xorshift for reproducible offsets.
struct Offsets(u64);

impl Offsets {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

#[test]
fn verify_finds_every_flipped_byte_of_every_table() {
    let env = Env::new();
    site_with_every_table(&env);
    let lake = env.open_lake();
    let files = data_files(&lake);
    for spec in ALL_TABLES {
        assert!(
            files.iter().any(|(t, _)| t.name == spec.name),
            "no {} file written",
            spec.name
        );
    }
    for (t, p) in &files {
        assert!(
            checksum::recorded(p).is_some(),
            "{}/{p} has no checksum in its name",
            t.name
        );
    }
    let sound = lake.verify(None, VerifyDepth::Full, false).unwrap();
    assert!(sound.problems.is_empty(), "{:?}", sound.problems);
    assert_eq!(sound.checksummed, files.len());
    assert!(sound.unverifiable.is_empty());
    let sizes = sizes(&lake);
    let mut rng = Offsets(0x9e37_79b9_7f4a_7c15);
    for (t, p) in &files {
        let len = sizes[&(t.name.to_owned(), p.clone())];
        for _ in 0..50 {
            let offset = rng.next() % len;
            let mask = (rng.next() % 255 + 1) as u8;
            lts_lake::testing::flip_byte(&lake, t, p, offset, mask).unwrap();
            let rep = lake.verify(None, VerifyDepth::Full, false).unwrap();
            lts_lake::testing::flip_byte(&lake, t, p, offset, mask).unwrap();
            assert!(
                rep.damaged
                    .iter()
                    .any(|d| d.table == t.name && &d.path == p),
                "byte {offset} of {}/{p} changed (^{mask:#04x}) and verify did not report it: {:?}",
                t.name,
                rep.problems
            );
            assert_eq!(rep.damaged.len(), 1, "{:?}", rep.problems);
        }
    }
    // Restored, the lake is sound again; --quick checks presence and size only.
    env.ok(&["verify"]);
    let quick = env.ok(&["verify", "--quick"]);
    assert!(quick.contains("present with their sizes"), "{quick}");
}

#[test]
fn damage_is_refused_by_reads_and_repaired_bit_for_bit() {
    let env = Env::new();
    site_with_every_table(&env);
    let lake = env.open_lake();
    let files = data_files(&lake);
    let pick = |spec: &TableSpec, session: &str| -> String {
        files
            .iter()
            .find(|(t, p)| t.name == spec.name && p.contains(&format!("session={session}/")))
            .map(|(_, p)| p.clone())
            .unwrap_or_else(|| panic!("no {} file of {session}", spec.name))
    };
    let prepared = pick(&PREPARED, "s01");
    // A stage that reads the damaged file refuses it, naming it, and commits nothing.
    lts_lake::testing::flip_byte(&lake, &PREPARED, &prepared, 200, 0x40).unwrap();
    let before = versions(&lake);
    let err = env.fails(&["label", "--site", "lot", "--full"]);
    assert!(err.contains("damaged") && err.contains(&prepared), "{err}");
    assert_eq!(
        versions(&lake),
        before,
        "a commit was made from a damaged file"
    );
    let err = env.fails(&["verify"]);
    assert!(err.contains(&prepared) && err.contains("--repair"), "{err}");

    // Damage one file of every table a repair can rebuild.
    let targets = [
        (PREPARED, prepared),
        (LABELS, pick(&LABELS, "s02")),
        (POINTS, pick(&POINTS, "s00")),
        (POSES, pick(&POSES, "s01")),
        (PREDICTIONS, pick(&PREDICTIONS, "s02")),
        (
            MAPS,
            files
                .iter()
                .find(|(t, _)| t.name == MAPS.name)
                .map(|(_, p)| p.clone())
                .unwrap(),
        ),
    ];
    for (t, p) in &targets[1..] {
        lts_lake::testing::flip_byte(&lake, t, p, 123, 0x01).unwrap();
    }
    let rep = lake.verify(None, VerifyDepth::Full, false).unwrap();
    assert_eq!(rep.damaged.len(), 6, "{:?}", rep.problems);

    // The repair puts back every one, bit for bit, without a commit.
    let text = env.ok(&["verify", "--repair"]);
    for (t, p) in &targets {
        assert!(
            text.contains(&format!("REPAIRED {}/{p}", t.name)),
            "{}/{p} not repaired:\n{text}",
            t.name
        );
    }
    let rep = lake.verify(None, VerifyDepth::Full, true).unwrap();
    assert!(rep.problems.is_empty(), "{:?}", rep.problems);
    assert_eq!(versions(&lake), before, "the repair committed something");

    // Predictions whose model folder is gone cannot be rebuilt: the repair says what to run.
    let predictions = &targets[4].1;
    lts_lake::testing::flip_byte(&lake, &PREDICTIONS, predictions, 99, 0x10).unwrap();
    std::fs::rename(env.path("model"), env.path("model-moved")).unwrap();
    let out = env.lts(&["verify", "--repair"]);
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains(&format!("CANNOT   predictions/{predictions}"))
            && text.contains("not there any more")
            && text.contains("lts predict"),
        "{text}"
    );
    lts_lake::testing::flip_byte(&lake, &PREDICTIONS, predictions, 99, 0x10).unwrap();
    env.ok(&["verify"]);
    // And the stage that refused the file runs.
    env.ok(&["label", "--site", "lot", "--full"]);
}

#[test]
fn a_raw_file_whose_source_changed_is_not_repaired() {
    let env = Env::new();
    let sim = simulate_tiny(&env, serde_json::json!({}), 2, 5);
    ingest_prepare(&env, &sim, 0..2);
    let lake = env.open_lake();
    let points = data_files(&lake)
        .into_iter()
        .find(|(t, _)| t.name == POINTS.name)
        .map(|(_, p)| p)
        .unwrap();
    lts_lake::testing::flip_byte(&lake, &POINTS, &points, 64, 0x02).unwrap();
    let session = if points.contains("session=s00/") {
        "s00"
    } else {
        "s01"
    };
    // The recording changed after it was ingested: the repair must not trust it.
    let src = sim.join(format!("{session}.mcap"));
    let mut bytes = std::fs::read(&src).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(&src, bytes).unwrap();
    let out = env.lts(&["verify", "--repair", "--no-sources"]);
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains(&format!("CANNOT   points/{points}")) && text.contains("changed since"),
        "{text}"
    );
}
