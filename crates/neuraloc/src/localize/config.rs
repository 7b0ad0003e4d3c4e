//! Every knob of localization, with the paper's defaults where it gives them, and the ablation
//! variants (paper Fig. 6 (a)/(b) and Table IV #2/#3) as switches over the same pipeline.
//!
//! The paper states the form of the matching score, e_ij = cos(g2D, g3D) + alpha cos(f2D, f3D),
//! the context filter, one retrieved reference image, Hungarian assignment and RANSAC PnP, but
//! no numeric values for alpha, the filter threshold or the RANSAC threshold; the values below
//! are ours and say why.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::config_value::{first_failure, Auto, InvalidValue};

/// How 2D keypoints are paired with candidate 3D points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Matcher {
    /// Maximum-weight bipartite matching on the sparse graph (the paper's Hungarian step).
    Assignment,
    /// Each keypoint takes its best-scoring candidate, no one-to-one constraint.
    NearestNeighbour,
}

/// Where a neural map's candidate points are placed along their keyframe's ray. Maps whose
/// mapping settled the points' depth (`MapHeader::points_placed`: the multi-view refinement,
/// the default since 2026-12-23) use them as stored, whatever this says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum CandidateDepth {
    /// Where the keyframe's own depth measured them (as stored in the map).
    Sensor,
    /// On the surface the field renders along the ray.
    Field,
}

/// A named set of switches: the method and its ablations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// The method: descriptor + context score, context filter, assignment.
    Full,
    /// Paper Fig. 6 (a): learned descriptors matched by nearest neighbour, no context.
    DescriptorsNn,
    /// Descriptors only, but matched by the assignment: with `Full` it isolates what the
    /// context adds to the graph (paper Fig. 6 (b)).
    DescriptorsGraph,
    /// Paper Table IV #2: the context term stays in the score, the filter goes.
    NoContextFilter,
    /// Paper Table IV #3: score and filter as in `Full`, nearest neighbour instead of the
    /// assignment.
    NoGraphMatching,
    /// `Full` without the keyframes' localization corrections (ours, not the paper's).
    NoKeyframeCorrection,
    /// `Full` without the pose-guided re-matching (ours, not the paper's).
    NoGuidedMatching,
}

impl Variant {
    pub const ALL: [Variant; 7] = [
        Variant::Full,
        Variant::DescriptorsNn,
        Variant::DescriptorsGraph,
        Variant::NoContextFilter,
        Variant::NoGraphMatching,
        Variant::NoKeyframeCorrection,
        Variant::NoGuidedMatching,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Variant::Full => "full",
            Variant::DescriptorsNn => "descriptors_nn",
            Variant::DescriptorsGraph => "descriptors_graph",
            Variant::NoContextFilter => "no_context_filter",
            Variant::NoGraphMatching => "no_graph_matching",
            Variant::NoKeyframeCorrection => "no_keyframe_correction",
            Variant::NoGuidedMatching => "no_guided_matching",
        }
    }
}

/// The matching graph e_ij = cos(g2D, g3D) + alpha cos(f2D, f3D).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GraphConfig {
    /// Weight of the context similarity in the score.
    pub alpha: f32,
    /// Pairs whose context cosine is below this are dropped (the context filter).
    pub context_threshold: f32,
    /// Whether the context term is in the score.
    pub use_context: bool,
    /// Whether the context filter is applied.
    pub context_filter: bool,
    /// Candidates kept per keypoint by descriptor similarity before the context term is added.
    pub shortlist: usize,
    /// Edges kept per keypoint in the sparse graph of the assignment.
    pub edges_per_keypoint: usize,
    /// Edges scoring at or below this are left out of the graph.
    pub min_score: f32,
}

impl Default for GraphConfig {
    fn default() -> Self {
        Self {
            // Below 1 because the context feature is smooth (DeepLab at stride 16): it
            // separates regions, not neighbouring keypoints, so it should reorder candidates
            // only where descriptors are close.
            alpha: 0.5,
            // DeepLab context cosines between unrelated regions sit well below 0.5, within one
            // object above 0.8.
            context_threshold: 0.5,
            use_context: true,
            context_filter: true,
            // The dense m x n context product would dominate the query time (256-d against
            // 64-d descriptors); a pair outside a keypoint's descriptor top list cannot win
            // once the context term (at most `alpha`) is added unless descriptors are nearly
            // tied, and ties are inside the list.
            shortlist: 16,
            edges_per_keypoint: 5,
            min_score: 0.0,
        }
    }
}

/// Localizing a query (`localize`, `evaluate`, `serve`, the library's Localizer).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LocalizeConfig {
    /// Reference keyframes retrieved by the global descriptor; their candidates are merged.
    pub top_k: usize,
    /// Query keypoints kept (highest scores first).
    pub max_keypoints: usize,
    /// The matching graph e_ij = cos(g2D, g3D) + alpha cos(f2D, f3D).
    pub graph: GraphConfig,
    /// "assignment" (maximum-weight matching) or "nearest_neighbour".
    pub matcher: Matcher,
    /// RANSAC inlier threshold on the reprojection error, in pixels of a 640x480 image (scaled
    /// with the query's diagonal).
    pub ransac_threshold_px: f64,
    /// Scale of the robust (Cauchy) loss of the pose's final refinement on its inliers, in
    /// pixels of the query image (not scaled with its size: it stands for the keypoints'
    /// localization noise, about a pixel at the resolution they are detected at); never looser
    /// than RANSAC's local optimisation (half the inlier threshold).
    pub refine_loss_px: f64,
    /// RANSAC stops once it is this sure to have drawn an all-inlier sample.
    pub ransac_confidence: f64,
    /// Upper bound of RANSAC iterations.
    pub ransac_max_iterations: usize,
    /// Fewer inliers than this is a failure, not a pose.
    pub min_inliers: usize,
    /// A candidate point is visible from the reference camera when its depth is within this
    /// fraction of the rendered depth.
    pub visibility_rel_tol: f64,
    /// Where a neural map's candidate points are: "sensor" (lifted with their keyframe's own
    /// depth, as stored) or "field" (moved along the keyframe's ray to the surface the field
    /// renders there, the consensus of every mapping view). Maps whose points mapping placed
    /// (mapping.triangulate_points) take them as stored.
    pub candidate_depth: CandidateDepth,
    /// Seed of RANSAC's sampling.
    pub seed: u64,
    /// Resolution factor of the query image given to the context network (1 = full).
    pub context_scale: f32,
    /// Radial distortion [k1, k2] of the query camera. "auto": the map's colour distortion for
    /// queries with the mapping camera's intrinsics, none (a pinhole camera) for any other
    /// camera.
    pub query_distortion: Auto<[f64; 2]>,
    /// Whether the retrieved keyframes' localization corrections (measured at mapping,
    /// mapping.keyframe_corrections), weighted by their share of the inliers, are applied to
    /// the pose.
    pub keyframe_correction: bool,
    /// Memory budget of the rendered candidates kept per keyframe, in MiB; the least recently
    /// used keyframes are dropped beyond it (about 1.3 kB per candidate point).
    pub candidate_cache_mib: f64,
    /// Whether, once RANSAC has a pose, the keypoints are matched again among the candidates
    /// it projects within the inlier radius, and the pose estimated again from those matches
    /// (kept when it has more inliers).
    pub guided_matching: bool,
    /// Render the keyframes' candidates when the map is opened (as many as the budget holds):
    /// a flat latency for a longer start.
    pub preload_candidates: bool,
    /// Maps of several submaps: the most submaps a query is localized in (the best-retrieved
    /// first; see `submap_confident_inliers`). Among poses from several submaps, the one whose
    /// submap best explains the query's keypoints wins (descriptors the field renders along
    /// their rays, against the query's).
    pub submaps_tried: usize,
    /// Maps of several submaps: when none of the first `submaps_tried` submaps gave a confident
    /// pose, the search goes on down the retrieval ranking, one submap after another, until one
    /// does or this many were tried in all (a value below `submaps_tried` adds none).
    pub submaps_tried_when_weak: usize,
    /// Maps of several submaps: a pose whose first PnP (on the matcher's matches, before the
    /// pose-guided re-matching) has at least this many inliers ends the search across
    /// submaps (if they are also at least `submap_confident_inlier_ratio` of its matches),
    /// unless the next submap retrieves within `submap_retrieval_margin`.
    pub submap_confident_inliers: usize,
    /// Maps of several submaps: the share of the matcher's matches that a pose's first PnP
    /// must explain, besides `submap_confident_inliers`, to end the search across submaps.
    /// A look-alike room can give a pose that many of its points agree on, while the rest of
    /// the query's matches disagree.
    pub submap_confident_inlier_ratio: f64,
    /// Maps of several submaps: the next submap is also tried, whatever the pose, when its best
    /// keyframe's retrieval cosine is within this fraction of the best one's below it
    /// (near-duplicate places, which retrieval cannot tell apart).
    pub submap_retrieval_margin: f32,
    /// Memory budget of the submaps (fields and surface points) held at once, in MiB; beyond
    /// it the least recently used are dropped and read back from the memory-mapped map file
    /// when a query reaches them again.
    pub submap_cache_mib: f64,
}

impl Default for LocalizeConfig {
    fn default() -> Self {
        Self {
            // The paper uses one reference image found by NetVLAD; our global descriptors
            // (VLAD over the local descriptors, or GeM of the context map) rank the right
            // keyframe first less often (VLAD: for about half of the redkitchen queries), and
            // merging three costs little (candidates are cached): on the synthetic end-to-end
            // test one reference localized 2 of 8 queries, three localized all.
            top_k: 3,
            max_keypoints: 2048,
            graph: GraphConfig::default(),
            matcher: Matcher::Assignment,
            // Rendered descriptors put matches within a few pixels; 6 px at 640x480 keeps the
            // good ones under viewpoint change and the final robust refinement tightens the
            // pose. Scaled with the image diagonal: a fixed pixel count would be far looser,
            // in angle, on a small image and let random matches form a consensus.
            ransac_threshold_px: 6.0,
            // The inliers within 6 px include matches to a neighbouring point a few pixels off
            // (at the SfM truth of the redkitchen dev split, half the inliers are more than 3 px
            // off); a scale near the keypoints' own noise lets the pose follow the exact ones:
            // same map, 3 px (half the threshold, the local optimisation's) -> 1.5 px gives
            // 0.56 -> 0.54 cm, 0.179 -> 0.168 deg, recall (1 cm, 1 deg) 80.0 -> 82.8 %.
            refine_loss_px: 1.5,
            ransac_confidence: 0.9999,
            ransac_max_iterations: 10_000,
            min_inliers: 12,
            // The occlusion test: a candidate is visible from the reference camera when its
            // depth is within 5 % of the depth rendered there.
            visibility_rel_tol: 0.05,
            // The field fuses every mapping view's depth; one keyframe's depth is one noisy
            // view: redkitchen dev split under the SfM truth, 0.64 -> 0.57 cm, recall
            // (1 cm, 1 deg) 77.8 -> 80.0 % on the same map.
            candidate_depth: CandidateDepth::Field,
            seed: 0,
            // The context is smooth at stride 16, so half resolution keeps it and quarters its
            // cost.
            context_scale: 0.5,
            query_distortion: Auto::Auto,
            keyframe_correction: true,
            // A keyframe takes about 1.3 kB per candidate point (64-d descriptor and 256-d
            // context in f32).
            candidate_cache_mib: (super::candidates::DEFAULT_CACHE_BYTES >> 20) as f64,
            preload_candidates: false,
            // After the first pose, matching among the few candidates it projects near each
            // keypoint recovers correct matches that a look-alike elsewhere won in the graph:
            // redkitchen dev split under the SfM truth, recall (1 cm, 1 deg) 73.8 -> 77.8 %
            // (explicit baseline 84.6 -> 86.4 %), medians within 0.01 cm.
            guided_matching: true,
            // A query retrieved into the wrong room is usually rescued by the runner-up. With
            // the poses verified, a third candidate helps too, and it is tried only when the
            // poses so far are weak or it retrieves as well: on the 12-room synthetic building,
            // 2 -> 3 gave (5 cm, 5 deg) 89.3 -> 90.3 % and wrong submaps 3.9 -> 2.0 %.
            submaps_tried: 3,
            // A query whose best-retrieved submaps all give weak poses is usually in none of
            // them: on the 12-room synthetic building (seed 7, 14 submaps) 4 of 103 queries
            // were weak in their first three, and one of them was in the submap retrieval ranked
            // seventh. Going on through all 14 put it right (wrong submaps 2 -> 1 of 103,
            // (5 cm, 5 deg) 98.1 -> 99.0 %) at about 1 s for those 4 queries, the median and
            // p95 unchanged. The cap bounds a hard query's cost in a larger building.
            submaps_tried_when_weak: 16,
            // Four times the failure bound: a pose that many points agree on is not chance.
            submap_confident_inliers: 48,
            // A look-alike room's pose can have many inliers and still explain few of the
            // query's matches: on the 12-room synthetic building the twin room's pose of one
            // query had 61 (above the 48) of 1,436 matches, 4 %, where right poses explained
            // 6-47 %. With a tenth, the wrong submaps fell from 2 to 1 of 103 (seed 7) and from
            // 6 to 5 (seed 8), 6 and 7 more queries trying a second submap; with a fifth, 4 of
            // 103 on seed 8 but over half the queries try several submaps (median latency
            // about 3x).
            submap_confident_inlier_ratio: 0.1,
            // Look-alike rooms retrieve alike: on the 12-room synthetic building, the right
            // room's best keyframe scored at least 0.75 of the wrong twin's for every query
            // that went to the twin. A third of the queries try a second submap at this margin.
            submap_retrieval_margin: 0.25,
            // A room's field at the default map budget takes about 16 MB as f32 in memory:
            // this holds a floor of dozens of rooms.
            submap_cache_mib: (super::candidates::DEFAULT_SUBMAP_CACHE_BYTES >> 20) as f64,
        }
    }
}

impl LocalizeConfig {
    /// The configuration with a variant's switches applied: `Full` is the configuration as it
    /// is, and each ablation changes only what it names (the rest stays as configured).
    pub fn with_variant(mut self, v: Variant) -> Self {
        let g = &mut self.graph;
        match v {
            Variant::Full => {}
            Variant::DescriptorsNn | Variant::DescriptorsGraph => {
                g.use_context = false;
                g.context_filter = false;
                self.matcher = if v == Variant::DescriptorsNn {
                    Matcher::NearestNeighbour
                } else {
                    Matcher::Assignment
                };
            }
            Variant::NoContextFilter => g.context_filter = false,
            Variant::NoGraphMatching => self.matcher = Matcher::NearestNeighbour,
            Variant::NoKeyframeCorrection => self.keyframe_correction = false,
            Variant::NoGuidedMatching => self.guided_matching = false,
        }
        self
    }

    /// The candidate-selection settings these knobs give.
    pub fn candidate_settings(&self) -> super::candidates::CandidateSettings {
        super::candidates::CandidateSettings {
            visibility_rel_tol: self.visibility_rel_tol,
            field_depth: self.candidate_depth == CandidateDepth::Field,
            cache_bytes: (self.candidate_cache_mib * (1u64 << 20) as f64) as usize,
            submap_cache_bytes: (self.submap_cache_mib * (1u64 << 20) as f64) as usize,
            ..Default::default()
        }
    }

    /// Checks every value; the error names the key within `[localize]`.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        let g = &self.graph;
        first_failure(&[
            (
                self.candidate_cache_mib.is_finite() && self.candidate_cache_mib >= 0.0,
                "candidate_cache_mib",
                "must be a finite number of MiB, 0 or more",
            ),
            (
                self.submap_cache_mib.is_finite() && self.submap_cache_mib >= 0.0,
                "submap_cache_mib",
                "must be a finite number of MiB, 0 or more",
            ),
            (
                self.submaps_tried >= 1,
                "submaps_tried",
                "must be at least 1",
            ),
            (
                (0.0..=1.0).contains(&self.submap_confident_inlier_ratio),
                "submap_confident_inlier_ratio",
                "must be a share of the matches, from 0 to 1",
            ),
            (
                (0.0..=1.0).contains(&self.submap_retrieval_margin),
                "submap_retrieval_margin",
                "must be a fraction of the best cosine, from 0 to 1",
            ),
            (
                self.context_scale > 0.05 && self.context_scale <= 1.0,
                "context_scale",
                "must be in (0.05, 1]",
            ),
            (
                self.query_distortion
                    .get()
                    .is_none_or(|d| d.iter().all(|v| v.is_finite())),
                "query_distortion",
                "must be \"auto\" or two finite numbers [k1, k2]",
            ),
            (self.top_k >= 1, "top_k", "must be at least 1"),
            (
                self.max_keypoints >= 4,
                "max_keypoints",
                "must be at least 4",
            ),
            (
                g.alpha.is_finite() && g.alpha >= 0.0,
                "graph.alpha",
                "must be finite and >= 0",
            ),
            (
                g.context_threshold.is_finite() && (-1.0..=1.0).contains(&g.context_threshold),
                "graph.context_threshold",
                "must be a cosine in [-1, 1]",
            ),
            (
                g.shortlist >= 1 && g.edges_per_keypoint >= 1,
                "graph.shortlist",
                "graph.shortlist and graph.edges_per_keypoint must be at least 1",
            ),
            (
                self.ransac_threshold_px.is_finite() && self.ransac_threshold_px > 0.0,
                "ransac_threshold_px",
                "must be positive",
            ),
            (
                self.refine_loss_px.is_finite() && self.refine_loss_px > 0.0,
                "refine_loss_px",
                "must be positive",
            ),
            (
                self.ransac_confidence > 0.0 && self.ransac_confidence < 1.0,
                "ransac_confidence",
                "must be in (0, 1)",
            ),
            (self.min_inliers >= 4, "min_inliers", "must be at least 4"),
            (
                self.visibility_rel_tol > 0.0,
                "visibility_rel_tol",
                "must be positive",
            ),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn variants_switch_what_they_say() {
        let c = LocalizeConfig::default().with_variant(Variant::DescriptorsNn);
        assert!(!c.graph.use_context && !c.graph.context_filter);
        assert_eq!(c.matcher, Matcher::NearestNeighbour);
        assert!(c.keyframe_correction && c.guided_matching);
        let c = LocalizeConfig::default().with_variant(Variant::NoKeyframeCorrection);
        assert!(c.graph.use_context && c.graph.context_filter && !c.keyframe_correction);
        let c = LocalizeConfig::default().with_variant(Variant::NoGuidedMatching);
        assert!(c.keyframe_correction && !c.guided_matching);
        let c = LocalizeConfig::default().with_variant(Variant::Full);
        assert_eq!(c, LocalizeConfig::default());
        // Full is the configuration as given, not the paper's switches forced back on.
        let nn = LocalizeConfig {
            matcher: Matcher::NearestNeighbour,
            keyframe_correction: false,
            ..LocalizeConfig::default()
        };
        assert_eq!(nn.clone().with_variant(Variant::Full), nn);
        assert!(
            !nn.with_variant(Variant::NoContextFilter)
                .keyframe_correction
        );
        let names: std::collections::HashSet<_> = Variant::ALL.iter().map(|v| v.name()).collect();
        assert_eq!(names.len(), Variant::ALL.len());
    }

    #[test]
    fn validation_names_the_knob_and_partial_toml_takes_defaults() {
        assert!(LocalizeConfig::default().validate().is_ok());
        let mut c = LocalizeConfig::default();
        c.graph.alpha = f32::NAN;
        assert_eq!(c.validate().unwrap_err().key, "graph.alpha");
        // The near-duplicate margin is a fraction of the best cosine.
        for bad in [-0.1, 1.5, f32::NAN] {
            let c = LocalizeConfig {
                submap_retrieval_margin: bad,
                ..LocalizeConfig::default()
            };
            assert_eq!(c.validate().unwrap_err().key, "submap_retrieval_margin");
        }
        let c: LocalizeConfig = toml::from_str("top_k = 5\n[graph]\nalpha = 0.25\n").unwrap();
        assert_eq!(c.top_k, 5);
        assert_eq!(c.graph.alpha, 0.25);
        assert_eq!(
            c.graph.context_threshold,
            GraphConfig::default().context_threshold
        );
    }
}
