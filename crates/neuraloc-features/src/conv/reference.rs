//! A naive convolution, written for obviousness, that the fast kernels are tested against.

use super::{Activation, Hwc, Padding};

/// Direct grouped convolution in f64. Weights `[Cout, Cin/groups, kh, kw]` (PyTorch layout).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv2d_naive(
    input: &Hwc,
    weight: &[f32],
    bias: &[f32],
    cout: usize,
    kernel: (usize, usize),
    groups: usize,
    stride: (usize, usize),
    dilation: (usize, usize),
    padding: Padding,
    act: Activation,
) -> Hwc {
    let (kh, kw) = kernel;
    let cin = input.channels;
    let cin_g = cin / groups;
    let cout_g = cout / groups;
    // Output size and leading padding, spelled out from the definitions rather than shared code.
    let (oh, pt, ow, pl) = match padding {
        Padding::Same => {
            let oh = input.height.div_ceil(stride.0);
            let ow = input.width.div_ceil(stride.1);
            let th = ((oh - 1) * stride.0 + (kh - 1) * dilation.0 + 1).saturating_sub(input.height);
            let tw = ((ow - 1) * stride.1 + (kw - 1) * dilation.1 + 1).saturating_sub(input.width);
            (oh, th / 2, ow, tw / 2)
        }
        Padding::Explicit {
            top,
            bottom,
            left,
            right,
        } => {
            let oh = (input.height + top + bottom - (kh - 1) * dilation.0 - 1) / stride.0 + 1;
            let ow = (input.width + left + right - (kw - 1) * dilation.1 - 1) / stride.1 + 1;
            (oh, top, ow, left)
        }
    };
    let mut out = Hwc::zeros(oh, ow, cout);
    for oy in 0..oh {
        for ox in 0..ow {
            for o in 0..cout {
                let g = o / cout_g;
                let mut acc = bias[o] as f64;
                for ci in 0..cin_g {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let iy = (oy * stride.0 + ky * dilation.0) as isize - pt as isize;
                            let ix = (ox * stride.1 + kx * dilation.1) as isize - pl as isize;
                            if iy < 0
                                || ix < 0
                                || iy >= input.height as isize
                                || ix >= input.width as isize
                            {
                                continue;
                            }
                            let x = input.pixel(ix as usize, iy as usize)[g * cin_g + ci];
                            let w = weight[((o * cin_g + ci) * kh + ky) * kw + kx];
                            acc += x as f64 * w as f64;
                        }
                    }
                }
                out.data[(oy * ow + ox) * cout + o] = act.apply(acc as f32);
            }
        }
    }
    out
}
