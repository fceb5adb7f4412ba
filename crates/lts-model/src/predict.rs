//! Tiled inference: a whole map cut like the training data, every point scored at least once,
//! and the predictions of overlapping submaps averaged per point (the paper's voting layer).

use candle_core::Device;
use rayon::prelude::*;

use crate::config::{InferConfig, ModelConfig, Scoring};
use crate::data::{
    Augment, Batch, MapInput, Submap, cover_tile, make_submap, sample_members, tiles,
};
use crate::error::Result;
use crate::geometry::DensePlan;
use crate::network::{BatchTensors, INPUT_CHANNELS, PointNet2, Scorer};
use crate::params::Rng;

/// Per-point averages of every prediction a point received.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Votes {
    sum: Vec<f64>,
    count: Vec<u32>,
}

impl Votes {
    /// Room for `n` points.
    pub fn new(n: usize) -> Self {
        Votes {
            sum: vec![0.0; n],
            count: vec![0; n],
        }
    }

    /// Adds the scores of one submap; a point repeated inside the submap (padding) votes once.
    pub fn add(&mut self, points: &[u32], scores: &[f32]) {
        let mut seen = std::collections::HashSet::with_capacity(points.len());
        for (&p, &s) in points.iter().zip(scores) {
            if seen.insert(p) {
                self.sum[p as usize] += s as f64;
                self.count[p as usize] += 1;
            }
        }
    }

    /// Adds one score per point of `points`, which are distinct (a tile's members).
    pub fn add_distinct(&mut self, points: &[u32], scores: &[f32]) {
        for (&p, &s) in points.iter().zip(scores) {
            self.sum[p as usize] += s as f64;
            self.count[p as usize] += 1;
        }
    }

    /// The mean score of each point (NaN where none was given) and the number of votes.
    pub fn finish(self) -> (Vec<f32>, Vec<u32>) {
        let mean = self
            .sum
            .iter()
            .zip(&self.count)
            .map(|(&s, &c)| {
                if c > 0 {
                    (s / c as f64) as f32
                } else {
                    f32::NAN
                }
            })
            .collect();
        (mean, self.count)
    }
}

/// The augmentation of each of `rotations` passes: headings 0, 360 / `rotations`, ... degrees.
fn passes(rotations: usize) -> impl Iterator<Item = Augment> {
    let n = rotations.max(1);
    (0..n).map(move |k| Augment {
        yaw: k as f32 * std::f32::consts::TAU / n as f32,
        ..Augment::NONE
    })
}

/// Scores every point of `map`: tiles as in training, `batch_size` tiles per forward pass, all
/// of it `infer.rotations` times with the submaps turned about z by a further
/// 360 degrees / `rotations` each time, and every point's scores averaged (over overlapping
/// tiles and passes). With [`Scoring::Dense`] each tile runs once on a sample of its points
/// and every point of it is scored by interpolation; with [`Scoring::Cover`] a tile's points
/// are split over as many submaps as needed. `progress` counts the tiles (dense) or submaps
/// (cover) scored, after every batch.
pub fn predict_map(
    net: &PointNet2,
    cfg: &ModelConfig,
    map: &MapInput,
    batch_size: usize,
    infer: &InferConfig,
    device: &Device,
    progress: &dyn lts_core::Progress,
) -> Result<(Vec<f32>, Vec<u32>)> {
    let scorer = match infer.scoring {
        Scoring::Dense => predict_dense,
        Scoring::Cover => predict_cover,
    };
    scorer(net, cfg, map, batch_size, infer.rotations, device, progress)
}

/// One batch of tiles sampled for dense scoring: the submaps of their sampled points, and
/// every point of the tiles as queries (in the submaps' frames).
struct DenseSample {
    submaps: Vec<Submap>,
    queries: Vec<Submap>,
}

/// Samples the tiles `chunk` (pass augmentation, tile index) of `map_tiles`: the part of a
/// batch that draws from the generator, so it runs batch after batch in order.
fn sample_dense(
    cfg: &ModelConfig,
    map: &MapInput,
    map_tiles: &[crate::data::Tile],
    chunk: &[(Augment, usize)],
    rng: &mut Rng,
) -> DenseSample {
    let mut submaps = Vec::with_capacity(chunk.len());
    let mut queries = Vec::with_capacity(chunk.len());
    for &(aug, k) in chunk {
        let t = &map_tiles[k];
        let sample = sample_members(&t.members, cfg.submap.points, rng);
        submaps.push(make_submap(map, t, sample, aug, rng));
        queries.push(make_submap(map, t, t.members.clone(), aug, rng));
    }
    DenseSample { submaps, queries }
}

/// Plans and scores a sampled batch: its points (map indices) and their scores, in the order
/// of its tiles.
fn score_dense(
    scorer: &Scorer,
    cfg: &ModelConfig,
    sample: DenseSample,
) -> Result<(Vec<u32>, Vec<f32>)> {
    let DenseSample { submaps, queries } = sample;
    let batch = Batch::new(cfg, vec![0; submaps.len()], submaps);
    let xyz: Vec<&[[f32; 3]]> = queries.iter().map(|q| q.xyz.as_slice()).collect();
    let plan = DensePlan::new(&batch.plan, &xyz);
    let points: Vec<u32> = queries
        .iter()
        .flat_map(|q| q.points.iter().copied())
        .collect();
    let features: Vec<[f32; INPUT_CHANNELS]> =
        queries.into_iter().flat_map(|q| q.features).collect();
    let scores = scorer.dense(&batch.plan, &batch.features, &features, &plan)?;
    Ok((points, scores))
}

fn predict_dense(
    net: &PointNet2,
    cfg: &ModelConfig,
    map: &MapInput,
    batch_size: usize,
    rotations: usize,
    device: &Device,
    progress: &dyn lts_core::Progress,
) -> Result<(Vec<f32>, Vec<u32>)> {
    let map_tiles = tiles(map, &cfg.submap);
    let jobs: Vec<(Augment, usize)> = passes(rotations)
        .flat_map(|aug| (0..map_tiles.len()).map(move |k| (aug, k)))
        .collect();
    let total = jobs.len();
    progress.phase("scoring tiles", Some(total as u64), lts_core::Unit::Items);
    let mut votes = Votes::new(map.xyz.len());
    let per = batch_size.max(1);
    let scorer = net.scorer(device)?;
    // On the CPU, as many batches at once as there are threads: each plans and runs its
    // network on one thread, and a thread done early takes work from inside the others, so
    // the cores stay busy through the steps of a batch that run on one. A GPU takes one.
    let wave = if device.is_cpu() {
        rayon::current_num_threads().max(1)
    } else {
        1
    };
    // The batches are sampled on a thread of their own, in order (the generator is
    // sequential, so the scores do not depend on the timing), and voted in order.
    std::thread::scope(|scope| -> Result<()> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<DenseSample>(2 * wave);
        let (jobs, map_tiles) = (&jobs, &map_tiles);
        scope.spawn(move || {
            let mut rng = Rng::new(cfg.train.seed ^ 0x5EED);
            for chunk in jobs.chunks(per) {
                if tx
                    .send(sample_dense(cfg, map, map_tiles, chunk, &mut rng))
                    .is_err()
                {
                    break; // the network stopped on an error
                }
            }
        });
        let mut done = 0;
        let mut rx = rx.into_iter().peekable();
        while rx.peek().is_some() {
            let samples: Vec<DenseSample> = rx.by_ref().take(wave).collect();
            let scored: Vec<(Vec<u32>, Vec<f32>)> = samples
                .into_par_iter()
                .map(|s| score_dense(&scorer, cfg, s))
                .collect::<Result<_>>()?;
            for (points, scores) in scored {
                votes.add_distinct(&points, &scores);
                done += per.min(total - done);
                progress.position(done as u64);
            }
        }
        Ok(())
    })?;
    Ok(votes.finish())
}

fn predict_cover(
    net: &PointNet2,
    cfg: &ModelConfig,
    map: &MapInput,
    batch_size: usize,
    rotations: usize,
    device: &Device,
    progress: &dyn lts_core::Progress,
) -> Result<(Vec<f32>, Vec<u32>)> {
    let mut rng = Rng::new(cfg.train.seed ^ 0x5EED);
    let map_tiles = tiles(map, &cfg.submap);
    // Which points each submap holds: cheap to keep; the submaps are built batch by batch.
    let mut jobs = Vec::new();
    for aug in passes(rotations) {
        for (k, t) in map_tiles.iter().enumerate() {
            for part in cover_tile(&t.members, cfg.submap.points, &mut rng) {
                jobs.push((aug, k, part));
            }
        }
    }
    let total = jobs.len();
    progress.phase("scoring submaps", Some(total as u64), lts_core::Unit::Items);
    let mut votes = Votes::new(map.xyz.len());
    let mut done = 0;
    let mut queue = jobs.into_iter().peekable();
    while queue.peek().is_some() {
        let chunk: Vec<_> = queue
            .by_ref()
            .take(batch_size.max(1))
            .map(|(aug, k, part)| make_submap(map, &map_tiles[k], part, aug, &mut rng))
            .collect();
        let n = chunk.len();
        let batch = Batch::new(cfg, vec![0; n], chunk);
        let t = BatchTensors::new(&batch.plan, &batch.features, device)?;
        let scores = net.scores(&t)?;
        let per = cfg.submap.points;
        for (i, s) in batch.submaps.iter().enumerate() {
            votes.add(&s.points, &scores[i * per..(i + 1) * per]);
        }
        done += n;
        progress.position(done as u64);
    }
    Ok(votes.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voting_is_the_mean_of_every_prediction_of_a_point() {
        let mut v = Votes::new(4);
        v.add(&[0, 1, 1, 2], &[0.2, 0.4, 0.4, 1.0]);
        v.add(&[1, 2], &[0.8, 0.0]);
        v.add(&[2], &[0.5]);
        let (mean, count) = v.finish();
        assert_eq!(count, vec![1, 2, 3, 0]);
        assert!((mean[0] - 0.2).abs() < 1e-6);
        assert!((mean[1] - 0.6).abs() < 1e-6);
        assert!((mean[2] - 0.5).abs() < 1e-6);
        assert!(mean[3].is_nan());
    }

    #[test]
    fn passes_turn_by_equal_steps_from_zero() {
        let yaws: Vec<f32> = passes(4).map(|a| a.yaw).collect();
        let quarter = std::f32::consts::FRAC_PI_2;
        assert_eq!(yaws.len(), 4);
        for (k, y) in yaws.iter().enumerate() {
            assert!((y - k as f32 * quarter).abs() < 1e-6, "{yaws:?}");
        }
        assert_eq!(passes(1).map(|a| a.yaw).collect::<Vec<_>>(), [0.0]);
        assert_eq!(passes(0).count(), 1, "no rotations still means one pass");
        assert!(passes(3).all(|a| a.jitter == (0.0, 0.0)));
    }
}
