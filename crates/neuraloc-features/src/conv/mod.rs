//! Fast CPU convolution kernels for small vision networks (MobileNetV2 / DeepLab, XFeat), batch 1.
//!
//! Layout: **HWC** (NHWC with N = 1), `data[(y * width + x) * channels + c]`. Channels last puts
//! the channels of one pixel in consecutive SIMD lanes, which is what the depthwise kernel wants,
//! and makes a 1x1 convolution a plain row-major matrix product `[H*W, Cin] x [Cin, Cout]`.
//!
//! Kernels:
//! - [`DepthwiseConv`]: direct convolution, any kernel size, stride, dilation and padding; lanes
//!   over channels, rayon over output rows, AVX-512 / AVX2+FMA chosen at run time. Written by hand
//!   because candle's grouped convolution is two orders of magnitude slower here.
//! - [`PointwiseConv`]: 1x1 convolution as a `gemm` product over row blocks, with bias,
//!   activation and an optional residual add fused in the epilogue while the block is in cache.
//! - [`DenseConv`]: any dense (groups = 1) convolution via im2col of a block of output rows, then
//!   `gemm`; used for DeepLab's first 3x3 layer.
//! - [`BorderedConv`]: XFeat's 3x3 / 1x1 dense convolutions on maps with a one-pixel zero
//!   border ([`BorderedMap`]), direct and register-blocked (`tiles`), no unfolding; its
//!   stride-1 3x3 layers as Winograd F(4x4, 3x3) (`winograd`). `lanes` holds the SIMD vector
//!   types these kernels are written over.
//!
//! Padding is [`Padding::Same`] (TensorFlow: output = ceil(input / stride), the odd padding pixel
//! at the bottom/right) or [`Padding::Explicit`] (PyTorch's `padding=` and any asymmetric case).
//! Weights are given in PyTorch layout (`[out, in/groups, kh, kw]`) and re-laid out once at
//! construction.

mod bordered;
mod dense;
mod depthwise;
mod lanes;
mod pointwise;
mod simd;
mod tiles;
mod winograd;

pub use bordered::{BorderedActivation, BorderedConv, BorderedMap};
pub use dense::DenseConv;
pub use depthwise::DepthwiseConv;
pub use pointwise::PointwiseConv;

/// Why a kernel cannot be built or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConvError {
    #[error("{what}: expected {expected} values, got {found}")]
    WeightLength {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("input has {found} channels, the layer expects {expected}")]
    InputChannels { expected: usize, found: usize },
    #[error("bad layer parameters: {0}")]
    Parameters(String),
    #[error("output would be empty: input {in_h}x{in_w}, kernel {kh}x{kw}")]
    EmptyOutput {
        in_h: usize,
        in_w: usize,
        kh: usize,
        kw: usize,
    },
    #[error("residual is {found:?} (HxWxC), the output is {expected:?}")]
    Residual {
        expected: (usize, usize, usize),
        found: (usize, usize, usize),
    },
}

/// The parameter check every layer constructor makes: no channel count is zero.
pub(crate) fn check_channels(counts: &[usize]) -> Result<(), ConvError> {
    if counts.contains(&0) {
        return Err(ConvError::Parameters("zero channels".into()));
    }
    Ok(())
}

/// A weight buffer (named by `what`, with its layout) must hold `expected` values.
pub(crate) fn check_length(
    what: &'static str,
    expected: usize,
    found: usize,
) -> Result<(), ConvError> {
    if found != expected {
        return Err(ConvError::WeightLength {
            what,
            expected,
            found,
        });
    }
    Ok(())
}

/// A layer's bias: the given one, checked to hold `n` values, or `n` zeros when there is none.
pub(crate) fn bias_or_zeros(
    what: &'static str,
    bias: Option<&[f32]>,
    n: usize,
) -> Result<Vec<f32>, ConvError> {
    match bias {
        Some(b) => {
            check_length(what, n, b.len())?;
            Ok(b.to_vec())
        }
        None => Ok(vec![0.0; n]),
    }
}

/// An input must have the channel count the layer was built for.
pub(crate) fn check_input_channels(expected: usize, found: usize) -> Result<(), ConvError> {
    if found != expected {
        return Err(ConvError::InputChannels { expected, found });
    }
    Ok(())
}

/// A batch-1 feature map in HWC layout (see the module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct Hwc {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl Hwc {
    /// A zero-filled map.
    pub fn zeros(height: usize, width: usize, channels: usize) -> Self {
        Self::zeros_in(height, width, channels, Vec::new())
    }

    /// A map in `buf`'s storage for a kernel that writes every value: its values are
    /// unspecified until then. Only the values `buf` does not already hold are zeroed, so a
    /// pooled buffer of the right length is neither reallocated nor cleared (clearing
    /// DeepLab's layer outputs was about 3 ms of CPU a query).
    pub fn sized_in(height: usize, width: usize, channels: usize, mut buf: Vec<f32>) -> Self {
        let n = height * width * channels;
        buf.resize(n, 0.0);
        Self {
            height,
            width,
            channels,
            data: buf,
        }
    }

    /// A zero-filled map in `buf`'s storage (its contents are overwritten; its capacity is
    /// reused, so a pooled buffer spares a fresh allocation).
    pub fn zeros_in(height: usize, width: usize, channels: usize, mut buf: Vec<f32>) -> Self {
        buf.clear();
        buf.resize(height * width * channels, 0.0);
        Self {
            height,
            width,
            channels,
            data: buf,
        }
    }

    /// Wraps `data`; `None` when its length is not `height * width * channels`.
    pub fn from_vec(height: usize, width: usize, channels: usize, data: Vec<f32>) -> Option<Self> {
        (data.len() == height * width * channels).then_some(Self {
            height,
            width,
            channels,
            data,
        })
    }

    /// From CHW (PyTorch) order.
    pub fn from_chw(channels: usize, height: usize, width: usize, chw: &[f32]) -> Option<Self> {
        if chw.len() != channels * height * width {
            return None;
        }
        let mut out = Self::zeros(height, width, channels);
        let hw = height * width;
        for c in 0..channels {
            for p in 0..hw {
                out.data[p * channels + c] = chw[c * hw + p];
            }
        }
        Some(out)
    }

    /// To CHW (PyTorch) order.
    pub fn to_chw(&self) -> Vec<f32> {
        let hw = self.height * self.width;
        let mut out = vec![0.0; self.data.len()];
        for p in 0..hw {
            for c in 0..self.channels {
                out[c * hw + p] = self.data[p * self.channels + c];
            }
        }
        out
    }

    /// The channels of pixel (x, y).
    pub fn pixel(&self, x: usize, y: usize) -> &[f32] {
        let o = (y * self.width + x) * self.channels;
        &self.data[o..o + self.channels]
    }

    pub fn shape(&self) -> (usize, usize, usize) {
        (self.height, self.width, self.channels)
    }
}

/// The activation fused into a kernel's epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    None,
    Relu,
    Relu6,
}

impl Activation {
    #[inline(always)]
    pub fn apply(self, v: f32) -> f32 {
        match self {
            Activation::None => v,
            Activation::Relu => v.max(0.0),
            Activation::Relu6 => v.clamp(0.0, 6.0),
        }
    }

    /// The clamp bounds of the activation (`-inf..inf` for none).
    #[inline(always)]
    pub(crate) fn bounds(self) -> (f32, f32) {
        match self {
            Activation::None => (f32::NEG_INFINITY, f32::INFINITY),
            Activation::Relu => (0.0, f32::INFINITY),
            Activation::Relu6 => (0.0, 6.0),
        }
    }
}

/// How the input is padded (with zeros).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// TensorFlow "SAME": output size ceil(input / stride); of an odd total padding the extra
    /// pixel goes to the bottom / right.
    Same,
    /// Explicit zero padding on each side (PyTorch `padding=p` is `p` on all four).
    Explicit {
        top: usize,
        bottom: usize,
        left: usize,
        right: usize,
    },
}

/// Output size and leading padding along one axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AxisGeometry {
    pub output: usize,
    /// Zero pixels before the first input pixel: output `o` reads inputs from
    /// `o * stride - pad_before` on.
    pub pad_before: usize,
}

/// Output geometry of a convolution along one axis; `None` when the output would be empty.
pub fn axis_geometry(
    input: usize,
    kernel: usize,
    stride: usize,
    dilation: usize,
    pad: Option<(usize, usize)>,
) -> Option<AxisGeometry> {
    let span = (kernel - 1) * dilation + 1;
    match pad {
        None => {
            if input == 0 {
                return None;
            }
            let output = input.div_ceil(stride);
            let total = ((output - 1) * stride + span).saturating_sub(input);
            Some(AxisGeometry {
                output,
                pad_before: total / 2,
            })
        }
        Some((before, after)) => {
            let padded = input + before + after;
            (padded >= span).then(|| AxisGeometry {
                output: (padded - span) / stride + 1,
                pad_before: before,
            })
        }
    }
}

/// Both axes of a convolution's geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Geometry {
    pub y: AxisGeometry,
    pub x: AxisGeometry,
}

/// The sliding window of a convolution: kernel size, stride, dilation and padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Window {
    pub kh: usize,
    pub kw: usize,
    pub stride: (usize, usize),
    pub dilation: (usize, usize),
    pub padding: Padding,
}

impl Window {
    /// A window of `kernel` = `(kh, kw)`; kernel sides, strides and dilations must be non-zero.
    pub fn new(
        kernel: (usize, usize),
        stride: (usize, usize),
        dilation: (usize, usize),
        padding: Padding,
    ) -> Result<Self, ConvError> {
        let (kh, kw) = kernel;
        if kh == 0 || kw == 0 {
            return Err(ConvError::Parameters("kernel size must be non-zero".into()));
        }
        if stride.0 == 0 || stride.1 == 0 || dilation.0 == 0 || dilation.1 == 0 {
            return Err(ConvError::Parameters(
                "stride and dilation must be non-zero".into(),
            ));
        }
        Ok(Self {
            kh,
            kw,
            stride,
            dilation,
            padding,
        })
    }

    /// Output (height, width) for an input of the given size.
    pub fn output_size(&self, in_h: usize, in_w: usize) -> Result<(usize, usize), ConvError> {
        let g = self.geometry(in_h, in_w)?;
        Ok((g.y.output, g.x.output))
    }

    pub fn geometry(&self, in_h: usize, in_w: usize) -> Result<Geometry, ConvError> {
        let (py, px) = match self.padding {
            Padding::Same => (None, None),
            Padding::Explicit {
                top,
                bottom,
                left,
                right,
            } => (Some((top, bottom)), Some((left, right))),
        };
        let empty = ConvError::EmptyOutput {
            in_h,
            in_w,
            kh: self.kh,
            kw: self.kw,
        };
        let y = axis_geometry(in_h, self.kh, self.stride.0, self.dilation.0, py)
            .ok_or(empty.clone())?;
        let x = axis_geometry(in_w, self.kw, self.stride.1, self.dilation.1, px).ok_or(empty)?;
        Ok(Geometry { y, x })
    }
}

/// How many output rows each parallel task gets: enough tasks to balance the threads, few
/// enough that each one amortises its start.
pub(crate) fn rows_per_task(rows: usize, min_rows: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let target_tasks = threads * 4;
    rows.div_ceil(target_tasks).max(min_rows).max(1)
}

#[cfg(test)]
pub(crate) mod reference;

#[cfg(test)]
mod tests;
