//! The `[mapping]` section ([`MappingConfig`]) and one mapping run ([`MappingJob`]): the
//! configuration sections mapping reads, with what the caller decides per run (the resolved
//! folders, the explicit baseline, resuming, the no-KL ablation map).
//!
//! Everything that depends on the scene (bounds, depth range, truncation, hash-table sizes,
//! ray density) is derived from the data; this section holds the inputs of those rules.

use std::path::PathBuf;

use neuraloc_geometry::RadialDistortion;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::features::{FeatureConfig, RetrievalOptions};
use super::rays::RayOptions;
use super::training::TrainingConfig;
use crate::config_value::{first_failure, Auto, InvalidValue};
use crate::localize::LocalizeConfig;
use crate::map::RetrievalKind;

/// Building the map (`neuraloc map`, `demo`). Scene bounds, depth range and truncation always
/// come from the data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct MappingConfig {
    /// Seed of the field's initialisation and of the training samples.
    pub seed: u64,
    /// Training iterations; "auto": the trainer's default (10,000).
    pub iterations: Auto<u64>,
    /// Iterations between training checkpoints (`<map>.ckpt`, from which an interrupted run
    /// resumes).
    pub checkpoint_every: u64,
    /// Surface points kept per keyframe (its best-scoring lifted keypoints, spread over the
    /// image); "auto": what the map budget leaves after the field and keyframes, at most 4096.
    pub points_per_keyframe: Auto<usize>,
    /// A keypoint whose 3x3 depth spread exceeds this fraction of its depth sits on a depth
    /// edge and is not lifted.
    pub max_relative_depth_step: f32,
    /// Byte budget of the map file: the hash tables are sized from it and the scene bounds.
    pub map_budget_bytes: usize,
    /// Every n-th depth pixel in both directions becomes a training ray; "auto": about 160
    /// rays per image row.
    pub ray_pixel_stride: Auto<u32>,
    /// Training rays on this coarser grid also carry the context target; "auto": twice
    /// ray_pixel_stride.
    pub ray_context_stride: Auto<u32>,
    /// Global descriptor of the keyframes, which queries are retrieved with: "vlad" (over the
    /// local descriptors, codebook learnt on the mapping frames and stored in the map) or
    /// "gem" (of the context map).
    pub retrieval: RetrievalKind,
    /// Centres of the VLAD codebook; a keyframe descriptor has this many times the local
    /// descriptor's dimension (f16 in the map).
    pub vlad_clusters: usize,
    /// Radial distortion [k1, k2] of the colour camera. "auto": k1 estimated from the mapping
    /// frames' poses and depth (keypoints of frame pairs lifted and reprojected), kept only
    /// when it explains their matches clearly and consistently better than a pinhole camera;
    /// [0.0, 0.0]: a pinhole camera. Queries with the mapping camera's intrinsics are
    /// undistorted with it.
    pub colour_distortion: Auto<[f64; 2]>,
    /// Neural maps: after training, localize every keyframe's own image (with the `[localize]`
    /// settings) and store the rigid correction from that pose to its recorded one;
    /// localization applies the retrieved keyframes' corrections, weighted by their share of
    /// the inliers (localize.keyframe_correction). It aligns the estimate with the recorded
    /// poses near the keyframe where the field's consensus of all views departs from them.
    pub keyframe_corrections: bool,
    /// Neural maps: the largest side of a submap, in metres (a building is split into submaps
    /// of its rooms and corridor parts, each with a field of its own; see
    /// `mapping::partition`); "auto": four times the frames' median depth, at least 8 m, so
    /// that a room stays one submap. A smaller value splits a room.
    pub submap_extent_m: Auto<f64>,
    /// Refine each lifted keypoint's depth along its ray with its observations in the other
    /// mapping frames (epipolar search by descriptor, the sensor's depth as a prior; see
    /// `mapping::triangulate`), so that the map's points sit where the posed colour images
    /// put them rather than where the depth camera's model did.
    pub triangulate_points: bool,
}

impl Default for MappingConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            iterations: Auto::Auto,
            checkpoint_every: 1000,
            points_per_keyframe: Auto::Auto,
            max_relative_depth_step: 0.05,
            map_budget_bytes: 8_000_000,
            ray_pixel_stride: Auto::Auto,
            ray_context_stride: Auto::Auto,
            retrieval: RetrievalKind::Vlad,
            // 64 centres of 64-d XFeat descriptors give 4096-d keyframe descriptors (8 KB each
            // in f16).
            vlad_clusters: 64,
            colour_distortion: Auto::Auto,
            keyframe_corrections: true,
            submap_extent_m: Auto::Auto,
            triangulate_points: true,
        }
    }
}

impl MappingConfig {
    /// Checks every value; the error names the key within `[mapping]`.
    pub fn validate(&self) -> Result<(), InvalidValue> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        first_failure(&[
            (
                self.iterations != Auto::Value(0),
                "iterations",
                "must be at least 1 (or \"auto\")",
            ),
            (
                self.submap_extent_m
                    .get()
                    .is_none_or(|e| e.is_finite() && e >= 0.5),
                "submap_extent_m",
                "must be \"auto\" or at least 0.5 (metres)",
            ),
            (
                self.checkpoint_every >= 1,
                "checkpoint_every",
                "must be at least 1",
            ),
            (
                (2..=1024).contains(&self.vlad_clusters),
                "vlad_clusters",
                "must be from 2 to 1024",
            ),
            (
                self.colour_distortion
                    .get()
                    .is_none_or(|d| d.iter().all(|v| v.is_finite())),
                "colour_distortion",
                "must be \"auto\" or two finite numbers [k1, k2]",
            ),
            (
                self.points_per_keyframe != Auto::Value(0),
                "points_per_keyframe",
                "must be at least 1 (or \"auto\")",
            ),
            (
                positive(self.max_relative_depth_step as f64),
                "max_relative_depth_step",
                "must be a positive fraction",
            ),
            (
                self.map_budget_bytes >= 64 << 10,
                "map_budget_bytes",
                "must be at least 65536 bytes",
            ),
            (
                self.ray_pixel_stride != Auto::Value(0),
                "ray_pixel_stride",
                "must be at least 1",
            ),
            (
                match (self.ray_pixel_stride, self.ray_context_stride) {
                    (Auto::Value(p), Auto::Value(c)) => c >= p && c % p == 0,
                    (_, Auto::Value(c)) => c >= 1,
                    _ => true,
                },
                "ray_context_stride",
                "must be a positive multiple of ray_pixel_stride",
            ),
        ])
    }

    /// The ray density for depth images `width` pixels wide: the configured strides, or
    /// [`RayOptions::for_width`] where both are "auto".
    pub fn rays(&self, width: u32) -> RayOptions {
        match (self.ray_pixel_stride, self.ray_context_stride) {
            (Auto::Auto, Auto::Auto) => RayOptions::for_width(width),
            (p, c) => {
                let p = p.get().unwrap_or(1);
                RayOptions {
                    pixel_stride: p,
                    context_stride: c.get().unwrap_or(2 * p),
                }
            }
        }
    }

    /// The colour camera's distortion when it is given (`None`: estimate it).
    pub fn given_colour_distortion(&self) -> Option<RadialDistortion> {
        self.colour_distortion
            .get()
            .map(|[k1, k2]| RadialDistortion::new(k1, k2))
    }

    /// How the keyframes' global descriptors are computed.
    pub fn retrieval_options(&self) -> RetrievalOptions {
        RetrievalOptions::new(self.retrieval, self.vlad_clusters)
    }
}

/// One mapping run: the configuration sections mapping reads and the run's own choices.
/// Serialized into the map's header and its sidecar report as the record of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MappingJob {
    pub features: FeatureConfig,
    pub mapping: MappingConfig,
    pub train: TrainingConfig,
    /// What the keyframe corrections localize with (`mapping.keyframe_corrections`).
    pub localize: LocalizeConfig,
    /// The weights folder, resolved.
    pub models_dir: PathBuf,
    /// The feature cache folder, resolved.
    pub cache_dir: PathBuf,
    /// Build the explicit baseline instead of the neural map.
    pub explicit: bool,
    /// Continue from the checkpoint of an interrupted run.
    pub resume: bool,
    /// Train without the similarity-alignment loss L_kl (its weight set to 0): the map of the
    /// paper's ablation (c) baseline.
    pub no_kl: bool,
}

impl MappingJob {
    /// A neural-map run with the default configuration.
    pub fn new(models_dir: PathBuf, cache_dir: PathBuf) -> Self {
        Self {
            features: FeatureConfig::default(),
            mapping: MappingConfig::default(),
            train: TrainingConfig::default(),
            localize: LocalizeConfig::default(),
            models_dir,
            cache_dir,
            explicit: false,
            resume: false,
            no_kl: false,
        }
    }
}
