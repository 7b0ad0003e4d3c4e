//! AVX-512 forms of the hash encoding's per-level sweeps, taken when the CPU has AVX-512F
//! (found at run time; the scalar loops of `kernels.rs` stay the fallback and the reference).
//! Sixteen points at a time: their cells, corner indices and trilinear weights in 16-lane
//! registers, each corner's two features fetched for eight points by one 64-bit gather, the
//! results stored into eight output rows by one 64-bit scatter.
//!
//! Written with intrinsics because LLVM does not turn the scalar loops' table lookups into
//! gathers, and the scalar per-point cell arithmetic, not memory, was what bounded the
//! encoding (a table that fits in L1 ran no faster than one in L2).
//!
//! The arithmetic is the scalar kernels' operation for operation (same clamps, same
//! truncation, same weight products), except that the forward accumulates with fused
//! multiply-adds. The table-gradient scatter stays scalar and in point order; it first sums the
//! contributions of consecutive points that share a cell, so its sums differ from the scalar
//! kernel's by rounding only, and, like them, do not depend on the thread count (the points
//! are cut into the same blocks and batches whatever the number of threads).

// The corner loops index several parallel arrays by corner number, as the maths reads.
#![allow(clippy::needless_range_loop)]

use std::arch::x86_64::*;

/// Points per batch.
pub(super) const LANES: usize = 16;

const PRIME_Y: i32 = 2_654_435_761u32 as i32;
const PRIME_Z: i32 = 805_459_861;

/// Whether this CPU runs the kernels of this module.
pub(super) fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

/// One level's constants, as the kernels use them.
#[derive(Clone, Copy, Debug)]
pub(super) struct Level {
    /// Cells per metre.
    pub scale: f32,
    /// Far side of the box in grid units, per axis (positions are clamped to `[0, hi]`).
    pub hi: [f32; 3],
    /// Last cell per axis (`dims - 2`).
    pub cmax: [u32; 3],
    /// Dense strides: entries per y step and per z step.
    pub sy: u32,
    pub sz: u32,
    /// Hashed levels: `size - 1`.
    pub mask: u32,
}

/// Where 16 points fall in one level.
struct Cells {
    /// The cell per axis.
    c: [__m512i; 3],
    idx: [__m512i; 8],
    w: [__m512; 8],
}

/// Cells of points `b..b+16` of `rel` (structure of arrays: `x` at `0`, `y` at `stride`, `z`
/// at `2 stride`, each coordinate relative to the box's minimum corner).
#[inline(always)]
unsafe fn locate<const DENSE: bool>(lv: &Level, rel: *const f32, stride: usize, b: usize) -> Cells {
    let zero = _mm512_setzero_ps();
    let scale = _mm512_set1_ps(lv.scale);
    let mut c = [_mm512_setzero_si512(); 3];
    let mut f = [zero; 3];
    for a in 0..3 {
        let p = _mm512_loadu_ps(rel.add(a * stride + b));
        let raw = _mm512_mul_ps(p, scale);
        let pos = _mm512_min_ps(_mm512_max_ps(raw, zero), _mm512_set1_ps(lv.hi[a]));
        // `pos` lies in [0, dims - 1] < 2^22: truncation is exact and so is its conversion back.
        let ci = _mm512_min_epu32(
            _mm512_cvttps_epu32(pos),
            _mm512_set1_epi32(lv.cmax[a] as i32),
        );
        f[a] = _mm512_sub_ps(pos, _mm512_cvtepu32_ps(ci));
        c[a] = ci;
    }
    let one = _mm512_set1_ps(1.0);
    let wx = [_mm512_sub_ps(one, f[0]), f[0]];
    let wy = [_mm512_sub_ps(one, f[1]), f[1]];
    let wz = [_mm512_sub_ps(one, f[2]), f[2]];
    let mut w = [zero; 8];
    for (k, wk) in w.iter_mut().enumerate() {
        *wk = _mm512_mul_ps(_mm512_mul_ps(wx[k & 1], wy[(k >> 1) & 1]), wz[k >> 2]);
    }
    let mut idx = [_mm512_setzero_si512(); 8];
    if DENSE {
        let base = _mm512_add_epi32(
            _mm512_add_epi32(
                c[0],
                _mm512_mullo_epi32(c[1], _mm512_set1_epi32(lv.sy as i32)),
            ),
            _mm512_mullo_epi32(c[2], _mm512_set1_epi32(lv.sz as i32)),
        );
        for (k, v) in idx.iter_mut().enumerate() {
            let k = k as u32;
            let off = (k & 1) + ((k >> 1) & 1) * lv.sy + (k >> 2) * lv.sz;
            *v = _mm512_add_epi32(base, _mm512_set1_epi32(off as i32));
        }
    } else {
        let one = _mm512_set1_epi32(1);
        let hx = [c[0], _mm512_add_epi32(c[0], one)];
        let py = _mm512_set1_epi32(PRIME_Y);
        let pz = _mm512_set1_epi32(PRIME_Z);
        let hy0 = _mm512_mullo_epi32(c[1], py);
        let hz0 = _mm512_mullo_epi32(c[2], pz);
        // (c + 1) p = c p + p in wrapping arithmetic.
        let hy = [hy0, _mm512_add_epi32(hy0, py)];
        let hz = [hz0, _mm512_add_epi32(hz0, pz)];
        let mask = _mm512_set1_epi32(lv.mask as i32);
        for (k, v) in idx.iter_mut().enumerate() {
            let h = _mm512_xor_si512(_mm512_xor_si512(hx[k & 1], hy[(k >> 1) & 1]), hz[k >> 2]);
            *v = _mm512_and_si512(h, mask);
        }
    }
    Cells { c, idx, w }
}

/// Lane permutations that repeat each of 8 weights twice (one per feature of a pair).
#[inline(always)]
unsafe fn dup_lo_hi() -> (__m512i, __m512i) {
    (
        _mm512_setr_epi32(0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7),
        _mm512_setr_epi32(8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13, 13, 14, 14, 15, 15),
    )
}

/// Offsets (in pairs) of 8 consecutive rows of `row` pairs, and of the 8 after them.
#[inline(always)]
unsafe fn row_offsets(row: usize) -> (__m256i, __m256i) {
    let r = _mm256_set1_epi32(row as i32);
    let lo = _mm256_mullo_epi32(_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), r);
    let hi = _mm256_add_epi32(lo, _mm256_slli_epi32::<3>(r));
    (lo, hi)
}

/// Lane masks of the first `rem` points of a batch, as two 8-lane halves.
#[inline(always)]
fn tail_masks(rem: usize) -> (u8, u8) {
    let m = if rem >= LANES {
        0xffff
    } else {
        (1u32 << rem) - 1
    };
    (m as u8, (m >> 8) as u8)
}

/// Writes level `l` (columns `2l, 2l + 1`) of the `n` output rows of `out` (`n x dim`).
/// `rel` holds the points as in [`locate`], padded to a multiple of [`LANES`].
///
/// # Safety
/// The CPU must have AVX-512F; `table` must hold every entry the level indexes (its `size`
/// pairs), `rel` at least `3 stride` floats with `stride >= n` rounded up to [`LANES`], and
/// `out` `n x dim` floats with `2 l + 1 < dim`.
#[target_feature(enable = "avx512f,avx2")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn encode_level<const DENSE: bool>(
    lv: &Level,
    table: &[[f32; 2]],
    rel: &[f32],
    stride: usize,
    n: usize,
    out: &mut [f32],
    dim: usize,
    l: usize,
) {
    debug_assert!(rel.len() >= 3 * stride && stride >= n.next_multiple_of(LANES));
    debug_assert!(out.len() >= n * dim && 2 * l + 1 < dim);
    let (dup_lo, dup_hi) = dup_lo_hi();
    let (off_lo, off_hi) = row_offsets(dim / 2);
    let tab = table.as_ptr() as *const f64;
    let rel = rel.as_ptr();
    for b in (0..n).step_by(LANES) {
        let cell = locate::<DENSE>(lv, rel, stride, b);
        let mut acc_lo = _mm512_setzero_ps();
        let mut acc_hi = _mm512_setzero_ps();
        for k in 0..8 {
            let i_lo = _mm512_castsi512_si256(cell.idx[k]);
            let i_hi = _mm512_extracti64x4_epi64::<1>(cell.idx[k]);
            let g_lo = _mm512_castpd_ps(_mm512_i32gather_pd::<8>(i_lo, tab));
            let g_hi = _mm512_castpd_ps(_mm512_i32gather_pd::<8>(i_hi, tab));
            acc_lo = _mm512_fmadd_ps(_mm512_permutexvar_ps(dup_lo, cell.w[k]), g_lo, acc_lo);
            acc_hi = _mm512_fmadd_ps(_mm512_permutexvar_ps(dup_hi, cell.w[k]), g_hi, acc_hi);
        }
        let base = out.as_mut_ptr().add(b * dim + 2 * l) as *mut f64;
        let (m_lo, m_hi) = tail_masks(n - b);
        _mm512_mask_i32scatter_pd::<8>(base, m_lo, off_lo, _mm512_castps_pd(acc_lo));
        _mm512_mask_i32scatter_pd::<8>(base, m_hi, off_hi, _mm512_castps_pd(acc_hi));
    }
}

/// Scatter-adds level `l`'s gradient of `n` points into the level's gradient table `g`, in
/// point order (corner order within a point), one write per run of consecutive points in the
/// same cell, skipping batches of 16 whose upstream gradients are all zero.
///
/// # Safety
/// As [`encode_level`], with `g` in place of the table and `d_out` in place of `out`.
#[target_feature(enable = "avx512f,avx2")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn scatter_level<const DENSE: bool>(
    lv: &Level,
    g: &mut [[f32; 2]],
    rel: &[f32],
    stride: usize,
    n: usize,
    d_out: &[f32],
    dim: usize,
    l: usize,
) {
    debug_assert!(rel.len() >= 3 * stride && stride >= n.next_multiple_of(LANES));
    debug_assert!(d_out.len() >= n * dim && 2 * l + 1 < dim);
    let (dup_lo, dup_hi) = dup_lo_hi();
    let (off_lo, off_hi) = row_offsets(dim / 2);
    let relp = rel.as_ptr();
    let gp = g.as_mut_ptr();
    let mut idx = [[0u32; LANES]; 8];
    let mut prod = [[[0f32; 2]; LANES]; 8];
    for b in (0..n).step_by(LANES) {
        let (m_lo, m_hi) = tail_masks(n - b);
        let base = d_out.as_ptr().add(b * dim + 2 * l) as *const f64;
        let zero = _mm512_setzero_pd();
        let d_lo = _mm512_castpd_ps(_mm512_mask_i32gather_pd::<8>(zero, m_lo, off_lo, base));
        let d_hi = _mm512_castpd_ps(_mm512_mask_i32gather_pd::<8>(zero, m_hi, off_hi, base));
        // A batch whose upstream gradients are all zero adds nothing.
        let nz_lo = _mm512_cmpneq_ps_mask(d_lo, _mm512_setzero_ps());
        let nz_hi = _mm512_cmpneq_ps_mask(d_hi, _mm512_setzero_ps());
        if nz_lo == 0 && nz_hi == 0 {
            continue;
        }
        let cell = locate::<DENSE>(lv, relp, stride, b);
        for k in 0..8 {
            _mm512_storeu_si512(idx[k].as_mut_ptr() as *mut _, cell.idx[k]);
            let p = prod[k].as_mut_ptr() as *mut f32;
            _mm512_storeu_ps(
                p,
                _mm512_mul_ps(_mm512_permutexvar_ps(dup_lo, cell.w[k]), d_lo),
            );
            _mm512_storeu_ps(
                p.add(LANES),
                _mm512_mul_ps(_mm512_permutexvar_ps(dup_hi, cell.w[k]), d_hi),
            );
        }
        // Bit j: point j lies in the same cell as point j - 1. Consecutive samples of a ray
        // often do (always, at the coarse levels); their contributions are summed in
        // registers and written once, instead of a chain of read-modify-writes of the same
        // entries that waits on store forwarding.
        let mut same = 0xfffe_u16;
        for a in 0..3 {
            let prev = _mm512_alignr_epi32::<15>(cell.c[a], cell.c[a]);
            same &= _mm512_cmpeq_epi32_mask(cell.c[a], prev);
        }
        let valid = (n - b).min(LANES);
        let valid_mask = ((1u32 << valid) - 1) as u16;
        let mut starts = !same & valid_mask;
        if starts == valid_mask {
            // Every point in its own cell (the fine levels): no runs to find, no branches.
            for j in 0..valid {
                for k in 0..8 {
                    // SAFETY: `locate` keeps indices below the level's size (the length of
                    // `g`).
                    let e = &mut *gp.add(idx[k][j] as usize);
                    let v = prod[k][j];
                    e[0] += v[0];
                    e[1] += v[1];
                }
            }
            continue;
        }
        while starts != 0 {
            let start = starts.trailing_zeros() as usize;
            starts &= starts - 1;
            let end = if starts == 0 {
                valid
            } else {
                starts.trailing_zeros() as usize
            };
            let mut acc = [[0f32; 2]; 8];
            for k in 0..8 {
                acc[k] = prod[k][start];
                for j in start + 1..end {
                    acc[k][0] += prod[k][j][0];
                    acc[k][1] += prod[k][j][1];
                }
            }
            for k in 0..8 {
                // SAFETY: as above; every point of the run has the same corner entries.
                let e = &mut *gp.add(idx[k][start] as usize);
                e[0] += acc[k][0];
                e[1] += acc[k][1];
            }
        }
    }
}
