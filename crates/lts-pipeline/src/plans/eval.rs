//! Eval: scores in one file against truth in another, matched point by point.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use lts_core::PointSet;
use lts_eval::matching::match_nearest;
use lts_eval::{Confusion, RocCurve, rmse};

/// Which files to compare, and how.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// Truth: a PLY or PCD with a `dynamic` property (1 dynamic, 0 stable).
    pub truth: PathBuf,
    /// Scores: a PLY with `scalar_stability` or a PCD with `stability`.
    pub pred: PathBuf,
    /// Threshold for the IoUs (default: the G-mean-optimal one).
    pub threshold: Option<f64>,
    /// Points farther than this from any truth point are unmatched (metres).
    pub max_match_m: f64,
}

/// The metrics of one evaluation.
#[derive(Debug, Clone, serde::Serialize)]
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
    /// Harmonic accuracy `2 SA DA / (SA + DA)`.
    pub harmonic_accuracy: f64,
}

/// A point-cloud file: PLY, PCD, or (when `kitti`) a KITTI `.bin` scan.
pub fn read_points(path: &Path, kitti: bool) -> anyhow::Result<PointSet> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    Ok(match ext.as_deref() {
        Some("ply") => lts_formats::ply::read_ply(path)?,
        Some("pcd") => lts_formats::pcd::read_pcd(path)?.points,
        Some("bin") if kitti => PointSet {
            xyz: lts_formats::kitti::read_kitti_bin(path)?.points,
            scalars: Vec::new(),
        },
        _ if kitti => anyhow::bail!("{}: use a .ply, .pcd or KITTI .bin file", path.display()),
        _ => anyhow::bail!("{}: use a .ply or .pcd file", path.display()),
    })
}

fn field<'a>(set: &'a PointSet, names: &[&str], path: &Path) -> anyhow::Result<&'a [f64]> {
    names
        .iter()
        .find_map(|n| set.scalar(n))
        .map(|f| f.values.as_slice())
        .with_context(|| format!("{}: no {} property", path.display(), names.join(" or ")))
}

/// Evaluates the plan's scores against its truth.
pub fn evaluate(plan: &EvalPlan) -> anyhow::Result<EvalReport> {
    let truth = read_points(&plan.truth, false)?;
    let pred = read_points(&plan.pred, false)?;
    let dynamic = field(&truth, &["dynamic"], &plan.truth)?;
    let score = field(&pred, &["scalar_stability", "stability"], &plan.pred)?;
    let m = match_nearest(&truth.xyz, &pred.xyz, plan.max_match_m)
        .with_context(|| plan.truth.display().to_string())?;
    let (mut s, mut t, mut tv) = (Vec::new(), Vec::new(), Vec::new());
    for (k, mm) in m.iter().enumerate() {
        if let Some(i) = mm {
            s.push(score[k] as f32);
            t.push(dynamic[*i] >= 0.5);
            tv.push(dynamic[*i] as f32);
        }
    }
    let roc = RocCurve::new(&s, &t)
        .with_context(|| format!("{} against {}", plan.pred.display(), plan.truth.display()))?;
    let best = roc.gmean_optimal();
    let threshold = plan.threshold.unwrap_or(best.threshold);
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
        harmonic_accuracy: c.harmonic_accuracy(),
    })
}
