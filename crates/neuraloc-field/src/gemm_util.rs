//! A checked, single-threaded `f32` matrix product on top of the `gemm` crate, for strided
//! row-major views. The field's kernels parallelise over row blocks themselves (each block's
//! product is small and cache-resident), so the product itself runs on the calling thread.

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
