//! Sending a loaded site to a Rerun recording stream, and the viewer's layout.

use std::collections::BTreeMap;

use lts_report::colormap::stability_color;
use rerun::RecordingStream;
use rerun::blueprint::components::PanelState;
use rerun::blueprint::{
    Blueprint, BlueprintPanel, Horizontal, SelectionPanel, Spatial3DView, TextLogView, TimePanel,
    TimeSeriesView, Vertical,
};
use rerun::components::Color;

use crate::decimate;
use crate::load::{LayerKind, SiteData};
use crate::{SESSION_INDEX_TIMELINE, SESSION_TIMELINE, VizError};

/// Colour of ground points.
pub const GROUND_COLOR: [u8; 3] = [150, 150, 150];
/// Colour of outliers.
pub const OUTLIER_COLOR: [u8; 3] = [85, 85, 95];
/// Colour of points that have no value (no labels yet, or not prepared).
pub const UNLABELLED_COLOR: [u8; 3] = [190, 195, 210];
/// Colour of the trajectories.
pub const TRAJECTORY_COLOR: [u8; 3] = [30, 30, 40];

/// How [`log_site`] sends points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogOptions {
    /// At most this many points per entity (see [`decimate`]); None sends every point.
    pub max_points: Option<usize>,
    /// Radius of the points, metres.
    pub point_radius: f32,
}

impl Default for LogOptions {
    fn default() -> Self {
        Self {
            max_points: Some(500_000),
            point_radius: 0.04,
        }
    }
}

/// What was sent for one entity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EntityReport {
    /// Entity path.
    pub path: String,
    /// Points (or line vertices) sent.
    pub sent: usize,
    /// Points the lake holds for it.
    pub total: usize,
}

/// What [`log_site`] sent.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LogReport {
    /// Point and line entities, in the order sent.
    pub entities: Vec<EntityReport>,
    /// Sessions sent.
    pub sessions: usize,
    /// Tiles with a history series.
    pub tiles: usize,
    /// Text log entries.
    pub text_logs: usize,
}

impl LogReport {
    /// Points sent over all entities.
    pub fn points_sent(&self) -> usize {
        self.entities.iter().map(|e| e.sent).sum()
    }

    /// Points the lake holds for the entities sent.
    pub fn points_total(&self) -> usize {
        self.entities.iter().map(|e| e.total).sum()
    }
}

/// The entity of a session's subtree.
pub(crate) fn session_root(session: &str) -> String {
    format!("site/{session}")
}

/// The history entity of a tile with south-west corner (`x`, `y`) and side `tile_m`.
pub(crate) fn tile_entity(x: f64, y: f64, tile_m: f64) -> String {
    let ix = (x / tile_m).round() as i64;
    let iy = (y / tile_m).round() as i64;
    format!("history/tile_{ix}_{iy}/mean_label")
}

fn set_session_time(rec: &RecordingStream, at: &chrono::DateTime<chrono::Utc>, index: usize) {
    rec.set_timestamp_nanos_since_epoch(
        SESSION_TIMELINE,
        at.timestamp_nanos_opt().unwrap_or(i64::MAX),
    );
    rec.set_time_sequence(SESSION_INDEX_TIMELINE, index as i64);
}

fn color(c: [u8; 3]) -> Color {
    Color::from_rgb(c[0], c[1], c[2])
}

fn info_text(data: &SiteData, opts: &LogOptions) -> String {
    let mut t = format!(
        "# Site {}\n\n- sessions in the lake: {}; shown: {}\n- reference session: {}\n- local origin (world coordinates): ({:.3}, {:.3}, {:.3}); positions are relative to it\n- history tiles: {} m\n- points per entity: {}\n\n",
        data.site,
        data.site_sessions.len(),
        data.sessions
            .iter()
            .map(|s| s.id.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        data.reference.as_deref().unwrap_or("none (not registered)"),
        data.origin[0],
        data.origin[1],
        data.origin[2],
        data.tile_m,
        opts.max_points
            .map(|m| format!("at most {m} (evenly decimated)"))
            .unwrap_or_else(|| "all".into()),
    );
    t.push_str(
        "Colours: labels and predictions from light green (0, long-term stable) through ochre and \
         orange to dark red (1, dynamic); ground grey, outliers dark grey, points without labels \
         pale blue-grey; trajectories dark. Each session is shown at its recording time on the \
         `session` timeline and cleared at the next one.\n",
    );
    if !data.warnings.is_empty() {
        t.push_str("\n## Warnings\n\n");
        for w in &data.warnings {
            t.push_str(&format!("- {w}\n"));
        }
    }
    t
}

/// Logs `data` to `rec`: see the crate documentation for the entities and timelines.
pub fn log_site(
    rec: &RecordingStream,
    data: &SiteData,
    opts: &LogOptions,
) -> Result<LogReport, VizError> {
    let mut report = LogReport::default();
    rec.log_static("site", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
    rec.log_static(
        "info",
        &rerun::TextDocument::new(info_text(data, opts))
            .with_media_type(rerun::MediaType::markdown()),
    )?;
    let radius = opts.point_radius.max(1e-4);
    // The long-term map is one state of the site, not of a session: static, beside them.
    for layer in &data.map {
        let path = format!("site/map/{}", layer.kind.entity_suffix());
        let mut points = rerun::Points3D::new(layer.xyz.clone()).with_radii([radius]);
        if let Some(v) = &layer.values {
            points = points.with_colors(v.iter().map(|&x| color(stability_color(x))));
        }
        rec.log_static(path.as_str(), &points)?;
        report.entities.push(EntityReport {
            path,
            sent: layer.xyz.len(),
            total: layer.total,
        });
    }
    let mut previous: Option<String> = None;
    for s in &data.sessions {
        set_session_time(rec, &s.recorded_at, s.index);
        if let Some(p) = previous.take() {
            rec.log(p, &rerun::Clear::recursive())?;
        }
        let root = session_root(s.id.as_str());
        for layer in &s.layers {
            let path = format!("{root}/{}", layer.kind.entity_suffix());
            let idx = decimate::indices(layer.xyz.len(), opts.max_points);
            let xyz = decimate::select(&layer.xyz, &idx);
            let r = match layer.kind {
                LayerKind::Ground => radius * 0.75,
                _ => radius,
            };
            let mut points = rerun::Points3D::new(xyz).with_radii([r]);
            points = match &layer.values {
                Some(v) => points.with_colors(idx.iter().map(|&i| color(stability_color(v[i])))),
                None => points.with_colors([color(match layer.kind {
                    LayerKind::Ground => GROUND_COLOR,
                    LayerKind::Outliers => OUTLIER_COLOR,
                    _ => UNLABELLED_COLOR,
                })]),
            };
            rec.log(path.as_str(), &points)?;
            report.entities.push(EntityReport {
                path,
                sent: idx.len(),
                total: layer.total.max(layer.xyz.len()),
            });
        }
        if !s.trajectory.is_empty() {
            let path = format!("{root}/trajectory");
            rec.log(
                path.as_str(),
                &rerun::LineStrips3D::new([s.trajectory.clone()])
                    .with_colors([color(TRAJECTORY_COLOR)])
                    .with_radii([radius * 1.5]),
            )?;
            report.entities.push(EntityReport {
                path,
                sent: s.trajectory.len(),
                total: s.trajectory.len(),
            });
        }
        for j in &s.jobs {
            let level = if j.warning {
                rerun::TextLogLevel::WARN
            } else {
                rerun::TextLogLevel::INFO
            };
            rec.log(
                "jobs",
                &rerun::TextLog::new(j.text.as_str()).with_level(level),
            )?;
            report.text_logs += 1;
        }
        previous = Some(root);
        report.sessions += 1;
    }
    // The history: one series per tile, points at the sessions' times.
    let when: BTreeMap<&str, (usize, &chrono::DateTime<chrono::Utc>)> = data
        .site_sessions
        .iter()
        .enumerate()
        .map(|(k, (id, at))| (id.as_str(), (k, at)))
        .collect();
    let mut series: BTreeMap<String, ()> = BTreeMap::new();
    for row in &data.history {
        let path = tile_entity(row.tile_x, row.tile_y, data.tile_m);
        if !series.contains_key(&path) {
            rec.log_static(
                path.as_str(),
                &rerun::SeriesLines::new()
                    .with_names([format!("tile ({:.0}, {:.0}) m", row.tile_x, row.tile_y)]),
            )?;
            series.insert(path.clone(), ());
        }
        let Some((k, at)) = when.get(row.session.as_str()) else {
            continue;
        };
        set_session_time(rec, at, *k);
        rec.log(path.as_str(), &rerun::Scalars::single(row.mean_label))?;
    }
    report.tiles = series.len();
    rec.reset_time();
    Ok(report)
}

/// The layout the viewer opens with: the site in 3D on the left; on the right the per-tile
/// stability over the sessions above the jobs' log. The time panel (collapsed to its bar) is on
/// the `session_index` timeline, so the series' x axis spans the sessions (the `session`
/// timeline, with the recording times, is one click away); the blueprint and selection panels
/// start collapsed to leave the room to the views.
pub fn blueprint(data: &SiteData) -> Blueprint {
    let name = format!("site {}", data.site);
    Blueprint::new(
        Horizontal::new([
            Spatial3DView::new(name).with_origin("site").into(),
            Vertical::new([
                TimeSeriesView::new("mean label per tile")
                    .with_origin("history")
                    .into(),
                TextLogView::new("jobs").with_origin("jobs").into(),
            ])
            .with_row_shares([3.0, 2.0])
            .into(),
        ])
        .with_column_shares([3.0, 2.0]),
    )
    .with_time_panel(
        TimePanel::new()
            .with_timeline(SESSION_INDEX_TIMELINE)
            .with_state(PanelState::Collapsed),
    )
    .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tile_entities_name_the_tile_index() {
        assert_eq!(
            tile_entity(20.0, -10.0, 10.0),
            "history/tile_2_-1/mean_label"
        );
        assert_eq!(tile_entity(0.0, 0.0, 2.5), "history/tile_0_0/mean_label");
    }
}
