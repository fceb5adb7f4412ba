//! Pairing the points of two files (truth and prediction) by nearest neighbour.

use lts_core::KdTree;
use rayon::prelude::*;

use crate::EvalError;

/// For every `query` point, the index of the nearest `reference` point when it lies within
/// `max_m`, else `None` (counted and reported as unmatched by the caller).
pub fn match_nearest(
    reference: &[[f64; 3]],
    query: &[[f64; 3]],
    max_m: f64,
) -> Result<Vec<Option<usize>>, EvalError> {
    if reference.is_empty() {
        return Err(EvalError::NoTruth);
    }
    // Centre on the reference's first point so that UTM-sized coordinates stay precise.
    let o = reference[0];
    let centred: Vec<[f64; 3]> = reference
        .iter()
        .map(|p| [p[0] - o[0], p[1] - o[1], p[2] - o[2]])
        .collect();
    let tree = KdTree::<f64>::new(&centred).map_err(|_| EvalError::NoTruth)?;
    let max2 = max_m * max_m;
    Ok(query
        .par_iter()
        .map(|q| {
            let c = [q[0] - o[0], q[1] - o[1], q[2] - o[2]];
            let (item, d2) = tree.nearest(&c);
            (d2 <= max2).then_some(item)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_within_the_limit_and_equals_brute_force() {
        let reference: Vec<[f64; 3]> = (0..200)
            .map(|i| [i as f64 * 0.1 + 500_000.0, (i % 7) as f64, 0.0])
            .collect();
        let query: Vec<[f64; 3]> = (0..300)
            .map(|i| [i as f64 * 0.07 + 500_000.0, (i % 5) as f64 * 1.3, 0.01])
            .collect();
        let m = match_nearest(&reference, &query, 0.5).unwrap();
        for (q, got) in query.iter().zip(&m) {
            let (best, d2) = reference
                .iter()
                .enumerate()
                .map(|(i, r)| (i, (0..3).map(|k| (r[k] - q[k]).powi(2)).sum::<f64>()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            if d2 <= 0.25 {
                let g = got.expect("matched");
                let dg: f64 = (0..3).map(|k| (reference[g][k] - q[k]).powi(2)).sum();
                assert!(
                    (dg - d2).abs() < 1e-9,
                    "nearest {best} at {d2}, got {g} at {dg}"
                );
            } else {
                assert!(got.is_none());
            }
        }
        assert!(match_nearest(&[], &query, 1.0).is_err());
    }
}
