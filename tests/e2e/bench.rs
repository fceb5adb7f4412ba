//! `lts bench archive`: a small archive grown month by month, every stage a process of its own,
//! with a row per stage and month (time, peak memory, points), the checkpoint queries, the
//! per-stage slopes and `archive.csv`.

use crate::util::{Env, s};

#[test]
fn archive_benchmark_runs_every_stage_month_by_month() {
    let env = Env::new();
    let out = env.path("archive");
    let text = env.ok(&[
        "bench",
        "archive",
        "--sessions",
        "3",
        "--points",
        "120000",
        "--checkpoints",
        "2",
        "--out",
        s(&out),
    ]);
    let csv = std::fs::read_to_string(out.join("archive.csv")).unwrap();
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    let count = |month: &str, stage: &str| {
        rows.iter()
            .filter(|r| r[0] == month && r[1] == stage)
            .count()
    };
    for stage in ["ingest", "prep", "register"] {
        for month in ["1", "2", "3"] {
            assert_eq!(count(month, stage), 1, "{stage} of month {month}: {csv}");
        }
    }
    assert_eq!(
        count("1", "label"),
        0,
        "one session cannot be labelled: {csv}"
    );
    for stage in ["label", "map"] {
        assert_eq!(count("2", stage) + count("3", stage), 2, "{stage}: {csv}");
    }
    // Checkpoints at 2 and at the last month.
    for stage in ["history", "view --save", "verify", "vacuum"] {
        assert_eq!(count("2", stage) + count("3", stage), 2, "{stage}: {csv}");
    }
    for r in &rows {
        let seconds: f64 = r[2].parse().unwrap();
        let peak: f64 = r[3].parse().unwrap();
        let points: u64 = r[4].parse().unwrap();
        assert!(seconds > 0.0 && points > 0, "{r:?}");
        if cfg!(target_os = "linux") {
            assert!(peak > 1.0, "the child reports its peak memory: {r:?}");
        }
    }
    // The archive's points grow month by month; a session's stay a session's.
    let label_points: Vec<u64> = rows
        .iter()
        .filter(|r| r[1] == "label")
        .map(|r| r[4].parse().unwrap())
        .collect();
    assert!(label_points[1] > label_points[0], "{label_points:?}");
    assert!(
        text.contains("per stage: seconds per million points"),
        "{text}"
    );
    assert!(text.contains("monthly labelling:"), "{text}");
    assert!(out.join("view-03.rrd").is_file());
    // The second month is labelled in full, the third incrementally.
    let lake = lts_lake::Lake::open(s(&out.join("lake"))).unwrap();
    let modes: Vec<String> = lake
        .label_commits()
        .unwrap()
        .iter()
        .filter_map(|(_, m)| {
            m.get("lts.mode")
                .and_then(|v| v.as_str())
                .map(str::to_owned)
        })
        .collect();
    assert_eq!(modes, ["full", "incremental"]);
}
