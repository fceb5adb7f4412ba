//! `lts eval`.

use anyhow::Context as _;
use lts_core::PointSet;
use lts_eval::matching::match_nearest;
use lts_eval::{Confusion, RocCurve, rmse};

use crate::cli::EvalArgs;
use crate::commands::Context;

fn read_points(path: &std::path::Path) -> anyhow::Result<PointSet> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    Ok(match ext.as_deref() {
        Some("ply") => lts_formats::ply::read_ply(path)?,
        Some("pcd") => lts_formats::pcd::read_pcd(path)?.points,
        _ => anyhow::bail!("{}: use a .ply or .pcd file", path.display()),
    })
}

fn field<'a>(
    set: &'a PointSet,
    names: &[&str],
    path: &std::path::Path,
) -> anyhow::Result<&'a [f64]> {
    names
        .iter()
        .find_map(|n| set.scalar(n))
        .map(|f| f.values.as_slice())
        .with_context(|| format!("{}: no {} property", path.display(), names.join(" or ")))
}

/// The metrics of one evaluation.
#[derive(Debug, serde::Serialize)]
pub struct EvalReport {
    /// Points of the prediction file.
    pub predicted: usize,
    /// Of them, matched to a truth point.
    pub matched: usize,
    /// Not matched within the distance.
    pub unmatched: usize,
    /// ROC AUC of the scores against the truth.
    pub roc_auc: f64,
    /// The G-mean-optimal threshold.
    pub gmean_threshold: f64,
    /// The threshold used for the IoUs.
    pub threshold: f64,
    /// IoU of the stable class.
    pub iou_stable: f64,
    /// IoU of the unstable class.
    pub iou_unstable: f64,
    /// Mean IoU.
    pub miou: f64,
    /// RMSE of the scores against the truth values.
    pub rmse: f64,
    /// Static accuracy of the stable-only map.
    pub static_accuracy: f64,
    /// Dynamic accuracy.
    pub dynamic_accuracy: f64,
    /// sqrt(SA * DA).
    pub associated_accuracy: f64,
}

/// Evaluates `pred` against `truth`.
pub fn evaluate(a: &EvalArgs) -> anyhow::Result<EvalReport> {
    let truth = read_points(&a.truth)?;
    let pred = read_points(&a.pred)?;
    let dynamic = field(&truth, &["dynamic"], &a.truth)?;
    let score = field(&pred, &["scalar_stability", "stability"], &a.pred)?;
    let m = match_nearest(&truth.xyz, &pred.xyz, a.max_match_m)
        .with_context(|| a.truth.display().to_string())?;
    let (mut s, mut t, mut tv) = (Vec::new(), Vec::new(), Vec::new());
    for (k, mm) in m.iter().enumerate() {
        if let Some(i) = mm {
            s.push(score[k] as f32);
            t.push(dynamic[*i] >= 0.5);
            tv.push(dynamic[*i] as f32);
        }
    }
    let roc = RocCurve::new(&s, &t)
        .with_context(|| format!("{} against {}", a.pred.display(), a.truth.display()))?;
    let best = roc.gmean_optimal();
    let threshold = a.threshold.unwrap_or(best.threshold);
    let c = Confusion::new(&s, &t, threshold)?;
    Ok(EvalReport {
        predicted: pred.len(),
        matched: s.len(),
        unmatched: pred.len() - s.len(),
        roc_auc: roc.auc(),
        gmean_threshold: best.threshold,
        threshold,
        iou_stable: c.iou_stable(),
        iou_unstable: c.iou_unstable(),
        miou: c.miou(),
        rmse: rmse(&s, &tv)?,
        static_accuracy: c.static_accuracy(),
        dynamic_accuracy: c.dynamic_accuracy(),
        associated_accuracy: c.associated_accuracy(),
    })
}

pub fn run(_ctx: &Context, a: EvalArgs) -> anyhow::Result<()> {
    let r = evaluate(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!(
        "{} of {} points matched within {} m ({} unmatched)",
        r.matched, r.predicted, a.max_match_m, r.unmatched
    );
    println!("ROC AUC        {:.4}", r.roc_auc);
    println!("G-mean thresh. {:.4}", r.gmean_threshold);
    println!(
        "at {:.4}: IoU stable {:.4}, IoU unstable {:.4}, mIoU {:.4}",
        r.threshold, r.iou_stable, r.iou_unstable, r.miou
    );
    println!("RMSE           {:.4}", r.rmse);
    println!(
        "SA {:.4}  DA {:.4}  AA {:.4}",
        r.static_accuracy, r.dynamic_accuracy, r.associated_accuracy
    );
    Ok(())
}
