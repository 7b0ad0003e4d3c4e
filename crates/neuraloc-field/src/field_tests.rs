//! Tests of the NeuralField: gradients through the whole forward/backward, tensors round trip,
//! inference rendering.

use super::*;
use crate::gradcheck::{check_gradient, test_weights};

fn tiny_config() -> FieldConfig {
    let grid = HashGridConfig {
        levels: 4,
        log2_table_size: 8,
        base_resolution: 4,
        finest_cell_size: 0.25,
        init_range: 1e-4,
    };
    FieldConfig {
        geo_grid: grid.clone(),
        sem_grid: grid,
        geo_hidden: 8,
        geo_feature_dim: 4,
        colour_hidden: 8,
        desc_dim: 6,
        desc_hidden: 10,
        ctx_dim: 5,
        ctx_hidden: 9,
        truncation: 0.2,
        render: RenderConfig::for_truncation(0.2),
    }
}

fn bounds() -> Aabb {
    Aabb::new([-1.0; 3], [1.0; 3]).unwrap()
}

/// A field whose grids hold O(1) random values, so every path carries gradient.
fn random_field(seed: u64) -> NeuralField {
    let mut f = NeuralField::new(tiny_config(), bounds(), seed).unwrap();
    for (b, block) in f.blocks_mut().into_iter().enumerate() {
        if b == 0 || b == 3 {
            let w = test_weights(block.len(), seed + b as u64);
            for (p, v) in block.iter_mut().zip(w) {
                *p = 0.5 * v;
            }
        }
    }
    f
}

struct Rays {
    origins: Vec<[f32; 3]>,
    dirs: Vec<[f32; 3]>,
    depths: Vec<f32>,
    colours: Vec<[f32; 3]>,
    z: Vec<f32>,
    zb: Vec<f32>,
    desc: Vec<f32>,
    ctx: Vec<f32>,
}

fn rays(n: usize, s: usize, k: usize) -> Rays {
    let w = test_weights(n * 8, 77);
    let mut r = Rays {
        origins: vec![],
        dirs: vec![],
        depths: vec![],
        colours: vec![],
        z: vec![],
        zb: vec![],
        desc: test_weights(n * 6, 5),
        ctx: test_weights(n * 5, 6),
    };
    for i in 0..n {
        let d = [0.3 * w[8 * i], 0.3 * w[8 * i + 1], 1.0];
        let norm = (d[0] * d[0] + d[1] * d[1] + 1.0f32).sqrt();
        r.origins
            .push([0.2 * w[8 * i + 2], 0.2 * w[8 * i + 3], -0.8]);
        r.dirs.push([d[0] / norm, d[1] / norm, d[2] / norm]);
        let depth = if i == n - 1 {
            0.0
        } else {
            0.9 + 0.3 * w[8 * i + 4]
        };
        r.depths.push(depth);
        r.colours
            .push([0.5 + 0.4 * w[8 * i + 5], 0.5, 0.5 - 0.4 * w[8 * i + 6]]);
        for j in 0..s {
            r.z.push(0.1 + 1.4 * (j as f32 + 0.5) / s as f32);
        }
        let c = if depth > 0.0 { depth } else { 1.0 };
        for j in 0..k {
            r.zb.push(c - 0.1 + 0.2 * (j as f32 + 0.5) / k as f32);
        }
    }
    r
}

/// The weighted losses `(geometry, semantic)` of a geometry step and a semantic step (with
/// KL) on fixed rays; both steps add their gradients into `grads`.
fn losses(f: &NeuralField, r: &Rays, s: usize, k: usize, grads: &mut FieldGrads) -> (f64, f64) {
    // Balanced weights, so that no term (the paper's 5000 on L_sdf) drowns the others' gradient.
    let lw = LossWeights {
        colour: 1.0,
        depth: 1.0,
        sdf: 1.0,
        free_space: 0.1,
        distill: 1.0,
        kl: 1.0,
    };
    let mut ws = FieldWorkspace::new();
    let g = f
        .geometry_step(
            &GeometryBatch {
                origins: &r.origins,
                directions: &r.dirs,
                depths: &r.depths,
                colours: &r.colours,
                z: &r.z,
                samples: s,
            },
            &lw,
            &mut ws,
            grads,
        )
        .unwrap();
    let n = r.origins.len();
    let sem = f
        .semantic_step(
            &SemanticBatch {
                origins: &r.origins[..n - 1],
                directions: &r.dirs[..n - 1],
                z: &r.zb[..(n - 1) * k],
                samples: k,
                descriptors: &r.desc[..(n - 1) * 6],
                contexts: &r.ctx[..(n - 1) * 5],
                kl_temperature: Some(0.3),
            },
            &lw,
            &mut ws,
            grads,
        )
        .unwrap();
    assert!(sem.descriptor > 0.0 && sem.context > 0.0 && sem.kl > 0.0);
    // Summed in f64 from the separate terms: the f32 total would round away the small ones.
    let w = |a: f32, b: f32| f64::from(a) * f64::from(b);
    (
        w(lw.colour, g.colour)
            + w(lw.depth, g.depth)
            + w(lw.sdf, g.sdf)
            + w(lw.free_space, g.free_space),
        w(lw.distill, sem.descriptor) + w(lw.distill, sem.context) + w(lw.kl, sem.kl),
    )
}

#[test]
fn field_gradients_match_finite_differences() {
    let (n, s, k) = (5, 12, 6);
    let field = random_field(11);
    let r = rays(n, s, k);
    let mut grads = field.zero_grads();
    losses(&field, &r, s, k, &mut grads);
    for (b, name) in TENSOR_NAMES.iter().enumerate() {
        let analytic = &grads.blocks[b];
        assert!(
            analytic.iter().any(|g| *g != 0.0),
            "{name} gets no gradient"
        );
        // The largest gradients plus a stride over the rest.
        let mut order: Vec<usize> = (0..analytic.len()).collect();
        order.sort_by(|&a, &c| analytic[c].abs().total_cmp(&analytic[a].abs()));
        let mut idx: Vec<usize> = order[..12.min(order.len())].to_vec();
        idx.extend((0..analytic.len()).step_by(analytic.len().div_ceil(8)));
        let mut x = field.blocks()[b].to_vec();
        let scale = analytic.iter().fold(0.0f32, |m, g| m.max(g.abs())) as f64;
        let report = check_gradient(&mut x, analytic, idx, 1e-3, 2e-3 * scale, 2e-2, |x| {
            let mut f = field.clone();
            f.blocks_mut()[b].copy_from_slice(x);
            let (geo, sem) = losses(&f, &r, s, k, &mut f.zero_grads());
            // The semantic losses see the geometry only through weights they treat as
            // constants (by design), so the geometry blocks are checked on the geometry loss.
            if b < 3 {
                geo
            } else {
                sem
            }
        });
        report.ok().unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}

#[test]
fn tensors_round_trip_and_bad_tensors_are_refused() {
    let field = random_field(3);
    let tensors: Vec<(String, Vec<f32>)> = field
        .tensors()
        .into_iter()
        .map(|(n, t)| (n.to_string(), t.to_vec()))
        .collect();
    let back = NeuralField::from_tensors(tiny_config(), bounds(), tensors.clone()).unwrap();
    assert_eq!(back.blocks(), field.blocks());

    let mut missing = tensors.clone();
    missing.retain(|(n, _)| n != "desc_head");
    let e = NeuralField::from_tensors(tiny_config(), bounds(), missing).unwrap_err();
    assert!(e.to_string().contains("desc_head"), "{e}");

    let mut short = tensors.clone();
    short[1].1.pop();
    assert!(NeuralField::from_tensors(tiny_config(), bounds(), short).is_err());

    let mut nan = tensors.clone();
    nan[2].1[0] = f32::NAN;
    assert!(NeuralField::from_tensors(tiny_config(), bounds(), nan).is_err());

    let mut foreign = tensors;
    foreign.push(("weights".into(), vec![1.0]));
    let e = NeuralField::from_tensors(tiny_config(), bounds(), foreign).unwrap_err();
    assert!(e.to_string().contains("weights"), "{e}");
}

#[test]
fn render_rays_rejects_bad_input() {
    let field = random_field(4);
    let opts = RenderOptions::for_field(&field, 0.1, 2.0);
    let e = field
        .render_rays(&[[0.0; 3]], &[[0.0, 0.0, f32::NAN]], &opts)
        .unwrap_err();
    assert!(e.to_string().contains("ray 0"), "{e}");
    assert!(field.render_rays(&[[0.0; 3]], &[], &opts).is_err());
    let bad = RenderOptions { far: 0.05, ..opts };
    assert!(field
        .render_rays(&[[0.0; 3]], &[[0.0, 0.0, 1.0]], &bad)
        .is_err());
}

#[test]
fn semantics_rendered_at_a_distance_are_what_training_renders_there() {
    let f = random_field(8);
    let (s, hw) = (8, 0.1);
    let r = rays(6, 4, s);
    let n = r.origins.len() - 1;
    let (o, d) = (&r.origins[..n], &r.dirs[..n]);
    let at = &r.depths[..n];
    let (desc, ctx) = f.render_semantics_at(o, d, at, s, hw).unwrap();
    assert_eq!((desc.len(), ctx.len()), (n * 6, n * 5));
    // A training batch with the same band: its rendered features are these, so the distillation
    // loss against them as targets vanishes; a band 30 cm further along does not render them.
    let loss_against = |centres: &[f32]| {
        let mut z = vec![0.0; n * s];
        for (zr, &c) in z.chunks_mut(s).zip(centres) {
            crate::sampling::uniform(c - hw, c + hw, zr);
        }
        let mut ws = FieldWorkspace::new();
        let mut grads = f.zero_grads();
        f.semantic_step(
            &SemanticBatch {
                origins: o,
                directions: d,
                z: &z,
                samples: s,
                descriptors: &desc,
                contexts: &ctx,
                kl_temperature: None,
            },
            &LossWeights::default(),
            &mut ws,
            &mut grads,
        )
        .unwrap()
    };
    let same = loss_against(at);
    assert!(same.descriptor < 1e-6 && same.context < 1e-6, "{same:?}");
    let further: Vec<f32> = at.iter().map(|t| t + 0.3).collect();
    let moved = loss_against(&further);
    assert!(moved.descriptor > 1e-3 && moved.context > 1e-3, "{moved:?}");

    let e = f
        .render_semantics_at(o, d, &[f32::NAN; 5], s, hw)
        .unwrap_err();
    assert!(e.to_string().contains("ray 0"), "{e}");
    assert!(f.render_semantics_at(o, d, &at[..2], s, hw).is_err());
    assert!(f.render_semantics_at(o, d, at, 0, hw).is_err());
    assert!(f.render_semantics_at(o, d, at, s, 0.0).is_err());
}
