//! RGB images written as PNG.

use std::path::Path;

use crate::{FormatError, Result};

/// An 8-bit RGB image, row-major from the top-left corner.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `3 * width * height` bytes.
    pub pixels: Vec<u8>,
}

impl RgbImage {
    /// An image filled with one colour.
    pub fn filled(width: u32, height: u32, rgb: [u8; 3]) -> Self {
        let n = width as usize * height as usize;
        let mut pixels = Vec::with_capacity(n * 3);
        for _ in 0..n {
            pixels.extend_from_slice(&rgb);
        }
        Self {
            width,
            height,
            pixels,
        }
    }

    /// Sets one pixel; pixels outside the image are ignored.
    pub fn put(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let i = 3 * (y as usize * self.width as usize + x as usize);
        self.pixels[i..i + 3].copy_from_slice(&rgb);
    }

    /// The colour of one pixel, if inside the image.
    pub fn get(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = 3 * (y as usize * self.width as usize + x as usize);
        Some([self.pixels[i], self.pixels[i + 1], self.pixels[i + 2]])
    }

    /// Places `right` to the right of `self`, separated by `gap` pixels of `background`.
    pub fn beside(&self, right: &RgbImage, gap: u32, background: [u8; 3]) -> RgbImage {
        let width = self.width + gap + right.width;
        let height = self.height.max(right.height);
        let mut out = RgbImage::filled(width, height, background);
        for (img, x0) in [(self, 0), (right, self.width + gap)] {
            for y in 0..img.height {
                for x in 0..img.width {
                    if let Some(c) = img.get(x, y) {
                        out.put((x0 + x) as i64, y as i64, c);
                    }
                }
            }
        }
        out
    }

    /// Writes the image as PNG, atomically.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let expected = 3 * self.width as usize * self.height as usize;
        if self.pixels.len() != expected {
            return Err(FormatError::invalid(
                path,
                format!(
                    "image has {} bytes, {}x{} RGB needs {expected}",
                    self.pixels.len(),
                    self.width,
                    self.height
                ),
            ));
        }
        lts_core::atomic::write_atomic(path, |w| {
            let mut enc = png::Encoder::new(w, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(std::io::Error::other)?;
            writer
                .write_image_data(&self.pixels)
                .map_err(std::io::Error::other)?;
            writer.finish().map_err(std::io::Error::other)
        })
        .map_err(|e| FormatError::io(path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png_with_the_png_signature() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        let mut img = RgbImage::filled(4, 3, [255, 255, 255]);
        img.put(1, 1, [255, 0, 0]);
        img.beside(&img, 2, [0, 0, 0]).write_png(&p).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    }
}
