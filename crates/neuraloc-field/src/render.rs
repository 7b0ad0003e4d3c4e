//! SDF volume rendering along one ray (paper Eq. 2-5, after Neural-RGBD): forward and backward.
//!
//! The field predicts `sigma`, the signed distance in units of the truncation distance `tr`
//! (metric SDF = `sigma * tr`, as in the paper's SDF loss). Each sample gets the bell-shaped
//! weight `w = sigmoid(k sigma) sigmoid(-k sigma)`, `k = 1 / tr`, which peaks on the surface
//! and vanishes away from it. As in Co-SLAM, samples more than `surface_cutoff` metres behind the
//! first sign change of `sigma` are dropped (a second surface behind the first must not pull
//! the rendered depth), and the weights are normalised to sum to one. Any per-sample quantity
//! (depth, colour, a hidden activation vector) is rendered as the weighted sum.
//!
//! Because the normalised weights sum to one, rendering the input of a linear layer and
//! applying the layer once per ray equals rendering its output; the field relies on this.

use serde::{Deserialize, Serialize};

/// Keeps the normalisation finite when every weight underflows (a ray that sees no surface).
const WEIGHT_EPS: f32 = 1e-8;

/// Rendering parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RenderConfig {
    /// `k` in `sigmoid(k sigma) sigmoid(-k sigma)`; `1 / tr` in the paper.
    pub sharpness: f32,
    /// Metres behind the first zero crossing beyond which samples get no weight.
    pub surface_cutoff: f32,
}

impl RenderConfig {
    /// The paper's weights for truncation distance `tr` (metres).
    pub fn for_truncation(tr: f32) -> Self {
        Self {
            sharpness: 1.0 / tr,
            surface_cutoff: tr,
        }
    }
}

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Computes the normalised weights `w_norm` of one ray's samples (sorted distances `z`,
/// predictions `sigma`) and returns the normaliser `sum_i w_i + eps` needed by the backward.
pub fn weights_forward(cfg: &RenderConfig, sigma: &[f32], z: &[f32], w_norm: &mut [f32]) -> f32 {
    let n = sigma.len();
    debug_assert!(z.len() == n && w_norm.len() == n);
    // First sign change from outside (+) to inside (-): the first surface the ray meets.
    let mut z_cut = f32::INFINITY;
    for i in 1..n {
        if sigma[i - 1] > 0.0 && sigma[i] <= 0.0 {
            z_cut = z[i - 1] + cfg.surface_cutoff;
            break;
        }
    }
    let mut sum = WEIGHT_EPS;
    for i in 0..n {
        let w = if z[i] < z_cut {
            let a = sigmoid(cfg.sharpness * sigma[i]);
            a * (1.0 - a)
        } else {
            0.0
        };
        w_norm[i] = w;
        sum += w;
    }
    let inv = 1.0 / sum;
    for w in w_norm.iter_mut() {
        *w *= inv;
    }
    sum
}

/// Backward of [`weights_forward`]: given `d_wnorm = dL/dw_norm`, accumulates `dL/dsigma` into
/// `d_sigma`. The surface cut-off is piecewise constant and has no gradient.
pub fn weights_backward(
    cfg: &RenderConfig,
    sigma: &[f32],
    w_norm: &[f32],
    sum: f32,
    d_wnorm: &[f32],
    d_sigma: &mut [f32],
) {
    let dot: f32 = w_norm.iter().zip(d_wnorm).map(|(w, g)| w * g).sum();
    let inv = 1.0 / sum;
    for i in 0..sigma.len() {
        if w_norm[i] == 0.0 {
            continue;
        }
        let d_w = (d_wnorm[i] - dot) * inv;
        let a = sigmoid(cfg.sharpness * sigma[i]);
        let w = w_norm[i] * sum;
        // d/ds [a(1-a)] with a = sigmoid(k s) is k a (1-a) (1-2a).
        d_sigma[i] += d_w * cfg.sharpness * w * (1.0 - 2.0 * a);
    }
}

/// Renders `values` (`n x dim`, row per sample) with weights `w` into `out` (`dim`).
pub fn render(w: &[f32], values: &[f32], dim: usize, out: &mut [f32]) {
    debug_assert!(values.len() == w.len() * dim && out.len() == dim);
    out.fill(0.0);
    for (wi, row) in w.iter().zip(values.chunks_exact(dim)) {
        if *wi == 0.0 {
            continue;
        }
        for (o, v) in out.iter_mut().zip(row) {
            *o += wi * v;
        }
    }
}

/// Backward of [`render`]: accumulates `dL/dw` into `d_w` and, when given, `dL/dvalues` into
/// `d_values` (`n x dim`).
pub fn render_backward(
    w: &[f32],
    values: &[f32],
    dim: usize,
    d_out: &[f32],
    d_w: &mut [f32],
    mut d_values: Option<&mut [f32]>,
) {
    for (i, row) in values.chunks_exact(dim).enumerate() {
        d_w[i] += row.iter().zip(d_out).map(|(v, g)| v * g).sum::<f32>();
        if let Some(dv) = d_values.as_deref_mut() {
            for (d, g) in dv[i * dim..(i + 1) * dim].iter_mut().zip(d_out) {
                *d += w[i] * g;
            }
        }
    }
}

/// Renders the scalar `z` (the depth) with weights `w`.
pub fn render_depth(w: &[f32], z: &[f32]) -> f32 {
    w.iter().zip(z).map(|(w, z)| w * z).sum()
}

/// The distance at which `sigma` first crosses zero from outside to inside, linearly
/// interpolated between the two samples around it; `None` when it never does.
pub fn first_crossing(sigma: &[f32], z: &[f32]) -> Option<f32> {
    for i in 1..sigma.len() {
        let (a, b) = (sigma[i - 1], sigma[i]);
        if a > 0.0 && b <= 0.0 {
            let t = a / (a - b);
            return Some(z[i - 1] + t * (z[i] - z[i - 1]));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::losses::fd::central_difference;

    fn setup() -> (RenderConfig, Vec<f32>, Vec<f32>) {
        let cfg = RenderConfig::for_truncation(0.1);
        let z: Vec<f32> = (0..12).map(|i| 1.0 + 0.05 * i as f32).collect();
        // A surface at 1.27 m seen head-on; sigma in truncation units.
        let sigma: Vec<f32> = z
            .iter()
            .map(|z| ((1.27 - z) / 0.1_f32).clamp(-1.0, 1.0))
            .collect();
        (cfg, z, sigma)
    }

    #[test]
    fn weights_sum_to_one_and_peak_at_the_surface() {
        let (cfg, z, sigma) = setup();
        let mut w = vec![0.0; z.len()];
        weights_forward(&cfg, &sigma, &z, &mut w);
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        let d = render_depth(&w, &z);
        assert!((d - 1.27).abs() < 0.03, "rendered depth {d}");
        let c = first_crossing(&sigma, &z).unwrap();
        assert!((c - 1.27).abs() < 1e-4);
    }

    #[test]
    fn a_second_surface_behind_the_first_gets_no_weight() {
        let (cfg, z, mut sigma) = setup();
        // Free space again after the first surface, then another surface at the end.
        sigma[9] = 0.5;
        sigma[10] = 0.0;
        sigma[11] = -0.5;
        let mut w = vec![0.0; z.len()];
        weights_forward(&cfg, &sigma, &z, &mut w);
        assert_eq!(&w[9..], &[0.0, 0.0, 0.0]);
    }

    /// Finite differences through weights + rendering of depth and a 3-vector.
    #[test]
    fn render_gradients_match_finite_differences() {
        let (cfg, z, sigma0) = setup();
        let n = z.len();
        let dim = 3;
        let values0: Vec<f32> = (0..n * dim)
            .map(|i| ((i * 37 % 11) as f32) * 0.1 - 0.4)
            .collect();
        let g_depth = 0.7f32;
        let g_vec = [0.3f32, -1.1, 0.5];
        // Scalar objective L = g_depth * depth + g_vec . rendered.
        let objective = |sigma: &[f32], values: &[f32]| -> f64 {
            let mut w = vec![0.0; n];
            weights_forward(&cfg, sigma, &z, &mut w);
            let mut out = vec![0.0; dim];
            render(&w, values, dim, &mut out);
            g_depth as f64 * render_depth(&w, &z) as f64
                + out
                    .iter()
                    .zip(&g_vec)
                    .map(|(a, b)| (*a * *b) as f64)
                    .sum::<f64>()
        };
        let mut w = vec![0.0; n];
        let sum = weights_forward(&cfg, &sigma0, &z, &mut w);
        let mut d_w = vec![0.0; n];
        let mut d_values = vec![0.0; n * dim];
        for i in 0..n {
            d_w[i] += g_depth * z[i];
        }
        render_backward(&w, &values0, dim, &g_vec, &mut d_w, Some(&mut d_values));
        let mut d_sigma = vec![0.0; n];
        weights_backward(&cfg, &sigma0, &w, sum, &d_w, &mut d_sigma);

        // The kernels run in f32: a 3e-3 step keeps their rounding (~1e-7 of an O(1) objective)
        // below 1% of the largest gradient.
        let num_sigma = central_difference(&sigma0, 3e-3, |s| objective(s, &values0));
        let num_values = central_difference(&values0, 3e-3, |v| objective(&sigma0, v));
        crate::losses::fd::assert_close(&d_sigma, &num_sigma, 1e-2, "d sigma");
        crate::losses::fd::assert_close(&d_values, &num_values, 1e-2, "d values");
    }
}
