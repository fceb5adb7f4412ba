//! `lts check`.

use anyhow::Context as _;
use lts_core::SiteId;
use lts_pipeline::plans::check::{CheckPlan, check_files, check_site};

use crate::cli::CheckArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: CheckArgs) -> anyhow::Result<()> {
    if let Some(site) = &a.site {
        let site = SiteId::new(site).context("--site")?;
        let sessions = check_site(&ctx.open_lake()?, &site)?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&sessions)?);
            return Ok(());
        }
        for s in &sessions {
            let reg = match (&s.reference, s.overlap, s.rmse_m) {
                _ if !s.prepared => "not prepared (lts prep)".to_owned(),
                (Some(r), Some(o), Some(e)) => format!(
                    "-> {r} ({}{}): overlap {:.1} %, residual {:.3} m{}",
                    s.method.as_deref().unwrap_or("?"),
                    if s.start.as_deref() == Some("global-search") {
                        " from the global search"
                    } else {
                        ""
                    },
                    100.0 * o,
                    e,
                    if s.registered { "" } else { "  NOT REGISTERED" }
                ),
                _ => "not registered yet (lts register)".to_owned(),
            };
            let spacing = s
                .spacing_m
                .map_or(String::new(), |d| format!(", spacing {:.1} cm", d * 100.0));
            let tilt = s.tilt_deg.map_or(String::new(), |t| {
                format!(", frame tilted {t:.1} deg from the ground's vertical (levelled)")
            });
            println!(
                "{site}/{}: {} points{spacing}{tilt}, {reg}",
                s.session, s.points
            );
            if let Some(why) = &s.reason {
                println!("  {why}");
            }
        }
        return Ok(());
    }
    let plan = CheckPlan {
        files: a.files.clone(),
        cloud_topic: a.cloud_topic.clone(),
        pose_topic: a.pose_topic.clone(),
    };
    let checks = check_files(&plan);
    let failed: Vec<String> = checks
        .iter()
        .filter_map(|(f, r)| r.as_ref().err().map(|e| format!("{}: {e}", f.display())))
        .collect();
    if a.json {
        let ok: Vec<_> = checks.iter().filter_map(|(_, r)| r.as_ref().ok()).collect();
        println!("{}", serde_json::to_string_pretty(&ok)?);
    } else {
        for (_, r) in &checks {
            let Ok(c) = r else { continue };
            println!(
                "{} ({}, {:.1} MB)",
                c.path.display(),
                c.format,
                c.size_bytes as f64 / 1e6
            );
            for t in &c.topics {
                println!("  topic {} [{}]: {} messages", t.name, t.schema, t.messages);
            }
            if let Some(f) = &c.fixed_frame {
                println!(
                    "  frames: poses in {f:?}, clouds in {}",
                    c.cloud_frames
                        .iter()
                        .map(|f| format!("{f:?}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            for l in &c.tf {
                println!("  tf {l}");
            }
            if c.format == "mcap" {
                println!(
                    "  {} of {} clouds with a pose, over {:.1} s (largest gap {:.2} s), sensor path {:.1} m",
                    c.placed, c.clouds, c.time_span_s, c.largest_gap_s, c.trajectory_m
                );
                for u in &c.unplaced {
                    println!("  without a pose: cloud {u}");
                }
            }
            let per_scan = if c.placed > 1 {
                format!(
                    " ({} / {} / {} a scan: least, median, most)",
                    c.points_per_scan[0], c.points_per_scan[1], c.points_per_scan[2]
                )
            } else {
                String::new()
            };
            let no_return = match c.no_return {
                0 => String::new(),
                n => format!(" (and {n} at (0, 0, 0), no return: left out)"),
            };
            println!(
                "  {} points{no_return}{per_scan}{}",
                c.points,
                if c.fields.is_empty() {
                    String::new()
                } else {
                    format!(", fields {}", c.fields.join(", "))
                }
            );
            println!(
                "  box x {:.2}..{:.2}, y {:.2}..{:.2}, z {:.2}..{:.2} m; {:.1} points/m2",
                c.bbox.min[0],
                c.bbox.max[0],
                c.bbox.min[1],
                c.bbox.max[1],
                c.bbox.min[2],
                c.bbox.max[2],
                c.density_per_m2
            );
            if let Some(v) = c.viewpoint {
                println!("  viewpoint ({:.3}, {:.3}, {:.3})", v[0], v[1], v[2]);
            }
            match c.tilt_deg {
                Some(t) => println!("  ground {t:.1} deg from the frame's z"),
                None => println!("  ground: no level surface found to measure the frame's tilt"),
            }
            for w in &c.warnings {
                println!("  WARNING {w}");
            }
        }
    }
    if let Some(first) = failed.first() {
        anyhow::bail!(
            "{} of {} files could not be read (first: {first})",
            failed.len(),
            checks.len()
        );
    }
    Ok(())
}
