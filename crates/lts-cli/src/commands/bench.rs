//! `lts bench`: throughput figures measured in one run, reported as ratios where two things are
//! compared.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use lts_core::NoProgress;
use lts_core::{Pose, SessionId, SiteId};
use lts_formats::mcap_ros2::{McapRos2Writer, Ros2Kind};
use lts_ingest::IngestOptions;

use crate::cli::{BenchArgs, BenchWhat};
use crate::commands::Context;

pub fn run(ctx: &Context, a: BenchArgs) -> anyhow::Result<()> {
    match a.what {
        BenchWhat::Ingest {
            points,
            scan_points,
            out,
        } => bench_ingest(points, scan_points, out.as_deref()),
        BenchWhat::Archive {
            sessions,
            points,
            checkpoints,
            out,
        } => crate::commands::bench_archive::bench_archive(
            ctx,
            &crate::commands::bench_archive::ArchiveBench {
                sessions,
                points,
                checkpoints,
                out,
            },
        ),
        BenchWhat::Prep { out, points } => bench_prep(ctx, out.as_deref(), points),
        BenchWhat::Localise { site, trials } => bench_localise(ctx, &site, trials),
        BenchWhat::Map { sessions, points } => {
            crate::commands::bench_map::bench_map(&sessions, points)
        }
        BenchWhat::Label { sessions, points } => bench_label(sessions, points),
        BenchWhat::Model {
            config,
            batches,
            session_points,
            device,
        } => bench_model(&config, batches, session_points, device),
        BenchWhat::Shards {
            sessions,
            workers,
            tile_size,
            out,
        } => crate::commands::bench_shards::bench_shards(
            ctx,
            sessions,
            &workers,
            tile_size,
            out.as_deref(),
        ),
    }
}

/// The PyTorch twin of lts-model's network, run by [`bench_model`] on the same batches.
const TORCH_PY: &str = include_str!("bench_torch.py");

/// The Python that runs the PyTorch comparison: `LTS_PYTHON`, or `python3`.
fn python() -> String {
    std::env::var("LTS_PYTHON").unwrap_or_else(|_| "python3".to_owned())
}

/// Whether `python` can import torch; the reason when it cannot.
fn torch_available(python: &str) -> Result<(), String> {
    match std::process::Command::new(python)
        .args(["-c", "import torch"])
        .output()
    {
        Ok(o) if o.status.success() => Ok(()),
        Ok(o) => Err(String::from_utf8_lossy(&o.stderr)
            .lines()
            .last()
            .unwrap_or("import torch failed")
            .to_owned()),
        Err(e) => Err(format!("{python}: {e}")),
    }
}

/// What the PyTorch side measured.
#[derive(serde::Deserialize)]
struct TorchBench {
    torch: String,
    threads: usize,
    forward_s: f64,
    backward_s: f64,
    train_submaps_per_s: f64,
    max_abs_diff_first_prediction: f64,
}

/// Runs the PyTorch twin on the batches `run_model_bench` wrote to `dir`.
fn run_torch(python: &str, dir: &Path, batches: usize) -> anyhow::Result<TorchBench> {
    let script = dir.join("bench_torch.py");
    std::fs::write(&script, TORCH_PY).with_context(|| script.display().to_string())?;
    let o = std::process::Command::new(python)
        .arg(&script)
        .arg(dir)
        .arg(batches.to_string())
        .arg(rayon::current_num_threads().to_string())
        .output()
        .with_context(|| format!("running {python}"))?;
    if !o.status.success() {
        anyhow::bail!(
            "the PyTorch run failed: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        );
    }
    let out = String::from_utf8_lossy(&o.stdout);
    let line = last_json_line(&out).context("the PyTorch run printed no result")?;
    serde_json::from_str(line).context("the PyTorch run's result")
}

/// The last line of a Python reference's output that holds its JSON result (the packages it
/// runs may print progress before it).
fn last_json_line(stdout: &str) -> Option<&str> {
    stdout.lines().rev().find(|l| l.starts_with('{'))
}

/// Training and inference throughput of each configuration, measured in the same run; where
/// PyTorch can be imported, the same network in PyTorch on the same batches beside it.
fn bench_model(
    configs: &[String],
    batches: usize,
    session_points: usize,
    device: crate::cli::BenchDevice,
) -> anyhow::Result<()> {
    let dev = match device {
        crate::cli::BenchDevice::Cpu => lts_model::Device::Cpu,
        crate::cli::BenchDevice::Cuda => {
            lts_model::cuda_device().map_err(|why| anyhow::anyhow!("--device cuda: {why}"))?
        }
    };
    let python = python();
    // The PyTorch twin runs on the CPU: a ratio is only meaningful against lts on the CPU
    // (`None`: not tried).
    let torch = (device == crate::cli::BenchDevice::Cpu).then(|| torch_available(&python));
    println!("device: {dev:?}");
    println!(
        "{:<8} {:>10} {:>6} {:>9} {:>9} {:>10} {:>13} {:>14} {:>14}",
        "config",
        "parameters",
        "batch",
        "plan s",
        "fwd s",
        "bwd+step s",
        "train sub/s",
        "dense pts/s",
        "cover pts/s"
    );
    let mut sessions = Vec::new();
    let mut lot_points = 0;
    let mut compared = Vec::new();
    let mut passes = Vec::new();
    for name in configs {
        let cfg = lts_model::ModelConfig::load(name).with_context(|| format!("--config {name}"))?;
        let dir = tempfile::tempdir().context("temporary folder")?;
        let dump = matches!(torch, Some(Ok(()))).then(|| dir.path());
        let b = lts_model::bench::run_model_bench(&cfg, batches, dump, &dev)?;
        passes.push(format!(
            "{name} {} ({})",
            cfg.infer.rotations, cfg.infer.scoring
        ));
        lot_points = b.infer_points;
        let (dense, cover) = match cfg.infer.scoring {
            lts_model::config::Scoring::Dense => (b.infer_points_per_s, b.infer_other_points_per_s),
            lts_model::config::Scoring::Cover => (b.infer_other_points_per_s, b.infer_points_per_s),
        };
        println!(
            "{:<8} {:>10} {:>6} {:>9.3} {:>9.3} {:>10.3} {:>13.2} {:>14.0} {:>14.0}",
            name,
            b.parameters,
            b.batch,
            b.plan_s,
            b.forward_s,
            b.backward_s,
            b.train_submaps_per_s,
            dense,
            cover
        );
        if session_points > 0 {
            sessions.push((
                name,
                lts_model::bench::run_session_bench(&cfg, session_points, &dev)?,
            ));
        }
        if matches!(torch, Some(Ok(()))) {
            compared.push((name, b, run_torch(&python, dir.path(), batches)));
        }
    }
    println!(
        "(infer: one pass over a 40 x 30 m lot of {lot_points} points, about 100 per m^2; `lts predict` makes infer.rotations passes, scored as the configuration says: {})",
        passes.join(", ")
    );
    for (name, s) in &sessions {
        println!(
            "{name}: a synthetic session of {} points ({:.0} x {:.0} m) scored in {} passes in {:.1} s ({:.0} points/s per pass)",
            s.points,
            s.size_m[0],
            s.size_m[1],
            s.passes,
            s.seconds,
            s.points as f64 * s.passes as f64 / s.seconds
        );
    }
    match torch {
        None => println!(
            "(PyTorch's twin runs on the CPU, so it is compared with lts on the CPU only: --device cpu.)"
        ),
        Some(Err(why)) => println!(
            "(PyTorch cannot be imported by {python} ({why}), so no same-run PyTorch ratio is printed; set LTS_PYTHON to a Python that has it.)"
        ),
        Some(Ok(())) => {
            for (name, b, t) in compared {
                match t {
                    Ok(t) => println!(
                        "{name}: PyTorch {} ({} threads) on the same batches: fwd {:.3} s, bwd+step {:.3} s, {:.2} submaps/s; lts / PyTorch training throughput {:.2}x (first prediction within {:.1e} of lts's)",
                        t.torch,
                        t.threads,
                        t.forward_s,
                        t.backward_s,
                        t.train_submaps_per_s,
                        b.train_submaps_per_s / t.train_submaps_per_s,
                        t.max_abs_diff_first_prediction
                    ),
                    Err(e) => println!("{name}: PyTorch not compared: {e:#}"),
                }
            }
        }
    }
    Ok(())
}

/// Labelling of `sessions` synthetic sessions against each other, then a further one added,
/// next to SciPy's cKDTree answering the same queries on the same (Morton-sorted) points.
fn bench_label(sessions: usize, points: usize) -> anyhow::Result<()> {
    use lts_label::bench::{BenchConfig, run_label_bench, run_scipy};
    let dir = tempfile::tempdir().context("temporary folder")?;
    let cfg = BenchConfig {
        sessions,
        points_per_session: points,
        npy_dir: Some(dir.path().to_path_buf()),
        ..BenchConfig::default()
    };
    let r = run_label_bench(&cfg)?;
    println!(
        "lts: {} sessions x {} points, {} queries: build {:.3} s + query {:.3} s = {:.3} s; {:.2} M points/s, {:.2} M queries/s",
        r.sessions,
        r.points_per_session,
        r.queries,
        r.build_s,
        r.query_s,
        r.full_s,
        r.points_per_s / 1e6,
        r.queries_per_s / 1e6
    );
    println!(
        "lts: adding session {} took {:.3} s against {:.3} s for a full recompute of all {} (medians of {} runs each): {:.1} % (bit exact: {})",
        r.sessions + 1,
        r.add_s,
        r.full_plus_one_s,
        r.sessions + 1,
        cfg.repeats,
        100.0 * r.add_ratio,
        r.add_bit_exact
    );
    match run_scipy(dir.path(), cfg.sessions, Some(cfg.params.max_distance_m)) {
        Ok(t) => {
            println!(
                "SciPy cKDTree(workers=-1) on the same queries: build {:.3} s + query {:.3} s = {:.3} s",
                t.build_s,
                t.query_s,
                t.total_s()
            );
            println!("ratio cKDTree / lts: {:.2}x", t.total_s() / r.full_s);
            if let Some(ub) = t.upper_bound_total_s {
                println!(
                    "cKDTree with distance_upper_bound = {} m: {:.3} s, ratio {:.2}x",
                    cfg.params.max_distance_m,
                    ub,
                    ub / r.full_s
                );
            }
        }
        Err(e) => println!("SciPy reference not run: {e} (pip install scipy numpy)"),
    }
    Ok(())
}

/// The Python side of `lts bench prep`: the same points through the `cloth-simulation-filter`
/// and `small_gicp` packages, timed the same way.
const PREP_PY: &str = r#"
import sys, time, json
import numpy as np
d = sys.argv[1]
ref = np.load(f"{d}/ref.npy").astype(np.float64)
ses = np.load(f"{d}/ses.npy").astype(np.float64)
out = {}
try:
    import CSF
    c = CSF.CSF()
    c.params.bSloopSmooth = True
    c.params.cloth_resolution = 0.5
    c.params.rigidness = 3
    c.params.time_step = 0.65
    c.params.class_threshold = 0.5
    c.params.interations = 500
    t = time.perf_counter()
    c.setPointCloud(ref)
    g, ng = CSF.VecInt(), CSF.VecInt()
    c.do_filtering(g, ng, exportCloth=False)
    out["csf_s"] = time.perf_counter() - t
    out["csf_ground"] = len(g)
except ImportError:
    pass
try:
    import small_gicp
    t = time.perf_counter()
    r = small_gicp.align(ref, ses, registration_type="PLANE_ICP", downsampling_resolution=0.25, num_threads=2)
    out["icp_s"] = time.perf_counter() - t
    out["icp_t"] = np.asarray(r.T_target_source).tolist()
except ImportError:
    pass
print(json.dumps(out))
"#;

fn bench_prep(ctx: &Context, out: Option<&Path>, points: Option<usize>) -> anyhow::Result<()> {
    use lts_prep::ground::{GroundParams, ground_filter};
    use lts_prep::icp::{GlobalParams, IcpParams, register_with_fallback};
    use lts_prep::normals::NormalParams;
    use lts_prep::sor::{SorParams, sor_outliers};
    let tmp = tempfile::tempdir().context("temporary folder")?;
    let dir = out.unwrap_or(tmp.path());
    std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    // Two sessions of the default 70 x 90 m simulated lot (about 1 M points each), as maps, or
    // of the lot scaled to `points`.
    let cfg = match points {
        Some(n) => super::bench_archive::scaled_lot(2, n as f64),
        None => lts_sim::SimConfig {
            sessions: 2,
            write_images: false,
            ..Default::default()
        },
    };
    let sim_dir = dir.join("sim");
    let manifest = super::bench::simulate_into(ctx, &cfg, &sim_dir, lts_sim::OutputFormat::Ply)?;
    let load = |k: usize| -> anyhow::Result<Vec<[f32; 3]>> {
        let set = lts_formats::ply::read_ply(&sim_dir.join(&manifest.sessions[k].recording))?;
        Ok(set
            .xyz
            .iter()
            .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
            .collect())
    };
    let (reference, session) = (load(0)?, load(1)?);
    println!(
        "prep and registration benchmark: simulated sessions of {} and {} points ({:.0} x {:.0} m)",
        reference.len(),
        session.len(),
        cfg.width_m,
        cfg.length_m
    );
    let t = Instant::now();
    let csf = lts_prep::csf::csf_ground(&reference, &lts_prep::csf::CsfParams::default())?;
    let csf_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (ground, _normals) = ground_filter(
        &reference,
        None,
        &GroundParams::default(),
        &NormalParams::default(),
    )?;
    let ground_s = t.elapsed().as_secs_f64();
    // The normals on the grid against every query down the k-d tree, on the same points.
    let t = Instant::now();
    let on_grid = lts_prep::normals::estimate_normals(&reference, None, &NormalParams::default())?;
    let grid_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let by_tree =
        lts_prep::normals::estimate_normals_by_tree(&reference, None, &NormalParams::default())?;
    let tree_s = t.elapsed().as_secs_f64();
    let same = on_grid
        .iter()
        .zip(&by_tree)
        .filter(|(a, b)| a.map(f32::to_bits) == b.map(f32::to_bits))
        .count();
    drop((on_grid, by_tree));
    let off: Vec<[f32; 3]> = reference
        .iter()
        .zip(&ground)
        .filter(|(_, g)| !**g)
        .map(|(p, _)| *p)
        .collect();
    let t = Instant::now();
    let outliers = sor_outliers(&off, &SorParams::default())?;
    let sor_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let reg = register_with_fallback(
        &reference,
        &session,
        Pose::identity(),
        &IcpParams::default(),
        &GlobalParams::default(),
    )?;
    let icp_s = t.elapsed().as_secs_f64();
    // The same session as an independent SLAM run would give it: turned 137 degrees and moved
    // 58 m. The transform to find is the small-offset one composed with the move's inverse.
    let moved = Pose::from_parts(
        nalgebra::Translation3::new(50.0, -30.0, 2.0),
        nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::z_axis(),
            137f64.to_radians(),
        ),
    );
    let far = lts_core::pose::transform_points(&moved, &session);
    let t = Instant::now();
    let far_reg = register_with_fallback(
        &reference,
        &far,
        Pose::identity(),
        &IcpParams::default(),
        &GlobalParams::default(),
    )?;
    let far_s = t.elapsed().as_secs_f64();
    let want = reg.reference_from_session * moved.inverse();
    let centre = {
        let n = session.len().max(1) as f64;
        let sum = far.iter().fold([0.0f64; 3], |a, q| {
            [
                a[0] + f64::from(q[0]),
                a[1] + f64::from(q[1]),
                a[2] + f64::from(q[2]),
            ]
        });
        nalgebra::Point3::new(sum[0] / n, sum[1] / n, sum[2] / n)
    };
    let far_err_m = (far_reg.reference_from_session * centre - want * centre).norm();
    let far_err_deg = (far_reg.reference_from_session.rotation.inverse() * want.rotation)
        .angle()
        .to_degrees();
    // And tilted 20 degrees on top, as a LiDAR-only odometry's frame is: levelled by the
    // ground's vertical that prep finds (timed apart), then registered as above.
    let tilt = nalgebra::UnitQuaternion::from_axis_angle(
        &nalgebra::Unit::new_normalize(nalgebra::Vector3::new(1.0, 0.4, 0.0)),
        20f64.to_radians(),
    );
    let tilted_move = Pose::from_parts(moved.translation, tilt * moved.rotation);
    let tilted = lts_core::pose::transform_points(&tilted_move, &session);
    let level_params = lts_prep::level::LevelParams::default();
    let t = Instant::now();
    let level_up = |cloud: &[[f32; 3]]| lts_prep::level::tilted(cloud, &level_params).map(|l| l.up);
    let (ref_up, tilted_up) = (level_up(&reference), level_up(&tilted));
    let level_s = t.elapsed().as_secs_f64() / 2.0;
    let t = Instant::now();
    let tilted_reg = lts_prep::icp::register_levelled(
        &reference,
        ref_up,
        &tilted,
        tilted_up,
        Pose::identity(),
        &IcpParams::default(),
        &GlobalParams::default(),
    )?;
    let tilted_s = t.elapsed().as_secs_f64();
    // The same without the levelling, as lts registered such a session before it.
    let t = Instant::now();
    let unlevelled_reg = register_with_fallback(
        &reference,
        &tilted,
        Pose::identity(),
        &IcpParams::default(),
        &GlobalParams::default(),
    )?;
    let unlevelled_s = t.elapsed().as_secs_f64();
    let tilted_want = reg.reference_from_session * tilted_move.inverse();
    let tilted_centre = tilted_move * (moved.inverse() * centre);
    let off_by = |r: &lts_prep::icp::Registration| {
        (
            (r.reference_from_session * tilted_centre - tilted_want * tilted_centre).norm(),
            (r.reference_from_session.rotation.inverse() * tilted_want.rotation)
                .angle()
                .to_degrees(),
        )
    };
    let (tilted_err_m, tilted_err_deg) = off_by(&tilted_reg);
    let (unlevelled_err_m, unlevelled_err_deg) = off_by(&unlevelled_reg);
    // What the levelling is for: the ground. The tilted session prepared levelled and as it is,
    // each against the upright session's ground flags.
    let prep_cfg = lts_prep::stage::PrepConfig::default();
    let no_level = lts_prep::stage::PrepConfig {
        level: lts_prep::level::LevelParams {
            max_tilt_deg: 0.0,
            ..Default::default()
        },
        ..Default::default()
    };
    let upright = lts_prep::stage::prepare_points(session.clone(), None, &prep_cfg)?;
    let same_ground = |cfg: &lts_prep::stage::PrepConfig| -> anyhow::Result<f64> {
        let p = lts_prep::stage::prepare_points(tilted.clone(), None, cfg)?;
        let same = (p.map.ground.iter().zip(&upright.map.ground))
            .filter(|(a, b)| a == b)
            .count();
        Ok(same as f64 / session.len().max(1) as f64)
    };
    let (levelled_same, unlevelled_same) = (same_ground(&prep_cfg)?, same_ground(&no_level)?);
    lts_label::bench::write_npy_f32(&dir.join("ref.npy"), &reference)?;
    lts_label::bench::write_npy_f32(&dir.join("ses.npy"), &session)?;
    let py = std::process::Command::new("python3")
        .args(["-c", PREP_PY])
        .arg(dir)
        .output();
    let py: serde_json::Value = match py {
        // The CSF package prints its progress to stdout: the JSON is the last line.
        Ok(o) if o.status.success() => last_json_line(&String::from_utf8_lossy(&o.stdout))
            .and_then(|l| serde_json::from_str(l).ok())
            .unwrap_or_default(),
        Ok(o) => {
            eprintln!(
                "python reference failed: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            serde_json::Value::Null
        }
        Err(e) => {
            eprintln!("python3 not available: {e}");
            serde_json::Value::Null
        }
    };
    let ratio = |ours: f64, key: &str| {
        py.get(key)
            .and_then(|v| v.as_f64())
            .map(|theirs| format!("{theirs:>8.2} s   {:.2}x", theirs / ours))
            .unwrap_or_else(|| "   (package not installed)".into())
    };
    println!(
        "{:<44} {:>8}   {:>8}   ratio (reference / lts)",
        "step", "lts", "reference"
    );
    println!(
        "{:<44} {:>8.2} s {}",
        "CSF (cloth-simulation-filter)",
        csf_s,
        ratio(csf_s, "csf_s")
    );
    println!(
        "{:<44} {:>8.2} s",
        "ground filter (CSF + normals check)", ground_s
    );
    println!(
        "{:<44} {:>8.2} s   {:>6.2} s   {:.2}x (each query down the k-d tree; {same} of {} normals the same bit for bit)",
        "normals (k nearest on a grid)",
        grid_s,
        tree_s,
        tree_s / grid_s.max(1e-9),
        reference.len()
    );
    println!(
        "{:<44} {:>8.2} s",
        format!("SOR on {} off-ground points", off.len()),
        sor_s
    );
    println!(
        "{:<44} {:>8.2} s {}",
        "registration (small_gicp PLANE_ICP, 0.25 m)",
        icp_s,
        ratio(icp_s, "icp_s")
    );
    println!(
        "{:<44} {:>8.2} s   {:.2}x the small offset; {:.3} m, {:.3} deg from the small-offset result; ICP from the {}{}",
        "registration, 137 deg and 58 m apart",
        far_s,
        far_s / icp_s.max(1e-9),
        far_err_m,
        far_err_deg,
        match far_reg.start {
            lts_prep::icp::Start::Initial => "recorded frame",
            lts_prep::icp::Start::GlobalSearch => "global search's guess",
        },
        if far_reg.converged {
            ""
        } else {
            " (did not converge)"
        }
    );
    println!(
        "{:<44} {:>8.2} s   {:.2}x the small offset; {:.3} m, {:.3} deg from the small-offset result; frame tilt found {}, {:.2} s a cloud{}",
        "registration, as above and tilted 20 deg",
        tilted_s,
        tilted_s / icp_s.max(1e-9),
        tilted_err_m,
        tilted_err_deg,
        tilted_up.map_or("none".to_owned(), |u| format!(
            "{:.2} deg",
            lts_prep::level::tilt_deg_of(u)
        )),
        level_s,
        if tilted_reg.converged {
            ""
        } else {
            " (did not converge)"
        }
    );
    println!(
        "{:<44} {:>7.2} %   {:.2} % without the levelling",
        "ground flags of the tilted session as upright",
        100.0 * levelled_same,
        100.0 * unlevelled_same
    );
    println!(
        "{:<44} {:>8.2} s   {:.2}x the small offset; {:.3} m, {:.3} deg from the small-offset result{}",
        "registration, tilted, without the levelling",
        unlevelled_s,
        unlevelled_s / icp_s.max(1e-9),
        unlevelled_err_m,
        unlevelled_err_deg,
        if unlevelled_reg.converged {
            ""
        } else {
            " (did not converge)"
        }
    );
    println!(
        "lts: {} ground by CSF ({} after the normals check), {} outliers; registration converged {} (inliers {:.1} %, {} iterations on levels {:?} m; {} for the far start)",
        csf.iter().filter(|g| **g).count(),
        ground.iter().filter(|g| **g).count(),
        outliers.iter().filter(|o| **o).count(),
        reg.converged,
        100.0 * reg.inlier_ratio,
        reg.iterations,
        reg.pyramid_m,
        far_reg.iterations
    );
    if let Some(g) = py.get("csf_ground") {
        println!("cloth-simulation-filter: {g} ground points");
    }
    Ok(())
}

/// Resident anonymous memory (heap, not file-backed pages) of this process, bytes.
fn rss_anon_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("RssAnon:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Samples [`rss_anon_bytes`] every 10 ms and keeps the peak.
struct PeakSampler {
    peak: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl PeakSampler {
    fn start() -> Self {
        let peak = Arc::new(AtomicU64::new(rss_anon_bytes().unwrap_or(0)));
        let stop = Arc::new(AtomicBool::new(false));
        let (p, s) = (peak.clone(), stop.clone());
        let handle = std::thread::Builder::new()
            .name("lts-rss-sampler".into())
            .spawn(move || {
                while !s.load(Ordering::Relaxed) {
                    if let Some(v) = rss_anon_bytes() {
                        p.fetch_max(v, Ordering::Relaxed);
                    }
                    std::thread::sleep(Duration::from_millis(10));
                }
            })
            .ok();
        Self { peak, stop, handle }
    }

    fn finish(mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
        self.peak.load(Ordering::Relaxed)
    }
}

/// Writes a synthetic drive: `total` points in scans of `per_scan`, the sensor moving 2 m per
/// scan along a straight street (so a longer recording covers more ground at the same density,
/// as a real one does), points on the ground and on facades within 60 m.
fn write_recording(path: &Path, total: u64, per_scan: u64) -> anyhow::Result<()> {
    let mut w = McapRos2Writer::create(path)?;
    let cloud = w.add_channel("/lidar/points", Ros2Kind::PointCloud2)?;
    let pose = w.add_channel("/lidar/pose", Ros2Kind::PoseStamped)?;
    let scans = total.div_ceil(per_scan);
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut rnd = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut pts = Vec::with_capacity(per_scan as usize);
    let mut intensity = Vec::with_capacity(per_scan as usize);
    for k in 0..scans {
        let n = per_scan.min(total - k * per_scan);
        let stamp = 1_700_000_000_000_000_000 + k as i64 * 100_000_000;
        let p = Pose::new(
            nalgebra::Vector3::new(2.0 * k as f64, 0.0, 1.8),
            nalgebra::Vector3::z() * 0.01 * (k % 7) as f64,
        );
        w.write_pose(pose, stamp, "map", &p)?;
        pts.clear();
        intensity.clear();
        for _ in 0..n {
            let az = rnd() * std::f64::consts::TAU;
            let r = 2.0 + rnd() * 58.0;
            let z = if rnd() < 0.6 {
                -1.8
            } else {
                -1.8 + rnd() * 8.0
            };
            pts.push([(r * az.cos()) as f32, (r * az.sin()) as f32, z as f32]);
            intensity.push((rnd() * 255.0) as f32);
        }
        w.write_cloud(cloud, stamp, "velodyne", &pts, Some(&intensity))?;
    }
    w.finish()?;
    Ok(())
}

fn bench_ingest(points: u64, per_scan: u64, out: Option<&Path>) -> anyhow::Result<()> {
    let tmp = tempfile::tempdir().context("temporary folder")?;
    let dir = out.unwrap_or(tmp.path());
    std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    println!("ingest benchmark: synthetic MCAP recordings, scans of {per_scan} points");
    println!(
        "{:>12} {:>10} {:>10} {:>14} {:>14} {:>12}",
        "points", "MiB", "seconds", "points/s", "peak anon MiB", "spilled MiB"
    );
    let mut rows = Vec::new();
    for &n in &[points / 10, points] {
        let file = dir.join(format!("bench-{n}.mcap"));
        write_recording(&file, n, per_scan)?;
        let size = std::fs::metadata(&file)?.len();
        let lake_dir = dir.join(format!("lake-{n}"));
        let _ = std::fs::remove_dir_all(&lake_dir);
        let lake = lts_lake::Lake::open(&lake_dir.display().to_string())?;
        let opts = IngestOptions::new(SiteId::new("bench")?, SessionId::new(format!("n{n}"))?);
        let base = rss_anon_bytes().unwrap_or(0);
        let sampler = PeakSampler::start();
        let start = Instant::now();
        let s = lts_ingest::ingest(&lake, std::slice::from_ref(&file), &opts, &NoProgress)?;
        let secs = start.elapsed().as_secs_f64();
        let peak = sampler.finish().saturating_sub(base);
        let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
        println!(
            "{:>12} {:>10.1} {:>10.2} {:>14.0} {:>14.1} {:>12.1}",
            s.input_points,
            mib(size),
            secs,
            s.input_points as f64 / secs,
            mib(peak),
            mib(s.spilled_bytes)
        );
        rows.push((n, peak));
        drop(lake);
        if out.is_none() {
            let _ = std::fs::remove_dir_all(&lake_dir);
            let _ = std::fs::remove_file(&file);
        }
    }
    if let [(n0, p0), (n1, p1)] = rows.as_slice()
        && *p0 > 0
    {
        println!(
            "{}x the points used {:.2}x the peak memory (above the process baseline)",
            n1 / n0.max(&1),
            *p1 as f64 / *p0 as f64
        );
    }
    if let Some(dir) = out {
        println!("recordings and lakes kept in {}", dir.display());
    }
    Ok(())
}

/// Simulates `config` into `dir` with a progress bar: the sites the benchmarks measure on.
pub(super) fn simulate_into(
    ctx: &Context,
    config: &lts_sim::SimConfig,
    dir: &std::path::Path,
    format: lts_sim::OutputFormat,
) -> anyhow::Result<lts_sim::Manifest> {
    lts_pipeline::plans::simulate::simulate(
        &lts_pipeline::plans::simulate::SimulatePlan {
            config: config.clone(),
            out: dir.to_path_buf(),
            format,
        },
        &crate::progress::Bar::new(ctx.quiet),
    )
}

/// `lts bench localise`: the localisation table of one site, and its time.
fn bench_localise(ctx: &Context, site: &str, trials: usize) -> anyhow::Result<()> {
    use lts_pipeline::protocol::localise;
    let site = lts_core::SiteId::new(site).context("--site")?;
    let lake = ctx.open_lake()?;
    let start = std::time::Instant::now();
    let rows = localise::localisation(&lake, &site, trials.max(1))?;
    print!("{}", localise::markdown(&rows));
    println!("{}", localise::headline(site.as_str(), &rows));
    println!(
        "{} registrations in {:.1} s",
        rows.iter().map(|r| r.trials).sum::<usize>(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
