//! How well a neural map reproduces what the sensors saw from viewpoints it was not trained on:
//! at every query frame of a split, the depth rendered along the depth camera's rays against
//! the measured depth, and the descriptor and context features rendered along the colour
//! camera's rays through the query's keypoints against the 2D ones (cosine). These are the
//! quantities localization relies on: candidate visibility uses rendered depth, and matching
//! compares rendered descriptors with 2D ones. The features are rendered in the band around
//! each keypoint's measured distance, as localization renders a candidate around its point's
//! own distance (and training a keypoint ray around its depth), so that a depth error of the
//! field does not show up twice; keypoints without a reliable depth are left out.

use nalgebra::Point2;
use neuraloc_data::{DataError, Dataset, Frame};
use neuraloc_field::field::{FieldError, NeuralField, RenderOptions};
use rayon::prelude::*;
use serde::Serialize;

use crate::geometry::metrics::nearest_rank;
use crate::geometry::{Pose, RadialDistortion};
use crate::localize::{LocalizeError, QueryFeaturizer};
use crate::map::{MapFileError, NeuralMap};
use crate::mapping::registered::RegisteredDepth;
use crate::mapping::surface::lift_keypoint;
use std::path::Path;

/// What is sampled per frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldCheckOptions {
    /// Every `depth_stride`-th depth pixel, in both directions, is a depth ray.
    pub depth_stride: u32,
    /// The colour camera's distortion (the map's): keypoint rays go through the undistorted
    /// keypoints.
    pub colour_distortion: RadialDistortion,
    /// A keypoint's depth is taken only where neighbouring depth pixels differ by less than
    /// this fraction (mapping's `max_relative_depth_step`: not across an occlusion edge).
    pub max_relative_depth_step: f32,
}

impl Default for FieldCheckOptions {
    fn default() -> Self {
        Self {
            depth_stride: 8,
            colour_distortion: RadialDistortion::NONE,
            max_relative_depth_step: 0.05,
        }
    }
}

/// Why a check could not run.
#[derive(Debug, thiserror::Error)]
pub enum FieldCheckError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("frame {frame:?}: {source}")]
    Features {
        frame: String,
        #[source]
        source: LocalizeError,
    },
    #[error("frame {frame:?}: rendering: {source}")]
    Render {
        frame: String,
        #[source]
        source: FieldError,
    },
}

/// One frame's figures.
#[derive(Debug, Clone, Serialize)]
pub struct FrameFieldCheck {
    pub name: String,
    /// Depth rays with a measured depth, and how many of them found a surface.
    pub depth_rays: usize,
    pub depth_hits: usize,
    /// Median |rendered - measured| z-depth over the hits, metres (NaN without hits).
    pub depth_median_error_m: f64,
    /// Keypoints with a reliable measured depth (where the features are rendered).
    pub keypoints: usize,
    pub descriptor_cosine_mean: f64,
    /// NaN when the map has no context branch.
    pub context_cosine_mean: f64,
}

/// The figures over every query frame.
#[derive(Debug, Clone, Serialize)]
pub struct FieldCheckReport {
    pub frames: usize,
    /// Over all depth rays of all frames pooled.
    pub depth_median_error_cm: f64,
    /// Median of rendered - measured z-depth (signed): negative when the field's surface sits
    /// in front of the measured one. A bias here shifts every rendered feature along its ray.
    pub depth_median_signed_error_cm: f64,
    pub depth_p90_error_cm: f64,
    pub depth_within_2cm: f64,
    pub depth_hit_fraction: f64,
    /// Over all keypoints of all frames pooled.
    pub descriptor_cosine_mean: f64,
    pub context_cosine_mean: f64,
    pub per_frame: Vec<FrameFieldCheck>,
}

/// Per-frame raw values, pooled by [`check_field`].
struct FrameSamples {
    summary: FrameFieldCheck,
    /// Signed, rendered - measured; `pool` sorts them by value, so the absolute errors are
    /// taken before pooling.
    depth_errors: Vec<f64>,
    depth_abs_errors: Vec<f64>,
    desc_cos: Vec<f64>,
    ctx_cos: Vec<f64>,
}

/// The fields of a neural map's submaps, and which one renders a camera: the field of the
/// submap whose keyframe is nearest to it (a building's rooms each have their own field).
pub struct MapFields {
    fields: Vec<NeuralField>,
    /// Each keyframe's camera centre and submap.
    keyframes: Vec<(nalgebra::Point3<f64>, usize)>,
}

impl MapFields {
    /// Every submap's field of `map`; `path` names it in errors.
    pub fn of(map: &NeuralMap, path: &Path) -> Result<Self, MapFileError> {
        let fields = map
            .submaps
            .iter()
            .map(|s| s.field(path))
            .collect::<Result<Vec<_>, _>>()?;
        let keyframes = (0..map.keyframes.len())
            .map(|i| {
                let c = map.keyframes[i].pose.translation.vector;
                (c.into(), map.submap_of(i).unwrap_or(0))
            })
            .collect();
        Ok(Self { fields, keyframes })
    }

    /// One field for every camera.
    pub fn single(field: NeuralField) -> Self {
        Self {
            fields: vec![field],
            keyframes: Vec::new(),
        }
    }

    /// The field that renders a camera at `t_world_cam`.
    pub fn for_camera(&self, t_world_cam: &Pose) -> &NeuralField {
        let c: nalgebra::Point3<f64> = t_world_cam.translation.vector.into();
        let nearest = self
            .keyframes
            .iter()
            .min_by(|a, b| (a.0 - c).norm().total_cmp(&(b.0 - c).norm()))
            .map_or(0, |k| k.1);
        &self.fields[nearest.min(self.fields.len() - 1)]
    }
}

/// Renders the map's fields at every query frame of `dataset` (see the module doc). `on_frame`
/// is called once per finished frame.
pub fn check_field(
    fields: &MapFields,
    featurizer: &dyn QueryFeaturizer,
    dataset: &dyn Dataset,
    opts: &FieldCheckOptions,
    on_frame: &(dyn Fn() + Sync),
) -> Result<FieldCheckReport, FieldCheckError> {
    // Frames one at a time, the field's rendering parallel inside: the featurizer and the
    // renderer are both multi-threaded, and a frame's rays fill both cores.
    let samples = dataset
        .query()
        .iter()
        .map(|info| {
            let frame = dataset.load(info)?;
            let field = fields.for_camera(&frame.info.pose);
            let s = check_frame(field, featurizer, &frame, opts)?;
            on_frame();
            Ok(s)
        })
        .collect::<Result<Vec<_>, FieldCheckError>>()?;
    let pool = |f: fn(&FrameSamples) -> &Vec<f64>| -> Vec<f64> {
        let mut v: Vec<f64> = samples.iter().flat_map(|s| f(s).iter().copied()).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let depth = pool(|s| &s.depth_abs_errors);
    let signed = pool(|s| &s.depth_errors);
    let desc = pool(|s| &s.desc_cos);
    let ctx = pool(|s| &s.ctx_cos);
    let rays: usize = samples.iter().map(|s| s.summary.depth_rays).sum();
    Ok(FieldCheckReport {
        frames: samples.len(),
        depth_median_error_cm: 100.0 * nearest_rank(&depth, 0.5),
        depth_median_signed_error_cm: 100.0 * nearest_rank(&signed, 0.5),
        depth_p90_error_cm: 100.0 * nearest_rank(&depth, 0.9),
        depth_within_2cm: fraction(&depth, |e| e <= 0.02),
        depth_hit_fraction: if rays == 0 {
            0.0
        } else {
            depth.len() as f64 / rays as f64
        },
        descriptor_cosine_mean: mean(&desc),
        context_cosine_mean: mean(&ctx),
        per_frame: samples.into_iter().map(|s| s.summary).collect(),
    })
}

fn check_frame(
    field: &NeuralField,
    featurizer: &dyn QueryFeaturizer,
    frame: &Frame,
    opts: &FieldCheckOptions,
) -> Result<FrameSamples, FieldCheckError> {
    let info = &frame.info;
    let render_err = |source| FieldCheckError::Render {
        frame: info.name.clone(),
        source,
    };
    let b = field.bounds();
    let diagonal = (0..3)
        .map(|a| (b.max[a] - b.min[a]).powi(2))
        .sum::<f32>()
        .sqrt();
    let base = RenderOptions::for_field(field, 0.05, diagonal.max(0.1));

    // Depth: rays of the depth camera through a pixel grid, compared in z.
    let kd = info.k_depth;
    let pose_depth = info.pose_depth();
    let origin = pose_depth.translation.vector.cast::<f32>();
    let stride = opts.depth_stride.max(1) as usize;
    let mut dirs = Vec::new();
    let mut measured = Vec::new();
    let mut z_per_metre = Vec::new();
    for v in (0..kd.height as usize).step_by(stride) {
        for u in (0..kd.width as usize).step_by(stride) {
            let z = frame.depth[v * kd.width as usize + u];
            if !(z > 0.0 && z.is_finite()) {
                continue;
            }
            let d_cam = kd
                .ray_direction(&Point2::new(u as f64, v as f64))
                .normalize();
            let d = (pose_depth.rotation * d_cam).cast::<f32>();
            dirs.push([d.x, d.y, d.z]);
            measured.push(z as f64);
            z_per_metre.push(d_cam.z);
        }
    }
    let depth_opts = RenderOptions {
        colour: false,
        descriptor: false,
        context: false,
        ..base
    };
    let origins = vec![[origin.x, origin.y, origin.z]; dirs.len()];
    let rendered = field
        .render_rays(&origins, &dirs, &depth_opts)
        .map_err(render_err)?;
    let depth_errors: Vec<f64> = (0..dirs.len())
        .filter(|&i| rendered.hit[i])
        .map(|i| rendered.depth[i] as f64 * z_per_metre[i] - measured[i])
        .collect();
    let mut depth_abs_errors: Vec<f64> = depth_errors.iter().map(|e| e.abs()).collect();

    // Descriptors and context: the query's own keypoints, along the colour camera's rays.
    let features = featurizer
        .featurize(&frame.colour, &info.k_colour, field.config().ctx_dim > 0)
        .map_err(|source| FieldCheckError::Features {
            frame: info.name.clone(),
            source,
        })?;
    let registered = RegisteredDepth::from_frame(frame);
    let centre = info.pose.translation.vector;
    let (mut kp_dirs, mut kp_distances, mut kp_index) = (Vec::new(), Vec::new(), Vec::new());
    for (i, kp) in features.keypoints.iter().enumerate() {
        let Some((_, world)) = lift_keypoint(
            &info.k_colour,
            &info.pose,
            &registered,
            &opts.colour_distortion,
            *kp,
            opts.max_relative_depth_step,
        ) else {
            continue;
        };
        let ray = world.coords - centre;
        let distance = ray.norm();
        let d = (ray / distance).cast::<f32>();
        kp_dirs.push([d.x, d.y, d.z]);
        kp_distances.push(distance as f32);
        kp_index.push(i);
    }
    let render_desc = features.desc_dim > 0;
    let render_ctx = features.ctx_dim > 0 && field.config().ctx_dim > 0;
    let c = centre.cast::<f32>();
    let kp_origins = vec![[c.x, c.y, c.z]; kp_dirs.len()];
    let (sem_desc, sem_ctx) = field
        .render_semantics_at(
            &kp_origins,
            &kp_dirs,
            &kp_distances,
            base.fine_samples,
            base.fine_half_width,
        )
        .map_err(render_err)?;
    let dd = features.desc_dim;
    let cd = features.ctx_dim;
    // Cosine between each lifted keypoint's 2D row and its rendered row, for one feature.
    let cosines = |rendered: bool, two_d: &[f32], three_d: &[f32], dim: usize| -> Vec<f64> {
        if !rendered {
            return Vec::new();
        }
        kp_index
            .par_iter()
            .enumerate()
            .map(|(row, &i)| {
                cosine(
                    &two_d[i * dim..(i + 1) * dim],
                    &three_d[row * dim..(row + 1) * dim],
                )
            })
            .collect()
    };
    let desc_cos = cosines(render_desc, &features.desc, &sem_desc, dd);
    let ctx_cos = cosines(render_ctx, &features.ctx, &sem_ctx, cd);
    let summary = FrameFieldCheck {
        name: info.name.clone(),
        depth_rays: dirs.len(),
        depth_hits: depth_errors.len(),
        depth_median_error_m: {
            depth_abs_errors.sort_by(f64::total_cmp);
            nearest_rank(&depth_abs_errors, 0.5)
        },
        keypoints: kp_index.len(),
        descriptor_cosine_mean: mean(&desc_cos),
        context_cosine_mean: mean(&ctx_cos),
    };
    Ok(FrameSamples {
        summary,
        depth_errors,
        depth_abs_errors,
        desc_cos,
        ctx_cos,
    })
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    for (&x, &y) in a.iter().zip(b) {
        ab += x as f64 * y as f64;
        aa += x as f64 * x as f64;
        bb += y as f64 * y as f64;
    }
    if aa > 0.0 && bb > 0.0 {
        ab / (aa.sqrt() * bb.sqrt())
    } else {
        0.0
    }
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn fraction(v: &[f64], pred: impl Fn(f64) -> bool) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().filter(|&&x| pred(x)).count() as f64 / v.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_cosines() {
        assert!(nearest_rank(&[], 0.5).is_nan());
        assert_eq!(nearest_rank(&[1.0, 2.0, 3.0, 4.0], 0.5), 2.0);
        assert_eq!(nearest_rank(&[1.0, 2.0, 3.0, 4.0], 0.9), 4.0);
        assert!((cosine(&[1.0, 0.0], &[2.0, 0.0]) - 1.0).abs() < 1e-12);
        assert!(cosine(&[1.0, 0.0], &[0.0, 3.0]).abs() < 1e-12);
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
        assert_eq!(fraction(&[0.01, 0.03], |e| e <= 0.02), 0.5);
    }
}
