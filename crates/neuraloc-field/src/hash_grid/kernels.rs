//! The hash encoding's hot loops: forward gather, backward scatter into the tables, and the
//! gradient w.r.t. the points. Points are processed in blocks, and within a block level by level,
//! so that one level's table stays in cache while a few thousand points visit it.

// The 8-corner loops index several parallel arrays by corner number, as the maths reads.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;

use super::{HashGrid, LevelLayout, FEATURES_PER_LEVEL};

/// Points per block of the level-by-level sweeps: the block's coordinates (12 B each) and its
/// output rows stay in L2 next to one level's table while the levels are swept.
const MIN_CHUNK: usize = 256;
const MAX_CHUNK: usize = 8192;
/// Points per block of the backward scatter: a training batch's geometry samples in one block,
/// so each level's gradient table is brought into cache once per call.
const BLOCK: usize = 16384;

const PRIME_Y: u32 = 2_654_435_761;
const PRIME_Z: u32 = 805_459_861;

/// Where a point falls in one level: the 8 table entries of its cell and the trilinear weights'
/// factors. Every index is below the level's `size`: dense levels clamp the cell to
/// `dims - 2` per axis so the far corner is at most `size - 1`, hashed ones are masked.
struct Cell {
    /// Table entries of corner `k` (bit 0: +x, bit 1: +y, bit 2: +z).
    idx: [u32; 8],
    /// Fractional position in the cell per axis, in [0, 1].
    frac: [f32; 3],
    /// d(grid position)/d(world position) per axis: the level scale, or 0 where clamped.
    dpos: [f32; 3],
}

/// A level's view of the box: its origin and its far corner in grid units.
#[derive(Clone, Copy)]
struct Frame {
    min: [f32; 3],
    hi: [f32; 3],
}

impl Frame {
    fn new(grid: &HashGrid, lv: &LevelLayout) -> Self {
        let e = grid.bounds.extent();
        // The far side of the box, not the last vertex (which lies up to a cell beyond it):
        // clamping is onto the box.
        let hi = std::array::from_fn(|a| (e[a] * lv.scale).min((lv.dims[a] - 1) as f32));
        Frame {
            min: grid.bounds.min,
            hi,
        }
    }
}

#[inline(always)]
fn locate<const DENSE: bool>(lv: &LevelLayout, fr: &Frame, p: &[f32]) -> Cell {
    let mut c = [0u32; 3];
    let mut frac = [0f32; 3];
    let mut dpos = [0f32; 3];
    for a in 0..3 {
        let hi = fr.hi[a];
        let raw = (p[a] - fr.min[a]) * lv.scale;
        let pos = raw.clamp(0.0, hi);
        // The last vertex belongs to the last cell (frac = 1), so the +1 corner stays in range.
        let ci = (pos as u32).min(lv.dims[a] - 2);
        c[a] = ci;
        frac[a] = pos - ci as f32;
        dpos[a] = if raw >= 0.0 && raw <= hi {
            lv.scale
        } else {
            0.0
        };
    }
    let mut idx = [0u32; 8];
    if DENSE {
        let sy = lv.dims[0];
        let sz = lv.dims[0] * lv.dims[1];
        let base = c[0] + c[1] * sy + c[2] * sz;
        for (k, v) in idx.iter_mut().enumerate() {
            let k = k as u32;
            *v = base + (k & 1) + ((k >> 1) & 1) * sy + (k >> 2) * sz;
        }
    } else {
        let mask = lv.size as u32 - 1;
        let hx = [c[0], c[0] + 1];
        let hy = [c[1].wrapping_mul(PRIME_Y), (c[1] + 1).wrapping_mul(PRIME_Y)];
        let hz = [c[2].wrapping_mul(PRIME_Z), (c[2] + 1).wrapping_mul(PRIME_Z)];
        for (k, v) in idx.iter_mut().enumerate() {
            *v = (hx[k & 1] ^ hy[(k >> 1) & 1] ^ hz[k >> 2]) & mask;
        }
    }
    Cell { idx, frac, dpos }
}

/// Trilinear weight of each corner.
#[inline(always)]
fn weights(f: &[f32; 3]) -> [f32; 8] {
    let wx = [1.0 - f[0], f[0]];
    let wy = [1.0 - f[1], f[1]];
    let wz = [1.0 - f[2], f[2]];
    let mut w = [0f32; 8];
    for (k, v) in w.iter_mut().enumerate() {
        *v = wx[k & 1] * wy[(k >> 1) & 1] * wz[k >> 2];
    }
    w
}

/// The table of level `l` as `[entry][feature]` pairs.
#[inline(always)]
fn level_table<'a>(grid: &'a HashGrid, lv: &LevelLayout) -> &'a [[f32; 2]] {
    let t =
        &grid.params[lv.offset * FEATURES_PER_LEVEL..(lv.offset + lv.size) * FEATURES_PER_LEVEL];
    bytemuck::cast_slice(t)
}

/// Runs `$body` (a call of an `#[inline(always)]` level kernel) compiled for AVX2 + FMA when
/// the CPU has them (found at run time, so the binary stays portable), else for the baseline
/// target. The kernels are scalar per point; the wider target lets LLVM vectorise the 8-corner
/// index and weight arithmetic and fuse the multiply-adds.
macro_rules! dispatch {
    ($name:ident ( $($arg:ident : $ty:ty),* ) => $body:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            unsafe fn $name($($arg: $ty),*) {
                $body
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the features were detected on this CPU.
                unsafe { $name($($arg),*) };
            } else {
                $body
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $body
        }
    }};
}

/// Column `2l, 2l+1` of every output row of a block.
#[inline(always)]
fn encode_level<const DENSE: bool>(
    lv: &LevelLayout,
    fr: &Frame,
    table: &[[f32; 2]],
    pts: &[f32],
    out: &mut [f32],
    dim: usize,
    l: usize,
) {
    for (p, o) in pts.chunks_exact(3).zip(out.chunks_exact_mut(dim)) {
        let cell = locate::<DENSE>(lv, fr, p);
        let w = weights(&cell.frac);
        let mut acc = [0f32; 2];
        for k in 0..8 {
            // SAFETY: `locate` returns indices below the level's size (see there).
            let e = unsafe { table.get_unchecked(cell.idx[k] as usize) };
            acc[0] += w[k] * e[0];
            acc[1] += w[k] * e[1];
        }
        o[2 * l] = acc[0];
        o[2 * l + 1] = acc[1];
    }
}

/// Scatter-adds one block's gradient of level `l` into the level's gradient table `g`.
#[inline(always)]
fn scatter_level<const DENSE: bool>(
    lv: &LevelLayout,
    fr: &Frame,
    g: &mut [[f32; 2]],
    pts: &[f32],
    dout: &[f32],
    dim: usize,
    l: usize,
) {
    for (p, d) in pts.chunks_exact(3).zip(dout.chunks_exact(dim)) {
        let (d0, d1) = (d[2 * l], d[2 * l + 1]);
        if d0 == 0.0 && d1 == 0.0 {
            continue;
        }
        let cell = locate::<DENSE>(lv, fr, p);
        let w = weights(&cell.frac);
        for k in 0..8 {
            // SAFETY: `locate` returns indices below the level's size, and `g` is this
            // level's gradient, `size` entries long.
            let e = unsafe { g.get_unchecked_mut(cell.idx[k] as usize) };
            e[0] += w[k] * d0;
            e[1] += w[k] * d1;
        }
    }
}

/// Adds level `l`'s contribution to the gradient w.r.t. the points of a block.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn point_grad_level<const DENSE: bool>(
    lv: &LevelLayout,
    fr: &Frame,
    table: &[[f32; 2]],
    pts: &[f32],
    dout: &[f32],
    dp: &mut [f32],
    dim: usize,
    l: usize,
) {
    for ((p, d), dp) in pts
        .chunks_exact(3)
        .zip(dout.chunks_exact(dim))
        .zip(dp.chunks_exact_mut(3))
    {
        let (d0, d1) = (d[2 * l], d[2 * l + 1]);
        let cell = locate::<DENSE>(lv, fr, p);
        let f = cell.frac;
        // g_k: the upstream gradient projected on corner k's features.
        let mut g = [0f32; 8];
        for k in 0..8 {
            // SAFETY: as in `encode_level`.
            let e = unsafe { table.get_unchecked(cell.idx[k] as usize) };
            g[k] = e[0] * d0 + e[1] * d1;
        }
        let wx = [1.0 - f[0], f[0]];
        let wy = [1.0 - f[1], f[1]];
        let wz = [1.0 - f[2], f[2]];
        let mut df = [0f32; 3];
        for (k, &gk) in g.iter().enumerate() {
            let (bx, by, bz) = (k & 1, (k >> 1) & 1, k >> 2);
            let s = |b: usize| if b == 1 { 1.0 } else { -1.0 };
            df[0] += s(bx) * wy[by] * wz[bz] * gk;
            df[1] += wx[bx] * s(by) * wz[bz] * gk;
            df[2] += wx[bx] * wy[by] * s(bz) * gk;
        }
        for a in 0..3 {
            dp[a] += df[a] * cell.dpos[a];
        }
    }
}

#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
fn encode_block(grid: &HashGrid, pts: &[f32], out: &mut [f32], simd: bool) {
    let dim = grid.output_dim();
    #[cfg(target_arch = "x86_64")]
    if simd {
        with_relative(grid, pts, |rel, stride| {
            let n = pts.len() / 3;
            for (l, lv) in grid.levels.iter().enumerate() {
                let c = simd_level(grid, lv);
                let table = level_table(grid, lv);
                // SAFETY: AVX-512F was detected; `with_relative` pads `rel` to `stride`
                // (a multiple of the lanes), `out` holds `n` rows of `dim`, and the level's
                // table is the slice its indices address.
                unsafe {
                    if lv.dense {
                        super::simd::encode_level::<true>(&c, table, rel, stride, n, out, dim, l)
                    } else {
                        super::simd::encode_level::<false>(&c, table, rel, stride, n, out, dim, l)
                    }
                }
            }
        });
        return;
    }
    for (l, lv) in grid.levels.iter().enumerate() {
        let fr = &Frame::new(grid, lv);
        let table = level_table(grid, lv);
        if lv.dense {
            dispatch!(dense(lv: &LevelLayout, fr: &Frame, table: &[[f32; 2]], pts: &[f32], out: &mut [f32], dim: usize, l: usize)
                => encode_level::<true>(lv, fr, table, pts, out, dim, l));
        } else {
            dispatch!(hashed(lv: &LevelLayout, fr: &Frame, table: &[[f32; 2]], pts: &[f32], out: &mut [f32], dim: usize, l: usize)
                => encode_level::<false>(lv, fr, table, pts, out, dim, l));
        }
    }
}

/// The SIMD kernels' view of a level.
#[cfg(target_arch = "x86_64")]
fn simd_level(grid: &HashGrid, lv: &LevelLayout) -> super::simd::Level {
    let fr = Frame::new(grid, lv);
    super::simd::Level {
        scale: lv.scale,
        hi: fr.hi,
        cmax: std::array::from_fn(|a| lv.dims[a] - 2),
        sy: lv.dims[0],
        sz: lv.dims[0] * lv.dims[1],
        mask: (lv.size as u32).wrapping_sub(1),
    }
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    /// Per-thread buffer of [`with_relative`] (kept between calls: no allocation per block).
    static RELATIVE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on the block's points relative to the box's minimum corner, as a structure of
/// arrays padded to a multiple of the SIMD lanes (`x` at 0, `y` at `stride`, `z` at
/// `2 stride`; the padding is the corner itself, a valid point). The subtraction is the one
/// the scalar kernels do first, so both see the same values.
#[cfg(target_arch = "x86_64")]
fn with_relative<R>(grid: &HashGrid, pts: &[f32], f: impl FnOnce(&[f32], usize) -> R) -> R {
    RELATIVE.with(|buf| {
        let mut buf = buf.borrow_mut();
        let n = pts.len() / 3;
        let stride = n.next_multiple_of(super::simd::LANES);
        buf.clear();
        buf.resize(3 * stride, 0.0);
        let min = grid.bounds.min;
        let (x, rest) = buf.split_at_mut(stride);
        let (y, z) = rest.split_at_mut(stride);
        for (i, p) in pts.chunks_exact(3).enumerate() {
            x[i] = p[0] - min[0];
            y[i] = p[1] - min[1];
            z[i] = p[2] - min[2];
        }
        f(&buf, stride)
    })
}

/// Points per task: one contiguous chunk per thread (so a level's table is loaded into a
/// core's cache once per chunk and then visited by every point of it), within bounds that
/// keep the chunk's rows cache-resident next to the table.
fn chunk_points(n: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    n.div_ceil(threads)
        .clamp(MIN_CHUNK, MAX_CHUNK)
        .next_multiple_of(16)
}

/// Whether the AVX-512 kernels run on this CPU.
pub(super) fn simd_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        super::simd::available()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The forward; `simd` (only honoured where [`simd_available`]) picks the AVX-512 kernels.
pub(super) fn encode(grid: &HashGrid, points: &[f32], out: &mut [f32], simd: bool) {
    let simd = simd && simd_available();
    let dim = grid.output_dim();
    let chunk = chunk_points(points.len() / 3);
    points
        .par_chunks(chunk * 3)
        .zip(out.par_chunks_mut(chunk * dim))
        .for_each(|(pts, out)| encode_block(grid, pts, out, simd));
}

/// The table gradient; `simd` as in [`encode`] (the kernels' sums differ by rounding only).
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
pub(super) fn backward_params(
    grid: &HashGrid,
    points: &[f32],
    d_out: &[f32],
    grad: &mut [f32],
    simd: bool,
) {
    let simd = simd && simd_available();
    let dim = grid.output_dim();
    // Split the gradient into one disjoint slice per level, then deal the levels out to tasks
    // round-robin: coarse (dense, cache-resident) and fine (hashed, cache-missing) levels
    // alternate, so the tasks get similar work. Each level is accumulated in point order by a
    // single task, so the sums do not depend on the number of threads.
    let mut slices: Vec<(usize, &mut [f32])> = Vec::with_capacity(grid.levels.len());
    let mut rest = grad;
    for (l, lv) in grid.levels.iter().enumerate() {
        let (head, tail) = rest.split_at_mut(lv.size * FEATURES_PER_LEVEL);
        slices.push((l, head));
        rest = tail;
    }
    let tasks = rayon::current_num_threads().clamp(1, grid.levels.len());
    let mut groups: Vec<Vec<(usize, &mut [f32])>> = (0..tasks).map(|_| Vec::new()).collect();
    for (i, s) in slices.into_iter().enumerate() {
        groups[i % tasks].push(s);
    }
    groups.into_par_iter().for_each(|mut group| {
        for (pts, dout) in points.chunks(BLOCK * 3).zip(d_out.chunks(BLOCK * dim)) {
            #[cfg(target_arch = "x86_64")]
            if simd {
                with_relative(grid, pts, |rel, stride| {
                    let n = pts.len() / 3;
                    for (l, g) in group.iter_mut() {
                        let lv = &grid.levels[*l];
                        let c = simd_level(grid, lv);
                        let g: &mut [[f32; 2]] = bytemuck::cast_slice_mut(g);
                        // SAFETY: as in `encode_block`, with this level's gradient table.
                        unsafe {
                            if lv.dense {
                                super::simd::scatter_level::<true>(&c, g, rel, stride, n, dout, dim, *l)
                            } else {
                                super::simd::scatter_level::<false>(&c, g, rel, stride, n, dout, dim, *l)
                            }
                        }
                    }
                });
                continue;
            }
            for (l, g) in group.iter_mut() {
                let l = *l;
                let lv = &grid.levels[l];
                let fr = &Frame::new(grid, lv);
                let g: &mut [[f32; 2]] = bytemuck::cast_slice_mut(g);
                if lv.dense {
                    dispatch!(dense(lv: &LevelLayout, fr: &Frame, g: &mut [[f32; 2]], pts: &[f32], dout: &[f32], dim: usize, l: usize)
                        => scatter_level::<true>(lv, fr, g, pts, dout, dim, l));
                } else {
                    dispatch!(hashed(lv: &LevelLayout, fr: &Frame, g: &mut [[f32; 2]], pts: &[f32], dout: &[f32], dim: usize, l: usize)
                        => scatter_level::<false>(lv, fr, g, pts, dout, dim, l));
                }
            }
        }
    });
}

pub(super) fn backward_points(
    grid: &HashGrid,
    points: &[f32],
    d_out: &[f32],
    d_points: &mut [f32],
) {
    let dim = grid.output_dim();
    points
        .par_chunks(BLOCK * 3)
        .zip(d_out.par_chunks(BLOCK * dim))
        .zip(d_points.par_chunks_mut(BLOCK * 3))
        .for_each(|((pts, dout), dp)| {
            dp.fill(0.0);
            for (l, lv) in grid.levels.iter().enumerate() {
                let fr = &Frame::new(grid, lv);
                let table = level_table(grid, lv);
                if lv.dense {
                    dispatch!(dense(lv: &LevelLayout, fr: &Frame, table: &[[f32; 2]], pts: &[f32], dout: &[f32], dp: &mut [f32], dim: usize, l: usize)
                        => point_grad_level::<true>(lv, fr, table, pts, dout, dp, dim, l));
                } else {
                    dispatch!(hashed(lv: &LevelLayout, fr: &Frame, table: &[[f32; 2]], pts: &[f32], dout: &[f32], dp: &mut [f32], dim: usize, l: usize)
                        => point_grad_level::<false>(lv, fr, table, pts, dout, dp, dim, l));
                }
            }
        });
}
