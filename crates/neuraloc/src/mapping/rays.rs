//! Training rays of one mapping frame, in the form the trainer takes (`FrameRays`).
//!
//! Two cameras, two kinds of ray (README, "Conventions"):
//! - pixel rays are cast from the DEPTH camera through a regular grid of depth pixels, with the
//!   measured depth as the distance along the ray (0 where there is none); their colour (and
//!   context) targets are read where the ray's point lands in the COLOUR image;
//! - keypoint rays are cast from the COLOUR camera through the 2D keypoints, with the
//!   keypoints' descriptors (and context) as targets and the registered depth along the ray.
//!
//! The colour camera's radial distortion (`lens`) is applied where the colour image is touched:
//! keypoint rays go through the keypoint's pinhole pixel, and a pixel ray's colour and context
//! are read where its point is observed (the pinhole projection, distorted).
//!
//! Context targets are not stored per ray: a ray keeps the colour pixel where its context is
//! read in the frame's context map, which the trainer samples when it draws the ray (1 KB per
//! ray otherwise, most of a frame's training state). Only a sparser grid of pixel rays
//! carries context: those rays go to a second `FrameRays` of the same frame (with no
//! keypoints), and the trainer, which draws pixel rays uniformly over all frames, finds a
//! fixed share of context rays in every batch.

use std::sync::Arc;

use nalgebra::{Point2, Point3, UnitQuaternion, Vector3};
use neuraloc_data::Frame;
use neuraloc_field::rays::{ContextImage, ContextTargets, FrameRays, RayCamera, RaySet};
use neuraloc_geometry::{Intrinsics, RadialDistortion};

/// Ray density.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RayOptions {
    /// Every `pixel_stride`-th depth pixel in both directions becomes a pixel ray.
    pub pixel_stride: u32,
    /// Pixel rays on this coarser grid (a multiple of `pixel_stride`) also carry context.
    pub context_stride: u32,
}

impl RayOptions {
    /// From the depth image width: about 160 pixel rays per row (stride 4 at 640 pixels), and
    /// context on every second of them in each direction.
    pub fn for_width(width: u32) -> Self {
        let s = (width / 160).max(1);
        Self {
            pixel_stride: s,
            context_stride: 2 * s,
        }
    }
}

/// What one frame contributes besides its pixels.
pub struct KeypointTargets<'a> {
    /// Observed colour-image pixels.
    pub keypoints: &'a [[f32; 2]],
    /// `keypoints.len() x dim`, unit rows.
    pub descriptors: &'a [f32],
    /// z-depth in the colour camera per keypoint (at its pinhole pixel), 0 where unknown.
    pub depths: &'a [f32],
}

fn bilinear_rgb(img: &image::RgbImage, x: f64, y: f64) -> [f32; 3] {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let x = x.clamp(0.0, (w - 1) as f64);
    let y = y.clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (ax, ay) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let px = |u: i64, v: i64| img.get_pixel(u as u32, v as u32).0;
    let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
    std::array::from_fn(|ch| {
        let top = a[ch] as f32 * (1.0 - ax) + b[ch] as f32 * ax;
        let bottom = c[ch] as f32 * (1.0 - ax) + d[ch] as f32 * ax;
        (top * (1.0 - ay) + bottom * ay) / 255.0
    })
}

fn to_f32(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// The depth camera of one frame as the trainer sees it: the world direction of the ray
/// through a depth pixel, computed when the ray is drawn (the pixel rays store their pixel,
/// 4 bytes, not the direction, 12).
struct DepthCamera {
    k: Intrinsics,
    /// World from depth camera.
    rotation: UnitQuaternion<f64>,
}

impl DepthCamera {
    /// The row-major index of pixel `(u, v)`. A depth image has far fewer than 2^32 pixels
    /// (its depths alone would be 16 GB).
    fn index(&self, u: usize, v: usize) -> u32 {
        (v * self.k.width as usize + u) as u32
    }

    /// The unnormalised camera-frame direction through the pixel of row-major index `i`
    /// (z = 1).
    fn camera_ray(&self, i: u32) -> Vector3<f64> {
        let w = self.k.width;
        self.k
            .ray_direction(&Point2::new((i % w) as f64, (i / w) as f64))
    }
}

impl RayCamera for DepthCamera {
    fn direction(&self, pixel: u32) -> [f32; 3] {
        let d = self.camera_ray(pixel);
        to_f32(&(self.rotation * (d / d.norm())))
    }
}

/// The rays of one frame: one `FrameRays` with the pixel rays that carry no context and the
/// keypoint rays, and (when `context` is given) a second one with the context pixel rays.
pub fn frame_rays(
    frame: &Frame,
    targets: &KeypointTargets,
    context: Option<Arc<dyn ContextImage>>,
    distortion: &RadialDistortion,
    opts: &RayOptions,
) -> Vec<FrameRays> {
    let info = &frame.info;
    let (kd, kc) = (&info.k_depth, &info.k_colour);
    let t_world_depth = info.pose_depth();
    let o_depth = to_f32(&t_world_depth.translation.vector);
    let t_cd = info.t_colour_depth;
    let stride = opts.pixel_stride.max(1) as usize;
    let cstride = opts.context_stride.max(1) as usize;
    let camera = Arc::new(DepthCamera {
        k: *kd,
        rotation: t_world_depth.rotation,
    });
    let mut plain = RaySet::through_camera(o_depth, camera.clone());
    let mut with_ctx = RaySet::through_camera(o_depth, camera.clone());
    let mut ctx_pixels = Vec::new();
    let (w, h) = (kd.width as usize, kd.height as usize);
    for v in (0..h).step_by(stride) {
        for u in (0..w).step_by(stride) {
            let z = frame.depth[v * w + u];
            let z = if z.is_finite() && z > 0.0 { z } else { 0.0 };
            let index = camera.index(u, v);
            let d_cam = camera.camera_ray(index);
            let n = d_cam.norm();
            // Where the ray's colour is: its measured point, or (without depth) its direction,
            // which is exact when the cameras share a centre.
            let pixel = if z > 0.0 {
                kc.project(&(t_cd * Point3::from(d_cam * z as f64)))
            } else {
                kc.project(&Point3::from(t_cd.rotation * d_cam))
            }
            .map(|p| distortion.distort(kc, &p));
            let Some(pixel) = pixel.filter(|p| kc.contains(p)) else {
                continue;
            };
            let carries_ctx = context.is_some() && z > 0.0 && u % cstride == 0 && v % cstride == 0;
            let set = if carries_ctx {
                &mut with_ctx
            } else {
                &mut plain
            };
            set.push_pixel(index, z * n as f32);
            set.push_colour(bilinear_rgb(&frame.colour, pixel.x, pixel.y));
            if carries_ctx {
                ctx_pixels.push([pixel.x as f32, pixel.y as f32]);
            }
        }
    }
    // Keypoint rays from the colour camera.
    let r_wc = info.pose.rotation;
    let mut kp = RaySet::from_origin(to_f32(&info.pose.translation.vector));
    let mut kp_pixels = Vec::with_capacity(targets.keypoints.len());
    let dim = if targets.keypoints.is_empty() {
        0
    } else {
        targets.descriptors.len() / targets.keypoints.len()
    };
    for (i, k) in targets.keypoints.iter().enumerate() {
        let ideal = distortion.undistort_keypoint(kc, *k);
        let d_cam = kc.ray_direction(&Point2::new(ideal[0] as f64, ideal[1] as f64));
        let n = d_cam.norm();
        let z = targets.depths[i];
        let depth = if z.is_finite() && z > 0.0 {
            z * n as f32
        } else {
            0.0
        };
        kp.push(to_f32(&(r_wc * (d_cam / n))), depth);
        kp.push_descriptor(&targets.descriptors[i * dim..(i + 1) * dim]);
        kp_pixels.push(*k);
    }
    if let Some(image) = &context {
        with_ctx.contexts = ContextTargets::Sampled {
            image: image.clone(),
            pixels: ctx_pixels,
        };
        kp.contexts = ContextTargets::Sampled {
            image: image.clone(),
            pixels: kp_pixels,
        };
    }
    for set in [&mut plain, &mut with_ctx, &mut kp] {
        set.shrink_to_fit();
    }
    let mut out = vec![FrameRays {
        pixels: plain,
        keypoints: kp,
    }];
    if !with_ctx.is_empty() {
        out.push(FrameRays {
            pixels: with_ctx,
            keypoints: RaySet::default(),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    use neuraloc_data::{DepthEncoding, FrameInfo, FrameSource, Role};
    use neuraloc_geometry::Intrinsics;

    /// The point at distance `t` along a ray.
    fn ray_end(o: [f32; 3], d: [f32; 3], t: f32) -> Point3<f64> {
        Point3::new(
            (o[0] + t * d[0]) as f64,
            (o[1] + t * d[1]) as f64,
            (o[2] + t * d[2]) as f64,
        )
    }

    /// A feature map whose value encodes where it was read, to check the sampling position.
    struct Where;
    impl ContextImage for Where {
        fn dim(&self) -> usize {
            2
        }
        fn sample(&self, u: f64, v: f64, out: &mut [f32]) {
            out[0] = u as f32;
            out[1] = v as f32;
        }
        fn all_finite(&self) -> bool {
            true
        }
    }

    fn where_() -> Option<Arc<dyn ContextImage>> {
        Some(Arc::new(Where))
    }

    /// The context targets of a set, read as the trainer reads them.
    fn read(set: &RaySet) -> Vec<f32> {
        let mut out = Vec::new();
        for i in 0..set.len() {
            set.contexts.push_target(i, 2, &mut out);
        }
        out
    }

    fn frame() -> Frame {
        let kd = Intrinsics::new(58.5, 58.5, 32.0, 24.0, 64, 48).unwrap();
        let kc = Intrinsics::new(52.5, 52.5, 32.0, 24.0, 64, 48).unwrap();
        let mut depth: Vec<f32> = (0..64 * 48).map(|i| 1.0 + (i % 64) as f32 * 0.01).collect();
        depth[0] = 0.0;
        let colour = RgbImage::from_fn(64, 48, |x, y| Rgb([(x * 4) as u8, (y * 5) as u8, 7]));
        Frame {
            info: FrameInfo {
                name: "f".into(),
                role: Role::Mapping,
                sequence: String::new(),
                index: 0,
                source: FrameSource::Synthetic { index: 0 },
                pose: Isometry3::from_parts(
                    Translation3::new(0.5, -0.2, 1.0),
                    UnitQuaternion::from_euler_angles(0.1, -0.3, 0.2),
                ),
                k_colour: kc,
                k_depth: kd,
                t_colour_depth: Isometry3::identity(),
                depth_encoding: DepthEncoding::new(1000.0, vec![]),
            },
            colour,
            depth,
        }
    }

    #[test]
    fn pixel_rays_reach_the_measured_points_and_read_colour_in_the_colour_camera() {
        let f = frame();
        let opts = RayOptions {
            pixel_stride: 4,
            context_stride: 8,
        };
        let kps = [[10.0f32, 20.0]];
        let targets = KeypointTargets {
            keypoints: &kps,
            descriptors: &[0.6, 0.8],
            depths: &[1.5],
        };
        let sets = frame_rays(&f, &targets, where_(), &RadialDistortion::NONE, &opts);
        assert_eq!(sets.len(), 2);
        let (plain, ctx) = (&sets[0].pixels, &sets[1].pixels);
        assert_eq!(plain.len() + ctx.len(), 16 * 12);
        assert_eq!(ctx.len(), 8 * 6 - 1); // pixel (0, 0) has no depth
        let ctx_targets = read(ctx);
        assert_eq!(ctx_targets.len(), ctx.len() * 2);
        assert!(sets[1].keypoints.is_empty());
        // Pixel ray k of the plain set: the first is pixel (4, 0) (pixel (0, 0) carries no
        // context as it has no depth, so it is plain, with depth 0).
        assert_eq!(plain.depths[0], 0.0);
        let p = f.world_point(4, 0).unwrap();
        let (o, d, t) = (plain.origin, plain.direction(1), plain.depths[1]);
        let q = ray_end(o, d, t);
        assert!((p - q).norm() < 1e-5, "{p} vs {q}");
        // Its colour comes from colour pixel 32 + (4 - 32) * 52.5 / 58.5 = 6.87 in x.
        let x = 32.0 + (4.0 - 32.0) * 52.5 / 58.5;
        assert!((plain.colour(1)[0] - (x * 4.0) as f32 / 255.0).abs() < 1e-3);
        // Context rays read the context at the colour pixel of their point.
        let (cu, cv) = (ctx_targets[0], ctx_targets[1]);
        assert!(
            (cu - (32.0 + (8.0 - 32.0) * 52.5 / 58.5) as f32).abs() < 1e-4,
            "{cu}"
        );
        assert!(
            (cv - (24.0 + (0.0 - 24.0) * 52.5 / 58.5) as f32).abs() < 1e-4,
            "{cv}"
        );
        // The keypoint ray: colour camera, depth along the ray, descriptor and context.
        let kr = &sets[0].keypoints;
        let pc = f.info.pose * f.info.k_colour.unproject(&Point2::new(10.0, 20.0), 1.5);
        let (o, d, t) = (kr.origin, kr.direction(0), kr.depths[0]);
        let q = ray_end(o, d, t);
        assert!((pc - q).norm() < 1e-5);
        let mut desc = Vec::new();
        kr.descriptor_into(0, 2, &mut desc);
        assert_eq!(desc, [0.6f32, 0.8].map(|v| half::f16::from_f32(v).to_f32()));
        assert_eq!(read(kr), vec![10.0, 20.0]);
        // Every direction is a unit vector.
        let directions = (0..plain.len()).map(|i| plain.direction(i));
        for d in directions.chain((0..kr.len()).map(|i| kr.direction(i))) {
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            assert!((n - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn a_frame_keeps_14_bytes_a_pixel_ray_and_no_spare_capacity() {
        // Mapping's peak memory follows the frames' rays: a pixel index (4 bytes, the direction
        // is computed from it when drawn), a depth (4) and a 16-bit colour (6) a pixel ray, one
        // origin and camera a set; a keypoint ray has its direction (12), its f16 descriptor
        // and its context pixel.
        let f = frame();
        let kps = [[10.0f32, 20.0], [30.0, 30.0]];
        let targets = KeypointTargets {
            keypoints: &kps,
            descriptors: &[0.6, 0.8, 1.0, 0.0],
            depths: &[1.5, 2.0],
        };
        let opts = RayOptions {
            pixel_stride: 4,
            context_stride: 8,
        };
        let sets = frame_rays(&f, &targets, where_(), &RadialDistortion::NONE, &opts);
        let (plain, ctx, kp) = (&sets[0].pixels, &sets[1].pixels, &sets[0].keypoints);
        assert_eq!(plain.heap_bytes(), plain.len() * 14);
        assert_eq!(ctx.heap_bytes(), ctx.len() * (14 + 8));
        assert_eq!(kp.heap_bytes(), kp.len() * (12 + 4 + 2 * 2 + 8));
    }

    #[test]
    fn without_context_there_is_one_set() {
        let f = frame();
        let targets = KeypointTargets {
            keypoints: &[],
            descriptors: &[],
            depths: &[],
        };
        let sets = frame_rays(
            &f,
            &targets,
            None,
            &RadialDistortion::NONE,
            &RayOptions::for_width(64),
        );
        assert_eq!(sets.len(), 1);
        assert!(sets[0].pixels.contexts.is_empty());
        assert_eq!(sets[0].pixels.len(), 64 * 48);
    }

    #[test]
    fn with_distortion_keypoint_rays_follow_the_lens_and_features_are_read_where_observed() {
        let f = frame();
        let kc = f.info.k_colour;
        let lens = RadialDistortion::new(-0.2, 0.0);
        let kps = [[60.0f32, 44.0]];
        let targets = KeypointTargets {
            keypoints: &kps,
            descriptors: &[1.0, 0.0],
            depths: &[2.0],
        };
        let opts = RayOptions {
            pixel_stride: 4,
            context_stride: 8,
        };
        let sets = frame_rays(&f, &targets, where_(), &lens, &opts);
        // The keypoint ray goes through the pinhole pixel of the observed keypoint, which
        // barrel distortion had pulled towards the centre.
        let ideal = lens.undistort(&kc, &Point2::new(60.0, 44.0));
        assert!(ideal.x > 60.0 && ideal.y > 44.0);
        let kr = &sets[0].keypoints;
        let (o, d, t) = (kr.origin, kr.direction(0), kr.depths[0]);
        let q = ray_end(o, d, t);
        let seen = kc.project(&(f.info.pose.inverse() * q)).unwrap();
        assert!((seen - ideal).norm() < 1e-3, "{seen} vs {ideal}");
        // Its context is read at the observed keypoint.
        assert_eq!(read(kr), vec![60.0, 44.0]);
        // A context pixel ray reads the context where its point is observed: the distorted
        // pinhole projection.
        let ctx = &sets[1].pixels;
        let (o, d, t) = (ctx.origin, ctx.direction(0), ctx.depths[0]);
        let q = ray_end(o, d, t);
        let pin = kc.project(&(f.info.pose.inverse() * q)).unwrap();
        let obs = lens.distort(&kc, &pin);
        let ctx_targets = read(ctx);
        assert!((ctx_targets[0] as f64 - obs.x).abs() < 1e-3);
        assert!((ctx_targets[1] as f64 - obs.y).abs() < 1e-3);
        assert!((obs - pin).norm() > 0.01);
    }
}
