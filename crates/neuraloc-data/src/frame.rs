//! The frame model that the whole system codes against.
//!
//! A [`FrameInfo`] is the light description of one RGB-D frame (name, role, where its pixels
//! come from, pose and both cameras); it is what dataset listings hold, so that a thousand
//! frames cost a few kilobytes. A [`Frame`] is one loaded frame: the colour image (RGB8, in the
//! colour camera) and the depth image (metres, in the depth camera, 0.0 = no measurement).
//!
//! Cameras: `pose` is the colour camera's `T_world_cam` (what localization estimates and what
//! ground truth gives); `t_colour_depth` maps depth-camera coordinates into colour-camera
//! coordinates, so the depth camera's pose is `pose * t_colour_depth`. Depth is back-projected
//! with `k_depth`; colour pixels and 2D features use `k_colour`.

use std::path::PathBuf;

use image::RgbImage;
use nalgebra::{Point2, Point3};
use neuraloc_geometry::{Intrinsics, Pose};
use serde::{Deserialize, Serialize};

/// Whether a frame builds the map or is localized against it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Mapping,
    Query,
}

impl Role {
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Mapping => "mapping",
            Role::Query => "query",
        }
    }
}

/// Where a frame's pixels come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum FrameSource {
    /// Image files on disk; `pose` is the file the pose was read from (absent when the pose
    /// came from a trajectory file shared by all frames).
    Files {
        colour: PathBuf,
        depth: PathBuf,
        pose: Option<PathBuf>,
    },
    /// Frame `index` of an in-memory synthetic scene (rendered on load).
    Synthetic { index: usize },
}

/// How raw 16-bit depth values become metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DepthEncoding {
    /// Raw units per metre (7-Scenes 1000, TUM 5000, NICE-SLAM Replica 6553.5).
    pub scale: f64,
    /// Raw values that mean "no measurement" (always at least 0).
    pub invalid: Vec<u16>,
}

impl DepthEncoding {
    pub fn new(scale: f64, invalid: Vec<u16>) -> Self {
        Self { scale, invalid }
    }

    /// Metres for one raw value; 0.0 when the value is one of the invalid ones.
    #[inline]
    pub fn decode(&self, raw: u16) -> f32 {
        if raw == 0 || self.invalid.contains(&raw) {
            0.0
        } else {
            (raw as f64 / self.scale) as f32
        }
    }
}

/// The light description of one frame: everything but the pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameInfo {
    /// Unique within its dataset, e.g. `seq-01/frame-000000` or `frame-000120`.
    pub name: String,
    pub role: Role,
    /// The capture sequence it belongs to (empty for single-sequence datasets).
    pub sequence: String,
    /// Capture index within its sequence (consecutive frames are neighbours in time).
    pub index: usize,
    pub source: FrameSource,
    /// `T_world_cam` of the colour camera.
    pub pose: Pose,
    pub k_colour: Intrinsics,
    pub k_depth: Intrinsics,
    /// Depth-camera coordinates to colour-camera coordinates (identity when registered).
    pub t_colour_depth: Pose,
    pub depth_encoding: DepthEncoding,
}

impl FrameInfo {
    /// `T_world_depth`: the depth camera's pose.
    pub fn pose_depth(&self) -> Pose {
        self.pose * self.t_colour_depth
    }

    /// The camera centre of the colour camera in world coordinates.
    pub fn centre(&self) -> Point3<f64> {
        Point3::from(self.pose.translation.vector)
    }

    /// The world point seen at depth pixel (u, v) with z-depth `z` (metres) in the depth camera.
    pub fn depth_pixel_to_world(&self, u: f64, v: f64, z: f64) -> Point3<f64> {
        self.pose_depth() * self.k_depth.unproject(&Point2::new(u, v), z)
    }
}

/// One loaded frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub info: FrameInfo,
    /// Colour image, `k_colour.width` x `k_colour.height`.
    pub colour: RgbImage,
    /// Depth in metres along the depth camera's optical axis, row-major,
    /// `k_depth.width * k_depth.height` values; 0.0 = no measurement.
    pub depth: Vec<f32>,
}

impl Frame {
    pub fn depth_width(&self) -> u32 {
        self.info.k_depth.width
    }

    pub fn depth_height(&self) -> u32 {
        self.info.k_depth.height
    }

    /// Depth in metres at depth pixel (u, v), `None` when outside or invalid.
    #[inline]
    pub fn depth_at(&self, u: u32, v: u32) -> Option<f32> {
        let k = &self.info.k_depth;
        if u >= k.width || v >= k.height {
            return None;
        }
        let z = self.depth[(v as usize) * k.width as usize + u as usize];
        (z > 0.0).then_some(z)
    }

    /// The world point measured at depth pixel (u, v), `None` when there is no measurement.
    pub fn world_point(&self, u: u32, v: u32) -> Option<Point3<f64>> {
        let z = self.depth_at(u, v)?;
        Some(self.info.depth_pixel_to_world(u as f64, v as f64, z as f64))
    }

    /// World points of every `stride`-th valid depth pixel in both directions (stride >= 1),
    /// as a contiguous `[x, y, z]` list.
    pub fn world_points(&self, stride: u32) -> Vec<[f32; 3]> {
        back_project_world(&self.info, &self.depth, stride)
    }
}

/// World points of every `stride`-th valid pixel of a depth image that belongs to `info`.
pub fn back_project_world(info: &FrameInfo, depth: &[f32], stride: u32) -> Vec<[f32; 3]> {
    let k = &info.k_depth;
    let stride = stride.max(1) as usize;
    let (w, h) = (k.width as usize, k.height as usize);
    let t = info.pose_depth();
    let r = t.rotation.to_rotation_matrix().into_inner();
    let c = t.translation.vector;
    let mut out = Vec::with_capacity((w / stride + 1) * (h / stride + 1));
    for v in (0..h).step_by(stride) {
        let y = (v as f64 - k.cy) / k.fy;
        for u in (0..w).step_by(stride) {
            let z = depth[v * w + u] as f64;
            if z <= 0.0 || !z.is_finite() {
                continue;
            }
            let p = nalgebra::Vector3::new((u as f64 - k.cx) / k.fx * z, y * z, z);
            let q = r * p + c;
            out.push([q.x as f32, q.y as f32, q.z as f32]);
        }
    }
    out
}
