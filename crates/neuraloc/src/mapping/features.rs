//! The 2D features of a mapping frame, through the on-disk feature cache: local keypoints and
//! descriptors (XFeat or ALIKE-N), the DeepLab context map, and the keyframes' global
//! descriptors for retrieval ([`RetrievalBuilder`]).
//!
//! Retrieval uses VLAD over the local descriptors by default (measured the better reference
//! finder on the redkitchen dev split): the codebook is learnt by seeded
//! k-means on a seeded sample of the mapping frames' descriptors once every frame has been seen,
//! then every keyframe is encoded with it, and the codebook is stored in the map so that a
//! query is encoded the same way. GeM of the context map stays selectable
//! ([`RetrievalKind::Gem`]) for comparison.

use neuraloc_data::Frame;
use neuraloc_features::cache::{content_hash, CacheError, FeatureCache};
use neuraloc_features::conv::Hwc;
use neuraloc_features::deeplab::{ContextEncoder, DeeplabError, STRIDE};
use neuraloc_features::extractor::{
    load_extractor, LocalFeatureExtractor, LocalFeatures, LocalModel,
};
use neuraloc_features::global::{gem, KMeansOptions, Vlad};
use neuraloc_features::image_input::{check_image, RgbImage};
use neuraloc_features::keypoints::{bilinear_taps, DenseMap};

use half::f16;
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

use crate::config_value::Auto;

use crate::map::{ExtractorInfo, FeatureInfo, Keyframe, RetrievalKind, CONTEXT_NAME, GEM_P};
use neuraloc_field::rays::ContextImage;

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

/// The `[features]` section: the 2D feature networks, their weights and the feature cache.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureConfig {
    /// Local features of mapping: "xfeat" or "alike-n" (queries use what the map was built
    /// with).
    #[schemars(with = "String")]
    pub extractor: LocalModel,
    /// Keypoints kept per mapping frame; 0: the extractor's own default.
    pub mapping_keypoints: usize,
    /// Folder of the network weights; "auto": NEURALOC_MODELS, else shared/models beside the
    /// checkout.
    pub models_dir: Auto<PathBuf>,
    /// Folder of the per-frame feature cache; "auto": NEURALOC_CACHE, else
    /// ~/.cache/neuraloc/features.
    pub cache_dir: Auto<PathBuf>,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            extractor: LocalModel::Xfeat,
            mapping_keypoints: 0,
            models_dir: Auto::Auto,
            cache_dir: Auto::Auto,
        }
    }
}

impl FeatureConfig {
    /// The weights folder: the configured one, else `NEURALOC_MODELS` or `shared/models`.
    pub fn models_dir(&self) -> Option<PathBuf> {
        match &self.models_dir {
            Auto::Value(p) => Some(p.clone()),
            Auto::Auto => neuraloc_data::shared::models_dir(),
        }
    }

    /// The feature cache folder: the configured one, else `NEURALOC_CACHE` or
    /// `~/.cache/neuraloc/features`.
    pub fn cache_dir(&self) -> PathBuf {
        match &self.cache_dir {
            Auto::Value(p) => p.clone(),
            Auto::Auto => default_cache_dir(),
        }
    }
}

/// The default feature cache folder.
pub fn default_cache_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("NEURALOC_CACHE") {
        return PathBuf::from(dir);
    }
    let home = std::env::var_os("HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| ".".into());
    home.join(".cache").join("neuraloc").join("features")
}

/// How the keyframes' global descriptors are computed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetrievalOptions {
    pub kind: RetrievalKind,
    /// VLAD codebook size (`mapping.vlad_clusters`).
    pub clusters: usize,
    pub kmeans_iterations: usize,
    /// Descriptors (a seeded sample spread evenly over the frames) the codebook is learnt on.
    pub kmeans_samples: usize,
    /// A keyframe's VLAD sums its best this many descriptors: the number a query keeps by
    /// default (`LocalizeConfig::max_keypoints`), so both sides aggregate alike.
    pub keypoints: usize,
}

impl RetrievalOptions {
    pub fn new(kind: RetrievalKind, clusters: usize) -> Self {
        Self {
            kind,
            clusters,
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
    /// Whether each frame's descriptors are kept to encode it at the end (not when only the
    /// codebook is learnt: a building's plan).
    keep: bool,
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
            keep: true,
            kept: Vec::new(),
            dim: 0,
            sample: Vec::new(),
        }
    }

    /// A builder that learns the codebook only ([`RetrievalBuilder::codebook`]), keeping no
    /// frame's descriptors: its memory does not grow with the frames.
    pub fn codebook_only(opts: RetrievalOptions, seed: u64, frames: usize) -> Self {
        Self {
            keep: false,
            ..Self::new(opts, seed, frames)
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
        if self.keep {
            self.kept
                .push(best.iter().map(|&x| f16::from_f32(x)).collect());
        }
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
        let vlad = self.learn()?;
        let mut buf = Vec::new();
        for (kf, desc) in keyframes.iter_mut().zip(&self.kept) {
            buf.clear();
            buf.extend(desc.iter().map(|h| h.to_f32()));
            kf.global = vlad
                .encode(&buf)
                .map_err(|e| FeatureError::Codebook(format!("keyframe {}: {e}", kf.name)))?;
        }
        features.global = vlad_info(&vlad);
        Ok(Some(vlad))
    }

    /// The codebook learnt on the frames added (VLAD) or `None` (GeM), encoding nothing.
    pub fn codebook(self, features: &mut FeatureInfo) -> Result<Option<Vlad>, FeatureError> {
        if self.opts.kind != RetrievalKind::Vlad {
            return Ok(None);
        }
        let vlad = self.learn()?;
        features.global = vlad_info(&vlad);
        Ok(Some(vlad))
    }

    /// Seeded k-means on the sample.
    fn learn(&self) -> Result<Vlad, FeatureError> {
        // A scene with very few keypoints gets a smaller codebook rather than no map.
        let n = self.sample.len() / self.dim.max(1);
        if n == 0 {
            return Err(FeatureError::Codebook(
                "no mapping frame has a keypoint".into(),
            ));
        }
        Vlad::train(
            &self.sample,
            self.dim,
            KMeansOptions {
                k: self.opts.clusters.min(n),
                iterations: self.opts.kmeans_iterations,
                max_samples: self.opts.kmeans_samples,
                seed: self.seed,
            },
        )
        .map_err(|e| FeatureError::Codebook(e.to_string()))
    }
}

/// What a map records of VLAD keyframe descriptors of this codebook.
pub fn vlad_info(vlad: &Vlad) -> ExtractorInfo {
    ExtractorInfo {
        name: RetrievalKind::Vlad.global_name().into(),
        dim: vlad.output_dim(),
    }
}

/// A frame's VLAD descriptor with a given codebook, exactly as [`RetrievalBuilder::finish`]
/// encodes it: its best `opts.keypoints` descriptors, rounded to f16.
pub fn encode_frame(
    vlad: &Vlad,
    opts: &RetrievalOptions,
    local: &LocalFeatures,
) -> Result<Vec<f32>, FeatureError> {
    let n = local.len().min(opts.keypoints.max(1));
    let best: Vec<f32> = local.descriptors[..n * local.dim]
        .iter()
        .map(|&x| f16::from_f32(x).to_f32())
        .collect();
    vlad.encode(&best)
        .map_err(|e| FeatureError::Codebook(e.to_string()))
}

/// A DeepLab context map at stride 16 (cell (i, j) centred on pixel (16 j, 16 i)), kept in
/// f16 (the feature cache's precision, so the values are the cached ones exactly) for the
/// trainer, which holds one per training frame.
pub struct ContextGrid {
    /// `h x w x c`, pixel-major.
    data: Vec<f16>,
    c: usize,
    h: usize,
    w: usize,
}

impl ContextGrid {
    /// The grid of a context map (its values rounded to f16).
    pub fn new(map: &DenseMap) -> Self {
        Self {
            data: map.data.iter().map(|&v| f16::from_f32(v)).collect(),
            c: map.c,
            h: map.h,
            w: map.w,
        }
    }

    /// Adds `weight` times cell (x, y) to `out`; cells outside the grid read as zero (the
    /// padding of `DenseMap::sample`, whose bilinear sums this reproduces term by term).
    fn accumulate(&self, x: isize, y: isize, weight: f32, out: &mut [f32]) {
        if x < 0 || y < 0 || x >= self.w as isize || y >= self.h as isize || weight == 0.0 {
            return;
        }
        let at = (y as usize * self.w + x as usize) * self.c;
        for (o, v) in out.iter_mut().zip(&self.data[at..at + self.c]) {
            *o += weight * v.to_f32();
        }
    }
}

impl ContextImage for ContextGrid {
    fn dim(&self) -> usize {
        self.c
    }

    fn sample(&self, u: f64, v: f64, out: &mut [f32]) {
        let s = STRIDE as f64;
        let x = (u / s).clamp(0.0, (self.w - 1) as f64) as f32;
        let y = (v / s).clamp(0.0, (self.h - 1) as f64) as f32;
        out.fill(0.0);
        for (x, y, w) in bilinear_taps(x, y) {
            self.accumulate(x, y, w, out);
        }
        let n = out.iter().map(|v| v * v).sum::<f32>().sqrt();
        if n > 0.0 {
            out.iter_mut().for_each(|v| *v /= n);
        }
    }

    fn all_finite(&self) -> bool {
        self.data.iter().all(|x| x.is_finite())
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
    /// The networks of `features`, with weights from `models_dir` and the cache in
    /// `cache_dir` (both resolved by the caller).
    pub fn load(
        features: &FeatureConfig,
        models_dir: &Path,
        cache_dir: &Path,
    ) -> Result<Self, FeatureError> {
        let local = load_extractor(features.extractor, models_dir, features.mapping_keypoints)
            .map_err(|e| FeatureError::Weights(e.to_string()))?;
        let context = ContextEncoder::load(models_dir)?;
        Ok(Self {
            local,
            context,
            cache: FeatureCache::new(cache_dir),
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
                name: RetrievalKind::Gem.global_name().into(),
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
        let context = ContextGrid::new(&map);
        let hwc = Hwc {
            height: map.h,
            width: map.w,
            channels: map.c,
            data: map.data,
        };
        let global = gem(&hwc, GEM_P).map_err(|e| bad(e.to_string()))?;
        Ok(FrameFeatures {
            local,
            context,
            global,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use neuraloc_features::keypoints::Interp;

    #[test]
    fn the_f16_context_grid_reads_what_the_f32_map_reads() {
        // Values that f16 holds exactly, as the cache's are.
        let (c, h, w) = (5, 4, 6);
        let data: Vec<f32> = (0..c * h * w)
            .map(|i| f16::from_f32(((i * 37 % 23) as f32 - 11.0) / 8.0).to_f32())
            .collect();
        let map = DenseMap { c, h, w, data };
        let grid = ContextGrid::new(&map);
        let s = STRIDE as f64;
        for (u, v) in [
            (0.0, 0.0),
            (7.5, 3.2),
            (40.0, 30.0),
            (95.0, 60.0),
            (200.0, -5.0),
        ] {
            let mut got = vec![0.0; c];
            grid.sample(u, v, &mut got);
            let x = (u / s).clamp(0.0, (w - 1) as f64) as f32;
            let y = (v / s).clamp(0.0, (h - 1) as f64) as f32;
            let mut want = vec![0.0; c];
            map.sample(x, y, Interp::Bilinear, &mut want);
            let n = want.iter().map(|v| v * v).sum::<f32>().sqrt();
            want.iter_mut().for_each(|v| *v /= n);
            assert_eq!(got, want, "at ({u}, {v})");
        }
        assert_eq!(grid.dim(), c);
        assert!(grid.all_finite());
    }
}
