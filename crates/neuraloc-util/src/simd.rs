//! How far up the instruction sets the hand-written kernels may go, as the environment caps
//! it: `NEURALOC_SIMD=avx2` stops them at AVX2 + FMA, `NEURALOC_SIMD=baseline` keeps them on
//! portable code (to compare speeds, or to run the other paths). The convolutions and the
//! matching graph's scores each pick their best kernel below this cap; it is read here once,
//! so that both read it alike.

use std::sync::OnceLock;

/// The highest instruction set allowed, lowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum SimdCap {
    /// Portable code only.
    Baseline,
    /// Up to AVX2 + FMA.
    Avx2,
    /// Whatever the CPU has (no cap set, or a value other than the two above).
    Any,
}

/// The cap `NEURALOC_SIMD` sets, read on the first call.
pub fn simd_cap() -> SimdCap {
    static CAP: OnceLock<SimdCap> = OnceLock::new();
    *CAP.get_or_init(|| parse(std::env::var("NEURALOC_SIMD").ok().as_deref()))
}

fn parse(value: Option<&str>) -> SimdCap {
    match value {
        Some("baseline") => SimdCap::Baseline,
        Some("avx2") => SimdCap::Avx2,
        _ => SimdCap::Any,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_caps_are_read_and_anything_else_is_no_cap() {
        assert_eq!(parse(Some("baseline")), SimdCap::Baseline);
        assert_eq!(parse(Some("avx2")), SimdCap::Avx2);
        assert_eq!(parse(Some("avx512")), SimdCap::Any);
        assert_eq!(parse(None), SimdCap::Any);
        assert!(SimdCap::Baseline < SimdCap::Avx2 && SimdCap::Avx2 < SimdCap::Any);
    }
}
