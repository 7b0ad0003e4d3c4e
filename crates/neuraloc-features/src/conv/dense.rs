//! Dense convolution (groups = 1, any kernel, stride, dilation, padding) as im2col + `gemm`.
//! Each thread unfolds only its own block of output rows into a `[pixels, kh*kw*Cin]` patch
//! matrix (columns ordered ky, kx, c so that a patch row is a few contiguous copies from the HWC
//! input), multiplies it by the re-laid-out weights and applies bias and activation in place.
//!
//! 3x3 kernels (dilation 1, at most one pixel of padding, whole vector blocks of outputs) go
//! to the register-tiled kernel of `bordered` through a zero-bordered copy of the input: on
//! DeepLab's first layer (3 -> 32 channels) it is several times faster than the direct kernel
//! below. With few input channels otherwise (an RGB or grey first layer) the patch matrix is
//! too thin for a matrix product to pay off, so a direct kernel is used instead: per output
//! pixel the output channels sit in registers and every (tap, input channel) adds a broadcast
//! input value times a weight row.

use rayon::prelude::*;

use crate::matmul::matmul_rows;

use super::pointwise::{epilogue, Epilogue};
use super::simd::{dispatch, madd};
use super::{
    bias_or_zeros, check_channels, check_input_channels, check_length, rows_per_task, Activation,
    ConvError, Geometry, Hwc, Padding, Window,
};

/// A dense 2D convolution layer.
#[derive(Debug, Clone)]
pub struct DenseConv {
    cin: usize,
    cout: usize,
    window: Window,
    /// `[(ky * kw + kx) * Cin + c][Cout]`, the right-hand matrix of the product.
    weight_t: Vec<f32>,
    bias: Vec<f32>,
    activation: Activation,
}

impl DenseConv {
    /// From PyTorch-layout weights `[Cout, Cin, kh, kw]` and a bias `[Cout]` (or `None`).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cin: usize,
        cout: usize,
        kernel: (usize, usize),
        weight_oihw: &[f32],
        bias: Option<&[f32]>,
        stride: (usize, usize),
        dilation: (usize, usize),
        padding: Padding,
        activation: Activation,
    ) -> Result<Self, ConvError> {
        let window = Window::new(kernel, stride, dilation, padding)?;
        let (kh, kw) = kernel;
        check_channels(&[cin, cout])?;
        let k = kh * kw * cin;
        check_length(
            "conv weight [Cout, Cin, kh, kw]",
            cout * k,
            weight_oihw.len(),
        )?;
        let bias = bias_or_zeros("conv bias [Cout]", bias, cout)?;
        let mut weight_t = vec![0.0; k * cout];
        for o in 0..cout {
            for c in 0..cin {
                for ky in 0..kh {
                    for kx in 0..kw {
                        let src = ((o * cin + c) * kh + ky) * kw + kx;
                        let row = (ky * kw + kx) * cin + c;
                        weight_t[row * cout + o] = weight_oihw[src];
                    }
                }
            }
        }
        Ok(Self {
            cin,
            cout,
            window,
            weight_t,
            bias,
            activation,
        })
    }

    pub fn in_channels(&self) -> usize {
        self.cin
    }

    pub fn out_channels(&self) -> usize {
        self.cout
    }

    /// Output (height, width) for an input of the given size.
    pub fn output_size(&self, in_h: usize, in_w: usize) -> Result<(usize, usize), ConvError> {
        self.window.output_size(in_h, in_w)
    }

    pub fn forward(&self, input: &Hwc) -> Result<Hwc, ConvError> {
        self.forward_in(input, Vec::new())
    }

    /// [`forward`](Self::forward) into `buf`'s storage (see [`Hwc::sized_in`]).
    pub fn forward_in(&self, input: &Hwc, buf: Vec<f32>) -> Result<Hwc, ConvError> {
        check_input_channels(self.cin, input.channels)?;
        let geom = self.window.geometry(input.height, input.width)?;
        let (oh, ow) = (geom.y.output, geom.x.output);
        let mut out = Hwc::sized_in(oh, ow, self.cout, buf);
        let (lo, hi) = self.activation.bounds();
        let w = &self.window;
        if w.kh == 3
            && w.kw == 3
            && w.dilation == (1, 1)
            && super::bordered::dense3x3_hwc(
                &self.weight_t,
                &self.bias,
                self.cin,
                self.cout,
                w.stride,
                (geom.y.pad_before, geom.x.pad_before),
                (&input.data, input.height, input.width),
                (&mut out.data, oh, ow),
                lo,
                hi,
            )
        {
            return Ok(out);
        }
        if self.cin <= DIRECT_MAX_CIN
            && self.window.kh <= DIRECT_MAX_K
            && self.window.kw <= DIRECT_MAX_K
        {
            let row_len = ow * self.cout;
            out.data
                .par_chunks_mut(row_len)
                .enumerate()
                .for_each(|(oy, out_row)| {
                    let args = DirectRow {
                        layer: self,
                        input,
                        geom,
                        oy,
                        out_row,
                        lo,
                        hi,
                    };
                    dispatch!(direct_row, DirectRow<'_>, args);
                });
            return Ok(out);
        }
        let k = self.window.kh * self.window.kw * self.cin;
        // Keep a block's patch matrix around 1 MiB so that it stays in L2.
        let max_rows = (256 * 1024 / (ow * k).max(1)).max(1);
        let rows = rows_per_task(oh, 1).min(max_rows);
        out.data
            .par_chunks_mut(rows * ow * self.cout)
            .enumerate()
            .for_each(|(task, chunk)| {
                let oy0 = task * rows;
                let n_rows = chunk.len() / (ow * self.cout);
                let mut patches = vec![0.0f32; n_rows * ow * k];
                self.im2col(input, geom, oy0, n_rows, &mut patches);
                matmul_rows(chunk, &patches, &self.weight_t, n_rows * ow, k, self.cout);
                let args = Epilogue {
                    out: chunk,
                    bias: &self.bias,
                    residual: None,
                    lo,
                    hi,
                };
                dispatch!(epilogue, Epilogue<'_>, args);
            });
        Ok(out)
    }

    /// Fills `patches` (`[n_rows * ow, kh*kw*Cin]`, zero-initialised) for output rows
    /// `oy0..oy0 + n_rows`; taps in the padding stay zero.
    fn im2col(&self, input: &Hwc, geom: Geometry, oy0: usize, n_rows: usize, patches: &mut [f32]) {
        let w = &self.window;
        let c = self.cin;
        let ow = geom.x.output;
        let k = w.kh * w.kw * c;
        let (in_h, in_w) = (input.height as isize, input.width as isize);
        for r in 0..n_rows {
            let oy = oy0 + r;
            let iy0 = (oy * w.stride.0) as isize - geom.y.pad_before as isize;
            for ox in 0..ow {
                let ix0 = (ox * w.stride.1) as isize - geom.x.pad_before as isize;
                let patch = &mut patches[(r * ow + ox) * k..][..k];
                for ky in 0..w.kh {
                    let iy = iy0 + (ky * w.dilation.0) as isize;
                    if iy < 0 || iy >= in_h {
                        continue;
                    }
                    for kx in 0..w.kw {
                        let ix = ix0 + (kx * w.dilation.1) as isize;
                        if ix < 0 || ix >= in_w {
                            continue;
                        }
                        let src = (iy as usize * input.width + ix as usize) * c;
                        let dst = (ky * w.kw + kx) * c;
                        patch[dst..dst + c].copy_from_slice(&input.data[src..src + c]);
                    }
                }
            }
        }
    }
}

/// Input channel count up to which the direct kernel beats im2col + gemm.
const DIRECT_MAX_CIN: usize = 4;

struct DirectRow<'a> {
    layer: &'a DenseConv,
    input: &'a Hwc,
    geom: Geometry,
    oy: usize,
    out_row: &'a mut [f32],
    lo: f32,
    hi: f32,
}

/// Largest kernel side of the direct kernel (its tap list lives on the stack).
const DIRECT_MAX_K: usize = 7;

/// One output row of the direct kernel; output channels in blocks of 16 lanes.
#[inline(always)]
fn direct_row<const FMA: bool>(a: DirectRow<'_>) {
    let l = a.layer;
    let w = &l.window;
    let (cin, cout) = (l.cin, l.cout);
    let (in_h, in_w) = (a.input.height as isize, a.input.width as isize);
    let iy0 = (a.oy * w.stride.0) as isize - a.geom.y.pad_before as isize;
    let mut taps = [(0usize, 0usize); DIRECT_MAX_K * DIRECT_MAX_K];
    for (ox, out_px) in a.out_row.chunks_exact_mut(cout).enumerate() {
        let ix0 = (ox * w.stride.1) as isize - a.geom.x.pad_before as isize;
        // (input offset, weight row offset) of every valid tap.
        let mut n = 0;
        for ky in 0..w.kh {
            let iy = iy0 + (ky * w.dilation.0) as isize;
            if iy < 0 || iy >= in_h {
                continue;
            }
            for kx in 0..w.kw {
                let ix = ix0 + (kx * w.dilation.1) as isize;
                if ix < 0 || ix >= in_w {
                    continue;
                }
                taps[n] = (
                    (iy as usize * a.input.width + ix as usize) * cin,
                    (ky * w.kw + kx) * cin * cout,
                );
                n += 1;
            }
        }
        let taps = &taps[..n];
        let inp = &a.input.data[..];
        let wt = &l.weight_t[..];
        let mut cb = 0;
        while cb + 16 <= cout {
            let mut acc: [f32; 16] = l.bias[cb..cb + 16].try_into().unwrap();
            for &(io, wo) in taps {
                for ci in 0..cin {
                    let x = inp[io + ci];
                    let r = wo + ci * cout + cb;
                    let wr: &[f32; 16] = wt[r..r + 16].try_into().unwrap();
                    for j in 0..16 {
                        acc[j] = madd::<FMA>(x, wr[j], acc[j]);
                    }
                }
            }
            for j in 0..16 {
                out_px[cb + j] = acc[j].max(a.lo).min(a.hi);
            }
            cb += 16;
        }
        for o in cb..cout {
            let mut acc = l.bias[o];
            for &(io, wo) in taps {
                for ci in 0..cin {
                    acc = madd::<FMA>(inp[io + ci], wt[wo + ci * cout + o], acc);
                }
            }
            out_px[o] = acc.max(a.lo).min(a.hi);
        }
    }
}
