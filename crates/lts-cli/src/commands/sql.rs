//! `lts sql`: DataFusion over the lake (feature `sql`).

use crate::cli::SqlArgs;
use crate::commands::Context;

#[cfg(feature = "sql")]
pub fn run(ctx: &Context, a: SqlArgs) -> anyhow::Result<()> {
    use anyhow::Context as _;
    use lts_sql::{Engine, OutputFormat, Snapshot, query, write_batches};

    let format: OutputFormat = a
        .format
        .parse()
        .map_err(|e| anyhow::anyhow!("--format {e}"))?;
    if format == OutputFormat::Parquet && a.out.is_none() {
        anyhow::bail!("--format parquet: give the file with --out FILE.parquet");
    }
    let mut snap = Snapshot::default();
    for v in &a.versions {
        snap.add_version(v).context("--version")?;
    }
    if let Some(t) = &a.as_of {
        let t = chrono::DateTime::parse_from_rfc3339(t)
            .with_context(|| format!("--as-of {t}: want an RFC 3339 time"))?;
        snap.as_of = Some(t.with_timezone(&chrono::Utc));
    }
    let engine: Engine = a.engine.parse().context("--engine")?;
    let lake = ctx.open_lake()?;
    let (schema, batches) = query(&lake, &a.query, &snap, &engine)?;
    match &a.out {
        None => {
            let mut out = std::io::stdout().lock();
            write_batches(&schema, &batches, format, &mut out)?;
        }
        Some(path) => {
            let mut buf = Vec::new();
            write_batches(&schema, &batches, format, &mut buf)?;
            lts_core::atomic::write_bytes_atomic(path, &buf)
                .with_context(|| format!("--out {}", path.display()))?;
            let rows: usize = batches.iter().map(|b| b.num_rows()).sum();
            if !ctx.quiet {
                eprintln!("wrote {rows} rows to {}", path.display());
            }
        }
    }
    Ok(())
}

#[cfg(not(feature = "sql"))]
pub fn run(_ctx: &Context, _a: SqlArgs) -> anyhow::Result<()> {
    anyhow::bail!("this build of lts has no SQL (build it with `--features sql`)")
}
