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

/// One tile of the site's long-term map as one version of the maps table held it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MapHistoryRow {
    /// Tile corner x, world metres (as the label history's).
    pub tile_x: f64,
    /// Tile corner y.
    pub tile_y: f64,
    /// The maps table version.
    pub version: i64,
    /// The latest session fused into that version.
    pub last_session: String,
    /// Sessions fused.
    pub sessions: usize,
    /// Voxels of the tile.
    pub voxels: usize,
    /// Of which long-term stable.
    pub stable: usize,
    /// Of which the latest state of the rest.
    pub latest: usize,
    /// Mean stability of the tile's voxels.
    pub mean_stability: f64,
}

/// How the site's long-term map evolved: every tile of every version of its map (each
/// `lts map` update), oldest first, read by time travel; an error when the site has no map.
pub fn map_history(
    lake: &Lake,
    site: &SiteId,
    q: &HistoryQuery,
) -> anyhow::Result<Vec<MapHistoryRow>> {
    check_query(q)?;
    let commits = lake.map_commits(site)?;
    if commits.is_empty() {
        anyhow::bail!("--site {site}: no map yet (run lts map --site {site})");
    }
    let mut out = Vec::new();
    for c in commits {
        let Some((commit, map)) = lake.read_map(site, Some(c.version))? else {
            continue;
        };
        let frame = crate::plans::export::site_frame(lake, site, &map.sessions)?;
        let mut tiles: std::collections::BTreeMap<(i64, i64), (usize, usize, f64)> =
            Default::default();
        for i in 0..map.len() {
            let w = frame.to_world(map.xyz[i]);
            if let Some(b) = q.bbox
                && (w[0] < b[0] || w[1] < b[1] || w[0] > b[2] || w[1] > b[3])
            {
                continue;
            }
            let t = (
                (w[0] / q.tile_m).floor() as i64,
                (w[1] / q.tile_m).floor() as i64,
            );
            let e = tiles.entry(t).or_default();
            e.0 += 1;
            e.1 += usize::from(map.layer[i] == lts_core::MapLayer::Stable);
            e.2 += f64::from(map.stability[i]);
        }
        let last = map
            .sessions
            .last()
            .map(|s| s.to_string())
            .unwrap_or_default();
        for ((tx, ty), (n, stable, sum)) in tiles {
            out.push(MapHistoryRow {
                tile_x: tx as f64 * q.tile_m,
                tile_y: ty as f64 * q.tile_m,
                version: commit.version,
                last_session: last.clone(),
                sessions: map.sessions.len(),
                voxels: n,
                stable,
                latest: n - stable,
                mean_stability: sum / n as f64,
            });
        }
    }
    out.sort_by(|a, b| {
        (a.tile_x, a.tile_y, a.version)
            .partial_cmp(&(b.tile_x, b.tile_y, b.version))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    if out.is_empty() {
        anyhow::bail!("--site {site}: nothing of the map inside --bbox");
    }
    Ok(out)
}

/// Writes map history rows in `format` to `out`.
pub fn write_map_rows(
    rows: &[MapHistoryRow],
    format: TableFormat,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<()> {
    match format {
        TableFormat::Json => writeln!(out, "{}", serde_json::to_string_pretty(&rows)?)?,
        TableFormat::Csv => {
            writeln!(
                out,
                "tile_x,tile_y,version,last_session,sessions,voxels,stable,latest,mean_stability"
            )?;
            for r in rows {
                writeln!(
                    out,
                    "{},{},{},{},{},{},{},{},{:.6}",
                    r.tile_x,
                    r.tile_y,
                    r.version,
                    r.last_session,
                    r.sessions,
                    r.voxels,
                    r.stable,
                    r.latest,
                    r.mean_stability
                )?;
            }
        }
        TableFormat::Table => {
            writeln!(
                out,
                "{:>10} {:>10} {:>7} {:<12} {:>8} {:>8} {:>8} {:>8} {:>9}",
                "tile_x",
                "tile_y",
                "version",
                "last",
                "sessions",
                "voxels",
                "stable",
                "latest",
                "stability"
            )?;
            for r in rows {
                writeln!(
                    out,
                    "{:>10.1} {:>10.1} {:>7} {:<12} {:>8} {:>8} {:>8} {:>8} {:>9.4}",
                    r.tile_x,
                    r.tile_y,
                    r.version,
                    r.last_session,
                    r.sessions,
                    r.voxels,
                    r.stable,
                    r.latest,
                    r.mean_stability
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
