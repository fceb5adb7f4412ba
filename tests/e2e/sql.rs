//! SQL over the lake (`lts sql`, feature `sql`): the tables answer by name with the counts the
//! lake's own readers give; time travel by version and by moment; every output format; `lts
//! history --engine sql` equals the native history; EXPLAIN ANALYZE reports the scan's pruning;
//! bad input fails with one line.

use crate::util::{Env, ingest_prepare, s, simulate_tiny};
use lts_core::{SessionId, SiteId};

/// (session, labelled points) as the lake's reader gives them.
fn label_counts(env: &Env, n: usize, version: Option<i64>) -> Vec<(String, usize)> {
    let lake = env.open_lake();
    let site = SiteId::new("lot").unwrap();
    let ids: Vec<SessionId> = (0..n)
        .map(|k| SessionId::new(format!("s{k:02}")).unwrap())
        .collect();
    ids.iter()
        .map(|id| {
            let m = lake.read_labels(&site, id, &ids, version).unwrap();
            (id.to_string(), m.len())
        })
        .collect()
}

/// `session,n` CSV lines into pairs.
fn parse_counts(csv: &str) -> Vec<(String, usize)> {
    csv.lines()
        .skip(1)
        .map(|l| {
            let (a, b) = l.split_once(',').unwrap();
            (a.to_owned(), b.parse().unwrap())
        })
        .collect()
}

const COUNTS: &str = "SELECT session, count(*) AS n FROM labels GROUP BY session ORDER BY session";

#[test]
fn sql_answers_travel_in_time_and_give_the_history() {
    let env = Env::new();
    let sim = simulate_tiny(&env, serde_json::json!({}), 4, 3);
    ingest_prepare(&env, &sim, 0..3);
    env.ok(&["label", "--site", "lot"]);
    let three = env
        .open_lake()
        .table_version(&lts_lake::schema::LABELS)
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1100));
    let between = chrono::Utc::now().to_rfc3339();
    std::thread::sleep(std::time::Duration::from_millis(1100));
    ingest_prepare(&env, &sim, 3..4);
    env.ok(&["label", "--site", "lot"]);

    // The labels table by name, with the counts the lake's reader gives.
    let now = parse_counts(&env.ok(&["sql", COUNTS, "--format", "csv"]));
    assert_eq!(now, label_counts(&env, 4, None));
    // Time travel: the version after three sessions, and the moment between the two runs.
    let v = format!("labels={three}");
    let then = parse_counts(&env.ok(&["sql", COUNTS, "--format", "csv", "--version", &v]));
    assert_eq!(then.len(), 3, "{then:?}");
    assert_eq!(then, label_counts(&env, 3, Some(three)));
    let as_of = parse_counts(&env.ok(&["sql", COUNTS, "--format", "csv", "--as-of", &between]));
    assert_eq!(as_of, then);

    // Every format says the same.
    let json: serde_json::Value =
        serde_json::from_str(&env.ok(&["sql", COUNTS, "--format", "json"])).unwrap();
    let from_json: Vec<(String, usize)> = json
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["session"].as_str().unwrap().to_owned(),
                r["n"].as_u64().unwrap() as usize,
            )
        })
        .collect();
    assert_eq!(from_json, now);
    let table = env.ok(&["sql", COUNTS]);
    assert!(table.contains("| session | n "), "{table}");
    let pq = env.path("counts.parquet");
    env.ok(&["sql", COUNTS, "--format", "parquet", "--out", s(&pq)]);
    let bytes = std::fs::read(&pq).unwrap();
    assert!(bytes.starts_with(b"PAR1") && bytes.ends_with(b"PAR1"));
    // Joins across tables: the catalog's point counts against the points table.
    let joined = env.ok(&[
        "sql",
        "SELECT s.session, s.num_points = count(*) AS same FROM points p JOIN sessions s \
         ON p.site = s.site AND p.session = s.session GROUP BY s.session, s.num_points ORDER BY 1",
        "--format",
        "csv",
    ]);
    assert_eq!(joined.matches(",true").count(), 4, "{joined}");

    // lts history as SQL equals the native history, with and without an area.
    for extra in [&[][..], &["--bbox", "5,5,25,20"][..]] {
        let mut args = vec![
            "history",
            "--site",
            "lot",
            "--tile-size",
            "5",
            "--format",
            "json",
        ];
        args.extend_from_slice(extra);
        let native: serde_json::Value = serde_json::from_str(&env.ok(&args)).unwrap();
        args.extend_from_slice(&["--engine", "sql"]);
        let sql: serde_json::Value = serde_json::from_str(&env.ok(&args)).unwrap();
        let (a, b) = (native.as_array().unwrap(), sql.as_array().unwrap());
        assert!(a.len() > 4, "{native}");
        assert_eq!(a.len(), b.len(), "rows: native {} sql {}", a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            for (k, vx) in x.as_object().unwrap() {
                let vy = &y[k];
                match (vx.as_f64(), vy.as_f64()) {
                    (Some(p), Some(q)) => {
                        assert!((p - q).abs() <= 1e-9 * p.abs().max(1.0), "{k}: {x} vs {y}")
                    }
                    _ => assert_eq!(vx, vy, "{k}: {x} vs {y}"),
                }
            }
        }
        // Arrival labels come from the time-travelled table: the fourth session arrived later.
        assert!(
            b.iter()
                .any(|r| r["arrival_version"].as_i64() == Some(three))
        );
        assert!(
            b.iter()
                .any(|r| r["arrival_version"].as_i64() == Some(three + 1))
        );
    }

    // EXPLAIN ANALYZE shows what the scan pruned; an area and one session of the points table.
    let plan = env.ok(&[
        "sql",
        "EXPLAIN ANALYZE SELECT count(*) FROM points WHERE session = 's01' AND x BETWEEN 0 AND 10 AND y BETWEEN 0 AND 10",
        "--format",
        "csv",
    ]);
    assert!(plan.contains("row_groups_pruned_statistics"), "{plan}");
    assert!(plan.contains("DataSourceExec"), "{plan}");

    // Bad input: one line naming what is wrong.
    let err = env.fails(&["sql", "SELECT nope FROM labels"]);
    assert!(err.contains("query:"), "{err}");
    let err = env.fails(&["sql", COUNTS, "--version", "nosuch=1"]);
    assert!(err.contains("no such table"), "{err}");
    let err = env.fails(&["sql", COUNTS, "--version", "labels=-1"]);
    assert!(err.contains("want a whole number"), "{err}");
    let err = env.fails(&["sql", COUNTS, "--format", "parquet"]);
    assert!(err.contains("--out"), "{err}");
    let err = env.fails(&["history", "--site", "lot", "--bbox", "1,2,3"]);
    assert!(err.contains("--bbox"), "{err}");
    let err = env.fails(&["sql", COUNTS, "--as-of", "yesterday"]);
    assert!(err.contains("RFC 3339"), "{err}");
}
