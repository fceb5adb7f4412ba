//! Top-down pictures of a session, coloured by class.
//!
//! Each pixel casts a ray straight down through the session's scene, so the colour is that of the
//! topmost surface (crowns hide their trunks; in winter, porous crowns let the ground through in
//! places). Images are drawn in the **site frame** (north = +y up), so two sessions side by side
//! differ only by what changed on the site, not by their world offsets. The sensor positions are
//! black dots; a legend strip under the map shows the class colours in id order (ground first).

use std::path::{Path, PathBuf};

use lts_core::rng::hash_seed;
use lts_formats::raster::RgbImage;

use crate::SimError;
use crate::class::Class;
use crate::geometry::{Ray, Vec3};
use crate::sessions::SessionScene;

const OUTSIDE: [u8; 3] = [255, 255, 255];
const LEGEND_H: u32 = 16;

/// A top-down image of `session` at `px_per_m` pixels per metre, with its drive and a legend.
pub fn render_top_down(
    session: &SessionScene,
    width_m: f64,
    length_m: f64,
    px_per_m: f64,
) -> RgbImage {
    let w = ((width_m * px_per_m).ceil() as u32).max(1);
    let h = ((length_m * px_per_m).ceil() as u32).max(1);
    let swatch = 14u32;
    let legend_w = Class::ALL.len() as u32 * (swatch + 2) + 2;
    let mut img = RgbImage::filled(w.max(legend_w), h + LEGEND_H, OUTSIDE);
    let top = 200.0;
    for py in 0..h {
        for px in 0..w {
            let x = (px as f64 + 0.5) / px_per_m;
            let y = length_m - (py as f64 + 0.5) / px_per_m;
            let ray = Ray {
                origin: Vec3::new(x, y, top),
                dir: -Vec3::z(),
            };
            let key = hash_seed(&[0x7e4d, session.plan.seed, px as u64, py as u64]);
            if let Some(hit) = session.scene.cast(&ray, 0.0, top + 1.0, key) {
                let c = hit.class.color();
                // Shade by height so that roofs, cars and kerbs stand out from the ground.
                let z = top - hit.hit.t;
                let k = (0.75 + 0.25 * (z / 10.0).min(1.0)).min(1.0);
                let shade = |v: u8| (v as f64 * k) as u8;
                img.put(
                    px as i64,
                    py as i64,
                    [shade(c[0]), shade(c[1]), shade(c[2])],
                );
            }
        }
    }
    for pose in &session.trajectory.site_from_sensor {
        let t = pose.translation.vector;
        let (cx, cy) = (
            (t.x * px_per_m) as i64,
            ((length_m - t.y) * px_per_m) as i64,
        );
        for dy in -1..=1 {
            for dx in -1..=1 {
                img.put(cx + dx, cy + dy, [0, 0, 0]);
            }
        }
    }
    for (i, c) in Class::ALL.iter().enumerate() {
        let x0 = 2 + i as u32 * (swatch + 2);
        for y in (h + 2)..(h + LEGEND_H - 2) {
            for x in x0..x0 + swatch {
                img.put(x as i64, y as i64, c.color());
            }
        }
    }
    img
}

/// Writes `out_dir/site.png` (the first session) and, given a second session,
/// `out_dir/sessions_0_1.png` (both side by side, site frame); returns the paths written.
pub fn write_site_images(
    first: &SessionScene,
    second: Option<&SessionScene>,
    width_m: f64,
    length_m: f64,
    px_per_m: f64,
    out_dir: &Path,
) -> Result<Vec<PathBuf>, SimError> {
    let a = render_top_down(first, width_m, length_m, px_per_m);
    let site = out_dir.join("site.png");
    a.write_png(&site)?;
    let mut written = vec![site];
    if let Some(s) = second {
        let b = render_top_down(s, width_m, length_m, px_per_m);
        let pair = out_dir.join("sessions_0_1.png");
        a.beside(&b, 12, OUTSIDE).write_png(&pair)?;
        written.push(pair);
    }
    Ok(written)
}
