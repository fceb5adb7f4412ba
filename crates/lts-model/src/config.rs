//! Every size of the network, the submaps and the training, with the paper's values as default.

use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// One set-abstraction layer: sample centroids, group a ball around each, shared MLP, max pool.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaConfig {
    /// Centroids chosen by farthest point sampling.
    pub centroids: usize,
    /// Ball radius, metres.
    pub radius: f32,
    /// Neighbours gathered per ball (padded with the first one found).
    pub neighbours: usize,
    /// Widths of the shared MLP's layers.
    pub mlp: Vec<usize>,
}

/// One feature-propagation layer: 3-NN inverse-distance interpolation, skip link, shared MLP.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FpConfig {
    /// Widths of the shared MLP's layers.
    pub mlp: Vec<usize>,
}

/// How maps are cut into submaps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubmapConfig {
    /// Side of a square submap, metres.
    pub size_m: f32,
    /// Overlap of neighbouring submaps, as a fraction of the side (0.5 in the paper).
    pub overlap: f32,
    /// Points fed to the network per submap (sampled, with repetition when fewer).
    pub points: usize,
    /// Submaps with fewer real points are left out of training (they are still scored).
    pub min_points: usize,
}

/// The optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// SGD with momentum, as in the paper.
    Sgd,
    /// AdamW.
    Adamw,
}

/// Training parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Passes over the training submaps.
    pub epochs: usize,
    /// Submaps per batch.
    pub batch_size: usize,
    /// Optimiser.
    pub optimizer: OptimizerKind,
    /// Initial learning rate.
    pub lr: f64,
    /// SGD momentum.
    pub momentum: f64,
    /// L2 weight decay.
    pub weight_decay: f64,
    /// The learning rate is multiplied by `lr_decay` every `lr_decay_every` epochs.
    pub lr_decay: f64,
    /// Epochs between learning-rate decays.
    pub lr_decay_every: usize,
    /// DenseWeight's alpha: how strongly rare labels are up-weighted (0 = uniform weights).
    pub dense_weight_alpha: f64,
    /// DenseWeight's floor for a sample weight before normalisation.
    pub dense_weight_eps: f64,
    /// Labels at or above this are "dynamic" for the classifier and for thresholds.
    pub label_threshold: f32,
    /// Standard deviation of the Gaussian jitter added to coordinates, metres.
    pub jitter_m: f32,
    /// Jitter is clipped to this, metres.
    pub jitter_clip_m: f32,
    /// Random rotation about z during training.
    pub rotate: bool,
    /// Random scaling of each training submap by a factor in `[1 - s, 1 + s]` (0: none).
    #[serde(default)]
    pub scale_jitter: f32,
    /// Random tilt of each training submap, up to this many degrees about x and y (0: none).
    #[serde(default)]
    pub tilt_deg: f32,
    /// Each training submap keeps a random fraction in `[density_min, 1]` of its tile's points
    /// before sampling: sparser sensors and coarser voxels (1: none).
    #[serde(default = "one")]
    pub density_min: f32,
    /// Batches prepared ahead of the training loop.
    pub prefetch: usize,
    /// Seed of the shuffling, sampling and augmentation.
    pub seed: u64,
}

const fn one() -> f32 {
    1.0
}

/// How the points of a tile reach the network at inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scoring {
    /// Each tile runs once, on a sample of its points as in training, and the last
    /// feature-propagation layer interpolates to every point of the tile (PointNet++'s own
    /// upsampling, 3-NN inverse distance): the cost follows the area, not the points.
    Dense,
    /// Every point is one of the network's input points: a tile is split over as many submaps
    /// as its points fill. What models saved before `dense` existed were scored with.
    Cover,
}

impl Scoring {
    /// Its name, as in a configuration file: `dense` or `cover`.
    pub const fn as_str(self) -> &'static str {
        match self {
            Scoring::Dense => "dense",
            Scoring::Cover => "cover",
        }
    }

    const fn cover() -> Self {
        Scoring::Cover
    }
}

impl std::fmt::Display for Scoring {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

impl std::str::FromStr for Scoring {
    type Err = String;

    /// `dense` or `cover`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "dense" => Ok(Scoring::Dense),
            "cover" => Ok(Scoring::Cover),
            _ => Err(format!("{s:?}: want dense or cover")),
        }
    }
}

/// How a whole map is scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InferConfig {
    /// Passes over the map, each with every submap turned about z by a further
    /// 360 degrees / `rotations`; a point's score is the mean over all passes and all the
    /// submaps that hold it (1: one pass, no rotation).
    pub rotations: usize,
    /// How a tile's points reach the network (absent in models saved before it existed:
    /// `cover`, as they were scored).
    #[serde(default = "Scoring::cover")]
    pub scoring: Scoring,
}

impl Default for InferConfig {
    /// One pass, every point an input point: what models saved without this section were
    /// scored and thresholded with.
    fn default() -> Self {
        InferConfig {
            rotations: 1,
            scoring: Scoring::Cover,
        }
    }
}

/// The whole configuration of a model, as stored beside its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Set-abstraction layers, finest first.
    pub sa: Vec<SaConfig>,
    /// Feature-propagation layers, coarsest first (one per set-abstraction layer).
    pub fp: Vec<FpConfig>,
    /// Widths of the per-point head's hidden layers.
    pub head: Vec<usize>,
    /// Submaps.
    pub submap: SubmapConfig,
    /// Training.
    pub train: TrainConfig,
    /// Inference (absent in models saved before it existed: one pass).
    #[serde(default)]
    pub infer: InferConfig,
}

/// Rotation passes of the built-in configurations (`tiny` excepted). A network trained with
/// random rotations still scores a submap differently at different headings; averaging four
/// headings raised LTS-NET's mIoU on the six simulated maps measured by 0.005 to 0.031 (`small`,
/// 40 epochs: see the README) for four times the inference work.
const ROTATIONS: usize = 4;

fn sa(centroids: usize, radius: f32, neighbours: usize, mlp: &[usize]) -> SaConfig {
    SaConfig {
        centroids,
        radius,
        neighbours,
        mlp: mlp.to_vec(),
    }
}

fn fp(mlp: &[usize]) -> FpConfig {
    FpConfig { mlp: mlp.to_vec() }
}

impl ModelConfig {
    /// The paper's network: 5 set-abstraction layers of 1024/512/256/128/32 centroids with radii
    /// 0.1/0.2/0.4/0.8/1.4 m, PointNet++'s segmentation widths extended by one level, 10 x 10 m
    /// submaps with 50 % overlap and 4096 points, SGD with momentum 0.9 and lr 0.001; scored
    /// in four rotation passes (an addition to the paper, which averages overlapping tiles only).
    pub fn paper() -> Self {
        ModelConfig {
            sa: vec![
                sa(1024, 0.1, 32, &[32, 32, 64]),
                sa(512, 0.2, 32, &[64, 64, 128]),
                sa(256, 0.4, 32, &[128, 128, 256]),
                sa(128, 0.8, 32, &[256, 256, 512]),
                sa(32, 1.4, 32, &[512, 512, 1024]),
            ],
            fp: vec![
                fp(&[256, 256]),
                fp(&[256, 256]),
                fp(&[256, 256]),
                fp(&[256, 128]),
                fp(&[128, 128, 128]),
            ],
            head: vec![128],
            submap: SubmapConfig {
                size_m: 10.0,
                overlap: 0.5,
                points: 4096,
                min_points: 64,
            },
            train: TrainConfig {
                epochs: 100,
                batch_size: 8,
                optimizer: OptimizerKind::Sgd,
                lr: 0.001,
                momentum: 0.9,
                weight_decay: 1e-4,
                lr_decay: 0.7,
                lr_decay_every: 20,
                dense_weight_alpha: 1.0,
                dense_weight_eps: 1e-6,
                label_threshold: 0.5,
                jitter_m: 0.01,
                jitter_clip_m: 0.05,
                rotate: true,
                scale_jitter: 0.0,
                tilt_deg: 0.0,
                density_min: 1.0,
                prefetch: 4,
                seed: 1,
            },
            infer: InferConfig {
                rotations: ROTATIONS,
                scoring: Scoring::Dense,
            },
        }
    }

    /// A network of the same shape, narrower and on fewer points, that trains on a 2-core CPU in
    /// minutes: 2048 points per submap, centroids 512/256/128/64/16 with radii scaled to the
    /// sparser sampling, 16 neighbours per ball, AdamW, DenseWeight alpha 0.5 (see
    /// [`ModelConfig::demo`] for why not 1).
    pub fn small() -> Self {
        let mut c = ModelConfig::paper();
        c.sa = vec![
            sa(512, 0.25, 16, &[32, 32, 64]),
            sa(256, 0.5, 16, &[64, 64, 128]),
            sa(128, 1.0, 16, &[128, 128, 128]),
            sa(64, 2.0, 16, &[128, 128, 256]),
            sa(16, 4.0, 16, &[256, 256, 256]),
        ];
        c.fp = vec![
            fp(&[256, 128]),
            fp(&[128, 128]),
            fp(&[128, 128]),
            fp(&[128, 64]),
            fp(&[64, 64]),
        ];
        c.head = vec![64];
        c.submap.points = 2048;
        c.train.epochs = 40;
        c.train.batch_size = 4;
        c.train.optimizer = OptimizerKind::Adamw;
        c.train.lr = 0.002;
        c.train.lr_decay = 0.5;
        c.train.lr_decay_every = 15;
        c.train.dense_weight_alpha = 0.5;
        c
    }

    /// A very small network for tests, scored in one pass.
    pub fn tiny() -> Self {
        let mut c = ModelConfig::small();
        c.sa = vec![
            sa(128, 0.5, 8, &[16, 16]),
            sa(64, 1.0, 8, &[16, 32]),
            sa(32, 2.0, 8, &[32, 32]),
            sa(16, 3.0, 8, &[32, 32]),
            sa(8, 5.0, 8, &[32, 32]),
        ];
        c.fp = vec![fp(&[32]), fp(&[32]), fp(&[32]), fp(&[32]), fp(&[16, 16])];
        c.head = vec![16];
        c.submap.points = 256;
        c.submap.min_points = 16;
        c.train.batch_size = 2;
        c.train.prefetch = 2;
        c.infer.rotations = 1;
        c
    }

    /// The `tiny` network on 1024 points per submap, 40 epochs, four rotation passes at
    /// inference, DenseWeight alpha 0.5 (from
    /// `small`): what `lts demo` trains, a minute per network on 2 CPU cores for a 40 x 30 m
    /// map. With alpha 1 the commonest labels get almost no weight: trained on the 70 x 90 m
    /// simulated lot, its mIoU on another area was 0.58 against 0.85 with 0.5.
    pub fn demo() -> Self {
        let mut c = ModelConfig::tiny();
        c.submap.points = 1024;
        c.train.epochs = 40;
        c.infer.rotations = ROTATIONS;
        c
    }

    /// A named built-in configuration: `paper`, `small`, `demo` or `tiny`.
    pub fn named(name: &str) -> Option<Self> {
        match name {
            "demo" => Some(Self::demo()),
            "paper" => Some(Self::paper()),
            "small" => Some(Self::small()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Reads a configuration from a `.toml` or `.json` file, or names a built-in one.
    pub fn load(spec: &str) -> Result<Self, ModelError> {
        if let Some(c) = Self::named(spec) {
            return Ok(c);
        }
        let path = std::path::Path::new(spec);
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Io {
            path: path.display().to_string(),
            source: e,
        })?;
        let bad = |message: String| ModelError::Config {
            path: path.display().to_string(),
            message,
        };
        let c: ModelConfig = if path.extension().is_some_and(|e| e == "json") {
            serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?
        } else {
            toml::from_str(&text).map_err(|e| bad(e.to_string()))?
        };
        c.validate().map_err(bad)?;
        Ok(c)
    }

    /// Checks that the sizes make a network (layer counts match, sizes positive, centroids
    /// decreasing and no more than the submap's points).
    pub fn validate(&self) -> Result<(), String> {
        if self.sa.is_empty() {
            return Err("at least one set-abstraction layer is needed".into());
        }
        if self.fp.len() != self.sa.len() {
            return Err(format!(
                "{} feature-propagation layers for {} set-abstraction layers; they must match",
                self.fp.len(),
                self.sa.len()
            ));
        }
        let mut prev = self.submap.points;
        for (i, l) in self.sa.iter().enumerate() {
            if l.centroids == 0 || l.centroids > prev {
                return Err(format!(
                    "sa[{i}]: {} centroids from {prev} points",
                    l.centroids
                ));
            }
            if !(l.radius > 0.0 && l.radius.is_finite()) || l.neighbours == 0 || l.mlp.is_empty() {
                return Err(format!(
                    "sa[{i}]: radius, neighbours and mlp must be positive"
                ));
            }
            prev = l.centroids;
        }
        if self.fp.iter().any(|f| f.mlp.is_empty())
            || self.sa.iter().any(|l| l.mlp.contains(&0))
            || self.fp.iter().any(|f| f.mlp.contains(&0))
            || self.head.contains(&0)
        {
            return Err("every MLP needs at least one layer of non-zero width".into());
        }
        let s = &self.submap;
        if s.size_m.is_nan()
            || s.size_m <= 0.0
            || !(0.0..0.95).contains(&s.overlap)
            || s.points == 0
        {
            return Err("submap: size_m > 0, 0 <= overlap < 0.95, points > 0".into());
        }
        let t = &self.train;
        if t.batch_size == 0 || t.lr.is_nan() || t.lr <= 0.0 || !(0.0..1.0).contains(&t.momentum) {
            return Err("train: batch_size > 0, lr > 0, 0 <= momentum < 1".into());
        }
        if !(0.0..=1.0).contains(&t.label_threshold) {
            return Err("train: label_threshold must lie in [0, 1]".into());
        }
        let augment_ok = (0.0..=0.5).contains(&t.scale_jitter)
            && (0.0..=30.0).contains(&t.tilt_deg)
            && t.density_min > 0.0
            && t.density_min <= 1.0;
        if !augment_ok {
            return Err(
                "train: scale_jitter in [0, 0.5], tilt_deg in [0, 30], density_min in (0, 1]"
                    .into(),
            );
        }
        if !(1..=64).contains(&self.infer.rotations) {
            return Err("infer: rotations must lie in 1..=64".into());
        }
        Ok(())
    }

    /// The submap stride, metres.
    pub fn stride_m(&self) -> f32 {
        self.submap.size_m * (1.0 - self.submap.overlap)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn augmentations_out_of_range_are_refused_and_default_to_none() {
        let mut c = ModelConfig::demo();
        assert_eq!(
            (c.train.scale_jitter, c.train.tilt_deg, c.train.density_min),
            (0.0, 0.0, 1.0)
        );
        c.train.density_min = 0.0;
        assert!(c.validate().unwrap_err().contains("density_min"));
        c.train.density_min = 0.4;
        c.train.tilt_deg = 45.0;
        assert!(c.validate().is_err());
        c.train.tilt_deg = 3.0;
        c.train.scale_jitter = 0.15;
        c.validate().unwrap();
        // A configuration saved before the fields existed still loads, without them.
        let mut old = serde_json::to_value(ModelConfig::demo()).unwrap();
        for k in ["scale_jitter", "tilt_deg", "density_min"] {
            old["train"].as_object_mut().unwrap().remove(k);
        }
        let back: ModelConfig = serde_json::from_value(old).unwrap();
        assert_eq!(back, ModelConfig::demo());
    }

    /// `pipelines/models/paper-adamw.toml` is `paper` with `small`'s training recipe and
    /// nothing else changed.
    #[test]
    fn the_shipped_paper_adamw_is_paper_with_the_small_recipe() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../pipelines/models/paper-adamw.toml"
        );
        let c = ModelConfig::load(path).expect("paper-adamw.toml loads");
        c.validate().expect("valid");
        let (paper, small) = (ModelConfig::paper(), ModelConfig::small());
        assert_eq!((&c.sa, &c.fp, &c.head), (&paper.sa, &paper.fp, &paper.head));
        assert_eq!((&c.submap, &c.infer), (&paper.submap, &paper.infer));
        let t = &c.train;
        assert_eq!(t.optimizer, small.train.optimizer);
        assert_eq!((t.lr, t.lr_decay, t.lr_decay_every), (0.002, 0.5, 15));
        assert_eq!((t.dense_weight_alpha, t.epochs), (0.5, 15));
        assert_eq!(t.batch_size, paper.train.batch_size);
    }

    #[test]
    fn built_in_configs_are_valid_and_paper_matches_the_paper() {
        for name in ["paper", "small", "tiny"] {
            let c = ModelConfig::named(name).expect("built in");
            c.validate().expect(name);
        }
        let p = ModelConfig::paper();
        let centroids: Vec<usize> = p.sa.iter().map(|l| l.centroids).collect();
        assert_eq!(centroids, [1024, 512, 256, 128, 32]);
        let radii: Vec<f32> = p.sa.iter().map(|l| l.radius).collect();
        assert_eq!(radii, [0.1, 0.2, 0.4, 0.8, 1.4]);
        assert_eq!(p.submap.points, 4096);
        assert_eq!(p.stride_m(), 5.0);
    }

    #[test]
    fn toml_round_trip_and_bad_files_are_named() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("c.toml");
        std::fs::write(&path, toml::to_string(&ModelConfig::small()).expect("ser")).expect("w");
        let back = ModelConfig::load(path.to_str().expect("utf8")).expect("load");
        assert_eq!(back, ModelConfig::small());
        std::fs::write(&path, "[submap]\nsize_m = -1\n").expect("w");
        let err = ModelConfig::load(path.to_str().expect("utf8")).expect_err("bad");
        assert!(err.to_string().contains("c.toml"), "{err}");
    }

    #[test]
    fn a_config_saved_without_an_infer_section_scores_in_one_pass_and_passes_are_bounded() {
        let mut v = serde_json::to_value(ModelConfig::small()).expect("ser");
        assert_eq!(v["infer"]["rotations"], 4);
        v.as_object_mut().expect("object").remove("infer");
        let old: ModelConfig = serde_json::from_value(v.clone()).expect("older config");
        assert_eq!(old.infer.rotations, 1);
        assert_eq!(old.infer.scoring, Scoring::Cover);
        assert_eq!(ModelConfig::small().infer.scoring, Scoring::Dense);
        v["infer"] = serde_json::json!({ "rotations": 4 });
        let old: ModelConfig = serde_json::from_value(v).expect("config before dense scoring");
        assert_eq!(
            (old.infer.rotations, old.infer.scoring),
            (4, Scoring::Cover)
        );
        let mut c = ModelConfig::small();
        c.infer.rotations = 0;
        assert!(c.validate().is_err());
        c.infer.rotations = 65;
        assert!(c.validate().is_err());
        c.infer.rotations = 64;
        assert!(c.validate().is_ok());
    }
}
