//! Metrics after thresholding, and RMSE.

use crate::EvalError;

/// Confusion counts of "dynamic" predictions (score >= threshold) against the truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct Confusion {
    /// Dynamic, predicted dynamic.
    pub tp: u64,
    /// Stable, predicted dynamic.
    pub fp: u64,
    /// Stable, predicted stable.
    pub tn: u64,
    /// Dynamic, predicted stable.
    pub fn_: u64,
}

impl Confusion {
    /// Counts for `scores >= threshold` against `truth`.
    pub fn new(scores: &[f32], truth: &[bool], threshold: f64) -> Result<Self, EvalError> {
        if scores.len() != truth.len() {
            return Err(EvalError::LengthMismatch {
                scores: scores.len(),
                truth: truth.len(),
            });
        }
        let mut c = Confusion::default();
        for (s, t) in scores.iter().zip(truth) {
            match ((*s as f64) >= threshold, *t) {
                (true, true) => c.tp += 1,
                (true, false) => c.fp += 1,
                (false, false) => c.tn += 1,
                (false, true) => c.fn_ += 1,
            }
        }
        Ok(c)
    }

    fn ratio(a: u64, b: u64) -> f64 {
        if b == 0 {
            f64::NAN
        } else {
            a as f64 / b as f64
        }
    }

    /// IoU of the unstable (dynamic) class.
    pub fn iou_unstable(&self) -> f64 {
        Self::ratio(self.tp, self.tp + self.fp + self.fn_)
    }

    /// IoU of the stable class.
    pub fn iou_stable(&self) -> f64 {
        Self::ratio(self.tn, self.tn + self.fn_ + self.fp)
    }

    /// Mean of the two IoUs.
    pub fn miou(&self) -> f64 {
        (self.iou_stable() + self.iou_unstable()) / 2.0
    }

    /// Static accuracy of a stable-only map: the fraction of stable points it keeps.
    pub fn static_accuracy(&self) -> f64 {
        Self::ratio(self.tn, self.tn + self.fp)
    }

    /// Dynamic accuracy: the fraction of dynamic points it removes.
    pub fn dynamic_accuracy(&self) -> f64 {
        Self::ratio(self.tp, self.tp + self.fn_)
    }

    /// Associated accuracy `sqrt(SA * DA)`.
    pub fn associated_accuracy(&self) -> f64 {
        (self.static_accuracy() * self.dynamic_accuracy()).sqrt()
    }

    /// Harmonic accuracy `2 SA DA / (SA + DA)` (the DynamicMap benchmark's HA).
    pub fn harmonic_accuracy(&self) -> f64 {
        let (sa, da) = (self.static_accuracy(), self.dynamic_accuracy());
        if sa + da == 0.0 {
            0.0
        } else {
            2.0 * sa * da / (sa + da)
        }
    }
}

/// Root mean square error of `pred` against `target`.
pub fn rmse(pred: &[f32], target: &[f32]) -> Result<f64, EvalError> {
    if pred.len() != target.len() {
        return Err(EvalError::LengthMismatch {
            scores: pred.len(),
            truth: target.len(),
        });
    }
    if pred.is_empty() {
        return Ok(f64::NAN);
    }
    let sum: f64 = pred
        .iter()
        .zip(target)
        .map(|(p, t)| (*p as f64 - *t as f64).powi(2))
        .sum();
    Ok((sum / pred.len() as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_ious() {
        // scores >= 0.5 predicted dynamic.
        let scores = [0.9, 0.6, 0.4, 0.2, 0.7, 0.1];
        let truth = [true, true, true, false, false, false];
        let c = Confusion::new(&scores, &truth, 0.5).unwrap();
        assert_eq!(
            c,
            Confusion {
                tp: 2,
                fp: 1,
                tn: 2,
                fn_: 1
            }
        );
        assert!((c.iou_unstable() - 0.5).abs() < 1e-12);
        assert!((c.iou_stable() - 0.5).abs() < 1e-12);
        assert!((c.miou() - 0.5).abs() < 1e-12);
        assert!((c.static_accuracy() - 2.0 / 3.0).abs() < 1e-12);
        assert!((c.dynamic_accuracy() - 2.0 / 3.0).abs() < 1e-12);
        assert!((c.associated_accuracy() - 2.0 / 3.0).abs() < 1e-12);
        assert!((c.harmonic_accuracy() - 2.0 / 3.0).abs() < 1e-12);
        // SA 3/4, DA 1/2: AA sqrt(3/8), HA 2 * 3/8 / (5/4) = 0.6.
        let c = Confusion {
            tp: 1,
            fn_: 1,
            tn: 3,
            fp: 1,
        };
        assert!((c.associated_accuracy() - 0.375f64.sqrt()).abs() < 1e-12);
        assert!((c.harmonic_accuracy() - 0.6).abs() < 1e-12);
    }

    #[test]
    fn rmse_by_hand() {
        assert!((rmse(&[1.0, 0.0], &[0.0, 0.0]).unwrap() - (0.5f64).sqrt()).abs() < 1e-12);
        assert!(rmse(&[1.0], &[]).is_err());
    }
}
