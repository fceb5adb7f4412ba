//! The protocol's report: Table 1 (labels against truth), Table 2 (both networks against
//! truth and labels), figures and JSON, all read back from the lake and the model folders.

use std::path::PathBuf;

use anyhow::Context as _;
use lts_core::SessionId;
use lts_eval::matching::match_nearest;
use lts_eval::{Confusion, RocCurve};
use lts_lake::Lake;
use lts_lake::stages::{LabelStage, RegisterStage};
use lts_model::model_dir::{INFO, ModelInfo};
use lts_report::{Colormap, MarkdownTable, fmt3};

use super::{Area, ExperimentSpec, NETWORKS, Protocol, maps_to_score, model_id};

/// One row of Table 1: a session's labels against the simulator's truth.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LabelRow {
    /// Area.
    pub site: String,
    /// Session.
    pub session: String,
    /// Labelled points with a truth point within 10 cm.
    pub points: usize,
    /// Labelled points without one.
    pub unmatched: usize,
    /// ROC AUC of the labels against `dynamic`.
    pub roc_auc: f64,
    /// The same without the points of the cars that never move (the manifest's
    /// `permanent_car_instances`): dynamic by the truth, and the same in every session, so no
    /// distance can flag them. NaN when a class is left empty.
    pub roc_auc_moved: f64,
    /// The G-mean-optimal threshold of the labels.
    pub gmean_threshold: f64,
    /// mIoU of stable / dynamic at that threshold.
    pub miou: f64,
    /// Registration error against the simulator's offsets, metres.
    pub registration_error_m: f64,
    /// The same, degrees.
    pub registration_error_deg: f64,
}

/// One row of Table 2: both networks of an experiment on one map.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PredictionRow {
    /// Experiment.
    pub experiment: String,
    /// Area.
    pub site: String,
    /// Session.
    pub session: String,
    /// Whether the experiment trained on this map.
    pub trained_on_it: bool,
    /// Scored points with a truth point.
    pub points: usize,
    /// Baseline mIoU at its training threshold.
    pub baseline_miou: f64,
    /// Baseline RMSE against the labels.
    pub baseline_rmse: f64,
    /// Baseline ROC AUC against the truth.
    pub baseline_auc: f64,
    /// LTS-NET mIoU at its training threshold.
    pub lts_net_miou: f64,
    /// LTS-NET RMSE against the labels.
    pub lts_net_rmse: f64,
    /// LTS-NET ROC AUC against the truth.
    pub lts_net_auc: f64,
}

/// Perturbed starts of each size per query in the localisation table.
const LOCALISE_TRIALS: usize = 2;

/// What the report found, for the caller to print.
pub struct Summary {
    /// Table 1.
    pub labels: Vec<LabelRow>,
    /// Table 2.
    pub predictions: Vec<PredictionRow>,
    /// The localisation table (every area).
    pub localisation: Vec<super::localise::LocaliseRow>,
    /// The DUFOMap comparison (every area).
    pub peers: Vec<PeerRow>,
    /// Why DUFOMap did not run, when it did not.
    pub peer_missing: Option<String>,
    /// `report.md`.
    pub report: PathBuf,
    /// `report.json`.
    pub json: PathBuf,
}

/// A map's scores matched onto the truth: the score and the truth of every matched point.
struct Matched {
    scores: Vec<f32>,
    truth: Vec<bool>,
    /// Per scored point: its truth (NaN where unmatched), for the figures.
    truth_per_point: Vec<f32>,
    unmatched: usize,
}

impl Matched {
    /// The scores of the points that have a truth, beside it.
    fn new(truth_per_point: Vec<f32>, scores: &[f32]) -> Matched {
        let mut out = Matched {
            scores: Vec::new(),
            truth: Vec::new(),
            truth_per_point: Vec::new(),
            unmatched: 0,
        };
        for (t, s) in truth_per_point.iter().zip(scores) {
            if t.is_nan() {
                out.unmatched += 1;
            } else {
                out.scores.push(*s);
                out.truth.push(*t >= 0.5);
            }
        }
        out.truth_per_point = truth_per_point;
        out
    }
}

/// What the figures need of one map's predictions.
struct MapScores {
    site: String,
    session: String,
    xyz: Vec<[f32; 3]>,
    label: Vec<f32>,
    truth: Vec<f32>,
    lts_net: Vec<f32>,
    baseline: Vec<f32>,
    lts_net_miou: f64,
    trained_on_it: bool,
}

/// The truth of each reference-frame point of a session, matched once to its truth file.
struct PointTruth {
    /// 1 dynamic, 0 stable, NaN where no truth point lies within 10 cm.
    dynamic: Vec<f32>,
    /// The matched truth point's instance (NaN where unmatched); `None` when the truth file
    /// has no `instance` property.
    instance: Option<Vec<f64>>,
}

impl PointTruth {
    /// [`PointTruth::dynamic`] with NaN also for the points of the instances in `leave_out`.
    fn without(&self, leave_out: &[u32]) -> anyhow::Result<Vec<f32>> {
        if leave_out.is_empty() {
            return Ok(self.dynamic.clone());
        }
        let instance = self.instance.as_ref().context("truth without instance")?;
        Ok(self
            .dynamic
            .iter()
            .zip(instance)
            .map(|(&d, &i)| {
                if !i.is_nan() && leave_out.contains(&(i as u32)) {
                    f32::NAN
                } else {
                    d
                }
            })
            .collect())
    }
}

/// The truth of each reference-frame point of a session, from its truth file (in its world
/// frame), matched to the nearest truth point within 10 cm.
fn truth_of_points(
    lake: &Lake,
    area: &Area,
    session: &str,
    xyz: &[[f32; 3]],
) -> anyhow::Result<PointTruth> {
    let s = area
        .manifest
        .sessions
        .iter()
        .find(|s| s.id == session)
        .context("session not in the manifest")?;
    let sid = SessionId::new(session)?;
    let rec = lake
        .session(&area.site, &sid)?
        .context("session vanished")?;
    let reg: RegisterStage = rec.stage("register").context("not registered")?;
    let to_session = reg.pose().inverse();
    let frame = rec.local_frame();
    let world: Vec<[f64; 3]> = xyz
        .iter()
        .map(|p| {
            let q = to_session * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            frame.to_world([q.x as f32, q.y as f32, q.z as f32])
        })
        .collect();
    let truth = lts_formats::ply::read_ply(&area.dir.join(&s.truth))?;
    let dynamic = &truth
        .scalar("dynamic")
        .context("truth without dynamic")?
        .values;
    let m = match_nearest(&truth.xyz, &world, 0.1)?;
    Ok(PointTruth {
        dynamic: m
            .iter()
            .map(|mm| mm.map_or(f32::NAN, |i| dynamic[i] as f32))
            .collect(),
        instance: truth.scalar("instance").map(|inst| {
            m.iter()
                .map(|mm| mm.map_or(f64::NAN, |i| inst.values[i]))
                .collect()
        }),
    })
}

/// One labelled session matched onto its truth, kept for Table 4 after Table 1 is done.
struct SessionTruth {
    session: String,
    labels: lts_core::LabelMap,
    /// Per labelled point, as [`PointTruth::dynamic`].
    dynamic: Vec<f32>,
    /// The same without the cars that never move.
    moved: Vec<f32>,
}

/// Table 1's rows and ROC curves of an area, with every session's labels and truth.
fn label_rows(
    lake: &Lake,
    area: &Area,
) -> anyhow::Result<(Vec<LabelRow>, Vec<RocCurve>, Vec<SessionTruth>)> {
    let mut rows = Vec::new();
    let mut curves = Vec::new();
    let mut truths = Vec::new();
    let w0 = nalgebra::Matrix4::from_row_slice(&area.manifest.sessions[0].world_from_site.concat());
    for s in &area.manifest.sessions {
        let session = SessionId::new(&s.id)?;
        let rec = lake
            .session(&area.site, &session)?
            .context("session vanished")?;
        let reg: RegisterStage = rec.stage("register").context("not registered")?;
        let stage: LabelStage = rec.stage("label").context("not labelled")?;
        let ids: Vec<SessionId> = stage
            .sessions
            .iter()
            .filter_map(|x| SessionId::new(x).ok())
            .collect();
        let labels = lake.read_labels(&area.site, &session, &ids, None)?;
        let truth = truth_of_points(lake, area, &s.id, &labels.xyz)?;
        let moved_truth = truth.without(&s.permanent_car_instances)?;
        let moved = Matched::new(moved_truth.clone(), &labels.label);
        let m = Matched::new(truth.dynamic.clone(), &labels.label);
        let roc = RocCurve::new(&m.scores, &m.truth)?;
        let roc_auc_moved =
            RocCurve::new(&moved.scores, &moved.truth).map_or(f64::NAN, |r| r.auc());
        let best = roc.gmean_optimal();
        let c = Confusion::new(&m.scores, &m.truth, best.threshold)?;
        // Registration error against the simulator's offsets.
        let ws = nalgebra::Matrix4::from_row_slice(&s.world_from_site.concat());
        let want = w0 * ws.try_inverse().context("singular transform")?;
        let got = reg.pose().to_homogeneous();
        let dt = (got.fixed_view::<3, 1>(0, 3) - want.fixed_view::<3, 1>(0, 3)).norm();
        let dr = got.fixed_view::<3, 3>(0, 0).transpose() * want.fixed_view::<3, 3>(0, 0);
        let deg = ((dr.trace() - 1.0) / 2.0)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        rows.push(LabelRow {
            site: area.name.clone(),
            session: s.id.clone(),
            points: m.scores.len(),
            unmatched: m.unmatched,
            roc_auc: roc.auc(),
            roc_auc_moved,
            gmean_threshold: best.threshold,
            miou: c.miou(),
            registration_error_m: dt,
            registration_error_deg: deg,
        });
        curves.push(roc);
        truths.push(SessionTruth {
            session: s.id.clone(),
            labels,
            dynamic: truth.dynamic,
            moved: moved_truth,
        });
    }
    Ok((rows, curves, truths))
}

/// One row of Table 4: a way of telling dynamic points, pooled over an area's sessions, with the
/// DynamicMap benchmark's metrics.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PeerRow {
    /// Area.
    pub site: String,
    /// What decides: the labels at a threshold, the map's stable layer, DUFOMap.
    pub method: String,
    /// `dynamic` (the simulator's movable classes) or `moved` (without the cars that never
    /// move: what a ray or a distance can see).
    pub truth: &'static str,
    /// Points with a truth.
    pub points: usize,
    /// Static accuracy: stable points called stable.
    pub sa: f64,
    /// Dynamic accuracy: dynamic points called dynamic.
    pub da: f64,
    /// sqrt(SA * DA).
    pub aa: f64,
    /// 2 SA DA / (SA + DA).
    pub ha: f64,
}

/// Table 4 for one area: the labels at 0.5 and at `gmean` (the training map's G-mean
/// threshold), the map's stable layer as a filter (a point is stable when its voxel is in the
/// layer), and DUFOMap's labels where it ran; each against both truths.
fn peer_rows(
    lake: &Lake,
    area: &Area,
    truths: &[SessionTruth],
    gmean: f64,
    peer: Option<&super::dufomap::PeerLabels>,
) -> anyhow::Result<Vec<PeerRow>> {
    let stable_voxels = match lake.read_map(&area.site, None)? {
        Some((commit, map)) => {
            let params =
                lts_map::commit_params(&commit).context("the map commit records no parameters")?;
            let grid = lts_core::voxel::VoxelGrid::new(
                params.voxel_m,
                lts_core::voxel::VoxelRounding::Divided,
            );
            let keys: std::collections::HashSet<[i64; 3]> = (0..map.len())
                .filter(|&i| map.layer[i] == lts_core::MapLayer::Stable)
                .map(|i| grid.key(map.xyz[i]))
                .collect();
            Some((grid, keys))
        }
        None => None,
    };
    // (method, truth) -> pooled (scores, truth per point).
    let mut pooled: Vec<(String, &'static str, Vec<f32>, Vec<f32>)> = Vec::new();
    let mut add = |method: String, truth: &'static str, scores: &[f32], t: &[f32]| match pooled
        .iter_mut()
        .find(|p| p.0 == method && p.1 == truth)
    {
        Some(p) => {
            p.2.extend_from_slice(scores);
            p.3.extend_from_slice(t);
        }
        None => pooled.push((method, truth, scores.to_vec(), t.to_vec())),
    };
    for t in truths {
        let labels = &t.labels;
        let binary =
            |v: Vec<bool>| -> Vec<f32> { v.into_iter().map(|d| f32::from(u8::from(d))).collect() };
        let mut methods: Vec<(String, Vec<f32>)> = vec![
            (
                "labels >= 0.5".into(),
                binary(labels.label.iter().map(|&l| f64::from(l) >= 0.5).collect()),
            ),
            (
                format!("labels >= {gmean:.3} (G-mean threshold of the training map)"),
                binary(
                    labels
                        .label
                        .iter()
                        .map(|&l| f64::from(l) >= gmean)
                        .collect(),
                ),
            ),
        ];
        if let Some((grid, keys)) = &stable_voxels {
            methods.push((
                "outside the map's stable layer (lts map)".into(),
                binary(
                    labels
                        .xyz
                        .iter()
                        .map(|p| !keys.contains(&grid.key(*p)))
                        .collect(),
                ),
            ));
        }
        if let Some(d) = peer.and_then(|p| p.dynamic.get(&t.session)) {
            methods.push(("DUFOMap".into(), binary(d.clone())));
        }
        for (name, scores) in methods {
            add(name.clone(), "dynamic", &scores, &t.dynamic);
            add(name, "moved", &scores, &t.moved);
        }
    }
    pooled
        .into_iter()
        .map(|(method, truth, scores, t)| {
            let m = Matched::new(t, &scores);
            let c = Confusion::new(&m.scores, &m.truth, 0.5)?;
            Ok(PeerRow {
                site: area.name.clone(),
                method,
                truth,
                points: m.scores.len(),
                sa: c.static_accuracy(),
                da: c.dynamic_accuracy(),
                aa: c.associated_accuracy(),
                ha: c.harmonic_accuracy(),
            })
        })
        .collect()
}

/// Both networks' scores of one map, read back from the lake and matched onto the truth.
fn scores_of(
    lake: &Lake,
    proto: &Protocol,
    exp: &ExperimentSpec,
    area: &Area,
    session: &str,
    trained_on_it: bool,
) -> anyhow::Result<(PredictionRow, MapScores)> {
    let sid = SessionId::new(session)?;
    // The points as the predictions table stores them (not levelled).
    let (map, _) = lts_model::dataset::read_session(lake, &area.site, &sid, true)?;
    let labels = map.target.clone().unwrap_or_default();
    let truth = truth_of_points(lake, area, session, &map.xyz)?.dynamic;
    let mut res = Vec::new();
    for (_, name) in NETWORKS {
        let dir = proto.model_dir(&exp.name, name);
        let info: ModelInfo = lts_model::model_dir::read_json(&dir, INFO)
            .with_context(|| format!("{}: run the experiment {} first", dir.display(), exp.name))?;
        let id = model_id(&exp.name, name)?;
        let pred = lake.read_predictions(&area.site, &sid, &id)?;
        if pred.xyz != map.xyz {
            anyhow::bail!(
                "the predictions of {id} on {}/{session} are not of the map's current points \
                 ({} scored, {} now): run the experiment {} again",
                area.name,
                pred.xyz.len(),
                map.xyz.len(),
                exp.name
            );
        }
        let m = Matched::new(truth.clone(), &pred.score);
        let c = Confusion::new(&m.scores, &m.truth, info.threshold)?;
        let auc = RocCurve::new(&m.scores, &m.truth)
            .map(|r| r.auc())
            .unwrap_or(f64::NAN);
        let rmse = lts_eval::rmse(&pred.score, &labels).unwrap_or(f64::NAN);
        tracing::info!(
            "[{}] {name} on {}/{session}: mIoU {:.3}, AUC {:.4}, RMSE {:.4}",
            exp.name,
            area.name,
            c.miou(),
            auc,
            rmse
        );
        res.push((pred.score, c.miou(), rmse, auc, m));
    }
    let (b_score, b_miou, b_rmse, b_auc, _) = res.pop().context("two networks")?;
    let (r_score, r_miou, r_rmse, r_auc, m) = res.pop().context("two networks")?;
    let row = PredictionRow {
        experiment: exp.name.clone(),
        site: area.name.clone(),
        session: session.into(),
        trained_on_it,
        points: m.scores.len(),
        baseline_miou: b_miou,
        baseline_rmse: b_rmse,
        baseline_auc: b_auc,
        lts_net_miou: r_miou,
        lts_net_rmse: r_rmse,
        lts_net_auc: r_auc,
    };
    let scores = MapScores {
        site: area.name.clone(),
        session: session.into(),
        xyz: map.xyz,
        label: labels,
        truth: m.truth_per_point,
        lts_net: r_score,
        baseline: b_score,
        lts_net_miou: r_miou,
        trained_on_it,
    };
    Ok((row, scores))
}

/// The mean of the finite values (0 when there are none).
pub fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// Reads labels, predictions and truth of every area and experiment, and writes
/// `report.md`, `report.json` and `figures/` under the protocol's output folder.
pub fn report(
    lake: &Lake,
    proto: &Protocol,
    areas: &[Area],
    rrds: &[PathBuf],
    seconds: f64,
) -> anyhow::Result<Summary> {
    let mut label_table = Vec::new();
    let mut label_curves = Vec::new();
    let mut area_truths = Vec::new();
    for area in areas {
        let (rows, curves, truths) = label_rows(lake, area)?;
        area_truths.push(truths);
        for (r, c) in rows.iter().zip(curves) {
            label_curves.push((format!("{}/{}", r.site, r.session), c));
        }
        label_table.extend(rows);
    }
    let mut pred_rows = Vec::new();
    let mut maps = Vec::new();
    for (k, exp) in proto.experiments.iter().enumerate() {
        for area in areas {
            for (session, trained) in maps_to_score(proto, exp, &area.name, &area.sessions()) {
                let (row, m) = scores_of(lake, proto, exp, area, &session, trained)?;
                pred_rows.push(row);
                // The figures show the first experiment.
                if k == 0 {
                    maps.push(m);
                }
            }
        }
    }
    // The area the figures of the predictions show: the first one the first experiment did not
    // train on.
    let held_out = proto
        .experiments
        .first()
        .and_then(|e| areas.iter().find(|a| a.name != e.area))
        .or(areas.first())
        .map(|a| a.name.clone())
        .unwrap_or_default();
    let mut localisation = Vec::new();
    for area in areas {
        localisation.extend(super::localise::localisation(
            lake,
            &area.site,
            LOCALISE_TRIALS,
        )?);
    }
    // The labels' G-mean threshold on the training map of the first experiment.
    let gmean = proto
        .experiments
        .first()
        .and_then(|e| {
            label_table
                .iter()
                .find(|r| r.site == e.area && r.session == e.session)
        })
        .map_or(0.5, |r| r.gmean_threshold);
    // The peer is optional: a Python without it, or a failed run, is said in the report.
    let mut peer_missing = super::dufomap::unavailable();
    let mut peers = Vec::new();
    for (area, truths) in areas.iter().zip(&area_truths) {
        let peer = match &peer_missing {
            None => {
                let work = proto.out.join("dufomap").join(&area.name);
                match super::dufomap::run_dufomap(lake, &area.site, &work) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        peer_missing = Some(format!("on {}: {e:#}", area.name));
                        None
                    }
                }
            }
            Some(_) => None,
        };
        peers.extend(peer_rows(lake, area, truths, gmean, peer.as_ref())?);
    }
    if peer_missing.is_some() {
        peers.retain(|r| r.method != "DUFOMap");
    }
    let report = write_report(
        proto,
        areas,
        &held_out,
        &label_table,
        &label_curves,
        &pred_rows,
        &maps,
        &localisation,
        (&peers, peer_missing.as_deref()),
        rrds,
        seconds,
    )?;
    Ok(Summary {
        labels: label_table,
        predictions: pred_rows,
        localisation,
        peers,
        peer_missing,
        json: proto.out.join("report.json"),
        report,
    })
}

#[allow(clippy::too_many_arguments)] // the report's parts, each used once
fn write_report(
    proto: &Protocol,
    areas: &[Area],
    held_out: &str,
    label_rows: &[LabelRow],
    label_curves: &[(String, RocCurve)],
    pred_rows: &[PredictionRow],
    maps: &[MapScores],
    localisation: &[super::localise::LocaliseRow],
    (peers, peer_missing): (&[PeerRow], Option<&str>),
    rrds: &[PathBuf],
    seconds: f64,
) -> anyhow::Result<PathBuf> {
    let out = &proto.out;
    let cfg = &proto.model;
    let fig = out.join("figures");
    std::fs::create_dir_all(&fig).with_context(|| fig.display().to_string())?;
    // ROC of the labels, one figure per area.
    for area in areas {
        let area = area.name.as_str();
        let prefix = format!("{area}/");
        let curves: Vec<(String, &RocCurve)> = label_curves
            .iter()
            .filter(|(n, _)| n.starts_with(&prefix))
            .map(|(n, c)| (n.clone(), c))
            .collect();
        if !curves.is_empty() {
            lts_report::roc_figure(
                &fig.join(format!("roc_labels_{area}.png")),
                &format!("Labels against truth, {area}"),
                &curves,
            )?;
        }
    }
    // ROC of the first experiment's predictions on the held-out area, pooled, against the
    // labels' own.
    fn label_of(m: &MapScores) -> &[f32] {
        &m.label
    }
    fn lts_net_of(m: &MapScores) -> &[f32] {
        &m.lts_net
    }
    fn baseline_of(m: &MapScores) -> &[f32] {
        &m.baseline
    }
    type Pick = fn(&MapScores) -> &[f32];
    let picks: [(&str, Pick); 3] = [
        ("labels", label_of),
        ("LTS-NET", lts_net_of),
        ("baseline", baseline_of),
    ];
    let area2: Vec<&MapScores> = maps
        .iter()
        .filter(|m| m.site == held_out && !m.trained_on_it)
        .collect();
    let mut curves = Vec::new();
    let mut hists: Vec<(String, Vec<f32>)> = Vec::new();
    for (name, f) in picks {
        let (mut sc, mut t) = (Vec::new(), Vec::new());
        for m in &area2 {
            for (v, tr) in f(m).iter().zip(&m.truth) {
                if tr.is_finite() {
                    sc.push(*v);
                    t.push(*tr >= 0.5);
                }
            }
        }
        if let Ok(c) = RocCurve::new(&sc, &t) {
            curves.push((name.to_string(), c));
        }
        hists.push((
            name.to_string(),
            area2.iter().flat_map(|m| f(m).iter().copied()).collect(),
        ));
    }
    let refs: Vec<(String, &RocCurve)> = curves.iter().map(|(n, c)| (n.clone(), c)).collect();
    lts_report::roc_figure(
        &fig.join(format!("roc_predictions_{held_out}.png")),
        &format!("{held_out} (never trained on): scores against truth"),
        &refs,
    )?;
    let series: Vec<(String, &[f32])> = hists
        .iter()
        .map(|(n, v)| (n.clone(), v.as_slice()))
        .collect();
    lts_report::histogram_figure(
        &fig.join(format!("histogram_{held_out}.png")),
        &format!("{held_out}: labels and predictions"),
        &series,
        40,
    )?;
    // Top-down maps of the best and the worst map (by LTS-NET mIoU, not trained on).
    let test: Vec<&MapScores> = maps.iter().filter(|m| !m.trained_on_it).collect();
    let best = test
        .iter()
        .max_by(|a, b| a.lts_net_miou.total_cmp(&b.lts_net_miou));
    let worst = test
        .iter()
        .min_by(|a, b| a.lts_net_miou.total_cmp(&b.lts_net_miou));
    let mut topdowns = Vec::new();
    for (tag, m) in [("best", best), ("worst", worst)] {
        let Some(m) = m else { continue };
        let path = fig.join(format!("topdown_{tag}.png"));
        lts_report::topdown_figure(
            &path,
            &format!(
                "{} map: {}/{} (LTS-NET mIoU {:.3})",
                tag, m.site, m.session, m.lts_net_miou
            ),
            &[
                ("truth".to_string(), m.xyz.as_slice(), m.truth.as_slice()),
                ("label".to_string(), m.xyz.as_slice(), m.label.as_slice()),
                (
                    "LTS-NET".to_string(),
                    m.xyz.as_slice(),
                    m.lts_net.as_slice(),
                ),
                (
                    "baseline".to_string(),
                    m.xyz.as_slice(),
                    m.baseline.as_slice(),
                ),
            ],
            Colormap::Stability,
        )?;
        topdowns.push((tag, path));
    }

    let mut md = format!("# {}\n\n", proto.title);
    let area_list: Vec<String> = areas
        .iter()
        .map(|a| {
            format!(
                "{} ({} x {} m, seed {}, {} sessions, recordings in `{}/`)",
                a.name,
                a.manifest.width_m,
                a.manifest.length_m,
                a.manifest.seed,
                a.manifest.sessions.len(),
                a.name
            )
        })
        .collect();
    let exp_list: Vec<String> = proto
        .experiments
        .iter()
        .map(|e| format!("{} trains on {}/{}", e.name, e.area, e.session))
        .collect();
    md.push_str(&format!(
        "Simulated areas: {}; the lake in `lake/`. Networks: the `{}` configuration ({} points per {} m submap, {} epochs); {}; \
         the threshold of each network is its G-mean-optimal one on its training map. {}This run took {:.0} s.\n\n",
        area_list.join("; "),
        proto.model_name,
        cfg.submap.points,
        cfg.submap.size_m,
        cfg.train.epochs,
        exp_list.join(", "),
        match proto.maps_per_area {
            Some(n) => format!("Each experiment scores {n} maps of each area besides its training map. "),
            None => String::new(),
        },
        seconds
    ));
    md.push_str("## Table 1: automatic labels against the simulator's truth\n\n");
    let mut t1 = MarkdownTable::new(&[
        "area",
        "session",
        "points",
        "unmatched",
        "ROC AUC",
        "AUC, cars that never move left out",
        "G-mean threshold",
        "mIoU at it",
        "registration error",
    ]);
    for r in label_rows {
        t1.push(vec![
            r.site.clone(),
            r.session.clone(),
            r.points.to_string(),
            r.unmatched.to_string(),
            format!("{:.4}", r.roc_auc),
            format!("{:.4}", r.roc_auc_moved),
            fmt3(r.gmean_threshold),
            fmt3(r.miou),
            format!(
                "{:.1} mm, {:.3} deg",
                1e3 * r.registration_error_m,
                r.registration_error_deg
            ),
        ]);
    }
    md.push_str(&t1.to_markdown());
    md.push_str(
        "\nPaper (NCLT): ROC AUC 0.988 to 0.999. The simulator keeps some cars in the same bay \
         in every session (dynamic by the truth, the case the network must learn to fix): no \
         distance between sessions can flag them, and the second AUC leaves them out.\n\n",
    );
    for a in areas {
        md.push_str(&format!(
            "![ROC of the labels, {0}](figures/roc_labels_{0}.png)\n\n",
            a.name
        ));
    }
    md.push_str("## Table 2: predictions against the truth (mIoU) and the labels (RMSE)\n\n");
    let mut t2 = MarkdownTable::new(&[
        "experiment",
        "map",
        "points",
        "baseline mIoU",
        "LTS-NET mIoU",
        "baseline RMSE",
        "LTS-NET RMSE",
        "LTS-NET AUC",
    ]);
    for r in pred_rows {
        t2.push(vec![
            r.experiment.clone(),
            format!(
                "{}/{}{}",
                r.site,
                r.session,
                if r.trained_on_it { " (train)" } else { "" }
            ),
            r.points.to_string(),
            fmt3(r.baseline_miou),
            fmt3(r.lts_net_miou),
            fmt3(r.baseline_rmse),
            fmt3(r.lts_net_rmse),
            fmt3(r.lts_net_auc),
        ]);
    }
    md.push_str(&t2.to_markdown());
    md.push_str("\nPaper: LTS-NET mIoU 0.73 to 0.98 within an area, 0.65 to 0.82 across areas; the regression beats the classifier across areas.\n\n");
    md.push_str(&format!(
        "![ROC of the predictions on {held_out}](figures/roc_predictions_{held_out}.png)\n\n![Histograms](figures/histogram_{held_out}.png)\n\n"
    ));
    for (tag, p) in &topdowns {
        md.push_str(&format!(
            "![{tag} map](figures/{})\n\n",
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        ));
    }
    md.push_str("## Table 3: localisation against the long-term map\n\n");
    md.push_str(&format!(
        "Each session's map (its labelled points) and two single scans of it, registered (ICP, \
         the registration's defaults) from {LOCALISE_TRIALS} perturbed starts of each size \
         (small: 0.3 m and 3 degrees of yaw; large: 1.5 m and 15 degrees) against the reference \
         session's map as it is and against the stable layer of the site's map built without \
         the session (`lts map`, 0.2 m voxels). A success ends within {} m and {} degree of \
         the truth. The other sessions' labels were computed with the query session among them.\n\n",
        super::localise::SUCCESS_M,
        super::localise::SUCCESS_DEG
    ));
    md.push_str(&super::localise::markdown(localisation));
    md.push('\n');
    md.push_str("## Table 4: DUFOMap beside the labels (SA / DA / AA / HA)\n\n");
    md.push_str(&format!(
        "Every labelled point of every session, pooled per area, called dynamic or not by the labels \
         at 0.5 and at the training map's G-mean threshold, by the long-term map (outside its \
         stable layer), and by DUFOMap (`pip install dufomap`; {} m voxels, d_s {} m, d_p {}) run \
         on every session's scans and sensor poses in time order. Truth `dynamic` is the \
         simulator's movable classes; `moved` leaves out the cars that never move, which neither \
         a ray nor a distance can see. DUFOMap knows free space from rays; lts needs only points, \
         so it also works on maps without viewpoints.\n\n",
        super::dufomap::RESOLUTION_M,
        super::dufomap::D_S_M,
        super::dufomap::D_P
    ));
    if let Some(why) = peer_missing {
        md.push_str(&format!("DUFOMap did not run: {why}.\n\n"));
    }
    md.push_str("| area | method | truth | points | SA | DA | AA | HA |\n| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |\n");
    for r in peers {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {:.4} | {:.4} | {:.4} | {:.4} |\n",
            r.site, r.method, r.truth, r.points, r.sa, r.da, r.aa, r.ha
        ));
    }
    md.push('\n');
    md.push_str("## Rerun recordings\n\n");
    for r in rrds {
        md.push_str(&format!(
            "- `{}`: open with `rerun {}`\n",
            r.display(),
            r.display()
        ));
    }
    let report = out.join("report.md");
    lts_core::atomic::write_bytes_atomic(&report, md.as_bytes())
        .with_context(|| report.display().to_string())?;
    let json = out.join("report.json");
    let body = serde_json::json!({
        "labels": label_rows,
        "predictions": pred_rows,
        "localisation": localisation,
        "peers": peers,
        "config": cfg,
        "config_name": proto.model_name,
        "seconds": seconds,
    });
    lts_core::atomic::write_bytes_atomic(&json, serde_json::to_string_pretty(&body)?.as_bytes())
        .with_context(|| json.display().to_string())?;
    Ok(report)
}

impl Summary {
    /// The headline lines: mean label AUC per area, and per experiment the mean mIoU of both
    /// networks within the training area and on each other area (maps not trained on).
    pub fn headlines(&self, proto: &Protocol) -> Vec<String> {
        let mut lines = Vec::new();
        let areas: Vec<&str> = proto.areas.iter().map(|a| a.name.as_str()).collect();
        let aucs: Vec<String> = areas
            .iter()
            .map(|a| {
                let of = |f: fn(&LabelRow) -> f64| {
                    mean(self.labels.iter().filter(|r| r.site == *a).map(f))
                };
                format!(
                    "{:.4} on {a} ({:.4} without the cars that never move)",
                    of(|r| r.roc_auc),
                    of(|r| r.roc_auc_moved)
                )
            })
            .collect();
        lines.push(format!(
            "labels: mean ROC AUC {} (per session in the report)",
            aucs.join(", ")
        ));
        for exp in &proto.experiments {
            let rows: Vec<&PredictionRow> = self
                .predictions
                .iter()
                .filter(|r| r.experiment == exp.name && !r.trained_on_it)
                .collect();
            let on = |site: &str, f: fn(&PredictionRow) -> f64| {
                mean(rows.iter().filter(|r| r.site == site).map(|r| f(r)))
            };
            let parts: Vec<String> = areas
                .iter()
                .filter(|a| rows.iter().any(|r| r.site == **a))
                .map(|a| {
                    format!(
                        "{} {a}: LTS-NET mIoU {:.3}, baseline {:.3}",
                        if *a == exp.area { "within" } else { "on" },
                        on(a, |r| r.lts_net_miou),
                        on(a, |r| r.baseline_miou)
                    )
                })
                .collect();
            lines.push(format!(
                "{} (trained on {}/{}): {}",
                exp.name,
                exp.area,
                exp.session,
                parts.join("; ")
            ));
        }
        for a in &areas {
            if self.localisation.iter().any(|r| r.site == *a) {
                lines.push(super::localise::headline(a, &self.localisation));
            }
        }
        match &self.peer_missing {
            Some(why) => lines.push(format!("DUFOMap: not run ({why})")),
            None => {
                let aa = |method: &str, site: &str| {
                    self.peers
                        .iter()
                        .find(|r| {
                            r.site == site && r.method.starts_with(method) && r.truth == "moved"
                        })
                        .map_or(f64::NAN, |r| r.aa)
                };
                let parts: Vec<String> = areas
                    .iter()
                    .map(|a| {
                        format!(
                            "{a} DUFOMap {:.3}, labels at 0.5 {:.3}, stable layer {:.3}",
                            aa("DUFOMap", a),
                            aa("labels >= 0.5", a),
                            aa("outside", a)
                        )
                    })
                    .collect();
                lines.push(format!(
                    "DUFOMap beside the labels, AA against the points that moved: {}",
                    parts.join("; ")
                ));
            }
        }
        lines.push(format!(
            "report: {} ({})",
            self.report.display(),
            self.json.display()
        ));
        lines
    }
}
