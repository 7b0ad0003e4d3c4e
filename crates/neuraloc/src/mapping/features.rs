//! The 2D features of a mapping frame, through the on-disk feature cache: local keypoints and
//! descriptors (XFeat or ALIKE-N), the DeepLab context map, and the keyframes' global
//! descriptors for retrieval ([`RetrievalBuilder`]).
//!
//! Retrieval uses VLAD over the local descriptors by default (measured the better reference
//! finder, see `neuraloc_features::retrieval::DEFAULT_KIND`): the codebook is learnt by seeded
//! k-means on a seeded sample of the mapping frames' descriptors once every frame has been seen,
//! then every keyframe is encoded with it, and the codebook is stored in the map so that a
//! query is encoded the same way. GeM of the context map stays selectable
//! ([`RetrievalKind::Gem`]) for comparison.

use neuraloc_data::Frame;
use neuraloc_features::cache::{content_hash, CacheError, FeatureCache};
use neuraloc_features::conv::Hwc;
use neuraloc_features::deeplab::{ContextEncoder, DeeplabError, STRIDE};
use neuraloc_features::extractor::{load_extractor, LocalFeatureExtractor, LocalFeatures};
use neuraloc_features::global::{gem, KMeansOptions, Vlad};
use neuraloc_features::image_input::{check_image, RgbImage};
use neuraloc_features::keypoints::{DenseMap, Interp};

use half::f16;
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::rays::ContextSource;
use super::MappingOptions;
use crate::map_file::{ExtractorInfo, FeatureInfo, Keyframe};

/// The GeM exponent of the global descriptor.
pub const GEM_P: f32 = 3.0;
/// The name the map header gives the global descriptor.
pub const GLOBAL_NAME: &str = "gem3-deeplab-context";
/// The name the map header gives VLAD keyframe descriptors (over the local descriptors named
/// in `features.local`, with the codebook stored in the map).
pub const VLAD_NAME: &str = "vlad-local-descriptors";
/// The name the map header gives the context features.
pub const CONTEXT_NAME: &str = "deeplabv3-mnv2-pascal-concat-projection";

/// Why the features of a frame could not be had.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error("loading the local feature extractor: {0}")]
    Weights(String),
    #[error("loading the context encoder: {0}")]
    Deeplab(#[from] DeeplabError),
    #[error(transparent)]
    Cache(#[from] CacheError),
    #[error("frame {frame}: {detail}")]
    Frame { frame: String, detail: String },
    #[error("learning the VLAD codebook: {0}")]
    Codebook(String),
}

/// Which global descriptor the keyframes store (and queries are retrieved with).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RetrievalKind {
    /// VLAD over the local descriptors, codebook learnt on the mapping frames.
    #[default]
    Vlad,
    /// GeM (p = 3) of the DeepLab context map.
    Gem,
}

impl RetrievalKind {
    pub fn parse(s: &str) -> Option<Self> {
        match s.to_ascii_lowercase().as_str() {
            "vlad" => Some(Self::Vlad),
            "gem" => Some(Self::Gem),
            _ => None,
        }
    }

    /// The kind a map header's global descriptor name stands for.
    pub fn of(info: &FeatureInfo) -> Option<Self> {
        match info.global.name.as_str() {
            VLAD_NAME => Some(Self::Vlad),
            GLOBAL_NAME => Some(Self::Gem),
            _ => None,
        }
    }
}

/// Settings of the keyframes' global descriptors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RetrievalOptions {
    pub kind: RetrievalKind,
    /// VLAD codebook size. 64 centres of 64-d XFeat descriptors give 4096-d keyframe
    /// descriptors (8 KB each in f16): the size `retrieval_eval` measured.
    pub clusters: usize,
    pub kmeans_iterations: usize,
    /// Descriptors (a seeded sample spread evenly over the frames) the codebook is learnt on.
    pub kmeans_samples: usize,
    /// A keyframe's VLAD sums its best this many descriptors: the number a query keeps by
    /// default (`LocalizeConfig::max_keypoints`), so both sides aggregate alike.
    pub keypoints: usize,
}

impl Default for RetrievalOptions {
    fn default() -> Self {
        Self {
            kind: RetrievalKind::Vlad,
            clusters: 64,
            kmeans_iterations: 20,
            kmeans_samples: 100_000,
            keypoints: 2048,
        }
    }
}

/// Gathers what the keyframes' global descriptors need while the mapping frames stream by, and
/// gives every keyframe its descriptor at the end. For VLAD it keeps each frame's best
/// descriptors (f16: 256 KB a frame at 2048 x 64) and a seeded share of them for k-means.
pub struct RetrievalBuilder {
    opts: RetrievalOptions,
    seed: u64,
    frames: usize,
    /// Per frame, its best descriptors (VLAD only).
    kept: Vec<Vec<f16>>,
    dim: usize,
    sample: Vec<f32>,
}

impl RetrievalBuilder {
    /// `frames`: how many frames will be added (the k-means sample is spread over them).
    pub fn new(opts: RetrievalOptions, seed: u64, frames: usize) -> Self {
        Self {
            opts,
            seed,
            frames: frames.max(1),
            kept: Vec::new(),
            dim: 0,
            sample: Vec::new(),
        }
    }

    /// Records frame number `index`'s local features (VLAD) or nothing (GeM: the keyframe
    /// already holds its descriptor).
    pub fn add(&mut self, index: usize, local: &LocalFeatures) {
        if self.opts.kind != RetrievalKind::Vlad {
            return;
        }
        self.dim = local.dim;
        let n = local.len().min(self.opts.keypoints.max(1));
        let best = &local.descriptors[..n * local.dim];
        self.kept
            .push(best.iter().map(|&x| f16::from_f32(x)).collect());
        let per_frame = self.opts.kmeans_samples.div_ceil(self.frames).min(n);
        let mut rng =
            ChaCha8Rng::seed_from_u64(self.seed ^ (index as u64).wrapping_mul(0x9e37_79b9));
        for i in sample(&mut rng, n, per_frame).into_iter() {
            self.sample
                .extend_from_slice(&best[i * local.dim..(i + 1) * local.dim]);
        }
    }

    /// Sets every keyframe's global descriptor (VLAD: learns the codebook first) and the
    /// header's global descriptor info; returns the codebook to store (VLAD) or `None` (GeM).
    pub fn finish(
        self,
        keyframes: &mut [Keyframe],
        features: &mut FeatureInfo,
    ) -> Result<Option<Vlad>, FeatureError> {
        if self.opts.kind != RetrievalKind::Vlad {
            return Ok(None);
        }
        if self.kept.len() != keyframes.len() {
            return Err(FeatureError::Codebook(format!(
                "{} keyframes but {} frames of descriptors",
                keyframes.len(),
                self.kept.len()
            )));
        }
        // A scene with very few keypoints gets a smaller codebook rather than no map.
        let n = self.sample.len() / self.dim.max(1);
        if n == 0 {
            return Err(FeatureError::Codebook(
                "no mapping frame has a keypoint".into(),
            ));
        }
        let vlad = Vlad::train(
            &self.sample,
            self.dim,
            KMeansOptions {
                k: self.opts.clusters.min(n),
                iterations: self.opts.kmeans_iterations,
                max_samples: self.opts.kmeans_samples,
                seed: self.seed,
            },
        )
        .map_err(|e| FeatureError::Codebook(e.to_string()))?;
        let mut buf = Vec::new();
        for (kf, desc) in keyframes.iter_mut().zip(&self.kept) {
            buf.clear();
            buf.extend(desc.iter().map(|h| h.to_f32()));
            kf.global = vlad
                .encode(&buf)
                .map_err(|e| FeatureError::Codebook(format!("keyframe {}: {e}", kf.name)))?;
        }
        features.global = ExtractorInfo {
            name: VLAD_NAME.into(),
            dim: vlad.output_dim(),
        };
        Ok(Some(vlad))
    }
}

/// A DeepLab context map at stride 16 (cell (i, j) centred on pixel (16 j, 16 i)).
pub struct ContextGrid {
    pub map: DenseMap,
}

impl ContextSource for ContextGrid {
    fn dim(&self) -> usize {
        self.map.c
    }

    fn sample(&self, u: f64, v: f64, out: &mut [f32]) {
        let s = STRIDE as f64;
        let x = (u / s).clamp(0.0, (self.map.w - 1) as f64) as f32;
        let y = (v / s).clamp(0.0, (self.map.h - 1) as f64) as f32;
        self.map.sample(x, y, Interp::Bilinear, out);
        let n = out.iter().map(|v| v * v).sum::<f32>().sqrt();
        if n > 0.0 {
            out.iter_mut().for_each(|v| *v /= n);
        }
    }
}

/// The features of one frame.
pub struct FrameFeatures {
    pub local: LocalFeatures,
    pub context: ContextGrid,
    pub global: Vec<f32>,
}

/// The loaded networks and the cache.
pub struct FeaturePipeline {
    local: Box<dyn LocalFeatureExtractor>,
    context: ContextEncoder,
    cache: FeatureCache,
}

impl FeaturePipeline {
    pub fn load(opts: &MappingOptions) -> Result<Self, FeatureError> {
        let local = load_extractor(opts.local_model, &opts.models_dir, opts.top_k)
            .map_err(|e| FeatureError::Weights(e.to_string()))?;
        let context = ContextEncoder::load(&opts.models_dir)?;
        Ok(Self {
            local,
            context,
            cache: FeatureCache::new(&opts.cache_dir),
        })
    }

    /// Names and dimensions for the map header.
    pub fn info(&self) -> FeatureInfo {
        let c = self.context.context_channels();
        FeatureInfo {
            local: ExtractorInfo {
                name: self.local.key(),
                dim: self.local.descriptor_dim(),
            },
            context: ExtractorInfo {
                name: CONTEXT_NAME.into(),
                dim: c,
            },
            global: ExtractorInfo {
                name: GLOBAL_NAME.into(),
                dim: c,
            },
        }
    }

    /// The features of a frame's colour image, from the cache when it has them.
    pub fn extract(&self, frame: &Frame) -> Result<FrameFeatures, FeatureError> {
        let name = &frame.info.name;
        let bad = |detail: String| FeatureError::Frame {
            frame: name.clone(),
            detail,
        };
        check_image(&frame.colour, name).map_err(|e| bad(e.to_string()))?;
        let img = &frame.colour;
        let key = self.local.key();
        let hash = content_hash(img);
        // A usable entry must hold the context map too (a query-time entry may lack it; a
        // corrupt one is recomputed and replaced).
        let hit = match self.cache.load(&key, &hash) {
            Ok(Some(c)) if c.context().is_some() => Some(c),
            Ok(_) | Err(CacheError::Corrupt { .. }) => None,
            Err(e) => return Err(e.into()),
        };
        let cached = match hit {
            Some(c) => c,
            None => {
                let input = RgbImage::from_image(img, name).map_err(|e| bad(e.to_string()))?;
                let local = self.local.extract(&input);
                // DeepLab reads the `image` crate's buffer directly.
                let m = self.context.encode(img)?;
                let h = m.map();
                let ctx = DenseMap {
                    c: h.channels,
                    h: h.height,
                    w: h.width,
                    data: h.data.clone(),
                };
                self.cache.store(&hash, &local, Some(&ctx))?
            }
        };
        let local = cached.to_local_features();
        let map = cached
            .context_map()
            .ok_or_else(|| bad("the cached features have no context map".into()))?;
        if map.c != self.context.context_channels() || map.w == 0 || map.h == 0 {
            return Err(bad(format!("context map of {}x{}x{}", map.c, map.h, map.w)));
        }
        let hwc = Hwc {
            height: map.h,
            width: map.w,
            channels: map.c,
            data: map.data.clone(),
        };
        let global = gem(&hwc, GEM_P).map_err(|e| bad(e.to_string()))?;
        Ok(FrameFeatures {
            local,
            context: ContextGrid { map },
            global,
        })
    }
}
