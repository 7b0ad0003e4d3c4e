//! Maximum-weight bipartite matching with a minimum score, as localization needs it to pick
//! one-to-one 2D-3D matches: a dense exact solver for a full score matrix ([`dense`]) and a
//! sparse exact solver for candidate lists ([`sparse`]), the fast path.
//!
//! Problem solved by both: among the pairs (row, col) with `score >= min_score`, choose a set
//! in which every row and every column appears at most once, maximising the sum of the scores.
//! Rows may stay unmatched, so a pair with a score <= 0 never helps and is never returned.
//!
//! Why our own: `lsap` (crates.io, scipy's JV) is dense only (57 ms at 1000 x 1000 on the
//! development machine) and solves the plain assignment problem, without the
//! minimum score or optional rows; the sparse case (a few candidates per keypoint) wants a
//! solver whose cost follows the number of candidates, not rows x columns.

pub mod dense;
pub mod sparse;

pub use dense::max_weight_matching_dense;
pub use sparse::max_weight_matching_sparse;

/// A matching: `pairs` sorted by row, each with its score.
#[derive(Debug, Clone, PartialEq)]
pub struct Matching {
    pub pairs: Vec<(usize, usize, f64)>,
    pub total: f64,
}

impl Matching {
    fn from_rows(row_to_col: &[Option<usize>], score: impl Fn(usize, usize) -> f64) -> Self {
        let pairs: Vec<(usize, usize, f64)> = row_to_col
            .iter()
            .enumerate()
            .filter_map(|(r, c)| c.map(|c| (r, c, score(r, c))))
            .collect();
        let total = pairs.iter().map(|p| p.2).sum();
        Self { pairs, total }
    }
}

/// Why an assignment problem is malformed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AssignmentError {
    #[error("score matrix has {len} entries, expected {rows} x {cols}")]
    Shape {
        rows: usize,
        cols: usize,
        len: usize,
    },
    #[error("score at row {row}, column {col} is NaN or +INF")]
    NonFinite { row: usize, col: usize },
    #[error("candidate ({row}, {col}) is outside a {rows} x {cols} problem")]
    OutOfRange {
        row: usize,
        col: usize,
        rows: usize,
        cols: usize,
    },
    #[error("min_score must not be NaN")]
    BadMinScore,
}

/// Whether a score may be used: at least `min_score` and positive (see the module doc).
/// -INF is allowed and simply never usable.
#[inline]
fn usable(score: f64, min_score: f64) -> bool {
    score >= min_score && score > 0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Best total over all partial matchings, by exhaustive search.
    fn brute_force(s: &[f64], rows: usize, cols: usize, min: f64) -> f64 {
        fn go(
            r: usize,
            used: &mut Vec<bool>,
            s: &[f64],
            rows: usize,
            cols: usize,
            min: f64,
        ) -> f64 {
            if r == rows {
                return 0.0;
            }
            let mut best = go(r + 1, used, s, rows, cols, min);
            for c in 0..cols {
                let v = s[r * cols + c];
                if !used[c] && usable(v, min) {
                    used[c] = true;
                    best = best.max(v + go(r + 1, used, s, rows, cols, min));
                    used[c] = false;
                }
            }
            best
        }
        go(0, &mut vec![false; cols], s, rows, cols, min)
    }

    fn check_valid(m: &Matching, s: &[f64], cols: usize, min: f64) {
        let mut seen_r = std::collections::HashSet::new();
        let mut seen_c = std::collections::HashSet::new();
        for &(r, c, v) in &m.pairs {
            assert!(
                seen_r.insert(r) && seen_c.insert(c),
                "row or column used twice"
            );
            assert_eq!(v, s[r * cols + c]);
            assert!(usable(v, min));
        }
    }

    #[test]
    fn dense_equals_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for trial in 0..400 {
            let rows = rng.gen_range(1..6);
            let cols = rng.gen_range(1..6);
            let min = [f64::NEG_INFINITY, 0.3, 0.6][trial % 3];
            let s: Vec<f64> = (0..rows * cols)
                .map(|_| {
                    if rng.gen_bool(0.1) {
                        f64::NEG_INFINITY
                    } else {
                        rng.gen_range(-0.5..1.0)
                    }
                })
                .collect();
            let m = max_weight_matching_dense(&s, rows, cols, min).unwrap();
            check_valid(&m, &s, cols, min);
            let want = brute_force(&s, rows, cols, min);
            assert!(
                (m.total - want).abs() < 1e-9,
                "trial {trial}: {} vs {want}",
                m.total
            );
        }
    }

    #[test]
    fn sparse_equals_dense() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        for trial in 0..300 {
            let rows = rng.gen_range(1..40);
            let cols = rng.gen_range(1..40);
            let per_row = rng.gen_range(1..6);
            let min = [0.0, 0.4][trial % 2];
            let cands =
                crate::synthetic::sparse_assignment_problem(rows, cols, per_row, trial as u64);
            let mut dense = vec![f64::NEG_INFINITY; rows * cols];
            for &(r, c, v) in &cands {
                dense[r * cols + c] = v;
            }
            let d = max_weight_matching_dense(&dense, rows, cols, min).unwrap();
            let sp = max_weight_matching_sparse(rows, cols, &cands, min).unwrap();
            check_valid(&sp, &dense, cols, min);
            assert!(
                (d.total - sp.total).abs() < 1e-9,
                "trial {trial}: dense {} sparse {}",
                d.total,
                sp.total
            );
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(matches!(
            max_weight_matching_dense(&[1.0, 2.0, 3.0], 2, 2, 0.0),
            Err(AssignmentError::Shape { .. })
        ));
        assert_eq!(
            max_weight_matching_dense(&[1.0, f64::NAN], 1, 2, 0.0),
            Err(AssignmentError::NonFinite { row: 0, col: 1 })
        );
        assert_eq!(
            max_weight_matching_dense(&[1.0], 1, 1, f64::NAN),
            Err(AssignmentError::BadMinScore)
        );
        assert!(matches!(
            max_weight_matching_sparse(2, 2, &[(0, 2, 1.0)], 0.0),
            Err(AssignmentError::OutOfRange { .. })
        ));
        assert!(matches!(
            max_weight_matching_sparse(2, 2, &[(0, 1, f64::INFINITY)], 0.0),
            Err(AssignmentError::NonFinite { .. })
        ));
        let empty = max_weight_matching_sparse(0, 0, &[], 0.0).unwrap();
        assert!(empty.pairs.is_empty());
        let empty = max_weight_matching_dense(&[], 0, 3, 0.0).unwrap();
        assert!(empty.pairs.is_empty());
    }

    #[test]
    fn duplicate_candidates_keep_the_best_score() {
        let m = max_weight_matching_sparse(1, 1, &[(0, 0, 0.2), (0, 0, 0.7)], 0.0).unwrap();
        assert_eq!(m.pairs, vec![(0, 0, 0.7)]);
    }
}
