//! Winograd F(4x4, 3x3) for the stride-1 3x3 layers of [`super::BorderedConv`] (Lavin & Gray,
//! "Fast Algorithms for Convolutional Neural Networks", 2016).
//!
//! Why: those layers are most of XFeat's time, and the direct kernel of `tiles` already runs
//! them near the cores' FMA peak (about 80 % for the 64-channel layers at 1/8 resolution), so
//! only fewer multiplications make them faster. A 4x4 block of outputs from a 6x6 block of
//! inputs takes 36 products per input-output channel pair instead of 144 (4x fewer):
//! - the input tile is transformed, `V = B^T d B` (a few multiply-adds per value, per
//!   channel);
//! - the 36 positions of the transformed tiles are 36 independent matrix products
//!   `M[xi] = V[xi] x U[xi]` over the channels, `U = G g G^T` the weights transformed once
//!   when the layer is built; they run on the register-tiled kernel of `tiles` (one tap);
//! - the output tile is `Y = A^T M A`, then bias, activation and the residual, as the direct
//!   kernel's epilogue does.
//!
//! F(4x4) rather than F(2x2, 3x3) (16 products for 4 outputs, 2.25x fewer than direct): 44 %
//! fewer products again. Measured on a noisy 2-core machine (2026-12-24): XFeat alone, the
//! least CPU of six interleaved `neuraloc bench features` runs, 39.3 -> 36.4 ms; inside a
//! redkitchen query (`neuraloc bench localize`, seven interleaved pairs) XFeat was faster in
//! six, its median over the pairs 41.7 -> 38.0 ms, the query's 70.7 -> 67.2 ms. The dev
//! split's 500 poses keep their figures (14 moved, by 5 mm at most).
//!
//! Tiles are processed in chunks of a dozen to a few dozen, whose transformed inputs and
//! products stay in the core's L2 cache, one chunk per rayon task, with each worker thread's
//! scratch kept from call to call. The transforms work on 8 channels at a time, so layers
//! qualify when their input and stored output channels are multiples of 8 (XFeat's 24-, 64-
//! and 128-channel ones). The arithmetic differs from the direct sum only by rounding, but
//! F(4x4, 3x3)'s transforms have coefficients up to 8 (and 1/24 in `G`), so the error is about
//! 1e-5 of the layer's largest output instead of a few ulps of each sum (XFeat's keypoints
//! and descriptors still match the reference fixtures).

use rayon::prelude::*;

use super::lanes::{self, Simd};
use super::tiles::{plan, run_row_dispatch, Row, TileIsa};

/// Outputs per side of a tile: 4x4 outputs from a 6x6 block of inputs.
const OUT: usize = 4;
/// Inputs per side of a tile.
const IN: usize = OUT + 2;
/// Positions of a transformed 6x6 tile.
const XI: usize = IN * IN;

/// Lanes of the transforms (channels handled together).
const LANES: usize = 8;

/// `G` of F(4x4, 3x3) (interpolation points 0, +-1, +-2 and infinity): the 3x3 kernel `g`
/// becomes `G g G^T`, 6x6.
const G: [[f64; 3]; IN] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

thread_local! {
    /// A worker thread's transformed inputs and products, kept from call to call (freshly
    /// allocated, a few hundred KB would be mapped and zeroed per chunk).
    static SCRATCH: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// The transformed weights of one layer.
#[derive(Clone, Debug)]
pub(super) struct Winograd {
    cin: usize,
    /// Stored output channels (a multiple of 8).
    cs: usize,
    /// `[xi][cin][cs]`, `U = G g G^T` for every input-output channel pair.
    u: Vec<f32>,
    /// The bias of the products: zero (the layer's bias is added after the output transform).
    zeros: Vec<f32>,
}

impl Winograd {
    /// Whether a layer of `cin` inputs and `cs` stored outputs can use it.
    pub(super) fn fits(cin: usize, cs: usize) -> bool {
        cin.is_multiple_of(LANES) && cs.is_multiple_of(LANES)
    }

    /// From the direct kernel's weights, `[tap][cin][cs]` (tap = 3 ky + kx).
    pub(super) fn new(weight: &[f32], cin: usize, cs: usize) -> Self {
        assert!(
            Self::fits(cin, cs) && weight.len() == 9 * cin * cs,
            "winograd weights"
        );
        let mut u = vec![0f32; XI * cin * cs];
        for ci in 0..cin {
            for co in 0..cs {
                let g = |ky: usize, kx: usize| weight[((3 * ky + kx) * cin + ci) * cs + co] as f64;
                // (G g): 6x3, then (G g) G^T: 6x6.
                let mut gg = [[0f64; 3]; IN];
                for (r, row) in gg.iter_mut().enumerate() {
                    for (kx, v) in row.iter_mut().enumerate() {
                        *v = (0..3).map(|ky| G[r][ky] * g(ky, kx)).sum();
                    }
                }
                for (r, ggr) in gg.iter().enumerate() {
                    for (c, gc) in G.iter().enumerate() {
                        let v: f64 = (0..3).map(|l| ggr[l] * gc[l]).sum();
                        u[((r * IN + c) * cin + ci) * cs + co] = v as f32;
                    }
                }
            }
        }
        Self {
            cin,
            cs,
            u,
            zeros: vec![0.0; cs],
        }
    }

    /// Tiles per chunk: a multiple of the product kernel's tile widths of 4 and 6 pixels,
    /// and small enough that a chunk's transformed inputs and products (36 x tiles x
    /// channels) stay within a core's L2 (half a megabyte at most).
    fn chunk_tiles(&self) -> usize {
        match self.cin + self.cs {
            0..=64 => 48,
            65..=128 => 24,
            _ => 12,
        }
    }

    /// The layer over a bordered input into a bordered output of the same size: `out =
    /// clamp(conv + bias, lo, hi) (+ residual after the clamp)`.
    ///
    /// # Safety
    /// `input` is a bordered map of `h x w` pixels of `cin` channels (`(h + 2) (w + 2) cin`
    /// values), `out` and `residual` bordered maps of `h x w` pixels of `cs` channels, `out`
    /// not aliased, `bias` of `cs` values, and `isa` supported by this CPU.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn forward(
        &self,
        isa: TileIsa,
        input: &[f32],
        (h, w): (usize, usize),
        bias: &[f32],
        (lo, hi): (f32, f32),
        residual: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let (cin, cs) = (self.cin, self.cs);
        debug_assert!(
            input.len() == (h + 2) * (w + 2) * cin
                && out.len() == (h + 2) * (w + 2) * cs
                && residual.is_none_or(|r| r.len() == out.len())
                && bias.len() == cs
        );
        let (th, tw) = (h.div_ceil(OUT), w.div_ceil(OUT));
        let tiles = th * tw;
        let chunk = self.chunk_tiles();
        let plan = plan(cs, isa);
        let layer = Layer {
            wg: self,
            plan: &plan,
            input: input.as_ptr(),
            h,
            w,
            tw,
            chunk,
            bias: bias.as_ptr(),
            lo,
            hi,
            residual: residual.map(|r| r.as_ptr()),
            out: out.as_mut_ptr(),
        };
        let layer = &layer;
        (0..tiles.div_ceil(chunk)).into_par_iter().for_each(|c| {
            let first = c * chunk;
            let n = chunk.min(tiles - first);
            let mut scratch = SCRATCH.take();
            let need = XI * chunk * (cin + cs);
            if scratch.len() < need {
                scratch.resize(need, 0.0);
            }
            let (v, m) = scratch[..need].split_at_mut(XI * chunk * cin);
            // SAFETY: the caller's guarantees on the maps, the chunk's tiles lie inside them,
            // `v` and `m` hold 16 x `chunk` rows of `cin` and `cs` values, and chunks write
            // disjoint output pixels.
            unsafe { layer.chunk(isa, &mut Chunk { first, n, v, m }) };
            SCRATCH.set(scratch);
        });
    }
}

/// One call's data, shared by its chunks.
struct Layer<'a> {
    wg: &'a Winograd,
    plan: &'a [(usize, super::tiles::TileShape)],
    input: *const f32,
    h: usize,
    w: usize,
    /// Tiles per row.
    tw: usize,
    chunk: usize,
    bias: *const f32,
    lo: f32,
    hi: f32,
    residual: Option<*const f32>,
    out: *mut f32,
}

// SAFETY: the pointers are read (input, bias, residual) or written at pixels no two chunks
// share (out), for the duration of one `forward` call.
unsafe impl Sync for Layer<'_> {}

/// Tiles `first..first + n` (row-major over the tile grid) and their scratch: the transformed
/// inputs `v` (`[xi][chunk][cin]`) and the products `m` (`[xi][chunk][cs]`).
struct Chunk<'s> {
    first: usize,
    n: usize,
    v: &'s mut [f32],
    m: &'s mut [f32],
}

impl Layer<'_> {
    /// One chunk of tiles: transform, multiply, transform back.
    unsafe fn chunk(&self, isa: TileIsa, c: &mut Chunk<'_>) {
        transforms(isa, self, c, Stage::Input);
        let (v, m, n) = (&mut *c.v, &mut *c.m, c.n);
        let (cin, cs, chunk) = (self.wg.cin, self.wg.cs, self.chunk);
        for xi in 0..XI {
            let row = Row {
                cin,
                cs,
                in_px: cin,
                weight: &self.wg.u[xi * cin * cs..(xi + 1) * cin * cs],
                bias: &self.wg.zeros,
                residual_first: false,
                plan: self.plan,
                taps: &[0],
                input: v[xi * chunk * cin..].as_ptr(),
                out: m[xi * chunk * cs..].as_mut_ptr(),
                residual: None,
                ow: n,
                lo: f32::NEG_INFINITY,
                hi: f32::INFINITY,
            };
            // SAFETY: `n` rows of `cin` transformed inputs at `input`, `n` rows of `cs`
            // products at `out`, the weights `[cin][cs]`.
            run_row_dispatch(isa, &row);
        }
        transforms(isa, self, c, Stage::Output);
    }
}

#[derive(Clone, Copy)]
enum Stage {
    Input,
    Output,
}

/// The input or output transforms of a chunk, with the 8-lane vectors of `isa`.
unsafe fn transforms(isa: TileIsa, l: &Layer<'_>, c: &mut Chunk<'_>, stage: Stage) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(l: &Layer<'_>, c: &mut Chunk<'_>, stage: Stage) {
            run_transforms::<lanes::F32x8>(l, c, stage)
        }
        if isa != TileIsa::Portable {
            return avx2(l, c, stage);
        }
    }
    let _ = isa;
    run_transforms::<lanes::Pair<lanes::Portable4>>(l, c, stage)
}

#[inline(always)]
unsafe fn run_transforms<S: Simd>(l: &Layer<'_>, c: &mut Chunk<'_>, stage: Stage) {
    debug_assert_eq!(S::N, LANES);
    let (first, v, m) = (c.first, &mut *c.v, &*c.m);
    for k in 0..c.n {
        let (ty, tx) = ((first + k) / l.tw, (first + k) % l.tw);
        match stage {
            Stage::Input => {
                for ch in (0..l.wg.cin).step_by(LANES) {
                    input_tile::<S>(l, ty, tx, ch, v.as_mut_ptr().add(k * l.wg.cin + ch));
                }
            }
            Stage::Output => {
                for ch in (0..l.wg.cs).step_by(LANES) {
                    output_tile::<S>(l, ty, tx, ch, m.as_ptr().add(k * l.wg.cs + ch));
                }
            }
        }
    }
}

/// `V = B^T d B` of tile (tx, ty), channels `c..c + 8`, written at `v` for position 0 and
/// `chunk * cin` values further for each next position.
#[inline(always)]
unsafe fn input_tile<S: Simd>(l: &Layer<'_>, ty: usize, tx: usize, c: usize, v: *mut f32) {
    let cin = l.wg.cin;
    let row_len = (l.w + 2) * cin;
    // The tile reads bordered rows and columns 4 t .. 4 t + 5; past the border (the last tile
    // of a side that is not a multiple of 4) reads as zero.
    let (rows, cols) = ((l.h + 2 - OUT * ty).min(IN), (l.w + 2 - OUT * tx).min(IN));
    let base = l.input.add(OUT * ty * row_len + OUT * tx * cin + c);
    let mut d = [[S::zero(); IN]; IN];
    for (i, di) in d.iter_mut().enumerate().take(rows) {
        for (j, dij) in di.iter_mut().enumerate().take(cols) {
            *dij = S::load(base.add(i * row_len + j * cin));
        }
    }
    // B^T d over the rows, then the same over the columns.
    let mut t = [[S::zero(); IN]; IN];
    for j in 0..IN {
        let col = b_transpose::<S>([d[0][j], d[1][j], d[2][j], d[3][j], d[4][j], d[5][j]]);
        for (i, x) in col.into_iter().enumerate() {
            t[i][j] = x;
        }
    }
    let step = l.chunk * cin;
    for (i, ti) in t.iter().enumerate() {
        for (j, x) in b_transpose::<S>(*ti).into_iter().enumerate() {
            x.store(v.add((i * IN + j) * step));
        }
    }
}

/// `B^T d` of F(4x4, 3x3) for one line of six inputs:
/// `4 d0 - 5 d2 + d4`, `-4 (d1 + d2) + d3 + d4`, `4 (d1 - d2) + d4 - d3`,
/// `-2 (d1 - d3) + d4 - d2`, `2 (d1 - d3) + d4 - d2`, `4 d1 - 5 d3 + d5`.
#[inline(always)]
unsafe fn b_transpose<S: Simd>(d: [S; IN]) -> [S; IN] {
    let (two, four) = (S::splat(2.0), S::splat(4.0));
    let (minus_two, minus_four, minus_five) = (S::splat(-2.0), S::splat(-4.0), S::splat(-5.0));
    let d4_d2 = d[4].sub(d[2]);
    let d1_d3 = d[1].sub(d[3]);
    [
        S::fma(minus_five, d[2], S::fma(four, d[0], d[4])),
        S::fma(minus_four, d[1].add(d[2]), d[3].add(d[4])),
        S::fma(four, d[1].sub(d[2]), d[4].sub(d[3])),
        S::fma(minus_two, d1_d3, d4_d2),
        S::fma(two, d1_d3, d4_d2),
        S::fma(minus_five, d[3], S::fma(four, d[1], d[5])),
    ]
}

/// `Y = A^T M A` of tile (tx, ty), channels `c..c + 8`, from the products at `m` (position 0,
/// `chunk * cs` values further for each next position), with the epilogue, into the output.
#[inline(always)]
unsafe fn output_tile<S: Simd>(l: &Layer<'_>, ty: usize, tx: usize, c: usize, m: *const f32) {
    let cs = l.wg.cs;
    let step = l.chunk * cs;
    let mut p = [[S::zero(); IN]; IN];
    for (i, pi) in p.iter_mut().enumerate() {
        for (j, pij) in pi.iter_mut().enumerate() {
            *pij = S::load(m.add((i * IN + j) * step));
        }
    }
    // A^T p over the rows, then the same over the columns.
    let mut s = [[S::zero(); IN]; OUT];
    for j in 0..IN {
        let col = a_transpose::<S>([p[0][j], p[1][j], p[2][j], p[3][j], p[4][j], p[5][j]]);
        for (i, x) in col.into_iter().enumerate() {
            s[i][j] = x;
        }
    }
    let bias = S::load(l.bias.add(c));
    let (lo, hi) = (S::splat(l.lo), S::splat(l.hi));
    let row_len = (l.w + 2) * cs;
    for (i, si) in s.iter().enumerate() {
        let oy = OUT * ty + i;
        if oy >= l.h {
            break;
        }
        for (j, yj) in a_transpose::<S>(*si).into_iter().enumerate() {
            let ox = OUT * tx + j;
            if ox >= l.w {
                break;
            }
            let o = (oy + 1) * row_len + (ox + 1) * cs + c;
            let mut val = yj.add(bias).max(lo).min(hi);
            if let Some(r) = l.residual {
                val = val.add(S::load(r.add(o)));
            }
            val.store(l.out.add(o));
        }
    }
}

/// `A^T m` of F(4x4, 3x3) for one line of six products: `m0 + (m1 + m2) + (m3 + m4)`,
/// `(m1 - m2) + 2 (m3 - m4)`, `(m1 + m2) + 4 (m3 + m4)`, `(m1 - m2) + 8 (m3 - m4) + m5`.
#[inline(always)]
unsafe fn a_transpose<S: Simd>(m: [S; IN]) -> [S; OUT] {
    let (sum12, dif12) = (m[1].add(m[2]), m[1].sub(m[2]));
    let (sum34, dif34) = (m[3].add(m[4]), m[3].sub(m[4]));
    [
        m[0].add(sum12).add(sum34),
        S::fma(S::splat(2.0), dif34, dif12),
        S::fma(S::splat(4.0), sum34, sum12),
        S::fma(S::splat(8.0), dif34, dif12).add(m[5]),
    ]
}
