//! Dense convolution (3x3 with padding 1, or 1x1; stride 1 or 2) on HWC maps that carry a
//! one-pixel zero border: XFeat's whole backbone and heads.
//!
//! Why not im2col + `gemm`: XFeat's early layers are thin (1..24 channels) at full and half
//! resolution, where unfolding the input costs more than the product, and its 64-channel
//! layers are small enough that `gemm`'s packing is a large share. Layers run on the
//! register-tiled direct kernel of `tiles`, nothing unfolded; the zero border makes every tap
//! of every output pixel a valid read, so the inner loop has no bounds test. Stride-1 3x3
//! layers of 16 channels and more run as Winograd F(4x4, 3x3) (`winograd`: 4x fewer
//! multiplications; the first Winograd kernel, F(2x2, 3x3), took XFeat at 640x480 on 2 cores
//! from 29 to 20-22 ms in `neuraloc bench features`).
//! Eval-mode batch norm is folded into the weights; bias, activation and an optional residual
//! added after the activation (XFeat's skip connection) happen in the kernels' epilogues.
//!
//! Output channels that are not a multiple of the vector width are stored padded (zero
//! weights), see [`BorderedConv::out_storage`]; callers read the first `out_channels`.

use rayon::prelude::*;

use super::tiles::{plan, run_row_dispatch, storage_channels, tile_isa, Row, SendPtr, TileIsa};
use super::winograd::Winograd;

/// Stride-1 3x3 layers with at least this many input and output channels run as Winograd
/// F(4x4, 3x3) (`winograd`); thinner ones stay direct, where the transforms would cost more
/// than the products they save.
const WINOGRAD_MIN_CHANNELS: usize = 16;
use super::{check_channels, check_input_channels, check_length, ConvError};

/// A batch-1 HWC map of `h x w` pixels inside a one-pixel zero border:
/// `data[((y + 1) * (w + 2) + x + 1) * c + ch]` is channel `ch` of pixel `(x, y)`.
#[derive(Clone, Debug, PartialEq)]
pub struct BorderedMap {
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

impl BorderedMap {
    /// Values in the storage of an `h x w x c` map: its interior and the one-pixel border.
    pub fn storage_len(h: usize, w: usize, c: usize) -> usize {
        (h + 2) * (w + 2) * c
    }

    /// A zero map (border and interior).
    pub fn zeros(h: usize, w: usize, c: usize) -> Self {
        Self {
            h,
            w,
            c,
            data: vec![0.0; Self::storage_len(h, w, c)],
        }
    }

    /// A map whose storage is `buf` (reused, resized as needed): the border is zeroed, the
    /// interior is left as it was, for a producer that overwrites every interior value.
    pub fn with_buffer(h: usize, w: usize, c: usize, mut buf: Vec<f32>) -> Self {
        let row = (w + 2) * c;
        buf.resize(Self::storage_len(h, w, c), 0.0);
        buf[..row].fill(0.0);
        buf[(h + 1) * row..].fill(0.0);
        for y in 1..=h {
            buf[y * row..y * row + c].fill(0.0);
            buf[(y + 1) * row - c..(y + 1) * row].fill(0.0);
        }
        Self { h, w, c, data: buf }
    }

    /// Index of channel 0 of interior pixel `(x, y)`.
    #[inline]
    pub fn offset(&self, x: usize, y: usize) -> usize {
        ((y + 1) * (self.w + 2) + x + 1) * self.c
    }

    pub fn pixel(&self, x: usize, y: usize) -> &[f32] {
        let o = self.offset(x, y);
        &self.data[o..o + self.c]
    }

    /// The interior pixels of row `y`, `w * c` values.
    pub fn row(&self, y: usize) -> &[f32] {
        let o = self.offset(0, y);
        &self.data[o..o + self.w * self.c]
    }

    pub fn row_mut(&mut self, y: usize) -> &mut [f32] {
        let o = self.offset(0, y);
        let n = self.w * self.c;
        &mut self.data[o..o + n]
    }

    /// From CHW order (`c_storage >= c` channels, the extra ones zero).
    pub fn from_chw(c: usize, h: usize, w: usize, chw: &[f32], c_storage: usize) -> Self {
        assert!(
            chw.len() == c * h * w && c_storage >= c,
            "bordered map from CHW"
        );
        let mut out = Self::zeros(h, w, c_storage);
        for y in 0..h {
            let row = out.row_mut(y);
            for (x, px) in row.chunks_exact_mut(c_storage).enumerate() {
                for (ch, v) in px[..c].iter_mut().enumerate() {
                    *v = chw[(ch * h + y) * w + x];
                }
            }
        }
        out
    }

    /// The first `c` channels of the interior in CHW order.
    pub fn to_chw(&self, c: usize) -> Vec<f32> {
        assert!(c <= self.c, "bordered map to CHW");
        let (h, w) = (self.h, self.w);
        let mut out = vec![0.0f32; c * h * w];
        let planes: Vec<&mut [f32]> = out.chunks_mut(h * w).collect();
        planes.into_par_iter().enumerate().for_each(|(ch, plane)| {
            for y in 0..h {
                let row = self.row(y);
                for (x, v) in plane[y * w..(y + 1) * w].iter_mut().enumerate() {
                    *v = row[x * self.c + ch];
                }
            }
        });
        out
    }
}

/// How a [`BorderedConv`] computes: the fastest kernel it has for its shape, or always the
/// direct one (the reference the Winograd layers are tested against).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Algorithm {
    Fastest,
    #[cfg_attr(not(test), allow(dead_code))]
    Direct,
}

/// The activation of a [`BorderedConv`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BorderedActivation {
    None,
    Relu,
    Sigmoid,
}

/// A dense convolution with a fused epilogue, for [`BorderedMap`]s.
#[derive(Clone, Debug)]
pub struct BorderedConv {
    cin: usize,
    cout: usize,
    cout_storage: usize,
    k: usize,
    stride: usize,
    /// `[tap][cin][cout_storage]`, batch-norm scale folded in, zero in the padding channels.
    weight: Vec<f32>,
    bias: Vec<f32>,
    act: BorderedActivation,
    /// The same weights transformed, for the layers that run as Winograd F(4x4, 3x3).
    winograd: Option<Winograd>,
}

impl BorderedConv {
    /// From PyTorch-layout weights `[cout, cin, k, k]` and the per-output-channel epilogue
    /// `y = act(scale * conv + shift)`. `k` must be 3 (padding 1) or 1 (padding 0).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        weight_oihw: &[f32],
        cout: usize,
        cin: usize,
        k: usize,
        stride: usize,
        pad: usize,
        scale: &[f32],
        shift: &[f32],
        act: BorderedActivation,
    ) -> Result<Self, ConvError> {
        if !((k == 3 && pad == 1) || (k == 1 && pad == 0)) || !(stride == 1 || stride == 2) {
            return Err(ConvError::Parameters(format!(
                "bordered conv needs a 3x3 kernel with padding 1 or a 1x1 one without, stride 1 \
                 or 2 (got k {k}, pad {pad}, stride {stride})"
            )));
        }
        check_channels(&[cin, cout])?;
        check_length(
            "conv weight [Cout, Cin, k, k]",
            cout * cin * k * k,
            weight_oihw.len(),
        )?;
        check_length("epilogue scale [Cout]", cout, scale.len())?;
        check_length("epilogue shift [Cout]", cout, shift.len())?;
        let cs = storage_channels(cout);
        let mut weight = vec![0.0f32; k * k * cin * cs];
        for o in 0..cout {
            for i in 0..cin {
                for t in 0..k * k {
                    weight[(t * cin + i) * cs + o] =
                        weight_oihw[(o * cin + i) * k * k + t] * scale[o];
                }
            }
        }
        let mut bias = vec![0.0f32; cs];
        bias[..cout].copy_from_slice(shift);
        // The sigmoid is applied after the tiles (no vector exp), so those layers stay direct.
        let winograd = (k == 3
            && stride == 1
            && act != BorderedActivation::Sigmoid
            && cin.min(cs) >= WINOGRAD_MIN_CHANNELS
            && Winograd::fits(cin, cs))
        .then(|| Winograd::new(&weight, cin, cs));
        Ok(Self {
            cin,
            cout,
            cout_storage: cs,
            k,
            stride,
            weight,
            bias,
            act,
            winograd,
        })
    }

    pub fn in_channels(&self) -> usize {
        self.cin
    }

    pub fn out_channels(&self) -> usize {
        self.cout
    }

    /// Channels of the output map (`out_channels` rounded up to a whole vector block).
    pub fn out_storage(&self) -> usize {
        self.cout_storage
    }

    /// Output (height, width) for an input of the given size.
    pub fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        let pad = self.k / 2;
        (
            (h + 2 * pad - self.k) / self.stride + 1,
            (w + 2 * pad - self.k) / self.stride + 1,
        )
    }

    /// `act(conv(input))`, plus `post_add` (same shape as the output) after the activation.
    pub fn forward(
        &self,
        input: &BorderedMap,
        post_add: Option<&BorderedMap>,
    ) -> Result<BorderedMap, ConvError> {
        self.forward_with_buffer(input, post_add, Vec::new())
    }

    /// `forward` into the storage of `buf` (any content; reusing buffers saves the page
    /// faults of fresh allocations, a large share of the time of the thin full-size layers).
    pub fn forward_with_buffer(
        &self,
        input: &BorderedMap,
        post_add: Option<&BorderedMap>,
        buf: Vec<f32>,
    ) -> Result<BorderedMap, ConvError> {
        check_input_channels(self.cin, input.c)?;
        if input.h == 0 || input.w == 0 {
            return Err(ConvError::EmptyOutput {
                in_h: input.h,
                in_w: input.w,
                kh: self.k,
                kw: self.k,
            });
        }
        let (oh, ow) = self.output_size(input.h, input.w);
        if let Some(r) = post_add {
            if (r.h, r.w, r.c) != (oh, ow, self.cout_storage) {
                return Err(ConvError::Residual {
                    expected: (oh, ow, self.cout_storage),
                    found: (r.h, r.w, r.c),
                });
            }
        }
        // The maps' fields are public, so their storage is checked too: the kernels read it
        // unchecked.
        for m in std::iter::once(input).chain(post_add) {
            let expected = BorderedMap::storage_len(m.h, m.w, m.c);
            if m.data.len() != expected {
                return Err(ConvError::Parameters(format!(
                    "a bordered map of {}x{}x{} holds {} values, not {expected}",
                    m.h,
                    m.w,
                    m.c,
                    m.data.len()
                )));
            }
        }
        let mut out = BorderedMap::with_buffer(oh, ow, self.cout_storage, buf);
        self.forward_into(input, post_add, &mut out, tile_isa(), Algorithm::Fastest);
        Ok(out)
    }

    /// The convolution into `out` (of the output's shape, zero border, any interior; inputs
    /// checked) with the tiles of `isa`.
    fn forward_into(
        &self,
        input: &BorderedMap,
        post_add: Option<&BorderedMap>,
        out: &mut BorderedMap,
        isa: TileIsa,
        algorithm: Algorithm,
    ) {
        let (oh, ow) = (out.h, out.w);
        let (lo, hi) = match self.act {
            BorderedActivation::Relu => (0.0, f32::INFINITY),
            _ => (f32::NEG_INFINITY, f32::INFINITY),
        };
        if let (Some(wg), Algorithm::Fastest) = (&self.winograd, algorithm) {
            // SAFETY: the maps were checked by the caller: `input` is bordered `h x w x cin`,
            // `out` and `post_add` bordered `h x w x cout_storage` (stride 1, same size), the
            // bias has `cout_storage` values, and `isa` was detected.
            unsafe {
                wg.forward(
                    isa,
                    &input.data,
                    (oh, ow),
                    &self.bias,
                    (lo, hi),
                    post_add.map(|r| r.data.as_slice()),
                    &mut out.data,
                )
            };
            return;
        }
        let plan = plan(self.cout_storage, isa);
        let sigmoid = self.act == BorderedActivation::Sigmoid;
        // Tap offsets relative to the tile's base (bordered input pixel (s*ox, s*oy)): a 3x3
        // kernel reads rows/columns 0..3 of the bordered input, a 1x1 the centre (1, 1).
        let iw = input.w + 2;
        let base = if self.k == 3 { 0 } else { 1 };
        let taps: Vec<usize> = (0..self.k * self.k)
            .map(|t| ((base + t / self.k) * iw + base + t % self.k) * self.cin)
            .collect();
        let rows = super::rows_per_task(oh, 1);
        let n_tasks = oh.div_ceil(rows);
        let dst = SendPtr(out.data.as_mut_ptr());
        (0..n_tasks).into_par_iter().for_each(|task| {
            let d = dst;
            for oy in task * rows..((task + 1) * rows).min(oh) {
                let out_off = ((oy + 1) * (ow + 2) + 1) * self.cout_storage;
                let row = Row {
                    cin: self.cin,
                    cs: self.cout_storage,
                    in_px: self.stride * self.cin,
                    weight: &self.weight,
                    bias: &self.bias,
                    residual_first: false,
                    plan: &plan,
                    taps: &taps,
                    input: input.data[oy * self.stride * iw * self.cin..].as_ptr(),
                    // SAFETY: row `oy` of the interior lies inside `out`.
                    out: unsafe { d.0.add(out_off) },
                    residual: post_add
                        .filter(|_| !sigmoid)
                        .map(|r| r.data[out_off..].as_ptr()),
                    ow,
                    lo,
                    hi,
                };
                // SAFETY: every pointer of `row` covers what `run_row` reads and writes (see
                // `Row`), rows of different tasks are disjoint, and `isa` was detected.
                unsafe { run_row_dispatch(isa, &row) };
            }
        });
        if sigmoid {
            // A tile epilogue has no vector exp; this map is a thin head (one channel).
            let (c, n) = (self.cout_storage, self.cout);
            let rows: Vec<&mut [f32]> = out.data.chunks_mut((ow + 2) * c).collect();
            rows.into_par_iter().enumerate().for_each(|(y, row)| {
                if y == 0 || y == oh + 1 {
                    return;
                }
                let res = post_add.map(|r| &r.data[y * (ow + 2) * c..(y + 1) * (ow + 2) * c]);
                for x in 1..=ow {
                    for ch in x * c..x * c + n {
                        let v = 1.0 / (1.0 + (-row[ch]).exp());
                        row[ch] = v + res.map_or(0.0, |r| r[ch]);
                    }
                }
            });
        }
    }
}

/// A 1x1 convolution over `n` contiguous HWC pixels with the tiles of this module:
/// `out = clamp(input * weight_t + bias + residual, lo, hi)` (`weight_t` is `[cin][cout]`).
/// Returns false, doing nothing, when `cout` is not a whole number of vector blocks (a multiple
/// of 8, or 4); the caller then uses another kernel.
#[allow(clippy::too_many_arguments)]
pub(super) fn pointwise_pixels(
    weight_t: &[f32],
    bias: &[f32],
    cin: usize,
    cout: usize,
    input: &[f32],
    out: &mut [f32],
    residual: Option<&[f32]>,
    lo: f32,
    hi: f32,
) -> bool {
    if storage_channels(cout) != cout {
        return false;
    }
    let n = out.len() / cout;
    assert!(
        weight_t.len() == cin * cout
            && bias.len() == cout
            && input.len() == n * cin
            && out.len() == n * cout
            && residual.is_none_or(|r| r.len() == out.len()),
        "pointwise_pixels buffer sizes"
    );
    let plan = plan(cout, tile_isa());
    let row = Row {
        cin,
        cs: cout,
        in_px: cin,
        weight: weight_t,
        bias,
        residual_first: true,
        plan: &plan,
        taps: &[0],
        input: input.as_ptr(),
        out: out.as_mut_ptr(),
        residual: residual.map(|r| r.as_ptr()),
        ow: n,
        lo,
        hi,
    };
    // SAFETY: the sizes were checked above: `n` pixels of `cin` inputs, `cout` outputs and
    // residuals, one tap at offset 0; `out` is exclusively borrowed.
    unsafe { run_row_dispatch(tile_isa(), &row) };
    true
}

/// A 3x3 convolution (dilation 1) of a plain HWC map (`in_h x in_w x cin`) into `out`
/// (`oh x ow x cout`) with the tiles of this module, through a zero-bordered copy of the
/// input: `out = clamp(conv + bias, lo, hi)`, `weight_t` `[tap][cin][cout]`. Returns false,
/// doing nothing, when the padding before the first pixel exceeds one, the last taps would
/// need more than one pixel of padding after, or `cout` is not whole vector blocks.
#[allow(clippy::too_many_arguments)]
pub(super) fn dense3x3_hwc(
    weight_t: &[f32],
    bias: &[f32],
    cin: usize,
    cout: usize,
    stride: (usize, usize),
    pad_before: (usize, usize),
    input: (&[f32], usize, usize),
    out: (&mut [f32], usize, usize),
    lo: f32,
    hi: f32,
) -> bool {
    let (data, in_h, in_w) = input;
    let (out, oh, ow) = out;
    let fits = |o: usize, s: usize, pad: usize, n: usize| {
        pad <= 1 && o > 0 && (o - 1) * s + 2 + (1 - pad) <= n + 1
    };
    if storage_channels(cout) != cout
        || !fits(oh, stride.0, pad_before.0, in_h)
        || !fits(ow, stride.1, pad_before.1, in_w)
    {
        return false;
    }
    assert!(
        weight_t.len() == 9 * cin * cout
            && bias.len() == cout
            && data.len() == in_h * in_w * cin
            && out.len() == oh * ow * cout,
        "dense3x3_hwc buffer sizes"
    );
    let mut b = BorderedMap::with_buffer(in_h, in_w, cin, Vec::new());
    for y in 0..in_h {
        b.row_mut(y)
            .copy_from_slice(&data[y * in_w * cin..(y + 1) * in_w * cin]);
    }
    let iw = in_w + 2;
    let (by, bx) = (1 - pad_before.0, 1 - pad_before.1);
    let taps: Vec<usize> = (0..9)
        .map(|t| ((by + t / 3) * iw + bx + t % 3) * cin)
        .collect();
    let isa = tile_isa();
    let plan = plan(cout, isa);
    let rows = super::rows_per_task(oh, 1);
    let dst = SendPtr(out.as_mut_ptr());
    (0..oh.div_ceil(rows)).into_par_iter().for_each(|task| {
        let d = dst;
        for oy in task * rows..((task + 1) * rows).min(oh) {
            let row = Row {
                cin,
                cs: cout,
                in_px: stride.1 * cin,
                weight: weight_t,
                bias,
                residual_first: false,
                plan: &plan,
                taps: &taps,
                input: b.data[oy * stride.0 * iw * cin..].as_ptr(),
                // SAFETY: output row `oy` lies inside `out` (sizes checked above).
                out: unsafe { d.0.add(oy * ow * cout) },
                residual: None,
                ow,
                lo,
                hi,
            };
            // SAFETY: `fits` checked that every tap of every output pixel reads inside the
            // bordered copy; rows of different tasks are disjoint.
            unsafe { run_row_dispatch(isa, &row) };
        }
    });
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The textbook convolution on plain CHW arrays in f64.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        x: &[f32],
        cin: usize,
        h: usize,
        w: usize,
        wt: &[f32],
        cout: usize,
        k: usize,
        s: usize,
        scale: &[f32],
        shift: &[f32],
        act: BorderedActivation,
    ) -> Vec<f32> {
        let p = k / 2;
        let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        let mut out = vec![0.0f32; cout * oh * ow];
        for o in 0..cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = 0.0f64;
                    for i in 0..cin {
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * s + ky) as isize - p as isize;
                                let ix = (ox * s + kx) as isize - p as isize;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                acc += wt[((o * cin + i) * k + ky) * k + kx] as f64
                                    * x[(i * h + iy as usize) * w + ix as usize] as f64;
                            }
                        }
                    }
                    let y = scale[o] as f64 * acc + shift[o] as f64;
                    out[(o * oh + oy) * ow + ox] = match act {
                        BorderedActivation::None => y,
                        BorderedActivation::Relu => y.max(0.0),
                        BorderedActivation::Sigmoid => 1.0 / (1.0 + (-y).exp()),
                    } as f32;
                }
            }
        }
        out
    }

    fn random_vec(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect()
    }

    /// Every block kind of every ISA this CPU has, odd sizes (partial tiles), both strides,
    /// both kernels, every activation, the post-activation add, and a clean zero border; the
    /// Winograd layers (stride-1 3x3, 16 channels and more) also with the direct kernel.
    #[test]
    fn bordered_conv_matches_naive() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut isas = vec![TileIsa::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                isas.push(TileIsa::Avx2);
            }
            if tile_isa() == TileIsa::Avx512 {
                isas.push(TileIsa::Avx512);
            }
        }
        let acts = [
            BorderedActivation::None,
            BorderedActivation::Relu,
            BorderedActivation::Sigmoid,
        ];
        let mut case = 0;
        let mut winograd_layers = 0;
        for &(cin, cout) in &[
            (1, 4),
            (4, 8),
            (8, 24),
            (24, 64),
            (64, 65),
            (3, 1),
            (5, 144),
            (32, 16),
            (128, 40),
        ] {
            for &(k, s) in &[(3, 1), (3, 2), (1, 1), (1, 2)] {
                let (h, w) = (rng.gen_range(3..12), rng.gen_range(3..20));
                let x = random_vec(&mut rng, cin * h * w);
                let wt = random_vec(&mut rng, cout * cin * k * k);
                let scale: Vec<f32> = (0..cout).map(|_| rng.gen_range(0.5..2.0)).collect();
                let shift = random_vec(&mut rng, cout);
                let act = acts[case % 3];
                case += 1;
                let conv =
                    BorderedConv::new(&wt, cout, cin, k, s, k / 2, &scale, &shift, act).unwrap();
                let expect = naive(&x, cin, h, w, &wt, cout, k, s, &scale, &shift, act);
                let input = BorderedMap::from_chw(cin, h, w, &x, cin);
                let (oh, ow) = conv.output_size(h, w);
                let cs = conv.out_storage();
                let res_chw = random_vec(&mut rng, cout * oh * ow);
                let res = BorderedMap::from_chw(cout, oh, ow, &res_chw, cs);
                winograd_layers += conv.winograd.is_some() as usize;
                let algorithms = if conv.winograd.is_some() {
                    vec![Algorithm::Fastest, Algorithm::Direct]
                } else {
                    vec![Algorithm::Fastest]
                };
                for (&isa, &algorithm) in isas
                    .iter()
                    .flat_map(|i| algorithms.iter().map(move |a| (i, a)))
                {
                    let run = |post: Option<&BorderedMap>| {
                        // A reused buffer full of garbage: the border must be re-zeroed and
                        // every interior value overwritten.
                        let junk = vec![f32::NAN; (oh + 3) * (ow + 2) * cs];
                        let mut out = BorderedMap::with_buffer(oh, ow, cs, junk);
                        conv.forward_into(&input, post, &mut out, isa, algorithm);
                        out
                    };
                    // The direct kernel rounds like the naive sum. Winograd F(4x4, 3x3)'s
                    // transforms have coefficients up to 8, so it rounds at about 1e-5 of the
                    // layer's largest output, not of each output: its bound is relative.
                    let peak = expect.iter().fold(1.0f32, |m, e| m.max(e.abs()));
                    let tolerance = match algorithm {
                        Algorithm::Direct => 1e-4,
                        Algorithm::Fastest => 1e-4 * peak,
                    };
                    for post in [None, Some(&res)] {
                        let out = run(post);
                        let got = out.to_chw(cout);
                        let mut err = 0.0f32;
                        for (i, (&g, &e)) in got.iter().zip(&expect).enumerate() {
                            let e = e + post.map_or(0.0, |_| res_chw[i]);
                            err = err.max((g - e).abs());
                        }
                        assert!(
                            err < tolerance,
                            "{isa:?} {algorithm:?} {cin}->{cout} k{k} s{s} {act:?}: max error {err}"
                        );
                        // The border stays zero, so the next layer reads zero padding.
                        let border_sum: f32 = (0..oh + 2)
                            .flat_map(|y| {
                                let row = &out.data[y * (ow + 2) * cs..(y + 1) * (ow + 2) * cs];
                                let inner = y == 0 || y == oh + 1;
                                row.chunks(cs)
                                    .enumerate()
                                    .filter(move |(x, _)| inner || *x == 0 || *x == ow + 1)
                                    .map(|(_, px)| px.iter().map(|v| v.abs()).sum::<f32>())
                            })
                            .sum();
                        assert_eq!(border_sum, 0.0, "{isa:?} border");
                    }
                }
                // The public path with the detected ISA.
                let out = conv.forward(&input, None).unwrap().to_chw(cout);
                let err = out
                    .iter()
                    .zip(&expect)
                    .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                let peak = expect.iter().fold(1.0f32, |m, e| m.max(e.abs()));
                assert!(err < 1e-4 * peak, "forward {cin}->{cout} k{k} s{s}: {err}");
            }
        }
        assert!(
            winograd_layers >= 3,
            "{winograd_layers} cases with Winograd layers"
        );
    }

    #[test]
    fn bad_layers_and_inputs_are_refused() {
        let e = BorderedConv::new(
            &[0.0; 25],
            1,
            1,
            5,
            1,
            2,
            &[1.0],
            &[0.0],
            BorderedActivation::None,
        );
        assert!(matches!(e, Err(ConvError::Parameters(_))));
        let e = BorderedConv::new(
            &[0.0; 8],
            1,
            1,
            3,
            1,
            1,
            &[1.0],
            &[0.0],
            BorderedActivation::None,
        );
        assert!(matches!(e, Err(ConvError::WeightLength { .. })));
        let c = BorderedConv::new(
            &[0.0; 18],
            1,
            2,
            3,
            1,
            1,
            &[1.0],
            &[0.0],
            BorderedActivation::None,
        )
        .unwrap();
        let e = c.forward(&BorderedMap::zeros(4, 4, 3), None);
        assert!(matches!(e, Err(ConvError::InputChannels { .. })));
        let e = c.forward(
            &BorderedMap::zeros(4, 4, 2),
            Some(&BorderedMap::zeros(4, 5, 4)),
        );
        assert!(matches!(e, Err(ConvError::Residual { .. })));
        // A map whose storage does not match its size is refused, not read past its end.
        let mut short = BorderedMap::zeros(4, 4, 2);
        short.data.truncate(10);
        let e = c.forward(&short, None).unwrap_err().to_string();
        assert!(e.contains("4x4x2 holds 10 values, not 72"), "{e}");
    }
}
