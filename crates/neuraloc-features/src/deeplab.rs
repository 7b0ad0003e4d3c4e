//! DeepLabV3-MobileNetV2 (PASCAL VOC) as the semantic context encoder: runs the op list of
//! `deeplabv3_mnv2_pascal.graph.json` with the weights of `deeplabv3_mnv2_pascal.safetensors`
//! on the kernels of [`crate::conv`], and returns the 256-d `concat_projection` map at stride 16
//! (the context feature) and, for pictures, the 21-class segmentation.
//!
//! ## Pixel <-> feature-map coordinates
//! The network is run on the image padded (edge pixels repeated) on the right and bottom to the
//! next size of the form `16 k + 1`, never resized: with TensorFlow "same" padding such a size is
//! padded symmetrically at every stride-2 layer, so feature cell `(i, j)` is centred exactly on
//! image pixel `(u, v) = (16 j, 16 i)` (pixel centres at integer coordinates, as in
//! `neuraloc_geometry::Intrinsics`). A pixel `(u, v)` therefore reads the map at `(u / 16,
//! v / 16)`, which is also how DeepLab upsamples its logits (bilinear, align_corners).
//!
//! The graph is checked when loaded: known ops only, every input defined before use, channel
//! counts propagated from the 3-channel input, and every weight tensor present with the shape
//! the op implies (`[out, in/groups, kh, kw]`). A residual `add` right after the linear
//! projection that feeds it is fused into that projection's epilogue.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use image::RgbImage;
use rayon::prelude::*;
use serde::Deserialize;

use crate::buffer_pool::BufferPool;
use crate::conv::{Activation, ConvError, DenseConv, DepthwiseConv, Hwc, Padding, PointwiseConv};

/// File names inside the models folder.
pub const GRAPH_FILE: &str = "deeplabv3_mnv2_pascal.graph.json";
pub const WEIGHTS_FILE: &str = "deeplabv3_mnv2_pascal.safetensors";

/// Output stride of the context map, in input pixels.
pub const STRIDE: usize = 16;

/// Smallest accepted image side: below it the map would be a single cell.
pub const MIN_SIDE: u32 = 32;

/// The PASCAL VOC classes, in the order of the logits.
pub const PASCAL_CLASSES: [&str; 21] = [
    "background",
    "aeroplane",
    "bicycle",
    "bird",
    "boat",
    "bottle",
    "bus",
    "car",
    "cat",
    "chair",
    "cow",
    "diningtable",
    "dog",
    "horse",
    "motorbike",
    "person",
    "pottedplant",
    "sheep",
    "sofa",
    "train",
    "tvmonitor",
];

/// The usual PASCAL VOC colour of a class label (bits of the label spread over R, G, B).
pub fn pascal_colour(label: u8) -> [u8; 3] {
    let mut rgb = [0u8; 3];
    let mut l = label;
    for shift in (0..8).rev() {
        for (ch, value) in rgb.iter_mut().enumerate() {
            *value |= ((l >> ch) & 1) << shift;
        }
        l >>= 3;
    }
    rgb
}

/// Why the encoder cannot be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum DeeplabError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a DeepLab graph file: {reason}")]
    GraphFile { path: PathBuf, reason: String },
    #[error("{path}: op {op_index} ({op}): {reason}")]
    Graph {
        path: PathBuf,
        op_index: usize,
        op: String,
        reason: String,
    },
    #[error("{path}: not a readable safetensors file: {reason}")]
    WeightsFile { path: PathBuf, reason: String },
    #[error("{path}: tensor `{name}` is missing (expected shape {expected:?})")]
    MissingTensor {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
    },
    #[error("{path}: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    TensorShape {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("{path}: tensor `{name}` is {found}, expected F32")]
    TensorDtype {
        path: PathBuf,
        name: String,
        found: String,
    },
    #[error("{path}: tensor `{name}` holds NaN or infinite values")]
    NonFinite { path: PathBuf, name: String },
    #[error("no models folder found (set NEURALOC_MODELS or NEURALOC_SHARED)")]
    NoModelsDir,
    #[error("image is {width}x{height}; the context encoder needs at least {MIN_SIDE}x{MIN_SIDE}")]
    ImageTooSmall { width: u32, height: u32 },
    #[error("layer {layer}: {source}")]
    Layer { layer: String, source: ConvError },
}

// ---------------------------------------------------------------------------------------------
// The graph file.

#[derive(Debug, Deserialize)]
struct GraphJson {
    input: Option<InputJson>,
    ops: Vec<OpJson>,
}

#[derive(Debug, Deserialize)]
struct InputJson {
    uint8_scale: Option<f32>,
    uint8_zero_point: Option<f32>,
}

#[derive(Debug, Deserialize)]
struct OpJson {
    op: String,
    name: Option<String>,
    stride: Option<[usize; 2]>,
    dilation: Option<[usize; 2]>,
    padding: Option<String>,
    activation: Option<String>,
    kernel: Option<[usize; 2]>,
    out_channels: Option<usize>,
    groups: Option<usize>,
    #[serde(default)]
    inputs: Vec<String>,
    output: String,
    align_corners: Option<bool>,
    half_pixel_centers: Option<bool>,
}

// ---------------------------------------------------------------------------------------------
// The executable plan.

#[derive(Debug, Clone)]
enum Layer {
    Dense(DenseConv),
    Depthwise(DepthwiseConv),
    Pointwise(PointwiseConv),
}

impl Layer {
    /// Values in the layer's output for input `x` (0 where the shapes do not fit: the layer
    /// then reports that itself).
    fn output_len(&self, x: &Hwc) -> usize {
        let (size, channels) = match self {
            Layer::Dense(l) => (l.output_size(x.height, x.width), l.out_channels()),
            Layer::Depthwise(l) => (l.output_size(x.height, x.width), l.channels()),
            Layer::Pointwise(l) => (Ok((x.height, x.width)), l.out_channels()),
        };
        size.map_or(0, |(h, w)| h * w * channels)
    }
}

#[derive(Debug, Clone)]
enum Step {
    Conv {
        name: String,
        layer: Layer,
        input: usize,
        residual: Option<usize>,
        output: usize,
    },
    Add {
        a: usize,
        b: usize,
        output: usize,
    },
    GlobalAverage {
        input: usize,
        output: usize,
    },
    /// Bilinear, align_corners, to the spatial size of slot `like`.
    ResizeLike {
        input: usize,
        like: usize,
        output: usize,
    },
    Concat {
        inputs: Vec<usize>,
        output: usize,
    },
}

impl Step {
    fn output(&self) -> usize {
        match self {
            Step::Conv { output, .. }
            | Step::Add { output, .. }
            | Step::GlobalAverage { output, .. }
            | Step::ResizeLike { output, .. }
            | Step::Concat { output, .. } => *output,
        }
    }

    fn inputs(&self) -> Vec<usize> {
        match self {
            Step::Conv {
                input, residual, ..
            } => std::iter::once(*input).chain(*residual).collect(),
            Step::Add { a, b, .. } => vec![*a, *b],
            Step::GlobalAverage { input, .. } => vec![*input],
            Step::ResizeLike { input, like, .. } => vec![*input, *like],
            Step::Concat { inputs, .. } => inputs.clone(),
        }
    }
}

/// The loaded network.
#[derive(Debug, Clone)]
pub struct ContextEncoder {
    steps: Vec<Step>,
    n_slots: usize,
    input_slot: usize,
    /// Index of the `concat_projection` step and of the logits step.
    context_step: usize,
    logits_step: usize,
    context_channels: usize,
    classes: usize,
    input_scale: f32,
    input_zero: f32,
}

/// The 256-d context features of one image at stride 16 (HWC, see the module doc for the
/// pixel convention).
#[derive(Debug, Clone)]
pub struct ContextMap {
    map: Hwc,
    image_width: u32,
    image_height: u32,
}

/// Per-pixel class labels of an image (indices into [`PASCAL_CLASSES`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Segmentation {
    pub width: u32,
    pub height: u32,
    /// Row-major, one label per pixel.
    pub labels: Vec<u8>,
}

impl ContextEncoder {
    /// From the models folder (`GRAPH_FILE` and `WEIGHTS_FILE` inside it).
    pub fn load(models_dir: &Path) -> Result<Self, DeeplabError> {
        Self::load_files(&models_dir.join(GRAPH_FILE), &models_dir.join(WEIGHTS_FILE))
    }

    /// From the models folder found by `neuraloc_data::shared::models_dir`.
    pub fn load_default() -> Result<Self, DeeplabError> {
        let dir = neuraloc_data::shared::models_dir().ok_or(DeeplabError::NoModelsDir)?;
        Self::load(&dir)
    }

    /// From explicit graph and weight files.
    pub fn load_files(graph_path: &Path, weights_path: &Path) -> Result<Self, DeeplabError> {
        let text = std::fs::read(graph_path).map_err(|source| DeeplabError::Io {
            path: graph_path.to_path_buf(),
            source,
        })?;
        let graph: GraphJson =
            serde_json::from_slice(&text).map_err(|e| DeeplabError::GraphFile {
                path: graph_path.to_path_buf(),
                reason: e.to_string(),
            })?;
        let bytes = std::fs::read(weights_path).map_err(|source| DeeplabError::Io {
            path: weights_path.to_path_buf(),
            source,
        })?;
        let tensors = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
            DeeplabError::WeightsFile {
                path: weights_path.to_path_buf(),
                reason: e.to_string(),
            }
        })?;
        let weights = WeightSource {
            path: weights_path,
            tensors: &tensors,
        };
        build(graph_path, &graph, &weights)
    }

    /// Number of segmentation classes (21).
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// Channels of the context map (256).
    pub fn context_channels(&self) -> usize {
        self.context_channels
    }

    /// The context map of an image.
    pub fn encode(&self, image: &RgbImage) -> Result<ContextMap, DeeplabError> {
        self.encode_with(image, &BufferPool::none())
    }

    /// [`encode`](Self::encode), with the intermediate maps taken from `pool` and given back
    /// to it: a caller that encodes frame after frame keeps one pool for them all.
    pub fn encode_with(
        &self,
        image: &RgbImage,
        pool: &BufferPool,
    ) -> Result<ContextMap, DeeplabError> {
        let slots = self.run(image, self.context_step, pool)?;
        Ok(self.context_from(image, slots, pool))
    }

    /// The context map and the raw logits (`classes` channels at the same stride, HWC).
    pub fn encode_with_logits(&self, image: &RgbImage) -> Result<(ContextMap, Hwc), DeeplabError> {
        let pool = BufferPool::none();
        let mut slots = self.run(image, self.logits_step, &pool)?;
        let logits = slots[self.steps[self.logits_step].output()]
            .take()
            .expect("logits computed");
        Ok((self.context_from(image, slots, &pool), logits))
    }

    /// The 21-class segmentation at full image size: logits upsampled bilinearly (the pixel
    /// convention of the module doc) and the arg-max taken per pixel.
    pub fn segment(&self, image: &RgbImage) -> Result<Segmentation, DeeplabError> {
        let (_, logits) = self.encode_with_logits(image)?;
        Ok(upsample_argmax(&logits, image.width(), image.height()))
    }

    /// The context map out of `slots`; the other maps left in them go back to `pool`.
    fn context_from(
        &self,
        image: &RgbImage,
        mut slots: Vec<Option<Hwc>>,
        pool: &BufferPool,
    ) -> ContextMap {
        let map = slots[self.steps[self.context_step].output()]
            .take()
            .expect("context computed");
        for m in slots.into_iter().flatten() {
            pool.give(m.data);
        }
        ContextMap {
            map,
            image_width: image.width(),
            image_height: image.height(),
        }
    }

    /// Runs the steps `0..=last`; a slot is dropped after its last reader, except the outputs
    /// of the context and logits steps. Every map's storage comes from `pool`, and a dropped
    /// map's goes back to it.
    fn run(
        &self,
        image: &RgbImage,
        last: usize,
        pool: &BufferPool,
    ) -> Result<Vec<Option<Hwc>>, DeeplabError> {
        let input = self.prepare_input(image, pool)?;
        let mut last_use = vec![0usize; self.n_slots];
        for (i, s) in self.steps[..=last].iter().enumerate() {
            for slot in s.inputs() {
                last_use[slot] = i;
            }
        }
        let keep = [
            self.steps[self.context_step].output(),
            self.steps[self.logits_step].output(),
        ];
        let mut slots: Vec<Option<Hwc>> = vec![None; self.n_slots];
        slots[self.input_slot] = Some(input);
        fn get(slots: &[Option<Hwc>], i: usize) -> &Hwc {
            slots[i]
                .as_ref()
                .expect("the plan defines every slot before use")
        }
        for (i, step) in self.steps[..=last].iter().enumerate() {
            let out = match step {
                Step::Conv {
                    name,
                    layer,
                    input,
                    residual,
                    ..
                } => {
                    let x = get(&slots, *input);
                    let buf = pool.take(layer.output_len(x));
                    let r = match layer {
                        Layer::Dense(l) => l.forward_in(x, buf),
                        Layer::Depthwise(l) => l.forward_in(x, buf),
                        Layer::Pointwise(l) => {
                            l.forward_residual_in(x, residual.map(|r| get(&slots, r)), buf)
                        }
                    };
                    r.map_err(|source| DeeplabError::Layer {
                        layer: name.clone(),
                        source,
                    })?
                }
                Step::Add { a, b, .. } => {
                    let am = get(&slots, *a);
                    let mut data = pool.take(am.data.len());
                    data.clear();
                    data.extend_from_slice(&am.data);
                    let mut out = Hwc::from_vec(am.height, am.width, am.channels, data)
                        .expect("a copy has the same size");
                    let bm = get(&slots, *b);
                    if bm.shape() != out.shape() {
                        return Err(DeeplabError::Layer {
                            layer: format!("add {a}+{b}"),
                            source: ConvError::Residual {
                                expected: out.shape(),
                                found: bm.shape(),
                            },
                        });
                    }
                    out.data.iter_mut().zip(&bm.data).for_each(|(o, v)| *o += v);
                    out
                }
                Step::GlobalAverage { input, .. } => global_average(get(&slots, *input)),
                Step::ResizeLike { input, like, .. } => {
                    let l = get(&slots, *like);
                    let x = get(&slots, *input);
                    let buf = pool.take(l.height * l.width * x.channels);
                    resize_bilinear_align_corners(x, l.height, l.width, buf)
                }
                Step::Concat { inputs, .. } => {
                    let maps: Vec<&Hwc> = inputs.iter().map(|&s| get(&slots, s)).collect();
                    let n = maps.iter().map(|m| m.data.len()).sum();
                    concat_channels(&maps, pool.take(n))
                }
            };
            slots[step.output()] = Some(out);
            for slot in step.inputs() {
                if last_use[slot] == i && !keep.contains(&slot) {
                    if let Some(m) = slots[slot].take() {
                        pool.give(m.data);
                    }
                }
            }
        }
        Ok(slots)
    }

    /// `(u8 - zero) * scale`, padded by edge replication to `16 k + 1` on each axis.
    fn prepare_input(&self, image: &RgbImage, pool: &BufferPool) -> Result<Hwc, DeeplabError> {
        let (w, h) = image.dimensions();
        if w < MIN_SIDE || h < MIN_SIDE {
            return Err(DeeplabError::ImageTooSmall {
                width: w,
                height: h,
            });
        }
        let nw = network_side(w as usize);
        let nh = network_side(h as usize);
        let mut x = Hwc::zeros_in(nh, nw, 3, pool.take(nh * nw * 3));
        let raw = image.as_raw();
        let (scale, zero) = (self.input_scale, self.input_zero);
        x.data
            .par_chunks_mut(nw * 3)
            .enumerate()
            .for_each(|(y, row)| {
                let sy = y.min(h as usize - 1);
                let src = &raw[sy * w as usize * 3..(sy + 1) * w as usize * 3];
                for (xx, px) in row.chunks_exact_mut(3).enumerate() {
                    let sx = xx.min(w as usize - 1);
                    for c in 0..3 {
                        px[c] = (src[sx * 3 + c] as f32 - zero) * scale;
                    }
                }
            });
        Ok(x)
    }
}

/// The network side for an image side: the next `16 k + 1` (see the module doc).
pub fn network_side(side: usize) -> usize {
    STRIDE * (side.max(2) - 1).div_ceil(STRIDE) + 1
}

impl ContextMap {
    /// Channels (256).
    pub fn channels(&self) -> usize {
        self.map.channels
    }

    /// Map width in cells.
    pub fn width(&self) -> usize {
        self.map.width
    }

    /// Map height in cells.
    pub fn height(&self) -> usize {
        self.map.height
    }

    /// Size of the image the map was computed from.
    pub fn image_size(&self) -> (u32, u32) {
        (self.image_width, self.image_height)
    }

    /// The raw (not normalised) map, HWC.
    pub fn map(&self) -> &Hwc {
        &self.map
    }

    /// The raw map, taken out (to give its storage back to the pool it came from).
    pub fn into_map(self) -> Hwc {
        self.map
    }

    /// The raw map in CHW order (`[256, H', W']`, as the reference fixture stores it).
    pub fn to_chw(&self) -> Vec<f32> {
        self.map.to_chw()
    }

    /// Map coordinates (x, y) of image pixel (u, v): `(u / 16, v / 16)`.
    pub fn map_coords(u: f64, v: f64) -> (f64, f64) {
        (u / STRIDE as f64, v / STRIDE as f64)
    }

    /// The L2-normalised feature at image pixel (u, v), interpolated bilinearly; coordinates
    /// outside the map are clamped to its border. Writes `channels()` values into `out`
    /// (all zero when the interpolated feature is zero). No allocation: for hot loops.
    pub fn sample_into(&self, u: f64, v: f64, out: &mut [f32]) {
        let c = self.map.channels;
        assert_eq!(out.len(), c, "output slice must have one value per channel");
        let (fx, fy) = Self::map_coords(u, v);
        let fx = fx.clamp(0.0, (self.map.width - 1) as f64);
        let fy = fy.clamp(0.0, (self.map.height - 1) as f64);
        let x0 = (fx.floor() as usize).min(self.map.width - 1);
        let y0 = (fy.floor() as usize).min(self.map.height - 1);
        let x1 = (x0 + 1).min(self.map.width - 1);
        let y1 = (y0 + 1).min(self.map.height - 1);
        let ax = (fx - x0 as f64) as f32;
        let ay = (fy - y0 as f64) as f32;
        let w = [
            (1.0 - ax) * (1.0 - ay),
            ax * (1.0 - ay),
            (1.0 - ax) * ay,
            ax * ay,
        ];
        let p = [
            self.map.pixel(x0, y0),
            self.map.pixel(x1, y0),
            self.map.pixel(x0, y1),
            self.map.pixel(x1, y1),
        ];
        let mut norm = 0.0f32;
        for (ch, o) in out.iter_mut().enumerate() {
            let val = w[0] * p[0][ch] + w[1] * p[1][ch] + w[2] * p[2][ch] + w[3] * p[3][ch];
            *o = val;
            norm += val * val;
        }
        if norm > 0.0 {
            let inv = 1.0 / norm.sqrt();
            out.iter_mut().for_each(|o| *o *= inv);
        }
    }

    /// [`Self::sample_into`], allocating.
    pub fn sample(&self, u: f64, v: f64) -> Vec<f32> {
        let mut out = vec![0.0; self.map.channels];
        self.sample_into(u, v, &mut out);
        out
    }
}

// ---------------------------------------------------------------------------------------------
// Non-convolution ops.

fn global_average(x: &Hwc) -> Hwc {
    let mut sum = vec![0.0f64; x.channels];
    for px in x.data.chunks_exact(x.channels) {
        for (s, &v) in sum.iter_mut().zip(px) {
            *s += v as f64;
        }
    }
    let n = (x.height * x.width) as f64;
    Hwc::from_vec(
        1,
        1,
        x.channels,
        sum.iter().map(|s| (s / n) as f32).collect(),
    )
    .expect("sizes agree")
}

/// Source index pairs and weights for an align_corners resize along one axis.
fn align_corners_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    (0..n_out)
        .map(|o| {
            let s = if n_out > 1 {
                o as f64 * (n_in - 1) as f64 / (n_out - 1) as f64
            } else {
                0.0
            };
            let i0 = (s.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, (s - i0 as f64) as f32)
        })
        .collect()
}

fn resize_bilinear_align_corners(x: &Hwc, oh: usize, ow: usize, buf: Vec<f32>) -> Hwc {
    let c = x.channels;
    let ty = align_corners_taps(x.height, oh);
    let tx = align_corners_taps(x.width, ow);
    let mut out = Hwc::zeros_in(oh, ow, c, buf);
    out.data
        .par_chunks_mut(ow * c)
        .zip(ty.par_iter())
        .for_each(|(row, &(y0, y1, ay))| {
            for (px, &(x0, x1, ax)) in row.chunks_exact_mut(c).zip(&tx) {
                let (a, b, cc, d) = (
                    x.pixel(x0, y0),
                    x.pixel(x1, y0),
                    x.pixel(x0, y1),
                    x.pixel(x1, y1),
                );
                for ch in 0..c {
                    let top = a[ch] + (b[ch] - a[ch]) * ax;
                    let bot = cc[ch] + (d[ch] - cc[ch]) * ax;
                    px[ch] = top + (bot - top) * ay;
                }
            }
        });
    out
}

fn concat_channels(maps: &[&Hwc], buf: Vec<f32>) -> Hwc {
    let (h, w) = (maps[0].height, maps[0].width);
    let c: usize = maps.iter().map(|m| m.channels).sum();
    let mut out = Hwc::zeros_in(h, w, c, buf);
    for (p, px) in out.data.chunks_exact_mut(c).enumerate() {
        let mut off = 0;
        for m in maps {
            px[off..off + m.channels]
                .copy_from_slice(&m.data[p * m.channels..(p + 1) * m.channels]);
            off += m.channels;
        }
    }
    out
}

/// Labels at full image size from logits at stride 16 (pixel (u, v) reads map (u/16, v/16),
/// bilinearly, clamped at the border), arg-max per pixel.
pub fn upsample_argmax(logits: &Hwc, width: u32, height: u32) -> Segmentation {
    let k = logits.channels;
    let (w, h) = (width as usize, height as usize);
    let clamp_tap = |p: usize, n: usize| {
        let s = p as f64 / STRIDE as f64;
        let i0 = (s.floor() as usize).min(n - 1);
        let i1 = (i0 + 1).min(n - 1);
        (i0, i1, (s - s.floor()) as f32)
    };
    let tx: Vec<_> = (0..w).map(|u| clamp_tap(u, logits.width)).collect();
    let mut labels = vec![0u8; w * h];
    labels.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let (y0, y1, ay) = clamp_tap(v, logits.height);
        let mut scores = vec![0.0f32; k];
        for (lab, &(x0, x1, ax)) in row.iter_mut().zip(&tx) {
            let (a, b, c, d) = (
                logits.pixel(x0, y0),
                logits.pixel(x1, y0),
                logits.pixel(x0, y1),
                logits.pixel(x1, y1),
            );
            for ch in 0..k {
                let top = a[ch] + (b[ch] - a[ch]) * ax;
                let bot = c[ch] + (d[ch] - c[ch]) * ax;
                scores[ch] = top + (bot - top) * ay;
            }
            *lab = argmax(&scores) as u8;
        }
    });
    Segmentation {
        width,
        height,
        labels,
    }
}

/// Index of the largest value (the first one on ties).
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

// ---------------------------------------------------------------------------------------------
// Building the plan from the graph and the weights.

struct WeightSource<'a> {
    path: &'a Path,
    tensors: &'a safetensors::SafeTensors<'a>,
}

impl WeightSource<'_> {
    fn get(&self, name: &str, expected: &[usize]) -> Result<Vec<f32>, DeeplabError> {
        let t = self
            .tensors
            .tensor(name)
            .map_err(|_| DeeplabError::MissingTensor {
                path: self.path.to_path_buf(),
                name: name.into(),
                expected: expected.to_vec(),
            })?;
        if t.dtype() != safetensors::Dtype::F32 {
            return Err(DeeplabError::TensorDtype {
                path: self.path.to_path_buf(),
                name: name.into(),
                found: format!("{:?}", t.dtype()),
            });
        }
        if t.shape() != expected {
            return Err(DeeplabError::TensorShape {
                path: self.path.to_path_buf(),
                name: name.into(),
                expected: expected.to_vec(),
                found: t.shape().to_vec(),
            });
        }
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if v.iter().any(|x| !x.is_finite()) {
            return Err(DeeplabError::NonFinite {
                path: self.path.to_path_buf(),
                name: name.into(),
            });
        }
        Ok(v)
    }
}

fn build(
    graph_path: &Path,
    graph: &GraphJson,
    weights: &WeightSource<'_>,
) -> Result<ContextEncoder, DeeplabError> {
    let err = |i: usize, op: &OpJson, reason: String| DeeplabError::Graph {
        path: graph_path.to_path_buf(),
        op_index: i,
        op: op.name.clone().unwrap_or_else(|| op.op.clone()),
        reason,
    };
    if graph.ops.is_empty() {
        return Err(DeeplabError::GraphFile {
            path: graph_path.to_path_buf(),
            reason: "no ops".into(),
        });
    }
    // Slot of each tensor name; channels and "spatial is 1x1" of each slot.
    let mut slot_of: HashMap<String, usize> = HashMap::new();
    let mut channels: Vec<usize> = Vec::new();
    let mut readers: Vec<usize> = Vec::new();
    let input_name = graph.ops[0]
        .inputs
        .first()
        .cloned()
        .ok_or_else(|| err(0, &graph.ops[0], "the first op has no input".into()))?;
    slot_of.insert(input_name, 0);
    channels.push(3);
    readers.push(0);
    for op in &graph.ops {
        if !slot_of.contains_key(&op.output) {
            slot_of.insert(op.output.clone(), channels.len());
            channels.push(0);
            readers.push(0);
        }
    }
    for op in &graph.ops {
        for i in &op.inputs {
            if let Some(&s) = slot_of.get(i) {
                readers[s] += 1;
            }
        }
    }

    let mut defined = vec![false; channels.len()];
    defined[0] = true;
    let mut steps: Vec<Step> = Vec::new();
    let mut seen_logits = false;
    for (i, op) in graph.ops.iter().enumerate() {
        if seen_logits {
            // After the logits only the upsampling head may follow: `segment` implements it.
            if op.op != "resize_bilinear" && op.op != "arg_max" {
                return Err(err(i, op, "unexpected op after the logits".into()));
            }
            continue;
        }
        let mut ins = Vec::with_capacity(op.inputs.len());
        for name in &op.inputs {
            match slot_of.get(name) {
                Some(&s) if defined[s] => ins.push(s),
                _ => {
                    return Err(err(
                        i,
                        op,
                        format!("input `{name}` is not defined before use"),
                    ))
                }
            }
        }
        let out = slot_of[&op.output];
        let step = match op.op.as_str() {
            "conv_2d" | "depthwise_conv_2d" => {
                let (step, cout) = build_conv(i, op, &ins, out, &channels, weights, &err)?;
                seen_logits |= op.name.as_deref() == Some("logits.semantic");
                channels[out] = cout;
                step
            }
            "add" => {
                if ins.len() != 2 || channels[ins[0]] != channels[ins[1]] {
                    return Err(err(
                        i,
                        op,
                        "add needs two inputs with equal channels".into(),
                    ));
                }
                channels[out] = channels[ins[0]];
                // Fuse into the projection that produced the first operand, when nothing else
                // reads that projection and it has no activation (add would follow it).
                let fusable = match steps.last_mut() {
                    Some(Step::Conv {
                        layer: Layer::Pointwise(p),
                        output,
                        residual: None,
                        ..
                    }) => {
                        *output == ins[0]
                            && readers[ins[0]] == 1
                            && p.activation() == Activation::None
                    }
                    _ => false,
                };
                if fusable {
                    if let Some(Step::Conv {
                        residual, output, ..
                    }) = steps.last_mut()
                    {
                        *residual = Some(ins[1]);
                        *output = out;
                    }
                    defined[out] = true;
                    continue;
                }
                Step::Add {
                    a: ins[0],
                    b: ins[1],
                    output: out,
                }
            }
            "average_pool_2d" => {
                if ins.len() != 1 {
                    return Err(err(i, op, "average pool needs one input".into()));
                }
                channels[out] = channels[ins[0]];
                Step::GlobalAverage {
                    input: ins[0],
                    output: out,
                }
            }
            "resize_bilinear" => {
                if ins.len() != 1 {
                    return Err(err(i, op, "resize needs one input".into()));
                }
                if op.align_corners != Some(true) || op.half_pixel_centers == Some(true) {
                    return Err(err(
                        i,
                        op,
                        "only align_corners resizing is supported".into(),
                    ));
                }
                // The target size is that of the other input of the concatenation reading it.
                let like = graph.ops[i + 1..]
                    .iter()
                    .find(|o| o.op == "concatenation" && o.inputs.contains(&op.output))
                    .and_then(|o| o.inputs.iter().find(|n| **n != op.output))
                    .and_then(|n| slot_of.get(n).copied())
                    .ok_or_else(|| {
                        err(
                            i,
                            op,
                            "resize whose target size is not a concat partner".into(),
                        )
                    })?;
                channels[out] = channels[ins[0]];
                // `like` may be defined later than this op (it is in this graph: aspp0 follows
                // the pooling branch); the step is deferred until then.
                Step::ResizeLike {
                    input: ins[0],
                    like,
                    output: out,
                }
            }
            "concatenation" => {
                if ins.is_empty() {
                    return Err(err(i, op, "concatenation without inputs".into()));
                }
                channels[out] = ins.iter().map(|&s| channels[s]).sum();
                Step::Concat {
                    inputs: ins,
                    output: out,
                }
            }
            other => return Err(err(i, op, format!("unsupported op `{other}`"))),
        };
        steps.push(step);
        defined[out] = true;
    }
    // Resizes read the size of a slot that may be defined after them: move each resize to just
    // after both of its inputs exist.
    let steps = order_steps(steps, channels.len()).ok_or_else(|| DeeplabError::GraphFile {
        path: graph_path.to_path_buf(),
        reason: "a resize reads the size of a tensor that is never computed".into(),
    })?;
    // Positions after reordering.
    let find = |name: &str| {
        steps
            .iter()
            .position(|s| matches!(s, Step::Conv { name: n, .. } if n == name))
            .ok_or_else(|| DeeplabError::GraphFile {
                path: graph_path.to_path_buf(),
                reason: format!("no `{name}` conv"),
            })
    };
    let context_step = find("concat_projection")?;
    let logits_step = find("logits.semantic")?;
    let context_channels = match &steps[context_step] {
        Step::Conv {
            layer: Layer::Pointwise(p),
            ..
        } => p.out_channels(),
        Step::Conv {
            layer: Layer::Dense(d),
            ..
        } => d.out_channels(),
        _ => 0,
    };
    let classes = match &steps[logits_step] {
        Step::Conv {
            layer: Layer::Pointwise(p),
            ..
        } => p.out_channels(),
        _ => 0,
    };
    if classes == 0 || classes > 256 {
        return Err(DeeplabError::GraphFile {
            path: graph_path.to_path_buf(),
            reason: format!("the logits must be a 1x1 conv with 1-256 classes, got {classes}"),
        });
    }
    let input = graph.input.as_ref();
    Ok(ContextEncoder {
        steps,
        n_slots: channels.len(),
        input_slot: 0,
        context_step,
        logits_step,
        context_channels,
        classes,
        input_scale: input.and_then(|i| i.uint8_scale).unwrap_or(1.0 / 128.0),
        input_zero: input.and_then(|i| i.uint8_zero_point).unwrap_or(128.0),
    })
}

/// A stable topological order: each step runs once all of its inputs exist (`None` if some
/// step can never run).
fn order_steps(steps: Vec<Step>, n_slots: usize) -> Option<Vec<Step>> {
    let mut ready = vec![false; n_slots];
    ready[0] = true;
    let mut pending: Vec<Step> = steps;
    let mut out = Vec::with_capacity(pending.len());
    while !pending.is_empty() {
        let pos = pending
            .iter()
            .position(|s| s.inputs().iter().all(|&i| ready[i]))?;
        let s = pending.remove(pos);
        ready[s.output()] = true;
        out.push(s);
    }
    Some(out)
}

fn graph_activation(op: &OpJson) -> Option<Activation> {
    match op.activation.as_deref() {
        None | Some("none") => Some(Activation::None),
        Some("relu") => Some(Activation::Relu),
        Some("relu6") => Some(Activation::Relu6),
        Some(_) => None,
    }
}

#[allow(clippy::too_many_arguments)]
fn build_conv(
    i: usize,
    op: &OpJson,
    ins: &[usize],
    out: usize,
    channels: &[usize],
    weights: &WeightSource<'_>,
    err: &dyn Fn(usize, &OpJson, String) -> DeeplabError,
) -> Result<(Step, usize), DeeplabError> {
    let name = op
        .name
        .clone()
        .ok_or_else(|| err(i, op, "conv without a weight name".into()))?;
    if ins.len() != 1 {
        return Err(err(i, op, "conv needs exactly one input".into()));
    }
    let cin = channels[ins[0]];
    let cout = op
        .out_channels
        .ok_or_else(|| err(i, op, "missing out_channels".into()))?;
    let [kh, kw] = op
        .kernel
        .ok_or_else(|| err(i, op, "missing kernel".into()))?;
    let stride = op.stride.unwrap_or([1, 1]);
    let dilation = op.dilation.unwrap_or([1, 1]);
    let groups = op.groups.unwrap_or(1);
    let activation = graph_activation(op)
        .ok_or_else(|| err(i, op, format!("unknown activation {:?}", op.activation)))?;
    let padding = match op.padding.as_deref() {
        Some("same") | None => Padding::Same,
        Some("valid") => Padding::Explicit {
            top: 0,
            bottom: 0,
            left: 0,
            right: 0,
        },
        Some(p) => return Err(err(i, op, format!("unknown padding `{p}`"))),
    };
    let depthwise = op.op == "depthwise_conv_2d";
    if depthwise && (groups != cin || cout != cin) {
        return Err(err(
            i,
            op,
            format!("depthwise conv must have groups = in = out channels ({cin}), got groups {groups}, out {cout}"),
        ));
    }
    if !depthwise && groups != 1 {
        return Err(err(
            i,
            op,
            format!("grouped dense conv (groups {groups}) unsupported"),
        ));
    }
    let in_per_group = if depthwise { 1 } else { cin };
    let w = weights.get(&format!("{name}.weight"), &[cout, in_per_group, kh, kw])?;
    let b = weights.get(&format!("{name}.bias"), &[cout])?;
    let conv_err = |source| DeeplabError::Layer {
        layer: name.clone(),
        source,
    };
    let layer = if depthwise {
        Layer::Depthwise(
            DepthwiseConv::new(
                cin,
                (kh, kw),
                &w,
                Some(&b),
                (stride[0], stride[1]),
                (dilation[0], dilation[1]),
                padding,
                activation,
            )
            .map_err(conv_err)?,
        )
    } else if kh == 1 && kw == 1 && stride == [1, 1] {
        Layer::Pointwise(PointwiseConv::new(cin, cout, &w, Some(&b), activation).map_err(conv_err)?)
    } else {
        Layer::Dense(
            DenseConv::new(
                cin,
                cout,
                (kh, kw),
                &w,
                Some(&b),
                (stride[0], stride[1]),
                (dilation[0], dilation[1]),
                padding,
                activation,
            )
            .map_err(conv_err)?,
        )
    };
    Ok((
        Step::Conv {
            name,
            layer,
            input: ins[0],
            residual: None,
            output: out,
        },
        cout,
    ))
}
