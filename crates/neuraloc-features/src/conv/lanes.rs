//! Fixed-width f32 vectors for the tiles: AVX-512 / AVX / SSE registers (with FMA) on x86-64,
//! plain arrays elsewhere, and pairs of either for wider blocks.

pub trait Simd: Copy {
    const N: usize;
    unsafe fn zero() -> Self;
    unsafe fn splat(v: f32) -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(self, p: *mut f32);
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self;
    unsafe fn add(self, o: Self) -> Self;
    unsafe fn sub(self, o: Self) -> Self;
    unsafe fn max(self, o: Self) -> Self;
    unsafe fn min(self, o: Self) -> Self;
}

/// Two vectors side by side.
#[derive(Clone, Copy)]
pub struct Pair<S>(S, S);

impl<S: Simd> Simd for Pair<S> {
    const N: usize = 2 * S::N;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Pair(S::zero(), S::zero())
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> Self {
        Pair(S::splat(v), S::splat(v))
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Pair(S::load(p), S::load(p.add(S::N)))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        self.0.store(p);
        self.1.store(p.add(S::N));
    }
    #[inline(always)]
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
        Pair(S::fma(a.0, b.0, c.0), S::fma(a.1, b.1, c.1))
    }
    #[inline(always)]
    unsafe fn add(self, o: Self) -> Self {
        Pair(self.0.add(o.0), self.1.add(o.1))
    }
    #[inline(always)]
    unsafe fn sub(self, o: Self) -> Self {
        Pair(self.0.sub(o.0), self.1.sub(o.1))
    }
    #[inline(always)]
    unsafe fn max(self, o: Self) -> Self {
        Pair(self.0.max(o.0), self.1.max(o.1))
    }
    #[inline(always)]
    unsafe fn min(self, o: Self) -> Self {
        Pair(self.0.min(o.0), self.1.min(o.1))
    }
}

/// Four lanes in plain code (the fallback without x86 SIMD; LLVM vectorises it for SSE2
/// or NEON).
#[derive(Clone, Copy)]
pub struct Portable4([f32; 4]);

impl Simd for Portable4 {
    const N: usize = 4;
    #[inline(always)]
    unsafe fn zero() -> Self {
        Portable4([0.0; 4])
    }
    #[inline(always)]
    unsafe fn splat(v: f32) -> Self {
        Portable4([v; 4])
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        Portable4(std::ptr::read_unaligned(p as *const [f32; 4]))
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        std::ptr::write_unaligned(p as *mut [f32; 4], self.0)
    }
    #[inline(always)]
    unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
        Portable4(std::array::from_fn(|i| a.0[i] * b.0[i] + c.0[i]))
    }
    #[inline(always)]
    unsafe fn add(self, o: Self) -> Self {
        Portable4(std::array::from_fn(|i| self.0[i] + o.0[i]))
    }
    #[inline(always)]
    unsafe fn sub(self, o: Self) -> Self {
        Portable4(std::array::from_fn(|i| self.0[i] - o.0[i]))
    }
    #[inline(always)]
    unsafe fn max(self, o: Self) -> Self {
        Portable4(std::array::from_fn(|i| self.0[i].max(o.0[i])))
    }
    #[inline(always)]
    unsafe fn min(self, o: Self) -> Self {
        Portable4(std::array::from_fn(|i| self.0[i].min(o.0[i])))
    }
}

#[cfg(target_arch = "x86_64")]
pub use x86::{F32x16, F32x4, F32x8};

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Simd;
    use std::arch::x86_64::*;

    macro_rules! simd_impl {
        ($name:ident, $t:ty, $n:expr, $zero:ident, $set1:ident, $loadu:ident, $storeu:ident,
         $fmadd:ident, $add:ident, $sub:ident, $max:ident, $min:ident) => {
            /// One register of the width in the name; its methods are only called from
            /// functions compiled with the matching target features.
            #[derive(Clone, Copy)]
            pub struct $name($t);

            impl Simd for $name {
                const N: usize = $n;
                #[inline(always)]
                unsafe fn zero() -> Self {
                    $name($zero())
                }
                #[inline(always)]
                unsafe fn splat(v: f32) -> Self {
                    $name($set1(v))
                }
                #[inline(always)]
                unsafe fn load(p: *const f32) -> Self {
                    $name($loadu(p))
                }
                #[inline(always)]
                unsafe fn store(self, p: *mut f32) {
                    $storeu(p, self.0)
                }
                #[inline(always)]
                unsafe fn fma(a: Self, b: Self, c: Self) -> Self {
                    $name($fmadd(a.0, b.0, c.0))
                }
                #[inline(always)]
                unsafe fn add(self, o: Self) -> Self {
                    $name($add(self.0, o.0))
                }
                #[inline(always)]
                unsafe fn sub(self, o: Self) -> Self {
                    $name($sub(self.0, o.0))
                }
                #[inline(always)]
                unsafe fn max(self, o: Self) -> Self {
                    $name($max(self.0, o.0))
                }
                #[inline(always)]
                unsafe fn min(self, o: Self) -> Self {
                    $name($min(self.0, o.0))
                }
            }
        };
    }

    simd_impl!(
        F32x16,
        __m512,
        16,
        _mm512_setzero_ps,
        _mm512_set1_ps,
        _mm512_loadu_ps,
        _mm512_storeu_ps,
        _mm512_fmadd_ps,
        _mm512_add_ps,
        _mm512_sub_ps,
        _mm512_max_ps,
        _mm512_min_ps
    );
    simd_impl!(
        F32x8,
        __m256,
        8,
        _mm256_setzero_ps,
        _mm256_set1_ps,
        _mm256_loadu_ps,
        _mm256_storeu_ps,
        _mm256_fmadd_ps,
        _mm256_add_ps,
        _mm256_sub_ps,
        _mm256_max_ps,
        _mm256_min_ps
    );
    simd_impl!(
        F32x4,
        __m128,
        4,
        _mm_setzero_ps,
        _mm_set1_ps,
        _mm_loadu_ps,
        _mm_storeu_ps,
        _mm_fmadd_ps,
        _mm_add_ps,
        _mm_sub_ps,
        _mm_max_ps,
        _mm_min_ps
    );
}
