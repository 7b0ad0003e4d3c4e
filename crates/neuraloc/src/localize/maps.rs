//! The two maps behind [`LocalizationMap`]: the neural map (each keyframe's surface points + a
//! field that renders descriptors and context) and the explicit baseline (stored descriptors),
//! each with its per-keyframe candidate cache.

use super::candidates::{
    explicit_candidates, neural_candidates, CandidateCache, CandidateSettings, Candidates,
    RayRenderer,
};
use super::pipeline::{KeyframeView, LocalizationMap};
use crate::geometry::RadialDistortion;
use crate::map::ExplicitMap;
use crate::map::{check_keyframe_start, keyframe_slice, Keyframe};
use nalgebra::Point3;
use neuraloc_features::global::Vlad;
use std::sync::Arc;

fn view(k: &Keyframe) -> KeyframeView<'_> {
    KeyframeView {
        name: &k.name,
        t_world_cam: &k.pose,
        intrinsics: &k.intrinsics,
        global: &k.global,
        correction: k.correction.as_ref(),
    }
}

/// The explicit baseline map, ready for queries.
pub struct ExplicitLocalizationMap {
    pub map: ExplicitMap,
    cache: CandidateCache,
}

impl ExplicitLocalizationMap {
    pub fn new(map: ExplicitMap) -> Self {
        Self {
            map,
            cache: CandidateCache::default(),
        }
    }

    /// The same map with a candidate cache of this memory budget.
    pub fn with_cache_budget(mut self, bytes: usize) -> Self {
        self.cache = CandidateCache::with_budget(bytes);
        self
    }
}

impl LocalizationMap for ExplicitLocalizationMap {
    fn kind(&self) -> &'static str {
        "explicit"
    }
    fn num_keyframes(&self) -> usize {
        self.map.keyframes.len()
    }
    fn keyframe(&self, i: usize) -> KeyframeView<'_> {
        view(&self.map.keyframes[i])
    }
    fn descriptor_dim(&self) -> usize {
        self.map.descriptor_dim()
    }
    fn context_dim(&self) -> usize {
        0
    }
    fn cached_candidates(&self) -> (usize, usize) {
        (self.cache.len(), self.cache.bytes())
    }
    fn candidates(&self, i: usize) -> Result<Arc<Candidates>, String> {
        let kf = self
            .map
            .keyframes
            .get(i)
            .ok_or_else(|| format!("keyframe {i} does not exist"))?;
        self.cache.get_or_compute(i, || {
            Ok(explicit_candidates(
                &self.map.points,
                &self.map.descriptors,
                self.map.descriptor_dim(),
                &self.map.point_keyframe,
                i,
                &kf.pose,
                &kf.intrinsics,
            ))
        })
    }
    fn vlad(&self) -> Option<&Vlad> {
        self.map.header.vlad.as_ref()
    }
    fn colour_distortion(&self) -> RadialDistortion {
        self.map.header.colour_distortion
    }
}

/// A neural map ready for queries: keyframes, their surface points and the field that renders
/// them.
pub struct NeuralLocalizationMap {
    pub keyframes: Vec<Keyframe>,
    /// Surface points grouped by keyframe: keyframe `i` owns
    /// `surface[keyframe_start[i]..keyframe_start[i + 1]]` (see `map::NeuralMap`).
    surface: Vec<Point3<f64>>,
    keyframe_start: Vec<u32>,
    pub renderer: Box<dyn RayRenderer>,
    pub settings: CandidateSettings,
    /// The codebook of VLAD keyframe descriptors (`None`: GeM keyframes).
    pub vlad: Option<Vlad>,
    /// The mapping frames' colour distortion.
    pub colour_distortion: RadialDistortion,
    cache: CandidateCache,
}

impl NeuralLocalizationMap {
    /// Fails when `keyframe_start` does not split `surface` among the keyframes in order.
    pub fn new(
        keyframes: Vec<Keyframe>,
        surface: Vec<Point3<f64>>,
        keyframe_start: Vec<u32>,
        renderer: Box<dyn RayRenderer>,
        settings: CandidateSettings,
    ) -> Result<Self, String> {
        check_keyframe_start(&keyframe_start, keyframes.len(), surface.len())?;
        Ok(Self {
            keyframes,
            surface,
            keyframe_start,
            renderer,
            settings,
            vlad: None,
            colour_distortion: RadialDistortion::NONE,
            cache: CandidateCache::with_budget(settings.cache_bytes),
        })
    }

    /// The same map with its mapping camera's distortion.
    pub fn with_colour_distortion(mut self, d: RadialDistortion) -> Self {
        self.colour_distortion = d;
        self
    }

    /// The same map with the VLAD codebook its keyframe descriptors were encoded with.
    pub fn with_vlad(mut self, vlad: Option<Vlad>) -> Self {
        self.vlad = vlad;
        self
    }
}

impl LocalizationMap for NeuralLocalizationMap {
    fn kind(&self) -> &'static str {
        "neural"
    }
    fn num_keyframes(&self) -> usize {
        self.keyframes.len()
    }
    fn keyframe(&self, i: usize) -> KeyframeView<'_> {
        view(&self.keyframes[i])
    }
    fn descriptor_dim(&self) -> usize {
        self.renderer.descriptor_dim()
    }
    fn context_dim(&self) -> usize {
        self.renderer.context_dim()
    }
    fn cached_candidates(&self) -> (usize, usize) {
        (self.cache.len(), self.cache.bytes())
    }
    fn candidates(&self, i: usize) -> Result<Arc<Candidates>, String> {
        let kf = self
            .keyframes
            .get(i)
            .ok_or_else(|| format!("keyframe {i} does not exist"))?;
        self.cache.get_or_compute(i, || {
            let mut c = neural_candidates(
                keyframe_slice(&self.surface, &self.keyframe_start, i),
                &kf.pose,
                &kf.intrinsics,
                self.renderer.as_ref(),
                &self.settings,
            )?;
            // Ids index the whole point list, so that merged keyframes keep them apart.
            let first = self.keyframe_start[i];
            c.ids.iter_mut().for_each(|id| *id += first);
            Ok(c)
        })
    }
    fn vlad(&self) -> Option<&Vlad> {
        self.vlad.as_ref()
    }
    fn colour_distortion(&self) -> RadialDistortion {
        self.colour_distortion
    }
}

/// Renders the candidates of the map's keyframes in order until the cache budget is full (or
/// every keyframe is held), so that no query pays for the first visit of its place; returns
/// how many keyframes were rendered. Stops at the first keyframe whose candidates pushed
/// another one out: rendering on would only replace what was preloaded.
pub fn preload_candidates(map: &dyn LocalizationMap) -> Result<usize, String> {
    for i in 0..map.num_keyframes() {
        map.candidates(i)
            .map_err(|e| format!("keyframe {}: {e}", map.keyframe(i).name))?;
        if map.cached_candidates().0 < i + 1 {
            return Ok(i + 1);
        }
    }
    Ok(map.num_keyframes())
}
