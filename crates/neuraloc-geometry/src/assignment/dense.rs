//! Exact dense assignment: the Hungarian method with shortest augmenting paths and dual
//! potentials (Kuhn-Munkres in the Jonker-Volgenant form), O(rows^2 cols) for rows <= cols
//! (the matrix is transposed otherwise).
//!
//! Maximum weight with optional rows becomes a plain rectangular assignment by giving every
//! unusable pair cost 0: a row "assigned" at cost 0 is unmatched, and such an assignment never
//! blocks a usable pair because cost-0 entries are interchangeable.

use super::{usable, AssignmentError, Matching};

/// Maximum-weight matching on a row-major `rows x cols` score matrix; see the module doc of
/// [`super`] for the exact problem.
pub fn max_weight_matching_dense(
    scores: &[f64],
    rows: usize,
    cols: usize,
    min_score: f64,
) -> Result<Matching, AssignmentError> {
    if min_score.is_nan() {
        return Err(AssignmentError::BadMinScore);
    }
    if scores.len() != rows * cols {
        return Err(AssignmentError::Shape {
            rows,
            cols,
            len: scores.len(),
        });
    }
    if let Some(k) = scores
        .iter()
        .position(|v| v.is_nan() || *v == f64::INFINITY)
    {
        return Err(AssignmentError::NonFinite {
            row: k / cols,
            col: k % cols,
        });
    }
    if rows == 0 || cols == 0 {
        return Ok(Matching {
            pairs: Vec::new(),
            total: 0.0,
        });
    }
    let transpose = rows > cols;
    let (m, n) = if transpose {
        (cols, rows)
    } else {
        (rows, cols)
    };
    let cost: Vec<f64> = (0..m * n)
        .map(|k| {
            let (i, j) = (k / n, k % n);
            let s = if transpose {
                scores[j * cols + i]
            } else {
                scores[i * cols + j]
            };
            if usable(s, min_score) {
                -s
            } else {
                0.0
            }
        })
        .collect();
    let assigned = hungarian(&cost, m, n);
    let mut row_to_col = vec![None; rows];
    for (i, j) in assigned.into_iter().enumerate() {
        if cost[i * n + j] < 0.0 {
            let (r, c) = if transpose { (j, i) } else { (i, j) };
            row_to_col[r] = Some(c);
        }
    }
    Ok(Matching::from_rows(&row_to_col, |r, c| {
        scores[r * cols + c]
    }))
}

/// Minimum-cost assignment of every row of an `m x n` cost matrix (m <= n) to distinct columns.
/// Returns the column of each row.
fn hungarian(cost: &[f64], m: usize, n: usize) -> Vec<usize> {
    // 1-based with a virtual column 0 that holds the row being inserted.
    let mut u = vec![0.0f64; m + 1];
    let mut v = vec![0.0f64; n + 1];
    let mut col_row = vec![0usize; n + 1];
    let mut way = vec![0usize; n + 1];
    let mut minv = vec![f64::INFINITY; n + 1];
    let mut used = vec![false; n + 1];
    for i in 1..=m {
        col_row[0] = i;
        let mut j0 = 0usize;
        minv.iter_mut().for_each(|x| *x = f64::INFINITY);
        used.iter_mut().for_each(|x| *x = false);
        loop {
            used[j0] = true;
            let i0 = col_row[j0];
            let row = &cost[(i0 - 1) * n..i0 * n];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=n {
                if used[j] {
                    continue;
                }
                let cur = row[j - 1] - u[i0] - v[j];
                if cur < minv[j] {
                    minv[j] = cur;
                    way[j] = j0;
                }
                if minv[j] < delta {
                    delta = minv[j];
                    j1 = j;
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[col_row[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if col_row[j0] == 0 {
                break;
            }
        }
        // Flip the augmenting path.
        loop {
            let j1 = way[j0];
            col_row[j0] = col_row[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![0usize; m];
    for j in 1..=n {
        if col_row[j] != 0 {
            out[col_row[j] - 1] = j - 1;
        }
    }
    out
}
