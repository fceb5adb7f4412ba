//! `lts view`.

use std::time::Instant;

use anyhow::Context as _;
use lts_core::{SessionId, SiteId};
use lts_viz::topdown::topdown_png;
use lts_viz::{LoadOptions, LogOptions, Target};

use crate::cli::ViewArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: ViewArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let site = SiteId::new(&a.site).context("--site")?;
    let session = a
        .session
        .as_deref()
        .map(SessionId::new)
        .transpose()
        .context("--session")?;
    if !(a.tile_size.is_finite() && a.tile_size > 0.0) {
        anyhow::bail!(
            "--tile-size {}: must be a positive number of metres",
            a.tile_size
        );
    }
    if !a.full && a.max_points == 0 {
        anyhow::bail!("--max-points 0: want at least one point per entity (or --full)");
    }
    let target = match (&a.save, a.spawn, &a.connect) {
        (Some(p), _, _) => Some(Target::Save(p.clone())),
        (None, true, _) => Some(Target::Spawn),
        (None, false, Some(url)) => Some(Target::Connect(url.clone())),
        (None, false, None) => None,
    };
    let max_points = (!a.full).then_some(a.max_points);
    let lake = ctx.open_lake()?;
    let data = lts_viz::load_site(
        &lake,
        &site,
        &LoadOptions {
            session,
            tile_m: a.tile_size,
            threshold: 0.5,
            max_points,
        },
    )?;
    for w in &data.warnings {
        tracing::warn!("{w}");
    }
    let log = LogOptions {
        max_points,
        ..LogOptions::default()
    };
    if let Some(target) = &target {
        let what = match target {
            Target::Save(p) => format!("--save {}", p.display()),
            Target::Spawn => "--spawn".to_owned(),
            Target::Connect(u) => format!("--connect {u}"),
        };
        let report = lts_viz::send(&data, &log, target).with_context(|| what.clone())?;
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
    if let Some(png) = &a.png {
        topdown_png(&data, png).context("--png")?;
        println!(
            "site {site}: top-down picture of {} sessions written to {}",
            data.sessions.len(),
            png.display()
        );
    }
    Ok(())
}
