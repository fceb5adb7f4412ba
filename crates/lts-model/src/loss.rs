//! Losses and sample weights: DenseWeight (Steininger et al. 2021) with the paper's weighted
//! RMSE for the regression, class-weighted NLL for the baseline classifier.

use candle_core::Tensor;

use crate::error::Result;

/// Silverman's rule-of-thumb bandwidth, `0.9 min(sd, IQR / 1.34) n^(-1/5)` (the standard
/// deviation alone when the IQR is zero; a small floor when both are).
pub fn silverman_bandwidth(y: &[f32]) -> f64 {
    let n = y.len().max(1) as f64;
    let mean = y.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = y.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let sd = var.sqrt();
    let mut s: Vec<f32> = y.to_vec();
    s.sort_by(f32::total_cmp);
    let q = |p: f64| -> f64 {
        if s.is_empty() {
            return 0.0;
        }
        let pos = p * (s.len() - 1) as f64;
        let lo = pos.floor() as usize;
        let hi = pos.ceil() as usize;
        let t = pos - lo as f64;
        s[lo] as f64 * (1.0 - t) + s[hi] as f64 * t
    };
    let iqr = q(0.75) - q(0.25);
    let spread = if iqr > 0.0 { sd.min(iqr / 1.34) } else { sd };
    (0.9 * spread * n.powf(-0.2)).max(1e-3)
}

const KDE_BINS: usize = 512;

/// A Gaussian kernel density estimate of `y` evaluated at every `y`: binned on 512 bins over
/// the data's range (linear binning), convolved exactly, read back by linear interpolation.
pub fn kde_at_samples(y: &[f32], bandwidth: f64) -> Vec<f64> {
    if y.is_empty() {
        return Vec::new();
    }
    let lo = y.iter().copied().fold(f32::INFINITY, f32::min) as f64;
    let hi = y.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    let span = (hi - lo).max(1e-9);
    let step = span / (KDE_BINS - 1) as f64;
    let mut counts = vec![0f64; KDE_BINS];
    for &v in y {
        let pos = (v as f64 - lo) / step;
        let i = (pos.floor() as usize).min(KDE_BINS - 1);
        let t = pos - i as f64;
        counts[i] += 1.0 - t;
        if i + 1 < KDE_BINS {
            counts[i + 1] += t;
        }
    }
    let n = y.len() as f64;
    let norm = 1.0 / (n * bandwidth * (std::f64::consts::TAU).sqrt());
    let dens: Vec<f64> = (0..KDE_BINS)
        .map(|i| {
            let x = i as f64 * step;
            counts
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > 0.0)
                .map(|(j, c)| {
                    let u = (x - j as f64 * step) / bandwidth;
                    c * (-0.5 * u * u).exp()
                })
                .sum::<f64>()
                * norm
        })
        .collect();
    y.iter()
        .map(|&v| {
            let pos = (v as f64 - lo) / step;
            let i = (pos.floor() as usize).min(KDE_BINS - 1);
            let t = pos - i as f64;
            if i + 1 < KDE_BINS {
                dens[i] * (1.0 - t) + dens[i + 1] * t
            } else {
                dens[i]
            }
        })
        .collect()
}

/// DenseWeight: `max(1 - alpha p'(y), eps)` normalised to mean 1, where `p'` is the KDE of the
/// label distribution (Silverman's bandwidth) min-max normalised to [0, 1]. Rare labels weigh
/// more; `alpha = 0` gives uniform weights.
pub fn dense_weights(y: &[f32], alpha: f64, eps: f64) -> Vec<f32> {
    if y.is_empty() {
        return Vec::new();
    }
    let p = kde_at_samples(y, silverman_bandwidth(y));
    let (pmin, pmax) = p
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let range = pmax - pmin;
    let w: Vec<f64> = p
        .iter()
        .map(|&v| {
            let pn = if range > 0.0 { (v - pmin) / range } else { 0.0 };
            (1.0 - alpha * pn).max(eps)
        })
        .collect();
    let mean = w.iter().sum::<f64>() / w.len() as f64;
    w.iter().map(|&v| (v / mean) as f32).collect()
}

/// Class weights inverse to the class frequencies, `n / (2 n_c)` (1 for an absent class).
pub fn class_weights(dynamic: &[bool]) -> [f32; 2] {
    let n = dynamic.len() as f64;
    let n1 = dynamic.iter().filter(|&&d| d).count() as f64;
    let n0 = n - n1;
    let w = |c: f64| if c > 0.0 { (n / (2.0 * c)) as f32 } else { 1.0 };
    [w(n0), w(n1)]
}

/// The paper's weighted RMSE: `sqrt(sum w (p - y)^2 / sum w)` over all points.
pub fn weighted_rmse(pred: &Tensor, target: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let se = (pred - target)?.sqr()?;
    let num = (se * weight)?.sum_all()?;
    let den = weight.sum_all()?;
    Ok((num / den)?.sqrt()?)
}

/// Class-weighted negative log-likelihood: `-sum w_t log p_t / sum w_t`, with `logp`
/// `[rows, 2]`, `target` `[rows]` (u32 class) and `row_weight` `[rows]` (the weight of each
/// row's class), as PyTorch's `nll_loss(weight=...)`.
pub fn weighted_nll(logp: &Tensor, target: &Tensor, row_weight: &Tensor) -> Result<Tensor> {
    let picked = logp.gather(&target.unsqueeze(1)?, 1)?.squeeze(1)?;
    let num = (picked * row_weight)?.sum_all()?;
    let den = row_weight.sum_all()?;
    Ok((num.neg()? / den)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn labels(n: usize) -> Vec<f32> {
        // Many stable points, few dynamic ones: the shape of real label distributions.
        (0..n)
            .map(|i| {
                let u = ((i * 7919) % 1000) as f32 / 1000.0;
                if i % 10 == 0 { 0.7 + 0.3 * u } else { 0.15 * u }
            })
            .collect()
    }

    #[test]
    fn silverman_matches_hand_computation() {
        // y = 0..9: sd = 3.0277, IQR = 4.5 -> 4.5/1.34 = 3.358; min = 3.0277.
        let y: Vec<f32> = (0..10).map(|v| v as f32).collect();
        let h = silverman_bandwidth(&y);
        let want = 0.9 * 3.027_650_354 * 10f64.powf(-0.2);
        assert!((h - want).abs() < 1e-6, "{h} vs {want}");
    }

    #[test]
    fn binned_kde_matches_exact_kde() {
        let y = labels(600);
        let h = silverman_bandwidth(&y);
        let got = kde_at_samples(&y, h);
        for (i, &v) in y.iter().enumerate().step_by(37) {
            let exact: f64 = y
                .iter()
                .map(|&u| {
                    let z = (v as f64 - u as f64) / h;
                    (-0.5 * z * z).exp()
                })
                .sum::<f64>()
                / (y.len() as f64 * h * std::f64::consts::TAU.sqrt());
            assert!(
                (got[i] - exact).abs() / exact < 0.01,
                "{} vs {exact}",
                got[i]
            );
        }
    }

    #[test]
    fn dense_weights_favour_rare_labels_and_average_one() {
        let y = labels(1000);
        let w = dense_weights(&y, 1.0, 1e-6);
        let mean: f32 = w.iter().sum::<f32>() / w.len() as f32;
        assert!((mean - 1.0).abs() < 1e-4);
        let rare: f32 = (0..1000).step_by(10).map(|i| w[i]).sum::<f32>() / 100.0;
        let common: f32 = (1..1000).filter(|i| i % 10 != 0).map(|i| w[i]).sum::<f32>() / 900.0;
        assert!(rare > 3.0 * common, "rare {rare} common {common}");
        assert!(
            dense_weights(&y, 0.0, 1e-6)
                .iter()
                .all(|&v| (v - 1.0).abs() < 1e-6)
        );
    }

    #[test]
    fn losses_match_hand_computation() -> Result<()> {
        let d = Device::Cpu;
        let p = Tensor::new(&[0.2f32, 0.9, 0.5], &d)?;
        let y = Tensor::new(&[0.0f32, 1.0, 1.0], &d)?;
        let w = Tensor::new(&[1.0f32, 2.0, 1.0], &d)?;
        let got = weighted_rmse(&p, &y, &w)?.to_scalar::<f32>()?;
        let want = ((0.04f32 + 2.0 * 0.01 + 0.25) / 4.0).sqrt();
        assert!((got - want).abs() < 1e-6);
        let logp = Tensor::new(&[[-0.1f32, -2.4], [-1.2, -0.4]], &d)?;
        let t = Tensor::new(&[0u32, 1], &d)?;
        let cw = class_weights(&[false, false, false, true]);
        assert_eq!(cw, [4.0 / 6.0, 2.0]);
        let rw = Tensor::new(&[cw[0], cw[1]], &d)?;
        let got = weighted_nll(&logp, &t, &rw)?.to_scalar::<f32>()?;
        let want = (cw[0] * 0.1 + cw[1] * 0.4) / (cw[0] + cw[1]);
        assert!((got - want).abs() < 1e-6);
        Ok(())
    }

    /// The loss gradients against finite differences.
    #[test]
    fn loss_gradients_match_finite_differences() -> Result<()> {
        let d = Device::Cpu;
        let pv = vec![0.2f32, 0.7, 0.4, 0.9];
        let y = Tensor::new(&[0.0f32, 1.0, 0.3, 0.5], &d)?;
        let w = Tensor::new(&[1.0f32, 2.0, 0.5, 1.5], &d)?;
        let p = Var::new(pv.as_slice(), &d)?;
        let g: Vec<f32> = weighted_rmse(p.as_tensor(), &y, &w)?
            .backward()?
            .get(p.as_tensor())
            .expect("grad")
            .to_vec1()?;
        let f = |v: &[f32]| -> Result<f32> {
            Ok(weighted_rmse(&Tensor::new(v, &d)?, &y, &w)?.to_scalar::<f32>()?)
        };
        let h = 1e-3f32;
        for i in 0..pv.len() {
            let (mut a, mut b) = (pv.clone(), pv.clone());
            a[i] += h;
            b[i] -= h;
            let num = (f(&a)? - f(&b)?) / (2.0 * h);
            assert!((num - g[i]).abs() < 1e-3, "{i}: {num} vs {}", g[i]);
        }
        Ok(())
    }
}
