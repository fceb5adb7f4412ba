//! `lts prep` and `lts register`.

use anyhow::Context as _;
use lts_core::{SessionId, SiteId};
use lts_prep::stage::{PrepConfig, RegisterConfig, needs_prep, prep_session, register_site};

use crate::cli::{PrepArgs, RegisterArgs};
use crate::commands::Context;
use crate::progress::new_bar;

pub(crate) fn read_config<T: for<'de> serde::Deserialize<'de> + Default>(
    path: Option<&std::path::Path>,
) -> anyhow::Result<T> {
    match path {
        None => Ok(T::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| p.display().to_string())?;
            serde_json::from_str(&text)
                .with_context(|| format!("{}: not a valid configuration", p.display()))
        }
    }
}

pub fn run_prep(ctx: &Context, a: PrepArgs) -> anyhow::Result<()> {
    let site = SiteId::new(&a.site).context("--site")?;
    let only = a
        .session
        .as_deref()
        .map(SessionId::new)
        .transpose()
        .context("--session")?;
    let cfg: PrepConfig = read_config(a.config.as_deref())?;
    let lake = ctx.open_lake()?;
    let records = lake.sessions(Some(&site))?;
    if records.is_empty() {
        anyhow::bail!("--site {site}: no session in {}", lake.root());
    }
    let todo: Vec<_> = records
        .iter()
        .filter(|r| only.as_ref().is_none_or(|s| &r.session == s))
        .filter(|r| only.is_some() || a.force || needs_prep(r, &cfg))
        .collect();
    if let Some(s) = &only
        && todo.is_empty()
    {
        anyhow::bail!("--session {s}: not a session of site {site}");
    }
    let bar = new_bar(ctx.quiet);
    bar.set_length(todo.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let skipped = records.len() - todo.len();
    for r in todo {
        bar.set_message(format!("preparing {}", r.session));
        let rep = prep_session(&lake, &site, &r.session, &cfg)?;
        bar.inc(1);
        bar.suspend(|| {
            println!(
                "prepared {site}/{}: {} points, {} ground, {} outliers in {:.1} s",
                rep.session, rep.points, rep.ground, rep.outliers, rep.seconds
            )
        });
    }
    bar.finish_and_clear();
    if skipped > 0 {
        println!("{skipped} sessions already prepared with these parameters (use --force to redo)");
    }
    Ok(())
}

pub fn run_register(ctx: &Context, a: RegisterArgs) -> anyhow::Result<()> {
    let site = SiteId::new(&a.site).context("--site")?;
    let reference = a
        .reference
        .as_deref()
        .map(SessionId::new)
        .transpose()
        .context("--reference")?;
    let cfg: RegisterConfig = read_config(a.config.as_deref())?;
    let lake = ctx.open_lake()?;
    let reports = register_site(&lake, &site, reference.as_ref(), &cfg, a.force)?;
    let mut failed = Vec::new();
    for r in &reports {
        let t = r.stage.pose();
        let (roll, pitch, yaw) = t.rotation.euler_angles();
        println!(
            "{site}/{} -> {}: t = ({:+.3}, {:+.3}, {:+.3}) m, yaw {:+.3} deg (roll {:+.3}, pitch {:+.3}), inliers {:.1} %, rmse {:.3} m{}",
            r.session,
            r.stage.reference,
            t.translation.x,
            t.translation.y,
            t.translation.z,
            yaw.to_degrees(),
            roll.to_degrees(),
            pitch.to_degrees(),
            100.0 * r.stage.inlier_ratio,
            r.stage.rmse_m,
            if !r.stage.converged {
                "  FAILED"
            } else if r.kept {
                "  (unchanged)"
            } else {
                ""
            }
        );
        if !r.stage.converged {
            failed.push(r.session.to_string());
        }
    }
    if !failed.is_empty() {
        anyhow::bail!(
            "--site {site}: registration failed for {}",
            failed.join(", ")
        );
    }
    Ok(())
}
