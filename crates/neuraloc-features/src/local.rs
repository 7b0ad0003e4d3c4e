//! What every keypoint extractor produces and how it is called: `LocalFeatures` (keypoints in
//! colour-image pixels, scores, L2-normalised descriptors, the dense descriptor map), the
//! `LocalFeatureExtractor` trait that XFeat and ALIKE-N implement, and mutual nearest-neighbour
//! matching of two descriptor sets. The models import this module; `extractor` picks a model by
//! kind.

use rayon::prelude::*;

use crate::image_input::RgbImage;
use crate::keypoints::{l2_normalize_rows, DenseMap, Interp};
use crate::matmul::matmul_transposed;

/// A dense, per-pixel L2-normalised descriptor map, pixel-major (h x w x dim). Map pixel
/// `(i, j)` is centred on colour-image pixel `((j + 0.5) * stride_x - 0.5, (i + 0.5) *
/// stride_y - 0.5)`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DenseDescriptors {
    pub map: DenseMap,
    pub stride_x: f32,
    pub stride_y: f32,
}

impl DenseDescriptors {
    pub fn dim(&self) -> usize {
        self.map.c
    }

    /// The bilinearly interpolated, re-normalised descriptor at colour-image pixel `(x, y)`.
    pub fn sample(&self, x: f32, y: f32, out: &mut [f32]) {
        let u = ((x + 0.5) / self.stride_x - 0.5).clamp(0.0, self.map.w as f32 - 1.0);
        let v = ((y + 0.5) / self.stride_y - 0.5).clamp(0.0, self.map.h as f32 - 1.0);
        self.map.sample(u, v, Interp::Bilinear, out);
        l2_normalize_rows(out, out.len());
    }
}

/// Sparse keypoints with descriptors for one colour image.
#[derive(Clone, Debug, PartialEq)]
pub struct LocalFeatures {
    /// The extractor that produced them (`LocalFeatureExtractor::key`).
    pub model: String,
    pub image_width: u32,
    pub image_height: u32,
    /// `(x, y)` in colour-image pixels (pixel centres at integers), best score first.
    pub keypoints: Vec<[f32; 2]>,
    pub scores: Vec<f32>,
    /// Descriptor length.
    pub dim: usize,
    /// `keypoints.len() x dim`, contiguous, each row of unit length.
    pub descriptors: Vec<f32>,
    pub dense: DenseDescriptors,
}

impl LocalFeatures {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.dim..(i + 1) * self.dim]
    }

    /// The keypoints (`n x 2`), scores (`n`) and descriptors (`n x dim`) as a safetensors file
    /// image, with the model and image size in the metadata.
    pub fn to_safetensors(&self) -> Vec<u8> {
        use safetensors::tensor::TensorView;
        use safetensors::Dtype;
        let n = self.keypoints.len();
        let kp: &[u8] = bytemuck::cast_slice(&self.keypoints);
        let sc: &[u8] = bytemuck::cast_slice(&self.scores);
        let de: &[u8] = bytemuck::cast_slice(&self.descriptors);
        let views = [
            ("keypoints", TensorView::new(Dtype::F32, vec![n, 2], kp)),
            ("scores", TensorView::new(Dtype::F32, vec![n], sc)),
            (
                "descriptors",
                TensorView::new(Dtype::F32, vec![n, self.dim], de),
            ),
        ]
        .map(|(k, v)| (k, v.expect("tensor sizes follow from n and dim")));
        let meta: std::collections::HashMap<String, String> = [
            ("model".to_string(), self.model.clone()),
            ("image_width".to_string(), self.image_width.to_string()),
            ("image_height".to_string(), self.image_height.to_string()),
        ]
        .into();
        safetensors::tensor::serialize(views, &Some(meta)).expect("serialising in memory")
    }
}

/// A keypoint + descriptor network with its inference settings.
pub trait LocalFeatureExtractor: Send + Sync {
    /// Identifies model and settings (part of the feature cache key), e.g. `xfeat-k4096`.
    fn key(&self) -> String;
    fn descriptor_dim(&self) -> usize;
    /// Features of `image` (whose size `RgbImage` has already checked).
    fn extract(&self, image: &RgbImage) -> LocalFeatures;
    /// Takes back the dense descriptor map of an `extract` whose caller no longer needs it,
    /// for an extractor that keeps its buffers from frame to frame (a megabyte at VGA,
    /// otherwise mapped and faulted in anew for every query). The default drops it.
    fn recycle(&self, dense: DenseDescriptors) {
        drop(dense);
    }
}

/// Mutual nearest neighbours between two descriptor sets (`n x dim`, unit rows) by cosine
/// similarity: pairs `(i, j)` where each is the other's best match.
pub fn mutual_nearest_neighbours(a: &[f32], b: &[f32], dim: usize) -> Vec<(usize, usize)> {
    let (na, nb) = (a.len() / dim, b.len() / dim);
    if na == 0 || nb == 0 {
        return Vec::new();
    }
    let mut sim = vec![0.0f32; na * nb];
    matmul_transposed(&mut sim, a, b, na, dim, nb);
    let best_ab: Vec<usize> = sim
        .par_chunks(nb)
        .map(|row| argmax(row.iter().copied()))
        .collect();
    let best_ba: Vec<usize> = (0..nb)
        .into_par_iter()
        .map(|j| argmax((0..na).map(|i| sim[i * nb + j])))
        .collect();
    best_ab
        .iter()
        .enumerate()
        .filter(|&(i, &j)| best_ba[j] == i)
        .map(|(i, &j)| (i, j))
        .collect()
}

fn argmax(it: impl Iterator<Item = f32>) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, v) in it.enumerate() {
        if v > best.1 {
            best = (i, v);
        }
    }
    best.0
}
