//! The 2D features of a mapping frame, through the on-disk feature cache: local keypoints and
//! descriptors (XFeat or ALIKE-N), the DeepLab context map, and the global descriptor (GeM of
//! the context map, which is what localization computes for a query; see
//! `neuraloc_features::retrieval::DEFAULT_KIND`).

use neuraloc_data::Frame;
use neuraloc_features::cache::{content_hash, CacheError, FeatureCache};
use neuraloc_features::conv::Hwc;
use neuraloc_features::deeplab::{ContextEncoder, DeeplabError, STRIDE};
use neuraloc_features::extractor::{load_extractor, LocalFeatureExtractor, LocalFeatures};
use neuraloc_features::global::gem;
use neuraloc_features::image_input::{check_image, RgbImage};
use neuraloc_features::keypoints::{DenseMap, Interp};

use super::rays::ContextSource;
use super::MappingOptions;
use crate::map_file::{ExtractorInfo, FeatureInfo};

/// The GeM exponent of the global descriptor.
pub const GEM_P: f32 = 3.0;
/// The name the map header gives the global descriptor.
pub const GLOBAL_NAME: &str = "gem3-deeplab-context";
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
