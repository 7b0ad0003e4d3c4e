//! The matching graph's hot loop: the descriptor cosines of a block of query rows against
//! every candidate point, and with them each row's largest score in every panel of
//! [`PANEL`] consecutive candidates (what the graph's shortlist needs to skip most of a row).
//!
//! Written by hand rather than with a general matrix product (the `gemm` crate did it before)
//! because of what surrounds the product. `gemm` packs the candidates anew for every block of
//! rows, and the panel maxima then took a second pass over the block's scores, a block larger
//! than the L2 cache. Here the candidates are packed once per graph into panels of 16 columns
//! (`[panel][k][16]`, contiguous), a tile of 6 rows x 16 columns accumulates in 12 AVX2
//! registers over the descriptor dimension, and each row's panel maximum is taken while the
//! tile is still in registers. With AVX-512 a tile is 12 rows x two panels (24 of the 32
//! vector registers), each panel's 16 columns one register: per descriptor dimension it does
//! 24 fused multiply-adds of 16 lanes for 12 broadcasts and 2 loads, where the AVX2 tile does
//! 12 of 8 lanes for 6 and 2. Every lane sums the same products in the same order as the AVX2
//! tile's, so both give the same scores to the bit (tested). On other CPUs a portable loop
//! computes the same values.
//!
//! Scores are sums of products in descriptor order, with FMA on AVX2: they may differ from
//! another summation in the last bits, never more (the tests compare with an f64 reference).

/// Candidates per panel: one tile's columns, two 8-lane vectors.
pub const PANEL: usize = 16;

/// Query rows per register tile.
const TILE_ROWS: usize = 6;

/// Candidate descriptors packed for [`score_block`]: panel `p` holds columns `16 p ..
/// 16 p + 16` as `[k][16]`; the columns past the last candidate are zero.
#[derive(Debug, Clone, Default)]
pub struct Panels {
    cols: usize,
    dim: usize,
    data: Vec<f32>,
}

impl Panels {
    /// Packs `cols` row-major descriptors of dimension `dim`.
    pub fn pack(desc: &[f32], cols: usize, dim: usize) -> Self {
        Self::pack_into(desc, cols, dim, Vec::new())
    }

    /// [`pack`](Self::pack) into the storage of `buf` (a megabyte for a query: kept from graph
    /// to graph, it is not mapped and faulted in anew each time); see [`into_storage`].
    ///
    /// [`into_storage`]: Self::into_storage
    pub fn pack_into(desc: &[f32], cols: usize, dim: usize, mut data: Vec<f32>) -> Self {
        assert_eq!(desc.len(), cols * dim, "descriptors are not {cols} x {dim}");
        let panels = cols.div_ceil(PANEL);
        // Cleared first: the padding columns of the last panel must be zero.
        data.clear();
        data.resize(panels * dim * PANEL, 0.0);
        for (p, panel) in data.chunks_exact_mut(dim * PANEL).enumerate() {
            for (c, row) in desc[p * PANEL * dim..].chunks(dim).take(PANEL).enumerate() {
                for (k, &v) in row.iter().enumerate() {
                    panel[k * PANEL + c] = v;
                }
            }
        }
        Self { cols, dim, data }
    }

    /// The packed values' storage, for the next [`pack_into`](Self::pack_into).
    pub fn into_storage(self) -> Vec<f32> {
        self.data
    }

    /// The number of panels (the last may be partial).
    pub fn panels(&self) -> usize {
        self.cols.div_ceil(PANEL)
    }

    /// Values in one row of a score block: the candidates rounded up to whole panels.
    pub fn row_stride(&self) -> usize {
        self.panels() * PANEL
    }
}

/// Scores of `rows` query descriptors (`q`, row-major, the panels' dimension) against every
/// candidate: `scores[r * row_stride + j]` for candidate `j` (the padding columns after the
/// last candidate are unspecified) and `maxima[r * panels + p]`, the largest score of row `r`
/// among panel `p`'s candidates (padding excluded).
pub fn score_block(
    q: &[f32],
    rows: usize,
    panels: &Panels,
    scores: &mut [f32],
    maxima: &mut [f32],
) {
    let (d, np, stride) = (panels.dim, panels.panels(), panels.row_stride());
    assert!(
        q.len() == rows * d && scores.len() >= rows * stride && maxima.len() >= rows * np,
        "score block buffers do not fit {rows} rows of {d} x {} candidates",
        panels.cols
    );
    if rows == 0 || np == 0 {
        return;
    }
    match kernel() {
        // SAFETY: `kernel()` checked that the CPU has AVX-512F; the buffer sizes were checked
        // above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { avx512::score_block(q, rows, panels, scores, maxima) },
        // SAFETY: the CPU has AVX2 and FMA; the buffer sizes were checked above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => unsafe { avx2::score_block(q, rows, panels, scores, maxima) },
        Kernel::Portable => portable_block(q, rows, panels, scores, maxima),
    }
    fix_last_panel(rows, panels, scores, maxima);
}

/// The score kernels, best first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    Portable,
}

/// The best kernel this CPU runs under `NEURALOC_SIMD`'s cap (see `neuraloc_util::simd`),
/// detected once.
fn kernel() -> Kernel {
    use neuraloc_util::simd::{simd_cap, SimdCap};
    static KERNEL: std::sync::OnceLock<Kernel> = std::sync::OnceLock::new();
    *KERNEL.get_or_init(|| {
        let cap = simd_cap();
        if cap == SimdCap::Baseline {
            return Kernel::Portable;
        }
        #[cfg(target_arch = "x86_64")]
        {
            if cap > SimdCap::Avx2 && std::is_x86_feature_detected!("avx512f") {
                return Kernel::Avx512;
            }
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                return Kernel::Avx2;
            }
        }
        Kernel::Portable
    })
}

/// The dot product of two rows of equal length (a cosine when both are normalised), with
/// AVX2 + FMA where the CPU has them: the graph re-scores every shortlisted pair with its
/// 256-d context this way.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { avx2::dot(a, b) };
        }
    }
    portable_dot(a, b)
}

fn portable_dot(a: &[f32], b: &[f32]) -> f32 {
    // Eight independent accumulators let the compiler keep a vector register of partial sums
    // instead of one serial chain.
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// The last panel's maxima over its real candidates only: its zero padding scored 0, which
/// may exceed every real score of the row.
fn fix_last_panel(rows: usize, panels: &Panels, scores: &[f32], maxima: &mut [f32]) {
    let (np, stride) = (panels.panels(), panels.row_stride());
    let first = (np - 1) * PANEL;
    if panels.cols == np * PANEL {
        return;
    }
    for r in 0..rows {
        let row = &scores[r * stride + first..r * stride + panels.cols];
        maxima[r * np + np - 1] = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    }
}

fn portable_block(q: &[f32], rows: usize, panels: &Panels, scores: &mut [f32], maxima: &mut [f32]) {
    let (d, np, stride) = (panels.dim, panels.panels(), panels.row_stride());
    for (p, panel) in panels.data.chunks_exact(d * PANEL).enumerate() {
        for r in 0..rows {
            let mut acc = [0f32; PANEL];
            for (k, &a) in q[r * d..(r + 1) * d].iter().enumerate() {
                for (x, &b) in acc.iter_mut().zip(&panel[k * PANEL..(k + 1) * PANEL]) {
                    *x += a * b;
                }
            }
            scores[r * stride + p * PANEL..][..PANEL].copy_from_slice(&acc);
            maxima[r * np + p] = acc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Panels, PANEL, TILE_ROWS};
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU must have AVX2 and FMA, and the buffers the sizes `super::score_block` checks.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn score_block(
        q: &[f32],
        rows: usize,
        panels: &Panels,
        scores: &mut [f32],
        maxima: &mut [f32],
    ) {
        let (d, np, stride) = (panels.dim, panels.panels(), panels.row_stride());
        // Panel outermost: its 4 KB (at 64-d) stays in L1 while every row of the block (in L2)
        // passes over it.
        for p in 0..np {
            let b = panels.data.as_ptr().add(p * d * PANEL);
            let mut r = 0;
            while r + TILE_ROWS <= rows {
                tile::<TILE_ROWS>(
                    q.as_ptr().add(r * d),
                    d,
                    b,
                    scores,
                    maxima,
                    r,
                    p,
                    stride,
                    np,
                );
                r += TILE_ROWS;
            }
            while r < rows {
                tile::<1>(
                    q.as_ptr().add(r * d),
                    d,
                    b,
                    scores,
                    maxima,
                    r,
                    p,
                    stride,
                    np,
                );
                r += 1;
            }
        }
    }

    /// # Safety
    /// The CPU must have AVX2 and FMA; `a` and `b` have the same length.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        // Two accumulators hide the FMA latency on 256-d rows.
        let (mut s0, mut s1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        let mut i = 0;
        while i + 16 <= n {
            s0 = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), s0);
            s1 = _mm256_fmadd_ps(
                _mm256_loadu_ps(pa.add(i + 8)),
                _mm256_loadu_ps(pb.add(i + 8)),
                s1,
            );
            i += 16;
        }
        if i + 8 <= n {
            s0 = _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), s0);
            i += 8;
        }
        let s = _mm256_add_ps(s0, s1);
        let s = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps::<1>(s));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps::<1>(s, s));
        let mut total = _mm_cvtss_f32(s);
        while i < n {
            total += *pa.add(i) * *pb.add(i);
            i += 1;
        }
        total
    }

    /// Rows `r0 .. r0 + R` against panel `p`: `R x 16` scores in registers, stored with their
    /// row maxima.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize>(
        q: *const f32,
        d: usize,
        b: *const f32,
        scores: &mut [f32],
        maxima: &mut [f32],
        r0: usize,
        p: usize,
        stride: usize,
        np: usize,
    ) {
        let mut lo = [_mm256_setzero_ps(); R];
        let mut hi = [_mm256_setzero_ps(); R];
        for k in 0..d {
            let b0 = _mm256_loadu_ps(b.add(k * PANEL));
            let b1 = _mm256_loadu_ps(b.add(k * PANEL + 8));
            for r in 0..R {
                let a = _mm256_broadcast_ss(&*q.add(r * d + k));
                lo[r] = _mm256_fmadd_ps(a, b0, lo[r]);
                hi[r] = _mm256_fmadd_ps(a, b1, hi[r]);
            }
        }
        for r in 0..R {
            let out = scores.as_mut_ptr().add((r0 + r) * stride + p * PANEL);
            _mm256_storeu_ps(out, lo[r]);
            _mm256_storeu_ps(out.add(8), hi[r]);
            let m = _mm256_max_ps(lo[r], hi[r]);
            let m = _mm_max_ps(_mm256_castps256_ps128(m), _mm256_extractf128_ps::<1>(m));
            let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
            let m = _mm_max_ss(m, _mm_shuffle_ps::<1>(m, m));
            maxima[(r0 + r) * np + p] = _mm_cvtss_f32(m);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Panels, PANEL};
    use std::arch::x86_64::*;

    /// Query rows per AVX-512 tile: two panels of 12 rows are 24 accumulators, which leaves
    /// registers for the two panel rows and the broadcasts.
    const ROWS: usize = 12;

    /// # Safety
    /// The CPU must have AVX-512F, and the buffers the sizes `super::score_block` checks.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn score_block(
        q: &[f32],
        rows: usize,
        panels: &Panels,
        scores: &mut [f32],
        maxima: &mut [f32],
    ) {
        let (d, np) = (panels.dim, panels.panels());
        let out = Out {
            scores: scores.as_mut_ptr(),
            maxima: maxima.as_mut_ptr(),
            stride: panels.row_stride(),
            np,
        };
        // Two panels outermost (8 KB at 64-d, in L1) while the block's rows pass over them;
        // an odd last panel alone.
        for p in (0..np).step_by(2) {
            let b = panels.data.as_ptr().add(p * d * PANEL);
            if p + 1 < np {
                rows_against::<2>(q, rows, d, b, &out, p);
            } else {
                rows_against::<1>(q, rows, d, b, &out, p);
            }
        }
    }

    /// Every row of the block against the `P` panels from panel `p` (at `b`): whole tiles of
    /// [`ROWS`], then the rest a row at a time.
    #[inline(always)]
    unsafe fn rows_against<const P: usize>(
        q: &[f32],
        rows: usize,
        d: usize,
        b: *const f32,
        out: &Out,
        p: usize,
    ) {
        let mut r = 0;
        while r + ROWS <= rows {
            tile::<ROWS, P>(q.as_ptr().add(r * d), d, b, out, r, p);
            r += ROWS;
        }
        while r < rows {
            tile::<1, P>(q.as_ptr().add(r * d), d, b, out, r, p);
            r += 1;
        }
    }

    /// Where a tile writes: the score block and the panel maxima, with their row strides.
    struct Out {
        scores: *mut f32,
        maxima: *mut f32,
        stride: usize,
        np: usize,
    }

    /// Rows `r0 .. r0 + R` against panels `p .. p + P` (consecutive in memory): `R x P` vectors
    /// of 16 scores in registers, stored with each row's maximum per panel.
    #[inline(always)]
    unsafe fn tile<const R: usize, const P: usize>(
        q: *const f32,
        d: usize,
        b: *const f32,
        out: &Out,
        r0: usize,
        p: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); P]; R];
        for k in 0..d {
            let mut col = [_mm512_setzero_ps(); P];
            for (j, c) in col.iter_mut().enumerate() {
                *c = _mm512_loadu_ps(b.add(j * d * PANEL + k * PANEL));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let a = _mm512_set1_ps(*q.add(r * d + k));
                for (x, &c) in row.iter_mut().zip(&col) {
                    *x = _mm512_fmadd_ps(a, c, *x);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                let at = (r0 + r) * out.stride + (p + j) * PANEL;
                _mm512_storeu_ps(out.scores.add(at), v);
                *out.maxima.add((r0 + r) * out.np + p + j) = _mm512_reduce_max_ps(v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn check(rows: usize, cols: usize, dim: usize, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let q: Vec<f32> = (0..rows * dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let c: Vec<f32> = (0..cols * dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let panels = Panels::pack(&c, cols, dim);
        let (np, stride) = (panels.panels(), panels.row_stride());
        let mut scores = vec![f32::NAN; rows * stride];
        let mut maxima = vec![f32::NAN; rows * np];
        score_block(&q, rows, &panels, &mut scores, &mut maxima);
        for r in 0..rows {
            for j in 0..cols {
                let want: f64 = (0..dim)
                    .map(|k| q[r * dim + k] as f64 * c[j * dim + k] as f64)
                    .sum();
                let got = scores[r * stride + j] as f64;
                assert!(
                    (got - want).abs() < 1e-4,
                    "row {r} col {j}: {got} vs {want}"
                );
            }
            for p in 0..np {
                let cols_p =
                    &scores[r * stride + p * PANEL..r * stride + (cols.min((p + 1) * PANEL))];
                let want = cols_p.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                assert_eq!(maxima[r * np + p], want, "row {r} panel {p}");
            }
        }
    }

    #[test]
    fn scores_and_panel_maxima_match_a_reference() {
        // Whole tiles and single rows, whole and partial panels, odd dimensions.
        for (rows, cols, dim, seed) in [
            (13, 50, 64, 1),
            (6, 16, 8, 2),
            (1, 1, 3, 3),
            (20, 47, 128, 4),
        ] {
            check(rows, cols, dim, seed);
        }
    }

    #[test]
    fn dot_matches_a_reference_at_every_length() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for n in [0, 1, 7, 8, 9, 16, 23, 64, 256, 257] {
            let a: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let want: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            assert!((dot(&a, &b) as f64 - want).abs() < 1e-5, "n {n}");
            assert!((portable_dot(&a, &b) as f64 - want).abs() < 1e-5, "n {n}");
        }
    }

    #[test]
    fn the_padding_never_wins_a_panel() {
        // Every real score negative: the last panel's zero padding must not be its maximum.
        let dim = 4;
        let q = vec![1.0, 0.0, 0.0, 0.0];
        let c: Vec<f32> = (0..20)
            .flat_map(|j| [-1.0 - j as f32, 0.0, 0.0, 0.0])
            .collect();
        let panels = Panels::pack(&c, 20, dim);
        let mut scores = vec![0f32; panels.row_stride()];
        let mut maxima = vec![0f32; 2];
        score_block(&q, 1, &panels, &mut scores, &mut maxima);
        assert_eq!(maxima, vec![-1.0, -17.0]);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_tiles_give_the_avx2_scores_to_the_bit() {
        if !(std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma"))
        {
            eprintln!("skipped: this CPU lacks AVX-512F or AVX2 + FMA");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // Whole and partial tiles of 12 rows, an odd and an even number of panels.
        for (rows, cols, dim) in [(12, 64, 64), (29, 37, 64), (5, 16, 8), (13, 81, 128)] {
            let q: Vec<f32> = (0..rows * dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let c: Vec<f32> = (0..cols * dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let panels = Panels::pack(&c, cols, dim);
            let (np, stride) = (panels.panels(), panels.row_stride());
            let (mut s1, mut m1) = (vec![0f32; rows * stride], vec![0f32; rows * np]);
            let (mut s2, mut m2) = (s1.clone(), m1.clone());
            // SAFETY: the features were checked above; the buffers have the checked sizes.
            unsafe {
                avx512::score_block(&q, rows, &panels, &mut s1, &mut m1);
                avx2::score_block(&q, rows, &panels, &mut s2, &mut m2);
            }
            assert_eq!(s1, s2, "{rows} x {cols} x {dim}");
            assert_eq!(m1, m2, "{rows} x {cols} x {dim}");
        }
    }

    #[test]
    fn the_portable_kernel_agrees_with_the_dispatched_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (rows, cols, dim) = (11, 37, 64);
        let q: Vec<f32> = (0..rows * dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let c: Vec<f32> = (0..cols * dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let panels = Panels::pack(&c, cols, dim);
        let (np, stride) = (panels.panels(), panels.row_stride());
        let (mut s1, mut m1) = (vec![0f32; rows * stride], vec![0f32; rows * np]);
        let (mut s2, mut m2) = (s1.clone(), m1.clone());
        score_block(&q, rows, &panels, &mut s1, &mut m1);
        portable_block(&q, rows, &panels, &mut s2, &mut m2);
        fix_last_panel(rows, &panels, &s2, &mut m2);
        for r in 0..rows {
            for j in 0..cols {
                let (a, b) = (s1[r * stride + j], s2[r * stride + j]);
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
        for (a, b) in m1.iter().zip(&m2) {
            assert!((a - b).abs() < 1e-5);
        }
    }
}
