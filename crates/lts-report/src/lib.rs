//! Figures and Markdown tables for lts reports.
//!
//! The figures are PNG files drawn with [`plotters`] into an in-memory RGB buffer, encoded with
//! the `png` crate and written atomically ([`lts_core::atomic::write_bytes_atomic`]): a reader
//! sees either the previous file or the complete new one.
//!
//! - [`roc_figure`]: ROC curves with their AUC and G-mean-optimal points.
//! - [`histogram_figure`]: overlaid normalised histograms of values in `[0, 1]`.
//! - [`topdown_figure`]: side-by-side top-down maps of points coloured by a value in `[0, 1]`.
//! - [`MarkdownTable`] and [`fmt3`]: tables for the Markdown report.
//!
//! Text is set in DejaVu Sans, embedded in the crate (`assets/DejaVuSans.ttf`, licence in
//! `assets/DejaVuSans-LICENSE.txt`) and registered with plotters' `ab_glyph` font backend, so
//! drawing needs no system fonts.

pub mod colormap;
mod figure;
mod histogram;
mod markdown;
mod roc;
mod topdown;

pub use colormap::{Colormap, NAN_COLOR, stability_color};
pub use histogram::{HIST_HEIGHT, HIST_WIDTH, histogram_figure};
pub use markdown::{MarkdownTable, fmt3};
pub use roc::{ROC_HEIGHT, ROC_WIDTH, roc_figure};
pub use topdown::{Panel, topdown_figure};

use std::path::PathBuf;

/// Why a figure could not be made; every variant names the file that was being written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// Writing the file failed (missing folder, no permission, full disk, ...).
    #[error("writing {}: {source}", path.display())]
    Io {
        /// The figure's path.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// Encoding the image as PNG failed.
    #[error("encoding {} as PNG: {source}", path.display())]
    Encode {
        /// The figure's path.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: png::EncodingError,
    },
    /// Plotters failed to draw the figure.
    #[error("drawing {}: {message}", path.display())]
    Draw {
        /// The figure's path.
        path: PathBuf,
        /// Plotters' error, as text.
        message: String,
    },
    /// The embedded font could not be registered with plotters.
    #[error("drawing {}: the embedded font could not be loaded", path.display())]
    Font {
        /// The figure's path.
        path: PathBuf,
    },
    /// The arguments describe no valid figure (no panels, zero bins, mismatched lengths, ...).
    #[error("{}: {reason}", path.display())]
    InvalidInput {
        /// The figure's path.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

#[cfg(test)]
mod tests;
