//! The register-tiled kernel behind [`super::BorderedConv`] and the plain-HWC helpers of
//! `bordered`: a tile of `P` consecutive output pixels x one block of output channels
//! accumulates in SIMD registers (output channels in the lanes) over the taps and input
//! channels; every input value is one broadcast, every weight vector is loaded once per tile.
//! With a single tap at offset 0 it is a matrix product of `n` rows of `cin` values by a
//! `[cin][cs]` matrix, which is how the Winograd layers (`winograd`) multiply their transformed
//! tiles. Bias, activation and an optional residual happen in the tile's epilogue.

use super::lanes;
use super::simd::{isa, Isa};

/// The instruction set the tiles are compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum TileIsa {
    /// AVX-512 F + VL (32 vector registers) with FMA.
    Avx512,
    Avx2,
    Portable,
}

/// Which registers one tile uses: a block of output channels and the pixels per tile.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum TileShape {
    /// 64 channels in 4 wide vectors, 6 pixels (AVX-512: 24 accumulators of 32 registers).
    W4,
    /// 16 channels in 1 wide vector, 8 pixels.
    W1,
    /// 16 channels in 2 medium (8-lane) vectors, 6 pixels (AVX2: 12 of 16 registers).
    M2,
    /// 24 channels in 3 medium vectors, 4 pixels.
    M3,
    /// 24 channels in 3 medium vectors, 8 pixels (AVX-512 VL: 24 of 32 ymm registers).
    M3x8,
    /// 8 channels in 1 medium vector, 8 pixels.
    M1,
    /// 4 channels in 1 narrow (4-lane) vector, 8 pixels.
    N1,
}

impl TileShape {
    fn channels(self) -> usize {
        match self {
            TileShape::W4 => 64,
            TileShape::W1 | TileShape::M2 => 16,
            TileShape::M3 | TileShape::M3x8 => 24,
            TileShape::M1 => 8,
            TileShape::N1 => 4,
        }
    }
}

/// Stored output channels: a multiple of 8 (4 for up to 4 channels), so that every block of
/// the plan is whole.
pub(super) fn storage_channels(c: usize) -> usize {
    if c <= 4 {
        4
    } else {
        c.next_multiple_of(8)
    }
}

/// The blocks `(first channel, kind)` covering `c` (a storage channel count) for an ISA.
pub(super) fn plan(c: usize, isa: TileIsa) -> Vec<(usize, TileShape)> {
    let wide = isa == TileIsa::Avx512;
    let mut out = Vec::new();
    let mut co = 0;
    let mut push = |kind: TileShape, co: &mut usize| {
        out.push((*co, kind));
        *co += kind.channels();
    };
    if c - co == 24 {
        push(if wide { TileShape::M3x8 } else { TileShape::M3 }, &mut co);
    }
    if wide {
        while c - co >= 64 {
            push(TileShape::W4, &mut co);
        }
        while c - co >= 16 {
            push(TileShape::W1, &mut co);
        }
    } else {
        while c - co >= 16 {
            push(TileShape::M2, &mut co);
        }
    }
    if c - co >= 8 {
        push(TileShape::M1, &mut co);
    }
    if c - co >= 4 {
        push(TileShape::N1, &mut co);
    }
    debug_assert_eq!(co, c);
    out
}

#[derive(Clone, Copy)]
pub(super) struct SendPtr(pub(super) *mut f32);
// SAFETY: each task writes a disjoint set of output rows.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

/// One output row's work. `input` points at bordered input row `stride * oy`, column 0, and
/// the `k` rows from there are readable; `out` (and `residual`) at interior pixel 0 of the
/// output row, `ow * cout_storage` values.
pub(super) struct Row<'a> {
    /// Input channels, stored output channels, input values between consecutive output
    /// pixels, weights `[tap][cin][cs]` and bias `[cs]`.
    pub(super) cin: usize,
    pub(super) cs: usize,
    pub(super) in_px: usize,
    pub(super) weight: &'a [f32],
    pub(super) bias: &'a [f32],
    /// Whether the residual is added before the activation (MobileNetV2) or after (XFeat).
    pub(super) residual_first: bool,
    pub(super) plan: &'a [(usize, TileShape)],
    pub(super) taps: &'a [usize],
    pub(super) input: *const f32,
    pub(super) out: *mut f32,
    pub(super) residual: Option<*const f32>,
    pub(super) ow: usize,
    pub(super) lo: f32,
    pub(super) hi: f32,
}

/// The best tile ISA of this CPU, under `NEURALOC_SIMD`'s cap (see `neuraloc_util::simd`).
pub(super) fn tile_isa() -> TileIsa {
    static ISA: std::sync::OnceLock<TileIsa> = std::sync::OnceLock::new();
    *ISA.get_or_init(|| match isa() {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if is_x86_feature_detected!("avx512vl") => TileIsa::Avx512,
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx2Fma => TileIsa::Avx2,
        Isa::Baseline => TileIsa::Portable,
    })
}

/// # Safety
/// `isa` must be supported by the CPU and `row` valid as documented on [`Row`].
pub(super) unsafe fn run_row_dispatch(isa: TileIsa, row: &Row<'_>) {
    #[cfg(target_arch = "x86_64")]
    {
        use lanes::{F32x16, F32x4, F32x8, Pair};
        #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
        unsafe fn avx512(row: &Row<'_>) {
            run_row::<F32x16, F32x8, F32x4>(row)
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(row: &Row<'_>) {
            run_row::<Pair<F32x8>, F32x8, F32x4>(row)
        }
        match isa {
            TileIsa::Avx512 => return avx512(row),
            TileIsa::Avx2 => return avx2(row),
            TileIsa::Portable => {}
        }
    }
    use lanes::{Pair, Portable4};
    let _ = isa;
    run_row::<Pair<Pair<Portable4>>, Pair<Portable4>, Portable4>(row)
}

/// Every block of the plan over the pixels of one output row.
#[inline(always)]
unsafe fn run_row<W: lanes::Simd, M: lanes::Simd, N: lanes::Simd>(r: &Row<'_>) {
    for &(co, kind) in r.plan {
        match kind {
            TileShape::W4 => row_block::<W, 4, 6>(r, co),
            TileShape::W1 => row_block::<W, 1, 8>(r, co),
            TileShape::M2 => row_block::<M, 2, 6>(r, co),
            TileShape::M3 => row_block::<M, 3, 4>(r, co),
            TileShape::M3x8 => row_block::<M, 3, 8>(r, co),
            TileShape::M1 => row_block::<M, 1, 8>(r, co),
            TileShape::N1 => row_block::<N, 1, 8>(r, co),
        }
    }
}

/// One block of output channels over a row: whole tiles of `P` pixels, then single pixels.
#[inline(always)]
unsafe fn row_block<S: lanes::Simd, const NV: usize, const P: usize>(r: &Row<'_>, co: usize) {
    let (in_px, out_px) = (r.in_px, r.cs);
    let mut ox = 0;
    while ox + P <= r.ow {
        tile::<S, NV, P>(r, co, ox, in_px, out_px);
        ox += P;
    }
    while ox < r.ow {
        tile::<S, NV, 1>(r, co, ox, in_px, out_px);
        ox += 1;
    }
}

/// `P` output pixels from `ox` on x `NV` vectors of channels from `co` on, in registers.
#[inline(always)]
unsafe fn tile<S: lanes::Simd, const NV: usize, const P: usize>(
    r: &Row<'_>,
    co: usize,
    ox: usize,
    in_px: usize,
    out_px: usize,
) {
    let (cin, cs) = (r.cin, r.cs);
    let w = r.weight.as_ptr().add(co);
    let mut acc = [[S::zero(); NV]; P];
    for v in 0..NV {
        let b = S::load(r.bias.as_ptr().add(co + v * S::N));
        for a in acc.iter_mut() {
            a[v] = b;
        }
    }
    let inp = r.input.add(ox * in_px);
    for (t, &toff) in r.taps.iter().enumerate() {
        let ip = inp.add(toff);
        let wt = w.add(t * cin * cs);
        for ci in 0..cin {
            let mut wv = [S::zero(); NV];
            for (v, x) in wv.iter_mut().enumerate() {
                *x = S::load(wt.add(ci * cs + v * S::N));
            }
            for (p, a) in acc.iter_mut().enumerate() {
                let x = S::splat(*ip.add(p * in_px + ci));
                for v in 0..NV {
                    a[v] = S::fma(x, wv[v], a[v]);
                }
            }
        }
    }
    let (lo, hi) = (S::splat(r.lo), S::splat(r.hi));
    for (p, a) in acc.iter().enumerate() {
        let o = (ox + p) * out_px + co;
        for (v, &y) in a.iter().enumerate() {
            let mut y = y;
            match r.residual {
                Some(res) if r.residual_first => {
                    y = y.add(S::load(res.add(o + v * S::N))).max(lo).min(hi);
                }
                Some(res) => y = y.max(lo).min(hi).add(S::load(res.add(o + v * S::N))),
                None => y = y.max(lo).min(hi),
            }
            y.store(r.out.add(o + v * S::N));
        }
    }
}
