//! The command line, as `clap` derive structs (the contract is `shared/CLI.md`).

use std::path::PathBuf;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Parser, Subcommand, ValueEnum};
use lts_model::ModelKind;
use lts_pipeline::plans::export::{ExportFrame, ExportWhat};
use lts_pipeline::plans::history::{HistoryEngine, TableFormat};
use lts_pipeline::plans::map::MapLayers;

/// A value parser for a type that parses itself from one of `values` (the help lists them).
fn one_of<T>(values: &'static [&'static str]) -> impl TypedValueParser<Value = T>
where
    T: std::str::FromStr<Err = String> + Clone + Send + Sync + 'static,
{
    PossibleValuesParser::new(values).try_map(|s| s.parse::<T>())
}

/// Long-term stability of LiDAR archives: which points of a site's map stay put over months.
#[derive(Debug, Parser)]
#[command(
    name = "lts",
    version,
    about = "Long-term stability of LiDAR archives: which points of a site's map stay put over months",
    long_about = None
)]
pub struct Cli {
    /// The lake (a folder, a file:// URL or, built with the `s3` feature, s3://bucket/prefix with
    /// endpoint and credentials from AWS_* variables); created when missing.
    #[arg(long, global = true, env = "LTS_LAKE", default_value = "./lake")]
    pub lake: String,
    /// Worker threads for parallel work (default: all cores).
    #[arg(long, global = true)]
    pub threads: Option<usize>,
    /// Print only warnings and errors, no progress bars.
    #[arg(long, global = true)]
    pub quiet: bool,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Write a synthetic site recorded several times, with per-point truth.
    Simulate(SimulateArgs),
    /// Store a recording (MCAP, PCD, PLY, KITTI .bin) as a session of a site.
    Ingest(IngestArgs),
    /// List sites and sessions with date, point count and stages done.
    Sessions(SessionsArgs),
    /// Ground removal (CSF), outlier removal (SOR) and normals, for every session not yet prepared.
    Prep(PrepArgs),
    /// Align every prepared session to the site's reference session (ICP with a global fallback).
    Register(RegisterArgs),
    /// Stability labels for all registered sessions of a site; incremental.
    Label(LabelArgs),
    /// Train LTS-NET (or the classifier baseline) on the labelled sessions of sites.
    Train(TrainArgs),
    /// Score a session (or a point-cloud file) with a trained model: tiled, overlaps averaged.
    Predict(PredictArgs),
    /// Build or update the site's long-term map from its labels: one commit per run.
    Map(MapArgs),
    /// Write a session's labels or predictions, or the site's map, to a PLY, PCD or Parquet file.
    Export(ExportArgs),
    /// ROC AUC, G-mean-optimal threshold, mIoU and RMSE of scores against truth.
    Eval(EvalArgs),
    /// Stability of each tile of an area for every session, in time order.
    History(HistoryArgs),
    /// SQL over the lake's tables (DataFusion; built with the `sql` feature).
    Sql(SqlArgs),
    /// Stream a site to Rerun: sessions on a timeline, labels, predictions, trajectories, history.
    View(ViewArgs),
    /// What lts sees in recordings before ingesting them, with warnings; or, for a site, each
    /// session's overlap with the reference and registration residual.
    Check(CheckArgs),
    /// Check every data file the lake's tables reference against the SHA-256 it was written
    /// with; non-zero exit when any is missing or damaged (--repair rebuilds what it can).
    Verify(VerifyArgs),
    /// List, and remove, data files that no table version references.
    Vacuum(VacuumArgs),
    /// Run a pipeline file, doing only the stages whose inputs changed.
    Run(RunArgs),
    /// Run the method end to end on a simulated site.
    Demo(DemoArgs),
    /// Measure throughput (ingest...) and print the figures.
    Bench(BenchArgs),
    /// Plan a sharded job into the lake (labels: one task per session and tile).
    Plan(PlanArgs),
    /// Run one worker's share of a planned job's tasks.
    Task(TaskArgs),
    /// Publish every task's result of a planned job in one commit.
    Commit(CommitArgs),
}

/// `lts plan`.
#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    /// What to plan.
    #[command(subcommand)]
    pub what: PlanWhat,
}

/// The jobs that can be sharded.
#[derive(Debug, Subcommand)]
pub enum PlanWhat {
    /// Stability labels of a site, as one task per session and tile.
    Label {
        /// Site id.
        #[arg(long)]
        site: String,
        /// Tile edge, metres.
        #[arg(long, default_value_t = 50.0)]
        tile_size: f32,
        /// The job's name (its folder: LAKE/_lts/jobs/JOB).
        #[arg(long)]
        out: String,
        /// As `lts label --lambda`.
        #[arg(long)]
        lambda: Option<f32>,
    },
    /// Ground, outliers and normals of every session of a site that needs them, one task each.
    Prep {
        /// Site id.
        #[arg(long)]
        site: String,
        /// The job's name (its folder: LAKE/_lts/jobs/JOB).
        #[arg(long)]
        out: String,
        /// As `lts prep --config`.
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

/// `lts task`.
#[derive(Debug, clap::Args)]
pub struct TaskArgs {
    /// The job (as `lts plan ... --out`).
    pub job: String,
    /// This worker's index, from 0 (for example $JOB_COMPLETION_INDEX or $SLURM_ARRAY_TASK_ID).
    #[arg(long)]
    pub index: usize,
    /// Workers in all; worker I runs the tasks whose position modulo N is I.
    #[arg(long)]
    pub count: usize,
}

/// `lts commit`.
#[derive(Debug, clap::Args)]
pub struct CommitArgs {
    /// The job (as `lts plan ... --out`).
    pub job: String,
}

/// `lts bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// What to measure.
    #[command(subcommand)]
    pub what: BenchWhat,
}

/// The benchmarks.
#[derive(Debug, Subcommand)]
pub enum BenchWhat {
    /// Ingest of synthetic MCAP recordings of N/10 and N points: points per second and peak memory.
    Ingest {
        /// Points in the large recording.
        #[arg(long, default_value_t = 10_000_000)]
        points: u64,
        /// Points per scan.
        #[arg(long, default_value_t = 100_000)]
        scan_points: u64,
        /// Where to write the recordings and lakes, which are then kept (default: a temporary folder, removed).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Labelling of synthetic sessions against each other and an added one, next to SciPy's
    /// cKDTree on the same queries.
    Label {
        /// Sessions labelled against each other.
        #[arg(long, default_value_t = 5)]
        sessions: usize,
        /// Points per session.
        #[arg(long, default_value_t = 1_000_000)]
        points: usize,
    },
    /// Training (submaps/s) and inference (points/s) throughput of network configurations on a
    /// synthetic lot.
    Model {
        /// Configurations to measure (names or files), comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = vec!["small".to_string(), "paper".to_string()])]
        config: Vec<String>,
        /// Training batches timed per configuration (after one warm-up batch).
        #[arg(long, default_value_t = 3)]
        batches: usize,
        /// Also score a synthetic session of this many points with each configuration's
        /// passes and scoring, and print the time (0: skip).
        #[arg(long, default_value_t = 0)]
        session_points: usize,
        /// Where to run the networks: the CPU, or the first CUDA GPU (a build with the
        /// `lts-model/cuda` feature; PyTorch is then not compared).
        #[arg(long, value_enum, default_value_t = BenchDevice::Cpu)]
        device: BenchDevice,
    },
    /// Labelling of a simulated site in one process and as sharded jobs (plan, N worker
    /// processes at once, commit) with each worker count, as ratios measured in one run.
    Shards {
        /// Sessions of the simulated site.
        #[arg(long, default_value_t = 5)]
        sessions: usize,
        /// Worker counts to time, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = vec![1, 2, 3])]
        workers: Vec<usize>,
        /// Tile edge of the plan, metres.
        #[arg(long, default_value_t = 30.0)]
        tile_size: f32,
        /// Where to write the recordings and the lake (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Map updates of a synthetic 210 x 180 m site as its archive grows: for each size, the
    /// labels of that many sessions committed, then `lts map`'s update timed, with its peak
    /// memory.
    Map {
        /// Archive sizes (sessions), ascending, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = vec![4, 8, 16, 24])]
        sessions: Vec<usize>,
        /// Labelled points per session.
        #[arg(long, default_value_t = 1_000_000)]
        points: usize,
    },
    /// Localisation against the long-term map of a labelled site: every session's map and two
    /// of its scans registered from perturbed starts against the reference session and against
    /// the map's stable layer built without the session (the demo's Table 3).
    Localise {
        /// The site (labelled).
        #[arg(long)]
        site: String,
        /// Starts of each size per query.
        #[arg(long, default_value_t = 2)]
        trials: usize,
    },
    /// An archive grown month by month on a simulated lot scaled to the session size: every
    /// stage run as `lts` commands in processes of their own (ingest, prep, register, label,
    /// map; history, SQL, view, verify and vacuum at the checkpoints), with the time and peak
    /// memory of each and, at the end, each stage's cost against its points.
    Archive {
        /// Sessions (months) in the archive at the end.
        #[arg(long, default_value_t = 16)]
        sessions: usize,
        /// Points a session should hold, about (the lot's area is scaled to it).
        #[arg(long, default_value_t = 3_600_000)]
        points: usize,
        /// Archive sizes (months) after which the archive is also queried, reviewed and
        /// verified; the last month always is.
        #[arg(long, value_delimiter = ',', default_values_t = vec![4, 8, 16, 24])]
        checkpoints: Vec<usize>,
        /// Where to keep the recordings, the lake and archive.csv (default: a temporary
        /// folder, removed at the end).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Ground filter, SOR and registration on two simulated 1 M-point sessions, next to the
    /// `cloth-simulation-filter` and `small_gicp` Python packages on the same points.
    Prep {
        /// Where to write the sessions and arrays (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Points a session should hold, about: the lot's area is scaled to it as in `lts
        /// bench archive` (default: the 70 x 90 m lot, about 1 M points).
        #[arg(long)]
        points: Option<usize>,
    },
}

/// Devices of `bench model --device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BenchDevice {
    /// The CPU (Candle's CPU backend, on the `--threads` pool).
    Cpu,
    /// The first CUDA GPU.
    Cuda,
}

/// Sensors of `simulate --sensor`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SimSensor {
    /// 32 beams, -30.67 to +10.67 degrees, 0.4 degree steps, at 1.8 m (a Velodyne HDL-32E).
    Hdl32,
    /// 64 beams, +-22.5 degrees, 0.35 degree steps, at 2 m (an Ouster OS1-64).
    Os64,
    /// 16 beams, +-15 degrees, 0.2 degree steps, at 1.6 m (a Velodyne VLP-16).
    Vlp16,
}

/// Output formats of `simulate`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SimFormat {
    /// ROS 2 MCAP with PointCloud2 and PoseStamped.
    Mcap,
    /// Accumulated map as PLY.
    Ply,
    /// Accumulated map as PCD.
    Pcd,
}

/// `lts simulate`.
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of sessions.
    #[arg(long, default_value_t = 5)]
    pub sessions: usize,
    /// Seed of the scene (two seeds give two different areas).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Recording format.
    #[arg(long, value_enum, default_value_t = SimFormat::Mcap)]
    pub format: SimFormat,
    /// Use the small area (40 x 30 m) instead of the large one (70 x 90 m).
    #[arg(long, conflicts_with = "street")]
    pub small: bool,
    /// Simulate a city street (120 x 44 m, a 64-beam sensor) with the second, independent
    /// scene generator instead of a parking lot: a place to test a network trained on lots.
    #[arg(long)]
    pub street: bool,
    /// The sensor: `hdl32` (32 beams, -30.7 to +10.7 degrees: the lot's default), `os64` (64
    /// beams, +-22.5 degrees: the street's default) or `vlp16` (16 beams, +-15 degrees), with
    /// its own mounting height; default: the site's own.
    #[arg(long, value_enum)]
    pub sensor: Option<SimSensor>,
    /// A JSON file with a full simulator configuration (overrides --small; --seed and
    /// --sessions still apply).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Do not write the top-down pictures (site.png, sessions_0_1.png).
    #[arg(long)]
    pub no_images: bool,
}

/// `lts ingest`.
#[derive(Debug, clap::Args)]
pub struct IngestArgs {
    /// Site id (letters, digits, '.', '_', '-').
    #[arg(long)]
    pub site: String,
    /// Session id (letters, digits, '.', '_', '-').
    #[arg(long)]
    pub session: String,
    /// Recording time (RFC 3339, e.g. 2024-05-01T10:00:00Z); default: the first scan's stamp.
    #[arg(long)]
    pub recorded_at: Option<String>,
    /// MCAP: the sensor_msgs/msg/PointCloud2 topic, when the file has several.
    #[arg(long)]
    pub cloud_topic: Option<String>,
    /// MCAP: the pose topic (PoseStamped, Odometry, or /tf), when the file has several.
    #[arg(long)]
    pub pose_topic: Option<String>,
    /// KITTI pose file (one 3x4 row-major pose a line, one per scan file, in order).
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// Voxel size (metres) to downsample the session map; default: keep every point.
    #[arg(long)]
    pub voxel: Option<f64>,
    /// Replace the session if it exists (one commit; older versions keep the old data).
    #[arg(long)]
    pub replace: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Recording files: .mcap, .pcd, .ply, or KITTI .bin scans.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
}

/// `lts prep`.
#[derive(Debug, clap::Args)]
pub struct PrepArgs {
    /// Site id.
    #[arg(long)]
    pub site: String,
    /// Only this session (prepared again even if it was).
    #[arg(long)]
    pub session: Option<String>,
    /// Prepare again sessions that were prepared with the same parameters.
    #[arg(long)]
    pub force: bool,
    /// JSON file with the parameters ({"ground": {"csf": {...}}, "sor": {...}, "normals": {...}});
    /// unset: the defaults, with CSF's cloth_resolution_m and SOR's k chosen from each
    /// session's point spacing.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// `lts register`.
#[derive(Debug, clap::Args)]
pub struct RegisterArgs {
    /// Site id.
    #[arg(long)]
    pub site: String,
    /// The reference session (default: the first ingested).
    #[arg(long)]
    pub reference: Option<String>,
    /// JSON file with the parameters ({"icp": {...}, "global": {...}}); defaults otherwise.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Register again sessions whose registration is up to date.
    #[arg(long)]
    pub force: bool,
    /// The sessions are already in a common frame (GNSS, a multi-session SLAM): keep their
    /// frames and only measure and record each one's residual against the reference.
    #[arg(long)]
    pub trust_poses: bool,
}

/// `lts label`.
#[derive(Debug, clap::Args)]
pub struct LabelArgs {
    /// Site id.
    #[arg(long)]
    pub site: String,
    /// Decay of the label with distance, per metre: label = 1 - exp(-lambda * max_d); default:
    /// from the reference session's point spacing (a point one spacing away labelled 0.2).
    #[arg(long)]
    pub lambda: Option<f32>,
    /// Recompute every label instead of only the new work (same result, bit for bit).
    #[arg(long)]
    pub full: bool,
    /// The site is labelled tile by tile, each tile's neighbourhood in memory at once: tile
    /// edge, metres (the labels do not depend on it; the memory does).
    #[arg(long, default_value_t = 50.0)]
    pub tile_size: f32,
}

/// `lts map`.
#[derive(Debug, clap::Args)]
pub struct MapArgs {
    /// Site id.
    #[arg(long)]
    pub site: String,
    /// Voxel edge of the map, metres.
    #[arg(long, default_value_t = 0.2)]
    pub voxel: f64,
    /// A voxel is long-term stable when the mean label of its points is below this...
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    /// ...and at least this many sessions observed it.
    #[arg(long, default_value_t = 2)]
    pub min_sessions: u32,
    /// Take the stability from this model's predictions instead of the labels (every
    /// registered session predicted by it is fused).
    #[arg(long)]
    pub model_id: Option<String>,
    /// Rebuild even when the labels and parameters did not change.
    #[arg(long)]
    pub force: bool,
}

/// `lts export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Site id.
    #[arg(long)]
    pub site: String,
    /// Session id (not with --what map).
    #[arg(long)]
    pub session: Option<String>,
    /// Output file: .ply, .pcd or .parquet.
    #[arg(long)]
    pub out: PathBuf,
    /// Coordinates in the reference frame or the session's own.
    #[arg(long, default_value = "reference", value_parser = one_of::<ExportFrame>(&["reference", "session"]))]
    pub frame: ExportFrame,
    /// A session's labels or predictions, or the site's long-term map (see lts map).
    #[arg(long, default_value = "labels", value_parser = one_of::<ExportWhat>(&["labels", "prediction", "map"]))]
    pub what: ExportWhat,
    /// With --what map: the long-term stable layer only, or both layers (the latest state of
    /// everything else too); the file's `layer` field says which (0 stable, 1 latest).
    #[arg(long, default_value = "stable", value_parser = one_of::<MapLayers>(&["stable", "all"]))]
    pub layer: MapLayers,
    /// Keep only points scored below the threshold (a map of the long-term stable points).
    #[arg(long)]
    pub stable_only: bool,
    /// Threshold for --stable-only (default 0.5 for labels, the model's for predictions).
    #[arg(long)]
    pub threshold: Option<f64>,
    /// With --what prediction: which model's predictions (default: the only one).
    #[arg(long)]
    pub model_id: Option<String>,
}

/// `lts train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Sites to train on, comma-separated; every labelled session of each (see --sessions).
    #[arg(long, value_delimiter = ',', required = true)]
    pub site: Vec<String>,
    /// Only these sessions (comma-separated ids, looked up in every --site).
    #[arg(long, value_delimiter = ',')]
    pub sessions: Vec<String>,
    /// Held-out maps for validation and model selection, as SITE/SESSION, comma-separated
    /// (default: none; the epoch with the lowest training loss is kept).
    #[arg(long, value_delimiter = ',')]
    pub validate: Vec<String>,
    /// The model folder (weights, config, threshold, training log, checkpoints).
    #[arg(long)]
    pub out: PathBuf,
    /// Regression (LTS-NET) or the classifier baseline.
    #[arg(long, default_value = "regression", value_parser = one_of::<ModelKind>(&["regression", "classifier"]))]
    pub kind: ModelKind,
    /// Epochs (default: the configuration's).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Network configuration: a .toml/.json file, or `paper`, `small`, `demo`, `tiny`.
    #[arg(long, default_value = "paper")]
    pub config: String,
    /// Continue an interrupted training from the folder's last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Validate every N epochs.
    #[arg(long, default_value_t = 1)]
    pub validate_every: usize,
}

/// `lts predict`.
#[derive(Debug, clap::Args)]
pub struct PredictArgs {
    /// A model folder written by `lts train`; several, comma-separated, score as an ensemble
    /// (each point the mean of the models' scores; written to --out only), e.g. the same
    /// training run from three seeds: steadier on places none of them saw.
    #[arg(long, value_delimiter = ',', num_args = 1, required = true)]
    pub model: Vec<PathBuf>,
    /// Site of the session to score.
    #[arg(long, requires = "session", conflicts_with = "input")]
    pub site: Option<String>,
    /// Session to score (its prepared points, in the reference frame).
    #[arg(long, requires = "site")]
    pub session: Option<String>,
    /// A point cloud file (.ply, .pcd, .bin) to score instead: it is prepared first (ground,
    /// outliers, normals) and its off-ground points are scored.
    #[arg(long, required_unless_present = "site")]
    pub input: Option<PathBuf>,
    /// Write the scored points to this .ply, .pcd or .parquet; without it a session's
    /// predictions go to the lake's predictions table.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Name of the model in the lake (default: the model folder's name).
    #[arg(long)]
    pub model_id: Option<String>,
    /// Submaps per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Passes over the map at different headings, averaged (default: the model's
    /// `infer.rotations`, with which its threshold was chosen).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub rotations: Option<u32>,
    /// How a tile's points reach the network: `dense` (each tile run once on a sample of its
    /// points, every point scored by the last layer's interpolation) or `cover` (every point an
    /// input point, the tile split over as many submaps as needed: slower). Default: the
    /// model's `infer.scoring` (`dense` for models trained since it existed).
    #[arg(long, value_parser = one_of::<lts_model::config::Scoring>(&["dense", "cover"]))]
    pub scoring: Option<lts_model::config::Scoring>,
}

/// `lts eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// Truth: a PLY or PCD with a `dynamic` property (1 dynamic, 0 stable), e.g. `s00.truth.ply`.
    #[arg(long)]
    pub truth: PathBuf,
    /// Scores: a PLY with `scalar_stability` or a PCD with `stability` (as `lts export` writes).
    #[arg(long)]
    pub pred: PathBuf,
    /// Threshold for mIoU (default: the G-mean-optimal one).
    #[arg(long)]
    pub threshold: Option<f64>,
    /// Points farther than this from any truth point are unmatched (metres).
    #[arg(long, default_value_t = 0.05)]
    pub max_match_m: f64,
    /// JSON output.
    #[arg(long)]
    pub json: bool,
}

/// `lts sessions`.
#[derive(Debug, clap::Args)]
pub struct SessionsArgs {
    /// Only this site.
    #[arg(long)]
    pub site: Option<String>,
    /// JSON output (one array of session objects).
    #[arg(long)]
    pub json: bool,
}

/// `lts history`.
#[derive(Debug, clap::Args)]
pub struct HistoryArgs {
    /// Site id.
    #[arg(long)]
    pub site: String,
    /// Area as XMIN,YMIN,XMAX,YMAX (world coordinates of the reference session).
    #[arg(long, value_delimiter = ',')]
    pub bbox: Option<Vec<f64>>,
    /// Tile side, metres.
    #[arg(long, default_value_t = 10.0)]
    pub tile_size: f64,
    /// Labels at or above this are counted as unstable.
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f64,
    /// `labels`: each tile for every labelled session; `map`: each tile for every version of
    /// the site's long-term map (every `lts map` update), with its stable and latest voxels.
    #[arg(long, default_value = "labels", value_parser = ["labels", "map"])]
    pub what: String,
    /// Output format.
    #[arg(long, default_value = "table", value_parser = one_of::<TableFormat>(&["table", "csv", "json"]))]
    pub format: TableFormat,
    /// How to compute it: `native` reads the labels directly; `sql` runs it as a DataFusion
    /// query over the labels and sessions tables (built with the `sql` feature);
    /// `df://HOST:PORT` runs that query on a Ballista cluster (the `ballista` feature).
    #[arg(
        long,
        default_value = "native",
        value_name = "native|sql|df://HOST:PORT"
    )]
    pub engine: HistoryEngine,
}

/// `lts sql`.
#[derive(Debug, clap::Args)]
pub struct SqlArgs {
    /// The query, e.g. "SELECT session, count(*) FROM labels GROUP BY session". Tables: points,
    /// poses, sessions, prepared, labels, predictions (columns in schemas/). `EXPLAIN ANALYZE
    /// SELECT ...` shows the plan with the files and row groups each scan read and skipped.
    pub query: String,
    /// Read TABLE at VERSION (e.g. labels=3); repeatable. Other tables: latest, or --as-of.
    #[arg(long = "version", value_name = "TABLE=VERSION")]
    pub versions: Vec<String>,
    /// Read every table (not given a --version) as it stood at this moment (RFC 3339).
    #[arg(long)]
    pub as_of: Option<String>,
    /// Output format (parquet needs --out).
    #[arg(long, default_value = "table", value_parser = ["table", "csv", "json", "parquet"])]
    pub format: String,
    /// Write the result to this file (atomically) instead of standard output.
    #[arg(long)]
    pub out: Option<std::path::PathBuf>,
    /// Where the query runs: `local` (DataFusion in this process) or `df://HOST:PORT`, a
    /// Ballista scheduler whose executors can read the lake's store (the `ballista` feature).
    #[arg(long, default_value = "local", value_name = "local|df://HOST:PORT")]
    pub engine: String,
}

/// `lts view`.
#[derive(Debug, clap::Args)]
#[command(group(
    clap::ArgGroup::new("target").required(true).args(["save", "spawn", "connect", "png"]).multiple(true)
))]
pub struct ViewArgs {
    /// Site id.
    #[arg(long)]
    pub site: String,
    /// Only this session (the stability history still covers every session).
    #[arg(long)]
    pub session: Option<String>,
    /// Write the recording to this .rrd file (atomically), e.g. for `rerun FILE.rrd`.
    #[arg(long, conflicts_with_all = ["spawn", "connect"])]
    pub save: Option<PathBuf>,
    /// Start a Rerun viewer (the `rerun` binary of version 0.36.3 on PATH) and stream to it.
    #[arg(long, conflicts_with = "connect")]
    pub spawn: bool,
    /// Stream to a running viewer or server, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long)]
    pub connect: Option<String>,
    /// At most this many points per entity (evenly decimated, the same points every run).
    #[arg(long, default_value_t = 500_000)]
    pub max_points: usize,
    /// Send every point (no decimation).
    #[arg(long)]
    pub full: bool,
    /// Tile side of the per-tile stability history, metres.
    #[arg(long, default_value_t = 10.0)]
    pub tile_size: f64,
    /// Also draw a top-down PNG of the same colouring (one panel per session shown).
    #[arg(long)]
    pub png: Option<PathBuf>,
}

/// `lts check`.
#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("what").required(true).args(["files", "site"])))]
pub struct CheckArgs {
    /// Recordings (.mcap, .pcd, .ply, .bin).
    pub files: Vec<PathBuf>,
    /// A site of the lake instead: each session's overlap and registration residual.
    #[arg(long, conflicts_with = "files")]
    pub site: Option<String>,
    /// MCAP: the PointCloud2 topic, when there are several.
    #[arg(long)]
    pub cloud_topic: Option<String>,
    /// MCAP: the pose topic (PoseStamped, Odometry or /tf), when there are several.
    #[arg(long)]
    pub pose_topic: Option<String>,
    /// JSON output.
    #[arg(long)]
    pub json: bool,
}

/// `lts verify`.
#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    /// Only this site.
    #[arg(long)]
    pub site: Option<String>,
    /// Do not hash the source recordings (faster).
    #[arg(long)]
    pub no_sources: bool,
    /// Only check that every data file is there with its size (no data read).
    #[arg(long, conflicts_with = "repair")]
    pub quick: bool,
    /// Put back damaged files that the lake can rebuild, bit for bit and in place (prepared
    /// points and labels from the raw points, raw points and poses from their source
    /// recordings, predictions from their model folder) and say what it cannot.
    #[arg(long)]
    pub repair: bool,
    /// JSON output.
    #[arg(long)]
    pub json: bool,
}

/// `lts vacuum`.
#[derive(Debug, clap::Args)]
pub struct VacuumArgs {
    /// Only list the files.
    #[arg(long)]
    pub dry_run: bool,
    /// Leave files younger than this many hours (they may belong to a write still under way).
    #[arg(long, default_value_t = 1.0)]
    pub retention_hours: f64,
}

/// `lts run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The pipeline file (TOML; see pipelines/README.md).
    pub pipeline: PathBuf,
    /// Ignore the state of earlier runs: every stage checks the lake again (sessions already in
    /// the lake with the same content and parameters are still not redone).
    #[arg(long)]
    pub force: bool,
    /// Only say which stages would run and why; change nothing.
    #[arg(long)]
    pub dry_run: bool,
}

/// `lts demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Output folder for recordings, lake and report.
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// A smaller site that finishes quickly.
    #[arg(long)]
    pub quick: bool,
    /// Training epochs of each network (default: the `demo` configuration's, 40).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Also run the paper's Exp. 2 (train on the second area, test on the first); default
    /// without --quick.
    #[arg(long)]
    pub exp2: bool,
}
