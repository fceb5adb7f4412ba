//! `lts eval`.

use lts_pipeline::plans::eval::{EvalPlan, evaluate};

use crate::cli::EvalArgs;
use crate::commands::Context;

pub fn run(_ctx: &Context, a: EvalArgs) -> anyhow::Result<()> {
    let r = evaluate(&EvalPlan {
        truth: a.truth.clone(),
        pred: a.pred.clone(),
        threshold: a.threshold,
        max_match_m: a.max_match_m,
    })?;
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
        "SA {:.4}  DA {:.4}  AA {:.4}  HA {:.4}",
        r.static_accuracy, r.dynamic_accuracy, r.associated_accuracy, r.harmonic_accuracy
    );
    Ok(())
}
