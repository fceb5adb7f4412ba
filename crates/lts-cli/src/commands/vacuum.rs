//! `lts vacuum`.

use crate::cli::VacuumArgs;
use crate::commands::Context;

pub fn run(ctx: &Context, a: VacuumArgs) -> anyhow::Result<()> {
    let lake = ctx.open_lake()?;
    let report = lake.vacuum(a.dry_run)?;
    for p in &report.unreferenced {
        println!("{}", p.display());
    }
    println!(
        "{} {} unreferenced files ({} bytes)",
        if a.dry_run { "found" } else { "removed" },
        report.unreferenced.len(),
        report.bytes
    );
    Ok(())
}
