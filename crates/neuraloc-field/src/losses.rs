//! The training losses of the paper (section III-A), each with its hand-written gradient.
//!
//! Geometry: colour and depth squared errors on rendered rays, the SDF loss on samples inside
//! the truncation band around the measured depth and the free-space loss on samples in front
//! of it (after Neural-RGBD; `sigma` is in truncation units, so `z + sigma tr` is the surface
//! the sample predicts). Semantics: `1 - cos` distillation for descriptors and context, and
//! the similarity-distribution alignment `KL(softmax(p2D / t) || softmax(p3D / t))` over the
//! keypoints of one frame.
//!
//! Every function evaluates one ray (or one frame's keypoints), returns the unweighted term and
//! accumulates `scale * d term` into the gradient buffer, so the trainer sets
//! `scale = lambda / batch size` and can work on rays in parallel.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Weights of the loss terms (the paper's values).
///
/// Paper: 0.5, 1.0, 5000, 10; 1.0 and 0.01. The field docs are the descriptions that
/// `neuraloc config print` shows for `[train.loss]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LossWeights {
    /// Colour loss weight.
    pub colour: f32,
    /// Depth loss weight.
    pub depth: f32,
    /// SDF loss weight (inside the truncation band).
    pub sdf: f32,
    /// Free-space loss weight (in front of the truncation band).
    pub free_space: f32,
    /// Descriptor and context distillation weight (lambda_dis).
    pub distill: f32,
    /// KL loss weight aligning the 2D-3D similarity distributions.
    pub kl: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            colour: 0.5,
            depth: 1.0,
            sdf: 5000.0,
            free_space: 10.0,
            distill: 1.0,
            kl: 0.01,
        }
    }
}

/// `sum (pred - target)^2`; accumulates `scale * 2 (pred - target)` into `d_pred`.
pub fn squared_error(pred: &[f32], target: &[f32], scale: f32, d_pred: &mut [f32]) -> f32 {
    let mut loss = 0.0;
    for ((p, t), d) in pred.iter().zip(target).zip(d_pred.iter_mut()) {
        let e = p - t;
        loss += e * e;
        *d += scale * 2.0 * e;
    }
    loss
}

/// The two SDF terms of one ray.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SdfTerms {
    /// Mean of `(z + sigma tr - D)^2` over the samples with `|z - D| < tr` (m^2).
    pub sdf: f32,
    /// Mean of `(sigma - 1)^2` over the samples with `z < D - tr`.
    pub free_space: f32,
}

/// SDF and free-space losses of one ray with measured depth `depth > 0`, samples `z` and
/// predictions `sigma` (truncation units); accumulates
/// `scale_sdf * d sdf + scale_fs * d free_space` into `d_sigma`.
pub fn sdf_losses(
    z: &[f32],
    sigma: &[f32],
    depth: f32,
    tr: f32,
    scale_sdf: f32,
    scale_fs: f32,
    d_sigma: &mut [f32],
) -> SdfTerms {
    let (mut n_sdf, mut n_fs) = (0usize, 0usize);
    for &zi in z {
        if zi < depth - tr {
            n_fs += 1;
        } else if (zi - depth).abs() < tr {
            n_sdf += 1;
        }
    }
    let inv_sdf = 1.0 / n_sdf.max(1) as f32;
    let inv_fs = 1.0 / n_fs.max(1) as f32;
    let mut terms = SdfTerms::default();
    for i in 0..z.len() {
        if z[i] < depth - tr {
            let e = sigma[i] - 1.0;
            terms.free_space += e * e * inv_fs;
            d_sigma[i] += scale_fs * 2.0 * e * inv_fs;
        } else if (z[i] - depth).abs() < tr {
            let e = z[i] + sigma[i] * tr - depth;
            terms.sdf += e * e * inv_sdf;
            d_sigma[i] += scale_sdf * 2.0 * e * tr * inv_sdf;
        }
    }
    terms
}

/// `1 - cos(pred, target)`; accumulates `scale * d/d pred` into `d_pred`. A zero vector has
/// no direction: it scores 1 and gets no gradient.
pub fn cosine_distance(pred: &[f32], target: &[f32], scale: f32, d_pred: &mut [f32]) -> f32 {
    let (mut pp, mut tt, mut pt) = (0.0f32, 0.0f32, 0.0f32);
    for (p, t) in pred.iter().zip(target) {
        pp += p * p;
        tt += t * t;
        pt += p * t;
    }
    if pp <= 1e-20 || tt <= 1e-20 {
        return 1.0;
    }
    let (np, nt) = (pp.sqrt(), tt.sqrt());
    let cos = pt / (np * nt);
    // d cos / d p = t / (|p||t|) - cos p / |p|^2; the loss is 1 - cos.
    let a = 1.0 / (np * nt);
    let b = cos / pp;
    for ((p, t), d) in pred.iter().zip(target).zip(d_pred.iter_mut()) {
        *d -= scale * (t * a - p * b);
    }
    1.0 - cos
}

/// Normalises the rows of `x` (`m x dim`) into `out`, returning each row's norm.
fn normalise_rows(x: &[f32], dim: usize, out: &mut [f32]) -> Vec<f32> {
    x.chunks_exact(dim)
        .zip(out.chunks_exact_mut(dim))
        .map(|(r, o)| {
            let n = r.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            for (a, b) in o.iter_mut().zip(r) {
                *a = b / n;
            }
            n
        })
        .collect()
}

/// Dot product in four independent lanes, so the compiler can vectorise it.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// Log-softmax of `logits` into `out`.
fn log_softmax(logits: &[f32], out: &mut [f32]) {
    let m = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let lse = m + logits.iter().map(|l| (l - m).exp()).sum::<f32>().ln();
    for (o, l) in out.iter_mut().zip(logits) {
        *o = l - lse;
    }
}

/// Similarity-distribution alignment over `m` keypoints of one frame: the mean over `i` of
/// `KL(softmax(cos(g2d_i, g2d_j) / t) || softmax(cos(g3d_i, g2d_j) / t))`, where `g3d` are the
/// rendered descriptors and `g2d` the extracted ones (both `m x dim`, any norm). Accumulates
/// `scale * d/d g3d` into `d_g3d`.
pub fn similarity_kl(
    g3d: &[f32],
    g2d: &[f32],
    dim: usize,
    temperature: f32,
    scale: f32,
    d_g3d: &mut [f32],
) -> f32 {
    let m = g2d.len() / dim;
    if m == 0 {
        return 0.0;
    }
    let mut h2 = vec![0.0; m * dim];
    let mut h3 = vec![0.0; m * dim];
    normalise_rows(g2d, dim, &mut h2);
    let n3 = normalise_rows(g3d, dim, &mut h3);
    let inv_t = 1.0 / temperature;
    // Rows are independent (row i of the gradient depends on keypoint i only): parallel over
    // rows, per-row results summed in order so the value does not depend on the threads.
    let per_row: Vec<f32> = d_g3d
        .par_chunks_mut(dim)
        .enumerate()
        .map_init(
            || {
                (
                    vec![0.0; m],
                    vec![0.0; m],
                    vec![0.0; m],
                    vec![0.0; m],
                    vec![0.0; dim],
                )
            },
            |(l2, l3, lp, lq, d_h), (i, d_row)| {
                let a2 = &h2[i * dim..(i + 1) * dim];
                let a3 = &h3[i * dim..(i + 1) * dim];
                for j in 0..m {
                    let b = &h2[j * dim..(j + 1) * dim];
                    l2[j] = inv_t * dot(a2, b);
                    l3[j] = inv_t * dot(a3, b);
                }
                log_softmax(l2, lp);
                log_softmax(l3, lq);
                let mut kl = 0.0;
                d_h.fill(0.0);
                for j in 0..m {
                    let p = lp[j].exp();
                    kl += p * (lp[j] - lq[j]);
                    // d KL / d logit3_j = q_j - p_j; d logit3_j / d h3_i = h2_j / t.
                    let g = (lq[j].exp() - p) * inv_t;
                    for (d, b) in d_h.iter_mut().zip(&h2[j * dim..(j + 1) * dim]) {
                        *d += g * b;
                    }
                }
                // Through the normalisation h = g / |g|: dg = (dh - h (h . dh)) / |g|.
                let hd = dot(a3, d_h);
                let s = scale / (m as f32 * n3[i]);
                for ((d, h), dh) in d_row.iter_mut().zip(a3).zip(d_h.iter()) {
                    *d += s * (dh - h * hd);
                }
                kl
            },
        )
        .collect();
    let total: f32 = per_row.iter().sum();
    total / m as f32
}

/// Finite-difference helpers for the gradient checks of this crate's rendering and losses.
#[cfg(test)]
pub(crate) mod fd {
    /// Central differences of `f` at `x`, step `h`, evaluated in f64 for the objective.
    pub fn central_difference(x: &[f32], h: f32, f: impl Fn(&[f32]) -> f64) -> Vec<f32> {
        let mut x = x.to_vec();
        (0..x.len())
            .map(|i| {
                let v = x[i];
                x[i] = v + h;
                let up = f(&x);
                x[i] = v - h;
                let down = f(&x);
                x[i] = v;
                ((up - down) / (2.0 * h as f64)) as f32
            })
            .collect()
    }

    /// Asserts `analytic` matches `numeric` within `tol` relative to the largest gradient.
    pub fn assert_close(analytic: &[f32], numeric: &[f32], tol: f32, what: &str) {
        assert_eq!(analytic.len(), numeric.len());
        let scale = numeric.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        assert!(
            numeric.iter().any(|v| v.abs() > 1e-4),
            "{what}: the objective does not depend on its input"
        );
        for (i, (a, n)) in analytic.iter().zip(numeric).enumerate() {
            assert!(
                (a - n).abs() <= tol * scale,
                "{what}[{i}]: analytic {a} vs numeric {n} (scale {scale})"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::fd::{assert_close, central_difference};
    use super::*;

    fn pseudo(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let x = (i as u32).wrapping_mul(2654435761).wrapping_add(seed * 97) % 1000;
                x as f32 / 500.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn squared_error_gradient() {
        let p = pseudo(5, 1);
        let t = pseudo(5, 2);
        let mut d = vec![0.0; 5];
        squared_error(&p, &t, 0.5, &mut d);
        let num = central_difference(&p, 1e-3, |x| {
            0.5 * squared_error(x, &t, 0.0, &mut [0.0; 5]) as f64
        });
        assert_close(&d, &num, 1e-3, "squared error");
    }

    #[test]
    fn sdf_losses_gradient_and_masks() {
        let tr = 0.1;
        let depth = 1.5;
        let z: Vec<f32> = (0..16).map(|i| 1.0 + 0.05 * i as f32 + 0.003).collect();
        let sigma = pseudo(16, 3);
        let mut d = vec![0.0; 16];
        let terms = sdf_losses(&z, &sigma, depth, tr, 5000.0, 10.0, &mut d);
        assert!(terms.sdf > 0.0 && terms.free_space > 0.0);
        let num = central_difference(&sigma, 1e-3, |s| {
            let t = sdf_losses(&z, s, depth, tr, 0.0, 0.0, &mut [0.0; 16]);
            5000.0 * t.sdf as f64 + 10.0 * t.free_space as f64
        });
        assert_close(&d, &num, 2e-3, "sdf + free space");
        // Samples behind the band are not supervised.
        assert!(z.iter().zip(&d).all(|(z, d)| *z < depth + tr || *d == 0.0));
        // The exact truncated SDF scores zero.
        let exact: Vec<f32> = z.iter().map(|z| ((depth - z) / tr).min(1.0)).collect();
        let t = sdf_losses(&z, &exact, depth, tr, 1.0, 1.0, &mut [0.0; 16]);
        assert!(t.sdf < 1e-10 && t.free_space < 1e-10, "{t:?}");
    }

    #[test]
    fn cosine_distance_gradient() {
        let p = pseudo(8, 4);
        let t = pseudo(8, 5);
        let mut d = vec![0.0; 8];
        let l = cosine_distance(&p, &t, 1.0, &mut d);
        assert!((0.0..=2.0).contains(&l));
        let num = central_difference(&p, 1e-3, |x| {
            cosine_distance(x, &t, 0.0, &mut [0.0; 8]) as f64
        });
        assert_close(&d, &num, 2e-3, "cosine");
        let mut d = vec![0.0; 8];
        assert!(cosine_distance(&p, &p, 1.0, &mut d) < 1e-6);
    }

    #[test]
    fn kl_gradient() {
        let (m, dim) = (6, 5);
        let g3 = pseudo(m * dim, 6);
        let g2 = pseudo(m * dim, 7);
        let mut d = vec![0.0; m * dim];
        let kl = similarity_kl(&g3, &g2, dim, 0.2, 1.0, &mut d);
        assert!(kl > 0.0);
        let num = central_difference(&g3, 1e-3, |x| {
            similarity_kl(x, &g2, dim, 0.2, 0.0, &mut vec![0.0; m * dim]) as f64
        });
        assert_close(&d, &num, 3e-3, "kl");
        // Identical descriptors (up to scale) align perfectly.
        let scaled: Vec<f32> = g2.iter().map(|v| 3.0 * v).collect();
        let kl = similarity_kl(&scaled, &g2, dim, 0.2, 1.0, &mut vec![0.0; m * dim]);
        assert!(kl.abs() < 1e-5, "{kl}");
    }
}
