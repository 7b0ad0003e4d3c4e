//! Depthwise convolution (one filter per channel) as a direct convolution: for each output
//! pixel, the valid taps are listed once and every tap is a fused multiply-add over a block of
//! channels held in registers (64, then 16 lanes, then scalar), so the accumulators never go
//! back to memory between taps. Threads split the output rows.

use rayon::prelude::*;

use super::simd::{dispatch, madd};
use super::{
    bias_or_zeros, check_channels, check_input_channels, check_length, rows_per_task, Activation,
    ConvError, Geometry, Hwc, Padding, Window,
};

/// Largest supported kernel side; keeps the per-pixel tap list on the stack.
const MAX_K: usize = 15;

/// A depthwise convolution layer (groups = channels, one output channel per input channel).
#[derive(Debug, Clone)]
pub struct DepthwiseConv {
    channels: usize,
    window: Window,
    /// `[kh][kw][C]`: the taps of all channels side by side, as the lanes read them.
    weights: Vec<f32>,
    bias: Vec<f32>,
    activation: Activation,
}

impl DepthwiseConv {
    /// From PyTorch-layout weights `[C, 1, kh, kw]` and a bias `[C]` (or `None` for zeros).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        channels: usize,
        kernel: (usize, usize),
        weight_c1hw: &[f32],
        bias: Option<&[f32]>,
        stride: (usize, usize),
        dilation: (usize, usize),
        padding: Padding,
        activation: Activation,
    ) -> Result<Self, ConvError> {
        let window = Window::new(kernel, stride, dilation, padding)?;
        let (kh, kw) = kernel;
        if kh > MAX_K || kw > MAX_K {
            return Err(ConvError::Parameters(format!(
                "depthwise kernel {kh}x{kw} is larger than {MAX_K}x{MAX_K}"
            )));
        }
        check_channels(&[channels])?;
        let taps = kh * kw;
        check_length(
            "depthwise weight [C, 1, kh, kw]",
            channels * taps,
            weight_c1hw.len(),
        )?;
        let bias = bias_or_zeros("depthwise bias [C]", bias, channels)?;
        let mut weights = vec![0.0; channels * taps];
        for c in 0..channels {
            for t in 0..taps {
                weights[t * channels + c] = weight_c1hw[c * taps + t];
            }
        }
        Ok(Self {
            channels,
            window,
            weights,
            bias,
            activation,
        })
    }

    pub fn channels(&self) -> usize {
        self.channels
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
        check_input_channels(self.channels, input.channels)?;
        let geom = self.window.geometry(input.height, input.width)?;
        let (oh, ow) = (geom.y.output, geom.x.output);
        let mut out = Hwc::sized_in(oh, ow, self.channels, buf);
        let row_len = ow * self.channels;
        let rows = rows_per_task(oh, 1);
        let (lo, hi) = self.activation.bounds();
        out.data
            .par_chunks_mut(row_len * rows)
            .enumerate()
            .for_each(|(task, chunk)| {
                for (i, out_row) in chunk.chunks_exact_mut(row_len).enumerate() {
                    let args = RowArgs {
                        layer: self,
                        input,
                        geom,
                        oy: task * rows + i,
                        out_row,
                        lo,
                        hi,
                    };
                    dispatch!(depthwise_row, RowArgs<'_>, args);
                }
            });
        Ok(out)
    }
}

struct RowArgs<'a> {
    layer: &'a DepthwiseConv,
    input: &'a Hwc,
    geom: Geometry,
    oy: usize,
    out_row: &'a mut [f32],
    lo: f32,
    hi: f32,
}

/// One output row. Input pixels outside the image are the zero padding: their taps are skipped.
#[inline(always)]
fn depthwise_row<const FMA: bool>(a: RowArgs<'_>) {
    let layer = a.layer;
    let c = layer.channels;
    let w = &layer.window;
    let (in_h, in_w) = (a.input.height as isize, a.input.width as isize);
    let inp = &a.input.data[..];
    let wts = &layer.weights[..];
    let bias = &layer.bias[..];

    let mut rows = [0usize; MAX_K];
    let mut row_taps = [0usize; MAX_K];
    let mut n_rows = 0;
    let iy0 = (a.oy * w.stride.0) as isize - a.geom.y.pad_before as isize;
    for ky in 0..w.kh {
        let iy = iy0 + (ky * w.dilation.0) as isize;
        if iy >= 0 && iy < in_h {
            rows[n_rows] = iy as usize;
            row_taps[n_rows] = ky;
            n_rows += 1;
        }
    }

    // (input offset, weight offset) of every valid tap of the current pixel.
    let mut taps = [(0usize, 0usize); MAX_K * MAX_K];
    for (ox, out_px) in a.out_row.chunks_exact_mut(c).enumerate() {
        let ix0 = (ox * w.stride.1) as isize - a.geom.x.pad_before as isize;
        let mut n = 0;
        for kx in 0..w.kw {
            let ix = ix0 + (kx * w.dilation.1) as isize;
            if ix < 0 || ix >= in_w {
                continue;
            }
            for r in 0..n_rows {
                let t = row_taps[r] * w.kw + kx;
                taps[n] = ((rows[r] * in_w as usize + ix as usize) * c, t * c);
                n += 1;
            }
        }
        let taps = &taps[..n];

        let mut cb = 0;
        while cb + 64 <= c {
            lane_block::<FMA, 64>(
                inp,
                wts,
                bias,
                taps,
                cb,
                &mut out_px[cb..cb + 64],
                a.lo,
                a.hi,
            );
            cb += 64;
        }
        while cb + 16 <= c {
            lane_block::<FMA, 16>(
                inp,
                wts,
                bias,
                taps,
                cb,
                &mut out_px[cb..cb + 16],
                a.lo,
                a.hi,
            );
            cb += 16;
        }
        for ch in cb..c {
            let mut acc = bias[ch];
            for &(io, wo) in taps {
                acc = madd::<FMA>(inp[io + ch], wts[wo + ch], acc);
            }
            out_px[ch] = acc.max(a.lo).min(a.hi);
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lane_block<const FMA: bool, const L: usize>(
    inp: &[f32],
    wts: &[f32],
    bias: &[f32],
    taps: &[(usize, usize)],
    cb: usize,
    out: &mut [f32],
    lo: f32,
    hi: f32,
) {
    let mut acc: [f32; L] = bias[cb..cb + L].try_into().unwrap();
    for &(io, wo) in taps {
        let x: &[f32; L] = inp[io + cb..io + cb + L].try_into().unwrap();
        let k: &[f32; L] = wts[wo + cb..wo + cb + L].try_into().unwrap();
        for l in 0..L {
            acc[l] = madd::<FMA>(x[l], k[l], acc[l]);
        }
    }
    for l in 0..L {
        out[l] = acc[l].max(lo).min(hi);
    }
}
