//! Pinhole cameras. `Intrinsics` carries its image size, so that a projection can say whether a
//! point lands inside the image, and a depth image or feature map can be checked against it.

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics of one camera, in pixels, with pixel centres at integer coordinates
/// (OpenCV convention: the centre of the top-left pixel is (0, 0)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

/// Why a set of intrinsics is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IntrinsicsError {
    #[error("focal lengths must be finite and positive (fx = {fx}, fy = {fy})")]
    BadFocal { fx: f64, fy: f64 },
    #[error("principal point must be finite (cx = {cx}, cy = {cy})")]
    BadPrincipalPoint { cx: f64, cy: f64 },
    #[error("image size must be non-zero (got {width}x{height})")]
    EmptyImage { width: u32, height: u32 },
}

impl Intrinsics {
    /// Checked constructor.
    pub fn new(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: u32,
        height: u32,
    ) -> Result<Self, IntrinsicsError> {
        let k = Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        };
        k.validate()?;
        Ok(k)
    }

    pub fn validate(&self) -> Result<(), IntrinsicsError> {
        if !(self.fx.is_finite() && self.fy.is_finite() && self.fx > 0.0 && self.fy > 0.0) {
            return Err(IntrinsicsError::BadFocal {
                fx: self.fx,
                fy: self.fy,
            });
        }
        if !(self.cx.is_finite() && self.cy.is_finite()) {
            return Err(IntrinsicsError::BadPrincipalPoint {
                cx: self.cx,
                cy: self.cy,
            });
        }
        if self.width == 0 || self.height == 0 {
            return Err(IntrinsicsError::EmptyImage {
                width: self.width,
                height: self.height,
            });
        }
        Ok(())
    }

    /// The 3x3 calibration matrix K.
    pub fn k_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Projects a point given in this camera's frame; `None` when it is not in front of the
    /// camera (z <= 0). The result may lie outside the image: see [`Intrinsics::contains`].
    pub fn project(&self, p_cam: &Point3<f64>) -> Option<Point2<f64>> {
        if p_cam.z <= 0.0 || !p_cam.z.is_finite() {
            return None;
        }
        Some(Point2::new(
            self.fx * p_cam.x / p_cam.z + self.cx,
            self.fy * p_cam.y / p_cam.z + self.cy,
        ))
    }

    /// The 3D point at pixel (u, v) with depth `z` along the optical axis (not along the ray).
    pub fn unproject(&self, pixel: &Point2<f64>, z: f64) -> Point3<f64> {
        Point3::new(
            (pixel.x - self.cx) / self.fx * z,
            (pixel.y - self.cy) / self.fy * z,
            z,
        )
    }

    /// The direction through pixel (u, v), scaled so that its z component is 1.
    pub fn ray_direction(&self, pixel: &Point2<f64>) -> Vector3<f64> {
        Vector3::new(
            (pixel.x - self.cx) / self.fx,
            (pixel.y - self.cy) / self.fy,
            1.0,
        )
    }

    /// Normalised image coordinates (x/z, y/z) of a pixel.
    pub fn normalise(&self, pixel: &Point2<f64>) -> Point2<f64> {
        Point2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy)
    }

    /// Whether a pixel position lies inside the image (pixel centres 0..width-1, with the half
    /// pixel border that belongs to the outer pixels).
    pub fn contains(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= -0.5
            && pixel.y >= -0.5
            && pixel.x < self.width as f64 - 0.5
            && pixel.y < self.height as f64 - 0.5
    }

    /// The same camera for an image resized to `width` x `height` (pixel-centre convention kept:
    /// a pixel centre u maps to (u + 0.5) * s - 0.5).
    pub fn resized(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            width,
            height,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_unproject_round_trip() {
        let k = Intrinsics::new(525.0, 520.0, 320.0, 240.0, 640, 480).unwrap();
        let p = k.unproject(&Point2::new(100.25, 400.5), 2.5);
        let q = k.project(&p).unwrap();
        assert!((q.x - 100.25).abs() < 1e-12 && (q.y - 400.5).abs() < 1e-12);
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
        assert!(k.contains(&q));
        assert!(!k.contains(&Point2::new(640.0, 10.0)));
    }

    #[test]
    fn resize_keeps_rays() {
        let k = Intrinsics::new(525.0, 525.0, 319.5, 239.5, 640, 480).unwrap();
        let half = k.resized(320, 240);
        let d_full = k.ray_direction(&Point2::new(10.0, 20.0));
        let d_half = half.ray_direction(&Point2::new(
            (10.0 + 0.5) * 0.5 - 0.5,
            (20.0 + 0.5) * 0.5 - 0.5,
        ));
        assert!((d_full - d_half).norm() < 1e-12);
    }

    #[test]
    fn rejects_bad_values() {
        assert!(Intrinsics::new(0.0, 1.0, 0.0, 0.0, 1, 1).is_err());
        assert!(Intrinsics::new(1.0, f64::NAN, 0.0, 0.0, 1, 1).is_err());
        assert!(Intrinsics::new(1.0, 1.0, f64::INFINITY, 0.0, 1, 1).is_err());
        assert!(Intrinsics::new(1.0, 1.0, 0.0, 0.0, 0, 1).is_err());
    }
}
