//! Row-major `f32` matrix products through the `gemm` crate, the one place that calls it on
//! plain matrices (`gemm_conv` calls it on its own im2col tiles): `A B` on the calling thread,
//! for the row blocks of the convolution kernels, and `A B^T` over the rayon threads, for the
//! similarities of two sets of row vectors.

/// `out[m x n] = a[m x k] * b[k x n]`, all row-major and contiguous, on this thread.
pub(crate) fn matmul_rows(out: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize) {
    product(out, a, b, (m, k, n), false, gemm::Parallelism::None);
}

/// `out[m x n] = a[m x k] * b[n x k]^T`, all row-major and contiguous (`b` read transposed
/// through its strides), on the rayon threads.
pub(crate) fn matmul_transposed(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
) {
    product(out, a, b, (m, k, n), true, gemm::Parallelism::Rayon(0));
}

/// `out = a * b` (`b` is `k x n`) or `a * b^T` (`b` is `n x k`) when `transposed`.
fn product(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    (m, k, n): (usize, usize, usize),
    transposed: bool,
    parallelism: gemm::Parallelism,
) {
    assert!(out.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    if m == 0 || n == 0 {
        return;
    }
    // Column and row strides of `b` read as the k x n right-hand matrix.
    let (b_cs, b_rs) = if transposed {
        (k as isize, 1)
    } else {
        (1, n as isize)
    };
    // SAFETY: the three buffers were checked to hold the m x n, m x k and k x n (or n x k)
    // matrices at the strides given (row-major, contiguous); `out` does not alias the inputs
    // (&mut).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            b_cs,
            b_rs,
            0.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism,
        );
    }
}
