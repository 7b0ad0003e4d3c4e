//! Run-time choice of the instruction set for the hand-written kernels. The kernels are written
//! once as `#[inline(always)]` generic code over fixed-width lane blocks; thin
//! `#[target_feature]` wrappers let LLVM vectorise that same code for AVX-512 or AVX2 + FMA, and
//! the plain build (SSE2) is the fallback on other machines.

use std::sync::OnceLock;

use neuraloc_util::simd::{simd_cap, SimdCap};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Isa {
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
    Baseline,
}

pub(crate) fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(detect)
}

fn detect() -> Isa {
    // NEURALOC_SIMD caps the choice (see `neuraloc_util::simd`).
    let cap = simd_cap();
    if cap == SimdCap::Baseline {
        return Isa::Baseline;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if cap > SimdCap::Avx2
            && is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
        {
            return Isa::Avx512;
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Isa::Avx2Fma;
        }
    }
    Isa::Baseline
}

/// `a * b + c`, fused when the caller is compiled with FMA (a plain `mul_add` without hardware
/// FMA would be a slow library call).
#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Calls `$generic::<FMA>(args)`, a function of one argument of type `$ty`, compiled for the
/// best instruction set found. `$generic` must be `#[inline(always)]` so that its body is
/// generated inside the `#[target_feature]` wrapper.
macro_rules! dispatch {
    ($generic:ident, $ty:ty, $args:expr) => {{
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f,avx2,fma")]
        unsafe fn run_avx512(a: $ty) {
            $generic::<true>(a)
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn run_avx2(a: $ty) {
            $generic::<true>(a)
        }
        match $crate::conv::simd::isa() {
            // SAFETY: `isa()` checked that the CPU has these features.
            #[cfg(target_arch = "x86_64")]
            $crate::conv::simd::Isa::Avx512 => unsafe { run_avx512($args) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            $crate::conv::simd::Isa::Avx2Fma => unsafe { run_avx2($args) },
            $crate::conv::simd::Isa::Baseline => $generic::<false>($args),
        }
    }};
}
pub(crate) use dispatch;

/// The epilogue of a matrix-product block: `y = act(y + bias [+ residual])`, row by row.
#[inline(always)]
pub(crate) fn bias_act_rows<const FMA: bool>(
    out: &mut [f32],
    bias: &[f32],
    residual: Option<&[f32]>,
    lo: f32,
    hi: f32,
) {
    let n = bias.len();
    match residual {
        Some(res) => {
            for (row, rrow) in out.chunks_exact_mut(n).zip(res.chunks_exact(n)) {
                for ((y, &b), &r) in row.iter_mut().zip(bias).zip(rrow) {
                    *y = (*y + b + r).max(lo).min(hi);
                }
            }
        }
        None => {
            for row in out.chunks_exact_mut(n) {
                for (y, &b) in row.iter_mut().zip(bias) {
                    *y = (*y + b).max(lo).min(hi);
                }
            }
        }
    }
}
