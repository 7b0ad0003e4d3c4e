//! 1x1 convolution: a row-major matrix product `[H*W, Cin] x [Cin, Cout]` with `gemm`. The
//! pixels are cut into blocks that run on separate threads (each block a single-threaded
//! `gemm`), and the bias, the optional residual add and the activation are applied to a block
//! right after its product, while it is still in cache.
//!
//! When the output channels are a whole number of vector blocks (a multiple of 8) the
//! register-blocked tiles of `bordered` are used instead (a tile of pixels x 64 channels in
//! registers, no packing): on DeepLab at 641x481 they halve the 1x1 layers' time against
//! `gemm` (about 370 -> 190 ms on one loaded core). Otherwise, with few input channels a direct
//! per-pixel kernel is used, and `gemm` for the rest.

use rayon::prelude::*;

use crate::matmul::matmul_rows;

use super::simd::{bias_act_rows, dispatch, madd};
use super::{
    bias_or_zeros, check_channels, check_input_channels, check_length, rows_per_task, Activation,
    ConvError, Hwc,
};

/// A 1x1 convolution layer (groups = 1).
#[derive(Debug, Clone)]
pub struct PointwiseConv {
    cin: usize,
    cout: usize,
    /// `[Cin][Cout]`, the right-hand matrix of the product.
    weight_t: Vec<f32>,
    bias: Vec<f32>,
    activation: Activation,
}

impl PointwiseConv {
    /// From PyTorch-layout weights `[Cout, Cin, 1, 1]` and a bias `[Cout]` (or `None`).
    pub fn new(
        cin: usize,
        cout: usize,
        weight_oi11: &[f32],
        bias: Option<&[f32]>,
        activation: Activation,
    ) -> Result<Self, ConvError> {
        check_channels(&[cin, cout])?;
        check_length(
            "1x1 weight [Cout, Cin, 1, 1]",
            cin * cout,
            weight_oi11.len(),
        )?;
        let bias = bias_or_zeros("1x1 bias [Cout]", bias, cout)?;
        let mut weight_t = vec![0.0; cin * cout];
        for o in 0..cout {
            for i in 0..cin {
                weight_t[i * cout + o] = weight_oi11[o * cin + i];
            }
        }
        Ok(Self {
            cin,
            cout,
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

    pub fn activation(&self) -> Activation {
        self.activation
    }

    pub fn forward(&self, input: &Hwc) -> Result<Hwc, ConvError> {
        self.forward_residual(input, None)
    }

    /// `act(conv(input) + residual)`: the residual (same shape as the output) is added before
    /// the activation, as in MobileNetV2's linear bottlenecks (where the activation is none).
    pub fn forward_residual(&self, input: &Hwc, residual: Option<&Hwc>) -> Result<Hwc, ConvError> {
        self.forward_residual_in(input, residual, Vec::new())
    }

    /// [`forward_residual`](Self::forward_residual) into `buf`'s storage (see [`Hwc::sized_in`]).
    pub fn forward_residual_in(
        &self,
        input: &Hwc,
        residual: Option<&Hwc>,
        buf: Vec<f32>,
    ) -> Result<Hwc, ConvError> {
        check_input_channels(self.cin, input.channels)?;
        let (h, w) = (input.height, input.width);
        if let Some(r) = residual {
            if r.shape() != (h, w, self.cout) {
                return Err(ConvError::Residual {
                    expected: (h, w, self.cout),
                    found: r.shape(),
                });
            }
        }
        let mut out = Hwc::sized_in(h, w, self.cout, buf);
        // gemm packs the weights once per call: with large weights give each thread one
        // block (fewer repacks), with small ones several (better balance).
        let rows = if self.cin * self.cout >= 1 << 16 {
            (h * w)
                .div_ceil(rayon::current_num_threads().max(1))
                .max(64)
        } else {
            rows_per_task(h * w, 64)
        };
        let (lo, hi) = self.activation.bounds();
        let res_chunks = residual.map(|r| r.data.chunks(rows * self.cout));
        let tasks: Vec<Task<'_>> = match res_chunks {
            Some(rc) => out
                .data
                .chunks_mut(rows * self.cout)
                .zip(input.data.chunks(rows * self.cin))
                .zip(rc)
                .map(|((o, i), r)| (o, i, Some(r)))
                .collect(),
            None => out
                .data
                .chunks_mut(rows * self.cout)
                .zip(input.data.chunks(rows * self.cin))
                .map(|(o, i)| (o, i, None))
                .collect(),
        };
        tasks.into_par_iter().for_each(|(o, i, r)| {
            if super::bordered::pointwise_pixels(
                &self.weight_t,
                &self.bias,
                self.cin,
                self.cout,
                i,
                o,
                r,
                lo,
                hi,
            ) {
                return;
            }
            if self.cin <= DIRECT_MAX_CIN {
                let args = DirectRows {
                    layer: self,
                    out: o,
                    input: i,
                    residual: r,
                    lo,
                    hi,
                };
                dispatch!(direct_rows, DirectRows<'_>, args);
                return;
            }
            matmul_rows(
                o,
                i,
                &self.weight_t,
                i.len() / self.cin,
                self.cin,
                self.cout,
            );
            let args = Epilogue {
                out: o,
                bias: &self.bias,
                residual: r,
                lo,
                hi,
            };
            dispatch!(epilogue, Epilogue<'_>, args);
        });
        Ok(out)
    }
}

/// Input channel count up to which the direct kernel is used.
const DIRECT_MAX_CIN: usize = 32;

struct DirectRows<'a> {
    layer: &'a PointwiseConv,
    out: &'a mut [f32],
    input: &'a [f32],
    residual: Option<&'a [f32]>,
    lo: f32,
    hi: f32,
}

#[inline(always)]
fn direct_rows<const FMA: bool>(a: DirectRows<'_>) {
    let l = a.layer;
    let (cin, cout) = (l.cin, l.cout);
    for (p, (out_px, x)) in a
        .out
        .chunks_exact_mut(cout)
        .zip(a.input.chunks_exact(cin))
        .enumerate()
    {
        let res = a.residual.map(|r| &r[p * cout..(p + 1) * cout]);
        let mut cb = 0;
        while cb + 64 <= cout {
            direct_block::<FMA, 64>(l, x, cb, &mut out_px[cb..cb + 64], res, a.lo, a.hi);
            cb += 64;
        }
        while cb + 16 <= cout {
            direct_block::<FMA, 16>(l, x, cb, &mut out_px[cb..cb + 16], res, a.lo, a.hi);
            cb += 16;
        }
        for o in cb..cout {
            let mut acc = l.bias[o];
            for (ci, &xv) in x.iter().enumerate() {
                acc = madd::<FMA>(xv, l.weight_t[ci * cout + o], acc);
            }
            if let Some(r) = res {
                acc += r[o];
            }
            out_px[o] = acc.max(a.lo).min(a.hi);
        }
    }
}

#[inline(always)]
fn direct_block<const FMA: bool, const L: usize>(
    l: &PointwiseConv,
    x: &[f32],
    cb: usize,
    out: &mut [f32],
    res: Option<&[f32]>,
    lo: f32,
    hi: f32,
) {
    let cout = l.cout;
    let mut acc: [f32; L] = l.bias[cb..cb + L].try_into().unwrap();
    for (ci, &xv) in x.iter().enumerate() {
        let r = ci * cout + cb;
        let w: &[f32; L] = l.weight_t[r..r + L].try_into().unwrap();
        for j in 0..L {
            acc[j] = madd::<FMA>(xv, w[j], acc[j]);
        }
    }
    if let Some(r) = res {
        let r: &[f32; L] = r[cb..cb + L].try_into().unwrap();
        for j in 0..L {
            acc[j] += r[j];
        }
    }
    for j in 0..L {
        out[j] = acc[j].max(lo).min(hi);
    }
}

/// One block of pixels: output rows, input rows, residual rows.
type Task<'a> = (&'a mut [f32], &'a [f32], Option<&'a [f32]>);

pub(crate) struct Epilogue<'a> {
    pub out: &'a mut [f32],
    pub bias: &'a [f32],
    pub residual: Option<&'a [f32]>,
    pub lo: f32,
    pub hi: f32,
}

#[inline(always)]
pub(crate) fn epilogue<const FMA: bool>(a: Epilogue<'_>) {
    bias_act_rows::<FMA>(a.out, a.bias, a.residual, a.lo, a.hi);
}
