//! Query features with the same networks the map was built with: keypoints and descriptors
//! from the local extractor named in the map header (XFeat or ALIKE-N), the DeepLab context
//! map, the context sampled at each keypoint, and, for maps whose keyframes store GeM context
//! descriptors, the query's GeM. A VLAD map's query descriptor is encoded by the pipeline with
//! the map's codebook (`pipeline::query_global`), so then the context network runs only when
//! the graph uses context.
//!
//! The context network may run on a downscaled copy of the query (`context_scale`): the
//! context feature is smooth (stride 16), so halving the resolution changes it little and
//! quarters DeepLab's cost, the largest share of a query's time. Keypoints are always detected
//! at full resolution.

use super::pipeline::{LocalizeError, QueryFeatures, QueryFeaturizer};
use crate::geometry::Intrinsics;
use crate::map::FeatureInfo;
use crate::map::{RetrievalKind, CONTEXT_NAME, GEM_P};
use neuraloc_features::buffer_pool::BufferPool;
use neuraloc_features::deeplab::ContextEncoder;
use neuraloc_features::extractor::{load_extractor, LocalFeatureExtractor, LocalModel};
use neuraloc_features::global::gem;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// DeepLab's maps kept between queries: a pass keeps at most a dozen buffers worth keeping
/// (16 MB in all at half resolution), and two queries may run side by side.
const CONTEXT_POOLED_MAPS: usize = 24;

/// The loaded networks for query images.
pub struct ModelFeaturizer {
    local: Box<dyn LocalFeatureExtractor>,
    context: ContextEncoder,
    /// DeepLab's intermediate maps, kept from query to query (see `BufferPool`).
    context_buffers: BufferPool,
    /// Resolution factor of the context network's input (1 = full resolution).
    pub context_scale: f32,
    /// What the map's keyframes store for retrieval.
    retrieval: RetrievalKind,
}

impl ModelFeaturizer {
    /// Loads the extractors a map was built with, from `models_dir`, keeping at most
    /// `max_keypoints` keypoints; refuses a map whose feature names it does not know.
    pub fn for_map(
        info: &FeatureInfo,
        models_dir: &Path,
        max_keypoints: usize,
        context_scale: f32,
    ) -> Result<Self, LocalizeError> {
        let family = info.local.name.split('-').next().unwrap_or_default();
        let model = LocalModel::parse(family)
            .or_else(|| LocalModel::parse(&info.local.name))
            .ok_or_else(|| {
                LocalizeError::Features(format!(
                    "the map was built with local features {:?}, which this build does not know",
                    info.local.name
                ))
            })?;
        let retrieval = RetrievalKind::of(info);
        let Some(retrieval) = retrieval.filter(|_| info.context.name == CONTEXT_NAME) else {
            return Err(LocalizeError::Features(format!(
                "the map's context/global features are {:?}/{:?}; this build computes \
                 {CONTEXT_NAME:?} and VLAD or GeM global descriptors",
                info.context.name, info.global.name
            )));
        };
        if !(context_scale > 0.05 && context_scale <= 1.0) {
            return Err(LocalizeError::Config(format!(
                "context_scale must be in (0.05, 1], got {context_scale}"
            )));
        }
        let local = load_extractor(model, models_dir, max_keypoints)
            .map_err(|e| LocalizeError::Features(e.to_string()))?;
        if local.descriptor_dim() != info.local.dim {
            return Err(LocalizeError::Features(format!(
                "{} gives {}-d descriptors, the map has {}-d",
                local.key(),
                local.descriptor_dim(),
                info.local.dim
            )));
        }
        let context =
            ContextEncoder::load(models_dir).map_err(|e| LocalizeError::Features(e.to_string()))?;
        Ok(Self {
            local,
            context,
            context_buffers: BufferPool::new(CONTEXT_POOLED_MAPS),
            context_scale,
            retrieval,
        })
    }
}

/// A context map, the size of the image it was computed on, and its milliseconds.
type ContextRun = (neuraloc_features::deeplab::ContextMap, (u32, u32), f64);

impl ModelFeaturizer {
    /// DeepLab's context map of `image`, at `context_scale` of its resolution.
    fn context_map(&self, image: &image::RgbImage) -> Result<ContextRun, LocalizeError> {
        let t = Instant::now();
        let s = self.context_scale;
        let small;
        let input = if s < 1.0 {
            let w = ((image.width() as f32 * s).round() as u32).max(32);
            let h = ((image.height() as f32 * s).round() as u32).max(32);
            small = neuraloc_features::resample::resize_triangle(image, w, h);
            &small
        } else {
            image
        };
        let cmap = self
            .context
            .encode_with(input, &self.context_buffers)
            .map_err(|e| LocalizeError::Features(e.to_string()))?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        Ok((cmap, (input.width(), input.height()), ms))
    }
}

impl QueryFeaturizer for ModelFeaturizer {
    fn featurize(
        &self,
        image: &image::RgbImage,
        _k: &Intrinsics,
        need_context: bool,
    ) -> Result<QueryFeatures, LocalizeError> {
        let mut stage_ms = BTreeMap::new();
        // With GeM retrieval the context network runs for every query: the global descriptor
        // comes from it.
        let want_gem = self.retrieval == RetrievalKind::Gem;
        let run_context = need_context || want_gem;
        // The two networks are independent: run side by side, each one's kernels fill the
        // cores the other leaves idle (its serial parts, the ends of its parallel loops).
        let (local, context) = rayon::join(
            || {
                let t = Instant::now();
                let img = neuraloc_features::image_input::RgbImage::from_image(image, "query")
                    .map_err(|e| LocalizeError::Features(e.to_string()))?;
                let local = self.local.extract(&img);
                Ok::<_, LocalizeError>((local, t.elapsed().as_secs_f64() * 1e3))
            },
            || run_context.then(|| self.context_map(image)),
        );
        let (mut local, local_ms) = local?;
        stage_ms.insert("features.local".into(), local_ms);
        // A query needs the keypoints' descriptors only: the dense map goes back to the
        // extractor's buffers.
        self.local.recycle(std::mem::take(&mut local.dense));
        let Some(context) = context else {
            return Ok(QueryFeatures {
                keypoints: local.keypoints,
                desc: local.descriptors,
                desc_dim: local.dim,
                stage_ms,
                ..Default::default()
            });
        };
        let (cmap, ctx_input, t) = context?;
        let global = if want_gem {
            gem(cmap.map(), GEM_P).map_err(|e| LocalizeError::Features(e.to_string()))?
        } else {
            Vec::new()
        };
        let (sx, sy) = (
            ctx_input.0 as f64 / image.width() as f64,
            ctx_input.1 as f64 / image.height() as f64,
        );
        let sampled = Instant::now();
        let dc = cmap.channels();
        let mut ctx = Vec::new();
        if need_context {
            // Sampling writes every value; the buffer comes back through `recycle`.
            ctx = self.context_buffers.take(local.len() * dc);
            ctx.resize(local.len() * dc, 0.0);
            for (kp, out) in local.keypoints.iter().zip(ctx.chunks_mut(dc)) {
                // Pixel centres keep their meaning under the resize: u -> (u + 0.5) s - 0.5.
                let u = (kp[0] as f64 + 0.5) * sx - 0.5;
                let v = (kp[1] as f64 + 0.5) * sy - 0.5;
                cmap.sample_into(u, v, out);
            }
        }
        self.context_buffers.give(cmap.into_map().data);
        // The context's own time plus sampling it at the keypoints.
        stage_ms.insert(
            "features.context".into(),
            t + sampled.elapsed().as_secs_f64() * 1e3,
        );
        Ok(QueryFeatures {
            keypoints: local.keypoints,
            desc: local.descriptors,
            desc_dim: local.dim,
            ctx,
            ctx_dim: if need_context { dc } else { 0 },
            global,
            stage_ms,
        })
    }

    fn recycle(&self, features: QueryFeatures) {
        self.context_buffers.give(features.ctx);
    }
}
