//! The ray-casting renderer shared by the synthetic room and the synthetic building: z-depth
//! (optionally with each pixel's angle of incidence, for the depth sensor model) and colour,
//! either box-filtered with a uniform grid of samples per pixel or adaptively (one sample per
//! pixel, the full grid only where neighbouring pixels differ). Rows are rendered in parallel;
//! every pixel is a pure function of the scene and the camera, so the images do not depend on
//! the number of threads.

use image::{ImageBuffer, RgbImage};
use nalgebra::{Point2, Point3, Vector3};
use neuraloc_geometry::{Intrinsics, Pose};
use rayon::prelude::*;

use super::geometry::Hit;
use super::scene_geometry::SceneGeometry;

/// How colour pixels are sampled (each with `s` x `s` samples where it is supersampled).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    /// Every pixel supersampled ([`colour`], the single room's).
    Uniform,
    /// One ray through every pixel centre, supersampled where neighbouring pixels show other
    /// surfaces (silhouettes, corners, furniture edges) or, with `Some(t)`, colours that differ
    /// by more than `t` in a channel (0..1): [`colour_adaptive`].
    Adaptive { colour_threshold: Option<f32> },
}

/// What a depth camera sees along the rays through its pixel centres.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthSamples {
    /// z-depth in metres (along the optical axis), row-major; 0.0 where nothing is hit.
    pub depth: Vec<f32>,
    /// |cos| of the angle between each ray and the surface normal it hits (0.0 where nothing
    /// is hit): grazing surfaces have values near zero.
    pub incidence: Vec<f32>,
}

/// Renders z-depth (metres along the optical axis, row-major) seen by a camera.
pub fn depth<G: SceneGeometry + ?Sized>(
    geometry: &G,
    t_world_cam: &Pose,
    k: &Intrinsics,
) -> Vec<f32> {
    let (w, h) = (k.width as usize, k.height as usize);
    let origin = Point3::from(t_world_cam.translation.vector);
    let r = t_world_cam.rotation;
    let mut depth = vec![0f32; w * h];
    depth.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, out) in row.iter_mut().enumerate() {
            // The camera-frame direction has z = 1, so the ray parameter is the z-depth.
            let d = r * k.ray_direction(&Point2::new(u as f64, v as f64));
            *out = geometry
                .raycast(&origin, &d, 0.0)
                .map_or(0.0, |hit| hit.t as f32);
        }
    });
    depth
}

/// |cos| of the angle between a ray direction (any length) and the normal it hit.
#[inline]
fn incidence(d: &Vector3<f64>, hit: &Hit) -> f32 {
    (d.dot(&hit.normal).abs() / d.norm()) as f32
}

/// The z-depth of [`depth`] (identical values) with each pixel's angle of incidence.
pub fn depth_samples<G: SceneGeometry + ?Sized>(
    geometry: &G,
    t_world_cam: &Pose,
    k: &Intrinsics,
) -> DepthSamples {
    let (w, h) = (k.width as usize, k.height as usize);
    let origin = Point3::from(t_world_cam.translation.vector);
    let r = t_world_cam.rotation;
    let mut pixels = vec![(0f32, 0f32); w * h];
    pixels.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, out) in row.iter_mut().enumerate() {
            let d = r * k.ray_direction(&Point2::new(u as f64, v as f64));
            if let Some(hit) = geometry.raycast(&origin, &d, 0.0) {
                *out = (hit.t as f32, incidence(&d, &hit));
            }
        }
    });
    let (depth, incidence) = pixels.into_iter().unzip();
    DepthSamples { depth, incidence }
}

#[inline]
fn to_u8(x: f32) -> u8 {
    (x * 255.0 + 0.5).clamp(0.0, 255.0) as u8
}

/// The mean colour of `s` x `s` samples spread evenly over pixel (u, v).
#[inline]
fn pixel_box_filter<G, S>(
    geometry: &G,
    shade: &S,
    origin: &Point3<f64>,
    t_world_cam: &Pose,
    k: &Intrinsics,
    (u, v): (usize, usize),
    s: usize,
) -> [f32; 3]
where
    G: SceneGeometry + ?Sized,
    S: Fn(&Hit) -> [f32; 3] + Sync,
{
    let r = t_world_cam.rotation;
    let mut acc = [0f32; 3];
    for sy in 0..s {
        for sx in 0..s {
            let px = u as f64 - 0.5 + (sx as f64 + 0.5) / s as f64;
            let py = v as f64 - 0.5 + (sy as f64 + 0.5) / s as f64;
            let d = r * k.ray_direction(&Point2::new(px, py));
            if let Some(hit) = geometry.raycast(origin, &d, 0.0) {
                let c = shade(&hit);
                for i in 0..3 {
                    acc[i] += c[i];
                }
            }
        }
    }
    let n = (s * s) as f32;
    acc.map(|a| a / n)
}

/// Renders the colour image seen by a camera: the mean of `s` x `s` samples in every pixel
/// (a box filter), `shade` giving the colour of a surface point.
pub fn colour<G, S>(
    geometry: &G,
    shade: &S,
    t_world_cam: &Pose,
    k: &Intrinsics,
    supersampling: u32,
) -> RgbImage
where
    G: SceneGeometry + ?Sized,
    S: Fn(&Hit) -> [f32; 3] + Sync,
{
    let (w, h) = (k.width as usize, k.height as usize);
    let origin = Point3::from(t_world_cam.translation.vector);
    let s = supersampling as usize;
    let mut buf = vec![0u8; w * h * 3];
    buf.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        for u in 0..w {
            let c = pixel_box_filter(geometry, shade, &origin, t_world_cam, k, (u, v), s);
            for i in 0..3 {
                row[u * 3 + i] = to_u8(c[i]);
            }
        }
    });
    ImageBuffer::from_raw(k.width, k.height, buf).expect("buffer has the image's size")
}

/// One ray through a pixel centre.
#[derive(Clone, Copy)]
struct CentreSample {
    colour: [f32; 3],
    /// `u32::MAX` where the ray hits nothing.
    surface: u32,
    depth: f32,
    incidence: f32,
}

/// Renders colour adaptively: one ray through every pixel centre, and the `s` x `s` box filter
/// of [`colour`] only where the pixel's centre shows another surface than one of its four
/// neighbours' or (with `Some(threshold)`) a colour that differs by more than `threshold` in a
/// channel (colours in 0..1): the edges of surfaces and of texture patterns, where a single
/// sample aliases most. The centre rays are also the depth camera's when it is the colour
/// camera, so they come back as [`DepthSamples`] (the same values as [`depth_samples`]).
pub fn colour_adaptive<G, S>(
    geometry: &G,
    shade: &S,
    t_world_cam: &Pose,
    k: &Intrinsics,
    supersampling: u32,
    threshold: Option<f32>,
) -> (RgbImage, DepthSamples)
where
    G: SceneGeometry + ?Sized,
    S: Fn(&Hit) -> [f32; 3] + Sync,
{
    let (w, h) = (k.width as usize, k.height as usize);
    let origin = Point3::from(t_world_cam.translation.vector);
    let r = t_world_cam.rotation;
    let miss = CentreSample {
        colour: [0.0; 3],
        surface: u32::MAX,
        depth: 0.0,
        incidence: 0.0,
    };
    let mut centre = vec![miss; w * h];
    centre.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, out) in row.iter_mut().enumerate() {
            let d = r * k.ray_direction(&Point2::new(u as f64, v as f64));
            if let Some(hit) = geometry.raycast(&origin, &d, 0.0) {
                *out = CentreSample {
                    colour: shade(&hit),
                    surface: hit.surface,
                    depth: hit.t as f32,
                    incidence: incidence(&d, &hit),
                };
            }
        }
    });
    let s = supersampling as usize;
    let differs = |a: &CentreSample, b: &CentreSample| {
        a.surface != b.surface
            || threshold.is_some_and(|t| (0..3).any(|i| (a.colour[i] - b.colour[i]).abs() > t))
    };
    let mut buf = vec![0u8; w * h * 3];
    buf.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        for u in 0..w {
            let here = &centre[v * w + u];
            let edge = s > 1
                && ((u > 0 && differs(here, &centre[v * w + u - 1]))
                    || (u + 1 < w && differs(here, &centre[v * w + u + 1]))
                    || (v > 0 && differs(here, &centre[(v - 1) * w + u]))
                    || (v + 1 < h && differs(here, &centre[(v + 1) * w + u])));
            let c = if edge {
                pixel_box_filter(geometry, shade, &origin, t_world_cam, k, (u, v), s)
            } else {
                here.colour
            };
            for i in 0..3 {
                row[u * 3 + i] = to_u8(c[i]);
            }
        }
    });
    let image = ImageBuffer::from_raw(k.width, k.height, buf).expect("buffer has the image's size");
    let depth = DepthSamples {
        depth: centre.iter().map(|c| c.depth).collect(),
        incidence: centre.iter().map(|c| c.incidence).collect(),
    };
    (image, depth)
}
