//! History: the stability of each tile of an area for every session, in time order.

use lts_core::SiteId;
use lts_lake::{HistoryQuery, HistoryRow, Lake};

/// How the history is computed.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum HistoryEngine {
    /// Reads the labels directly.
    #[default]
    Native,
    /// A DataFusion query over the lake's tables, in this process (feature `sql`).
    Sql,
    /// The same query on the Ballista scheduler at this `df://HOST:PORT` (feature `ballista`).
    Ballista(String),
}

impl std::str::FromStr for HistoryEngine {
    type Err = String;

    /// `native`, `sql` or `df://HOST:PORT`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "native" => Ok(HistoryEngine::Native),
            "sql" => Ok(HistoryEngine::Sql),
            s if s.starts_with("df://") => Ok(HistoryEngine::Ballista(s.to_owned())),
            _ => Err("want native, sql or df://HOST:PORT (a Ballista scheduler)".into()),
        }
    }
}

/// How a table of rows is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TableFormat {
    /// Aligned columns.
    #[default]
    Table,
    /// Comma-separated values with a header.
    Csv,
    /// A JSON array.
    Json,
}

impl std::str::FromStr for TableFormat {
    type Err = String;

    /// `table`, `csv` or `json`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "table" => Ok(TableFormat::Table),
            "csv" => Ok(TableFormat::Csv),
            "json" => Ok(TableFormat::Json),
            _ => Err(format!("{s:?}: want table, csv or json")),
        }
    }
}

impl TableFormat {
    /// The format a file name asks for: `.csv`, `.json`, else the aligned table.
    pub fn of_file(path: &std::path::Path) -> TableFormat {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("csv") => TableFormat::Csv,
            Some("json") => TableFormat::Json,
            _ => TableFormat::Table,
        }
    }
}

/// One area's history.
#[derive(Debug, Clone)]
pub struct HistoryPlan {
    /// The site.
    pub site: SiteId,
    /// Tile side, area and threshold.
    pub query: HistoryQuery,
    /// How to compute it.
    pub engine: HistoryEngine,
}

/// Checks the plan's numbers: a positive tile side, a non-empty box. The message starts with
/// the setting at fault (`tile-size`, `bbox`).
pub fn check_query(q: &HistoryQuery) -> anyhow::Result<()> {
    if !(q.tile_m.is_finite() && q.tile_m > 0.0) {
        anyhow::bail!(
            "tile-size {}: must be a positive number of metres",
            q.tile_m
        );
    }
    if let Some([x0, y0, x1, y1]) = q.bbox
        && !(x0 < x1 && y0 < y1)
    {
        anyhow::bail!(
            "bbox {:?}: want XMIN,YMIN,XMAX,YMAX with XMIN < XMAX and YMIN < YMAX",
            [x0, y0, x1, y1]
        );
    }
    Ok(())
}

/// The rows of the plan's history; an error when there are none.
pub fn history(lake: &Lake, plan: &HistoryPlan) -> anyhow::Result<Vec<HistoryRow>> {
    check_query(&plan.query)?;
    let (site, q) = (&plan.site, &plan.query);
    let rows = match &plan.engine {
        HistoryEngine::Native => lake.label_history(site, q)?,
        HistoryEngine::Sql => sql_history(lake, site, q, None)?,
        HistoryEngine::Ballista(url) => sql_history(lake, site, q, Some(url.as_str()))?,
    };
    if rows.is_empty() {
        anyhow::bail!(
            "--site {site}: no labelled session (run lts label) or nothing inside --bbox"
        );
    }
    Ok(rows)
}

/// Writes `rows` in `format` to `out`.
pub fn write_rows(
    rows: &[HistoryRow],
    format: TableFormat,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<()> {
    let arrival = |r: &HistoryRow| {
        r.mean_label_at_arrival
            .map(|v| format!("{v:.4}"))
            .unwrap_or_default()
    };
    match format {
        TableFormat::Json => writeln!(out, "{}", serde_json::to_string_pretty(&rows)?)?,
        TableFormat::Csv => {
            writeln!(
                out,
                "tile_x,tile_y,session,recorded_at,points,mean_label,unstable_fraction,mean_sessions,mean_label_at_arrival"
            )?;
            for r in rows {
                writeln!(
                    out,
                    "{},{},{},{},{},{:.6},{:.6},{:.3},{}",
                    r.tile_x,
                    r.tile_y,
                    r.session,
                    r.recorded_at,
                    r.points,
                    r.mean_label,
                    r.unstable_fraction,
                    r.mean_sessions,
                    arrival(r)
                )?;
            }
        }
        TableFormat::Table => {
            writeln!(
                out,
                "{:>10} {:>10} {:<12} {:<20} {:>8} {:>8} {:>9} {:>9} {:>11}",
                "tile_x",
                "tile_y",
                "session",
                "recorded_at",
                "points",
                "label",
                "unstable",
                "sessions",
                "at arrival"
            )?;
            for r in rows {
                writeln!(
                    out,
                    "{:>10.1} {:>10.1} {:<12} {:<20} {:>8} {:>8.4} {:>9.4} {:>9.2} {:>11}",
                    r.tile_x,
                    r.tile_y,
                    r.session,
                    &r.recorded_at[..r.recorded_at.len().min(19)],
                    r.points,
                    r.mean_label,
                    r.unstable_fraction,
                    r.mean_sessions,
                    arrival(r)
                )?;
            }
        }
    }
    Ok(())
}

/// The history computed as SQL, in process or on the Ballista scheduler at `ballista`.
#[cfg(feature = "sql")]
fn sql_history(
    lake: &Lake,
    site: &SiteId,
    q: &HistoryQuery,
    ballista: Option<&str>,
) -> anyhow::Result<Vec<HistoryRow>> {
    use anyhow::Context as _;
    let engine = match ballista {
        None => lts_sql::Engine::InProcess,
        Some(url) => url.parse().context("--engine")?,
    };
    Ok(lts_sql::history(lake, site, q, &engine)?)
}

#[cfg(not(feature = "sql"))]
fn sql_history(
    _: &Lake,
    _: &SiteId,
    _: &HistoryQuery,
    _: Option<&str>,
) -> anyhow::Result<Vec<HistoryRow>> {
    anyhow::bail!("--engine sql: this build of lts has no SQL (build it with `--features sql`)")
}
