//! Where along a ray the field is evaluated.
//!
//! Training rays get a fixed number of samples (so that a batch is one contiguous
//! `rays x samples` block): stratified samples over the free space in front of the measured
//! surface plus stratified samples in a band around the measured depth, as Co-SLAM does. The
//! band is where the SDF and depth losses live and where the bell-shaped rendering weight is
//! non-zero, so it gets a dense share of the budget. Rays without a valid depth spend the whole
//! budget on stratified samples over `[near, far]`.
//!
//! Depths here are distances along a unit direction, in metres.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// How many samples a training ray gets, and where.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SamplingConfig {
    /// Stratified samples between `near` and the end of the surface band (or `far`).
    pub n_stratified: usize,
    /// Stratified samples in `[depth - surface_half_width, depth + surface_half_width]`.
    pub n_surface: usize,
    /// Half width of the surface band, metres (by default the SDF truncation distance).
    pub surface_half_width: f32,
}

impl SamplingConfig {
    /// Samples per ray: the same for every ray, valid depth or not.
    pub fn samples_per_ray(&self) -> usize {
        self.n_stratified + self.n_surface
    }
}

/// `true` when `depth` is a usable measurement (finite and positive).
#[inline]
pub fn is_valid_depth(depth: f32) -> bool {
    depth.is_finite() && depth > 0.0
}

/// Fills `out` (length `samples_per_ray()`) with sorted sample distances along one training ray.
///
/// `near < far` bound the stratified samples of a ray without depth; a ray with depth `d`
/// samples `[near, d + half_width]` stratified (nothing behind the band is supervised, so samples
/// there would be wasted) and the band around `d` densely.
pub fn sample_training_ray<R: Rng>(
    cfg: &SamplingConfig,
    near: f32,
    far: f32,
    depth: f32,
    rng: &mut R,
    out: &mut [f32],
) {
    debug_assert_eq!(out.len(), cfg.samples_per_ray());
    if is_valid_depth(depth) && cfg.n_surface > 0 {
        let lo = (depth - cfg.surface_half_width).max(near);
        let hi = depth + cfg.surface_half_width;
        stratified(near, hi.max(near + 1e-4), rng, &mut out[..cfg.n_stratified]);
        stratified(lo, hi, rng, &mut out[cfg.n_stratified..]);
        out.sort_unstable_by(f32::total_cmp);
    } else {
        stratified(near, far, rng, out);
    }
}

/// Jittered samples, one uniformly in each of `out.len()` equal bins of `[lo, hi]`: sorted.
pub fn stratified<R: Rng>(lo: f32, hi: f32, rng: &mut R, out: &mut [f32]) {
    let n = out.len();
    if n == 0 {
        return;
    }
    let step = (hi - lo) / n as f32;
    for (i, z) in out.iter_mut().enumerate() {
        let u: f32 = rng.gen();
        *z = lo + (i as f32 + u) * step;
    }
}

/// Evenly spaced bin centres over `[lo, hi]` (deterministic, for inference).
pub fn uniform(lo: f32, hi: f32, out: &mut [f32]) {
    let n = out.len();
    let step = (hi - lo) / n.max(1) as f32;
    for (i, z) in out.iter_mut().enumerate() {
        *z = lo + (i as f32 + 0.5) * step;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn cfg() -> SamplingConfig {
        SamplingConfig {
            n_stratified: 16,
            n_surface: 8,
            surface_half_width: 0.1,
        }
    }

    #[test]
    fn training_samples_are_sorted_and_cover_the_band() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut z = vec![0.0; 24];
        sample_training_ray(&cfg(), 0.2, 5.0, 2.0, &mut rng, &mut z);
        assert!(z.windows(2).all(|w| w[0] <= w[1]));
        assert!(z[0] >= 0.2 && *z.last().unwrap() <= 2.1);
        let in_band = z.iter().filter(|&&v| (v - 2.0).abs() <= 0.1).count();
        assert!(in_band >= 8, "{in_band} samples in the band");
    }

    #[test]
    fn rays_without_depth_sample_near_to_far() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut z = vec![0.0; 24];
        sample_training_ray(&cfg(), 0.2, 5.0, 0.0, &mut rng, &mut z);
        assert!(z.windows(2).all(|w| w[0] <= w[1]));
        assert!(z[0] >= 0.2 && z[0] < 0.2 + 4.8 / 24.0);
        assert!(z[23] > 5.0 - 4.8 / 24.0 && z[23] <= 5.0);
        sample_training_ray(&cfg(), 0.2, 5.0, f32::NAN, &mut rng, &mut z);
        assert!(z.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn sampling_is_seeded() {
        let draw = |seed: u64| {
            let mut z = vec![0.0; 24];
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            sample_training_ray(&cfg(), 0.2, 5.0, 1.5, &mut rng, &mut z);
            z
        };
        assert_eq!(draw(9), draw(9));
        assert_ne!(draw(9), draw(10));
    }
}
