//! The matching graph between query keypoints (rows) and candidate 3D points (columns):
//! e_ij = cos(g2D_i, g3D_j) + alpha cos(f2D_i, f3D_j), pairs with a context cosine below the
//! threshold dropped, kept as a sparse list of the best few edges per keypoint for the
//! assignment solver.
//!
//! This is a hot loop (thousands of keypoints against thousands of candidates per query).
//! Descriptor cosines come per block of rows from [`super::scores`] (the candidates packed once
//! per graph, rayon over blocks, one scratch block per thread), with each row's maximum per
//! panel of 16 candidates; each row keeps a shortlist of its best columns by descriptor (the
//! panels whose maximum cannot reach it are skipped); the 256-d context cosine is computed
//! only on that shortlist, so the dense context product (4x the descriptor one) never
//! happens. All inputs are L2-normalised row-major f32 slices, so dot products are cosines.
//!
//! The shortlist is measured, not only cheaper: on the redkitchen quick split (50 queries, a
//! 1,500-iteration VLAD map, 2026-12-14, under heavy machine load) the default 16 gave
//! 3.61 cm / 1.07 deg, recall (5 cm, 5 deg) 68 %; a shortlist of 128, 4.05 cm / 1.09 deg, 68 %;
//! the exact e_ij over every candidate pair (`graph.shortlist` above the candidate count),
//! 4.21 cm / 1.17 deg, 64 %, with the graph stage about 60x slower (14.8 s against 0.24 s per
//! query). Far down a keypoint's descriptor ranking the context term (smooth, stride 16) only
//! adds pairs that agree in region but not in point, and they compete in the assignment.

use super::config::GraphConfig;
use super::scores::{dot, score_block, Panels, PANEL};
use rayon::prelude::*;

/// Rows of keypoints scored and shortlisted together: two register tiles of
/// [`super::scores`]. The block's scores (216 KB against 4,500 candidates) are still in L2 when
/// its shortlists read them; a block of 256 rows (4.6 MB of scores) was read back from memory,
/// and 48 rows already time slower than 6 to 24, which time alike (`neuraloc bench graph`).
const BLOCK_ROWS: usize = 12;

thread_local! {
    /// A worker thread's block of scores and panel maxima, kept from query to query:
    /// allocated anew, a block of a few MB was mapped, faulted in and zeroed per block and
    /// query (the localizing commands give such blocks back to the system at once, see
    /// `neuraloc_util::process::return_large_frees_promptly`).
    static SCORES: std::cell::Cell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::Cell::new((Vec::new(), Vec::new())) };
    /// The packed candidates' storage of the graphs built on this thread, kept likewise.
    static PANELS: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// Drops the calling thread's kept score block and packed candidates (see `SCORES`).
pub(super) fn release_spare_buffers() {
    SCORES.take();
    PANELS.take();
}

/// Bytes the calling thread's kept score block and packed candidates hold.
#[cfg(test)]
pub(super) fn spare_buffer_bytes() -> usize {
    let (sims, maxima) = SCORES.take();
    let panels = PANELS.take();
    let bytes = (sims.capacity() + maxima.capacity() + panels.capacity()) * size_of::<f32>();
    SCORES.set((sims, maxima));
    PANELS.set(panels);
    bytes
}

/// Why a graph could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    #[error("{what}: {len} values is not a whole number of {dim}-d rows")]
    Shape {
        what: &'static str,
        len: usize,
        dim: usize,
    },
    #[error("descriptor dimensions differ: query {query}, map {map}")]
    DescriptorDim { query: usize, map: usize },
    #[error("context dimensions differ: query {query}, map {map}")]
    ContextDim { query: usize, map: usize },
    #[error("{what} holds a NaN or infinite value")]
    NonFinite { what: &'static str },
}

/// Row-major features of one side of the graph.
#[derive(Debug, Clone, Copy)]
pub struct Side<'a> {
    /// [rows, desc_dim], L2-normalised.
    pub desc: &'a [f32],
    pub desc_dim: usize,
    /// [rows, ctx_dim], L2-normalised; may be empty (ctx_dim 0) when the context is not used.
    pub ctx: &'a [f32],
    pub ctx_dim: usize,
}

impl Side<'_> {
    fn rows(&self, what: &'static str) -> Result<usize, GraphError> {
        if self.desc_dim == 0 || !self.desc.len().is_multiple_of(self.desc_dim) {
            return Err(GraphError::Shape {
                what,
                len: self.desc.len(),
                dim: self.desc_dim,
            });
        }
        let rows = self.desc.len() / self.desc_dim;
        if self.ctx_dim > 0 && self.ctx.len() != rows * self.ctx_dim {
            return Err(GraphError::Shape {
                what,
                len: self.ctx.len(),
                dim: self.ctx_dim,
            });
        }
        if !all_finite(self.desc) || !all_finite(self.ctx) {
            return Err(GraphError::NonFinite { what });
        }
        Ok(rows)
    }
}

/// The graph in compressed sparse rows; within a row, edges are sorted by descending score.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SparseGraph {
    pub rows: usize,
    pub cols: usize,
    /// Row i's edges are `row_ptr[i]..row_ptr[i + 1]`.
    pub row_ptr: Vec<usize>,
    pub col: Vec<u32>,
    pub score: Vec<f32>,
}

impl SparseGraph {
    pub fn edges(&self) -> usize {
        self.col.len()
    }

    /// The edges of row `i` as (column, score).
    pub fn row(&self, i: usize) -> impl Iterator<Item = (usize, f32)> + '_ {
        let r = self.row_ptr[i]..self.row_ptr[i + 1];
        self.col[r.clone()]
            .iter()
            .zip(&self.score[r])
            .map(|(&c, &s)| (c as usize, s))
    }

    /// Nearest neighbour: every row with an edge takes its best one (columns may repeat).
    pub fn nearest_neighbour(&self) -> Vec<(usize, usize, f32)> {
        (0..self.rows)
            .filter_map(|i| self.row(i).next().map(|(j, s)| (i, j, s)))
            .collect()
    }
}

/// Builds the graph. With `cfg.use_context` false the score is the descriptor cosine alone;
/// with `cfg.context_filter` false no pair is dropped for its context.
pub fn build_graph(
    query: Side<'_>,
    map: Side<'_>,
    cfg: &GraphConfig,
) -> Result<SparseGraph, GraphError> {
    let m = query.rows("query features")?;
    let n = map.rows("candidate features")?;
    if query.desc_dim != map.desc_dim {
        return Err(GraphError::DescriptorDim {
            query: query.desc_dim,
            map: map.desc_dim,
        });
    }
    let needs_ctx = cfg.use_context || cfg.context_filter;
    if needs_ctx && (query.ctx_dim != map.ctx_dim || query.ctx_dim == 0) {
        return Err(GraphError::ContextDim {
            query: query.ctx_dim,
            map: map.ctx_dim,
        });
    }
    let mut g = SparseGraph {
        rows: m,
        cols: n,
        row_ptr: vec![0; m + 1],
        ..Default::default()
    };
    if m == 0 || n == 0 {
        return Ok(g);
    }
    g.row_ptr = Vec::with_capacity(m + 1);
    g.row_ptr.push(0);
    let shortlist = cfg.shortlist.max(cfg.edges_per_keypoint).min(n);
    let keep = cfg.edges_per_keypoint.min(shortlist);
    let d = query.desc_dim;
    let panels = Panels::pack_into(map.desc, n, d, PANELS.take());
    let (np, stride) = (panels.panels(), panels.row_stride());

    // Each block returns its rows' edges, `keep` slots per row (unused slots have col u32::MAX),
    // so blocks can be stitched without knowing their counts in advance.
    let blocks: Vec<(Vec<u32>, Vec<f32>)> = query
        .desc
        .par_chunks(BLOCK_ROWS * d)
        .enumerate()
        .map_init(
            || (Vec::with_capacity(shortlist + 1), Vec::new()),
            |(top, selected), (b, qblk)| {
                let rows = qblk.len() / d;
                let (mut sims, mut maxima) = SCORES.take();
                if sims.len() < rows * stride {
                    sims.resize(rows * stride, 0.0);
                }
                if maxima.len() < rows * np {
                    maxima.resize(rows * np, 0.0);
                }
                score_block(qblk, rows, &panels, &mut sims, &mut maxima);
                let mut cols = vec![u32::MAX; rows * keep];
                let mut scores = vec![f32::NEG_INFINITY; rows * keep];
                for r in 0..rows {
                    let i = b * BLOCK_ROWS + r;
                    let row = &sims[r * stride..r * stride + n];
                    let row_maxima = &maxima[r * np..(r + 1) * np];
                    shortlist_row(row, row_maxima, shortlist, top, selected);
                    // Re-score the shortlist with the context, filter, keep the best `keep`.
                    let mut k = 0;
                    let (rc, rs) = (&mut cols[r * keep..], &mut scores[r * keep..]);
                    let dc = query.ctx_dim;
                    let ctx_row = |j: u32| &map.ctx[j as usize * dc..(j as usize + 1) * dc];
                    if needs_ctx {
                        for &(_, j) in top.iter().take(CONTEXT_PREFETCH) {
                            prefetch(ctx_row(j));
                        }
                    }
                    for (t, &(s_desc, j)) in top.iter().enumerate() {
                        let mut s = s_desc;
                        if needs_ctx {
                            if let Some(&(_, ahead)) = top.get(t + CONTEXT_PREFETCH) {
                                prefetch(ctx_row(ahead));
                            }
                            let c = dot(&query.ctx[i * dc..(i + 1) * dc], ctx_row(j));
                            if cfg.context_filter && c < cfg.context_threshold {
                                continue;
                            }
                            if cfg.use_context {
                                s += cfg.alpha * c;
                            }
                        }
                        if s > cfg.min_score {
                            insert_sorted(&mut rc[..keep], &mut rs[..keep], &mut k, j, s);
                        }
                    }
                }
                SCORES.set((sims, maxima));
                (cols, scores)
            },
        )
        .collect();

    PANELS.set(panels.into_storage());
    for (cols, scores) in blocks {
        for (row_c, row_s) in cols.chunks(keep).zip(scores.chunks(keep)) {
            for (&c, &s) in row_c.iter().zip(row_s) {
                if c != u32::MAX {
                    g.col.push(c);
                    g.score.push(s);
                }
            }
            g.row_ptr.push(g.col.len());
        }
    }
    Ok(g)
}

/// Shortlisted candidates whose context rows are requested ahead of their cosine. A row is a
/// kilobyte at 256-d, read from wherever the shortlist points in megabytes of candidates: its
/// first cache line would otherwise arrive only when the cosine asks for it.
const CONTEXT_PREFETCH: usize = 4;

/// Asks the CPU to bring `row` into the cache (a hint: no effect on the values, none off x86).
#[inline(always)]
fn prefetch(row: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        for line in row.chunks(16) {
            // SAFETY: a prefetch never faults; the address is inside `row`.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(line.as_ptr().cast()) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = row;
}

/// Whether every value is finite, in one vectorised pass: `x * 0` is zero for a finite value
/// and NaN otherwise, and a NaN survives the sum.
fn all_finite(v: &[f32]) -> bool {
    v.chunks(256)
        .all(|c| c.iter().map(|&x| x * 0.0).sum::<f32>() == 0.0)
}

/// The `k` largest values of a row with their columns, sorted descending (ties by column),
/// into `top`; `maxima[c]` is the largest value of the row's `c`-th panel of [`PANEL`] columns
/// and `selected` a scratch buffer.
///
/// Reading a row of thousands of scores value by value would cost as much as the matrix
/// product that made it. Instead the k-th largest panel maximum, T, bounds the answer from
/// below: k panels reach T, so k values do, and every one of the k largest is at least T. Only
/// the panels whose maximum reaches T (about k of them) are read, their values of at least T
/// collected and the few collected sorted.
fn shortlist_row(
    row: &[f32],
    maxima: &[f32],
    k: usize,
    top: &mut Vec<(f32, u32)>,
    selected: &mut Vec<f32>,
) {
    debug_assert_eq!(maxima.len(), row.len().div_ceil(PANEL));
    top.clear();
    let k = k.min(row.len());
    if k == 0 {
        return;
    }
    let bound = if maxima.len() > k {
        selected.clear();
        selected.extend_from_slice(maxima);
        let (_, kth, _) = selected.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
        *kth
    } else {
        f32::NEG_INFINITY
    };
    for (c, chunk) in row.chunks(PANEL).enumerate() {
        if maxima[c] < bound {
            continue;
        }
        for (o, &s) in chunk.iter().enumerate() {
            if s >= bound {
                top.push((s, (c * PANEL + o) as u32));
            }
        }
    }
    debug_assert!(top.len() >= k);
    let by_score = |a: &(f32, u32), b: &(f32, u32)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
    if top.len() > k {
        top.select_nth_unstable_by(k - 1, by_score);
        top.truncate(k);
    }
    top.sort_unstable_by(by_score);
}

/// Inserts (j, s) into the descending lists of capacity `cols.len()` holding `*k` entries.
fn insert_sorted(cols: &mut [u32], scores: &mut [f32], k: &mut usize, j: u32, s: f32) {
    let cap = cols.len();
    if *k == cap && s <= scores[cap - 1] {
        return;
    }
    let mut pos = (*k).min(cap - 1);
    if *k < cap {
        *k += 1;
    }
    while pos > 0 && scores[pos - 1] < s {
        scores[pos] = scores[pos - 1];
        cols[pos] = cols[pos - 1];
        pos -= 1;
    }
    scores[pos] = s;
    cols[pos] = j;
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn panel_maxima(row: &[f32]) -> Vec<f32> {
        row.chunks(PANEL)
            .map(|c| c.iter().copied().fold(f32::NEG_INFINITY, f32::max))
            .collect()
    }

    fn random_unit(rng: &mut ChaCha8Rng, rows: usize, d: usize) -> Vec<f32> {
        let mut v: Vec<f32> = (0..rows * d).map(|_| rng.gen_range(-1.0..1.0)).collect();
        for r in v.chunks_mut(d) {
            let n = r.iter().map(|x| x * x).sum::<f32>().sqrt();
            r.iter_mut().for_each(|x| *x /= n);
        }
        v
    }

    /// Query rows that are noisy copies of planted candidate rows.
    fn planted(
        rng: &mut ChaCha8Rng,
        src: &[f32],
        d: usize,
        pairs: &[(usize, usize)],
        noise: f32,
    ) -> Vec<f32> {
        let mut q = random_unit(rng, pairs.len(), d);
        for (qi, &(_, cj)) in pairs.iter().enumerate() {
            let row = &mut q[qi * d..(qi + 1) * d];
            for (x, s) in row.iter_mut().zip(&src[cj * d..(cj + 1) * d]) {
                *x = s + noise * *x;
            }
            let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
            row.iter_mut().for_each(|x| *x /= n);
        }
        q
    }

    #[test]
    fn planted_pairs_are_the_best_edges_and_match_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (n, dg, dc) = (700, 64, 32);
        let c_desc = random_unit(&mut rng, n, dg);
        let c_ctx = random_unit(&mut rng, n, dc);
        let pairs: Vec<(usize, usize)> = (0..150).map(|i| (i, (i * 37) % n)).collect();
        let q_desc = planted(&mut rng, &c_desc, dg, &pairs, 0.3);
        let q_ctx = planted(&mut rng, &c_ctx, dc, &pairs, 0.3);
        let q = Side {
            desc: &q_desc,
            desc_dim: dg,
            ctx: &q_ctx,
            ctx_dim: dc,
        };
        let c = Side {
            desc: &c_desc,
            desc_dim: dg,
            ctx: &c_ctx,
            ctx_dim: dc,
        };
        let cfg = GraphConfig {
            shortlist: n,
            edges_per_keypoint: 4,
            ..Default::default()
        };
        let g = build_graph(q, c, &cfg).unwrap();
        assert_eq!(g.rows, 150);
        assert_eq!(g.row_ptr.len(), 151);
        for (i, j, _) in g.nearest_neighbour() {
            assert_eq!(j, pairs[i].1, "row {i}");
        }
        // With the shortlist as wide as the map, every edge equals the brute-force score.
        for i in 0..g.rows {
            let mut expect: Vec<(f32, usize)> = (0..n)
                .filter_map(|j| {
                    let gd = dot(&q_desc[i * dg..][..dg], &c_desc[j * dg..][..dg]);
                    let fc = dot(&q_ctx[i * dc..][..dc], &c_ctx[j * dc..][..dc]);
                    let s = gd + cfg.alpha * fc;
                    (fc >= cfg.context_threshold && s > cfg.min_score).then_some((s, j))
                })
                .collect();
            expect.sort_by(|a, b| b.0.total_cmp(&a.0));
            expect.truncate(4);
            let got: Vec<(usize, f32)> = g.row(i).collect();
            assert_eq!(got.len(), expect.len(), "row {i}");
            for ((gj, gs), (es, ej)) in got.iter().zip(&expect) {
                assert_eq!(*gj, *ej);
                assert!((gs - es).abs() < 1e-4, "{gs} vs {es}");
            }
        }
    }

    #[test]
    fn the_context_filter_drops_pairs_and_the_switches_work() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (n, dg, dc) = (200, 16, 8);
        let c_desc = random_unit(&mut rng, n, dg);
        let c_ctx = random_unit(&mut rng, n, dc);
        let q_desc = planted(&mut rng, &c_desc, dg, &[(0, 5)], 0.01);
        // The query's context is the opposite of its true partner's: the filter must drop it.
        let q_ctx: Vec<f32> = c_ctx[5 * dc..6 * dc].iter().map(|x| -x).collect();
        let q = Side {
            desc: &q_desc,
            desc_dim: dg,
            ctx: &q_ctx,
            ctx_dim: dc,
        };
        let c = Side {
            desc: &c_desc,
            desc_dim: dg,
            ctx: &c_ctx,
            ctx_dim: dc,
        };
        let full = build_graph(q, c, &GraphConfig::default()).unwrap();
        assert!(full.row(0).all(|(j, _)| j != 5));
        let no_filter = GraphConfig {
            context_filter: false,
            shortlist: n,
            edges_per_keypoint: n,
            ..Default::default()
        };
        let g = build_graph(q, c, &no_filter).unwrap();
        // Without the filter the pair is back, scored descriptor minus alpha.
        let (_, s5) = g.row(0).find(|(j, _)| *j == 5).unwrap();
        assert!((s5 - (1.0 - no_filter.alpha)).abs() < 0.01, "{s5}");
        let desc_only = GraphConfig {
            use_context: false,
            context_filter: false,
            ..Default::default()
        };
        let no_ctx = Side {
            desc: &q_desc,
            desc_dim: dg,
            ctx: &[],
            ctx_dim: 0,
        };
        let g = build_graph(no_ctx, c, &desc_only).unwrap();
        let (j, s) = g.row(0).next().unwrap();
        assert_eq!(j, 5);
        assert!(s > 0.99 && s <= 1.0 + 1e-5);
    }

    #[test]
    fn bad_shapes_and_values_are_errors_and_empty_sides_are_empty_graphs() {
        let c = vec![1.0, 0.0, 0.0, 1.0];
        let s = |d: &'static [f32], dim| Side {
            desc: d,
            desc_dim: dim,
            ctx: &[],
            ctx_dim: 0,
        };
        let cfg = GraphConfig {
            use_context: false,
            context_filter: false,
            ..Default::default()
        };
        let cs = Side {
            desc: &c,
            desc_dim: 2,
            ctx: &[],
            ctx_dim: 0,
        };
        assert!(matches!(
            build_graph(s(&[1.0, 0.0, 0.0], 2), cs, &cfg),
            Err(GraphError::Shape { .. })
        ));
        assert!(matches!(
            build_graph(s(&[1.0, f32::NAN], 2), cs, &cfg),
            Err(GraphError::NonFinite { .. })
        ));
        assert!(matches!(
            build_graph(
                s(&[1.0, 0.0], 2),
                s(&[0.0, 1.0, f32::NEG_INFINITY, 0.0], 2),
                &cfg
            ),
            Err(GraphError::NonFinite { .. })
        ));
        assert!(matches!(
            build_graph(s(&[1.0, 0.0, 0.0], 3), cs, &cfg),
            Err(GraphError::DescriptorDim { .. })
        ));
        assert!(matches!(
            build_graph(s(&[1.0, 0.0], 2), cs, &GraphConfig::default()),
            Err(GraphError::ContextDim { .. })
        ));
        let g = build_graph(s(&[], 2), cs, &cfg).unwrap();
        assert_eq!((g.rows, g.edges(), g.row_ptr.clone()), (0, 0, vec![0]));
        let g = build_graph(s(&[1.0, 0.0], 2), s(&[], 2), &cfg).unwrap();
        assert_eq!((g.rows, g.edges(), g.row_ptr.len()), (1, 0, 2));
    }

    #[test]
    fn shortlist_keeps_the_largest() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let row: Vec<f32> = (0..1000).map(|_| rng.gen()).collect();
        let mut top = Vec::new();
        shortlist_row(&row, &panel_maxima(&row), 10, &mut top, &mut Vec::new());
        let mut sorted = row.clone();
        sorted.sort_by(|a, b| b.total_cmp(a));
        assert_eq!(
            top.iter().map(|t| t.0).collect::<Vec<_>>(),
            sorted[..10].to_vec()
        );
        let short = &row[..3];
        shortlist_row(short, &panel_maxima(short), 10, &mut top, &mut Vec::new());
        assert_eq!(top.len(), 3);
        assert!(top[0].0 >= top[1].0 && top[1].0 >= top[2].0);
    }

    #[test]
    fn shortlist_skipping_chunks_is_the_sorted_top_k() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut top = Vec::new();
        for (n, k) in [(4500, 16), (100, 16), (33, 5), (31, 1), (7, 16), (1000, 64)] {
            // Distinct values: the columns are determined too.
            let row: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
            let mut want: Vec<(f32, u32)> = row
                .iter()
                .enumerate()
                .map(|(j, &s)| (s, j as u32))
                .collect();
            want.sort_by(|a, b| b.0.total_cmp(&a.0));
            want.truncate(k);
            shortlist_row(&row, &panel_maxima(&row), k, &mut top, &mut Vec::new());
            assert_eq!(top, want, "n {n}, k {k}");
            // Coarse values with many ties: the same values, whichever tied column is kept.
            let coarse: Vec<f32> = row.iter().map(|v| (v * 4.0).round() / 4.0).collect();
            let mut want: Vec<f32> = coarse.clone();
            want.sort_by(|a, b| b.total_cmp(a));
            want.truncate(k);
            shortlist_row(
                &coarse,
                &panel_maxima(&coarse),
                k,
                &mut top,
                &mut Vec::new(),
            );
            assert_eq!(top.iter().map(|e| e.0).collect::<Vec<_>>(), want);
            assert!(top.iter().all(|&(s, j)| coarse[j as usize] == s));
            // Ties are kept by column: the lowest columns of the k-th value.
            assert!(top.windows(2).all(|w| w[0].0 > w[1].0 || w[0].1 < w[1].1));
        }
    }
}
