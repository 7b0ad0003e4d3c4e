//! The two maps behind [`LocalizationMap`]: the neural map (per submap, a field that renders
//! descriptors and context, and its keyframes' surface points; submaps held in memory or read
//! from the map file within a memory budget) and the explicit baseline (stored descriptors),
//! each with its per-keyframe candidate cache.

use super::candidates::{
    explicit_candidates, neural_candidates, CandidateCache, CandidateSettings, Candidates,
    RayRenderer, DEFAULT_CACHE_BYTES,
};
use super::field_renderer::FieldRenderer;
use super::lru::{LruCache, Weighed};
use super::pipeline::{KeyframeView, LocalizationMap, Residency};
use super::verify::{self, RenderedKeypoints};
use crate::geometry::{Intrinsics, Pose, RadialDistortion};
use crate::map::{check_keyframe_start, keyframe_slice, Keyframe};
use crate::map::{ExplicitMap, MapFileError, NeuralMap, NeuralMapFile, SubmapInfo};
use nalgebra::{Point2, Point3};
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
            cache: CandidateCache::with_budget(DEFAULT_CACHE_BYTES),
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

/// A submap as a localizer holds it: its field (as a renderer) and its home keyframes' surface
/// points.
pub struct ResidentSubmap {
    pub renderer: Box<dyn RayRenderer>,
    /// Surface points grouped by its home keyframes: its `j`-th keyframe owns
    /// `surface[keyframe_start[j]..keyframe_start[j + 1]]` (see `map::Submap`).
    surface: Vec<Point3<f64>>,
    keyframe_start: Vec<u32>,
    /// Its first keyframe in the map's list.
    first_keyframe: usize,
    /// The id of its first point among all the map's points (ids tell the points of merged
    /// keyframes apart).
    first_point: u32,
    /// What the field takes in memory, with the points.
    bytes: usize,
}

impl ResidentSubmap {
    /// Fails when `keyframe_start` does not split `surface` among its home keyframes in order.
    pub fn new(
        renderer: Box<dyn RayRenderer>,
        surface: Vec<Point3<f64>>,
        keyframe_start: Vec<u32>,
        keyframes: std::ops::Range<usize>,
        first_point: u32,
        field_bytes: usize,
    ) -> Result<Self, String> {
        check_keyframe_start(&keyframe_start, keyframes.len(), surface.len())?;
        let bytes = field_bytes + surface.len() * std::mem::size_of::<Point3<f64>>();
        Ok(Self {
            renderer,
            surface,
            keyframe_start,
            first_keyframe: keyframes.start,
            first_point,
            bytes,
        })
    }
}

impl Weighed for ResidentSubmap {
    fn heap_bytes(&self) -> usize {
        self.bytes
    }
}

/// Where a neural map's submaps come from.
enum SubmapStore {
    /// All in memory (a map built in this process, a test scene).
    Held(Vec<Arc<ResidentSubmap>>),
    /// Read from the map file when a query reaches them, at most `cache`'s budget at once.
    File {
        file: Box<NeuralMapFile>,
        cache: LruCache<ResidentSubmap>,
        /// The id of each submap's first point.
        first_points: Vec<u32>,
    },
}

/// A neural map ready for queries: keyframes, and per submap its surface points and the field
/// that renders them.
pub struct NeuralLocalizationMap {
    pub keyframes: Vec<Keyframe>,
    /// The submap each keyframe belongs to.
    keyframe_submap: Vec<u32>,
    store: SubmapStore,
    descriptor_dim: usize,
    context_dim: usize,
    pub settings: CandidateSettings,
    /// The codebook of VLAD keyframe descriptors (`None`: GeM keyframes).
    pub vlad: Option<Vlad>,
    /// The mapping frames' colour distortion.
    pub colour_distortion: RadialDistortion,
    /// Each submap's look-alikes ([`SubmapInfo::look_alikes`](crate::map::SubmapInfo)); empty
    /// when none are known.
    look_alikes: Vec<Vec<usize>>,
    /// Each submap's motions to the look-alikes that repeat it rigidly
    /// ([`SubmapInfo::look_alike_motions`](crate::map::SubmapInfo)).
    look_alike_motions: Vec<Vec<(usize, Pose)>>,
    /// Each submap's seams ([`SubmapInfo::seams`](crate::map::SubmapInfo)) less its
    /// look-alikes; empty when none are known.
    seams: Vec<Vec<usize>>,
    cache: CandidateCache,
}

impl NeuralLocalizationMap {
    /// A map of one submap held in memory. Fails when `keyframe_start` does not split
    /// `surface` among the keyframes in order.
    pub fn new(
        keyframes: Vec<Keyframe>,
        surface: Vec<Point3<f64>>,
        keyframe_start: Vec<u32>,
        renderer: Box<dyn RayRenderer>,
        settings: CandidateSettings,
    ) -> Result<Self, String> {
        let n = keyframes.len();
        let sub = ResidentSubmap::new(renderer, surface, keyframe_start, 0..n, 0, 0)?;
        Self::held(keyframes, vec![sub], settings)
    }

    /// A map of submaps held in memory, which must own the keyframes in order.
    pub fn held(
        keyframes: Vec<Keyframe>,
        submaps: Vec<ResidentSubmap>,
        settings: CandidateSettings,
    ) -> Result<Self, String> {
        let first = submaps.first().ok_or("a neural map needs a submap")?;
        let (descriptor_dim, context_dim) = (
            first.renderer.descriptor_dim(),
            first.renderer.context_dim(),
        );
        let mut keyframe_submap = Vec::with_capacity(keyframes.len());
        for (i, s) in submaps.iter().enumerate() {
            if s.first_keyframe != keyframe_submap.len() {
                return Err(format!(
                    "submap {i} does not start where the previous one ends"
                ));
            }
            let n = s.keyframe_start.len() - 1;
            keyframe_submap.extend(std::iter::repeat_n(i as u32, n));
        }
        if keyframe_submap.len() != keyframes.len() {
            return Err(format!(
                "the submaps own {} keyframes of {}",
                keyframe_submap.len(),
                keyframes.len()
            ));
        }
        let store = SubmapStore::Held(submaps.into_iter().map(Arc::new).collect());
        Ok(Self::with_store(
            keyframes,
            keyframe_submap,
            store,
            (descriptor_dim, context_dim),
            settings,
        ))
    }

    /// The map of a store; without a codebook and with a pinhole mapping camera.
    fn with_store(
        keyframes: Vec<Keyframe>,
        keyframe_submap: Vec<u32>,
        store: SubmapStore,
        (descriptor_dim, context_dim): (usize, usize),
        settings: CandidateSettings,
    ) -> Self {
        Self {
            keyframes,
            keyframe_submap,
            store,
            descriptor_dim,
            context_dim,
            settings,
            vlad: None,
            colour_distortion: RadialDistortion::NONE,
            look_alikes: Vec::new(),
            look_alike_motions: Vec::new(),
            seams: Vec::new(),
            cache: CandidateCache::with_budget(settings.cache_bytes),
        }
    }

    /// A map held in memory from a whole [`NeuralMap`] (its fields assembled from its tensors,
    /// as they are); `path` names it in errors.
    pub fn from_map(
        map: NeuralMap,
        path: &std::path::Path,
        mut settings: CandidateSettings,
    ) -> Result<Self, MapFileError> {
        settings.field_depth &= !map.header.points_placed;
        let mut submaps = Vec::with_capacity(map.submaps.len());
        let infos: Vec<&SubmapInfo> = map.submaps.iter().map(|s| &s.info).collect();
        let (look_alikes, motions) = look_alikes_of(infos.iter().copied(), path)?;
        let seams = infos.iter().map(|s| s.seams.clone()).collect();
        let mut first_point = 0u32;
        for sub in map.submaps {
            let field = sub.field(path)?;
            let field_bytes = field.tensors().iter().map(|t| t.1.len() * 4).sum();
            let n = sub.surface_points.len() as u32;
            let resident = ResidentSubmap::new(
                Box::new(FieldRenderer { field }),
                sub.surface_points,
                sub.keyframe_start,
                sub.info.keyframe_range(),
                first_point,
                field_bytes,
            )
            .map_err(|detail| MapFileError::Corrupt {
                path: path.to_path_buf(),
                detail,
            })?;
            submaps.push(resident);
            first_point += n;
        }
        let loc = Self::held(map.keyframes, submaps, settings).map_err(|detail| {
            MapFileError::Corrupt {
                path: path.to_path_buf(),
                detail,
            }
        })?;
        Ok(loc
            .with_vlad(map.header.vlad)
            .with_colour_distortion(map.header.colour_distortion)
            .with_look_alikes(look_alikes, motions)
            .with_seams(seams))
    }

    /// A map read from its file one submap at a time, holding at most `submap_budget_bytes`
    /// of submaps (and always the one in use).
    pub fn from_file(
        file: NeuralMapFile,
        mut settings: CandidateSettings,
        submap_budget_bytes: usize,
    ) -> Result<Self, MapFileError> {
        // Points whose depth mapping settled stay where it put them.
        settings.field_depth &= !file.header().points_placed;
        let keyframes = file.keyframes()?;
        let infos = file.submaps();
        let first = infos.first().ok_or_else(|| MapFileError::Corrupt {
            path: file.path().to_path_buf(),
            detail: "the map has no submap".into(),
        })?;
        let (descriptor_dim, context_dim) = (first.field.desc_dim, first.field.ctx_dim);
        let mut keyframe_submap = vec![0u32; keyframes.len()];
        let mut first_points = Vec::with_capacity(infos.len());
        let mut points = 0u64;
        for (i, s) in infos.iter().enumerate() {
            keyframe_submap[s.keyframe_range()].fill(i as u32);
            first_points.push(points as u32);
            points += file.num_surface_points(i) as u64;
        }
        if points > u32::MAX as u64 {
            return Err(MapFileError::Corrupt {
                path: file.path().to_path_buf(),
                detail: "more surface points than point ids".into(),
            });
        }
        let (look_alikes, motions) = look_alikes_of(infos, file.path())?;
        let seams = infos.iter().map(|s| s.seams.clone()).collect();
        let store = SubmapStore::File {
            file: Box::new(file),
            cache: LruCache::with_budget(submap_budget_bytes),
            first_points,
        };
        Ok(Self::with_store(
            keyframes,
            keyframe_submap,
            store,
            (descriptor_dim, context_dim),
            settings,
        )
        .with_look_alikes(look_alikes, motions)
        .with_seams(seams))
    }

    /// The same map with each submap's look-alikes (`look_alikes[i]` for submap `i`) and the
    /// motions to those that repeat it rigidly (`motions[i]`: look-alike and motion).
    pub fn with_look_alikes(
        mut self,
        look_alikes: Vec<Vec<usize>>,
        motions: Vec<Vec<(usize, Pose)>>,
    ) -> Self {
        self.look_alikes = look_alikes;
        self.look_alike_motions = motions;
        self
    }

    /// The same map with each submap's seams (`seams[i]` for submap `i`; see
    /// [`SubmapInfo::seams`](crate::map::SubmapInfo)). A look-alike is never a seam: its
    /// keyframes are another place's, whatever the partition said. Call it after
    /// [`Self::with_look_alikes`].
    pub fn with_seams(mut self, seams: Vec<Vec<usize>>) -> Self {
        self.seams = seams
            .into_iter()
            .enumerate()
            .map(|(i, mut s)| {
                let look = self.look_alikes.get(i).map_or(&[][..], Vec::as_slice);
                s.retain(|j| *j != i && !look.contains(j));
                s
            })
            .collect();
        self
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

    /// Submap `s`, read from the file if it is not held.
    pub fn submap(&self, s: usize) -> Result<Arc<ResidentSubmap>, String> {
        match &self.store {
            SubmapStore::Held(v) => v
                .get(s)
                .cloned()
                .ok_or_else(|| format!("submap {s} does not exist")),
            SubmapStore::File {
                file,
                cache,
                first_points,
            } => cache.get_or_compute(s, || {
                let sub = file.load_submap(s).map_err(|e| e.to_string())?;
                let field = sub.field(file.path()).map_err(|e| e.to_string())?;
                let field_bytes = field.tensors().iter().map(|t| t.1.len() * 4).sum();
                ResidentSubmap::new(
                    Box::new(FieldRenderer { field }),
                    sub.surface_points,
                    sub.keyframe_start,
                    sub.info.keyframe_range(),
                    first_points[s],
                    field_bytes,
                )
            }),
        }
    }

    /// What is held of the submaps.
    pub fn residency(&self) -> Residency {
        match &self.store {
            SubmapStore::Held(v) => Residency {
                submaps: v.len(),
                resident: (0..v.len()).collect(),
                resident_bytes: v.iter().map(|s| s.bytes).sum(),
                budget_bytes: None,
            },
            SubmapStore::File { file, cache, .. } => Residency {
                submaps: file.submaps().len(),
                resident: cache.keys(),
                resident_bytes: cache.bytes(),
                budget_bytes: Some(cache.budget_bytes()),
            },
        }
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
    fn num_submaps(&self) -> usize {
        match &self.store {
            SubmapStore::Held(v) => v.len(),
            SubmapStore::File { file, .. } => file.submaps().len(),
        }
    }
    fn submap_of(&self, keyframe: usize) -> usize {
        self.keyframe_submap.get(keyframe).copied().unwrap_or(0) as usize
    }
    fn look_alikes(&self, submap: usize) -> &[usize] {
        self.look_alikes.get(submap).map_or(&[], Vec::as_slice)
    }
    fn look_alike_motion(&self, submap: usize, other: usize) -> Option<Pose> {
        let motions = self.look_alike_motions.get(submap)?;
        motions.iter().find(|m| m.0 == other).map(|m| m.1)
    }
    fn seams(&self, submap: usize) -> &[usize] {
        self.seams.get(submap).map_or(&[], Vec::as_slice)
    }
    fn residency(&self) -> Option<Residency> {
        Some(NeuralLocalizationMap::residency(self))
    }
    fn descriptor_dim(&self) -> usize {
        self.descriptor_dim
    }
    fn context_dim(&self) -> usize {
        self.context_dim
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
            let sub = self.submap(self.submap_of(i))?;
            let j = i - sub.first_keyframe;
            let mut c = neural_candidates(
                keyframe_slice(&sub.surface, &sub.keyframe_start, j),
                &kf.pose,
                &kf.intrinsics,
                sub.renderer.as_ref(),
                &self.settings,
            )?;
            // Ids index the whole map's points, so that merged keyframes keep them apart.
            let first = sub.first_point + sub.keyframe_start[j];
            c.ids.iter_mut().for_each(|id| *id += first);
            Ok(c)
        })
    }
    fn render_keypoints(
        &self,
        submap: usize,
        pose: &Pose,
        k: &Intrinsics,
        pixels: &[Point2<f64>],
    ) -> Result<Option<RenderedKeypoints>, String> {
        let sub = self.submap(submap)?;
        let grid = verify::DepthGrid::new(&sub.surface, pose, k);
        let rays = verify::surface_rays(&grid, pose, k, pixels);
        let (dirs, distances): (Vec<[f32; 3]>, Vec<f32>) =
            rays.iter().flatten().map(|r| (r.dir, r.distance)).unzip();
        let c = pose.translation.vector;
        let origin = [c.x as f32, c.y as f32, c.z as f32];
        let Some(desc) = sub.renderer.descriptors_at(origin, &dirs, &distances)? else {
            return Ok(None);
        };
        Ok(Some(RenderedKeypoints {
            seen: rays.iter().map(Option::is_some).collect(),
            desc,
        }))
    }
    fn vlad(&self) -> Option<&Vlad> {
        self.vlad.as_ref()
    }
    fn colour_distortion(&self) -> RadialDistortion {
        self.colour_distortion
    }
}

/// Each submap's look-alikes and its motions to them, from the map's index (`path` names it
/// in errors).
#[allow(clippy::type_complexity)]
fn look_alikes_of<'a>(
    infos: impl IntoIterator<Item = &'a SubmapInfo>,
    path: &std::path::Path,
) -> Result<(Vec<Vec<usize>>, Vec<Vec<(usize, Pose)>>), MapFileError> {
    let mut look_alikes = Vec::new();
    let mut motions = Vec::new();
    for (i, info) in infos.into_iter().enumerate() {
        look_alikes.push(info.look_alikes.clone());
        let m = info
            .look_alike_motions
            .iter()
            .map(|m| Ok((m.submap, m.motion()?)))
            .collect::<Result<Vec<_>, String>>()
            .map_err(|e| MapFileError::Corrupt {
                path: path.to_path_buf(),
                detail: format!("submap {i}: {e}"),
            })?;
        motions.push(m);
    }
    Ok((look_alikes, motions))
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
