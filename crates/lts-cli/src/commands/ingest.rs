//! `lts ingest`.

use anyhow::Context as _;
use lts_core::{SessionId, SiteId};
use lts_ingest::{IngestOptions, IngestSummary};
use lts_pipeline::plans::ingest::{IngestPlan, ingest};

use crate::cli::IngestArgs;
use crate::commands::Context;
use crate::progress::Bar;

pub fn run(ctx: &Context, a: IngestArgs) -> anyhow::Result<()> {
    let plan = plan(&a)?;
    let summary = ingest(&ctx.open_lake()?, &plan, &Bar::new(ctx.quiet))?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&summary);
    }
    Ok(())
}

/// The arguments as a plan.
fn plan(a: &IngestArgs) -> anyhow::Result<IngestPlan> {
    let site = SiteId::new(&a.site).context("--site")?;
    let session = SessionId::new(&a.session).context("--session")?;
    let mut opts = IngestOptions::new(site, session);
    opts.recorded_at = a
        .recorded_at
        .as_deref()
        .map(|s| {
            chrono::DateTime::parse_from_rfc3339(s)
                .map(|t| t.with_timezone(&chrono::Utc))
                .with_context(|| format!("--recorded-at {s:?} is not an RFC 3339 time"))
        })
        .transpose()?;
    opts.cloud_topic = a.cloud_topic.clone();
    opts.pose_topic = a.pose_topic.clone();
    opts.poses_file = a.poses.clone();
    opts.voxel_m = a.voxel;
    opts.replace = a.replace;
    Ok(IngestPlan {
        options: opts,
        files: a.files.clone(),
    })
}

fn print_summary(s: &IngestSummary) {
    let pps = if s.seconds > 0.0 {
        s.input_points as f64 / s.seconds
    } else {
        0.0
    };
    println!(
        "ingested {}/{}: {} points ({}) from {} scans in {:.2} s, {:.0} points/s{}",
        s.site,
        s.session,
        s.points,
        s.read_text(),
        s.scans,
        s.seconds,
        pps,
        if s.skipped.is_empty() {
            String::new()
        } else {
            format!("; {} clouds skipped (no usable pose)", s.skipped.len())
        }
    );
}
