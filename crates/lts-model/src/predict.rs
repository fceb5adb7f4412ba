//! Tiled inference: a whole map cut like the training data, every point scored at least once,
//! and the predictions of overlapping submaps averaged per point (the paper's voting layer).

use candle_core::Device;

use crate::config::ModelConfig;
use crate::data::{Augment, Batch, MapInput, cover_tile, make_submap, tiles};
use crate::error::Result;
use crate::network::{BatchTensors, PointNet2};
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

/// Scores every point of `map`: tiles as in training, each tile's points split over as many
/// submaps as needed, `batch_size` submaps per forward pass, all of it `rotations` times with
/// the submaps turned about z by a further 360 degrees / `rotations` each time, and every
/// point's scores averaged (over overlapping tiles and passes). `progress` counts the submaps
/// scored, after every batch.
pub fn predict_map(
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
