//! Tests of the hash encoding: a naive f64 reference, continuity across cell borders,
//! finite-difference checks of both gradients, thread-count independence, bad input.

use super::*;
use crate::gradcheck::{check_gradient, on_threads, test_weights, weighted_sum};

fn room() -> Aabb {
    Aabb::new([-1.0, -0.5, 0.2], [1.2, 0.7, 1.0]).unwrap()
}

/// Small tables so that both dense and hashed levels occur, and big init values so that the
/// point gradient is not lost in f32 rounding.
fn small_config() -> HashGridConfig {
    HashGridConfig {
        levels: 6,
        log2_table_size: 10,
        base_resolution: 4,
        finest_cell_size: 0.05,
        init_range: 1.0,
    }
}

fn points_in(b: &Aabb, n: usize, seed: u64, spill: f32) -> Vec<f32> {
    let w = test_weights(n * 3, seed);
    let e = b.extent();
    w.chunks_exact(3)
        .flat_map(|p| (0..3).map(move |a| b.min[a] + (p[a] * (0.5 + spill) + 0.5) * e[a]))
        .collect()
}

/// The encoding written from the definitions, in f64, point by point.
fn naive_encode(g: &HashGrid, p: [f32; 3]) -> Vec<f64> {
    let c = g.config();
    let b = g.bounds();
    let max_extent = f64::from(b.max_extent());
    let finest = (max_extent / f64::from(c.finest_cell_size)).max(f64::from(c.base_resolution));
    let growth = (finest / f64::from(c.base_resolution)).powf(1.0 / (c.levels - 1) as f64);
    let mut out = Vec::new();
    let mut offset = 0usize;
    for l in 0..c.levels {
        let scale = f64::from(c.base_resolution) * growth.powi(l as i32) / max_extent;
        let mut dims = [0u64; 3];
        let mut cell = [0u64; 3];
        let mut frac = [0f64; 3];
        for a in 0..3 {
            let extent = f64::from(b.max[a]) - f64::from(b.min[a]);
            dims[a] = (extent * scale).ceil().max(1.0) as u64 + 1;
            let q = f64::from(p[a].clamp(b.min[a], b.max[a]));
            let pos = ((q - f64::from(b.min[a])) * scale).min((dims[a] - 1) as f64);
            let ci = (pos.floor() as u64).min(dims[a] - 2);
            cell[a] = ci;
            frac[a] = pos - ci as f64;
        }
        let dense_size = dims[0] * dims[1] * dims[2];
        let table = 1u64 << c.log2_table_size;
        let size = dense_size.min(table);
        let mut f = [0f64; 2];
        for dz in 0..2u64 {
            for dy in 0..2u64 {
                for dx in 0..2u64 {
                    let v = [cell[0] + dx, cell[1] + dy, cell[2] + dz];
                    let idx = if dense_size <= table {
                        v[0] + v[1] * dims[0] + v[2] * dims[0] * dims[1]
                    } else {
                        ((v[0] ^ (v[1] * 2_654_435_761) ^ (v[2] * 805_459_861)) % (1u64 << 32))
                            % table
                    };
                    let w = [1.0 - frac[0], frac[0]][dx as usize]
                        * [1.0 - frac[1], frac[1]][dy as usize]
                        * [1.0 - frac[2], frac[2]][dz as usize];
                    for (k, fk) in f.iter_mut().enumerate() {
                        *fk += w * f64::from(g.params()[(offset + idx as usize) * 2 + k]);
                    }
                }
            }
        }
        out.extend_from_slice(&f);
        offset += size as usize;
    }
    out
}

#[test]
fn matches_the_naive_reference_inside_and_outside_the_box() {
    let g = HashGrid::new(small_config(), room(), 3).unwrap();
    assert!(g.levels().iter().any(|l| l.dense) && g.levels().iter().any(|l| !l.dense));
    let n = 3000;
    let pts = points_in(g.bounds(), n, 11, 0.2);
    let mut out = vec![0f32; n * g.output_dim()];
    g.encode(&pts, &mut out).unwrap();
    let mut worst = 0f64;
    for (p, o) in pts.chunks_exact(3).zip(out.chunks_exact(g.output_dim())) {
        let r = naive_encode(&g, [p[0], p[1], p[2]]);
        for (k, (a, b)) in o.iter().zip(&r).enumerate() {
            let d = (f64::from(*a) - b).abs();
            if d > 1e-4 {
                eprintln!("point {p:?} column {k}: {a} vs {b}");
            }
            worst = worst.max(d);
        }
    }
    // Values are O(1); f32 positions carry ~1e-5 relative error in the cell fractions.
    assert!(worst < 1e-4, "worst difference {worst}");
}

#[test]
fn is_continuous_across_cell_borders() {
    let g = HashGrid::new(small_config(), room(), 4).unwrap();
    let b = *g.bounds();
    // Points on a vertex plane of every level along x, approached from both sides.
    for lv in g.levels() {
        for cellx in [1u32, lv.dims[0] / 2, lv.dims[0] - 2] {
            let x = b.min[0] + cellx as f32 / lv.scale;
            let eps = 1e-5 / lv.scale.max(1.0);
            let p = [x - eps, 0.13, 0.61, x + eps, 0.13, 0.61];
            let mut out = vec![0f32; 2 * g.output_dim()];
            g.encode(&p, &mut out).unwrap();
            let (lo, hi) = out.split_at(g.output_dim());
            let jump = lo
                .iter()
                .zip(hi)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            // Values are at most ~1; a discontinuity would jump by O(1).
            assert!(jump < 1e-3, "jump {jump} at level scale {}", lv.scale);
        }
    }
}

#[test]
fn parameter_gradient_matches_finite_differences() {
    let g = HashGrid::new(small_config(), room(), 5).unwrap();
    let n = 50;
    let pts = points_in(g.bounds(), n, 12, 0.1);
    let w = test_weights(n * g.output_dim(), 13);
    let mut grad = vec![0f32; g.num_params()];
    g.backward(&pts, &w, Some(&mut grad), None).unwrap();
    let touched: Vec<usize> = (0..grad.len()).filter(|&i| grad[i] != 0.0).collect();
    assert!(touched.len() > 100);
    // Every touched entry, plus untouched ones (which must stay zero).
    let idx: Vec<usize> = touched
        .iter()
        .copied()
        .chain((0..grad.len()).step_by(97))
        .collect();
    let mut params = g.params().to_vec();
    let mut out = vec![0f32; n * g.output_dim()];
    let report = check_gradient(&mut params, &grad, idx, 1e-2, 1e-4, 1e-3, |p| {
        let g2 = HashGrid::from_params(g.config().clone(), *g.bounds(), p.to_vec()).unwrap();
        g2.encode(&pts, &mut out).unwrap();
        weighted_sum(&out, &w)
    });
    report.ok().unwrap();
}

#[test]
fn point_gradient_matches_finite_differences_away_from_borders() {
    let g = HashGrid::new(small_config(), room(), 6).unwrap();
    let b = *g.bounds();
    let h = 1e-4f32;
    // Keep points whose every coordinate is at least 4h from a vertex plane at every level
    // (the encoding is only piecewise smooth) and inside the box.
    let cand = points_in(&b, 2000, 14, -0.05);
    let pts: Vec<f32> = cand
        .chunks_exact(3)
        .filter(|p| {
            g.levels().iter().all(|lv| {
                (0..3).all(|a| {
                    let pos = (p[a] - b.min[a]) * lv.scale;
                    let f = pos - pos.floor();
                    f > 4.0 * h * lv.scale && f < 1.0 - 4.0 * h * lv.scale
                })
            })
        })
        .take(40)
        .flatten()
        .copied()
        .collect();
    let n = pts.len() / 3;
    assert!(n >= 20, "only {n} points away from borders");
    let w = test_weights(n * g.output_dim(), 15);
    let mut dp = vec![0f32; n * 3];
    g.backward(&pts, &w, None, Some(&mut dp)).unwrap();
    let mut x = pts.clone();
    let mut out = vec![0f32; n * g.output_dim()];
    let report = check_gradient(&mut x, &dp, 0..n * 3, h, 2e-2, 2e-2, |p| {
        g.encode(p, &mut out).unwrap();
        weighted_sum(&out, &w)
    });
    report.ok().unwrap();
    // Outside the box the encoding is constant along the clamped axis.
    let outside = [b.max[0] + 0.3, 0.1, 0.5];
    let mut d = [0f32; 3];
    g.backward(&outside, &w[..g.output_dim()], None, Some(&mut d))
        .unwrap();
    assert_eq!(d[0], 0.0);
    assert!(d[1] != 0.0 && d[2] != 0.0);
}

#[test]
fn backward_does_not_depend_on_the_thread_count() {
    let g = HashGrid::new(small_config(), room(), 7).unwrap();
    let n = 5000;
    let pts = points_in(g.bounds(), n, 16, 0.0);
    let w = test_weights(n * g.output_dim(), 17);
    let run = |threads: usize| {
        on_threads(threads, || {
            let mut grad = vec![0f32; g.num_params()];
            let mut dp = vec![0f32; n * 3];
            g.backward(&pts, &w, Some(&mut grad), Some(&mut dp))
                .unwrap();
            (grad, dp)
        })
    };
    let one = run(1);
    assert_eq!(one, run(3));
    assert_eq!(one, run(2));
}

#[test]
fn layout_follows_the_configuration() {
    let b = Aabb::new([0.0, 0.0, 0.0], [6.0, 4.0, 3.0]).unwrap();
    let cfg = HashGridConfig::default();
    let levels = cfg.layout(&b).unwrap();
    assert_eq!(levels.len(), 16);
    // Coarsest: 16 cells along the longest axis; finest: 2 cm cells.
    assert!((levels[0].scale * 6.0 - 16.0).abs() < 1e-3);
    assert!((1.0 / levels[15].scale - 0.02).abs() < 1e-6);
    assert!(levels[0].dense && !levels[15].dense);
    assert!(levels
        .windows(2)
        .all(|w| w[1].offset == w[0].offset + w[0].size));
    assert!(levels.iter().all(|l| l.size <= 1 << cfg.log2_table_size));
    // Two grids in f16 fit 8 MB with room for the MLPs on a 7-Scenes-sized room.
    let bytes = cfg.num_params(&b).unwrap() * 2;
    assert!(2 * bytes < 7_500_000, "{bytes} bytes per grid");
    let fitted = cfg.fit_to_budget(&b, 1_000_000, 2).unwrap();
    assert!(fitted.num_params(&b).unwrap() * 2 <= 1_000_000);
    assert!(fitted.log2_table_size < cfg.log2_table_size);
    // A scene smaller than the base resolution's finest cells still works.
    let tiny = Aabb::new([0.0; 3], [0.1, 0.1, 0.1]).unwrap();
    assert!(cfg.layout(&tiny).unwrap().iter().all(|l| l.dense));
}

#[test]
fn bad_input_gets_clear_errors() {
    assert!(Aabb::new([0.0; 3], [1.0, 0.0, 1.0]).is_err());
    assert!(Aabb::new([0.0; 3], [1.0, f32::NAN, 1.0]).is_err());
    assert!(Aabb::new([0.0; 3], [1e5, 1.0, 1.0]).is_err());
    assert!(Aabb::from_points(&[], 0.1).is_err());
    let b = room();
    let bad = |f: fn(&mut HashGridConfig)| {
        let mut c = small_config();
        f(&mut c);
        HashGrid::new(c, b, 0).is_err()
    };
    assert!(bad(|c| c.levels = 0));
    assert!(bad(|c| c.log2_table_size = 40));
    assert!(bad(|c| c.finest_cell_size = 0.0));
    assert!(bad(|c| c.finest_cell_size = 1e-9));
    assert!(bad(|c| c.init_range = f32::INFINITY));
    let g = HashGrid::new(small_config(), b, 0).unwrap();
    let mut out = vec![0f32; 2 * g.output_dim()];
    let e = g
        .encode(&[0.0, 0.0, 0.5, 0.1, f32::NAN, 0.5], &mut out)
        .unwrap_err();
    assert!(
        matches!(e, HashGridError::NonFinitePoint { index: 1 }),
        "{e}"
    );
    assert!(g.encode(&[0.0, 0.0], &mut out).is_err());
    assert!(g.encode(&[0.0, 0.0, 0.5], &mut out).is_err());
    let mut grad = vec![0f32; g.num_params() - 1];
    assert!(g
        .backward(
            &[0.0, 0.0, 0.5],
            &out[..g.output_dim()],
            Some(&mut grad),
            None
        )
        .is_err());
    assert!(HashGrid::from_params(small_config(), b, vec![0.0; 3]).is_err());
    let mut p = g.params().to_vec();
    p[5] = f32::NAN;
    assert!(matches!(
        HashGrid::from_params(small_config(), b, p),
        Err(HashGridError::NonFiniteParam { index: 5 })
    ));
}

/// The AVX-512 kernels (where this CPU has them) against the scalar ones: the same encoding and
/// table gradient up to rounding (fused multiply-adds, sums over runs of points), on points
/// inside and outside the box, a point count that is not a multiple of the SIMD lanes, and
/// upstream gradients with zero rows (which both kernels skip).
#[test]
fn simd_and_scalar_kernels_agree() {
    if !kernels::simd_available() {
        eprintln!("no AVX-512 on this CPU: the scalar kernels are the only ones");
        return;
    }
    for cfg in [
        small_config(),
        HashGridConfig {
            levels: 8,
            log2_table_size: 12,
            base_resolution: 8,
            finest_cell_size: 0.01,
            init_range: 0.5,
        },
    ] {
        let g = HashGrid::new(cfg, room(), 3).unwrap();
        let n = 4099;
        // Random points, then rays of 24 samples (runs of points in one cell).
        let mut pts = points_in(g.bounds(), n / 2, 21, 0.2);
        let ends = points_in(g.bounds(), 2 * n.div_ceil(48), 23, 0.0);
        for (i, e) in ends.chunks_exact(6).enumerate() {
            for s in 0..24 {
                if pts.len() < 3 * n {
                    let t = s as f32 / 23.0 + 0.001 * i as f32;
                    pts.extend((0..3).map(|a| e[a] + t * (e[3 + a] - e[a])));
                }
            }
        }
        assert_eq!(pts.len(), 3 * n);
        let dim = g.output_dim();
        let mut simd = vec![0f32; n * dim];
        let mut scalar = vec![1f32; n * dim];
        kernels::encode(&g, &pts, &mut simd, true);
        kernels::encode(&g, &pts, &mut scalar, false);
        for (a, b) in simd.iter().zip(&scalar) {
            assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{a} vs {b}");
        }
        let mut d_out = test_weights(n * dim, 22);
        for row in d_out.chunks_exact_mut(dim).step_by(3) {
            row.fill(0.0);
        }
        let mut gs = vec![0f32; g.num_params()];
        let mut gr = vec![0f32; g.num_params()];
        kernels::backward_params(&g, &pts, &d_out, &mut gs, true);
        kernels::backward_params(&g, &pts, &d_out, &mut gr, false);
        let scale = gr.iter().fold(0f32, |m, v| m.max(v.abs()));
        for (a, b) in gs.iter().zip(&gr) {
            assert!((a - b).abs() <= 1e-5 * scale, "{a} vs {b}");
        }
        assert!(scale > 0.0);
    }
}
