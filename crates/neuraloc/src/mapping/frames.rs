//! The feature pass of mapping: every mapping frame is loaded once, its 2D features taken
//! from the cache (or computed), its depth registered into the colour camera, its keypoints
//! lifted to 3D, its training rays built (neural map) or its lifted keypoints kept with their
//! descriptors (explicit map), and its keyframe recorded with its global descriptor.

use nalgebra::Point3;
use neuraloc_data::Dataset;
use neuraloc_field::hash_grid::Aabb;
use neuraloc_field::rays::FrameRays;
use neuraloc_geometry::RadialDistortion;

use super::features::{encode_frame, vlad_info, FeatureError, FeaturePipeline, RetrievalBuilder};
use super::partition::ObservedRegion;
use super::rays::{frame_rays, KeypointTargets};
use super::registered::RegisteredDepth;
use super::surface::{lift_keypoints, LiftedKeypoint};
use super::triangulate::{refine_depths, TriangulationOptions, TriangulationReport, View};
use super::{MappingError, MappingEvent, MappingJob};
use crate::map::{FeatureInfo, Keyframe};
use neuraloc_features::global::Vlad;

/// Everything the feature pass gathers from the mapping frames.
pub(super) struct FeaturePass {
    pub rays: Vec<neuraloc_field::rays::FrameRays>,
    pub keyframes: Vec<Keyframe>,
    /// Neural map, per mapping frame: its keypoints with depth, the pixels of all its
    /// keypoints, and the colour image size (the surface points are chosen from them once the
    /// budget is known).
    pub frame_keypoints: Vec<FrameKeypoints>,
    /// Explicit map: every lifted keypoint's position, descriptor and keyframe.
    pub explicit_points: Vec<Point3<f32>>,
    pub explicit_desc: Vec<f32>,
    pub explicit_kf: Vec<u32>,
    /// Keypoints extracted, and of them lifted with depth, over all frames.
    pub keypoints: usize,
    pub lifted: usize,
    pub features: FeatureInfo,
    /// The codebook of VLAD keyframe descriptors.
    pub vlad: Option<neuraloc_features::global::Vlad>,
    /// What the multi-view depth refinement did (`mapping.triangulate_points`).
    pub triangulation: Option<TriangulationReport>,
}

/// One mapping frame's lifted keypoints, kept until the point budget is known.
pub(super) struct FrameKeypoints {
    pub lifted: Vec<LiftedKeypoint>,
    /// Every keypoint's observed pixel (lifted or not).
    pub pixels: Vec<[f32; 2]>,
    /// The colour image's size.
    pub width: u32,
    pub height: u32,
}

/// What a feature pass gathers besides the keyframes and the keypoint counts.
#[derive(Clone, Copy)]
pub(super) struct PassOutputs<'a> {
    /// A neural map's training rays and each frame's lifted keypoints (its surface points).
    pub rays: bool,
    pub retrieval: Retrieval<'a>,
    /// Frames trained on for a submap they do not belong to (`true` per frame of the pass)
    /// keep only their rays that end in the submap's observed region and field box.
    pub neighbours: Option<NeighbourRays<'a>>,
}

/// Which of a pass's frames are a submap's neighbours, and where their rays may end.
#[derive(Clone, Copy)]
pub(super) struct NeighbourRays<'a> {
    pub is_neighbour: &'a [bool],
    pub region: &'a ObservedRegion,
    pub field_box: Aabb,
}

impl NeighbourRays<'_> {
    /// Keeps the rays with a depth whose end point is in the region and the box.
    fn restrict(&self, rays: &mut FrameRays) {
        for set in [&mut rays.pixels, &mut rays.keypoints] {
            let o = set.origin;
            let camera = o.map(f64::from);
            set.retain(|s, i| {
                let t = s.depths[i];
                if t <= 0.0 {
                    return false;
                }
                let d = s.direction(i);
                let p = [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]];
                self.field_box.contains(p) && self.region.contains(p, camera)
            });
        }
    }
}

/// How a feature pass gives its keyframes their global descriptors.
#[derive(Clone, Copy)]
pub(super) enum Retrieval<'a> {
    /// Learns the VLAD codebook on the frames and encodes every keyframe with it.
    Learn,
    /// Learns the codebook only (a building's plan): the keyframes are not encoded.
    CodebookOnly,
    /// Encodes each keyframe with a codebook learnt before (`None`: GeM keyframes, which
    /// hold what the extractor computes).
    With(Option<&'a Vlad>),
}

impl PassOutputs<'_> {
    /// Everything: a map of one submap.
    pub const ALL: Self = Self {
        rays: true,
        retrieval: Retrieval::Learn,
        neighbours: None,
    };
}

/// The feature pass: for every mapping frame, features (cached), registered depth, rays,
/// lifted keypoints and its keyframe, as far as `outputs` asks.
pub(super) fn feature_pass(
    dataset: &dyn Dataset,
    job: &MappingJob,
    pipeline: &FeaturePipeline,
    distortion: &RadialDistortion,
    outputs: PassOutputs,
    on_event: &mut dyn FnMut(MappingEvent),
) -> Result<FeaturePass, MappingError> {
    let frames = dataset.mapping();
    let features = pipeline.info();
    on_event(MappingEvent::Phase {
        name: "features",
        total: frames.len() as u64,
    });
    let mut g = FeaturePass {
        rays: Vec::new(),
        keyframes: Vec::with_capacity(frames.len()),
        frame_keypoints: Vec::with_capacity(frames.len()),
        explicit_points: Vec::new(),
        explicit_desc: Vec::new(),
        explicit_kf: Vec::new(),
        keypoints: 0,
        lifted: 0,
        features,
        vlad: None,
        triangulation: None,
    };
    let surface = !job.explicit && outputs.rays;
    let triangulate = job.mapping.triangulate_points && (job.explicit || surface);
    let mut views: Vec<View> = Vec::new();
    let mut explicit_lifted: Vec<Vec<LiftedKeypoint>> = Vec::new();
    let opts = job.mapping.retrieval_options();
    let mut retrieval = match outputs.retrieval {
        Retrieval::CodebookOnly => {
            RetrievalBuilder::codebook_only(opts, job.mapping.seed, frames.len())
        }
        _ => RetrievalBuilder::new(opts, job.mapping.seed, frames.len()),
    };
    for (fi, info) in frames.iter().enumerate() {
        let frame = dataset.load(info)?;
        if !frame.depth.iter().any(|z| z.is_finite() && *z > 0.0) {
            return Err(MappingError::NoDepth {
                frame: info.name.clone(),
            });
        }
        let mut f = pipeline.extract(&frame)?;
        match outputs.retrieval {
            Retrieval::Learn | Retrieval::CodebookOnly => retrieval.add(fi, &f.local),
            Retrieval::With(Some(vlad)) => {
                f.global = encode_frame(vlad, &opts, &f.local)
                    .map_err(|e| MappingError::Features(frame_error(&info.name, e)))?;
            }
            Retrieval::With(None) => {}
        }
        let registered = RegisteredDepth::from_frame(&frame);
        let lifted = lift_keypoints(
            &frame.info,
            &registered,
            &f.local.keypoints,
            distortion,
            job.mapping.max_relative_depth_step,
        );
        // The keypoint rays' depths: the lifted ones' (0 where a keypoint has no depth).
        let mut depths = vec![0.0f32; f.local.len()];
        for l in &lifted {
            depths[l.index] = l.depth;
        }
        g.keypoints += f.local.len();
        g.lifted += lifted.len();
        if triangulate {
            let k = frame.info.k_colour;
            let pinhole = f
                .local
                .keypoints
                .iter()
                .map(|kp| distortion.undistort_keypoint(&k, *kp))
                .collect();
            views.push(View::new(
                frame.info.pose,
                k,
                pinhole,
                &f.local.descriptors,
                f.local.dim,
            ));
        }
        if job.explicit {
            for l in &lifted {
                // With the refinement, the positions are written once it has run.
                if !triangulate {
                    g.explicit_points.push(l.world.cast::<f32>());
                }
                g.explicit_desc
                    .extend_from_slice(f.local.descriptor(l.index));
                g.explicit_kf.push(fi as u32);
            }
        }
        if surface {
            let rays = job.mapping.rays(frame.info.k_depth.width);
            let targets = KeypointTargets {
                keypoints: &f.local.keypoints,
                descriptors: &f.local.descriptors,
                depths: &depths,
            };
            let mut rays = frame_rays(
                &frame,
                &targets,
                Some(std::sync::Arc::new(f.context)),
                distortion,
                &rays,
            );
            if let Some(n) = outputs.neighbours.filter(|n| n.is_neighbour[fi]) {
                for r in &mut rays {
                    n.restrict(r);
                }
            }
            g.rays.extend(rays);
        }
        let n_lifted = lifted.len();
        // An explicit map is never a surface pass: its frame's points wait for the refinement.
        if job.explicit && triangulate {
            explicit_lifted.push(lifted);
        } else if surface {
            g.frame_keypoints.push(FrameKeypoints {
                lifted,
                pixels: f.local.keypoints.clone(),
                width: frame.info.k_colour.width,
                height: frame.info.k_colour.height,
            });
        }
        g.keyframes.push(Keyframe {
            name: info.name.clone(),
            pose: info.pose,
            intrinsics: info.k_colour,
            global: f.global,
            correction: None,
        });
        on_event(MappingEvent::Progress {
            done: fi as u64 + 1,
            message: format!(
                "{}: {} keypoints, {} with depth",
                info.name,
                f.local.len(),
                n_lifted
            ),
        });
    }
    if triangulate {
        neuraloc_util::process::release_freed_memory();
        on_event(MappingEvent::Phase {
            name: "triangulation",
            total: 1,
        });
        let mut lists = if job.explicit {
            explicit_lifted
        } else {
            g.frame_keypoints
                .iter_mut()
                .map(|f| std::mem::take(&mut f.lifted))
                .collect()
        };
        let report = refine_depths(&views, &mut lists, &TriangulationOptions::default());
        drop(views);
        on_event(MappingEvent::Progress {
            done: 1,
            message: format!(
                "{} of {} points refined, median change {:.2} cm, reprojection {:.2} -> {:.2} px",
                report.refined,
                report.points,
                report.median_change_cm,
                report.median_residual_before_px,
                report.median_residual_after_px
            ),
        });
        if job.explicit {
            g.explicit_points = lists
                .iter()
                .flatten()
                .map(|l| l.world.cast::<f32>())
                .collect();
        } else {
            for (f, l) in g.frame_keypoints.iter_mut().zip(lists) {
                f.lifted = l;
            }
        }
        g.triangulation = Some(report);
    }
    match outputs.retrieval {
        Retrieval::Learn => g.vlad = retrieval.finish(&mut g.keyframes, &mut g.features)?,
        Retrieval::CodebookOnly => g.vlad = retrieval.codebook(&mut g.features)?,
        Retrieval::With(vlad) => {
            if let Some(v) = vlad {
                g.features.global = vlad_info(v);
            }
            g.vlad = vlad.cloned();
        }
    }
    // The frames' images, decoded features and network activations are freed; what training
    // allocates next must not stack on top of them (see the function).
    neuraloc_util::process::release_freed_memory();
    Ok(g)
}

/// A feature error of one frame, naming it.
fn frame_error(frame: &str, e: FeatureError) -> FeatureError {
    FeatureError::Frame {
        frame: frame.to_string(),
        detail: e.to_string(),
    }
}
