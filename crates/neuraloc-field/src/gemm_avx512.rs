//! An AVX-512 matrix product for the MLPs' small, skinny shapes: `C (m x n) [+]= A (m x k) B
//! (k x n)` with `B` and `C` row-major and `A` on any strides (plain for the forward and the
//! input gradient, transposed for the weight gradient), `n` and `k` at most a few hundred.
//!
//! Why by hand: the `gemm` crate only reaches its AVX-512 kernels on a nightly compiler, so on
//! stable it runs 256-bit FMA kernels, and for products of 256 x 32 x 32 it also spends a
//! large share of the time packing its operands. Here a register tile of up to 8 rows x 32
//! columns (16 accumulators) sweeps `k` with `B`'s rows loaded straight from memory (a `k x 32`
//! panel stays in L1 across the row tiles) and `A`'s elements broadcast: no packing, no
//! allocation, masked loads and stores for the column tail. Each element of `C` is one
//! sequence of fused multiply-adds in `k` order, so results do not depend on the tiling.

use std::arch::x86_64::*;

/// Whether this CPU runs [`sgemm`].
pub fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

/// Rows of a register tile.
const MR: usize = 8;

/// Lane mask of the first `cols` of 16 columns.
#[inline(always)]
fn mask16(cols: usize) -> __mmask16 {
    if cols >= 16 {
        0xffff
    } else {
        ((1u32 << cols) - 1) as __mmask16
    }
}

/// One `R x (16 NV)` tile of `C` at `c` (row stride `ldc`), columns masked by `m0`, `m1`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const R: usize, const NV: usize>(
    k: usize,
    a: *const f32,
    ars: usize,
    acs: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    m0: __mmask16,
    m1: __mmask16,
) {
    let mut acc = [[_mm512_setzero_ps(); NV]; R];
    if accumulate {
        for (i, row) in acc.iter_mut().enumerate() {
            row[0] = _mm512_maskz_loadu_ps(m0, c.add(i * ldc));
            if NV == 2 {
                row[1] = _mm512_maskz_loadu_ps(m1, c.add(i * ldc + 16));
            }
        }
    }
    for p in 0..k {
        let bp = b.add(p * ldb);
        let b0 = _mm512_maskz_loadu_ps(m0, bp);
        let b1 = if NV == 2 {
            _mm512_maskz_loadu_ps(m1, bp.add(16))
        } else {
            b0
        };
        let ap = a.add(p * acs);
        for (i, row) in acc.iter_mut().enumerate() {
            let av = _mm512_set1_ps(*ap.add(i * ars));
            row[0] = _mm512_fmadd_ps(av, b0, row[0]);
            if NV == 2 {
                row[1] = _mm512_fmadd_ps(av, b1, row[1]);
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        _mm512_mask_storeu_ps(c.add(i * ldc), m0, row[0]);
        if NV == 2 {
            _mm512_mask_storeu_ps(c.add(i * ldc + 16), m1, row[1]);
        }
    }
}

/// Every row tile of one column panel of `16 NV` columns.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn panel<const NV: usize>(
    m: usize,
    k: usize,
    a: *const f32,
    ars: usize,
    acs: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    cols: usize,
) {
    let m0 = mask16(cols);
    let m1 = mask16(cols.saturating_sub(16));
    let mut i = 0;
    while i + MR <= m {
        tile::<MR, NV>(
            k,
            a.add(i * ars),
            ars,
            acs,
            b,
            ldb,
            c.add(i * ldc),
            ldc,
            accumulate,
            m0,
            m1,
        );
        i += MR;
    }
    let (a, c) = (a.add(i * ars), c.add(i * ldc));
    macro_rules! rest {
        ($($r:literal),*) => {
            match m - i {
                0 => {}
                $($r => tile::<$r, NV>(k, a, ars, acs, b, ldb, c, ldc, accumulate, m0, m1),)*
                _ => unreachable!("fewer than MR rows remain"),
            }
        };
    }
    rest!(1, 2, 3, 4, 5, 6, 7);
}

/// `C (m x n) = [C +] A (m x k) B (k x n)`: element `(i, p)` of `A` at `a[i ars + p acs]`,
/// `B` row-major with row stride `ldb`, `C` row-major with row stride `ldc`.
///
/// # Safety
/// The CPU must have AVX-512F ([`available`]); the three views must lie inside their buffers
/// (`C` valid for writes and not overlapping `A` or `B`), `n >= 1`.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    a: *const f32,
    ars: usize,
    acs: usize,
    b: *const f32,
    ldb: usize,
) {
    let mut j = 0;
    while j < n {
        let cols = (n - j).min(32);
        if cols > 16 {
            panel::<2>(
                m,
                k,
                a,
                ars,
                acs,
                b.add(j),
                ldb,
                c.add(j),
                ldc,
                accumulate,
                cols,
            );
        } else {
            panel::<1>(
                m,
                k,
                a,
                ars,
                acs,
                b.add(j),
                ldb,
                c.add(j),
                ldc,
                accumulate,
                cols,
            );
        }
        j += cols;
    }
}
