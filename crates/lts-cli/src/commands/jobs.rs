//! `lts plan`, `lts task` and `lts commit`: labelling and prep as sharded jobs (see
//! [`lts_label::shard`], [`lts_prep::shard`]); `task` and `commit` read the job's
//! [`JobKind`] from its plan.

use anyhow::Context as _;
use lts_core::{JobId, SiteId};
use lts_label::shard::{commit_labels, plan_labels, run_tasks};
use lts_lake::JobKind;

use crate::cli::{CommitArgs, PlanArgs, PlanWhat, TaskArgs};
use crate::commands::Context;
use crate::progress::Bar;

/// The kind of a planned job; the error names the job (`job J: no such job ...`) or its plan.
fn kind_of(lake: &lts_lake::Lake, job: &JobId) -> anyhow::Result<JobKind> {
    Ok(lake.job_files(job).plan_kind()?)
}

pub fn plan(ctx: &Context, a: PlanArgs) -> anyhow::Result<()> {
    let (site, tile_size, out, lambda) = match a.what {
        PlanWhat::Label {
            site,
            tile_size,
            out,
            lambda,
        } => (site, tile_size, out, lambda),
        PlanWhat::Prep { site, out, config } => {
            let site = SiteId::new(&site).context("--site")?;
            let job = JobId::new(&out).context("--out")?;
            let cfg: lts_prep::stage::PrepConfig =
                crate::commands::prep::read_config(config.as_deref())?;
            let lake = ctx.open_lake()?;
            let plan = lts_prep::shard::plan_prep(&lake, &site, &cfg, &job)?;
            println!(
                "planned job {job}: prep of {} sessions of {site} ({} tasks) in {}",
                plan.tasks.len(),
                plan.tasks.len(),
                lake.job_files(&job).location("")
            );
            println!(
                "next: lts task {job} --index I --count N (for I in 0..N), then lts commit {job}"
            );
            return Ok(());
        }
    };
    let site = SiteId::new(&site).context("--site")?;
    let job = JobId::new(&out).context("--out")?;
    crate::commands::label::check_lambda(lambda)?;
    let lake = ctx.open_lake()?;
    let (params, decay) = lts_pipeline::plans::label::resolve_params(&lake, &site, lambda)?;
    if decay != lts_label::decay::DecaySource::Given {
        println!(
            "{}",
            lts_pipeline::plans::label::describe_decay(params.lambda, &decay)
        );
    }
    let plan = plan_labels(&lake, &site, &params, tile_size, &job)?;
    let points: usize = plan.tasks.iter().map(|t| t.points).sum();
    println!(
        "planned job {job}: labels of {} sessions of {site} as {} tasks ({} points, {} m tiles, {:.2} m margin) in {}",
        plan.sessions.len(),
        plan.tasks.len(),
        points,
        plan.tile_size_m,
        plan.margin_m,
        lake.job_files(&job).location("")
    );
    println!(
        "next: lts task {job} --index I --count N (for I in 0..N, anywhere the lake is), then lts commit {job}"
    );
    Ok(())
}

pub fn task(ctx: &Context, a: TaskArgs) -> anyhow::Result<()> {
    let job = JobId::new(&a.job).context("JOB")?;
    let lake = ctx.open_lake()?;
    match kind_of(&lake, &job)? {
        JobKind::Prep => task_prep(ctx, &lake, &job, &a),
        JobKind::Label => task_label(ctx, &lake, &job, &a),
    }
}

fn task_prep(
    ctx: &Context,
    lake: &lts_lake::Lake,
    job: &JobId,
    a: &TaskArgs,
) -> anyhow::Result<()> {
    let rep = lts_prep::shard::run_prep_tasks(lake, job, a.index, a.count, &Bar::new(ctx.quiet))?;
    println!(
        "job {job}, worker {} of {}: {} sessions prepared, {} already done, in {:.2} s",
        a.index,
        a.count,
        rep.sessions.len(),
        rep.skipped,
        rep.seconds
    );
    Ok(())
}

fn task_label(
    ctx: &Context,
    lake: &lts_lake::Lake,
    job: &JobId,
    a: &TaskArgs,
) -> anyhow::Result<()> {
    let rep = run_tasks(lake, job, a.index, a.count, &Bar::new(ctx.quiet))?;
    println!(
        "job {job}, worker {} of {}: {} tasks run ({} points), {} already done, in {:.2} s; \
         read {} of the site's {} labelled points from the lake",
        a.index,
        a.count,
        rep.ran.len(),
        rep.points,
        rep.skipped.len(),
        rep.seconds,
        rep.points_read,
        rep.points_planned
    );
    Ok(())
}

pub fn commit(ctx: &Context, a: CommitArgs) -> anyhow::Result<()> {
    let job = JobId::new(&a.job).context("JOB")?;
    let lake = ctx.open_lake()?;
    match kind_of(&lake, &job)? {
        JobKind::Prep => commit_prep(&lake, &job),
        JobKind::Label => commit_label(&lake, &job),
    }
}

fn commit_prep(lake: &lts_lake::Lake, job: &JobId) -> anyhow::Result<()> {
    let rep = lts_prep::shard::commit_prep(lake, job)?;
    println!(
        "job {job} committed: {} sessions prepared ({}), prepared table version {}",
        rep.sessions.len(),
        rep.sessions
            .iter()
            .map(|s| s.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        rep.prepared_version
            .map_or("unchanged".to_string(), |v| v.to_string())
    );
    Ok(())
}

fn commit_label(lake: &lts_lake::Lake, job: &JobId) -> anyhow::Result<()> {
    let rep = commit_labels(lake, job)?;
    for (s, n) in rep.sessions.iter().zip(&rep.points) {
        println!("{s}: {n} points labelled");
    }
    println!(
        "job {job} committed: {}",
        lts_pipeline::plans::label::summary(
            &rep,
            &format!(
                "lambda {}",
                lts_label::shard::read_plan(lake, job)?.params.lambda
            ),
            Some(rep.seconds)
        )
    );
    Ok(())
}
