//! `lts predict`: a trained model scores a session of the lake or a point-cloud file.

use anyhow::Context as _;
use lts_core::{SessionId, SiteId};
use lts_pipeline::plans::predict::{PredictInput, PredictOutput, PredictPlan, predict};

use crate::cli::PredictArgs;
use crate::commands::Context;
use crate::progress::Bar;

pub fn run(ctx: &Context, a: PredictArgs) -> anyhow::Result<()> {
    let input = match (&a.site, &a.session, &a.input) {
        (Some(site), Some(session), _) => PredictInput::Session {
            site: SiteId::new(site).context("--site")?,
            session: SessionId::new(session).context("--session")?,
        },
        (_, _, Some(input)) => {
            if a.out.is_none() {
                anyhow::bail!("--input needs --out FILE for the scored points");
            }
            PredictInput::File(input.clone())
        }
        _ => anyhow::bail!("give --site and --session, or --input"),
    };
    let Some((model, ensemble)) = a.model.split_first() else {
        anyhow::bail!("--model: give a model folder");
    };
    let plan = PredictPlan {
        model: model.clone(),
        ensemble: ensemble.to_vec(),
        input,
        out: a.out.clone(),
        model_id: a.model_id.clone(),
        batch: a.batch,
        rotations: a.rotations.map(|r| r as usize),
        scoring: a.scoring,
    };
    let what = match &plan.input {
        PredictInput::Session { site, session } => format!("{site}/{session}"),
        PredictInput::File(f) => f.display().to_string(),
    };
    let rep =
        predict(&ctx.open_lake()?, &plan, &Bar::new(ctx.quiet)).with_context(|| {
            match &plan.input {
                PredictInput::File(_) => "--input".to_owned(),
                PredictInput::Session { .. } => format!("scoring {what}"),
            }
        })?;
    let (n, rate) = (rep.points, rep.points_per_s);
    if rep.models > 1 {
        println!(
            "ensemble of {} models: each point's score is their mean; their mean threshold is {:.3}",
            rep.models, rep.threshold
        );
    }
    match (&plan.input, &rep.output) {
        (PredictInput::File(_), PredictOutput::File(out)) => println!(
            "scored {n} off-ground points of {what} ({rate:.0} points/s): {}",
            out.display()
        ),
        (_, PredictOutput::File(out)) => println!(
            "scored {n} points of {what} ({rate:.0} points/s): {}",
            out.display()
        ),
        (_, PredictOutput::Table { model_id, version }) => println!(
            "scored {n} points of {what} ({rate:.0} points/s) with model {model_id}: predictions table version {version}"
        ),
    }
    Ok(())
}
