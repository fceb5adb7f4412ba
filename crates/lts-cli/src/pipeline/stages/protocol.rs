//! The stages of a `[protocol]` pipeline (the paper's protocol on simulated areas): `area NAME`
//! for each area (simulate, ingest, prep, register, label), `experiment NAME` for each
//! experiment (train both networks, score the maps into the predictions table), and `report`
//! (tables, figures, JSON and the `.rrd` recordings, read back from the lake). Each runs only
//! when its fingerprint changed, like the stages of a site pipeline.

use std::collections::BTreeMap;
use std::time::Instant;

use lts_core::SiteId;
use serde_json::{Value, json};

use super::{Runner, sha_of, stage_of, stat};
use crate::protocol::{
    Area, AreaSpec, ExperimentSpec, NETWORKS, Protocol, build_area, load_area, maps_to_score,
    report, run_experiment, write_views,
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

    /// Runs the protocol's stages in order.
    pub(super) fn protocol(&mut self, proto: &Protocol) -> anyhow::Result<()> {
        let started = Instant::now();
        // The areas as built or as found; None once one would run in a dry run.
        let mut areas: Option<Vec<Area>> = Some(Vec::new());
        for spec in &proto.areas {
            let name = format!("area {}", spec.name);
            let t0 = Instant::now();
            let fp = self.area_fingerprint(proto, spec)?;
            let dir = proto.area_dir(&spec.name);
            if self.start(&name, &fp)? {
                let area = build_area(&self.ctx, &self.lake, spec, &dir)?;
                let summary = format!(
                    "{} sessions of a {} x {} m area simulated, ingested, prepared, registered and labelled",
                    area.manifest.sessions.len(),
                    area.manifest.width_m,
                    area.manifest.length_m
                );
                let after = self.area_fingerprint(proto, spec)?;
                self.record(&name, after, BTreeMap::new(), &summary)?;
                self.done(&name, &summary, t0)?;
                if let Some(v) = areas.as_mut() {
                    v.push(area);
                }
            } else if self.opts.dry_run && self.pending.is_some() {
                areas = None;
            } else if let Some(v) = areas.as_mut() {
                v.push(load_area(&self.lake, spec, &dir).map_err(|e| {
                    self.err(
                        "protocol.areas",
                        format!("{e:#} (run with --force to build the area again)"),
                    )
                })?);
            }
        }
        for exp in &proto.experiments {
            let name = format!("experiment {}", exp.name);
            let t0 = Instant::now();
            let fp = self.experiment_fingerprint(proto, exp)?;
            if !self.start(&name, &fp)? {
                continue;
            }
            let built = areas.as_deref().unwrap_or_default();
            run_experiment(&self.ctx, &self.lake, proto, exp, built)?;
            let summary = format!(
                "LTS-NET and the baseline trained on {}/{}, maps scored into the predictions table",
                exp.area, exp.session
            );
            let after = self.experiment_fingerprint(proto, exp)?;
            self.record(&name, after, BTreeMap::new(), &summary)?;
            self.done(&name, &summary, t0)?;
        }
        let name = "report";
        let t0 = Instant::now();
        let fp = self.report_fingerprint(proto)?;
        if !self.start(name, &fp)? {
            return Ok(());
        }
        let built = areas.as_deref().unwrap_or_default();
        let rrds = write_views(&self.lake, proto, built)?;
        let summary = report(
            &self.lake,
            proto,
            built,
            &rrds,
            started.elapsed().as_secs_f64(),
        )?;
        for line in summary.headlines(proto) {
            out!("  {line}")?;
        }
        let text = format!("report in {}", summary.report.display());
        let after = self.report_fingerprint(proto)?;
        self.record(name, after, BTreeMap::new(), &text)?;
        self.done(name, &text, t0)?;
        Ok(())
    }
}
