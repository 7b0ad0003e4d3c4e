//! The XFeat network (CVPR 2024): grey image in, a 64-d dense descriptor map, 65-channel
//! keypoint logits (8x8 cells + dustbin) and a reliability heatmap out, all at 1/8 resolution.
//! The layer list follows `modules/model.py` of verlab/accelerated_features; batch norms
//! (`affine=False`, eval mode) are folded into the convolutions.

use std::collections::HashMap;
use std::path::Path;

use rand::{Rng, SeedableRng};

use crate::extractor::{DenseDescriptors, LocalFeatureExtractor, LocalFeatures};
use crate::gemm_conv::{avg_pool, resize_bilinear, Activation, Conv2d, FeatureMap};
use crate::image_input::{xfeat_input, RgbImage};
use crate::weights::{WeightTensor, Weights, WeightsError};

const BN_EPS: f32 = 1e-5;
const INSTANCE_NORM_EPS: f32 = 1e-5;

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
const PLAIN_CONVS: &[(&str, usize, usize, Activation)] = &[
    ("skip1.1", 1, 24, Activation::None),
    ("block_fusion.2", 64, 64, Activation::None),
    ("heatmap_head.2", 64, 1, Activation::Sigmoid),
    ("keypoint_head.3", 64, 65, Activation::None),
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
    layers: HashMap<&'static str, Conv2d>,
}

impl XFeatNet {
    /// Loads `xfeat.pt` (or a safetensors file with the same tensor names).
    pub fn load(path: &Path) -> Result<Self, WeightsError> {
        Self::from_weights(&Weights::load(path, "XFeat")?)
    }

    pub fn from_weights(w: &Weights) -> Result<Self, WeightsError> {
        let mut layers = HashMap::new();
        for &(name, ci, co, k, s, p) in BASIC_LAYERS {
            let weight = w.get(&format!("{name}.layer.0.weight"), &[co, ci, k, k])?;
            let mean = w.get(&format!("{name}.layer.1.running_mean"), &[co])?;
            let var = w.get(&format!("{name}.layer.1.running_var"), &[co])?;
            let mut conv = Conv2d::new(weight.to_vec(), co, ci, k, s, p, None, Activation::Relu);
            conv.fold_batch_norm(mean, var, None, None, BN_EPS);
            layers.insert(name, conv);
        }
        for &(name, ci, co, act) in PLAIN_CONVS {
            let weight = w.get(&format!("{name}.weight"), &[co, ci, 1, 1])?;
            let bias = w.get(&format!("{name}.bias"), &[co])?;
            layers.insert(
                name,
                Conv2d::new(weight.to_vec(), co, ci, 1, 1, 0, Some(bias), act),
            );
        }
        Ok(Self { layers })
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

    fn run(&self, name: &str, x: &FeatureMap) -> FeatureMap {
        self.layers[name].forward(x)
    }

    fn run_seq(&self, names: &[&str], x: &FeatureMap) -> FeatureMap {
        let mut y = self.run(names[0], x);
        for n in &names[1..] {
            y = self.run(n, &y);
        }
        y
    }

    /// Runs the network on a grey image (1 x H x W, any affine intensity scale: the instance
    /// norm removes it). H and W must be multiples of 32.
    pub fn forward(&self, grey: &FeatureMap) -> XFeatOutput {
        assert!(
            grey.c == 1
                && grey.h.is_multiple_of(32)
                && grey.w.is_multiple_of(32)
                && grey.h > 0
                && grey.w > 0,
            "XFeat input must be 1 x H x W with H, W multiples of 32"
        );
        let x = instance_norm(grey);
        let x1 = self.run_seq(&["block1.0", "block1.1", "block1.2", "block1.3"], &x);
        let mut skip = self.run("skip1.1", &avg_pool(&x, 4));
        skip.add_assign(&x1);
        let x2 = self.run_seq(&["block2.0", "block2.1"], &skip);
        let x3 = self.run_seq(&["block3.0", "block3.1", "block3.2"], &x2);
        let x4 = self.run_seq(&["block4.0", "block4.1", "block4.2"], &x3);
        let x5 = self.run_seq(&["block5.0", "block5.1", "block5.2", "block5.3"], &x4);
        let mut fused = x3;
        fused.add_assign(&resize_bilinear(&x4, fused.h, fused.w, false));
        fused.add_assign(&resize_bilinear(&x5, fused.h, fused.w, false));
        let feats = self.run_seq(
            &["block_fusion.0", "block_fusion.1", "block_fusion.2"],
            &fused,
        );
        let heatmap = self.run_seq(
            &["heatmap_head.0", "heatmap_head.1", "heatmap_head.2"],
            &feats,
        );
        let keypoint_logits = self.run_seq(
            &[
                "keypoint_head.0",
                "keypoint_head.1",
                "keypoint_head.2",
                "keypoint_head.3",
            ],
            &crate::keypoints::pixel_unshuffle(&x, 8),
        );
        XFeatOutput {
            feats,
            keypoint_logits,
            heatmap,
        }
    }
}

/// Per-image normalisation to zero mean, unit variance (biased variance, as PyTorch).
fn instance_norm(x: &FeatureMap) -> FeatureMap {
    let n = x.data.len() as f64;
    let mean = x.data.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = x
        .data
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / n;
    let inv = 1.0 / (var + INSTANCE_NORM_EPS as f64).sqrt();
    FeatureMap::from_vec(
        x.c,
        x.h,
        x.w,
        x.data
            .iter()
            .map(|&v| ((v as f64 - mean) * inv) as f32)
            .collect(),
    )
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
        use crate::keypoints::{
            grid_coord, heatmap_from_logits, l2_normalize_rows, nms_positions, top_k, DenseMap,
            Interp,
        };
        let kp_prob = heatmap_from_logits(&out.keypoint_logits);
        let positions = nms_positions(&kp_prob, h, w, self.nms_radius, self.detection_threshold);
        let prob_map = DenseMap {
            c: 1,
            h,
            w,
            data: kp_prob,
        };
        let reliability = DenseMap::from_chw(&out.heatmap);
        let (hf, wf) = (out.feats.h, out.feats.w);
        let mut tmp = [0.0f32; 2];
        let scores: Vec<f32> = positions
            .iter()
            .map(|&[x, y]| {
                if x == 0 && y == 0 {
                    // The reference marks (0, 0) as padding and discards it.
                    return -1.0;
                }
                let (x, y) = (x as f32, y as f32);
                prob_map.sample(
                    grid_coord(x, w, w, false),
                    grid_coord(y, h, h, false),
                    Interp::Nearest,
                    &mut tmp[..1],
                );
                let p = tmp[0];
                reliability.sample(
                    grid_coord(x, w, wf, false),
                    grid_coord(y, h, hf, false),
                    Interp::Bilinear,
                    &mut tmp[..1],
                );
                p * tmp[0]
            })
            .collect();
        let order: Vec<usize> = top_k(&scores, self.top_k)
            .into_iter()
            .filter(|&i| scores[i] > 0.0)
            .collect();
        let mut dense = DenseMap::from_chw(&out.feats);
        l2_normalize_rows(&mut dense.data, dense.c);
        let dim = dense.c;
        let mut descriptors = vec![0.0f32; order.len() * dim];
        for (row, &i) in descriptors.chunks_exact_mut(dim).zip(&order) {
            let [x, y] = positions[i];
            dense.sample(
                grid_coord(x as f32, w, wf, false),
                grid_coord(y as f32, h, hf, false),
                Interp::Bicubic,
                row,
            );
        }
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
        let (x, sx, sy) = xfeat_input(image);
        let out = self.net.forward(&x);
        let mut f = self.detect(&out, x.w, x.h, sx, sy);
        f.image_width = image.width;
        f.image_height = image.height;
        f
    }
}
