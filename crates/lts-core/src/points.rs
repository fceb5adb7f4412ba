//! Point sets as files hold them, and sensor scans as recordings hold them.

/// The storage type of a scalar field in a file; values are always handed out as `f64`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ScalarKind {
    /// Signed 8-bit integer.
    I8,
    /// Unsigned 8-bit integer.
    U8,
    /// Signed 16-bit integer.
    I16,
    /// Unsigned 16-bit integer.
    U16,
    /// Signed 32-bit integer.
    I32,
    /// Unsigned 32-bit integer.
    U32,
    /// 32-bit float.
    F32,
    /// 64-bit float.
    F64,
}

impl ScalarKind {
    /// Size of one value in bytes.
    pub fn size(self) -> usize {
        match self {
            ScalarKind::I8 | ScalarKind::U8 => 1,
            ScalarKind::I16 | ScalarKind::U16 => 2,
            ScalarKind::I32 | ScalarKind::U32 | ScalarKind::F32 => 4,
            ScalarKind::F64 => 8,
        }
    }
}

/// One named per-point scalar (intensity, class, ring, stability...).
#[derive(Debug, Clone, PartialEq)]
pub struct ScalarField {
    /// Field name as in the file (`intensity`, `class`, `scalar_stability`).
    pub name: String,
    /// How the file stores it (and how a writer should store it).
    pub kind: ScalarKind,
    /// One value per point.
    pub values: Vec<f64>,
}

/// Points with named scalar fields, in the coordinates of the file they came from.
///
/// Coordinates are `f64` so that maps in UTM-sized coordinates keep their precision.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointSet {
    /// x, y, z per point.
    pub xyz: Vec<[f64; 3]>,
    /// Other per-point fields, each as long as `xyz`.
    pub scalars: Vec<ScalarField>,
}

impl PointSet {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when there is no point.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// The field called `name`, if any.
    pub fn scalar(&self, name: &str) -> Option<&ScalarField> {
        self.scalars.iter().find(|f| f.name == name)
    }

    /// Adds (or replaces) a field; `values` must have one entry per point.
    pub fn set_scalar(&mut self, name: &str, kind: ScalarKind, values: Vec<f64>) {
        debug_assert_eq!(values.len(), self.xyz.len());
        let field = ScalarField {
            name: name.to_owned(),
            kind,
            values,
        };
        match self.scalars.iter_mut().find(|f| f.name == name) {
            Some(f) => *f = field,
            None => self.scalars.push(field),
        }
    }

    /// Intensity values, from a field named `intensity` (or `i`, `reflectivity`, `remission`).
    pub fn intensity(&self) -> Option<&[f64]> {
        ["intensity", "i", "reflectivity", "remission"]
            .iter()
            .find_map(|n| self.scalar(n))
            .map(|f| f.values.as_slice())
    }
}

/// One sensor sweep: points in the sensor frame at one time.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scan {
    /// Acquisition time, nanoseconds (ROS header stamp, or a synthetic index-based time).
    pub stamp_ns: i64,
    /// The frame the points are expressed in (`velodyne`, `os_sensor`...); empty when unknown.
    pub frame_id: String,
    /// Finite points only (NaN points of organised clouds are dropped by the readers).
    pub points: Vec<[f64; 3]>,
    /// Intensity per point, when the source has it.
    pub intensity: Option<Vec<f32>>,
}

impl Scan {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when the scan holds no point.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The points of one session as the lake stores them: f32 in the site's local frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SessionMap {
    /// x, y, z per point (local frame: world minus the site origin).
    pub xyz: Vec<[f32; 3]>,
    /// Intensity per point, when the source had it.
    pub intensity: Option<Vec<f32>>,
    /// Index of the scan each point came from.
    pub scan: Vec<u32>,
}

impl SessionMap {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when there is no point.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// Appends all points of `other` (intensity is kept only when both have it).
    pub fn extend(&mut self, other: &SessionMap) {
        let had_points = !self.xyz.is_empty();
        self.xyz.extend_from_slice(&other.xyz);
        self.scan.extend_from_slice(&other.scan);
        self.intensity = match (self.intensity.take(), &other.intensity) {
            (Some(mut a), Some(b)) => {
                a.extend_from_slice(b);
                Some(a)
            }
            (None, Some(b)) if !had_points => Some(b.clone()),
            _ => None,
        };
    }
}

/// A session after preparation: its points with the ground and outlier flags and normals.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PreparedMap {
    /// x, y, z per point, in the site's local frame of the session (as ingested).
    pub xyz: Vec<[f32; 3]>,
    /// True for ground points (Cloth Simulation Filter).
    pub ground: Vec<bool>,
    /// True for statistical outliers.
    pub outlier: Vec<bool>,
    /// Unit normal per point.
    pub normal: Vec<[f32; 3]>,
}

impl PreparedMap {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when there is no point.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// Indices of the points the method labels: off the ground and not outliers.
    pub fn kept(&self) -> Vec<usize> {
        (0..self.len())
            .filter(|&i| !self.ground[i] && !self.outlier[i])
            .collect()
    }

    /// Appends the points of `other`.
    pub fn append(&mut self, other: PreparedMap) {
        self.xyz.extend(other.xyz);
        self.ground.extend(other.ground);
        self.outlier.extend(other.outlier);
        self.normal.extend(other.normal);
    }
}

/// Stability labels of one session's points.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LabelMap {
    /// x, y, z per labelled point, in the reference session's local frame.
    pub xyz: Vec<[f32; 3]>,
    /// `1 - exp(-lambda * max_d)`: 0 stable, 1 dynamic.
    pub label: Vec<f32>,
    /// Largest nearest-neighbour distance to another session that covers the point (capped).
    pub max_d: Vec<f32>,
    /// The session that gave `max_d` (index into the run's session list), -1 when none did.
    pub argmax: Vec<i32>,
    /// How many other sessions covered the point.
    pub n_sessions: Vec<u16>,
}

impl LabelMap {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when there is no point.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// Appends the points of `other`.
    pub fn append(&mut self, other: LabelMap) {
        self.xyz.extend(other.xyz);
        self.label.extend(other.label);
        self.max_d.extend(other.max_d);
        self.argmax.extend(other.argmax);
        self.n_sessions.extend(other.n_sessions);
    }

    /// Keeps the first `at` points and returns the rest (all of them when `at` is past the end:
    /// none is left).
    pub fn split_off(&mut self, at: usize) -> LabelMap {
        let at = at.min(self.len());
        LabelMap {
            xyz: self.xyz.split_off(at),
            label: self.label.split_off(at),
            max_d: self.max_d.split_off(at),
            argmax: self.argmax.split_off(at),
            n_sessions: self.n_sessions.split_off(at),
        }
    }
}

/// A trained model's stability predictions for one session's points.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PredictionMap {
    /// x, y, z per scored point, in the reference session's local frame.
    pub xyz: Vec<[f32; 3]>,
    /// Predicted stability averaged over the submaps that held the point: 0 stable, 1 dynamic.
    pub score: Vec<f32>,
    /// How many submaps scored the point.
    pub votes: Vec<u32>,
}

impl PredictionMap {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when there is no point.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }
}

/// Which layer of a site's long-term map a voxel belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum MapLayer {
    /// Long-term stable structure: stable on average and seen in enough sessions.
    Stable,
    /// The latest state of everything else: what the last session saw there.
    Latest,
}

impl MapLayer {
    /// The layer's name as stored: `stable` or `latest`.
    pub const fn as_str(self) -> &'static str {
        match self {
            MapLayer::Stable => "stable",
            MapLayer::Latest => "latest",
        }
    }

    /// The layer named `s` (`stable` or `latest`).
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "stable" => Some(MapLayer::Stable),
            "latest" => Some(MapLayer::Latest),
            _ => None,
        }
    }
}

/// A site's long-term map: one point per occupied voxel of the fused sessions, in the
/// reference session's local frame, with its stability and the sessions that observed it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LongTermMap {
    /// The sessions fused, in time order; `seen` indexes this list.
    pub sessions: Vec<crate::SessionId>,
    /// The voxel's point: the centroid of the points its stability comes from.
    pub xyz: Vec<[f32; 3]>,
    /// Mean stability of those points: 0 long-term stable, 1 dynamic.
    pub stability: Vec<f32>,
    /// How many points the centroid and the stability average.
    pub n_points: Vec<u32>,
    /// The layer of each voxel.
    pub layer: Vec<MapLayer>,
    /// The sessions that observed each voxel: [`LongTermMap::words`] 64-bit words per voxel,
    /// bit `s` set when session `s` had a point there.
    pub seen: Vec<u64>,
}

impl LongTermMap {
    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    /// True when there is no voxel.
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    /// The 64-bit words of `seen` per voxel for `sessions` sessions.
    pub const fn words_for(sessions: usize) -> usize {
        sessions.div_ceil(64)
    }

    /// The 64-bit words of `seen` per voxel.
    pub fn words(&self) -> usize {
        Self::words_for(self.sessions.len())
    }

    /// The indices of the sessions that observed voxel `i`, in time order.
    pub fn sessions_of(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        let w = self.words();
        self.seen[i * w..(i + 1) * w]
            .iter()
            .enumerate()
            .flat_map(|(k, &word)| {
                (0..64)
                    .filter(move |b| word >> b & 1 == 1)
                    .map(move |b| k * 64 + b)
            })
    }

    /// How many sessions observed voxel `i`.
    pub fn n_sessions(&self, i: usize) -> u32 {
        let w = self.words();
        self.seen[i * w..(i + 1) * w]
            .iter()
            .map(|x| x.count_ones())
            .sum()
    }

    /// The first session (in time order) that observed voxel `i`.
    pub fn first_seen(&self, i: usize) -> Option<usize> {
        self.sessions_of(i).next()
    }

    /// The last session (in time order) that observed voxel `i`.
    pub fn last_seen(&self, i: usize) -> Option<usize> {
        self.sessions_of(i).last()
    }
}
