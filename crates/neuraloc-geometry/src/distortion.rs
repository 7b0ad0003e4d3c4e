//! Radial lens distortion: the two-term polynomial model (OpenCV's k1, k2, no tangential
//! terms), between an observed image pixel and the ideal pinhole pixel of the same ray.
//!
//! Everything geometric in neuraloc (lifting keypoints, PnP, the field's rays) works on ideal
//! pinhole pixels; images, feature maps and keypoints are observed pixels. [`undistort`] turns
//! a keypoint into the pixel that the pinhole [`Intrinsics`] describe, [`distort`] is its
//! inverse (to find where a 3D point lands in the image). In normalised coordinates x (pixel
//! minus principal point, over the focal length): `x_observed = x_ideal (1 + k1 r^2 + k2 r^4)`
//! with `r = |x_ideal|`.
//!
//! Written by hand because it is a few lines, and the inversion must fail safe (a model that
//! folds over inside the image has no inverse there; [`RadialDistortion::validate`] refuses it).
//!
//! [`undistort`]: RadialDistortion::undistort
//! [`distort`]: RadialDistortion::distort

use crate::camera::Intrinsics;
use nalgebra::Point2;
use serde::{Deserialize, Serialize};

/// Radial distortion coefficients; all zero is a pinhole camera.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RadialDistortion {
    pub k1: f64,
    pub k2: f64,
}

/// Why a distortion model is unusable for an image.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DistortionError {
    #[error("distortion coefficients must be finite (k1 = {k1}, k2 = {k2})")]
    NonFinite { k1: f64, k2: f64 },
    #[error(
        "distortion k1 = {k1}, k2 = {k2} folds over at {radius_px:.0} px from the principal \
         point, inside the image: it has no inverse there"
    )]
    NotInvertible { k1: f64, k2: f64, radius_px: f64 },
}

impl RadialDistortion {
    pub const NONE: RadialDistortion = RadialDistortion { k1: 0.0, k2: 0.0 };

    pub fn new(k1: f64, k2: f64) -> Self {
        Self { k1, k2 }
    }

    pub fn is_none(&self) -> bool {
        self.k1 == 0.0 && self.k2 == 0.0
    }

    /// The factor `1 + k1 r^2 + k2 r^4` at squared ideal radius `r2`.
    fn factor(&self, r2: f64) -> f64 {
        1.0 + self.k1 * r2 + self.k2 * r2 * r2
    }

    /// Largest normalised ideal radius of an image (its farthest corner, with a margin for
    /// points just outside).
    fn max_radius(k: &Intrinsics) -> f64 {
        let dx = (k.cx + 0.5).max(k.width as f64 - 0.5 - k.cx) / k.fx;
        let dy = (k.cy + 0.5).max(k.height as f64 - 0.5 - k.cy) / k.fy;
        1.25 * dx.hypot(dy)
    }

    /// Checks that the coefficients are finite and that the observed radius grows with the
    /// ideal one over the whole image of `k` (so that every observed pixel has one ideal pixel).
    pub fn validate(&self, k: &Intrinsics) -> Result<(), DistortionError> {
        if !(self.k1.is_finite() && self.k2.is_finite()) {
            return Err(DistortionError::NonFinite {
                k1: self.k1,
                k2: self.k2,
            });
        }
        let r_max = Self::max_radius(k);
        let steps = 256;
        for i in 0..=steps {
            let r = r_max * i as f64 / steps as f64;
            // d/dr of r (1 + k1 r^2 + k2 r^4).
            let slope = 1.0 + 3.0 * self.k1 * r * r + 5.0 * self.k2 * r.powi(4);
            if slope <= 0.05 {
                return Err(DistortionError::NotInvertible {
                    k1: self.k1,
                    k2: self.k2,
                    radius_px: r * k.fx,
                });
            }
        }
        Ok(())
    }

    /// The observed pixel of an ideal pinhole pixel.
    pub fn distort(&self, k: &Intrinsics, ideal: &Point2<f64>) -> Point2<f64> {
        if self.is_none() {
            return *ideal;
        }
        let x = (ideal.x - k.cx) / k.fx;
        let y = (ideal.y - k.cy) / k.fy;
        let s = self.factor(x * x + y * y);
        Point2::new(x * s * k.fx + k.cx, y * s * k.fy + k.cy)
    }

    /// The ideal pinhole pixel of an observed pixel: Newton's method on the radius, which
    /// converges in a few steps for any model that [`validate`](Self::validate) accepts.
    pub fn undistort(&self, k: &Intrinsics, observed: &Point2<f64>) -> Point2<f64> {
        if self.is_none() {
            return *observed;
        }
        let xd = (observed.x - k.cx) / k.fx;
        let yd = (observed.y - k.cy) / k.fy;
        let rd = xd.hypot(yd);
        if rd < 1e-12 {
            return *observed;
        }
        let mut r = rd;
        for _ in 0..20 {
            let r2 = r * r;
            let f = r * self.factor(r2) - rd;
            let df = 1.0 + 3.0 * self.k1 * r2 + 5.0 * self.k2 * r2 * r2;
            if df <= 0.0 {
                break;
            }
            let step = f / df;
            r -= step;
            if step.abs() < 1e-12 {
                break;
            }
        }
        let s = r / rd;
        Point2::new(xd * s * k.fx + k.cx, yd * s * k.fy + k.cy)
    }

    /// [`undistort`](Self::undistort) for an `f32` keypoint.
    pub fn undistort_keypoint(&self, k: &Intrinsics, kp: [f32; 2]) -> [f32; 2] {
        if self.is_none() {
            return kp;
        }
        let p = self.undistort(k, &Point2::new(kp[0] as f64, kp[1] as f64));
        [p.x as f32, p.y as f32]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Intrinsics {
        Intrinsics::new(525.0, 525.0, 320.0, 240.0, 640, 480).unwrap()
    }

    #[test]
    fn undistort_inverts_distort_over_the_image() {
        let k = cam();
        for d in [
            RadialDistortion::new(-0.1, 0.0),
            RadialDistortion::new(0.2, -0.2),
            RadialDistortion::new(-0.25, 0.05),
        ] {
            d.validate(&k).unwrap();
            for u in (0..640).step_by(37) {
                for v in (0..480).step_by(29) {
                    let ideal = Point2::new(u as f64, v as f64);
                    let obs = d.distort(&k, &ideal);
                    let back = d.undistort(&k, &obs);
                    assert!((back - ideal).norm() < 1e-6, "{d:?} {ideal:?} {back:?}");
                }
            }
        }
    }

    #[test]
    fn barrel_distortion_pulls_points_towards_the_centre() {
        let k = cam();
        let d = RadialDistortion::new(-0.1, 0.0);
        let corner = Point2::new(639.0, 479.0);
        let obs = d.distort(&k, &corner);
        assert!(obs.x < corner.x && obs.y < corner.y);
        // At the principal point nothing moves; no distortion is the identity.
        let c = Point2::new(320.0, 240.0);
        assert_eq!(d.distort(&k, &c), c);
        assert_eq!(RadialDistortion::NONE.undistort(&k, &corner), corner);
        assert_eq!(
            RadialDistortion::NONE.undistort_keypoint(&k, [1.5, 2.5]),
            [1.5, 2.5]
        );
    }

    #[test]
    fn models_that_fold_over_or_are_not_finite_are_refused() {
        let k = cam();
        assert!(matches!(
            RadialDistortion::new(-2.0, 0.0).validate(&k),
            Err(DistortionError::NotInvertible { .. })
        ));
        assert!(matches!(
            RadialDistortion::new(f64::NAN, 0.0).validate(&k),
            Err(DistortionError::NonFinite { .. })
        ));
        RadialDistortion::NONE.validate(&k).unwrap();
    }
}
