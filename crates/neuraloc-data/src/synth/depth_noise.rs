//! A depth sensor's errors for the synthetic scenes, applied to the exact rendered z-depth:
//! depth-dependent Gaussian noise, the disparity quantisation of a structured-light or stereo
//! sensor (its depth steps grow with z^2), and no measurement (0) beyond the sensor's range or
//! where the surface is seen at a grazing angle. [`DepthNoise::kinect`] approximates a Kinect v1
//! (Khoshelham and Elberink 2012: sigma about 1.5 mm z^2, 1/8-pixel disparity steps of a 580 px
//! focal with a 7.5 cm baseline).
//!
//! The noise of a pixel is a pure function of (seed, frame, pixel): the same frame always gets
//! the same noise, whichever thread renders it.

use serde::{Deserialize, Serialize};

use super::render::DepthSamples;
use crate::error::{DataError, Result};

/// Disparity quantisation: depth is measured as `focal_baseline / z` pixels of disparity, in
/// steps of `1 / steps_per_pixel` pixel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Disparity {
    /// Focal length (pixels) times baseline (metres) of the sensor.
    pub focal_baseline: f64,
    pub steps_per_pixel: f64,
}

impl Disparity {
    /// The measurable depth nearest to `z` (metres); 0.0 when it has no disparity step.
    pub fn quantise(&self, z: f64) -> f64 {
        let steps = (self.focal_baseline / z * self.steps_per_pixel).round();
        if steps >= 1.0 {
            self.focal_baseline * self.steps_per_pixel / steps
        } else {
            0.0
        }
    }

    /// The depth step at `z` (metres): the distance between neighbouring measurable depths.
    pub fn step(&self, z: f64) -> f64 {
        z * z / (self.focal_baseline * self.steps_per_pixel)
    }
}

/// A depth sensor model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthNoise {
    /// Standard deviation of the depth error at z: `sigma_constant + sigma_quadratic * z^2`
    /// (metres, z in metres).
    pub sigma_constant: f64,
    pub sigma_quadratic: f64,
    /// Quantisation after the noise; `None`: continuous depth.
    pub disparity: Option<Disparity>,
    /// Surfaces nearer than this (metres) give no measurement.
    pub min_range: f64,
    /// Surfaces farther than this (metres) give no measurement.
    pub max_range: f64,
    /// Angle between the ray and the surface normal (degrees) beyond which there is no
    /// measurement: the projected pattern does not come back from grazing surfaces.
    pub max_incidence_deg: f64,
}

impl DepthNoise {
    /// A Kinect v1 (structured light, 640x480 depth at 580 px focal, 7.5 cm baseline).
    pub fn kinect() -> Self {
        Self {
            sigma_constant: 0.0,
            sigma_quadratic: 0.0015,
            disparity: Some(Disparity {
                focal_baseline: 580.0 * 0.075,
                steps_per_pixel: 8.0,
            }),
            min_range: 0.4,
            max_range: 5.0,
            max_incidence_deg: 78.0,
        }
    }

    /// Standard deviation (metres) of the Gaussian error at depth `z`.
    pub fn sigma(&self, z: f64) -> f64 {
        self.sigma_constant + self.sigma_quadratic * z * z
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(DataError::Setting(format!("depth noise: {what}")));
        let sigma_ok = self.sigma_constant >= 0.0
            && self.sigma_quadratic >= 0.0
            && (self.sigma_constant + self.sigma_quadratic).is_finite();
        if !sigma_ok {
            return bad("the noise's sigma must be finite and not negative");
        }
        if !(self.min_range >= 0.0 && self.max_range > self.min_range && self.max_range.is_finite())
        {
            return bad("the range must satisfy 0 <= min_range < max_range");
        }
        if !(self.max_incidence_deg > 0.0 && self.max_incidence_deg <= 90.0) {
            return bad("max_incidence_deg must be in (0, 90]");
        }
        if let Some(d) = &self.disparity {
            let ok = d.focal_baseline > 0.0
                && d.steps_per_pixel > 0.0
                && (d.focal_baseline * d.steps_per_pixel).is_finite();
            if !ok {
                return bad("the disparity's focal_baseline and steps_per_pixel must be positive");
            }
        }
        Ok(())
    }

    /// The sensor's depth (metres, 0.0 = no measurement) for exact samples of frame `frame`.
    pub fn apply(&self, seed: u64, frame: u64, exact: &DepthSamples) -> Vec<f32> {
        let min_cos = self.max_incidence_deg.to_radians().cos();
        exact
            .depth
            .iter()
            .zip(&exact.incidence)
            .enumerate()
            .map(|(i, (&z, &cos))| {
                let z = z as f64;
                if z <= 0.0 || z < self.min_range || z > self.max_range || (cos as f64) < min_cos {
                    return 0.0;
                }
                let noisy = z + self.sigma(z) * gaussian(seed, frame, i as u64);
                let measured = match &self.disparity {
                    Some(d) if noisy > 0.0 => d.quantise(noisy),
                    Some(_) => 0.0,
                    None => noisy.max(0.0),
                };
                measured as f32
            })
            .collect()
    }
}

/// SplitMix64's finaliser: a well-mixed 64-bit hash of a counter.
#[inline]
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A standard normal sample for (seed, frame, pixel), by Box-Muller from two hashed uniforms.
fn gaussian(seed: u64, frame: u64, pixel: u64) -> f64 {
    let h = mix(mix(mix(seed) ^ frame) ^ pixel);
    let h2 = mix(h);
    // u1 in (0, 1] so that its logarithm is finite.
    let u1 = ((h >> 11) + 1) as f64 / (1u64 << 53) as f64;
    let u2 = (h2 >> 11) as f64 / (1u64 << 53) as f64;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_has_unit_variance() {
        let n = 20000;
        let xs: Vec<f64> = (0..n).map(|i| gaussian(3, 1, i)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
    }

    #[test]
    fn quantised_depths_sit_on_disparity_steps() {
        let d = DepthNoise::kinect().disparity.unwrap();
        for z in [0.5, 1.0, 2.345, 4.0] {
            let q = d.quantise(z);
            assert!((q - z).abs() <= 0.5 * d.step(z) * 1.01, "{z} -> {q}");
            assert_eq!(d.quantise(q), q);
        }
    }

    #[test]
    fn kinect_is_valid_and_bad_settings_are_refused() {
        assert!(DepthNoise::kinect().validate().is_ok());
        let mut n = DepthNoise::kinect();
        n.max_range = 0.1;
        assert!(n.validate().is_err());
        let mut n = DepthNoise::kinect();
        n.sigma_quadratic = f64::NAN;
        assert!(n.validate().is_err());
    }
}
