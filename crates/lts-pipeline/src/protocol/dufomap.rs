//! A public peer beside the labels: DUFOMap (`pip install dufomap`), which marks a point dynamic
//! when some ray of some scan saw its place free, run on the same sessions' scans and poses.
//!
//! lts writes every session's scans (non-outlier points, ground included, in the reference
//! frame) with their sensor poses and the points it labelled, runs `dufomap.py` with
//! `LTS_PYTHON` (default `python3`) and reads back one label per labelled point. DUFOMap needs
//! rays, so it needs scans with sensor poses; lts needs only points.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::Path;

use anyhow::Context as _;
use lts_core::{SessionId, SiteId};
use lts_lake::Lake;
use lts_lake::stages::RegisterStage;
use serde_json::json;

const SCRIPT: &str = include_str!("dufomap.py");

/// DUFOMap's parameters as the DynamicMap benchmark runs it: 0.1 m voxels, hits inflated by
/// 0.2 m, unknown space by one voxel.
pub const RESOLUTION_M: f64 = 0.1;
/// Hit inflation, metres.
pub const D_S_M: f64 = 0.2;
/// Unknown inflation, voxels.
pub const D_P: u32 = 1;

/// What DUFOMap said of one site.
#[derive(Debug, Clone)]
pub struct PeerLabels {
    /// Per session: true for each labelled point (in the labels table's order) it found dynamic.
    pub dynamic: BTreeMap<String, Vec<bool>>,
    /// Its own time (integration, propagation, classification), seconds.
    pub seconds: f64,
    /// The package version.
    pub version: String,
}

/// The Python that runs DUFOMap: `LTS_PYTHON`, or `python3`.
pub fn python() -> String {
    std::env::var("LTS_PYTHON").unwrap_or_else(|_| "python3".to_owned())
}

/// Why DUFOMap cannot run here, if it cannot: `python -c "import dufomap"` failed.
pub fn unavailable() -> Option<String> {
    let python = python();
    match std::process::Command::new(&python)
        .args(["-c", "import dufomap"])
        .output()
    {
        Ok(o) if o.status.success() => None,
        Ok(o) => Some(format!(
            "{python} cannot import dufomap ({})",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("import failed")
        )),
        Err(e) => Some(format!("{python}: {e}")),
    }
}

fn write_f32(path: &Path, xyz: impl Iterator<Item = [f32; 3]>) -> anyhow::Result<()> {
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| path.display().to_string())?,
    );
    for p in xyz {
        for c in p {
            w.write_all(&c.to_le_bytes())?;
        }
    }
    w.flush()?;
    Ok(())
}

/// Runs DUFOMap on every labelled session of `site` (scans in time order), in `work`.
pub fn run_dufomap(lake: &Lake, site: &SiteId, work: &Path) -> anyhow::Result<PeerLabels> {
    let (version, ids, records) = super::labelled_sessions(lake, site)?;
    let input = work.join("in");
    let output = work.join("out");
    for d in [&input, &output] {
        std::fs::create_dir_all(d).with_context(|| d.display().to_string())?;
    }
    let mut scans = Vec::new();
    let mut queries = Vec::new();
    let mut all: Vec<[f32; 3]> = Vec::new();
    let mut counts: Vec<(SessionId, usize)> = Vec::new();
    for r in &records {
        let reg: RegisterStage = r
            .stage("register")
            .with_context(|| format!("session {}: not registered", r.session))?;
        let to_ref = reg.pose();
        let p = super::reference_points(lake, site, &r.session, &reg)?.with_context(|| {
            format!(
                "session {}: prepared points do not match the raw points",
                r.session
            )
        })?;
        let mut by_scan: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
        for i in 0..p.xyz.len() {
            if !p.outlier[i] {
                by_scan.entry(p.scan[i]).or_default().push(i);
            }
        }
        for pose in lake.read_poses(site, &r.session, None)? {
            let Some(idx) = by_scan.get(&pose.scan) else {
                continue;
            };
            let offset = all.len();
            all.extend(idx.iter().map(|&i| p.xyz[i]));
            let m = (to_ref * pose.local_from_sensor).to_homogeneous();
            let rows: Vec<f64> = (0..4)
                .flat_map(|a| (0..4).map(move |b| (a, b)))
                .map(|(a, b)| m[(a, b)])
                .collect();
            scans.push(json!({"offset": offset, "count": idx.len(), "pose": rows}));
        }
        let labels = lake.read_labels(site, &r.session, &ids, Some(version))?;
        let file = format!("q_{}.f32", r.session);
        write_f32(&input.join(&file), labels.xyz.iter().copied())?;
        queries.push(json!({"session": r.session.as_str(), "file": file}));
        counts.push((r.session.clone(), labels.len()));
    }
    write_f32(&input.join("points.f32"), all.into_iter())?;
    let meta = json!({
        "resolution": RESOLUTION_M,
        "d_s": D_S_M,
        "d_p": D_P,
        "threads": rayon::current_num_threads(),
        "scans": scans,
        "queries": queries,
    });
    std::fs::write(input.join("scans.json"), serde_json::to_vec(&meta)?)?;
    // Not `dufomap.py`: Python would import the script itself as the package.
    let script = work.join("lts_dufomap.py");
    std::fs::write(&script, SCRIPT).with_context(|| script.display().to_string())?;
    let python = python();
    let o = std::process::Command::new(&python)
        .arg(&script)
        .arg(&input)
        .arg(&output)
        .output()
        .with_context(|| format!("running {python}"))?;
    if !o.status.success() {
        anyhow::bail!(
            "DUFOMap failed: {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or_default()
        );
    }
    let stdout = String::from_utf8_lossy(&o.stdout);
    let result: serde_json::Value = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .map(serde_json::from_str)
        .transpose()?
        .context("DUFOMap printed no result")?;
    let mut dynamic = BTreeMap::new();
    for (s, n) in counts {
        let path = output.join(format!("{s}.u8"));
        let bytes = std::fs::read(&path).with_context(|| path.display().to_string())?;
        anyhow::ensure!(
            bytes.len() == n,
            "{}: {} labels for {n} points",
            path.display(),
            bytes.len()
        );
        dynamic.insert(s.to_string(), bytes.iter().map(|&b| b != 0).collect());
    }
    Ok(PeerLabels {
        dynamic,
        seconds: result["seconds"].as_f64().unwrap_or(f64::NAN),
        version: result["version"].as_str().unwrap_or("?").to_owned(),
    })
}
