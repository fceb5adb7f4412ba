//! The stages of a `[protocol]` pipeline (the paper's protocol on simulated areas): `area NAME`
//! for each area (simulate, ingest, prep, register, label), `experiment NAME` for each
//! experiment (train both networks, score the maps into the predictions table), and `report`
//! (tables, figures, JSON and the `.rrd` recordings, read back from the lake). Each runs only
//! when its fingerprint changed, like the stages of a site pipeline.

use std::collections::BTreeMap;
use std::time::Instant;

use lts_core::SiteId;
use serde_json::{Value, json};

use super::{Runner, Stage, say, sha_of, stage_of, stat};
use crate::protocol::{
    AreaSpec, ExperimentSpec, NETWORKS, Protocol, build_area, load_area, maps_to_score, report,
    run_experiment, write_views,
};

impl Runner<'_> {
    /// What an area's stage reads and writes: the simulator's configuration, its manifest, and
    /// the catalog rows of its sessions (points, prep, registration, labels).
    fn area_fingerprint(&self, proto: &Protocol, spec: &AreaSpec) -> anyhow::Result<Value> {
        let site = SiteId::new(&spec.name)?;
        let sessions: serde_json::Map<String, Value> = self
            .lake
            .sessions(Some(&site))?
            .iter()
            .map(|r| {
                (
                    r.session.to_string(),
                    json!({
                        "points_version": r.points_version,
                        "prep": stage_of(r, "prep"),
                        "register": stage_of(r, "register"),
                        "label": stage_of(r, "label"),
                    }),
                )
            })
            .collect();
        Ok(json!({
            "sim": spec.sim,
            "manifest": stat(&proto.area_dir(&spec.name).join("manifest.json")),
            "sessions": sessions,
        }))
    }

    /// The session ids of an area as the lake lists them.
    fn area_sessions(&self, name: &str) -> anyhow::Result<Vec<String>> {
        let site = SiteId::new(name)?;
        let mut ids: Vec<String> = self
            .lake
            .sessions(Some(&site))?
            .iter()
            .map(|r| r.session.to_string())
            .collect();
        ids.sort();
        Ok(ids)
    }

    /// What an experiment reads and writes: the network's configuration, the labels of its
    /// training map, the maps it scores (their points, registration and labels), and the
    /// weights of both networks.
    fn experiment_fingerprint(
        &self,
        proto: &Protocol,
        exp: &ExperimentSpec,
    ) -> anyhow::Result<Value> {
        let mut maps = serde_json::Map::new();
        for a in &proto.areas {
            let site = SiteId::new(&a.name)?;
            let records = self.lake.sessions(Some(&site))?;
            for (session, trained) in
                maps_to_score(proto, exp, &a.name, &self.area_sessions(&a.name)?)
            {
                let r = records.iter().find(|r| r.session.as_str() == session);
                maps.insert(
                    format!("{}/{session}", a.name),
                    json!({
                        "trained_on_it": trained,
                        "points_version": r.map(|r| r.points_version),
                        "register": r.map_or(Value::Null, |r| stage_of(r, "register")),
                        "label": r.map_or(Value::Null, |r| stage_of(r, "label")),
                    }),
                );
            }
        }
        let train_site = SiteId::new(&exp.area)?;
        let train_label = self
            .lake
            .sessions(Some(&train_site))?
            .iter()
            .find(|r| r.session.as_str() == exp.session)
            .map_or(Value::Null, |r| stage_of(r, "label"));
        let weights: serde_json::Map<String, Value> = NETWORKS
            .iter()
            .map(|(_, n)| {
                let dir = proto.model_dir(&exp.name, n);
                (
                    n.to_string(),
                    json!({
                        "weights": sha_of(&dir.join(lts_model::model_dir::WEIGHTS)),
                        "info": stat(&dir.join(lts_model::model_dir::INFO)),
                    }),
                )
            })
            .collect();
        Ok(json!({
            "config": proto.model,
            "train": format!("{}/{}", exp.area, exp.session),
            "train_label": train_label,
            "maps_per_area": proto.maps_per_area,
            "maps": maps,
            "networks": weights,
        }))
    }

    /// What the report reads and writes: every experiment's fingerprint, every area's, and the
    /// files it writes.
    fn report_fingerprint(&self, proto: &Protocol) -> anyhow::Result<Value> {
        let areas = proto
            .areas
            .iter()
            .map(|a| self.area_fingerprint(proto, a))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let exps = proto
            .experiments
            .iter()
            .map(|e| self.experiment_fingerprint(proto, e))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let mut files = vec![
            stat(&proto.out.join("report.md")),
            stat(&proto.out.join("report.json")),
        ];
        files.extend(proto.areas.iter().map(|a| stat(&proto.rrd(&a.name))));
        Ok(json!({
            "title": proto.title,
            "model_name": proto.model_name,
            "areas": areas,
            "experiments": exps,
            "files": files,
        }))
    }
}

/// The protocol of a `[protocol]` pipeline.
fn protocol<'a>(r: &Runner<'a>) -> anyhow::Result<&'a Protocol> {
    r.p.protocol
        .as_ref()
        .ok_or_else(|| r.err("protocol", "missing"))
}

/// `area NAME`: area number `.0` (named `.1`) simulated, ingested, prepared, registered and
/// labelled.
pub struct AreaStage(pub usize, pub String);

impl Stage for AreaStage {
    fn name(&self) -> String {
        format!("area {}", self.1)
    }

    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let proto = protocol(r)?;
        r.area_fingerprint(proto, &proto.areas[self.0])
    }

    /// Builds the area when its fingerprint changed, else reads it back from the lake.
    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let proto = protocol(r)?;
        let spec = &proto.areas[self.0];
        let name = self.name();
        let t0 = Instant::now();
        let fp = r.area_fingerprint(proto, spec)?;
        let dir = proto.area_dir(&spec.name);
        if r.start(&name, &fp)? {
            let area = build_area(&r.lake, spec, &dir, r.progress)?;
            let summary = format!(
                "{} sessions of a {} x {} m area simulated, ingested, prepared, registered and labelled",
                area.manifest.sessions.len(),
                area.manifest.width_m,
                area.manifest.length_m
            );
            let after = r.area_fingerprint(proto, spec)?;
            r.record(&name, after, BTreeMap::new(), &summary)?;
            r.done(&name, &summary, t0)?;
            if let Some(v) = r.areas.as_mut() {
                v.push(area);
            }
        } else if r.opts.dry_run && r.pending.is_some() {
            r.areas = None;
        } else if r.areas.is_some() {
            let area = load_area(&r.lake, spec, &dir).map_err(|e| {
                r.err(
                    "protocol.areas",
                    format!("{e:#} (run with --force to build the area again)"),
                )
            })?;
            if let Some(v) = r.areas.as_mut() {
                v.push(area);
            }
        }
        Ok(())
    }
}

/// `experiment NAME`: experiment number `.0` (named `.1`), both networks trained and the
/// maps scored.
pub struct ExperimentStage(pub usize, pub String);

impl Stage for ExperimentStage {
    fn name(&self) -> String {
        format!("experiment {}", self.1)
    }

    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let proto = protocol(r)?;
        r.experiment_fingerprint(proto, &proto.experiments[self.0])
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let proto = protocol(r)?;
        let exp = &proto.experiments[self.0];
        let name = self.name();
        let t0 = Instant::now();
        let fp = r.experiment_fingerprint(proto, exp)?;
        if !r.start(&name, &fp)? {
            return Ok(());
        }
        let built = r.areas.as_deref().unwrap_or_default();
        run_experiment(&r.lake, proto, exp, built, r.progress)?;
        let summary = format!(
            "LTS-NET and the baseline trained on {}/{}, maps scored into the predictions table",
            exp.area, exp.session
        );
        let after = r.experiment_fingerprint(proto, exp)?;
        r.record(&name, after, BTreeMap::new(), &summary)?;
        r.done(&name, &summary, t0)
    }
}

/// `report`: the tables, figures, JSON and recordings, read back from the lake.
pub struct ReportStage;

impl Stage for ReportStage {
    fn name(&self) -> String {
        "report".into()
    }

    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        r.report_fingerprint(protocol(r)?)
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let proto = protocol(r)?;
        r.whole(self, |r| {
            let built = r.areas.as_deref().unwrap_or_default();
            let rrds = write_views(&r.lake, proto, built)?;
            let summary = report(
                &r.lake,
                proto,
                built,
                &rrds,
                r.started.elapsed().as_secs_f64(),
            )?;
            for line in summary.headlines(proto) {
                say!(r, "  {line}")?;
            }
            Ok(format!("report in {}", summary.report.display()))
        })
    }
}
