//! Dense CPU building blocks for the keypoint networks (XFeat, ALIKE-N): a channel-major
//! feature map, 2D convolution as im2col + `gemm` with batch norm and the activation fused into
//! the epilogue, pooling and bilinear resizing.
//!
//! Written by hand rather than through candle because candle's convolution materialises the
//! whole im2col matrix (hundreds of MB for ALIKE's full-resolution layers) and runs at about
//! 25 GFLOP/s here; tiling the output rows keeps each im2col tile in cache, lets rayon spread
//! tiles over the cores, and fusing the per-channel affine + activation saves a pass over memory.

use rayon::prelude::*;

/// A C x H x W feature map, row-major inside each channel plane.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureMap {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl FeatureMap {
    pub fn zeros(c: usize, h: usize, w: usize) -> Self {
        Self {
            c,
            h,
            w,
            data: vec![0.0; c * h * w],
        }
    }

    pub fn from_vec(c: usize, h: usize, w: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), c * h * w, "feature map data length");
        Self { c, h, w, data }
    }

    pub fn plane(&self, c: usize) -> &[f32] {
        let n = self.h * self.w;
        &self.data[c * n..(c + 1) * n]
    }

    pub fn add_assign(&mut self, other: &FeatureMap) {
        assert_eq!(
            (self.c, self.h, self.w),
            (other.c, other.h, other.w),
            "shape mismatch in add"
        );
        self.data
            .par_chunks_mut(4096)
            .zip(other.data.par_chunks(4096))
            .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(a, b)| *a += b));
    }

    /// Channel concatenation.
    pub fn concat(maps: &[&FeatureMap]) -> FeatureMap {
        let (h, w) = (maps[0].h, maps[0].w);
        let mut data = Vec::with_capacity(maps.iter().map(|m| m.data.len()).sum());
        let mut c = 0;
        for m in maps {
            assert_eq!((m.h, m.w), (h, w), "concat size mismatch");
            data.extend_from_slice(&m.data);
            c += m.c;
        }
        FeatureMap { c, h, w, data }
    }
}

/// The activation applied after the affine epilogue.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    None,
    Relu,
    Selu,
    Sigmoid,
}

impl Activation {
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::None => x,
            Activation::Relu => x.max(0.0),
            Activation::Selu => {
                const ALPHA: f32 = 1.673_263_2;
                const SCALE: f32 = 1.050_701;
                if x > 0.0 {
                    SCALE * x
                } else {
                    SCALE * ALPHA * (x.exp() - 1.0)
                }
            }
            Activation::Sigmoid => 1.0 / (1.0 + (-x).exp()),
        }
    }
}

/// A convolution with its weights in PyTorch layout `[out, in, k, k]` and a per-output-channel
/// affine epilogue `y = act(scale * conv + shift)` (bias and eval-mode batch norm folded in).
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub c_in: usize,
    pub c_out: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub weight: Vec<f32>,
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
    pub act: Activation,
}

/// Output pixels per im2col tile: big enough for gemm to run at speed, small enough that the
/// tile (K x TILE floats) stays in L2 for the widest layers.
const TILE_PIXELS: usize = 2048;

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: each tile writes a disjoint set of output pixels.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl Conv2d {
    /// A convolution with identity epilogue (scale 1, shift = bias or 0).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        weight: Vec<f32>,
        c_out: usize,
        c_in: usize,
        k: usize,
        stride: usize,
        pad: usize,
        bias: Option<&[f32]>,
        act: Activation,
    ) -> Self {
        assert_eq!(weight.len(), c_out * c_in * k * k, "conv weight length");
        let shift = bias.map_or_else(|| vec![0.0; c_out], |b| b.to_vec());
        Self {
            c_in,
            c_out,
            k,
            stride,
            pad,
            weight,
            scale: vec![1.0; c_out],
            shift,
            act,
        }
    }

    /// Folds an eval-mode batch norm (`gamma`, `beta` = None for `affine=False`) that follows
    /// this convolution into its epilogue.
    pub fn fold_batch_norm(
        &mut self,
        mean: &[f32],
        var: &[f32],
        gamma: Option<&[f32]>,
        beta: Option<&[f32]>,
        eps: f32,
    ) {
        for o in 0..self.c_out {
            let inv = 1.0 / (var[o] + eps).sqrt();
            let g = gamma.map_or(1.0, |g| g[o]);
            let b = beta.map_or(0.0, |b| b[o]);
            let s = g * inv;
            // y = s * (scale * conv + shift - mean) + b
            self.shift[o] = s * (self.shift[o] - mean[o]) + b;
            self.scale[o] *= s;
        }
    }

    pub fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.pad - self.k) / self.stride + 1,
            (w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }

    pub fn forward(&self, x: &FeatureMap) -> FeatureMap {
        assert_eq!(x.c, self.c_in, "conv input channels");
        let (ho, wo) = self.output_size(x.h, x.w);
        let mut out = FeatureMap::zeros(self.c_out, ho, wo);
        let n_px = ho * wo;
        let kk = self.c_in * self.k * self.k;
        let direct = self.k == 1 && self.stride == 1 && self.pad == 0;
        let threads = rayon::current_num_threads();
        // Whole rounds of tiles per thread: 3 tiles on 2 threads would idle one a third of
        // the time, and mid-size maps (60 x 80 for XFeat) carry most of the work.
        let n_tiles = match n_px.div_ceil(TILE_PIXELS) {
            n if n < threads => n,
            n => n.div_ceil(threads) * threads,
        };
        let tile = n_px.div_ceil(n_tiles);
        let n_tiles = n_px.div_ceil(tile);
        let dst = SendPtr(out.data.as_mut_ptr());
        (0..n_tiles).into_par_iter().for_each_init(
            || vec![0.0f32; if direct { 0 } else { kk * tile }],
            |col, t| {
                let p0 = t * tile;
                let np = tile.min(n_px - p0);
                let (rhs, rhs_rs) = if direct {
                    // 1x1 stride 1: the input planes already are the im2col matrix.
                    (x.data[p0..].as_ptr(), n_px as isize)
                } else {
                    self.im2col(x, wo, p0, np, col);
                    (col.as_ptr(), np as isize)
                };
                let d = dst;
                // SAFETY: dst points to c_out planes of n_px floats; this tile writes columns
                // p0..p0+np of every plane, which no other tile touches. rhs has kk rows of np
                // readable columns with row stride rhs_rs.
                unsafe {
                    gemm::gemm(
                        self.c_out,
                        np,
                        kk,
                        d.0.add(p0),
                        1,
                        n_px as isize,
                        false,
                        self.weight.as_ptr(),
                        1,
                        kk as isize,
                        rhs,
                        1,
                        rhs_rs,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        if n_tiles >= threads {
                            gemm::Parallelism::None
                        } else {
                            gemm::Parallelism::Rayon(0)
                        },
                    );
                    for o in 0..self.c_out {
                        let row = std::slice::from_raw_parts_mut(d.0.add(o * n_px + p0), np);
                        let (s, b) = (self.scale[o], self.shift[o]);
                        let act = self.act;
                        row.iter_mut().for_each(|v| *v = act.apply(s * *v + b));
                    }
                }
            },
        );
        out
    }

    /// Fills `col` (kk rows x np columns) for output pixels p0..p0+np, zero outside the image.
    fn im2col(&self, x: &FeatureMap, wo: usize, p0: usize, np: usize, col: &mut [f32]) {
        let (k, s, pad) = (self.k, self.stride, self.pad as isize);
        for ci in 0..self.c_in {
            let plane = x.plane(ci);
            for ky in 0..k {
                for kx in 0..k {
                    let r = (ci * k + ky) * k + kx;
                    let dst = &mut col[r * np..(r + 1) * np];
                    let mut p = p0;
                    let mut i = 0;
                    while i < np {
                        let oy = p / wo;
                        let ox0 = p % wo;
                        let run = (wo - ox0).min(np - i);
                        let iy = (oy * s) as isize + ky as isize - pad;
                        let d = &mut dst[i..i + run];
                        if iy < 0 || iy >= x.h as isize {
                            d.fill(0.0);
                        } else {
                            let src = &plane[iy as usize * x.w..(iy as usize + 1) * x.w];
                            for (j, v) in d.iter_mut().enumerate() {
                                let ix = ((ox0 + j) * s) as isize + kx as isize - pad;
                                *v = if ix >= 0 && (ix as usize) < x.w {
                                    src[ix as usize]
                                } else {
                                    0.0
                                };
                            }
                        }
                        i += run;
                        p += run;
                    }
                }
            }
        }
    }
}

/// Non-overlapping average pooling with a k x k window (sizes divisible by k are assumed; a
/// ragged edge is dropped as PyTorch does).
pub fn avg_pool(x: &FeatureMap, k: usize) -> FeatureMap {
    pool(x, k, |win| win.iter().sum::<f32>() / win.len() as f32)
}

/// Non-overlapping max pooling with a k x k window.
pub fn max_pool(x: &FeatureMap, k: usize) -> FeatureMap {
    pool(x, k, |win| {
        win.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    })
}

fn pool(x: &FeatureMap, k: usize, reduce: impl Fn(&[f32]) -> f32 + Sync) -> FeatureMap {
    let (ho, wo) = (x.h / k, x.w / k);
    let mut out = FeatureMap::zeros(x.c, ho, wo);
    out.data.par_chunks_mut(ho * wo).enumerate().for_each_init(
        || vec![0.0f32; k * k],
        |win, (c, dst)| {
            let plane = x.plane(c);
            for oy in 0..ho {
                for ox in 0..wo {
                    for dy in 0..k {
                        let row = (oy * k + dy) * x.w + ox * k;
                        win[dy * k..(dy + 1) * k].copy_from_slice(&plane[row..row + k]);
                    }
                    dst[oy * wo + ox] = reduce(win);
                }
            }
        },
    );
    out
}

/// Bilinear resize of every channel to `ho x wo`, with PyTorch's `align_corners` semantics.
pub fn resize_bilinear(x: &FeatureMap, ho: usize, wo: usize, align_corners: bool) -> FeatureMap {
    let ys = source_taps(x.h, ho, align_corners);
    let xs = source_taps(x.w, wo, align_corners);
    let mut out = FeatureMap::zeros(x.c, ho, wo);
    out.data
        .par_chunks_mut(ho * wo)
        .enumerate()
        .for_each(|(c, dst)| {
            let plane = x.plane(c);
            for (oy, &(y0, y1, fy)) in ys.iter().enumerate() {
                let r0 = &plane[y0 * x.w..(y0 + 1) * x.w];
                let r1 = &plane[y1 * x.w..(y1 + 1) * x.w];
                let d = &mut dst[oy * wo..(oy + 1) * wo];
                for (v, &(x0, x1, fx)) in d.iter_mut().zip(&xs) {
                    let top = r0[x0] + (r0[x1] - r0[x0]) * fx;
                    let bot = r1[x0] + (r1[x1] - r1[x0]) * fx;
                    *v = top + (bot - top) * fy;
                }
            }
        });
    out
}

/// For each output index: the two source indices and the weight of the second one.
pub fn source_taps(n_in: usize, n_out: usize, align_corners: bool) -> Vec<(usize, usize, f32)> {
    (0..n_out)
        .map(|o| {
            let src = if align_corners {
                if n_out > 1 {
                    o as f64 * (n_in as f64 - 1.0) / (n_out as f64 - 1.0)
                } else {
                    0.0
                }
            } else {
                ((o as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).max(0.0)
            };
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The textbook convolution, for checking the tiled im2col path.
    fn conv_naive(c: &Conv2d, x: &FeatureMap) -> FeatureMap {
        let (ho, wo) = c.output_size(x.h, x.w);
        let mut out = FeatureMap::zeros(c.c_out, ho, wo);
        for o in 0..c.c_out {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut acc = 0.0f64;
                    for i in 0..c.c_in {
                        for ky in 0..c.k {
                            for kx in 0..c.k {
                                let iy = (oy * c.stride + ky) as isize - c.pad as isize;
                                let ix = (ox * c.stride + kx) as isize - c.pad as isize;
                                if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                                    continue;
                                }
                                let wv = c.weight[((o * c.c_in + i) * c.k + ky) * c.k + kx];
                                acc += wv as f64
                                    * x.data[(i * x.h + iy as usize) * x.w + ix as usize] as f64;
                            }
                        }
                    }
                    out.data[(o * ho + oy) * wo + ox] =
                        c.act.apply(c.scale[o] * acc as f32 + c.shift[o]);
                }
            }
        }
        out
    }

    fn random_vec(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect()
    }

    #[test]
    fn tiled_conv_matches_naive() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // Odd sizes and more than one tile, strides 1 and 2, 1x1 direct path.
        for &(ci, co, k, s, p, h, w) in &[
            (3, 5, 3, 1, 1, 37, 71),
            (4, 8, 3, 2, 1, 50, 97),
            (6, 7, 1, 1, 0, 64, 65),
            (2, 3, 1, 2, 0, 9, 9),
        ] {
            let mut conv = Conv2d::new(
                random_vec(&mut rng, co * ci * k * k),
                co,
                ci,
                k,
                s,
                p,
                Some(&random_vec(&mut rng, co)),
                Activation::Selu,
            );
            let var: Vec<f32> = (0..co).map(|_| rng.gen_range(0.5..2.0)).collect();
            conv.fold_batch_norm(&random_vec(&mut rng, co), &var, None, None, 1e-5);
            let x = FeatureMap::from_vec(ci, h, w, random_vec(&mut rng, ci * h * w));
            let a = conv.forward(&x);
            let b = conv_naive(&conv, &x);
            assert_eq!((a.c, a.h, a.w), (b.c, b.h, b.w));
            let err = a
                .data
                .iter()
                .zip(&b.data)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-4, "max error {err} for {ci}->{co} k{k} s{s}");
        }
    }

    #[test]
    fn resize_matches_pytorch_conventions() {
        // 1 x 2 x 2 -> 4 x 4. align_corners=true keeps the corners; false is half-pixel.
        let x = FeatureMap::from_vec(1, 2, 2, vec![0.0, 1.0, 2.0, 3.0]);
        let a = resize_bilinear(&x, 4, 4, true);
        assert!((a.data[0] - 0.0).abs() < 1e-6 && (a.data[15] - 3.0).abs() < 1e-6);
        assert!((a.data[1] - 1.0 / 3.0).abs() < 1e-6);
        let b = resize_bilinear(&x, 4, 4, false);
        // PyTorch: [[0, .25, .75, 1], ...] in the first row.
        let row: Vec<f32> = b.data[..4].to_vec();
        for (v, e) in row.iter().zip([0.0, 0.25, 0.75, 1.0]) {
            assert!((v - e).abs() < 1e-6, "{row:?}");
        }
    }

    #[test]
    fn pooling() {
        let x = FeatureMap::from_vec(1, 2, 4, vec![1., 2., 3., 4., 5., 6., 7., 9.]);
        assert_eq!(avg_pool(&x, 2).data, vec![3.5, 5.75]);
        assert_eq!(max_pool(&x, 2).data, vec![6.0, 9.0]);
    }
}
