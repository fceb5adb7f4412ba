//! Streams a site of the lake to [Rerun](https://rerun.io): every session on a timeline, points in
//! the reference frame coloured by label and by prediction, the ground and outliers as their own
//! entities, the trajectories, a stability time series per tile, and what each job did.
//!
//! The work is split in three so that each part can be tested alone:
//!
//! - [`load_site`] reads a site from the lake into a [`SiteData`]: per session, point layers in the
//!   reference frame (the registration pose applied, as the label stage does), the trajectory, and
//!   text lines for every stage the catalog records; plus the per-tile history.
//! - [`log_site`] sends a [`SiteData`] to any [`rerun::RecordingStream`] (a file, a viewer, or the
//!   memory sink of the tests), decimated per entity ([`decimate`]), and [`blueprint`] gives the
//!   layout the viewer opens with.
//! - [`inspect`] reads an `.rrd` file (or a memory sink's messages) back: entities, timelines,
//!   point counts and colours, which the tests compare with what was sent.
//!
//! [`topdown`] draws the same colouring seen from above into a PNG, for where no viewer runs.
//!
//! # Entities
//!
//! ```text
//! site                                  view coordinates (right-handed, z up), static
//! site/<session>/labels                 Points3D, kept points coloured by label (0 stable .. 1 dynamic)
//! site/<session>/points                 Points3D, neutral: kept points of a session without labels yet
//!                                       (or every point of a session not prepared yet)
//! site/<session>/ground                 Points3D, neutral grey
//! site/<session>/outliers               Points3D, neutral dark grey
//! site/<session>/prediction/<model>     Points3D coloured by the model's score
//! site/<session>/trajectory             LineStrips3D, the sensor path
//! history/tile_<ix>_<iy>/mean_label     Scalars, the tile's mean label per session
//! jobs                                  TextLog, one entry per stage done on each session
//! info                                  TextDocument (static), the site and what was sent
//! ```
//!
//! Everything of a session is logged at its time on two timelines: `session` (its recording
//! time, a timestamp) and `session_index` (its position in time order, a sequence; the one the
//! blueprint opens on). A session's entities are cleared at the next session's time, so scrubbing
//! the timeline shows one session at a time.

pub mod decimate;
pub mod inspect;
mod load;
mod log;
pub mod topdown;

pub use load::{Frame, JobLine, Layer, LayerKind, LoadOptions, SessionData, SiteData, load_site};
pub use log::{
    EntityReport, GROUND_COLOR, LogOptions, LogReport, OUTLIER_COLOR, TRAJECTORY_COLOR,
    UNLABELLED_COLOR, blueprint, log_site,
};

use std::path::{Path, PathBuf};

use lts_core::{SessionId, SiteId};

/// Application id of the recordings.
pub const APP_ID: &str = "lts";

/// Name of the timestamp timeline of the sessions (their recording time).
pub const SESSION_TIMELINE: &str = "session";

/// Name of the sequence timeline of the sessions (their index in time order).
pub const SESSION_INDEX_TIMELINE: &str = "session_index";

/// Why a site could not be shown.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// The lake refused.
    #[error(transparent)]
    Lake(#[from] lts_lake::LakeError),
    /// The site has no session in the lake.
    #[error("site {0} is not in the lake (lts sessions lists the sites)")]
    UnknownSite(SiteId),
    /// The session is not a session of the site.
    #[error("session {session} of site {site} is not in the lake")]
    SessionNotFound {
        /// Site.
        site: SiteId,
        /// Session.
        session: SessionId,
    },
    /// The Rerun SDK refused (spawning the viewer, connecting, creating the file).
    #[error("rerun: {0}")]
    Rerun(#[from] rerun::RecordingStreamError),
    /// Flushing the stream to its sink failed.
    #[error("rerun: flushing the recording: {0}")]
    Flush(String),
    /// A file could not be written or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: std::io::Error,
    },
    /// An `.rrd` file could not be decoded.
    #[error("{}: not a readable .rrd file: {message}", path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The PNG could not be drawn or written.
    #[error(transparent)]
    Png(#[from] lts_report::ReportError),
    /// The arguments make no sense.
    #[error("{0}")]
    Invalid(String),
}

/// Where [`view_site`] sends the recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// An `.rrd` file, written atomically (a temporary file beside it, renamed when complete).
    Save(PathBuf),
    /// A new Rerun viewer (the `rerun` binary on PATH), or the one already listening.
    Spawn,
    /// A running viewer or server at this URL (e.g. `rerun+http://127.0.0.1:9876/proxy`).
    Connect(String),
}

/// Loads `site` from `lake` and sends it to `target` with the layout of [`blueprint`].
pub fn view_site(
    lake: &lts_lake::Lake,
    site: &SiteId,
    load: &LoadOptions,
    log: &LogOptions,
    target: &Target,
) -> Result<(SiteData, LogReport), VizError> {
    let data = load_site(lake, site, load)?;
    let report = send(&data, log, target)?;
    Ok((data, report))
}

/// Sends loaded data to `target` (see [`view_site`]).
pub fn send(data: &SiteData, log: &LogOptions, target: &Target) -> Result<LogReport, VizError> {
    let builder = rerun::RecordingStreamBuilder::new(APP_ID)
        .recording_name(format!("lts site {}", data.site))
        .default_enabled(true)
        .with_blueprint(blueprint(data));
    match target {
        Target::Save(path) => save_atomic(path, |tmp| {
            let rec = builder.save(tmp)?;
            let report = log_site(&rec, data, log)?;
            finish(rec)?;
            Ok(report)
        }),
        Target::Spawn => {
            let rec = builder.spawn()?;
            let report = log_site(&rec, data, log)?;
            finish(rec)?;
            Ok(report)
        }
        Target::Connect(url) => {
            let rec = builder.connect_grpc_opts(url.clone())?;
            let report = log_site(&rec, data, log)?;
            finish(rec)?;
            Ok(report)
        }
    }
}

/// Flushes everything to the sink and closes the stream (a file sink writes its footer when the
/// last handle is dropped).
fn finish(rec: rerun::RecordingStream) -> Result<(), VizError> {
    rec.flush_blocking()
        .map_err(|e| VizError::Flush(e.to_string()))?;
    drop(rec);
    Ok(())
}

/// Runs `write` on a temporary path beside `path`, then makes it `path` (fsync, rename, fsync of
/// the folder); on any error the temporary file is removed and `path` is untouched.
fn save_atomic<T>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<T, VizError>,
) -> Result<T, VizError> {
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |source| VizError::Io { path: p, source }
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| VizError::Invalid(format!("{}: not a file name", path.display())))?;
    if !dir.is_dir() {
        return Err(VizError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("folder {} does not exist", dir.display()),
            ),
        });
    }
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let out = write(&tmp)?;
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .map_err(io(&tmp))?;
        std::fs::rename(&tmp, path).map_err(io(path))?;
        lts_core::atomic::sync_dir(&dir).map_err(io(&dir))?;
        Ok(out)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn save_atomic_leaves_nothing_on_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.rrd");
        std::fs::write(&p, b"old").unwrap();
        let r: Result<(), VizError> = save_atomic(&p, |tmp| {
            std::fs::write(tmp, b"partial").unwrap();
            Err(VizError::Invalid("boom".into()))
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn save_atomic_refuses_a_missing_folder() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("nope").join("a.rrd");
        let r = save_atomic(&p, |_| Ok(()));
        let e = r.unwrap_err().to_string();
        assert!(e.contains("does not exist"), "{e}");
    }
}
