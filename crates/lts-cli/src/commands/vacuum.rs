//! `lts vacuum`.

use crate::cli::VacuumArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: VacuumArgs) -> anyhow::Result<()> {
    let lake = ctx.open_lake()?;
    anyhow::ensure!(
        a.retention_hours >= 0.0 && a.retention_hours.is_finite(),
        "--retention-hours must be a number of hours >= 0, not {}",
        a.retention_hours
    );
    let retention = std::time::Duration::from_secs_f64(a.retention_hours * 3600.0);
    let report = lake.vacuum(a.dry_run, retention)?;
    for p in &report.unreferenced {
        println!("{p}");
    }
    println!(
        "{} {} unreferenced files ({} bytes)",
        if a.dry_run { "found" } else { "removed" },
        report.unreferenced.len(),
        report.bytes
    );
    if report.too_young > 0 {
        println!(
            "left {} unreferenced files younger than {} h (a write may still be under way; \
             --retention-hours 0 removes them too)",
            report.too_young, a.retention_hours
        );
    }
    Ok(())
}
