//! What every figure shares: the embedded font, the canvas, PNG encoding and the atomic write.

use std::fmt::Display;
use std::path::Path;
use std::sync::OnceLock;

use plotters::style::{FontStyle, RGBColor};

use crate::ReportError;

/// DejaVu Sans (see `assets/DejaVuSans-LICENSE.txt`).
static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// The font family every text style of this crate uses; the embedded font is registered under it.
pub(crate) const FONT: &str = "sans-serif";

/// Registers the embedded font with plotters, once per process.
pub(crate) fn ensure_font(path: &Path) -> Result<(), ReportError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(ReportError::Font {
            path: path.to_path_buf(),
        })
    }
}

/// Maps a plotters error to [`ReportError::Draw`] for `path`.
pub(crate) fn draw_err<E: Display>(path: &Path) -> impl Fn(E) -> ReportError + '_ {
    move |e| ReportError::Draw {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// An [`ReportError::InvalidInput`] for `path`.
pub(crate) fn invalid(path: &Path, reason: impl Into<String>) -> ReportError {
    ReportError::InvalidInput {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// A white RGB canvas of `width` x `height` pixels, 3 bytes per pixel, rows top to bottom.
pub(crate) fn canvas(width: u32, height: u32) -> Vec<u8> {
    vec![255u8; 3 * width as usize * height as usize]
}

/// Encodes an RGB canvas as PNG in memory and writes it to `path` atomically.
pub(crate) fn save_png(
    path: &Path,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> Result<(), ReportError> {
    let encode_err = |source| ReportError::Encode {
        path: path.to_path_buf(),
        source,
    };
    let mut bytes = Vec::with_capacity(rgb.len() / 4);
    {
        let mut enc = png::Encoder::new(&mut bytes, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut writer = enc.write_header().map_err(encode_err)?;
        writer.write_image_data(rgb).map_err(encode_err)?;
        writer.finish().map_err(encode_err)?;
    }
    lts_core::atomic::write_bytes_atomic(path, &bytes).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Line colours for curves and histograms: the Okabe-Ito palette (safe for colour-vision
/// deficiencies) without its yellow, which is illegible on white, then black and brown.
pub(crate) const PALETTE: [RGBColor; 8] = [
    RGBColor(0, 114, 178),   // blue
    RGBColor(213, 94, 0),    // vermillion
    RGBColor(0, 158, 115),   // bluish green
    RGBColor(204, 121, 167), // reddish purple
    RGBColor(230, 159, 0),   // orange
    RGBColor(86, 180, 233),  // sky blue
    RGBColor(0, 0, 0),       // black
    RGBColor(140, 86, 75),   // brown
];

/// The colour of the `i`-th series (cycling through [`PALETTE`]).
pub(crate) fn series_color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// Light grey of the fine grid lines.
pub(crate) const GRID_LIGHT: RGBColor = RGBColor(238, 238, 238);
/// Grey of the main grid lines.
pub(crate) const GRID_BOLD: RGBColor = RGBColor(215, 215, 215);
