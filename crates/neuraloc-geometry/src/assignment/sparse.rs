//! Exact sparse assignment: successive shortest augmenting paths (Jonker-Volgenant style
//! Dijkstra with column potentials) over the candidate graph only.
//!
//! Each row gets a private "unmatched" column of cost 0, so the maximum-weight matching with
//! optional rows becomes an assignment of every row. A search starts at one free row, explores
//! only the rows and columns reachable through candidates (so it never leaves the row's
//! connected component), and stops at the first free column popped from the heap; bookkeeping
//! is reset through a list of touched columns, so an augmentation costs what it explores, not
//! the problem size.

use super::{usable, AssignmentError, Matching};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

const NONE: usize = usize::MAX;

/// Maximum-weight matching on candidate pairs `(row, col, score)` of a `rows x cols` problem.
/// Duplicate pairs keep their best score.
pub fn max_weight_matching_sparse(
    rows: usize,
    cols: usize,
    candidates: &[(usize, usize, f64)],
    min_score: f64,
) -> Result<Matching, AssignmentError> {
    if min_score.is_nan() {
        return Err(AssignmentError::BadMinScore);
    }
    for &(row, col, s) in candidates {
        if row >= rows || col >= cols {
            return Err(AssignmentError::OutOfRange {
                row,
                col,
                rows,
                cols,
            });
        }
        if s.is_nan() || s == f64::INFINITY {
            return Err(AssignmentError::NonFinite { row, col });
        }
    }
    // CSR adjacency by row, usable candidates only.
    let mut start = vec![0usize; rows + 1];
    for &(r, _, s) in candidates {
        if usable(s, min_score) {
            start[r + 1] += 1;
        }
    }
    for r in 0..rows {
        start[r + 1] += start[r];
    }
    let mut fill = start.clone();
    let mut adj_col = vec![0usize; start[rows]];
    let mut adj_cost = vec![0.0f64; start[rows]];
    for &(r, c, s) in candidates {
        if usable(s, min_score) {
            adj_col[fill[r]] = c;
            adj_cost[fill[r]] = -s;
            fill[r] += 1;
        }
    }
    dedup_rows(&mut start, &mut adj_col, &mut adj_cost);

    let mut solver = Solver::new(rows, cols);
    for r in 0..rows {
        if start[r] < start[r + 1] {
            solver.augment(r, &start, &adj_col, &adj_cost);
        }
    }
    let row_to_col: Vec<Option<usize>> = solver
        .row_col
        .iter()
        .map(|&c| (c != NONE && c < cols).then_some(c))
        .collect();
    // Scores of the chosen pairs, from the (deduplicated) adjacency.
    let score = |r: usize, c: usize| {
        (start[r]..start[r + 1])
            .find(|&k| adj_col[k] == c)
            .map(|k| -adj_cost[k])
            .unwrap_or(f64::NAN)
    };
    Ok(Matching::from_rows(&row_to_col, score))
}

/// Removes duplicate columns within each row, keeping the lowest cost (best score).
fn dedup_rows(start: &mut [usize], adj_col: &mut Vec<usize>, adj_cost: &mut Vec<f64>) {
    let rows = start.len() - 1;
    let mut out = 0;
    let mut scratch: Vec<(usize, f64)> = Vec::new();
    let mut new_start = vec![0usize; rows + 1];
    for r in 0..rows {
        scratch.clear();
        scratch.extend((start[r]..start[r + 1]).map(|k| (adj_col[k], adj_cost[k])));
        scratch.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        scratch.dedup_by_key(|e| e.0);
        for &(c, v) in &scratch {
            adj_col[out] = c;
            adj_cost[out] = v;
            out += 1;
        }
        new_start[r + 1] = out;
    }
    adj_col.truncate(out);
    adj_cost.truncate(out);
    start.copy_from_slice(&new_start);
}

/// Heap entry: distance and column node, smallest distance first.
#[derive(Clone, Copy, PartialEq)]
struct Entry(f64, usize);
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Entry {
    fn cmp(&self, other: &Self) -> Ordering {
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}

/// Column nodes: real columns `0..cols`, then the private unmatched column of row r at
/// `cols + r`.
struct Solver {
    cols: usize,
    v: Vec<f64>,
    col_row: Vec<usize>,
    row_col: Vec<usize>,
    dist: Vec<f64>,
    pred: Vec<usize>,
    scanned: Vec<bool>,
    touched: Vec<usize>,
    finalised: Vec<usize>,
    heap: BinaryHeap<Entry>,
}

impl Solver {
    fn new(rows: usize, cols: usize) -> Self {
        let nodes = rows + cols;
        Self {
            cols,
            v: vec![0.0; nodes],
            col_row: vec![NONE; nodes],
            row_col: vec![NONE; rows],
            dist: vec![f64::INFINITY; nodes],
            pred: vec![NONE; nodes],
            scanned: vec![false; nodes],
            touched: Vec::new(),
            finalised: Vec::new(),
            heap: BinaryHeap::new(),
        }
    }

    #[inline]
    fn relax(&mut self, col: usize, d: f64, from_row: usize) {
        if d < self.dist[col] {
            if self.dist[col] == f64::INFINITY {
                self.touched.push(col);
            }
            self.dist[col] = d;
            self.pred[col] = from_row;
            self.heap.push(Entry(d, col));
        }
    }

    /// Relaxes the edges of `row`, whose reduced distance so far is `base` (distance of the
    /// column it holds minus that column's reduced cost, i.e. its row potential offset).
    fn expand(
        &mut self,
        row: usize,
        base: f64,
        start: &[usize],
        adj_col: &[usize],
        adj_cost: &[f64],
    ) {
        for k in start[row]..start[row + 1] {
            let c = adj_col[k];
            if !self.scanned[c] {
                let d = base + adj_cost[k] - self.v[c];
                self.relax(c, d, row);
            }
        }
        let dummy = self.cols + row;
        if !self.scanned[dummy] {
            let d = base - self.v[dummy];
            self.relax(dummy, d, row);
        }
    }

    fn augment(&mut self, root: usize, start: &[usize], adj_col: &[usize], adj_cost: &[f64]) {
        self.heap.clear();
        self.expand(root, 0.0, start, adj_col, adj_cost);
        let mut sink = NONE;
        let mut mu = 0.0;
        while let Some(Entry(d, c)) = self.heap.pop() {
            if self.scanned[c] || d > self.dist[c] {
                continue;
            }
            if self.col_row[c] == NONE {
                sink = c;
                mu = d;
                break;
            }
            self.scanned[c] = true;
            self.finalised.push(c);
            let i = self.col_row[c];
            // Edge cost of the matched pair (i, c), reduced: zero by the dual invariant, so the
            // row's base is d minus the pair's cost plus the column potential.
            let held = if c >= self.cols {
                0.0
            } else {
                (start[i]..start[i + 1])
                    .find(|&k| adj_col[k] == c)
                    .map(|k| adj_cost[k])
                    .unwrap_or(0.0)
            };
            let base = d - (held - self.v[c]);
            self.expand(i, base, start, adj_col, adj_cost);
        }
        // A root always reaches at least its own unmatched column, which is free until used.
        debug_assert!(sink != NONE);
        if sink == NONE {
            self.reset();
            return;
        }
        // Dual update keeps reduced costs non-negative and zero on the new matching.
        for &c in &self.finalised {
            self.v[c] += self.dist[c] - mu;
        }
        // Flip the path.
        let mut c = sink;
        loop {
            let i = self.pred[c];
            let prev = self.row_col[i];
            self.row_col[i] = c;
            self.col_row[c] = i;
            if i == root {
                break;
            }
            c = prev;
        }
        self.reset();
    }

    fn reset(&mut self) {
        for &c in &self.touched {
            self.dist[c] = f64::INFINITY;
            self.pred[c] = NONE;
            self.scanned[c] = false;
        }
        self.touched.clear();
        self.finalised.clear();
    }
}
