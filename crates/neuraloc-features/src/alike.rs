//! ALIKE-N (Zhao et al. 2022): a 4-level CNN on the RGB image whose 1x1 head gives a
//! full-resolution 128-d descriptor map and a score map; keypoints by ALIKE's iterated NMS,
//! border removal, top-k or threshold, and soft-argmax sub-pixel refinement (the DKD module).
//! Layers follow `alnet.py` of Shiaoming/ALIKE (SELU gates, max pooling 2/4/4).
//!
//! The head is linear and follows per-channel bilinear upsampling, so it commutes with the
//! upsampling: the score map is the sum of four one-channel maps upsampled, and descriptors are
//! evaluated only at the pixels that keypoints and the (stride 4) dense map need, instead of
//! materialising 129 full-resolution channels (5 GMAC per VGA frame).

use std::collections::HashMap;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use crate::gemm_conv::{max_pool, resize_bilinear, source_taps, Activation, Conv2d, FeatureMap};
use crate::image_input::{alike_input, RgbImage};
use crate::keypoints::{l2_normalize_rows, simple_nms, top_k, DenseMap, Interp};
use crate::local::{DenseDescriptors, LocalFeatureExtractor, LocalFeatures};
use crate::matmul::matmul_transposed;
use crate::weights::{WeightTensor, Weights, WeightsError};

const BN_EPS: f32 = 1e-5;
/// ALIKE-N channel widths c1..c4 and the descriptor dimension.
const C: [usize; 4] = [16, 32, 64, 128];
pub const DIM: usize = 128;
const Q: usize = DIM / 4;

/// The ALIKE-N network with batch norms folded.
#[derive(Clone, Debug)]
pub struct AlikeNet {
    convs: HashMap<String, Conv2d>,
    /// convhead2 weight, (DIM + 1) x DIM row-major: descriptor rows then the score row.
    head: Vec<f32>,
}

/// The network's outputs, kept at each level's resolution (see the module doc).
pub struct AlikeOutput {
    /// The four gated 32-channel maps at strides 1, 2, 8, 32 of the padded input.
    levels: [FeatureMap; 4],
    /// Score map (after the sigmoid), cropped to the image, row-major h x w.
    pub scores: Vec<f32>,
    pub h: usize,
    pub w: usize,
}

fn conv_bn(
    w: &Weights,
    conv: &str,
    bn: &str,
    ci: usize,
    co: usize,
    act: Activation,
) -> Result<Conv2d, WeightsError> {
    let weight = w.get(&format!("{conv}.weight"), &[co, ci, 3, 3])?;
    let mut c = Conv2d::new(weight.to_vec(), co, ci, 3, 1, 1, None, act);
    c.fold_batch_norm(
        w.get(&format!("{bn}.running_mean"), &[co])?,
        w.get(&format!("{bn}.running_var"), &[co])?,
        Some(w.get(&format!("{bn}.weight"), &[co])?),
        Some(w.get(&format!("{bn}.bias"), &[co])?),
        BN_EPS,
    );
    Ok(c)
}

impl AlikeNet {
    pub fn load(path: &Path) -> Result<Self, WeightsError> {
        Self::from_weights(&Weights::load(path, "ALIKE-N")?)
    }

    pub fn from_weights(w: &Weights) -> Result<Self, WeightsError> {
        let mut convs = HashMap::new();
        convs.insert(
            "block1.conv1".into(),
            conv_bn(w, "block1.conv1", "block1.bn1", 3, C[0], Activation::Selu)?,
        );
        convs.insert(
            "block1.conv2".into(),
            conv_bn(
                w,
                "block1.conv2",
                "block1.bn2",
                C[0],
                C[0],
                Activation::Selu,
            )?,
        );
        for b in 2..=4 {
            let (ci, co) = (C[b - 2], C[b - 1]);
            let n = format!("block{b}");
            convs.insert(
                format!("{n}.conv1"),
                conv_bn(
                    w,
                    &format!("{n}.conv1"),
                    &format!("{n}.bn1"),
                    ci,
                    co,
                    Activation::Selu,
                )?,
            );
            // The second conv's activation comes after the residual add.
            convs.insert(
                format!("{n}.conv2"),
                conv_bn(
                    w,
                    &format!("{n}.conv2"),
                    &format!("{n}.bn2"),
                    co,
                    co,
                    Activation::None,
                )?,
            );
            let dw = w.get(&format!("{n}.downsample.weight"), &[co, ci, 1, 1])?;
            let db = w.get(&format!("{n}.downsample.bias"), &[co])?;
            convs.insert(
                format!("{n}.downsample"),
                Conv2d::new(dw.to_vec(), co, ci, 1, 1, 0, Some(db), Activation::None),
            );
        }
        for (i, &ci) in C.iter().enumerate() {
            let name = format!("conv{}", i + 1);
            let wt = w.get(&format!("{name}.weight"), &[Q, ci, 1, 1])?;
            convs.insert(
                name,
                Conv2d::new(wt.to_vec(), Q, ci, 1, 1, 0, None, Activation::Selu),
            );
        }
        let head = w.get("convhead2.weight", &[DIM + 1, DIM, 1, 1])?.to_vec();
        Ok(Self { convs, head })
    }

    /// PyTorch-default random initialisation (the control for the matching test).
    pub fn random(seed: u64) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut t = HashMap::new();
        let mut put =
            |name: String, shape: Vec<usize>, fan_in: usize, rng: &mut rand_chacha::ChaCha8Rng| {
                let b = 1.0 / (fan_in as f32).sqrt();
                let n: usize = shape.iter().product();
                let data = (0..n).map(|_| rng.gen_range(-b..b)).collect();
                t.insert(name, WeightTensor { shape, data });
            };
        let bn = |t: &mut HashMap<String, WeightTensor>, name: &str, c: usize| {
            for (s, v) in [
                ("weight", 1.0),
                ("bias", 0.0),
                ("running_mean", 0.0),
                ("running_var", 1.0),
            ] {
                t.insert(
                    format!("{name}.{s}"),
                    WeightTensor {
                        shape: vec![c],
                        data: vec![v; c],
                    },
                );
            }
        };
        let chans = [(3, C[0]), (C[0], C[1]), (C[1], C[2]), (C[2], C[3])];
        for (b, &(ci, co)) in chans.iter().enumerate() {
            let n = format!("block{}", b + 1);
            let c1_in = ci;
            put(
                format!("{n}.conv1.weight"),
                vec![co, c1_in, 3, 3],
                c1_in * 9,
                &mut rng,
            );
            put(
                format!("{n}.conv2.weight"),
                vec![co, co, 3, 3],
                co * 9,
                &mut rng,
            );
            if b > 0 {
                put(
                    format!("{n}.downsample.weight"),
                    vec![co, ci, 1, 1],
                    ci,
                    &mut rng,
                );
                put(format!("{n}.downsample.bias"), vec![co], ci, &mut rng);
            }
        }
        for (i, &ci) in C.iter().enumerate() {
            put(
                format!("conv{}.weight", i + 1),
                vec![Q, ci, 1, 1],
                ci,
                &mut rng,
            );
        }
        put(
            "convhead2.weight".into(),
            vec![DIM + 1, DIM, 1, 1],
            DIM,
            &mut rng,
        );
        for (b, &(_, co)) in chans.iter().enumerate() {
            bn(&mut t, &format!("block{}.bn1", b + 1), co);
            bn(&mut t, &format!("block{}.bn2", b + 1), co);
        }
        Self::from_weights(&Weights::from_tensors("ALIKE-N", t))
            .expect("random ALIKE-N weights have the expected shapes")
    }

    fn res_block(&self, n: &str, x: &FeatureMap) -> FeatureMap {
        let y = self.convs[&format!("{n}.conv1")].forward(x);
        let mut y = self.convs[&format!("{n}.conv2")].forward(&y);
        y.add_assign(&self.convs[&format!("{n}.downsample")].forward(x));
        y.data
            .par_chunks_mut(4096)
            .for_each(|c| c.iter_mut().for_each(|v| *v = Activation::Selu.apply(*v)));
        y
    }

    /// Runs the backbone on an RGB input in 0-1 padded to multiples of 32, and the score head;
    /// `(h, w)` is the unpadded image size.
    pub fn forward(&self, x: &FeatureMap, h: usize, w: usize) -> AlikeOutput {
        assert!(
            x.c == 3 && x.h.is_multiple_of(32) && x.w.is_multiple_of(32),
            "ALIKE input must be 3 x 32k x 32l"
        );
        let x1 = self.convs["block1.conv2"].forward(&self.convs["block1.conv1"].forward(x));
        let x2 = self.res_block("block2", &max_pool(&x1, 2));
        let x3 = self.res_block("block3", &max_pool(&x2, 4));
        let x4 = self.res_block("block4", &max_pool(&x3, 4));
        let levels = [
            self.convs["conv1"].forward(&x1),
            self.convs["conv2"].forward(&x2),
            self.convs["conv3"].forward(&x3),
            self.convs["conv4"].forward(&x4),
        ];
        // Score logit = sum over levels of (score row . level), each upsampled.
        let srow = &self.head[DIM * DIM..];
        let mut logit = FeatureMap::zeros(1, x.h, x.w);
        for (l, lv) in levels.iter().enumerate() {
            let wl = srow[l * Q..(l + 1) * Q].to_vec();
            let one = Conv2d::new(wl, 1, Q, 1, 1, 0, None, Activation::None).forward(lv);
            let up = if l == 0 {
                one
            } else {
                resize_bilinear(&one, x.h, x.w, true)
            };
            logit.add_assign(&up);
        }
        let mut scores = Vec::with_capacity(h * w);
        for y in 0..h {
            scores.extend(
                logit.data[y * x.w..y * x.w + w]
                    .iter()
                    .map(|&v| Activation::Sigmoid.apply(v)),
            );
        }
        AlikeOutput {
            levels,
            scores,
            h,
            w,
        }
    }

    /// Unit descriptors of the full-resolution map, bilinearly sampled (align_corners) at
    /// image pixel coordinates and re-normalised, as ALIKE samples its normalised map.
    pub fn descriptors_at(&self, out: &AlikeOutput, points: &[[f32; 2]]) -> Vec<f32> {
        let (hp, wp) = (out.levels[0].h, out.levels[0].w);
        let taps: Vec<_> = out
            .levels
            .iter()
            .map(|lv| (source_taps(lv.h, hp, true), source_taps(lv.w, wp, true)))
            .collect();
        let n = points.len();
        // The 4 integer neighbours of every point and their bilinear weights.
        let mut pix = Vec::with_capacity(4 * n);
        let mut wts = Vec::with_capacity(4 * n);
        for &[x, y] in points {
            let (x0, y0) = (x.floor(), y.floor());
            let (fx, fy) = (x - x0, y - y0);
            let (x0, y0) = (x0 as isize, y0 as isize);
            for (dx, dy, wt) in [
                (0, 0, (1.0 - fx) * (1.0 - fy)),
                (1, 0, fx * (1.0 - fy)),
                (0, 1, (1.0 - fx) * fy),
                (1, 1, fx * fy),
            ] {
                let (px, py) = (x0 + dx, y0 + dy);
                let inside = px >= 0 && py >= 0 && (px as usize) < out.w && (py as usize) < out.h;
                pix.push(if inside {
                    (px as usize, py as usize)
                } else {
                    (0, 0)
                });
                wts.push(if inside { wt } else { 0.0 });
            }
        }
        // Gather the 128-d concatenated features at those pixels.
        let mut g = vec![0.0f32; 4 * n * DIM];
        g.par_chunks_mut(DIM)
            .zip(&pix)
            .for_each(|(row, &(px, py))| {
                for (l, lv) in out.levels.iter().enumerate() {
                    let dst = &mut row[l * Q..(l + 1) * Q];
                    if l == 0 {
                        for (c, d) in dst.iter_mut().enumerate() {
                            *d = lv.data[(c * lv.h + py) * lv.w + px];
                        }
                        continue;
                    }
                    let (ty, tx) = &taps[l];
                    let ((y0, y1, fy), (x0, x1, fx)) = (ty[py], tx[px]);
                    for (c, d) in dst.iter_mut().enumerate() {
                        let p = lv.plane(c);
                        let top = p[y0 * lv.w + x0] * (1.0 - fx) + p[y0 * lv.w + x1] * fx;
                        let bot = p[y1 * lv.w + x0] * (1.0 - fx) + p[y1 * lv.w + x1] * fx;
                        *d = top * (1.0 - fy) + bot * fy;
                    }
                }
            });
        // Descriptors at the pixels: D = G Wd^T, then per-pixel normalisation.
        let mut d = vec![0.0f32; 4 * n * DIM];
        // head's first DIM rows are Wd (DIM x DIM).
        matmul_transposed(&mut d, &g, &self.head, 4 * n, DIM, DIM);
        l2_normalize_rows(&mut d, DIM);
        let mut res = vec![0.0f32; n * DIM];
        res.par_chunks_mut(DIM).enumerate().for_each(|(i, row)| {
            for k in 0..4 {
                let wt = wts[4 * i + k];
                let src = &d[(4 * i + k) * DIM..(4 * i + k + 1) * DIM];
                row.iter_mut().zip(src).for_each(|(r, s)| *r += wt * s);
            }
        });
        l2_normalize_rows(&mut res, DIM);
        res
    }
}

/// ALIKE-N inference with DKD keypoint selection.
#[derive(Clone, Debug)]
pub struct Alike {
    pub net: AlikeNet,
    /// Keypoints kept by score (0: threshold mode with `scores_th` and `n_limit`).
    pub top_k: usize,
    pub scores_th: f32,
    pub n_limit: usize,
    /// NMS and soft-argmax radius (ALIKE-N: 2).
    pub radius: usize,
    pub sub_pixel: bool,
    /// Stride of the stored dense descriptor map (the full-resolution one is 157 MB per VGA
    /// frame; stride 4 keeps 10 MB and is finer than XFeat's 8).
    pub dense_stride: usize,
}

impl Alike {
    pub fn new(net: AlikeNet) -> Self {
        // The reference demo's defaults.
        Self {
            net,
            top_k: 0,
            scores_th: 0.2,
            n_limit: 5000,
            radius: 2,
            sub_pixel: true,
            dense_stride: 4,
        }
    }

    pub fn load(path: &Path) -> Result<Self, WeightsError> {
        Ok(Self::new(AlikeNet::load(path)?))
    }

    /// DKD: NMS, border removal, selection, sub-pixel soft-argmax. Returns `(x, y, score)`.
    pub fn detect(&self, out: &AlikeOutput) -> Vec<([f32; 2], f32)> {
        let (h, w, r) = (out.h, out.w, self.radius);
        let mut nms = simple_nms(&out.scores, h, w, r);
        for y in 0..h {
            for x in 0..w {
                if y <= r || x <= r || y + r >= h || x + r >= w {
                    nms[y * w + x] = 0.0;
                }
            }
        }
        let chosen: Vec<usize> = if self.top_k > 0 {
            top_k(&nms, self.top_k)
                .into_iter()
                .filter(|&i| nms[i] > 0.0)
                .collect()
        } else {
            let mut th = self.scores_th;
            if !nms.iter().any(|&v| v > th) {
                th = out.scores.iter().sum::<f32>() / out.scores.len() as f32;
            }
            let idx: Vec<usize> = (0..nms.len()).filter(|&i| nms[i] > th).collect();
            let s: Vec<f32> = idx.iter().map(|&i| out.scores[i]).collect();
            top_k(&s, self.n_limit)
                .into_iter()
                .map(|j| idx[j])
                .collect()
        };
        let smap = DenseMap {
            c: 1,
            h,
            w,
            data: out.scores.clone(),
        };
        let mut kps: Vec<([f32; 2], f32)> = chosen
            .iter()
            .map(|&i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                if !self.sub_pixel {
                    return ([x, y], out.scores[i]);
                }
                let (cx, cy) = (i % w, i / w);
                let ri = r as isize;
                let mut m = f32::NEG_INFINITY;
                for dy in -ri..=ri {
                    for dx in -ri..=ri {
                        let (px, py) = (cx as isize + dx, cy as isize + dy);
                        m = m.max(out.scores[py as usize * w + px as usize]);
                    }
                }
                let (mut sx, mut sy, mut sw) = (0.0f32, 0.0f32, 0.0f32);
                for dy in -ri..=ri {
                    for dx in -ri..=ri {
                        let (px, py) = (cx as isize + dx, cy as isize + dy);
                        let e = ((out.scores[py as usize * w + px as usize] - m) / 0.1).exp();
                        sx += e * dx as f32;
                        sy += e * dy as f32;
                        sw += e;
                    }
                }
                let (kx, ky) = (x + sx / sw, y + sy / sw);
                let mut s = [0.0f32];
                smap.sample(kx, ky, Interp::Bilinear, &mut s);
                ([kx, ky], s[0])
            })
            .collect();
        kps.sort_by(|a, b| b.1.total_cmp(&a.1));
        kps
    }

    fn dense_map(&self, out: &AlikeOutput) -> DenseDescriptors {
        let s = self.dense_stride;
        let (hd, wd) = (out.h.div_ceil(s), out.w.div_ceil(s));
        let pts: Vec<[f32; 2]> = (0..hd * wd)
            .map(|i| {
                let (j, k) = (i % wd, i / wd);
                let c =
                    |v: usize, n: usize| ((v as f32 + 0.5) * s as f32 - 0.5).min(n as f32 - 1.0);
                [c(j, out.w), c(k, out.h)]
            })
            .collect();
        let data = self.net.descriptors_at(out, &pts);
        DenseDescriptors {
            map: DenseMap {
                c: DIM,
                h: hd,
                w: wd,
                data,
            },
            stride_x: s as f32,
            stride_y: s as f32,
        }
    }
}

impl LocalFeatureExtractor for Alike {
    fn key(&self) -> String {
        format!(
            "alike-n-k{}-t{}-n{}-sp{}-d{}",
            self.top_k, self.scores_th, self.n_limit, self.sub_pixel as u8, self.dense_stride
        )
    }

    fn descriptor_dim(&self) -> usize {
        DIM
    }

    fn extract(&self, image: &RgbImage) -> LocalFeatures {
        let x = alike_input(image);
        let out = self
            .net
            .forward(&x, image.height as usize, image.width as usize);
        let kps = self.detect(&out);
        let keypoints: Vec<[f32; 2]> = kps.iter().map(|k| k.0).collect();
        let descriptors = self.net.descriptors_at(&out, &keypoints);
        LocalFeatures {
            model: self.key(),
            image_width: image.width,
            image_height: image.height,
            scores: kps.iter().map(|k| k.1).collect(),
            keypoints,
            dim: DIM,
            descriptors,
            dense: self.dense_map(&out),
        }
    }
}
