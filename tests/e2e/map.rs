//! `lts map`: the map after sessions added one by one equals the map of a lake that got them
//! all at once, bit for bit; an earlier version of the table is the map as it stood then; an
//! unchanged site writes nothing; the export reads back in PLY, PCD and Parquet with its fields.

use crate::util::{Env, ingest_prepare, s, simulate_tiny};
use lts_core::{LongTermMap, MapLayer, SiteId};
use lts_lake::schema::MAPS;

fn site() -> SiteId {
    SiteId::new("lot").unwrap()
}

fn map_of(env: &Env) -> (i64, LongTermMap) {
    let (c, m) = env.open_lake().read_map(&site(), None).unwrap().unwrap();
    (c.version, m)
}

#[test]
fn map_updated_session_by_session_equals_the_map_built_at_once() {
    let one_by_one = Env::new();
    let sim = simulate_tiny(&one_by_one, serde_json::json!({}), 4, 9);
    let none = one_by_one.fails(&["map", "--site", "lot"]);
    assert!(none.contains("no labels yet"), "{none}");

    ingest_prepare(&one_by_one, &sim, 0..3);
    one_by_one.ok(&["label", "--site", "lot"]);
    let first = one_by_one.ok(&["map", "--site", "lot"]);
    assert!(first.contains("from 3 sessions"), "{first}");
    let (v3, m3) = map_of(&one_by_one);
    let again = one_by_one.ok(&["map", "--site", "lot"]);
    assert!(again.contains("up to date"), "{again}");
    assert_eq!(
        map_of(&one_by_one).0,
        v3,
        "an unchanged site must not commit"
    );

    ingest_prepare(&one_by_one, &sim, 3..4);
    let inc = one_by_one.ok(&["label", "--site", "lot"]);
    assert!(inc.contains("incremental"), "{inc}");
    let fourth = one_by_one.ok(&["map", "--site", "lot"]);
    assert!(fourth.contains("from 4 sessions"), "{fourth}");
    let (v4, m4) = map_of(&one_by_one);
    assert_eq!(v4, v3 + 1, "one commit per update");

    // Time travel: the table at the first update's version is the map of three sessions.
    let lake = one_by_one.open_lake();
    let (c, then) = lake.read_map(&site(), Some(v3)).unwrap().unwrap();
    assert_eq!(c.version, v3);
    assert_eq!(then, m3);
    assert_eq!(then.sessions.len(), 3);

    // The map's history: every tile at both versions, their voxels adding up to each map.
    let csv = one_by_one.ok(&[
        "history", "--site", "lot", "--what", "map", "--format", "csv",
    ]);
    let mut per_version: std::collections::BTreeMap<i64, (usize, usize)> = Default::default();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let e = per_version.entry(f[2].parse().unwrap()).or_default();
        e.0 = f[4].parse().unwrap();
        e.1 += f[5].parse::<usize>().unwrap();
    }
    assert_eq!(
        per_version.into_iter().collect::<Vec<_>>(),
        vec![(v3, (3, m3.len())), (v4, (4, m4.len()))],
        "{csv}"
    );

    // The same four sessions in a lake that got them at once, through a pipeline file.
    let at_once = Env::new();
    let file = at_once.path("site.toml");
    std::fs::write(
        &file,
        format!(
            "site = \"lot\"\nlake = \"lake\"\n[sources]\nfolder = \"{}\"\n[ingest]\nvoxel = 0.05\n\
             [prep]\n[register]\n[label]\n[map]\nvoxel = 0.2\n[[export]]\nwhat = \"map\"\nlayer = \"all\"\nout = \"map.ply\"\n",
            s(&sim)
        ),
    )
    .unwrap();
    let ran = at_once.ok(&["run", s(&file)]);
    assert!(
        ran.contains("map: done:") && ran.contains("from 4 sessions"),
        "{ran}"
    );
    let again = at_once.ok(&["run", s(&file)]);
    assert!(again.contains("map: skipped:"), "{again}");
    assert_eq!(
        lts_formats::ply::read_ply(&at_once.path("map.ply"))
            .unwrap()
            .len(),
        m4.len()
    );
    let (_, full) = map_of(&at_once);
    assert_eq!(m4.sessions, full.sessions);
    assert_eq!(m4.len(), full.len());
    let bits = |m: &LongTermMap| -> Vec<[u32; 4]> {
        (0..m.len())
            .map(|i| {
                [
                    m.xyz[i][0].to_bits(),
                    m.xyz[i][1].to_bits(),
                    m.xyz[i][2].to_bits(),
                    m.stability[i].to_bits(),
                ]
            })
            .collect()
    };
    assert_eq!(
        bits(&m4),
        bits(&full),
        "incremental map differs from the full build"
    );
    assert_eq!(m4, full);

    // Both layers are there, and every voxel's sessions end with its last and start with its
    // first; the latest layer is what the last session saw.
    let stable = m4.layer.iter().filter(|l| **l == MapLayer::Stable).count();
    assert!(
        stable > m4.len() / 4 && stable < m4.len(),
        "{stable} of {}",
        m4.len()
    );
    for i in 0..m4.len() {
        assert!(m4.n_sessions(i) >= 1);
        if m4.layer[i] == MapLayer::Latest {
            assert_eq!(m4.last_seen(i), Some(3));
        } else {
            assert!(m4.n_sessions(i) >= 2 && m4.stability[i] < 0.5);
        }
    }
    // A fifth of the stable voxels, at least, were seen by the first session and every later one.
    let everywhere = (0..m4.len())
        .filter(|&i| m4.layer[i] == MapLayer::Stable && m4.n_sessions(i) == 4)
        .count();
    assert!(everywhere * 5 > stable, "{everywhere} of {stable}");

    // The export: the stable layer by default, both with --layer all; world coordinates.
    let rec = lake
        .sessions(Some(&site()))
        .unwrap()
        .into_iter()
        .find(|r| r.session.as_str() == "s00")
        .unwrap();
    let frame = rec.local_frame();
    let ply = one_by_one.path("map.ply");
    let said = one_by_one.ok(&["export", "--site", "lot", "--what", "map", "--out", s(&ply)]);
    assert!(
        said.contains(&format!("wrote {stable} points of the map of lot")),
        "{said}"
    );
    let back = lts_formats::ply::read_ply(&ply).unwrap();
    assert_eq!(back.len(), stable);
    let st = &back.scalar("scalar_stability").unwrap().values;
    let layer = &back.scalar("scalar_layer").unwrap().values;
    let seen = &back.scalar("scalar_n_sessions").unwrap().values;
    let kept: Vec<usize> = (0..m4.len())
        .filter(|&i| m4.layer[i] == MapLayer::Stable)
        .collect();
    for (k, &i) in kept.iter().enumerate() {
        let w = frame.to_world(m4.xyz[i]);
        for a in 0..3 {
            assert!(
                (back.xyz[k][a] - w[a]).abs() < 1e-3,
                "{:?} {w:?}",
                back.xyz[k]
            );
        }
        assert_eq!(st[k] as f32, m4.stability[i]);
        assert_eq!(layer[k], 0.0);
        assert_eq!(seen[k], m4.n_sessions(i) as f64);
    }
    let pcd = one_by_one.path("map.pcd");
    one_by_one.ok(&[
        "export",
        "--site",
        "lot",
        "--what",
        "map",
        "--layer",
        "all",
        "--out",
        s(&pcd),
    ]);
    let back = lts_formats::pcd::read_pcd(&pcd).unwrap();
    assert_eq!(back.points.len(), m4.len());
    assert!(back.viewpoint.translation.vector.norm() == 0.0);
    let layer = &back.points.scalar("layer").unwrap().values;
    assert_eq!(
        layer.iter().filter(|l| **l == 0.0).count(),
        stable,
        "PCD layer field"
    );
    assert!(back.points.scalar("stability").is_some());
    let parquet = one_by_one.path("map.parquet");
    one_by_one.ok(&[
        "export",
        "--site",
        "lot",
        "--what",
        "map",
        "--out",
        s(&parquet),
    ]);
    let file = std::fs::File::open(&parquet).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let mut rows = 0;
    for b in reader {
        let b = b.unwrap();
        for c in ["x", "y", "z", "stability", "layer", "n_sessions"] {
            assert!(b.column_by_name(c).is_some(), "parquet column {c}");
        }
        rows += b.num_rows();
    }
    assert_eq!(rows, stable);

    // SQL sees the table, and its time travel gives the three-session map.
    #[cfg(feature = "sql")]
    {
        let q = "SELECT layer, count(*) AS n FROM maps WHERE site = 'lot' GROUP BY layer ORDER BY layer";
        let now = one_by_one.ok(&["sql", q, "--format", "csv"]);
        let latest = m4.len() - stable;
        assert_eq!(
            now.trim(),
            format!("layer,n\nlatest,{latest}\nstable,{stable}"),
            "{now}"
        );
        let v = format!("maps={v3}");
        let then = one_by_one.ok(&[
            "sql",
            "SELECT count(*) AS n FROM maps",
            "--format",
            "csv",
            "--version",
            &v,
        ]);
        assert_eq!(then.trim(), format!("n\n{}", m3.len()), "{then}");
    }

    // Bad input: a session export without a session, a map of a site without one.
    let e = one_by_one.fails(&["export", "--site", "lot", "--out", s(&ply)]);
    assert!(e.contains("--session"), "{e}");
    let e = one_by_one.fails(&[
        "export",
        "--site",
        "nowhere",
        "--what",
        "map",
        "--out",
        s(&ply),
    ]);
    assert!(e.contains("no map yet"), "{e}");
    let e = one_by_one.fails(&["map", "--site", "lot", "--voxel", "0"]);
    assert!(e.contains("voxel"), "{e}");
    assert_eq!(
        lake.table_version(&MAPS).unwrap(),
        v4,
        "refused runs must not commit"
    );
}
