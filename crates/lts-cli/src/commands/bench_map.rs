//! `lts bench map`: the cost of a map update as the archive grows.
//!
//! A synthetic 210 x 180 m site: building walls that every session sees (fresh samples on the
//! same planes, labels near 0) and cars parked anew in every session (labels near 1). For each
//! archive size N the labels of N sessions are committed (as a labelling run would) and the
//! site's map is updated from them by `lts map` in a process of its own; its time (process
//! start included) and peak resident memory are printed with its points per second, so the
//! slope against the archive's points shows.

use std::time::Instant;

use anyhow::Context as _;
use lts_core::rng::SplitMix64;
use lts_core::{LabelMap, SessionId, SiteId};

/// The peak memory a child `lts` reported on its standard error (`LTS_REPORT_PEAK_MEMORY`),
/// bytes.
pub(super) fn reported_peak(stderr: &[u8]) -> Option<u64> {
    String::from_utf8_lossy(stderr).lines().find_map(|l| {
        l.strip_prefix("lts: peak resident memory ")?
            .strip_suffix(" KiB")?
            .parse::<u64>()
            .ok()
            .map(|k| k * 1024)
    })
}

/// Walls: (x0, y0, x1, y1), 8 m high.
fn walls() -> Vec<[f32; 4]> {
    let mut w = Vec::new();
    for i in 0..6 {
        for j in 0..5 {
            let (x, y) = (10.0 + 33.0 * i as f32, 10.0 + 34.0 * j as f32);
            w.push([x, y, x + 25.0, y]);
            w.push([x, y, x, y + 20.0]);
        }
    }
    w
}

/// One session's labelled points: 60 % on the walls, 40 % on 300 cars parked at random.
fn session(seed: u64, points: usize, walls: &[[f32; 4]]) -> LabelMap {
    let mut rng = SplitMix64::from_parts(&[0x6d61_7062, seed]);
    let n_wall = points * 6 / 10;
    let mut m = LabelMap::default();
    for _ in 0..n_wall {
        let w = walls[(rng.next_u64() % walls.len() as u64) as usize];
        let t = rng.f32();
        m.xyz.push([
            w[0] + (w[2] - w[0]) * t,
            w[1] + (w[3] - w[1]) * t,
            rng.range_f32(0.2, 8.0),
        ]);
        m.label.push(rng.range_f32(0.0, 0.2));
    }
    let cars: Vec<[f32; 2]> = (0..300)
        .map(|_| [rng.range_f32(0.0, 206.0), rng.range_f32(0.0, 178.0)])
        .collect();
    for k in 0..points - n_wall {
        let c = cars[k % cars.len()];
        m.xyz.push([
            c[0] + rng.range_f32(0.0, 4.0),
            c[1] + rng.range_f32(0.0, 2.0),
            rng.range_f32(0.2, 1.6),
        ]);
        m.label.push(rng.range_f32(0.7, 1.0));
    }
    let n = m.xyz.len();
    m.max_d = vec![1.0; n];
    m.argmax = vec![-1; n];
    m.n_sessions = vec![1; n];
    m
}

/// Runs the benchmark for each archive size of `sizes` (ascending), `points` labelled points a
/// session.
pub fn bench_map(sizes: &[usize], points: usize) -> anyhow::Result<()> {
    anyhow::ensure!(
        !sizes.is_empty() && sizes.windows(2).all(|w| w[0] < w[1]) && sizes[0] >= 1,
        "--sessions: want ascending archive sizes, for example 4,8,16,24"
    );
    let dir = tempfile::tempdir().context("temporary folder")?;
    let lake_dir = dir.path().join("lake");
    let lake = lts_lake::Lake::open(&lake_dir.display().to_string())?;
    let site = SiteId::new("bench")?;
    let walls = walls();
    let ids: Vec<SessionId> = (0..sizes[sizes.len() - 1])
        .map(|k| SessionId::new(format!("m{k:02}")))
        .collect::<Result<_, _>>()?;
    println!(
        "{:>8} {:>12} {:>9} {:>9} {:>12} {:>14} {:>16}",
        "sessions", "points", "voxels", "update s", "M points/s", "peak RSS MiB", "labels commit s"
    );
    let mut have = 0;
    for &n in sizes {
        for (k, id) in ids.iter().enumerate().take(n).skip(have) {
            lts_lake::testing::commit_points_session(
                &lake,
                &site,
                id,
                vec![[0.0; 3]],
                30 * k as i64,
                [0.0, 0.0, 2.0],
                false,
            )?;
        }
        have = n;
        let t = Instant::now();
        {
            let maps: Vec<LabelMap> = (0..n).map(|k| session(k as u64, points, &walls)).collect();
            let meta = std::collections::HashMap::from([
                (
                    "lts.site".to_owned(),
                    serde_json::Value::from(site.as_str()),
                ),
                (
                    "lts.sessions".to_owned(),
                    serde_json::Value::from(
                        ids[..n]
                            .iter()
                            .map(|s| s.as_str().to_owned())
                            .collect::<Vec<_>>(),
                    ),
                ),
            ]);
            lake.write_labels(&site, &ids[..n], &maps, &meta)?;
        }
        let labels_s = t.elapsed().as_secs_f64();
        // The update runs as `lts map` in a process of its own, so that its peak memory is its
        // own and not what this one keeps of the generated labels.
        let t = Instant::now();
        let out =
            crate::commands::bench_shards::command(&lake_dir, &["map", "--site", site.as_str()])?
                .env("LTS_REPORT_PEAK_MEMORY", "1")
                .output()
                .context("running lts map")?;
        let seconds = t.elapsed().as_secs_f64();
        anyhow::ensure!(
            out.status.success(),
            "lts map failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
        let (_, map) = lake
            .read_map(&site, None)?
            .context("lts map wrote no map")?;
        let points = n * points;
        println!(
            "{:>8} {:>12} {:>9} {:>9.2} {:>12.2} {:>14.0} {:>16.1}",
            n,
            points,
            map.len(),
            seconds,
            points as f64 / seconds / 1e6,
            reported_peak(&out.stderr).map_or(f64::NAN, |b| b as f64 / (1 << 20) as f64),
            labels_s
        );
    }
    Ok(())
}
