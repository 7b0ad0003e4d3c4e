//! One query through every stage: features -> retrieval of the top-k keyframes by global
//! descriptor -> their candidate 3D points (cached) -> matching graph -> assignment (or nearest
//! neighbour, for the ablations) -> LO-RANSAC PnP with refinement -> pose, inliers and the
//! milliseconds of each stage.
//!
//! A map of several submaps (a building) is searched submap by submap: retrieval ranks every
//! keyframe, the submaps are ranked by their best keyframe, and the query is localized with the
//! best submap's top-k keyframes; the next submap is tried while the pose is weak (its first
//! PnP, before the pose-guided re-matching, has fewer than `submap_confident_inliers`, or
//! explains less than `submap_confident_inlier_ratio` of its matches) or while its keyframes
//! retrieve about as well (within `submap_retrieval_margin` of the best: a
//! near-duplicate room). When several submaps give a pose, the one whose submap best explains
//! the query's keypoints wins (`verify`) among those about as well supported; a map that
//! cannot render keeps the pose with most first-PnP inliers.
//!
//! The map is seen through [`LocalizationMap`], which the neural map and the explicit baseline
//! both implement (`maps.rs`), and the query image through [`QueryFeaturizer`], so the same
//! code measures both maps with the same extractor and the same PnP.
//!
//! Bad input (image and intrinsics that disagree, non-finite features, a misconfigured run) is
//! an error; a query that simply cannot be localized (no keypoints, no candidates, too few
//! matches or inliers) is a [`Localization`] without a pose and with the reason, which the
//! evaluation counts as a failure.

use super::candidates::{AttemptCandidates, Candidates};
use super::config::{LocalizeConfig, Matcher};
use super::graph::{build_graph, GraphError, Side};
use super::guided::guided_pairs;
use super::scores::dot;
use super::verify::{self, RenderedKeypoints};
use crate::geometry::assignment::{max_weight_matching_sparse, AssignmentError};
use crate::geometry::{
    estimate_absolute_pose, Intrinsics, PnpError, Pose, RadialDistortion, RansacConfig,
    RansacOutcome,
};
use nalgebra::Point2;
use neuraloc_features::global::Vlad;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

/// Why a query could not be processed at all (as opposed to a localization failure).
#[derive(Debug, thiserror::Error)]
pub enum LocalizeError {
    #[error("the image is {image_w}x{image_h} but the intrinsics are for {k_w}x{k_h}")]
    ImageSize {
        image_w: u32,
        image_h: u32,
        k_w: u32,
        k_h: u32,
    },
    #[error("bad intrinsics: {0}")]
    Intrinsics(String),
    #[error("bad localization settings: {0}")]
    Config(String),
    #[error("query features: {0}")]
    Features(String),
    #[error("map: {0}")]
    Map(String),
    #[error("matching graph: {0}")]
    Graph(#[from] GraphError),
    #[error("assignment: {0}")]
    Assignment(#[from] AssignmentError),
    #[error("pose estimation: {0}")]
    Pnp(#[from] PnpError),
}

/// What a localizer holds of a map's submaps, for `/health` and the benchmarks.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Residency {
    pub submaps: usize,
    /// The submaps held (all of them for a map held in memory).
    pub resident: Vec<usize>,
    pub resident_bytes: usize,
    /// The budget of resident submaps (`None`: all are held).
    pub budget_bytes: Option<usize>,
}

/// A mapping frame as localization sees it.
#[derive(Debug, Clone)]
pub struct KeyframeView<'a> {
    pub name: &'a str,
    pub t_world_cam: &'a Pose,
    pub intrinsics: &'a Intrinsics,
    pub global: &'a [f32],
    /// Its localization correction (see `map::Keyframe::correction`).
    pub correction: Option<&'a Pose>,
}

/// The names of the stages in `Localization::stage_ms`, in pipeline order (`features`
/// includes `features.local` and `features.context`; `guided` runs only when enabled,
/// `verification` only when poses from several submaps compete).
pub const STAGES: [&str; 10] = [
    "features",
    "features.local",
    "features.context",
    "retrieval",
    "candidates",
    "graph",
    "assignment",
    "pnp",
    "guided",
    "verification",
];

/// What localization needs from a map.
pub trait LocalizationMap: Send + Sync {
    /// "neural" or "explicit", for reports.
    fn kind(&self) -> &'static str;
    fn num_keyframes(&self) -> usize;
    fn keyframe(&self, i: usize) -> KeyframeView<'_>;
    /// Local descriptor dimension the map expects from queries.
    fn descriptor_dim(&self) -> usize;
    /// Context feature dimension; 0 when the map has no context (the explicit baseline).
    fn context_dim(&self) -> usize;
    /// How many submaps the map has (each with its own field and keyframes).
    fn num_submaps(&self) -> usize {
        1
    }
    /// The submap keyframe `i` belongs to.
    fn submap_of(&self, _keyframe: usize) -> usize {
        0
    }
    /// The submaps that can pass for `submap` (see `mapping::look_alikes`): a confident pose
    /// there does not end the search before they are tried.
    fn look_alikes(&self, _submap: usize) -> &[usize] {
        &[]
    }
    /// The submaps that share a seam with `submap` (see `mapping::partition`): an attempt in
    /// `submap` also matches against their best-retrieved keyframes.
    fn seams(&self, _submap: usize) -> &[usize] {
        &[]
    }
    /// The motion that takes a pose in `submap` to the pose in its look-alike `other` that
    /// sees the same, when `other` repeats `submap` rigidly (see `mapping::look_alikes`).
    fn look_alike_motion(&self, _submap: usize, _other: usize) -> Option<Pose> {
        None
    }
    /// What is held of the submaps (`None`: a map without submaps, the explicit baseline).
    fn residency(&self) -> Option<Residency> {
        None
    }
    /// Candidate points of keyframe `i`, computed on first use and cached.
    fn candidates(&self, i: usize) -> Result<Arc<Candidates>, String>;
    /// The descriptors submap `submap` renders for a camera at `pose` (camera-to-world) with
    /// intrinsics `k` along the rays through `pixels` (pinhole pixels), at the surface it has
    /// there: what pose verification compares with the query's (see `verify`). `Ok(None)` for
    /// a map that cannot render (the explicit baseline).
    fn render_keypoints(
        &self,
        _submap: usize,
        _pose: &Pose,
        _k: &Intrinsics,
        _pixels: &[Point2<f64>],
    ) -> Result<Option<RenderedKeypoints>, String> {
        Ok(None)
    }
    /// Keyframes whose candidates the cache holds, and the memory they take (bytes).
    fn cached_candidates(&self) -> (usize, usize) {
        (0, 0)
    }
    /// The VLAD codebook when the keyframes store VLAD descriptors (then the query's is
    /// encoded from its local descriptors); `None`: they store what the featurizer computes.
    fn vlad(&self) -> Option<&Vlad> {
        None
    }
    /// Radial distortion of the camera the mapping frames were taken with.
    fn colour_distortion(&self) -> RadialDistortion {
        RadialDistortion::NONE
    }
    /// The distortion of a query camera with intrinsics `k`: the mapping camera's when `k` is
    /// its pinhole model (the same camera), else none (another camera, whose distortion the
    /// map cannot know).
    fn query_distortion(&self, k: &Intrinsics) -> RadialDistortion {
        let same_camera = self.num_keyframes() > 0 && self.keyframe(0).intrinsics == k;
        if same_camera {
            self.colour_distortion()
        } else {
            RadialDistortion::NONE
        }
    }
}

/// The lens of a query camera with intrinsics `k`: the configured `query_distortion`, else
/// the map's guess ([`LocalizationMap::query_distortion`]).
pub fn query_lens(
    map: &dyn LocalizationMap,
    cfg: &LocalizeConfig,
    k: &Intrinsics,
) -> RadialDistortion {
    match cfg.query_distortion.get() {
        Some([k1, k2]) => RadialDistortion::new(k1, k2),
        None => map.query_distortion(k),
    }
}

/// Features of one query image.
#[derive(Debug, Clone, Default)]
pub struct QueryFeatures {
    /// Keypoints in the query image's pixels, best first.
    pub keypoints: Vec<[f32; 2]>,
    /// [keypoints, desc_dim], L2-normalised.
    pub desc: Vec<f32>,
    pub desc_dim: usize,
    /// [keypoints, ctx_dim] context sampled at the keypoints, L2-normalised; empty when not
    /// asked for.
    pub ctx: Vec<f32>,
    pub ctx_dim: usize,
    /// Global descriptor for retrieval (GeM maps; empty when the map's codebook encodes it).
    pub global: Vec<f32>,
    /// Milliseconds of the extraction's parts (e.g. "features.local", "features.context").
    pub stage_ms: BTreeMap<String, f64>,
}

/// Turns a query image into [`QueryFeatures`].
pub trait QueryFeaturizer: Send + Sync {
    /// `need_context`: whether context features are wanted (skipped for maps without context).
    fn featurize(
        &self,
        image: &image::RgbImage,
        k: &Intrinsics,
        need_context: bool,
    ) -> Result<QueryFeatures, LocalizeError>;

    /// Takes back the features of a query that is done with them, for a featurizer that
    /// keeps its buffers from query to query. The default drops them.
    fn recycle(&self, features: QueryFeatures) {
        drop(features);
    }
}

/// One 2D-3D match that PnP was given: what `evaluate --dump-matches` writes, to study where
/// matches land (e.g. their reprojection at the ground-truth pose).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Correspondence {
    /// The query keypoint as observed, pixels (PnP used its undistorted pixel).
    pub pixel: [f32; 2],
    /// Index of the matched point in the map's point list.
    pub point_id: u32,
    /// World position of that point, metres.
    pub point: [f64; 3],
    /// Its matching score e_ij.
    pub score: f32,
    /// Whether it is an inlier of the returned pose (false for all when there is none).
    pub inlier: bool,
}

/// One submap a query was localized in.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SubmapAttempt {
    pub submap: usize,
    /// Inliers of its pose; 0 when it gave none.
    pub inliers: usize,
    /// Inliers of its first PnP, on the matcher's matches (before the pose-guided re-matching,
    /// which finds matches near wherever that pose projects); 0 when it gave no pose. For a
    /// pose carried from a look-alike, that look-alike's.
    pub matched_inliers: usize,
    /// How well the submap seen from its pose explains the query's keypoints (mean cosine,
    /// -1..1), when poses from several submaps were compared (see `verify`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub agreement: Option<f32>,
    /// The look-alike submap whose pose was carried here by the motion between them and
    /// refined (see `mapping::look_alikes`), instead of a retrieval of its own.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub carried_from: Option<usize>,
}

/// What a prior pose did for a query (see [`localize_features_near`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PriorOutcome {
    /// The keyframes near the prior gave a confident pose: retrieval was skipped.
    Kept,
    /// They did not; retrieval over the whole map decided (the better of both is returned).
    FellBack,
}

/// The outcome of one query.
#[derive(Debug, Clone, Default)]
pub struct Localization {
    /// Camera-to-world pose of the query camera, when found.
    pub pose: Option<Pose>,
    /// Why there is no pose.
    pub failure: Option<String>,
    pub keypoints: usize,
    pub candidates: usize,
    /// Edges in the matching graph.
    pub edges: usize,
    /// 2D-3D matches of the matcher (the graph's assignment or nearest neighbours).
    pub matches: usize,
    /// 2D-3D matches of the pose-guided re-matching, when its pose was kept (0 otherwise);
    /// the correspondences are then these.
    pub guided_matches: usize,
    pub inliers: usize,
    /// Inliers of the first PnP, on the matcher's matches (before the pose-guided
    /// re-matching); 0 when it gave no pose.
    pub matched_inliers: usize,
    pub ransac_iterations: usize,
    /// The keyframe correction applied to the pose: the retrieved keyframes' corrections
    /// weighted by their share of the inliers (a keyframe without one counts as none).
    pub correction: Option<Pose>,
    /// The matches given to the PnP whose pose is returned, with their inlier flags.
    pub correspondences: Vec<Correspondence>,
    /// Retrieved keyframes (index, cosine), best first: those of the submap the answer is from.
    pub retrieved: Vec<(usize, f32)>,
    /// The submap the answer is from (of the attempt kept, pose or not).
    pub submap: Option<usize>,
    /// Each submap localized in, in order, with the inliers of its pose (0: none).
    pub submap_attempts: Vec<SubmapAttempt>,
    /// With a prior pose: whether its nearby keyframes gave the answer or retrieval had to.
    pub prior: Option<PriorOutcome>,
    /// Milliseconds per stage.
    pub stage_ms: BTreeMap<String, f64>,
    pub total_ms: f64,
}

impl Localization {
    fn fail(mut self, why: impl Into<String>) -> Self {
        self.failure = Some(why.into());
        self
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Localizes an image: checks it against the intrinsics, extracts its features, then runs
/// [`localize_features`]. The feature stages are included in the timings.
pub fn localize_image(
    map: &dyn LocalizationMap,
    featurizer: &dyn QueryFeaturizer,
    image: &image::RgbImage,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
) -> Result<Localization, LocalizeError> {
    localize_image_near(map, featurizer, image, k, cfg, None)
}

/// [`localize_image`] with an optional prior pose (camera-to-world, e.g. the previous frame's
/// answer of a video): see [`localize_features_near`].
pub fn localize_image_near(
    map: &dyn LocalizationMap,
    featurizer: &dyn QueryFeaturizer,
    image: &image::RgbImage,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
    prior: Option<&Pose>,
) -> Result<Localization, LocalizeError> {
    let start = Instant::now();
    if image.width() != k.width || image.height() != k.height {
        return Err(LocalizeError::ImageSize {
            image_w: image.width(),
            image_h: image.height(),
            k_w: k.width,
            k_h: k.height,
        });
    }
    k.validate()
        .map_err(|e| LocalizeError::Intrinsics(e.to_string()))?;
    let need_context = map.context_dim() > 0 && (cfg.graph.use_context || cfg.graph.context_filter);
    let q = featurizer.featurize(image, k, need_context)?;
    let features_ms = ms_since(start);
    let mut out = localize_features_near(map, &q, k, cfg, prior)?;
    out.stage_ms.insert("features".into(), features_ms);
    for (name, ms) in &q.stage_ms {
        out.stage_ms.insert(name.clone(), *ms);
    }
    featurizer.recycle(q);
    out.total_ms = ms_since(start);
    Ok(out)
}

/// The top `k` keyframes by cosine of the global descriptors (the descriptors are compared
/// after normalisation, so unnormalised inputs are fine).
pub fn retrieve(map: &dyn LocalizationMap, global: &[f32], k: usize) -> Vec<(usize, f32)> {
    let qn = norm(global);
    let mut scored: Vec<(usize, f32)> = (0..map.num_keyframes())
        .filter_map(|i| {
            let c = keyframe_cosine(map, i, global, qn)?;
            c.is_finite().then_some((i, c))
        })
        .collect();
    scored.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    scored.truncate(k);
    scored
}

fn norm(v: &[f32]) -> f32 {
    dot(v, v).sqrt().max(1e-12)
}

/// The cosine between keyframe `i`'s global descriptor and `global` (of norm `qn`); `None`
/// when their lengths differ. Every query of a building ranks every keyframe of the map this
/// way (4,096-d VLAD), so the products are vector sums (`scores::dot`): with one serial sum
/// each, and VLAD's assignments one distance at a time, retrieval took 1.7 ms of a query on
/// the 180 keyframes of a 12-room building, against 0.75 ms now (`bench localize`).
fn keyframe_cosine(map: &dyn LocalizationMap, i: usize, global: &[f32], qn: f32) -> Option<f32> {
    let g = map.keyframe(i).global;
    if g.len() != global.len() {
        return None;
    }
    Some(dot(g, global) / (qn * norm(g)))
}

/// The query's global descriptor in the map's terms: VLAD of its best `m` local descriptors
/// with the map's codebook (as mapping encoded the keyframes), else the featurizer's.
pub fn query_global(
    map: &dyn LocalizationMap,
    q: &QueryFeatures,
    m: usize,
) -> Result<Vec<f32>, LocalizeError> {
    match map.vlad() {
        Some(v) => v
            .encode(&q.desc[..m * q.desc_dim])
            .map_err(|e| LocalizeError::Features(format!("VLAD of the query: {e}"))),
        None => Ok(q.global.clone()),
    }
}

/// Localizes from already extracted features (everything after the feature stage).
pub fn localize_features(
    map: &dyn LocalizationMap,
    q: &QueryFeatures,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
) -> Result<Localization, LocalizeError> {
    localize_features_near(map, q, k, cfg, None)
}

/// [`localize_features`] with an optional prior pose (camera-to-world). With a prior, the
/// keyframes near it are tried first (see [`keyframes_near`]); a confident pose from them (at
/// least `submap_confident_inliers` first-PnP inliers, and `submap_confident_inlier_ratio` of
/// its matches) is the answer and retrieval is skipped,
/// otherwise the query goes through retrieval as without a prior and the better of both
/// poses is returned. `Localization::prior` says which happened.
pub fn localize_features_near(
    map: &dyn LocalizationMap,
    q: &QueryFeatures,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
    prior: Option<&Pose>,
) -> Result<Localization, LocalizeError> {
    let start = Instant::now();
    let checked = checked_query(map, q, k, cfg)?;
    let m = checked.m;
    if m < 4 {
        return Ok(finish(checked.template.fail(too_few_keypoints(m)), start));
    }

    // Retrieval's time: the query's global descriptor (VLAD: each descriptor's nearest
    // centre), the keyframes near a prior, and the ranking of the submaps' keyframes.
    let t = Instant::now();
    let global = query_global(map, q, m)?;
    let near_prior = prior.and_then(|p| keyframes_near(map, p, &global, cfg.top_k));
    let mut search = Search::new(map, q, k, cfg, checked, ms_since(t));
    if let Some((submap, near)) = near_prior {
        search.attempt(submap, near)?;
        if search.confident() {
            return Ok(finish(search.answer(Some(PriorOutcome::Kept))?, start));
        }
    }
    let prior_outcome = prior.map(|_| PriorOutcome::FellBack);
    let t = Instant::now();
    let submaps = cfg.submaps_tried_when_weak.max(cfg.submaps_tried);
    let (attempts, ranked) = submap_attempts(map, &global, cfg.top_k, submaps);
    *search.stage_ms.entry("retrieval".into()).or_default() += ms_since(t);
    let Some(best_score) = attempts.first().map(|a| a.1[0].1) else {
        let mut out = search.template;
        out.stage_ms = search.stage_ms;
        return Ok(finish(out.fail("no keyframe to retrieve"), start));
    };
    // The prior's attempt competes with the retrieved ones, but does not end their search.
    let prior_attempt = !search.tried.is_empty();
    for (n, (submap, retrieved)) in attempts.into_iter().enumerate() {
        if n >= cfg.submaps_tried {
            // Past the best-retrieved submaps, the search goes on only while every pose is
            // weak: retrieval may rank the query's place lower (a view of a wall or a door
            // looks like many).
            if search.confident() {
                break;
            }
            if search.tried.iter().any(|t| t.submap == submap) {
                continue;
            }
        } else if n > 0 || !prior_attempt {
            // A confident pose ends the search unless this submap's keyframes retrieve about
            // as well as the best ones (a near-duplicate place: the poses are then told apart
            // by what each submap shows along the query's keypoints).
            let close =
                retrieved[0].1 >= best_score - cfg.submap_retrieval_margin * best_score.abs();
            if search.confident() && !close {
                break;
            }
        }
        // A submap that rigidly repeats one with a confident pose already (look-alikes
        // retrieve alike) is tried from the pose carried there.
        if search.attempt_carried_into(submap, &retrieved)? {
            continue;
        }
        search.attempt(submap, retrieved)?;
    }
    // A confident pose in a submap that has look-alikes is compared with theirs: a
    // near-duplicate room gives as confident a pose, and need not retrieve as well.
    let mut next = 0;
    while let Some(submap) = search.confident_submaps().into_iter().nth(next) {
        next += 1;
        for &other in map.look_alikes(submap) {
            if search.tried.iter().any(|t| t.submap == other) {
                continue;
            }
            let retrieved = best_of_submap(map, &ranked, other, cfg.top_k);
            if retrieved.is_empty() {
                continue;
            }
            // A look-alike that repeats this submap rigidly is tried from the pose carried
            // there; a whole attempt when that gives none.
            if !search.attempt_carried_into(other, &retrieved)? {
                search.attempt(other, retrieved)?;
            }
        }
    }
    Ok(finish(search.answer(prior_outcome)?, start))
}

/// What a query's checks leave for its search.
struct CheckedQuery {
    /// The graph settings the map allows.
    gcfg: super::config::GraphConfig,
    /// How many keypoints are used.
    m: usize,
    /// What every attempt starts from.
    template: Localization,
}

/// Checks a query's features and the settings against the map.
fn checked_query(
    map: &dyn LocalizationMap,
    q: &QueryFeatures,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
) -> Result<CheckedQuery, LocalizeError> {
    cfg.validate()
        .map_err(|e| LocalizeError::Config(e.in_section("localize").to_string()))?;
    k.validate()
        .map_err(|e| LocalizeError::Intrinsics(e.to_string()))?;
    let mut out = Localization::default();
    if q.desc_dim != map.descriptor_dim() {
        return Err(LocalizeError::Features(format!(
            "{}-d descriptors, but the map was built with {}-d ones",
            q.desc_dim,
            map.descriptor_dim()
        )));
    }
    if q.keypoints.iter().flatten().any(|v| !v.is_finite()) {
        return Err(LocalizeError::Features(
            "a keypoint is NaN or infinite".into(),
        ));
    }
    if q.desc.len() != q.keypoints.len() * q.desc_dim {
        return Err(LocalizeError::Features(format!(
            "{} keypoints but {} descriptor values",
            q.keypoints.len(),
            q.desc.len()
        )));
    }
    // A map without context (the baseline) is matched on descriptors alone, whatever the
    // variant asks for.
    let mut gcfg = cfg.graph.clone();
    if map.context_dim() == 0 {
        gcfg.use_context = false;
        gcfg.context_filter = false;
    }
    let m = q.keypoints.len().min(cfg.max_keypoints);
    out.keypoints = m;
    Ok(CheckedQuery {
        gcfg,
        m,
        template: out,
    })
}

fn too_few_keypoints(m: usize) -> String {
    format!("{m} keypoints (no texture?)")
}

/// Localizes a query in `submap` alone, with that submap's best-retrieved keyframes, as the
/// search would if retrieval ranked it first: how well the submap can explain the view (the
/// look-alike test of mapping, `mapping::look_alikes`).
pub fn localize_features_in_submap(
    map: &dyn LocalizationMap,
    q: &QueryFeatures,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
    submap: usize,
) -> Result<Localization, LocalizeError> {
    let start = Instant::now();
    let checked = checked_query(map, q, k, cfg)?;
    let m = checked.m;
    if m < 4 {
        return Ok(finish(checked.template.fail(too_few_keypoints(m)), start));
    }
    let t = Instant::now();
    let global = query_global(map, q, m)?;
    let ranked = retrieve(map, &global, map.num_keyframes());
    let retrieved = best_of_submap(map, &ranked, submap, cfg.top_k);
    let mut search = Search::new(map, q, k, cfg, checked, ms_since(t));
    if retrieved.is_empty() {
        let out = search.template;
        return Ok(finish(
            out.fail(format!("submap {submap} has no keyframe")),
            start,
        ));
    }
    search.attempt(submap, retrieved)?;
    Ok(finish(search.answer(None)?, start))
}

/// The first `k` keyframes of `submap` in a retrieval ranking (best first).
fn best_of_submap(
    map: &dyn LocalizationMap,
    ranked: &[(usize, f32)],
    submap: usize,
    k: usize,
) -> Vec<(usize, f32)> {
    ranked
        .iter()
        .filter(|(i, _)| map.submap_of(*i) == submap)
        .take(k)
        .copied()
        .collect()
}

/// Whether a localization's pose is confident: its first PnP has at least
/// `submap_confident_inliers` inliers and explains at least `submap_confident_inlier_ratio` of
/// its matches (a confident pose ends the search across submaps).
pub fn is_confident(l: &Localization, cfg: &LocalizeConfig) -> bool {
    l.pose.is_some()
        && l.matched_inliers >= cfg.submap_confident_inliers
        && l.matched_inliers as f64 >= cfg.submap_confident_inlier_ratio * l.matches as f64
}

/// A later submap's RANSAC looks for poses with at least this share of the best inlier ratio
/// found so far: a rival worth comparing is about as well supported, and one that is not
/// would otherwise spend the whole iteration budget.
const RIVAL_INLIER_SHARE: f64 = 0.5;

/// Only poses with at least this share of the most first-PnP inliers are verified against
/// each other (see `Search::answer`). A look-alike room's pose has about as many as the right
/// one, a submap that merely gave a pose about a tenth; the floor sits between the two, near
/// their geometric mean. Half was too high: on the 12-room building the right room's first
/// PnP had 123 inliers against its twin's 248 for one query (2026-12-24), and the twin won
/// unverified.
pub const VERIFIED_INLIER_SHARE: f64 = 0.3;

/// The RANSAC iterations of a rival attempt once a pose explained the fraction `best_ratio` of
/// its matches: enough to find, with the configured confidence, a pose that explains
/// `RIVAL_INLIER_SHARE` of that fraction; at least 1, at most the configured iterations.
fn rival_ransac_iterations(cfg: &LocalizeConfig, best_ratio: f64) -> usize {
    ransac_iterations_for(cfg, cfg.ransac_confidence, best_ratio * RIVAL_INLIER_SHARE)
}

/// The RANSAC iterations that find, with `confidence`, a pose explaining the fraction
/// `inlier_ratio` of the matches; at least 1, at most `cfg.ransac_max_iterations`.
pub(crate) fn ransac_iterations_for(
    cfg: &LocalizeConfig,
    confidence: f64,
    inlier_ratio: f64,
) -> usize {
    let bound = RansacConfig {
        confidence,
        max_iterations: cfg.ransac_max_iterations,
        ..RansacConfig::default()
    };
    bound.iterations_for_inlier_ratio(inlier_ratio).max(1)
}

/// The localizations of one query in one submap after another.
struct Search<'a> {
    map: &'a dyn LocalizationMap,
    q: &'a QueryFeatures,
    k: &'a Intrinsics,
    cfg: &'a LocalizeConfig,
    gcfg: super::config::GraphConfig,
    m: usize,
    /// What every attempt starts from (keypoints, failures so far).
    template: Localization,
    /// The attempts that gave a pose, in order, each with its index in `tried`.
    posed: Vec<(usize, Localization)>,
    /// The attempt without a pose that came closest (most inliers), for the answer when no
    /// attempt gives one.
    unposed: Option<Localization>,
    tried: Vec<SubmapAttempt>,
    /// Every attempt's stage times, summed.
    stage_ms: BTreeMap<String, f64>,
    /// The carried attempts with a pose, for the refinement rounds left to them.
    carried: Vec<CarriedRounds>,
}

/// Where a carried attempt's refinement stopped: a carried pose gets its first round of
/// pose-guided matching when it is tried, and the rest only if it wins (see
/// `Search::answer`).
struct CarriedRounds {
    /// Its index in `Search::tried`.
    tried: usize,
    /// The PnP pose of its last round (before the keyframe corrections): where the next round
    /// matches from.
    from: Pose,
    /// The RANSAC iterations its rounds were allowed (a rival's, see `Search::rival_cfg`).
    ransac_max_iterations: usize,
}

impl<'a> Search<'a> {
    /// A search that has spent `retrieval_ms` on retrieval and tried nothing yet.
    fn new(
        map: &'a dyn LocalizationMap,
        q: &'a QueryFeatures,
        k: &'a Intrinsics,
        cfg: &'a LocalizeConfig,
        checked: CheckedQuery,
        retrieval_ms: f64,
    ) -> Self {
        Self {
            map,
            q,
            k,
            cfg,
            gcfg: checked.gcfg,
            m: checked.m,
            template: checked.template,
            posed: Vec::new(),
            unposed: None,
            tried: Vec::new(),
            stage_ms: BTreeMap::from([("retrieval".to_string(), retrieval_ms)]),
            carried: Vec::new(),
        }
    }

    /// Localizes in `submap` with its keyframes `retrieved` (best first), recording the
    /// inliers of its first PnP (0 without a pose): the evidence that the query is in this
    /// submap. The pose-guided re-matching after it is no such evidence: it matches each
    /// keypoint among the points that pose projects near it, so any pose gathers hundreds of
    /// "inliers" (on the 12-room building, wrong rooms' poses had 12-36 first-PnP inliers and
    /// 200-900 after re-matching; the right room's, 78-635 and 500-1200).
    fn attempt(
        &mut self,
        submap: usize,
        retrieved: Vec<(usize, f32)>,
    ) -> Result<(), LocalizeError> {
        let mut attempt = self.template.clone();
        attempt.retrieved = retrieved;
        attempt.submap = Some(submap);
        let cfg = self.rival_cfg();
        let attempt =
            localize_retrieved(self.map, self.q, self.k, &cfg, &self.gcfg, self.m, attempt)?;
        self.record(submap, attempt, None);
        Ok(())
    }

    /// Localizes in `other`, with its keyframes `retrieved`, from the first confident pose
    /// found in a submap that `other` repeats rigidly, carried there by the motion between
    /// them (see [`localize_carried`]). The carried pose stands on the evidence of the one it
    /// came from: its first-PnP inliers and matches are that pose's. Returns whether it gave
    /// a pose (and was recorded); `false` when no confident pose has a motion to `other`, or
    /// the carried attempt gives no pose (it is then dropped).
    fn attempt_carried_into(
        &mut self,
        other: usize,
        retrieved: &[(usize, f32)],
    ) -> Result<bool, LocalizeError> {
        let Some((submap, motion, source)) = self.posed.iter().find_map(|(t, l)| {
            let submap = self.tried[*t].submap;
            let motion = self.map.look_alike_motion(submap, other)?;
            self.is_confident(l).then_some((submap, motion, l))
        }) else {
            return Ok(false);
        };
        let seed = motion * source.pose.expect("posed");
        let (matched_inliers, matches) = (source.matched_inliers, source.matches);
        let mut attempt = self.template.clone();
        attempt.retrieved = retrieved.to_vec();
        attempt.submap = Some(other);
        let cfg = self.rival_cfg();
        let rounds = (FIRST_CARRIED_ROUNDS, 0);
        let (mut attempt, from) = localize_carried(
            self.map, self.q, self.k, &cfg, &self.gcfg, self.m, &seed, rounds, attempt,
        )?;
        let Some(from) = from else {
            self.add_stage_ms(&attempt);
            return Ok(false);
        };
        attempt.matched_inliers = matched_inliers;
        attempt.matches = matches;
        self.record(other, attempt, Some(submap));
        self.carried.push(CarriedRounds {
            tried: self.tried.len() - 1,
            from,
            ransac_max_iterations: cfg.ransac_max_iterations,
        });
        Ok(true)
    }

    /// Gives the carried pose `posed[i]` the refinement rounds it has left (see
    /// [`CARRIED_REFINEMENTS`]), keeping the refined pose when it explains more keypoints:
    /// as if they had run when it was tried, which they do not need to, since the comparison
    /// of the poses does not depend on them (on the 12-room buildings of seeds 7, 8 and 9,
    /// one round chose the submap of every query as two did).
    fn refine_carried(&mut self, i: usize) -> Result<(), LocalizeError> {
        let tried = self.posed[i].0;
        let Some(rounds) = self.carried.iter().position(|c| c.tried == tried) else {
            return Ok(());
        };
        let rounds = self.carried.swap_remove(rounds);
        let left = CARRIED_REFINEMENTS.saturating_sub(FIRST_CARRIED_ROUNDS);
        if left == 0 {
            return Ok(());
        }
        let current = &self.posed[i].1;
        let mut attempt = self.template.clone();
        attempt.retrieved = current.retrieved.clone();
        attempt.submap = current.submap;
        attempt.ransac_iterations = current.ransac_iterations;
        let cfg = LocalizeConfig {
            ransac_max_iterations: rounds.ransac_max_iterations,
            ..self.cfg.clone()
        };
        let (mut refined, from) = localize_carried(
            self.map,
            self.q,
            self.k,
            &cfg,
            &self.gcfg,
            self.m,
            &rounds.from,
            (left, current.inliers),
            attempt,
        )?;
        self.add_stage_ms(&refined);
        if from.is_some() {
            let current = &self.posed[i].1;
            refined.matched_inliers = current.matched_inliers;
            refined.matches = current.matches;
            self.tried[tried].inliers = refined.inliers;
            self.posed[i].1 = refined;
        }
        Ok(())
    }

    /// Adds an attempt's stage times to the search's.
    fn add_stage_ms(&mut self, attempt: &Localization) {
        for (stage, ms) in &attempt.stage_ms {
            *self.stage_ms.entry(stage.clone()).or_default() += ms;
        }
    }

    /// The settings of the next attempt. Once a submap gave a pose, a rival only matters if
    /// it is about as well supported: RANSAC then looks for poses down to a share of the best
    /// inlier ratio so far, not for any pose at all. A submap that cannot explain the query
    /// otherwise spends the whole iteration budget (measured on the 12-room building: 115-170
    /// ms of PnP for a query that tries three submaps, against 4 ms for one).
    fn rival_cfg(&self) -> std::borrow::Cow<'a, LocalizeConfig> {
        match self.best_inlier_ratio() {
            Some(ratio) => std::borrow::Cow::Owned(LocalizeConfig {
                ransac_max_iterations: rival_ransac_iterations(self.cfg, ratio),
                ..self.cfg.clone()
            }),
            None => std::borrow::Cow::Borrowed(self.cfg),
        }
    }

    /// Adds an attempt in `submap` (carried from the look-alike `carried_from`, if so): its
    /// stage times to the search's, and the attempt to those with a pose, or as the closest
    /// without one.
    fn record(&mut self, submap: usize, attempt: Localization, carried_from: Option<usize>) {
        self.add_stage_ms(&attempt);
        let (inliers, matched_inliers) = if attempt.pose.is_some() {
            (attempt.inliers, attempt.matched_inliers)
        } else {
            (0, 0)
        };
        self.tried.push(SubmapAttempt {
            submap,
            inliers,
            matched_inliers,
            agreement: None,
            carried_from,
        });
        if attempt.pose.is_some() {
            self.posed.push((self.tried.len() - 1, attempt));
        } else if self
            .unposed
            .as_ref()
            .is_none_or(|b| attempt.inliers > b.inliers)
        {
            self.unposed = Some(attempt);
        }
    }

    /// Whether a pose so far is confident: its first PnP has at least
    /// `submap_confident_inliers` inliers and explains at least `submap_confident_inlier_ratio`
    /// of its matches.
    fn confident(&self) -> bool {
        self.posed.iter().any(|(_, l)| self.is_confident(l))
    }

    fn is_confident(&self, l: &Localization) -> bool {
        is_confident(l, self.cfg)
    }

    /// The submaps of the confident poses so far, in the order they were tried.
    fn confident_submaps(&self) -> Vec<usize> {
        self.posed
            .iter()
            .filter(|(_, l)| self.is_confident(l))
            .map(|(t, _)| self.tried[*t].submap)
            .collect()
    }

    /// The most first-PnP inliers of a pose so far (`None`: no pose yet).
    fn most_matched_inliers(&self) -> Option<usize> {
        self.posed.iter().map(|(_, l)| l.matched_inliers).max()
    }

    /// The largest share of the matcher's matches that the first PnP of an attempt with a pose
    /// explained so far (`None`: no pose yet). The first PnP's, because that is the RANSAC a
    /// later attempt runs: the pose-guided re-matching after it finds far more inliers.
    fn best_inlier_ratio(&self) -> Option<f64> {
        self.posed
            .iter()
            .map(|(_, l)| l.matched_inliers as f64 / l.matches.max(1) as f64)
            .max_by(f64::total_cmp)
    }

    /// The answer: the one pose found, or among poses from several submaps the one whose
    /// submap best explains the query's keypoints (see `verify`), or the most first-PnP
    /// inliers when the map cannot render; with every attempt's times and the list of
    /// attempts. Only rivals are verified: poses with at least `VERIFIED_INLIER_SHARE` of the
    /// most first-PnP inliers (a look-alike room has about as many; a submap that merely
    /// gave a pose has a tenth, and its rendering may still agree by chance: on the 12-room
    /// building one such pose out-agreed the right room's 33-inlier pose).
    fn answer(mut self, prior: Option<PriorOutcome>) -> Result<Localization, LocalizeError> {
        if let Some(best) = self.most_matched_inliers() {
            let floor = best as f64 * VERIFIED_INLIER_SHARE;
            self.posed
                .retain(|(_, l)| l.matched_inliers as f64 >= floor);
        }
        let chosen = if self.posed.len() >= 2 {
            self.verified()?
        } else {
            None
        };
        let best_supported = || {
            self.posed
                .iter()
                .enumerate()
                .max_by(|(i, a), (j, b)| {
                    a.1.matched_inliers.cmp(&b.1.matched_inliers).then(j.cmp(i))
                })
                .map(|(i, _)| i)
        };
        let mut out = match chosen.or_else(best_supported) {
            Some(i) => {
                self.refine_carried(i)?;
                self.posed.swap_remove(i).1
            }
            None => self.unposed.expect("one submap was tried"),
        };
        out.stage_ms = self.stage_ms;
        out.submap_attempts = self.tried;
        out.prior = prior;
        Ok(out)
    }

    /// Scores every pose by how well its submap, seen from it, explains the query's strongest
    /// keypoints (see `verify`): each pose's mean agreement is recorded, and the pose whose
    /// rendering agrees decisively better on more keypoints than each rival's wins. The index
    /// in `posed` of the winner, `None` when there is nothing to compare (a map that cannot
    /// render, or no keypoints).
    fn verified(&mut self) -> Result<Option<usize>, LocalizeError> {
        let t = Instant::now();
        let n = self.m.min(verify::VERIFIED_KEYPOINTS);
        let lens = query_lens(self.map, self.cfg, self.k);
        let pixels = pinhole_pixels(&lens, self.k, &self.q.keypoints[..n]);
        let dim = self.q.desc_dim;
        let query = &self.q.desc[..n * dim];
        // Each pose's rendering is independent of the others': they are rendered side by side
        // (the rendering of one pose's rays is mostly one thread's work).
        let rendered: Vec<Option<RenderedKeypoints>> = self
            .posed
            .par_iter()
            .map(|(tried, l)| {
                let pose = l.pose.as_ref().expect("posed");
                self.map
                    .render_keypoints(self.tried[*tried].submap, pose, self.k, &pixels)
                    .map_err(LocalizeError::Map)
            })
            .collect::<Result<_, _>>()?;
        let mut scored: Vec<(usize, Vec<Option<f32>>, f32)> = Vec::new();
        for (i, ((tried, _), rendered)) in self.posed.iter().zip(rendered).enumerate() {
            let submap = self.tried[*tried].submap;
            let Some(rendered) = rendered else {
                return Ok(None);
            };
            let rows = rendered.rows(dim).ok_or_else(|| {
                LocalizeError::Map(format!(
                    "submap {submap} rendered {} descriptor values for {} keypoints",
                    rendered.desc.len(),
                    rendered.seen.len()
                ))
            })?;
            let Some(cosines) = verify::keypoint_cosines(query, &rows, dim) else {
                continue;
            };
            let agreement = verify::mean_agreement(&cosines);
            self.tried[*tried].agreement = agreement;
            if let Some(a) = agreement {
                scored.push((i, cosines, a));
            }
        }
        // The pose that wins the most pairwise comparisons of decisive keypoints; among
        // equals, the one with the higher mean agreement.
        let mut best: Option<(usize, usize, f32)> = None;
        for (i, ci, ai) in &scored {
            let wins = scored
                .iter()
                .filter(|(j, cj, _)| {
                    let (this, that) = verify::decisive_keypoints(ci, cj, verify::DECISIVE_MARGIN);
                    j != i && this > that
                })
                .count();
            if best.is_none_or(|b| (wins, *ai) > (b.1, b.2)) {
                best = Some((*i, wins, *ai));
            }
        }
        *self.stage_ms.entry("verification".into()).or_default() += ms_since(t);
        Ok(best.map(|b| b.0))
    }
}

/// The keyframes to try first for a query near `prior` (camera-to-world): the `k` nearest,
/// all of the submap of the nearest one, by the distance between camera centres plus half a
/// metre per radian between the viewing directions (so that a keyframe beside the camera but
/// looking away ranks below one a little farther that sees the same), each with its
/// retrieval cosine. `None` for a map without keyframes or a prior that is not finite.
pub fn keyframes_near(
    map: &dyn LocalizationMap,
    prior: &Pose,
    global: &[f32],
    k: usize,
) -> Option<(usize, Vec<(usize, f32)>)> {
    const METRES_PER_RADIAN: f64 = 0.5;
    let centre = prior.translation.vector;
    let axis = prior.rotation * nalgebra::Vector3::z();
    if !(centre.iter().chain(axis.iter()).all(|v| v.is_finite())) {
        return None;
    }
    let mut ranked: Vec<(usize, f64)> = (0..map.num_keyframes())
        .map(|i| {
            let kf = map.keyframe(i).t_world_cam;
            let d = (kf.translation.vector - centre).norm();
            let a = (kf.rotation * nalgebra::Vector3::z())
                .dot(&axis)
                .clamp(-1.0, 1.0)
                .acos();
            (i, d + METRES_PER_RADIAN * a)
        })
        .filter(|(_, d)| d.is_finite())
        .collect();
    ranked.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    let submap = map.submap_of(ranked.first()?.0);
    let qn = norm(global);
    let near = ranked
        .into_iter()
        .filter(|&(i, _)| map.submap_of(i) == submap)
        .take(k.max(1))
        .map(|(i, _)| (i, keyframe_cosine(map, i, global, qn).unwrap_or(0.0)))
        .collect();
    Some((submap, near))
}

/// The submaps to localize a query in, best first, each with its best-retrieved keyframes
/// and those of the submaps it shares a seam with (at most `top_k`, best first; the first is
/// always its own): submaps ranked by their best keyframe's cosine, at most
/// `submaps` of them. A map of one submap gives one attempt with the top-k keyframes. Also the
/// keyframes ranked (all of them when the map has several submaps).
#[allow(clippy::type_complexity)]
pub(crate) fn submap_attempts(
    map: &dyn LocalizationMap,
    global: &[f32],
    top_k: usize,
    submaps: usize,
) -> (Vec<(usize, Vec<(usize, f32)>)>, Vec<(usize, f32)>) {
    let ranked = if map.num_submaps() <= 1 {
        retrieve(map, global, top_k)
    } else {
        retrieve(map, global, map.num_keyframes())
    };
    let mut attempts: Vec<(usize, Vec<(usize, f32)>)> = Vec::new();
    for &(i, score) in &ranked {
        let s = map.submap_of(i);
        // A keyframe joins the attempt of its submap and those of the submaps it shares a
        // seam with: a view across a seam sees both sides, and each side's keyframes hold
        // only their own points (on redkitchen cut into three submaps, the queries between
        // the keyframes on either side of a seam were placed 1.2-1.5 cm off in either
        // submap alone, 0.4-0.6 cm by the single map, whose retrieval took both sides).
        for a in attempts.iter_mut() {
            if a.1.len() < top_k && (a.0 == s || map.seams(a.0).contains(&s)) {
                a.1.push((i, score));
            }
        }
        if attempts.len() < submaps && !attempts.iter().any(|a| a.0 == s) {
            attempts.push((s, vec![(i, score)]));
        }
        let full = attempts.len() == submaps && attempts.iter().all(|a| a.1.len() == top_k);
        if full {
            break;
        }
    }
    (attempts, ranked)
}

/// Localizes with the keyframes `out.retrieved` (all of one submap): candidates, graph,
/// matching, PnP, guided re-matching and keyframe correction.
fn localize_retrieved(
    map: &dyn LocalizationMap,
    q: &QueryFeatures,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
    gcfg: &super::config::GraphConfig,
    m: usize,
    mut out: Localization,
) -> Result<Localization, LocalizeError> {
    let Some((sets, cand)) = retrieved_candidates(map, &mut out)? else {
        return Ok(out);
    };

    let t = Instant::now();
    let query = query_side(map, q, gcfg, m)?;
    let graph = build_graph(
        query,
        Side {
            desc: &cand.desc,
            desc_dim: cand.desc_dim,
            ctx: if query.ctx_dim > 0 { &cand.ctx } else { &[] },
            ctx_dim: if query.ctx_dim > 0 { cand.ctx_dim } else { 0 },
        },
        gcfg,
    )?;
    out.edges = graph.edges();
    out.stage_ms.insert("graph".into(), ms_since(t));

    let t = Instant::now();
    let pairs: Vec<(usize, usize, f32)> = match cfg.matcher {
        Matcher::NearestNeighbour => graph.nearest_neighbour(),
        Matcher::Assignment => {
            let edges: Vec<(usize, usize, f64)> = (0..graph.rows)
                .flat_map(|i| graph.row(i).map(move |(j, s)| (i, j, s as f64)))
                .collect();
            max_weight_matching_sparse(graph.rows, graph.cols, &edges, gcfg.min_score as f64)?
                .pairs
                .into_iter()
                .map(|(i, j, s)| (i, j, s as f32))
                .collect()
        }
    };
    out.matches = pairs.len();
    out.stage_ms.insert("assignment".into(), ms_since(t));
    if pairs.len() < cfg.min_inliers.max(4) {
        return Ok(out.fail(format!("{} matches", pairs.len())));
    }

    let t = Instant::now();
    let (pixels, rcfg) = pnp_inputs(map, q, k, cfg, m)?;
    let (mut correspondences, mut outcome) = pnp(&pairs, &pixels, q, &cand, k, &rcfg)?;
    out.stage_ms.insert("pnp".into(), ms_since(t));
    out.ransac_iterations = outcome.iterations();
    out.matched_inliers = outcome.pose().map_or(0, |p| p.num_inliers);
    if let (true, Some(first)) = (cfg.guided_matching, outcome.pose()) {
        let t = Instant::now();
        let rounds = GuidedRounds::new(q, k, query, &cand, gcfg, (&pixels, &rcfg), cfg);
        // The first round, within the inlier radius, is kept when its pose explains more
        // keypoints than the first PnP's.
        let first_inliers = first.num_inliers;
        if let Some((n, c, o)) = rounds.round(&first.t_world_cam, rcfg.threshold_px)? {
            if o.pose().map(|p| p.num_inliers) > Some(first_inliers) {
                out.guided_matches = n;
                out.ransac_iterations += o.iterations();
                (correspondences, outcome) = (c, o);
            }
        }
        // The refining round, from the pose so far within a smaller radius, is kept whenever it
        // gives a pose: its matches are fewer by design, so their inlier count does not compare.
        if let Some(from) = outcome.pose().map(|p| p.t_world_cam) {
            let radius = rcfg.threshold_px * super::guided::REFINING_RADIUS_SHARE;
            if let Some((n, c, o)) = rounds.round(&from, radius)? {
                if o.pose().is_some() {
                    out.guided_matches = n;
                    out.ransac_iterations += o.iterations();
                    (correspondences, outcome) = (c, o);
                }
            }
        }
        out.stage_ms.insert("guided".into(), ms_since(t));
    }
    out.correspondences = correspondences;
    Ok(with_outcome(map, cfg, &sets, out, outcome))
}

/// What rounds of pose-guided re-matching work on (`localize_retrieved`'s rounds after the first
/// PnP, `localize_carried`'s from a carried pose).
struct GuidedRounds<'a> {
    k: &'a Intrinsics,
    pixels: &'a [Point2<f64>],
    query: Side<'a>,
    cand: &'a Candidates,
    gcfg: &'a super::config::GraphConfig,
    q: &'a QueryFeatures,
    rcfg: &'a RansacConfig,
    /// Fewer matches than this give no PnP.
    min_matches: usize,
}

impl<'a> GuidedRounds<'a> {
    /// The rounds of a query `q` (its matching side `query`) among `cand`, with PnP's
    /// undistorted keypoints and settings (`pnp_inputs`); a round with fewer matches than
    /// `cfg.min_inliers` (at least 4) gives no PnP.
    fn new(
        q: &'a QueryFeatures,
        k: &'a Intrinsics,
        query: Side<'a>,
        cand: &'a Candidates,
        gcfg: &'a super::config::GraphConfig,
        (pixels, rcfg): (&'a [Point2<f64>], &'a RansacConfig),
        cfg: &LocalizeConfig,
    ) -> Self {
        Self {
            k,
            pixels,
            query,
            cand,
            gcfg,
            q,
            rcfg,
            min_matches: cfg.min_inliers.max(4),
        }
    }

    /// The keypoints matched among the candidates that `from` projects within `radius_px` of
    /// them ([`guided_pairs`]), and PnP on those matches: the matches' count, the
    /// correspondences and PnP's outcome; `None` with too few matches.
    fn round(
        &self,
        from: &Pose,
        radius_px: f64,
    ) -> Result<Option<(usize, Vec<Correspondence>, RansacOutcome)>, LocalizeError> {
        let (k, pixels, cand) = (self.k, self.pixels, self.cand);
        let guided = guided_pairs(from, k, pixels, self.query, cand, self.gcfg, radius_px);
        if guided.len() < self.min_matches {
            return Ok(None);
        }
        let (c, o) = pnp(&guided, pixels, self.q, cand, k, self.rcfg)?;
        Ok(Some((guided.len(), c, o)))
    }
}

/// Localizes from `seed`, a pose carried from a look-alike submap (see
/// `mapping::look_alikes`), with the keyframes `out.retrieved` of this submap: the query's
/// keypoints are matched among the candidates that the seed projects near them, as the
/// pose-guided re-matching does, and PnP on those matches gives the pose; at most `rounds`
/// times, each from the pose before, while the pose explains more keypoints than the one
/// before (the first, more than `beat`). No graph, no first PnP: the seed stands for them.
/// Also returns the PnP pose of the last round kept (before the keyframe corrections; `None`
/// when no round gave a pose).
#[allow(clippy::too_many_arguments)]
pub(super) fn localize_carried(
    map: &dyn LocalizationMap,
    q: &QueryFeatures,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
    gcfg: &super::config::GraphConfig,
    m: usize,
    seed: &Pose,
    (rounds, beat): (usize, usize),
    mut out: Localization,
) -> Result<(Localization, Option<Pose>), LocalizeError> {
    let Some((sets, cand)) = retrieved_candidates(map, &mut out)? else {
        return Ok((out, None));
    };
    let t = Instant::now();
    let query = query_side(map, q, gcfg, m)?;
    let (pixels, rcfg) = pnp_inputs(map, q, k, cfg, m)?;
    // The seed is off by the motion's error as well as the pose's: the matching is repeated
    // from each refined pose while it explains more keypoints.
    let mut best: Option<(Vec<Correspondence>, RansacOutcome)> = None;
    let mut to_beat = beat;
    let mut from = *seed;
    let guided = GuidedRounds::new(q, k, query, &cand, gcfg, (&pixels, &rcfg), cfg);
    for _ in 0..rounds {
        let Some((n, c, o)) = guided.round(&from, rcfg.threshold_px)? else {
            break;
        };
        out.ransac_iterations += o.iterations();
        let Some(p) = o.pose() else { break };
        if p.num_inliers <= to_beat {
            break;
        }
        to_beat = p.num_inliers;
        from = p.t_world_cam;
        out.guided_matches = n;
        best = Some((c, o));
    }
    out.stage_ms.insert("guided".into(), ms_since(t));
    let Some((correspondences, outcome)) = best else {
        return Ok((
            out.fail("no pose from the matches near the carried pose"),
            None,
        ));
    };
    out.correspondences = correspondences;
    Ok((with_outcome(map, cfg, &sets, out, outcome), Some(from)))
}

/// Rounds of pose-guided matching and PnP a carried pose gets at most. With the motion a mean
/// of many views', the second round brings a carried pose to a whole attempt's inliers (on
/// the 12-room buildings of seeds 7, 8 and 9, a third round changed no answer's submap and
/// the median errors by 0.002 cm at most; without it, a query of seed 8 left (5 cm, 5 deg)).
const CARRIED_REFINEMENTS: usize = 2;

/// Rounds a carried pose gets before the poses are compared (`Search::answer`); the rest only
/// if it wins.
const FIRST_CARRIED_ROUNDS: usize = 1;

/// The retrieved keyframes' candidates, each keyframe's (best first), and all of them merged.
type RetrievedCandidates = (Vec<Arc<Candidates>>, AttemptCandidates);

/// The candidates of the keyframes `out.retrieved` (the "candidates" stage); `None`, with
/// `out` failed, when they hold fewer than 4 points.
fn retrieved_candidates(
    map: &dyn LocalizationMap,
    out: &mut Localization,
) -> Result<Option<RetrievedCandidates>, LocalizeError> {
    let t = Instant::now();
    let sets = out
        .retrieved
        .iter()
        .map(|&(i, _)| map.candidates(i))
        .collect::<Result<Vec<_>, _>>()
        .map_err(LocalizeError::Map)?;
    let cand = AttemptCandidates::of(&sets);
    out.candidates = cand.len();
    out.stage_ms.insert("candidates".into(), ms_since(t));
    if cand.len() < 4 {
        let why = format!("{} candidate points in the retrieved keyframes", cand.len());
        *out = std::mem::take(out).fail(why);
        return Ok(None);
    }
    Ok(Some((sets, cand)))
}

/// The query's side of matching: its first `m` descriptors, and its context when the graph
/// uses it (checked against the map's).
fn query_side<'q>(
    map: &dyn LocalizationMap,
    q: &'q QueryFeatures,
    gcfg: &super::config::GraphConfig,
    m: usize,
) -> Result<Side<'q>, LocalizeError> {
    let needs_ctx = gcfg.use_context || gcfg.context_filter;
    if needs_ctx && (q.ctx_dim != map.context_dim() || q.ctx.len() != q.keypoints.len() * q.ctx_dim)
    {
        return Err(LocalizeError::Features(format!(
            "{} context values of dimension {} for {} keypoints; the map's context is {}-d",
            q.ctx.len(),
            q.ctx_dim,
            q.keypoints.len(),
            map.context_dim()
        )));
    }
    let (ctx, ctx_dim) = if needs_ctx {
        (&q.ctx[..m * q.ctx_dim], q.ctx_dim)
    } else {
        (&[][..], 0)
    };
    Ok(Side {
        desc: &q.desc[..m * q.desc_dim],
        desc_dim: q.desc_dim,
        ctx,
        ctx_dim,
    })
}

/// What PnP works on: the first `m` keypoints undistorted to pinhole pixels, and the RANSAC
/// settings (the threshold scaled to the image).
fn pnp_inputs(
    map: &dyn LocalizationMap,
    q: &QueryFeatures,
    k: &Intrinsics,
    cfg: &LocalizeConfig,
    m: usize,
) -> Result<(Vec<Point2<f64>>, RansacConfig), LocalizeError> {
    let lens = query_lens(map, cfg, k);
    lens.validate(k)
        .map_err(|e| LocalizeError::Config(format!("query_distortion: {e}")))?;
    let pixels = pinhole_pixels(&lens, k, &q.keypoints[..m]);
    let rcfg = RansacConfig {
        threshold_px: cfg.ransac_threshold_px * image_diagonal(k) / 800.0,
        final_loss_px: Some(cfg.refine_loss_px),
        confidence: cfg.ransac_confidence,
        max_iterations: cfg.ransac_max_iterations,
        min_iterations: RansacConfig::default()
            .min_iterations
            .min(cfg.ransac_max_iterations),
        min_inliers: cfg.min_inliers,
        seed: cfg.seed,
        ..RansacConfig::default()
    };
    Ok((pixels, rcfg))
}

/// `out` with the pose of a RANSAC `outcome` (taken by the corrections of the keyframes whose
/// points carry it, `sets` being the retrieved keyframes' candidates), or failed without one.
fn with_outcome(
    map: &dyn LocalizationMap,
    cfg: &LocalizeConfig,
    sets: &[Arc<Candidates>],
    mut out: Localization,
    outcome: RansacOutcome,
) -> Localization {
    match outcome {
        RansacOutcome::Pose(p) => {
            out.inliers = p.num_inliers;
            out.pose = Some(p.t_world_cam);
            // The pose is where this map's descriptors put the query; the corrections of the
            // keyframes whose points carry it take it to their recorded frame.
            if cfg.keyframe_correction {
                let inliers = out.correspondences.iter().filter(|c| c.inlier);
                let votes = inlier_votes(sets, inliers.map(|c| c.point_id));
                let parts: Vec<(Pose, f64)> = votes
                    .iter()
                    .enumerate()
                    .filter(|(_, &v)| v > 0)
                    .map(|(r, &v)| {
                        let c = map.keyframe(out.retrieved[r].0).correction.copied();
                        (c.unwrap_or_else(Pose::identity), v as f64)
                    })
                    .collect();
                if let Some(c) = blend(&parts) {
                    out.pose = Some(c * p.t_world_cam);
                    out.correction = Some(c);
                }
            }
            out
        }
        RansacOutcome::NoPose { best_inliers, .. } => {
            out.inliers = best_inliers;
            out.fail(format!(
                "RANSAC found {best_inliers} inliers (at least {} needed)",
                cfg.min_inliers
            ))
        }
    }
}

/// RANSAC PnP on `(keypoint, candidate, score)` pairs, with the correspondences it was given
/// (inlier flags set from the pose, if any). `pixels` are the keypoints undistorted.
fn pnp(
    pairs: &[(usize, usize, f32)],
    pixels: &[Point2<f64>],
    q: &QueryFeatures,
    cand: &Candidates,
    k: &Intrinsics,
    rcfg: &RansacConfig,
) -> Result<(Vec<Correspondence>, RansacOutcome), LocalizeError> {
    let image: Vec<Point2<f64>> = pairs.iter().map(|&(i, _, _)| pixels[i]).collect();
    let world: Vec<_> = pairs.iter().map(|&(_, j, _)| cand.points[j]).collect();
    let outcome = estimate_absolute_pose(&image, &world, k, rcfg)?;
    let inliers = outcome.pose().map(|p| p.inliers.as_slice()).unwrap_or(&[]);
    let correspondences = pairs
        .iter()
        .enumerate()
        .map(|(n, &(i, j, score))| Correspondence {
            pixel: q.keypoints[i],
            point_id: cand.ids[j],
            point: cand.points[j].coords.into(),
            score,
            inlier: inliers.get(n).copied().unwrap_or(false),
        })
        .collect();
    Ok((correspondences, outcome))
}

/// Inliers per retrieved keyframe (`sets[r]` is the r-th retrieved keyframe's candidates); a
/// point that several share counts for the first, as in the merged candidates.
fn inlier_votes(sets: &[Arc<Candidates>], ids: impl Iterator<Item = u32>) -> Vec<usize> {
    let mut owner: std::collections::HashMap<u32, usize> = std::collections::HashMap::new();
    for (rank, set) in sets.iter().enumerate() {
        for &id in &set.ids {
            owner.entry(id).or_insert(rank);
        }
    }
    let mut votes = vec![0usize; sets.len()];
    for id in ids {
        if let Some(&rank) = owner.get(&id) {
            votes[rank] += 1;
        }
    }
    votes
}

/// Weighted mean of small rigid motions in the tangent space (rotation vector, translation):
/// corrections are millimetres to centimetres and tenths of a degree, where it is exact enough.
fn blend(parts: &[(Pose, f64)]) -> Option<Pose> {
    let total: f64 = parts.iter().map(|p| p.1).sum();
    if total <= 0.0 || total.is_nan() {
        return None;
    }
    let (mut w, mut t) = (nalgebra::Vector3::zeros(), nalgebra::Vector3::zeros());
    for (c, weight) in parts {
        w += c.rotation.scaled_axis() * (weight / total);
        t += c.translation.vector * (weight / total);
    }
    Some(Pose::from_parts(
        nalgebra::Translation3::from(t),
        nalgebra::UnitQuaternion::from_scaled_axis(w),
    ))
}

/// The pinhole pixels of observed keypoints of a camera `k` with lens `lens`: what PnP and
/// pose verification work on.
fn pinhole_pixels(
    lens: &RadialDistortion,
    k: &Intrinsics,
    keypoints: &[[f32; 2]],
) -> Vec<Point2<f64>> {
    keypoints
        .iter()
        .map(|kp| lens.undistort(k, &Point2::new(kp[0] as f64, kp[1] as f64)))
        .collect()
}

/// Image diagonal in pixels (800 for 640x480, the reference of `ransac_threshold_px`).
fn image_diagonal(k: &Intrinsics) -> f64 {
    (k.width as f64).hypot(k.height as f64)
}

fn finish(mut out: Localization, start: Instant) -> Localization {
    out.total_ms = ms_since(start);
    out
}

#[cfg(test)]
mod correction_tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn inliers_vote_for_the_first_keyframe_holding_their_point_and_corrections_blend() {
        let set = |ids: &[u32]| {
            Arc::new(Candidates {
                ids: ids.to_vec(),
                ..Default::default()
            })
        };
        let sets = [set(&[1, 2, 3]), set(&[3, 4, 5, 6])];
        // Point 3 is in both: it counts for the first; 9 is in neither.
        let votes = inlier_votes(&sets, [1, 3, 4, 5, 6, 9].into_iter());
        assert_eq!(votes, vec![2, 3]);

        let a = Pose::from_parts(
            Translation3::new(0.04, 0.0, 0.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.01, 0.0)),
        );
        let c = blend(&[(a, 1.0), (Pose::identity(), 3.0)]).unwrap();
        assert!((c.translation.vector - Vector3::new(0.01, 0.0, 0.0)).norm() < 1e-12);
        assert!((c.rotation.scaled_axis() - Vector3::new(0.0, 0.0025, 0.0)).norm() < 1e-12);
        assert!(blend(&[]).is_none());
    }
}

#[cfg(test)]
mod search_tests {
    use super::*;

    #[test]
    fn a_rival_submaps_ransac_looks_for_half_the_best_support() {
        let cfg = LocalizeConfig::default();
        assert_eq!(cfg.ransac_confidence, 0.9999);
        // A pose explaining 40 % of its matches: rivals look for 20 % (1147 samples) ...
        assert_eq!(rival_ransac_iterations(&cfg, 0.4), 1147);
        // ... which a rival as well supported finds with room to spare: it needs 140.
        let at_forty = RansacConfig {
            confidence: cfg.ransac_confidence,
            max_iterations: cfg.ransac_max_iterations,
            ..RansacConfig::default()
        };
        assert_eq!(at_forty.iterations_for_inlier_ratio(0.4), 140);
        // A barely supported best pose leaves the rivals the whole budget; a perfect one
        // still leaves them a few samples.
        assert_eq!(
            rival_ransac_iterations(&cfg, 0.01),
            cfg.ransac_max_iterations
        );
        assert!((1..100).contains(&rival_ransac_iterations(&cfg, 1.0)));
    }
}
