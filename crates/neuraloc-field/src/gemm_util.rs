//! A checked, single-threaded `f32` matrix product for strided row-major views. The field's
//! kernels parallelise over row blocks themselves (each block's product is small and
//! cache-resident), so the product itself runs on the calling thread. Products whose right
//! operand and destination are row-major run on the AVX-512 kernel of `gemm_avx512` where the
//! CPU has it; everything else goes to the `gemm` crate.

/// A strided matrix view: element `(i, j)` is at `i * rs + j * cs`.
#[derive(Clone, Copy, Debug)]
pub struct Strides {
    pub rs: usize,
    pub cs: usize,
}

impl Strides {
    /// Row-major with `cols` columns.
    pub const fn row_major(cols: usize) -> Self {
        Strides { rs: cols, cs: 1 }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub const fn transposed(cols: usize) -> Self {
        Strides { rs: 1, cs: cols }
    }

    fn span(&self, rows: usize, cols: usize) -> usize {
        if rows == 0 || cols == 0 {
            0
        } else {
            (rows - 1) * self.rs + (cols - 1) * self.cs + 1
        }
    }
}

/// `c (m x n) = [c +] a (m x k) · b (k x n)`, `accumulate` choosing whether `c` is read.
///
/// # Panics
/// If a view does not fit its slice (a bug in the caller, not bad input).
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    c: &mut [f32],
    cs: Strides,
    accumulate: bool,
    a: &[f32],
    as_: Strides,
    b: &[f32],
    bs: Strides,
) {
    assert!(
        cs.span(m, n) <= c.len(),
        "sgemm: destination view out of range"
    );
    assert!(as_.span(m, k) <= a.len(), "sgemm: lhs view out of range");
    assert!(bs.span(k, n) <= b.len(), "sgemm: rhs view out of range");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    c[i * cs.rs + j * cs.cs] = 0.0;
                }
            }
        }
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if cs.cs == 1 && bs.cs == 1 && crate::gemm_avx512::available() {
        // SAFETY: AVX-512F was detected, the views were checked to lie inside their slices,
        // and `c` is borrowed mutably so it cannot alias `a` or `b`.
        unsafe {
            crate::gemm_avx512::sgemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                cs.rs,
                accumulate,
                a.as_ptr(),
                as_.rs,
                as_.cs,
                b.as_ptr(),
                bs.rs,
            );
        }
        return;
    }
    reference_sgemm(m, n, k, c, cs, accumulate, a, as_, b, bs);
}

/// [`sgemm`] through the `gemm` crate whatever the CPU (the fallback, and the reference the
/// tests compare the AVX-512 kernel with). Views as in [`sgemm`], already checked.
#[allow(clippy::too_many_arguments)]
pub(crate) fn reference_sgemm(
    m: usize,
    n: usize,
    k: usize,
    c: &mut [f32],
    cs: Strides,
    accumulate: bool,
    a: &[f32],
    as_: Strides,
    b: &[f32],
    bs: Strides,
) {
    assert!(cs.span(m, n) <= c.len() && as_.span(m, k) <= a.len() && bs.span(k, n) <= b.len());
    // SAFETY: the three views were checked to lie inside their slices, and `c` is borrowed
    // mutably so it cannot alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            cs.cs as isize,
            cs.rs as isize,
            accumulate,
            a.as_ptr(),
            as_.cs as isize,
            as_.rs as isize,
            b.as_ptr(),
            bs.cs as isize,
            bs.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::test_weights;

    /// `C [+]= A B` in f64 from the definition.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        m: usize,
        n: usize,
        k: usize,
        c0: &[f32],
        cs: Strides,
        accumulate: bool,
        a: &[f32],
        as_: Strides,
        b: &[f32],
        bs: Strides,
    ) -> Vec<f64> {
        let mut out: Vec<f64> = c0.iter().map(|&v| f64::from(v)).collect();
        for i in 0..m {
            for j in 0..n {
                let mut s = if accumulate {
                    f64::from(c0[i * cs.rs + j * cs.cs])
                } else {
                    0.0
                };
                for p in 0..k {
                    s +=
                        f64::from(a[i * as_.rs + p * as_.cs]) * f64::from(b[p * bs.rs + j * bs.cs]);
                }
                out[i * cs.rs + j * cs.cs] = s;
            }
        }
        out
    }

    /// Every shape the MLPs use and the tails of the register tiles (rows not a multiple of 8,
    /// columns not a multiple of 16 or above 32), plain and transposed left operands, padded
    /// strides, with and without accumulation: the product matches the f64 definition and the
    /// `gemm` crate, and leaves the padding alone.
    #[test]
    fn matches_the_definition_on_every_tail() {
        let shapes = [
            (256, 32, 32),
            (256, 16, 32),
            (37, 3, 32),
            (13, 15, 3),
            (8, 64, 128),
            (1, 256, 128),
            (9, 33, 7),
            (32, 128, 256),
            (17, 48, 1),
        ];
        for (si, &(m, n, k)) in shapes.iter().enumerate() {
            for (transposed_a, accumulate) in [(false, false), (true, true), (false, true)] {
                let (lda, ldb, ldc) = (k + 3, n + 2, n + 5);
                let (a, as_) = if transposed_a {
                    (
                        test_weights(k * (m + 1), si as u64),
                        Strides::transposed(m + 1),
                    )
                } else {
                    (test_weights(m * lda, si as u64), Strides::row_major(lda))
                };
                let b = test_weights(k * ldb, 100 + si as u64);
                let bs = Strides::row_major(ldb);
                let c0 = test_weights(m * ldc, 200 + si as u64);
                let cs = Strides::row_major(ldc);
                let want = naive(m, n, k, &c0, cs, accumulate, &a, as_, &b, bs);
                let mut c = c0.clone();
                sgemm(m, n, k, &mut c, cs, accumulate, &a, as_, &b, bs);
                let mut r = c0.clone();
                reference_sgemm(m, n, k, &mut r, cs, accumulate, &a, as_, &b, bs);
                for i in 0..c.len() {
                    let (col, inside) = (i % ldc, i / ldc < m);
                    if !inside || col >= n {
                        assert_eq!(c[i], c0[i], "padding {i} of {m}x{n}x{k} was written");
                        continue;
                    }
                    let tol = 1e-5 * (1.0 + want[i].abs()) * (k as f64).sqrt();
                    assert!(
                        (f64::from(c[i]) - want[i]).abs() < tol,
                        "{m}x{n}x{k} (transposed {transposed_a}, acc {accumulate}) at {i}: {} vs {}",
                        c[i],
                        want[i]
                    );
                    assert!((f64::from(r[i]) - want[i]).abs() < tol);
                }
            }
        }
    }
}
