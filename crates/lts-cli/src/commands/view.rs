//! `lts view`.

use std::time::Instant;

use anyhow::Context as _;
use lts_core::SiteId;
use lts_pipeline::plans::view::{ViewPlan, view};
use lts_viz::Target;

use crate::cli::ViewArgs;
use crate::commands::{Context, session_flag};

pub fn run(ctx: &Context, a: ViewArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let target = match (&a.save, a.spawn, &a.connect) {
        (Some(p), _, _) => Some(Target::Save(p.clone())),
        (None, true, _) => Some(Target::Spawn),
        (None, false, Some(url)) => Some(Target::Connect(url.clone())),
        (None, false, None) => None,
    };
    let plan = ViewPlan {
        site: SiteId::new(&a.site).context("--site")?,
        session: session_flag(a.session.as_deref(), "--session")?,
        target,
        max_points: (!a.full).then_some(a.max_points),
        tile_size: a.tile_size,
        png: a.png.clone(),
    };
    let rep = view(&ctx.open_lake()?, &plan)?;
    for w in &rep.warnings {
        tracing::warn!("{w}");
    }
    let site = &plan.site;
    if let (Some(report), Some(target)) = (&rep.sent, &plan.target) {
        let decimated = report.entities.iter().filter(|e| e.sent < e.total).count();
        let dest = match target {
            Target::Save(p) => {
                let size = std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
                format!("wrote {} ({:.1} MB)", p.display(), size as f64 / 1e6)
            }
            Target::Spawn => "sent to the spawned viewer".to_owned(),
            Target::Connect(u) => format!("sent to {u}"),
        };
        println!(
            "site {site}: {} sessions, {} point and line entities, {} of {} points sent{}, {} history tiles, {} job lines; {dest} in {:.2} s",
            report.sessions,
            report.entities.len(),
            report.points_sent(),
            report.points_total(),
            if decimated > 0 {
                format!(
                    " ({decimated} entities decimated to {} points; --full sends all)",
                    a.max_points
                )
            } else {
                String::new()
            },
            report.tiles,
            report.text_logs,
            started.elapsed().as_secs_f64(),
        );
    }
    if let (Some(png), Some(n)) = (&a.png, rep.png_sessions) {
        println!(
            "site {site}: top-down picture of {n} sessions written to {}",
            png.display()
        );
    }
    Ok(())
}
