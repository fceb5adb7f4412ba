//! Reading a recording back: what entities it holds, on which timelines, with how many points of
//! which colours. The tests use it on the memory sink and on `.rrd` files; `lts view --save`
//! could be checked with it by anyone.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use rerun::log::{Chunk, LogMsg};

use crate::VizError;

/// What one entity of the recording holds (all rows together).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EntitySummary {
    /// Archetypes logged to it (`rerun.archetypes.Points3D`, ...).
    pub archetypes: BTreeSet<String>,
    /// Rows (log calls) over all chunks.
    pub rows: usize,
    /// Whether any row is static (timeless).
    pub is_static: bool,
    /// Timelines its rows are on.
    pub timelines: BTreeSet<String>,
    /// Times of its rows on the `session` timeline (nanoseconds since the epoch), sorted.
    pub session_times: Vec<i64>,
    /// Points3D positions, all rows concatenated.
    pub points: Vec<[f32; 3]>,
    /// Points3D colours as drawn: one per point (a single colour given for a row is repeated
    /// over the row's points), RGB.
    pub colors: Vec<[u8; 3]>,
    /// Vertices of its line strips.
    pub line_vertices: usize,
    /// Scalar values (time series), in row order.
    pub scalars: Vec<f64>,
    /// Texts (text logs and documents), in row order.
    pub texts: Vec<String>,
}

/// What a recording holds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RrdSummary {
    /// Entities of the recording (not of the blueprint), by path (`/site/s00/labels`).
    pub entities: BTreeMap<String, EntitySummary>,
    /// Every timeline of the recording.
    pub timelines: BTreeSet<String>,
    /// Application id of the recording.
    pub application_id: Option<String>,
    /// Entities of the blueprint store (the layout), by path.
    pub blueprint_entities: BTreeSet<String>,
    /// Whether a blueprint activation command came with it.
    pub blueprint_activated: bool,
    /// Messages read.
    pub messages: usize,
}

impl RrdSummary {
    /// The entity at `path` (with or without the leading `/`).
    pub fn entity(&self, path: &str) -> Option<&EntitySummary> {
        let key = if path.starts_with('/') {
            path.to_owned()
        } else {
            format!("/{path}")
        };
        self.entities.get(&key)
    }

    /// Points over all entities whose path starts with `prefix` (with or without the `/`).
    pub fn points_under(&self, prefix: &str) -> usize {
        let p = if prefix.starts_with('/') {
            prefix.to_owned()
        } else {
            format!("/{prefix}")
        };
        self.entities
            .iter()
            .filter(|(k, _)| k.starts_with(&p))
            .map(|(_, e)| e.points.len())
            .sum()
    }
}

fn add_chunk(summary: &mut RrdSummary, chunk: &Chunk) {
    let path = chunk.entity_path().to_string();
    let e = summary.entities.entry(path).or_default();
    e.rows += chunk.num_rows();
    e.is_static |= chunk.is_static();
    for (name, col) in chunk.timelines() {
        e.timelines.insert(name.to_string());
        summary.timelines.insert(name.to_string());
        if name.as_str() == crate::SESSION_TIMELINE {
            e.session_times.extend_from_slice(col.times_raw());
        }
    }
    e.session_times.sort_unstable();
    for d in chunk.components().component_descriptors() {
        if let Some(a) = d.archetype {
            e.archetypes.insert(a.to_string());
        }
    }
    let positions = rerun::Points3D::descriptor_positions().component;
    let colors = rerun::Points3D::descriptor_colors().component;
    if chunk.components().contains_component(positions) {
        let pos: Vec<Vec<[f32; 3]>> = chunk
            .iter_component::<rerun::components::Position3D>(positions)
            .map(|row| row.as_slice().iter().map(|p| p.0.0).collect())
            .collect();
        let col: Vec<Vec<[u8; 3]>> = chunk
            .iter_component::<rerun::components::Color>(colors)
            .map(|row| {
                row.as_slice()
                    .iter()
                    .map(|c| {
                        let [r, g, b, _] = c.to_array();
                        [r, g, b]
                    })
                    .collect()
            })
            .collect();
        for (k, p) in pos.iter().enumerate() {
            e.points.extend_from_slice(p);
            match col.get(k).map(Vec::as_slice) {
                Some([one]) => e.colors.extend(std::iter::repeat_n(*one, p.len())),
                Some(c) => e.colors.extend_from_slice(c),
                None => {}
            }
        }
    }
    let strips = rerun::LineStrips3D::descriptor_strips().component;
    if chunk.components().contains_component(strips) {
        e.line_vertices += chunk
            .iter_component::<rerun::components::LineStrip3D>(strips)
            .map(|row| row.as_slice().iter().map(|s| s.0.len()).sum::<usize>())
            .sum::<usize>();
    }
    let scalars = rerun::Scalars::descriptor_scalars().component;
    if chunk.components().contains_component(scalars) {
        for row in chunk.iter_component::<rerun::components::Scalar>(scalars) {
            e.scalars.extend(row.as_slice().iter().map(|s| s.0.0));
        }
    }
    for text in [
        rerun::TextLog::descriptor_text().component,
        rerun::TextDocument::descriptor_text().component,
    ] {
        if chunk.components().contains_component(text) {
            for row in chunk.iter_component::<rerun::components::Text>(text) {
                e.texts
                    .extend(row.as_slice().iter().map(|t| t.as_str().to_owned()));
            }
        }
    }
}

/// Summarises decoded messages (a memory sink's, or a file's).
pub fn summarize(msgs: impl IntoIterator<Item = LogMsg>) -> Result<RrdSummary, String> {
    let mut s = RrdSummary::default();
    for msg in msgs {
        s.messages += 1;
        match &msg {
            LogMsg::SetStoreInfo(info) => {
                if info.info.store_id.is_recording() {
                    s.application_id = Some(info.info.application_id().to_string());
                }
            }
            LogMsg::ArrowMsg(store, arrow) => {
                let chunk = Chunk::from_arrow_msg(arrow).map_err(|e| e.to_string())?;
                if store.is_blueprint() {
                    s.blueprint_entities.insert(chunk.entity_path().to_string());
                } else {
                    add_chunk(&mut s, &chunk);
                }
            }
            LogMsg::BlueprintActivationCommand(_) => s.blueprint_activated = true,
        }
    }
    Ok(s)
}

/// Reads and summarises an `.rrd` file.
pub fn read_rrd(path: &Path) -> Result<RrdSummary, VizError> {
    let file = std::fs::File::open(path).map_err(|source| VizError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let decode = |message: String| VizError::Decode {
        path: path.to_path_buf(),
        message,
    };
    let msgs = re_log_encoding::rrd::DecoderApp::decode_eager(std::io::BufReader::new(file))
        .map_err(|e| decode(e.to_string()))?
        .collect::<Result<Vec<LogMsg>, _>>()
        .map_err(|e| decode(e.to_string()))?;
    summarize(msgs).map_err(decode)
}
