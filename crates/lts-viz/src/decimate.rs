//! Deterministic decimation for the viewer.
//!
//! A layer of `n` points sent with a budget of `m < n` keeps the points at indices
//! `floor(j * n / m)` for `j = 0..m`: exactly `m` points, evenly spread over the stored order. The
//! lake stores points sorted tile by tile in Morton order, so an even spread over that order is an
//! even spread over the area, and the same input always keeps the same points (two sessions or two
//! runs decimate alike). With no budget, or `n <= m`, every point is kept.

/// The kept indices of `n` points under a budget of `max` (None: all).
pub fn indices(n: usize, max: Option<usize>) -> Vec<usize> {
    match max {
        Some(m) if m < n => (0..m)
            .map(|j| ((j as u128 * n as u128) / m as u128) as usize)
            .collect(),
        _ => (0..n).collect(),
    }
}

/// The number of points [`indices`] keeps.
pub fn kept_count(n: usize, max: Option<usize>) -> usize {
    match max {
        Some(m) if m < n => m,
        _ => n,
    }
}

/// The elements of `v` at [`indices`]`(v.len(), max)`.
pub fn select<T: Copy>(v: &[T], idx: &[usize]) -> Vec<T> {
    idx.iter().map(|&i| v[i]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_exactly_the_budget_evenly() {
        let idx = indices(10, Some(4));
        assert_eq!(idx, vec![0, 2, 5, 7]);
        assert_eq!(kept_count(10, Some(4)), 4);
        let idx = indices(1_000_003, Some(500_000));
        assert_eq!(idx.len(), 500_000);
        assert!(idx.windows(2).all(|w| w[0] < w[1]));
        assert!(*idx.last().unwrap() < 1_000_003);
        // Gaps are 2 or 3: even.
        assert!(idx.windows(2).all(|w| (2..=3).contains(&(w[1] - w[0]))));
    }

    #[test]
    fn keeps_everything_under_the_budget_or_without_one() {
        assert_eq!(indices(3, Some(5)), vec![0, 1, 2]);
        assert_eq!(indices(3, None), vec![0, 1, 2]);
        assert_eq!(indices(0, Some(0)), Vec::<usize>::new());
        assert_eq!(indices(5, Some(0)), Vec::<usize>::new());
    }

    #[test]
    fn is_deterministic() {
        assert_eq!(indices(12345, Some(100)), indices(12345, Some(100)));
    }
}
