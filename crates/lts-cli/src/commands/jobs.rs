//! `lts plan`, `lts task` and `lts commit`: labelling as a sharded job (see
//! [`lts_label::shard`]).

use anyhow::Context as _;
use lts_core::{JobId, SiteId};
use lts_label::labels::LabelParams;
use lts_label::shard::{commit_labels, job_dir, plan_labels, run_tasks};

use crate::cli::{CommitArgs, PlanArgs, PlanWhat, TaskArgs};
use crate::commands::Context;
use crate::progress::new_bar;

pub fn plan(ctx: &Context, a: PlanArgs) -> anyhow::Result<()> {
    let PlanWhat::Label {
        site,
        tile_size,
        out,
        lambda,
    } = a.what;
    let site = SiteId::new(&site).context("--site")?;
    let job = JobId::new(&out).context("--out")?;
    let mut params = LabelParams::default();
    if let Some(l) = lambda {
        params.lambda = l;
        params.max_distance_m = LabelParams::cap_for(l, 1e-4);
    }
    params.validate().context("--lambda")?;
    let lake = ctx.open_lake()?;
    let plan = plan_labels(&lake, &site, &params, tile_size, &job)?;
    let points: usize = plan.tasks.iter().map(|t| t.points).sum();
    println!(
        "planned job {job}: labels of {} sessions of {site} as {} tasks ({} points, {} m tiles, {:.2} m margin) in {}",
        plan.sessions.len(),
        plan.tasks.len(),
        points,
        plan.tile_size_m,
        plan.margin_m,
        job_dir(&lake, &job)?.display()
    );
    println!(
        "next: lts task {job} --index I --count N (for I in 0..N, anywhere the lake is), then lts commit {job}"
    );
    Ok(())
}

pub fn task(ctx: &Context, a: TaskArgs) -> anyhow::Result<()> {
    let job = JobId::new(&a.job).context("JOB")?;
    let lake = ctx.open_lake()?;
    let bar = new_bar(ctx.quiet);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} tasks [{elapsed_precise}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let rep = run_tasks(&lake, &job, a.index, a.count, &mut |done, of| {
        bar.set_length(of as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    println!(
        "job {job}, worker {} of {}: {} tasks run ({} points), {} already done, in {:.2} s",
        a.index,
        a.count,
        rep.ran.len(),
        rep.points,
        rep.skipped.len(),
        rep.seconds
    );
    Ok(())
}

pub fn commit(ctx: &Context, a: CommitArgs) -> anyhow::Result<()> {
    let job = JobId::new(&a.job).context("JOB")?;
    let lake = ctx.open_lake()?;
    let rep = commit_labels(&lake, &job)?;
    for (s, n) in rep.sessions.iter().zip(&rep.points) {
        println!("{s}: {n} points labelled");
    }
    println!(
        "job {job} committed: {}",
        crate::commands::label::summary(
            &rep,
            lts_label::shard::read_plan(&lake, &job)?.params.lambda,
            Some(rep.seconds)
        )
    );
    Ok(())
}
