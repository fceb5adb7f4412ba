//! A small synthetic site, built in memory, logged to Rerun's memory sink and to an `.rrd` file,
//! then read back: entities, timelines, point counts and colours.

#![allow(clippy::unwrap_used)]

use chrono::{DateTime, TimeZone, Utc};
use lts_core::{MapLayer, ModelId, SessionId, SiteId};
use lts_lake::HistoryRow;
use lts_report::colormap::stability_color;
use lts_viz::inspect::{RrdSummary, read_rrd, summarize};
use lts_viz::topdown::{topdown_panels, topdown_png};
use lts_viz::{
    Frame, GROUND_COLOR, JobLine, Layer, LayerKind, LogOptions, OUTLIER_COLOR, SessionData,
    SiteData, blueprint, log_site,
};

fn at(day: u32) -> DateTime<Utc> {
    Utc.with_ymd_and_hms(2024, 5, day, 10, 0, 0).unwrap()
}

fn grid(n: usize, z: f32, dx: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|i| [dx + (i % 10) as f32, (i / 10) as f32, z])
        .collect()
}

fn session(id: &str, index: usize, day: u32, n: usize, model: Option<&str>) -> SessionData {
    let labels: Vec<f32> = (0..n).map(|i| i as f32 / (n - 1) as f32).collect();
    let mut layers = vec![
        Layer::new(LayerKind::Labels, grid(n, 1.0, 0.0), Some(labels)),
        Layer::new(LayerKind::Ground, grid(2 * n, 0.0, 0.0), None),
        Layer::new(LayerKind::Outliers, grid(3, 5.0, 0.0), None),
    ];
    if let Some(m) = model {
        layers.push(Layer::new(
            LayerKind::Prediction(ModelId::new(m).unwrap()),
            grid(n, 1.0, 0.0),
            Some(vec![0.25; n]),
        ));
    }
    SessionData {
        id: SessionId::new(id).unwrap(),
        index,
        recorded_at: at(day),
        frame: Frame::Reference,
        layers,
        trajectory: vec![[0.0, 0.0, 2.0], [5.0, 0.0, 2.0], [9.0, 4.0, 2.0]],
        jobs: vec![
            JobLine {
                warning: false,
                text: format!("{id} prep: done"),
            },
            JobLine {
                warning: true,
                text: format!("{id} something odd"),
            },
        ],
    }
}

fn row(tx: f64, ty: f64, s: &str, day: u32, mean: f64) -> HistoryRow {
    HistoryRow {
        tile_x: tx,
        tile_y: ty,
        session: s.into(),
        recorded_at: at(day).to_rfc3339(),
        points: 10,
        mean_label: mean,
        unstable_fraction: mean,
        mean_sessions: 1.0,
        mean_label_at_arrival: None,
        arrival_version: None,
    }
}

fn site() -> SiteData {
    SiteData {
        site: SiteId::new("lot").unwrap(),
        origin: [1000.0, 2000.0, 0.0],
        reference: Some("s00".into()),
        sessions: vec![
            session("s00", 0, 1, 40, None),
            session("s01", 1, 9, 25, Some("m1")),
        ],
        site_sessions: vec![
            (SessionId::new("s00").unwrap(), at(1)),
            (SessionId::new("s01").unwrap(), at(9)),
        ],
        history: vec![
            row(0.0, 0.0, "s00", 1, 0.1),
            row(0.0, 0.0, "s01", 9, 0.3),
            row(10.0, -10.0, "s00", 1, 0.7),
            row(10.0, -10.0, "s01", 9, 0.9),
        ],
        tile_m: 10.0,
        map: vec![
            Layer::new(
                LayerKind::Map(MapLayer::Stable),
                (0..6).map(|i| [i as f32, 1.0, 0.5]).collect(),
                Some(vec![0.1; 6]),
            ),
            Layer::new(
                LayerKind::Map(MapLayer::Latest),
                vec![[0.0, 5.0, 0.5], [1.0, 5.0, 0.5]],
                Some(vec![0.9; 2]),
            ),
        ],
        warnings: vec![],
    }
}

fn log_to_memory(data: &SiteData, opts: &LogOptions) -> RrdSummary {
    let (rec, storage) = rerun::RecordingStreamBuilder::new("lts")
        .with_blueprint(blueprint(data))
        .memory()
        .unwrap();
    let report = log_site(&rec, data, opts).unwrap();
    assert_eq!(report.sessions, 2);
    assert_eq!(report.tiles, 2);
    rec.flush_blocking().unwrap();
    summarize(storage.take()).unwrap()
}

#[test]
fn every_entity_with_its_points_colours_and_times() {
    let data = site();
    let sum = log_to_memory(&data, &LogOptions::default());
    assert_eq!(sum.application_id.as_deref(), Some("lts"));
    assert!(sum.timelines.contains("session"));
    assert!(sum.timelines.contains("session_index"));
    assert!(!sum.blueprint_entities.is_empty(), "the blueprint was sent");

    // The long-term map: static, both layers, coloured by stability.
    for (layer, n, value) in [("stable", 6, 0.1), ("latest", 2, 0.9)] {
        let m = sum.entity(&format!("site/map/{layer}")).unwrap();
        assert!(m.is_static, "{layer}");
        assert_eq!(m.points.len(), n);
        assert!(m.colors.iter().all(|c| *c == stability_color(value)));
    }

    let t = |day| at(day).timestamp_nanos_opt().unwrap();
    for (id, n, day) in [("s00", 40, 1), ("s01", 25, 9)] {
        let l = sum.entity(&format!("site/{id}/labels")).unwrap();
        assert_eq!(l.points.len(), n);
        assert_eq!(l.session_times, vec![t(day)]);
        for (k, c) in l.colors.iter().enumerate() {
            assert_eq!(*c, stability_color(k as f32 / (n - 1) as f32), "{id} {k}");
        }
        // 0 is green-ish, 1 red-ish.
        assert!(l.colors[0][1] > l.colors[0][0]);
        assert!(l.colors[n - 1][0] > l.colors[n - 1][1]);
        let g = sum.entity(&format!("site/{id}/ground")).unwrap();
        assert_eq!(g.points.len(), 2 * n);
        assert!(g.colors.iter().all(|c| *c == GROUND_COLOR));
        let o = sum.entity(&format!("site/{id}/outliers")).unwrap();
        assert_eq!(o.points.len(), 3);
        assert!(o.colors.iter().all(|c| *c == OUTLIER_COLOR));
        let tr = sum.entity(&format!("site/{id}/trajectory")).unwrap();
        assert_eq!(tr.line_vertices, 3);
        assert!(tr.archetypes.contains("rerun.archetypes.LineStrips3D"));
    }
    let p = sum.entity("site/s01/prediction/m1").unwrap();
    assert_eq!(p.points.len(), 25);
    assert!(p.colors.iter().all(|c| *c == stability_color(0.25)));
    assert!(sum.entity("site/s00/prediction/m1").is_none());

    // s00 is cleared when s01 starts.
    let c = sum.entity("site/s00").unwrap();
    assert!(c.archetypes.contains("rerun.archetypes.Clear"));
    assert_eq!(c.session_times, vec![t(9)]);

    // History series per tile, named by tile index.
    let h = sum.entity("history/tile_0_0/mean_label").unwrap();
    assert_eq!(h.scalars, vec![0.1, 0.3]);
    assert_eq!(h.session_times, vec![t(1), t(9)]);
    let h = sum.entity("history/tile_1_-1/mean_label").unwrap();
    assert_eq!(h.scalars, vec![0.7, 0.9]);
    assert!(h.is_static, "the series name is static");

    let jobs = sum.entity("jobs").unwrap();
    assert_eq!(jobs.texts.len(), 4);
    assert!(jobs.texts.iter().any(|t| t == "s01 something odd"));
    let info = sum.entity("info").unwrap();
    assert!(info.texts[0].contains("# Site lot"));
    assert!(sum.entity("site").unwrap().is_static);
}

#[test]
fn decimation_keeps_at_most_the_budget_evenly() {
    let data = site();
    let sum = log_to_memory(
        &data,
        &LogOptions {
            max_points: Some(10),
            ..LogOptions::default()
        },
    );
    let l = sum.entity("site/s00/labels").unwrap();
    assert_eq!(l.points.len(), 10);
    // Indices floor(j * 40 / 10) = 0, 4, 8, ...: their positions and colours.
    let all = grid(40, 1.0, 0.0);
    for j in 0..10 {
        assert_eq!(l.points[j], all[4 * j]);
        assert_eq!(l.colors[j], stability_color((4 * j) as f32 / 39.0));
    }
    assert_eq!(sum.entity("site/s00/ground").unwrap().points.len(), 10);
    assert_eq!(sum.entity("site/s00/outliers").unwrap().points.len(), 3);
}

#[test]
fn an_rrd_file_reads_back_the_same() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("site.rrd");
    let data = site();
    let report = lts_viz::send(
        &data,
        &LogOptions::default(),
        &lts_viz::Target::Save(path.clone()),
    )
    .unwrap();
    assert_eq!(report.points_sent(), report.points_total());
    let from_file = read_rrd(&path).unwrap();
    let from_memory = log_to_memory(&data, &LogOptions::default());
    assert!(from_file.blueprint_activated);
    assert_eq!(
        from_file.entities.keys().collect::<Vec<_>>(),
        from_memory.entities.keys().collect::<Vec<_>>()
    );
    for (k, e) in &from_file.entities {
        let m = &from_memory.entities[k];
        assert_eq!(e.points, m.points, "{k}");
        assert_eq!(e.colors, m.colors, "{k}");
        assert_eq!(e.scalars, m.scalars, "{k}");
        assert_eq!(e.session_times, m.session_times, "{k}");
    }
    // Only the file is left in the folder.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    // The official tool of the same version accepts it, when it is installed.
    match std::process::Command::new("rerun")
        .args(["rrd", "verify"])
        .arg(&path)
        .output()
    {
        Ok(out) => assert!(
            out.status.success(),
            "rerun rrd verify: {}",
            String::from_utf8_lossy(&out.stderr)
        ),
        Err(_) => eprintln!("note: no rerun binary on PATH; skipping `rerun rrd verify`"),
    }
}

#[test]
fn the_topdown_picture_has_one_panel_per_session_in_label_colours() {
    let data = site();
    let panels = topdown_panels(&data, true);
    assert_eq!(panels.len(), 2);
    assert_eq!(topdown_panels(&data, false)[0].1.len(), 40);
    let (title, xyz, values) = &panels[0];
    assert!(title.starts_with("s00 (2024-05-01)"), "{title}");
    // Ground (NaN) then labels.
    assert_eq!(xyz.len(), 80 + 40);
    assert!(values[..80].iter().all(|v| v.is_nan()));
    assert_eq!(values[80], 0.0);
    assert_eq!(values[119], 1.0);
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("top.png");
    topdown_png(&data, &png).unwrap();
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
}
