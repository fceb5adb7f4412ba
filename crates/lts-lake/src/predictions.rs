//! The predictions table: what a trained model says about each prepared point of a session.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, Int32Array, RecordBatch};
use lts_core::{ModelId, PredictionMap, SessionId, SiteId};
use serde_json::Value;

use crate::error::{LakeError, Result};
use crate::lake::Lake;
use crate::schema::PREDICTIONS;

pub(crate) fn predictions_batch(
    site: &SiteId,
    session: &SessionId,
    model: &ModelId,
    m: &PredictionMap,
) -> Result<RecordBatch> {
    let n = m.len();
    if m.score.len() != n || m.votes.len() != n {
        return Err(LakeError::corrupt(
            PREDICTIONS.name,
            "prediction columns differ in length",
        ));
    }
    let s = |v: &str| crate::writer::repeated(v, n);
    let f = |it: Vec<f32>| -> ArrayRef { Arc::new(Float32Array::from(it)) };
    RecordBatch::try_new(
        PREDICTIONS.arrow_schema(),
        vec![
            s(site.as_str()),
            s(session.as_str()),
            s(model.as_str()),
            f(m.xyz.iter().map(|p| p[0]).collect()),
            f(m.xyz.iter().map(|p| p[1]).collect()),
            f(m.xyz.iter().map(|p| p[2]).collect()),
            f(m.score.clone()),
            Arc::new(Int32Array::from_iter_values(
                m.votes.iter().map(|&v| v.min(i32::MAX as u32) as i32),
            )),
        ],
    )
    .map_err(|e| LakeError::arrow(PREDICTIONS.name, e))
}

impl Lake {
    /// Stores the predictions of `model` for one session, replacing that model's earlier
    /// predictions of the session, in one commit; `meta` goes into the commit info.
    pub fn write_predictions(
        &self,
        site: &SiteId,
        session: &SessionId,
        model: &ModelId,
        map: &PredictionMap,
        meta: &HashMap<String, Value>,
    ) -> Result<i64> {
        let batch = predictions_batch(site, session, model, map)?;
        let mut meta = meta.clone();
        meta.insert("lts.site".into(), Value::from(site.as_str()));
        meta.insert("lts.session".into(), Value::from(session.as_str()));
        meta.insert("lts.model".into(), Value::from(model.as_str()));
        let doomed = |f: &crate::files::DataFile| {
            let p = |k: &str| f.partition.get(k).map(String::as_str);
            p("site") == Some(site.as_str())
                && p("session") == Some(session.as_str())
                && p("model") == Some(model.as_str())
        };
        self.replace_files(
            &PREDICTIONS,
            doomed,
            format!("site = '{site}' AND session = '{session}' AND model = '{model}'"),
            vec![batch],
            "predict",
            &meta,
        )
    }

    /// Reads the predictions of `model` for a session (empty when it was never run there).
    pub fn read_predictions(
        &self,
        site: &SiteId,
        session: &SessionId,
        model: &ModelId,
    ) -> Result<PredictionMap> {
        let decoded = self.block_on(self.read_partition(
            &PREDICTIONS,
            &[
                ("site", site.as_str()),
                ("session", session.as_str()),
                ("model", model.as_str()),
            ],
            None,
        ))?;
        let mut m = PredictionMap::default();
        for (file, batches) in &decoded {
            for b in batches {
                let f = |n: &str| crate::derived::column::<Float32Array>(&PREDICTIONS, file, b, n);
                let (x, y, z, s) = (f("x")?, f("y")?, f("z")?, f("score")?);
                let v = crate::derived::column::<Int32Array>(&PREDICTIONS, file, b, "votes")?;
                for r in 0..b.num_rows() {
                    m.xyz.push([x.value(r), y.value(r), z.value(r)]);
                    m.score.push(s.value(r));
                    m.votes.push(v.value(r).max(0) as u32);
                }
            }
        }
        Ok(m)
    }

    /// The models that have predictions for a session of `site`, sorted.
    pub fn prediction_models(&self, site: &SiteId, session: &SessionId) -> Result<Vec<ModelId>> {
        self.block_on(async {
            let table = self.load(&PREDICTIONS, None).await?;
            let list = crate::files::list_files(
                PREDICTIONS.name,
                &table,
                &[("site", site.as_str()), ("session", session.as_str())],
            )
            .await?;
            let mut out: Vec<ModelId> = list
                .iter()
                .filter_map(|f| f.partition.get("model"))
                .filter_map(|m| ModelId::new(m.as_str()).ok())
                .collect();
            out.sort();
            out.dedup();
            Ok(out)
        })
    }
}
