//! Depth seen from the colour camera. 2D features live in the colour camera but depth is
//! measured by the depth camera, with its own intrinsics (7-Scenes: fx 585 vs 525) and possibly
//! an extrinsic offset; so before a keypoint can be lifted to 3D, every depth pixel is
//! back-projected with the DEPTH intrinsics, moved into the colour camera and splatted into a
//! colour-resolution z-buffer (nearest surface wins). Pixels no depth lands on stay invalid.

use nalgebra::Point2;
use neuraloc_data::Frame;

/// Depth (metres along the colour camera's z axis) per colour pixel, 0.0 = unknown.
#[derive(Debug, Clone)]
pub struct RegisteredDepth {
    pub width: u32,
    pub height: u32,
    pub depth: Vec<f32>,
}

impl RegisteredDepth {
    /// Warps a frame's depth image into its colour camera.
    pub fn from_frame(frame: &Frame) -> Self {
        let info = &frame.info;
        let (kd, kc) = (&info.k_depth, &info.k_colour);
        let (w, h) = (kc.width as usize, kc.height as usize);
        let mut depth = vec![f32::INFINITY; w * h];
        let t = info.t_colour_depth;
        let identity = t.translation.vector.norm() == 0.0 && t.rotation.angle() == 0.0;
        let dw = kd.width as usize;
        for (i, &z) in frame.depth.iter().enumerate() {
            if !(z > 0.0 && z.is_finite()) {
                continue;
            }
            let (u, v) = ((i % dw) as f64, (i / dw) as f64);
            let p_depth = kd.unproject(&Point2::new(u, v), z as f64);
            let p = if identity { p_depth } else { t * p_depth };
            let Some(px) = kc.project(&p) else { continue };
            let (uc, vc) = (px.x.round(), px.y.round());
            if uc < 0.0 || vc < 0.0 || uc >= w as f64 || vc >= h as f64 {
                continue;
            }
            let j = vc as usize * w + uc as usize;
            let zc = p.z as f32;
            if zc < depth[j] {
                depth[j] = zc;
            }
        }
        for z in &mut depth {
            if !z.is_finite() {
                *z = 0.0;
            }
        }
        Self {
            width: kc.width,
            height: kc.height,
            depth,
        }
    }

    #[inline]
    fn get(&self, u: i64, v: i64) -> f32 {
        if u < 0 || v < 0 || u >= self.width as i64 || v >= self.height as i64 {
            return 0.0;
        }
        self.depth[v as usize * self.width as usize + u as usize]
    }

    /// The depth at a sub-pixel keypoint, or `None` when it is unknown or unreliable: the
    /// nearest pixel's depth (or, when the splat left a hole there, the nearest surface in its
    /// 3x3 neighbourhood), refused when the neighbourhood straddles a depth edge by more than
    /// `max_relative_step` of the depth (keypoints like corners, where a pixel of error moves
    /// the point from the foreground to the background).
    pub fn at_keypoint(&self, x: f32, y: f32, max_relative_step: f32) -> Option<f32> {
        let (u, v) = (x.round() as i64, y.round() as i64);
        let mut lo = f32::INFINITY;
        let mut hi = 0.0f32;
        for dv in -1..=1 {
            for du in -1..=1 {
                let z = self.get(u + du, v + dv);
                if z > 0.0 {
                    lo = lo.min(z);
                    hi = hi.max(z);
                }
            }
        }
        if !lo.is_finite() {
            return None;
        }
        if hi - lo > max_relative_step * lo {
            return None;
        }
        let centre = self.get(u, v);
        Some(if centre > 0.0 { centre } else { lo })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::RgbImage;
    use nalgebra::Isometry3;
    use neuraloc_data::{DepthEncoding, FrameInfo, FrameSource, Role};
    use neuraloc_geometry::Intrinsics;

    /// A fronto-parallel plane at 2 m seen by a 585-focal depth camera and a 525-focal colour
    /// camera (the 7-Scenes pair), optionally with a 5 cm baseline.
    fn plane_frame(baseline: f64) -> Frame {
        let kd = Intrinsics::new(58.5, 58.5, 32.0, 24.0, 64, 48).unwrap();
        let kc = Intrinsics::new(52.5, 52.5, 32.0, 24.0, 64, 48).unwrap();
        let mut depth = vec![2.0f32; 64 * 48];
        depth[5] = 0.0;
        let info = FrameInfo {
            name: "plane".into(),
            role: Role::Mapping,
            sequence: String::new(),
            index: 0,
            source: FrameSource::Synthetic { index: 0 },
            pose: Isometry3::identity(),
            k_colour: kc,
            k_depth: kd,
            t_colour_depth: Isometry3::translation(baseline, 0.0, 0.0),
            depth_encoding: DepthEncoding::new(1000.0, vec![]),
        };
        Frame {
            info,
            colour: RgbImage::new(64, 48),
            depth,
        }
    }

    #[test]
    fn warps_with_both_intrinsics() {
        let frame = plane_frame(0.0);
        let reg = RegisteredDepth::from_frame(&frame);
        // The depth camera's narrower field of view covers colour pixels within
        // 32 +- 32 * 525 / 585 = 3.3 .. 60.7 horizontally: the border stays unknown.
        assert_eq!(reg.at_keypoint(32.0, 24.0, 0.05), Some(2.0));
        assert_eq!(reg.at_keypoint(10.0, 10.0, 0.05), Some(2.0));
        assert_eq!(reg.get(0, 24), 0.0);
        assert_eq!(reg.get(63, 24), 0.0);
        assert!(reg.at_keypoint(-5.0, 24.0, 0.05).is_none());
        // Every interior colour pixel is covered (depth is denser than colour here).
        for v in 4..44 {
            for u in 5..59 {
                assert!(reg.get(u, v) > 0.0, "hole at {u},{v}");
            }
        }
    }

    #[test]
    fn applies_the_extrinsic_and_refuses_depth_edges() {
        let frame = plane_frame(0.05);
        let reg = RegisteredDepth::from_frame(&frame);
        // x_colour = x_depth + 0.05 m: at 2 m that shifts the image by 52.5 * 0.025 = 1.3 px.
        let first_valid = (0..64).find(|&u| reg.get(u, 24) > 0.0).unwrap();
        let frame0 = plane_frame(0.0);
        let reg0 = RegisteredDepth::from_frame(&frame0);
        let first_valid0 = (0..64).find(|&u| reg0.get(u, 24) > 0.0).unwrap();
        // (3.28 -> 4.59 for the first depth column: colour pixel 3 becomes 5).
        assert_eq!((first_valid0, first_valid), (3, 5));

        let mut frame = plane_frame(0.0);
        for v in 0..48 {
            for u in 32..64 {
                frame.depth[v * 64 + u] = 3.0;
            }
        }
        let reg = RegisteredDepth::from_frame(&frame);
        assert_eq!(reg.at_keypoint(15.0, 24.0, 0.05), Some(2.0));
        assert_eq!(reg.at_keypoint(50.0, 24.0, 0.05), Some(3.0));
        assert!(reg.at_keypoint(32.0, 24.0, 0.05).is_none());
    }
}
