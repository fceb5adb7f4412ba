//! The `history` stage: the per-tile stability history written to a file.

use anyhow::Context as _;
use lts_lake::HistoryQuery;
use serde_json::{Value, json};

use super::{Runner, Stage, create_parent, stage_of, stat};
use crate::plans::history::{HistoryEngine, HistoryPlan, TableFormat, history, write_rows};

/// `[history]`.
pub struct HistoryStage;

impl Stage for HistoryStage {
    fn name(&self) -> String {
        "history".into()
    }

    /// The parameters, every session's time and labels, and the output file.
    fn fingerprint(&self, r: &Runner<'_>) -> anyhow::Result<Value> {
        let Some(h) = &r.p.file.history else {
            return Ok(Value::Null);
        };
        let labels = r.per_session(
            |s| json!({"recorded_at": s.recorded_at.to_rfc3339(), "label": stage_of(s, "label")}),
        )?;
        Ok(json!({
            "params": {
                "tile_size": h.tile_size.unwrap_or(10.0),
                "threshold": h.threshold.unwrap_or(0.5),
                "bbox": h.bbox,
            },
            "labels": labels,
            "out": stat(&h.out),
        }))
    }

    fn run(&self, r: &mut Runner<'_>) -> anyhow::Result<()> {
        let p = r.p;
        let Some(h) = &p.file.history else {
            return Ok(());
        };
        r.whole(self, |r| {
            let plan = HistoryPlan {
                site: p.site.clone(),
                query: HistoryQuery {
                    tile_m: h.tile_size.unwrap_or(10.0),
                    bbox: h.bbox,
                    threshold: h.threshold.unwrap_or(0.5),
                },
                engine: HistoryEngine::Native,
            };
            let mut buf = Vec::new();
            history(&r.lake, &plan)
                .and_then(|rows| write_rows(&rows, TableFormat::of_file(&h.out), &mut buf))
                .with_context(|| format!("{}: [history]", p.path.display()))?;
            create_parent(&h.out)?;
            lts_core::atomic::write_bytes_atomic(&h.out, &buf)
                .with_context(|| h.out.display().to_string())?;
            Ok(format!("wrote {}", h.out.display()))
        })
    }
}
