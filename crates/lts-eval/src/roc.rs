//! ROC curve, ROC AUC and the G-mean-optimal threshold.

use crate::EvalError;

/// One point of a ROC curve: predicting "dynamic" for every score `>= threshold`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RocPoint {
    /// Score threshold (`+inf` for the first point, where nothing is predicted dynamic).
    pub threshold: f64,
    /// False positive rate.
    pub fpr: f64,
    /// True positive rate.
    pub tpr: f64,
}

/// A ROC curve: one point per distinct score, from (0, 0) to (1, 1).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RocCurve {
    /// Points in order of decreasing threshold.
    pub points: Vec<RocPoint>,
    /// Dynamic points in the truth.
    pub positives: usize,
    /// Stable points in the truth.
    pub negatives: usize,
}

impl RocCurve {
    /// The curve of `scores` against `truth` (true = dynamic). Tied scores form one step, so
    /// the area counts a tied (positive, negative) pair as one half, as the Mann-Whitney
    /// statistic does.
    pub fn new(scores: &[f32], truth: &[bool]) -> Result<Self, EvalError> {
        if scores.len() != truth.len() {
            return Err(EvalError::LengthMismatch {
                scores: scores.len(),
                truth: truth.len(),
            });
        }
        if let Some(index) = scores.iter().position(|s| s.is_nan()) {
            return Err(EvalError::NaN { index });
        }
        let positives = truth.iter().filter(|t| **t).count();
        let negatives = truth.len() - positives;
        if positives == 0 || negatives == 0 {
            return Err(EvalError::OneClass {
                positives,
                negatives,
            });
        }
        let mut order: Vec<usize> = (0..scores.len()).collect();
        order.sort_unstable_by(|&a, &b| scores[b].total_cmp(&scores[a]));
        let mut points = vec![RocPoint {
            threshold: f64::INFINITY,
            fpr: 0.0,
            tpr: 0.0,
        }];
        let (mut tp, mut fp) = (0usize, 0usize);
        let mut i = 0;
        while i < order.len() {
            let s = scores[order[i]];
            while i < order.len() && scores[order[i]] == s {
                if truth[order[i]] {
                    tp += 1;
                } else {
                    fp += 1;
                }
                i += 1;
            }
            points.push(RocPoint {
                threshold: s as f64,
                fpr: fp as f64 / negatives as f64,
                tpr: tp as f64 / positives as f64,
            });
        }
        Ok(Self {
            points,
            positives,
            negatives,
        })
    }

    /// Area under the curve (trapezoids, exact for ties).
    pub fn auc(&self) -> f64 {
        self.points
            .windows(2)
            .map(|w| (w[1].fpr - w[0].fpr) * (w[1].tpr + w[0].tpr) / 2.0)
            .sum()
    }

    /// The point that maximises the G-mean `sqrt(TPR * (1 - FPR))`; its threshold is the one to
    /// use (first such point, i.e. the highest threshold, on ties).
    pub fn gmean_optimal(&self) -> RocPoint {
        let g = |p: &RocPoint| (p.tpr * (1.0 - p.fpr)).sqrt();
        let mut best = self.points[0];
        for p in &self.points[1..] {
            if g(p) > g(&best) {
                best = *p;
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_auc_with_ties() {
        // Positives at 0.9, 0.5; negatives at 0.5, 0.1.
        // Pairs: (0.9 > 0.5) 1, (0.9 > 0.1) 1, (0.5 = 0.5) 1/2, (0.5 > 0.1) 1 => 3.5 / 4.
        let c = RocCurve::new(&[0.9, 0.5, 0.5, 0.1], &[true, true, false, false]).unwrap();
        assert!((c.auc() - 0.875).abs() < 1e-12);
        assert_eq!(c.points.len(), 4);
        assert_eq!(c.points[2].fpr, 0.5);
        assert_eq!(c.points[2].tpr, 1.0);
    }

    #[test]
    fn perfect_and_inverted() {
        let t = [true, true, false, false];
        assert_eq!(RocCurve::new(&[0.9, 0.8, 0.2, 0.1], &t).unwrap().auc(), 1.0);
        assert_eq!(RocCurve::new(&[0.1, 0.2, 0.8, 0.9], &t).unwrap().auc(), 0.0);
        assert_eq!(RocCurve::new(&[0.5; 4], &t).unwrap().auc(), 0.5);
    }

    #[test]
    fn gmean_threshold_separates_perfectly_separable_scores() {
        let c = RocCurve::new(&[0.9, 0.8, 0.2, 0.1], &[true, true, false, false]).unwrap();
        let best = c.gmean_optimal();
        assert_eq!(best.threshold, 0.8f32 as f64);
        assert_eq!((best.fpr, best.tpr), (0.0, 1.0));
    }

    #[test]
    fn auc_equals_the_pair_count_on_pseudo_random_data() {
        let mut s = 12345u64;
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            (s >> 40) as u32
        };
        let n = 400;
        let truth: Vec<bool> = (0..n).map(|_| next() % 3 == 0).collect();
        // Coarse scores so that there are many ties.
        let scores: Vec<f32> = truth
            .iter()
            .map(|t| ((next() % 10) as f32 + if *t { 3.0 } else { 0.0 }) / 13.0)
            .collect();
        let mut pairs = 0.0;
        let (mut np, mut nn) = (0.0, 0.0);
        for i in 0..n {
            if truth[i] {
                np += 1.0;
            } else {
                nn += 1.0;
            }
            for j in 0..n {
                if truth[i] && !truth[j] {
                    pairs += if scores[i] > scores[j] {
                        1.0
                    } else if scores[i] == scores[j] {
                        0.5
                    } else {
                        0.0
                    };
                }
            }
        }
        let c = RocCurve::new(&scores, &truth).unwrap();
        assert!((c.auc() - pairs / (np * nn)).abs() < 1e-12);
    }

    #[test]
    fn refuses_bad_input() {
        assert!(matches!(
            RocCurve::new(&[0.1], &[true, false]),
            Err(EvalError::LengthMismatch { .. })
        ));
        assert!(matches!(
            RocCurve::new(&[0.1, 0.2], &[true, true]),
            Err(EvalError::OneClass { .. })
        ));
        assert!(matches!(
            RocCurve::new(&[f32::NAN, 0.2], &[true, false]),
            Err(EvalError::NaN { index: 0 })
        ));
    }
}
