//! The simulation's configuration: site size, object counts, sessions, sensor, outputs.

use serde::{Deserialize, Serialize};

use crate::SimError;
use crate::lidar::LidarConfig;

/// Everything that decides a simulated site and its sessions; the same config (seed included)
/// always gives the same bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimConfig {
    /// Which scene generator draws the site: the parking lot (default) or the city street.
    pub generator: Generator,
    /// Master seed: the site layout and every session derive from it.
    pub seed: u64,
    /// Site extent along x, metres (the building strip is along x = 0).
    pub width_m: f64,
    /// Site extent along y, metres (parking rows run along x, stacked along y).
    pub length_m: f64,
    /// Number of sessions (`s00`, `s01`...).
    pub sessions: usize,
    /// Date of session 0 (RFC 3339); later sessions are one month apart.
    pub start_date: String,
    /// Building blocks along the x = 0 edge.
    pub buildings: usize,
    /// Depth of the building strip, metres.
    pub building_depth_m: f64,
    /// Light poles (on the medians).
    pub light_poles: usize,
    /// Trees (trunk + crown, on the medians).
    pub trees: usize,
    /// Fence segments along the three other edges (gaps between them are entrances).
    pub fence_segments: usize,
    /// Parked cars in every session (permanent ones included).
    pub cars: usize,
    /// Fraction of `cars` that never move (same bay, same pose, every session).
    pub permanent_car_fraction: f64,
    /// Pedestrians in every session (new places each session).
    pub pedestrians: usize,
    /// Bicycles in every session (along the fences).
    pub bicycles: usize,
    /// Construction huts; each appears from, or disappears after, some session.
    pub construction_huts: usize,
    /// Session at which a whole extra building block stands in the building strip (`None`: never).
    pub added_building_session: Option<usize>,
    /// When true the added block stays from `added_building_session` on; when false (default) it
    /// is present in that session only.
    pub added_building_persists: bool,
    /// Largest yaw of a session's `world_from_site`, degrees.
    pub max_offset_yaw_deg: f64,
    /// Largest horizontal translation of a session's `world_from_site`, metres.
    pub max_offset_translation_m: f64,
    /// Largest vertical translation of a session's `world_from_site`, metres.
    pub max_offset_z_m: f64,
    /// Whether session 0 is offset too (otherwise its world frame is the site frame).
    pub offset_session0: bool,
    /// The sensor.
    pub lidar: LidarConfig,
    /// Distance driven between two scans, metres.
    pub scan_spacing_m: f64,
    /// The drive follows every n-th aisle (plus the last one); 1 drives them all.
    pub aisle_stride: usize,
    /// Cell size of the ray-casting grid, metres.
    pub grid_cell_m: f64,
    /// Range the dynamic-point fraction of every session is expected in (checked by the tests).
    pub expected_dynamic_fraction: (f64, f64),
    /// Write `site.png` and `sessions_0_1.png` with the recordings.
    pub write_images: bool,
    /// Pixels per metre of the images.
    pub image_px_per_m: f64,
}

/// The scene generators: two independent ones, sharing only the ray caster and the sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Generator {
    /// A parking lot ([`crate::site`]).
    #[default]
    Lot,
    /// A city street ([`crate::street`]): `width_m` is its length, `length_m` the distance
    /// between the backs of its two rows of buildings; `cars` caps the parked vehicles; `trees`
    /// or `light_poles` at 0 leave out the rows of trees or lamps (their spacing is drawn).
    Street,
}

impl Default for SimConfig {
    /// A 70 x 90 m lot recorded five times with an HDL-32E.
    fn default() -> Self {
        Self {
            generator: Generator::Lot,
            seed: 1,
            width_m: 70.0,
            length_m: 90.0,
            sessions: 5,
            start_date: "2024-01-15T10:00:00Z".to_owned(),
            buildings: 4,
            building_depth_m: 8.0,
            light_poles: 10,
            trees: 14,
            fence_segments: 8,
            cars: 70,
            permanent_car_fraction: 0.15,
            pedestrians: 12,
            bicycles: 6,
            construction_huts: 2,
            added_building_session: None,
            added_building_persists: false,
            max_offset_yaw_deg: 3.0,
            max_offset_translation_m: 1.5,
            max_offset_z_m: 0.1,
            offset_session0: true,
            lidar: LidarConfig::default(),
            scan_spacing_m: 5.0,
            aisle_stride: 2,
            grid_cell_m: 4.0,
            expected_dynamic_fraction: (0.05, 0.45),
            write_images: true,
            image_px_per_m: 8.0,
        }
    }
}

impl SimConfig {
    /// The smaller of the paper's areas: a 40 x 30 m lot.
    pub fn small() -> Self {
        Self {
            width_m: 40.0,
            length_m: 30.0,
            buildings: 2,
            building_depth_m: 6.0,
            light_poles: 3,
            trees: 4,
            fence_segments: 5,
            cars: 9,
            pedestrians: 5,
            bicycles: 3,
            construction_huts: 1,
            aisle_stride: 1,
            ..Self::default()
        }
    }

    /// A 120 m city street, 44 m from the back of one row of buildings to the other, recorded by
    /// a 64-beam sensor (+-22.5 degrees, like an Ouster OS1-64) driven along it and back, one
    /// scan every 4 m: the second generator's default, for testing on a place no lot resembles.
    pub fn street() -> Self {
        Self {
            generator: Generator::Street,
            width_m: 120.0,
            length_m: 44.0,
            building_depth_m: 9.0,
            cars: 40,
            pedestrians: 24,
            bicycles: 8,
            lidar: LidarConfig::os1_64(),
            scan_spacing_m: 4.0,
            expected_dynamic_fraction: (0.02, 0.45),
            ..Self::default()
        }
    }

    /// A very small, coarse configuration for tests and fixtures (two sessions, a 16-beam sensor
    /// at 2 degree steps, scans every 8 m): runs in a fraction of a second in debug builds.
    pub fn tiny() -> Self {
        Self {
            sessions: 2,
            lidar: LidarConfig {
                beams: 16,
                azimuth_resolution_deg: 2.0,
                ..LidarConfig::default()
            },
            scan_spacing_m: 8.0,
            image_px_per_m: 3.0,
            ..Self::small()
        }
    }

    /// Checks the values that would make the simulation meaningless.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |m: String| Err(SimError::Config(m));
        if !(self.width_m.is_finite() && self.length_m.is_finite()) {
            return bad("site size must be finite".into());
        }
        if self.sessions == 0 {
            return bad("at least one session is needed".into());
        }
        if self.sessions > 100 {
            return bad("at most 100 sessions (ids s00..s99)".into());
        }
        if !(0.0..=1.0).contains(&self.permanent_car_fraction) {
            return bad("permanent_car_fraction must be in [0, 1]".into());
        }
        let l = &self.lidar;
        if l.beams == 0 || l.beams > 512 {
            return bad("lidar.beams must be 1..=512".into());
        }
        if !(l.azimuth_resolution_deg >= 0.01 && l.azimuth_resolution_deg <= 90.0) {
            return bad("lidar.azimuth_resolution_deg must be in [0.01, 90]".into());
        }
        if !(l.max_range_m > l.min_range_m && l.min_range_m >= 0.0) {
            return bad("lidar ranges must satisfy 0 <= min_range_m < max_range_m".into());
        }
        if !(0.0..1.0).contains(&l.dropout_probability) {
            return bad("lidar.dropout_probability must be in [0, 1)".into());
        }
        if !(l.range_noise_sigma_m >= 0.0 && l.range_noise_sigma_m < 1.0) {
            return bad("lidar.range_noise_sigma_m must be in [0, 1)".into());
        }
        if !(l.sensor_height_m > 0.2 && l.sensor_height_m < 10.0) {
            return bad("lidar.sensor_height_m must be in (0.2, 10)".into());
        }
        if self.scan_spacing_m.is_nan() || self.scan_spacing_m < 0.1 {
            return bad("scan_spacing_m must be at least 0.1".into());
        }
        if !(self.max_offset_yaw_deg >= 0.0
            && self.max_offset_translation_m >= 0.0
            && self.max_offset_z_m >= 0.0)
        {
            return bad("offsets must be non-negative".into());
        }
        if self.building_depth_m.is_nan() || self.building_depth_m < 2.0 {
            return bad("building_depth_m must be at least 2".into());
        }
        if !(self.image_px_per_m > 0.0 && self.image_px_per_m <= 50.0) {
            return bad("image_px_per_m must be in (0, 50]".into());
        }
        if let Some(s) = self.added_building_session
            && s >= self.sessions
        {
            return bad(format!(
                "added_building_session {s} is not a session (there are {})",
                self.sessions
            ));
        }
        Ok(())
    }
}
