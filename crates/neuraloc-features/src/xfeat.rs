//! The XFeat network (CVPR 2024): grey image in, a 64-d dense descriptor map, 65-channel
//! keypoint logits (8x8 cells + dustbin) and a reliability heatmap out, all at 1/8 resolution.
//! The layer list follows `modules/model.py` of verlab/accelerated_features; batch norms
//! (`affine=False`, eval mode) are folded into the convolutions, which run as direct kernels
//! on bordered HWC maps (`conv::BorderedConv`, see there why not im2col).

use std::collections::HashMap;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use crate::buffer_pool::BufferPool;
use crate::conv::{BorderedActivation, BorderedConv, BorderedMap};
use crate::gemm_conv::FeatureMap;
use crate::image_input::{xfeat_input_in, RgbImage};
use crate::keypoints::DenseMap;
use crate::local::{DenseDescriptors, LocalFeatureExtractor, LocalFeatures};
use crate::weights::{WeightTensor, Weights, WeightsError};
mod ops;

const BN_EPS: f32 = 1e-5;

/// `(name, c_in, c_out, kernel, stride, pad)` of every conv + BN + ReLU layer.
const BASIC_LAYERS: &[(&str, usize, usize, usize, usize, usize)] = &[
    ("block1.0", 1, 4, 3, 1, 1),
    ("block1.1", 4, 8, 3, 2, 1),
    ("block1.2", 8, 8, 3, 1, 1),
    ("block1.3", 8, 24, 3, 2, 1),
    ("block2.0", 24, 24, 3, 1, 1),
    ("block2.1", 24, 24, 3, 1, 1),
    ("block3.0", 24, 64, 3, 2, 1),
    ("block3.1", 64, 64, 3, 1, 1),
    ("block3.2", 64, 64, 1, 1, 0),
    ("block4.0", 64, 64, 3, 2, 1),
    ("block4.1", 64, 64, 3, 1, 1),
    ("block4.2", 64, 64, 3, 1, 1),
    ("block5.0", 64, 128, 3, 2, 1),
    ("block5.1", 128, 128, 3, 1, 1),
    ("block5.2", 128, 128, 3, 1, 1),
    ("block5.3", 128, 64, 1, 1, 0),
    ("block_fusion.0", 64, 64, 3, 1, 1),
    ("block_fusion.1", 64, 64, 3, 1, 1),
    ("heatmap_head.0", 64, 64, 1, 1, 0),
    ("heatmap_head.1", 64, 64, 1, 1, 0),
    ("keypoint_head.0", 64, 64, 1, 1, 0),
    ("keypoint_head.1", 64, 64, 1, 1, 0),
    ("keypoint_head.2", 64, 64, 1, 1, 0),
];

/// `(name, c_in, c_out, activation)` of the plain 1x1 convolutions with bias.
const PLAIN_CONVS: &[(&str, usize, usize, BorderedActivation)] = &[
    ("skip1.1", 1, 24, BorderedActivation::None),
    ("block_fusion.2", 64, 64, BorderedActivation::None),
    ("heatmap_head.2", 64, 1, BorderedActivation::Sigmoid),
    ("keypoint_head.3", 64, 65, BorderedActivation::None),
];

/// Raw network outputs at 1/8 of the input resolution.
#[derive(Clone, Debug)]
pub struct XFeatOutput {
    /// 64 x H/8 x W/8, before L2 normalisation.
    pub feats: FeatureMap,
    /// 65 x H/8 x W/8 logits: 64 cells of an 8x8 block (row-major) + dustbin.
    pub keypoint_logits: FeatureMap,
    /// 1 x H/8 x W/8 reliability, after the sigmoid.
    pub heatmap: FeatureMap,
}

/// The XFeat backbone and heads with weights loaded.
#[derive(Clone, Debug)]
pub struct XFeatNet {
    layers: HashMap<&'static str, BorderedConv>,
    pool: BufferPool,
}

/// Maps an XFeat pass keeps between frames: a forward pass has fewer than this alive at once.
const POOLED_MAPS: usize = 16;

/// The network outputs as bordered HWC maps (the extraction path reads them directly).
struct BorderedOutput {
    feats: BorderedMap,
    /// 65 channels used of `logits.c`.
    logits: BorderedMap,
    /// 1 channel used of `heatmap.c`.
    heatmap: BorderedMap,
}

impl XFeatNet {
    /// Loads `xfeat.pt` (or a safetensors file with the same tensor names).
    pub fn load(path: &Path) -> Result<Self, WeightsError> {
        Self::from_weights(&Weights::load(path, "XFeat")?)
    }

    pub fn from_weights(w: &Weights) -> Result<Self, WeightsError> {
        // Shapes are checked by `Weights::get` and the kernels/strides come from the table
        // above, which `BorderedConv` supports, so building a layer cannot fail.
        const TABLE: &str = "XFeat layer table fits BorderedConv";
        let mut layers = HashMap::new();
        for &(name, ci, co, k, s, p) in BASIC_LAYERS {
            let weight = w.get(&format!("{name}.layer.0.weight"), &[co, ci, k, k])?;
            let mean = w.get(&format!("{name}.layer.1.running_mean"), &[co])?;
            let var = w.get(&format!("{name}.layer.1.running_var"), &[co])?;
            // Eval-mode batch norm without affine parameters: (x - mean) / sqrt(var + eps).
            let scale: Vec<f32> = var.iter().map(|v| 1.0 / (v + BN_EPS).sqrt()).collect();
            let shift: Vec<f32> = mean.iter().zip(&scale).map(|(m, s)| -m * s).collect();
            let conv = BorderedConv::new(
                weight,
                co,
                ci,
                k,
                s,
                p,
                &scale,
                &shift,
                BorderedActivation::Relu,
            )
            .expect(TABLE);
            layers.insert(name, conv);
        }
        for &(name, ci, co, act) in PLAIN_CONVS {
            let weight = w.get(&format!("{name}.weight"), &[co, ci, 1, 1])?;
            let bias = w.get(&format!("{name}.bias"), &[co])?;
            let conv =
                BorderedConv::new(weight, co, ci, 1, 1, 0, &vec![1.0; co], bias, act).expect(TABLE);
            layers.insert(name, conv);
        }
        Ok(Self {
            layers,
            pool: BufferPool::new(POOLED_MAPS),
        })
    }

    /// A network with PyTorch's default initialisation (uniform in +-1/sqrt(fan_in), batch
    /// norm statistics 0 / 1): the control that proves a matching test depends on the weights.
    pub fn random(seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut t = HashMap::new();
        let mut uniform = |shape: Vec<usize>, fan_in: usize| {
            let b = 1.0 / (fan_in as f32).sqrt();
            let n = shape.iter().product();
            WeightTensor {
                shape,
                data: (0..n).map(|_| rng.gen_range(-b..b)).collect(),
            }
        };
        for &(name, ci, co, k, _, _) in BASIC_LAYERS {
            t.insert(
                format!("{name}.layer.0.weight"),
                uniform(vec![co, ci, k, k], ci * k * k),
            );
            t.insert(
                format!("{name}.layer.1.running_mean"),
                WeightTensor {
                    shape: vec![co],
                    data: vec![0.0; co],
                },
            );
            t.insert(
                format!("{name}.layer.1.running_var"),
                WeightTensor {
                    shape: vec![co],
                    data: vec![1.0; co],
                },
            );
        }
        for &(name, ci, co, _) in PLAIN_CONVS {
            t.insert(format!("{name}.weight"), uniform(vec![co, ci, 1, 1], ci));
            t.insert(format!("{name}.bias"), uniform(vec![co], ci));
        }
        Self::from_weights(&Weights::from_tensors("XFeat", t))
            .expect("random XFeat weights have the expected shapes")
    }

    /// Runs layer `name` on `x` (adding `post_add` after its activation), into a pooled buffer.
    fn run(
        &self,
        name: &'static str,
        x: &BorderedMap,
        post_add: Option<&BorderedMap>,
    ) -> BorderedMap {
        let layer = &self.layers[name];
        let (h, w) = layer.output_size(x.h, x.w);
        let buf = self
            .pool
            .take(BorderedMap::storage_len(h, w, layer.out_storage()));
        layer
            .forward_with_buffer(x, post_add, buf)
            .expect("XFeat's layers are chained with matching shapes")
    }

    /// The layers in order; each intermediate map goes back to the pool.
    fn run_seq(&self, names: &[&'static str], x: &BorderedMap) -> BorderedMap {
        let mut y = self.run(names[0], x, None);
        for n in &names[1..] {
            let next = self.run(n, &y, None);
            self.pool.give(std::mem::replace(&mut y, next).data);
        }
        y
    }

    /// Runs the network on a grey image (1 x H x W, any affine intensity scale: the instance
    /// norm removes it). H and W must be multiples of 32.
    pub fn forward(&self, grey: &FeatureMap) -> XFeatOutput {
        let out = self.forward_bordered(grey);
        let (h, w) = (out.feats.h, out.feats.w);
        let chw = XFeatOutput {
            feats: FeatureMap::from_vec(64, h, w, out.feats.to_chw(64)),
            keypoint_logits: FeatureMap::from_vec(65, h, w, out.logits.to_chw(65)),
            heatmap: FeatureMap::from_vec(1, h, w, out.heatmap.to_chw(1)),
        };
        self.recycle(out);
        chw
    }

    fn recycle(&self, out: BorderedOutput) {
        self.pool.give(out.feats.data);
        self.pool.give(out.logits.data);
        self.pool.give(out.heatmap.data);
    }

    fn forward_bordered(&self, grey: &FeatureMap) -> BorderedOutput {
        assert!(
            grey.c == 1
                && grey.h.is_multiple_of(32)
                && grey.w.is_multiple_of(32)
                && grey.h > 0
                && grey.w > 0,
            "XFeat input must be 1 x H x W with H, W multiples of 32"
        );
        let (h, w) = (grey.h, grey.w);
        let x = ops::instance_norm(
            &grey.data,
            h,
            w,
            self.pool.take(BorderedMap::storage_len(h, w, 1)),
        );
        let pooled = ops::avg_pool(
            &x,
            4,
            self.pool.take(BorderedMap::storage_len(h / 4, w / 4, 1)),
        );
        let buf = self.pool.take(BorderedMap::storage_len(h / 8, w / 8, 64));
        let unfolded = ops::pixel_unshuffle(&x, 8, buf);
        let skip = self.run("skip1.1", &pooled, None);
        let x1 = self.run_seq(&["block1.0", "block1.1", "block1.2"], &x);
        // x2 = block2(block1(x) + skip1(x)): the skip is added after block1.3's ReLU.
        let x1b = self.run("block1.3", &x1, Some(&skip));
        for m in [x, pooled, skip, x1] {
            self.pool.give(m.data);
        }
        let x2 = self.run_seq(&["block2.0", "block2.1"], &x1b);
        self.pool.give(x1b.data);
        let x3 = self.run_seq(&["block3.0", "block3.1", "block3.2"], &x2);
        self.pool.give(x2.data);
        let x4 = self.run_seq(&["block4.0", "block4.1", "block4.2"], &x3);
        let x5 = self.run_seq(&["block5.0", "block5.1", "block5.2", "block5.3"], &x4);
        let mut fused = x3;
        ops::add_upsampled(&mut fused, &x4);
        ops::add_upsampled(&mut fused, &x5);
        self.pool.give(x4.data);
        self.pool.give(x5.data);
        let feats = self.run_seq(
            &["block_fusion.0", "block_fusion.1", "block_fusion.2"],
            &fused,
        );
        self.pool.give(fused.data);
        let heatmap = self.run_seq(
            &["heatmap_head.0", "heatmap_head.1", "heatmap_head.2"],
            &feats,
        );
        let logits = self.run_seq(
            &[
                "keypoint_head.0",
                "keypoint_head.1",
                "keypoint_head.2",
                "keypoint_head.3",
            ],
            &unfolded,
        );
        self.pool.give(unfolded.data);
        BorderedOutput {
            feats,
            logits,
            heatmap,
        }
    }
}

/// The first `c` channels of a bordered map's interior as a pixel-major dense map.
fn dense_from_bordered(m: &BorderedMap, c: usize, mut data: Vec<f32>) -> DenseMap {
    // Every value is written below: a kept buffer is only sized, not cleared.
    data.resize(m.h * m.w * c, 0.0);
    data.par_chunks_mut(m.w * c)
        .enumerate()
        .for_each(|(y, dst)| {
            for (d, src) in dst.chunks_exact_mut(c).zip(m.row(y).chunks_exact(m.c)) {
                d.copy_from_slice(&src[..c]);
            }
        });
    DenseMap {
        c,
        h: m.h,
        w: m.w,
        data,
    }
}

/// XFeat sparse inference as `detectAndCompute` of the reference implementation.
#[derive(Clone, Debug)]
pub struct XFeat {
    pub net: XFeatNet,
    /// Keypoints kept, best first (reference default 4096).
    pub top_k: usize,
    /// Minimum keypoint probability for a NMS survivor (reference 0.05).
    pub detection_threshold: f32,
    /// NMS window radius (reference kernel 5, radius 2).
    pub nms_radius: usize,
}

impl XFeat {
    pub const DEFAULT_TOP_K: usize = 4096;

    pub fn new(net: XFeatNet) -> Self {
        Self {
            net,
            top_k: Self::DEFAULT_TOP_K,
            detection_threshold: 0.05,
            nms_radius: 2,
        }
    }

    pub fn load(path: &Path) -> Result<Self, WeightsError> {
        Ok(Self::new(XFeatNet::load(path)?))
    }

    /// Keypoints, scores and descriptors from the raw outputs for a network input of
    /// `w x h`, scaled back to the image by `(sx, sy)`.
    pub fn detect(&self, out: &XFeatOutput, w: usize, h: usize, sx: f32, sy: f32) -> LocalFeatures {
        let kp_prob = crate::keypoints::heatmap_from_logits(&out.keypoint_logits);
        let reliability = DenseMap::from_chw(&out.heatmap);
        let dense = DenseMap::from_chw(&out.feats);
        self.detect_maps(kp_prob, &reliability, dense, w, h, sx, sy)
    }

    /// `detect` on the full-resolution keypoint probability (h x w), the reliability map and
    /// the raw (unnormalised) descriptor map, both pixel-major at 1/8.
    #[allow(clippy::too_many_arguments)]
    fn detect_maps(
        &self,
        kp_prob: Vec<f32>,
        reliability: &DenseMap,
        mut dense: DenseMap,
        w: usize,
        h: usize,
        sx: f32,
        sy: f32,
    ) -> LocalFeatures {
        use crate::keypoints::{grid_coord, l2_normalize_rows, nms_positions, top_k, Interp};
        let positions = nms_positions(&kp_prob, h, w, self.nms_radius, self.detection_threshold);
        let prob_map = DenseMap {
            c: 1,
            h,
            w,
            data: kp_prob,
        };
        let (hf, wf) = (dense.h, dense.w);
        let scores: Vec<f32> = positions
            .par_iter()
            .map(|&[x, y]| {
                let mut tmp = [0.0f32; 1];
                if x == 0 && y == 0 {
                    // The reference marks (0, 0) as padding and discards it.
                    return -1.0;
                }
                let (x, y) = (x as f32, y as f32);
                prob_map.sample(
                    grid_coord(x, w, w, false),
                    grid_coord(y, h, h, false),
                    Interp::Nearest,
                    &mut tmp,
                );
                let p = tmp[0];
                reliability.sample(
                    grid_coord(x, w, wf, false),
                    grid_coord(y, h, hf, false),
                    Interp::Bilinear,
                    &mut tmp,
                );
                p * tmp[0]
            })
            .collect();
        let order: Vec<usize> = top_k(&scores, self.top_k)
            .into_iter()
            .filter(|&i| scores[i] > 0.0)
            .collect();
        // Its storage serves the next frame's probability map.
        self.net.pool.give(prob_map.data);
        l2_normalize_rows(&mut dense.data, dense.c);
        let dim = dense.c;
        let mut descriptors = vec![0.0f32; order.len() * dim];
        descriptors
            .par_chunks_exact_mut(dim)
            .zip(order.par_iter())
            .for_each(|(row, &i)| {
                let [x, y] = positions[i];
                dense.sample(
                    grid_coord(x as f32, w, wf, false),
                    grid_coord(y as f32, h, hf, false),
                    Interp::Bicubic,
                    row,
                );
            });
        l2_normalize_rows(&mut descriptors, dim);
        LocalFeatures {
            model: self.key(),
            image_width: (w as f32 * sx).round() as u32,
            image_height: (h as f32 * sy).round() as u32,
            keypoints: order
                .iter()
                .map(|&i| [positions[i][0] as f32 * sx, positions[i][1] as f32 * sy])
                .collect(),
            scores: order.iter().map(|&i| scores[i]).collect(),
            dim,
            descriptors,
            dense: DenseDescriptors {
                map: dense,
                stride_x: 8.0 * sx,
                stride_y: 8.0 * sy,
            },
        }
    }
}

impl LocalFeatureExtractor for XFeat {
    fn key(&self) -> String {
        format!("xfeat-k{}-t{}", self.top_k, self.detection_threshold)
    }

    fn descriptor_dim(&self) -> usize {
        64
    }

    fn extract(&self, image: &RgbImage) -> LocalFeatures {
        let grey = self
            .net
            .pool
            .take(image.width as usize * image.height as usize);
        let (x, sx, sy) = xfeat_input_in(image, grey);
        let out = self.net.forward_bordered(&x);
        let (hf, wf) = (out.feats.h, out.feats.w);
        let kp_prob = crate::keypoints::heatmap_from_pixel_logits(
            &out.logits.data,
            hf,
            wf,
            |cx, cy| out.logits.offset(cx, cy),
            self.net.pool.take(hf * wf * 64),
        );
        let reliability = dense_from_bordered(&out.heatmap, 1, Vec::new());
        let dense_len = out.feats.h * out.feats.w * 64;
        let dense = dense_from_bordered(&out.feats, 64, self.net.pool.take(dense_len));
        self.net.recycle(out);
        let mut f = self.detect_maps(kp_prob, &reliability, dense, x.w, x.h, sx, sy);
        self.net.pool.give(x.data);
        f.image_width = image.width;
        f.image_height = image.height;
        f
    }

    fn recycle(&self, dense: DenseDescriptors) {
        self.net.pool.give(dense.map.data);
    }
}
