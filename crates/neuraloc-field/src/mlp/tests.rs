//! Tests of the MLPs: a naive f64 forward, finite-difference checks of the parameter and input
//! gradients for each activation and the paper's sizes, thread-count independence, workspace
//! reuse, bad input.

use super::*;
use crate::gradcheck::{check_gradient, on_threads, test_weights, weighted_sum};

fn naive_forward(mlp: &Mlp, x: &[f32]) -> Vec<f64> {
    let d_in = mlp.input_dim();
    let mut out = Vec::new();
    for row in x.chunks_exact(d_in) {
        let mut h: Vec<f64> = row.iter().map(|&v| f64::from(v)).collect();
        for (l, s) in mlp.layers().iter().enumerate() {
            let w = mlp.weight(l);
            let b = mlp.bias(l);
            let act = mlp.activation(l);
            h = (0..s.fan_out)
                .map(|o| {
                    let z: f64 = (0..s.fan_in)
                        .map(|i| h[i] * f64::from(w[i * s.fan_out + o]))
                        .sum::<f64>()
                        + f64::from(b[o]);
                    match act {
                        Activation::Identity => z,
                        Activation::Relu => z.max(0.0),
                        Activation::Softplus { beta } => {
                            (f64::from(beta) * z).exp().ln_1p() / f64::from(beta)
                        }
                        Activation::Sigmoid => 1.0 / (1.0 + (-z).exp()),
                    }
                })
                .collect();
        }
        out.extend(h);
    }
    out
}

fn with_biases(mut mlp: Mlp, seed: u64) -> Mlp {
    // Non-zero biases so that their gradients and the bias path are exercised.
    let layers = mlp.layers().to_vec();
    let noise = test_weights(mlp.num_params(), seed);
    for s in layers {
        let p = mlp.params_mut();
        for (v, n) in p[s.bias..s.bias + s.fan_out]
            .iter_mut()
            .zip(&noise[s.bias..s.bias + s.fan_out])
        {
            *v = 0.1 * n;
        }
    }
    mlp
}

#[test]
fn forward_matches_the_naive_reference() {
    for (dims, act, out_act) in [
        (vec![32, 32, 16], Activation::Relu, Activation::Identity),
        (
            vec![15, 32, 3],
            Activation::Softplus { beta: 10.0 },
            Activation::Sigmoid,
        ),
        (vec![7, 5], Activation::Relu, Activation::Identity),
        (
            vec![4, 9, 11, 2],
            Activation::Softplus { beta: 1.0 },
            Activation::Relu,
        ),
    ] {
        let cfg = MlpConfig {
            dims: dims.clone(),
            hidden_activation: act,
            output_activation: out_act,
        };
        let mlp = with_biases(Mlp::new(cfg, 1).unwrap(), 2);
        let n = 600; // not a multiple of BLOCK_ROWS
        let x = test_weights(n * dims[0], 3);
        let mut ws = MlpWorkspace::new();
        let y = mlp.forward(&x, &mut ws).unwrap().to_vec();
        let r = naive_forward(&mlp, &x);
        assert_eq!(y.len(), r.len());
        let worst = y
            .iter()
            .zip(&r)
            .map(|(a, b)| (f64::from(*a) - b).abs())
            .fold(0f64, f64::max);
        assert!(worst < 1e-4, "{dims:?}: worst {worst}");
    }
}

/// The loss `sum w_i y_i` is evaluated with the f64 reference forward, so the step can be tiny
/// (1e-5): no f32 rounding noise, and a step too small to cross a ReLU kink except with
/// negligible probability. The analytic gradients come from the f32 kernels.
fn gradcheck(cfg: MlpConfig, n: usize, params_to_check: usize) {
    let mlp = with_biases(Mlp::new(cfg.clone(), 4).unwrap(), 5);
    let x = test_weights(n * mlp.input_dim(), 6);
    let w = test_weights(n * mlp.output_dim(), 7);
    let mut ws = MlpWorkspace::new();
    mlp.forward(&x, &mut ws).unwrap();
    let mut grad = vec![0f32; mlp.num_params()];
    let mut dx = vec![0f32; x.len()];
    mlp.backward(&x, &w, &mut ws, &mut grad, Some(&mut dx))
        .unwrap();
    let np = mlp.num_params();
    let stride = (np / params_to_check).max(1);
    // Every bias of every layer plus a spread of weights.
    let mut idx: Vec<usize> = (0..np).step_by(stride).collect();
    for s in mlp.layers() {
        idx.extend(s.bias..s.bias + s.fan_out);
    }
    let loss = |m: &Mlp, x: &[f32]| -> f64 {
        naive_forward(m, x)
            .iter()
            .zip(&w)
            .map(|(y, &w)| y * f64::from(w))
            .sum()
    };
    let mut p = mlp.params().to_vec();
    let report = check_gradient(&mut p, &grad, idx, 1e-5, 1e-4, 1e-3, |p| {
        loss(&Mlp::from_params(cfg.clone(), p.to_vec()).unwrap(), &x)
    });
    report
        .ok()
        .unwrap_or_else(|e| panic!("{:?} params: {e}", cfg.dims));
    let mut xx = x.clone();
    let report = check_gradient(&mut xx, &dx, 0..x.len(), 1e-5, 1e-4, 1e-3, |xx| {
        loss(&mlp, xx)
    });
    report
        .ok()
        .unwrap_or_else(|e| panic!("{:?} input: {e}", cfg.dims));
    // The f32 kernels' own output agrees with the reference loss.
    let direct = weighted_sum(mlp.forward(&x, &mut ws).unwrap(), &w);
    assert!((direct - loss(&mlp, &x)).abs() < 1e-3 * (1.0 + direct.abs()));
}

#[test]
fn gradients_match_finite_differences_softplus_and_sigmoid() {
    gradcheck(
        MlpConfig {
            dims: vec![15, 32, 3],
            hidden_activation: Activation::Softplus { beta: 2.0 },
            output_activation: Activation::Sigmoid,
        },
        40,
        150,
    );
    gradcheck(
        MlpConfig {
            dims: vec![6, 9, 11, 4],
            hidden_activation: Activation::Softplus { beta: 1.0 },
            output_activation: Activation::Identity,
        },
        30,
        150,
    );
}

#[test]
fn gradients_match_finite_differences_relu_paper_sizes() {
    // The paper's geometry, descriptor and context sizes.
    gradcheck(MlpConfig::relu(&[32, 32, 16]), 20, 120);
    gradcheck(MlpConfig::relu(&[32, 128, 64]), 6, 120);
    gradcheck(MlpConfig::relu(&[32, 128, 256]), 3, 120);
}

#[test]
fn many_blocks_and_groups_sum_like_one() {
    // More rows than MAX_GROUPS * BLOCK_ROWS, so groups hold several blocks: the gradient must
    // equal the sum of per-row gradients computed one small batch at a time.
    let mlp = with_biases(Mlp::new(MlpConfig::relu(&[8, 16, 5]), 8).unwrap(), 9);
    let n = MAX_GROUPS * BLOCK_ROWS * 2 + 77;
    let x = test_weights(n * 8, 10);
    let w = test_weights(n * 5, 11);
    let mut ws = MlpWorkspace::new();
    mlp.forward(&x, &mut ws).unwrap();
    let mut grad = vec![0f32; mlp.num_params()];
    mlp.backward(&x, &w, &mut ws, &mut grad, None).unwrap();
    let mut sum = vec![0f64; mlp.num_params()];
    let mut g = vec![0f32; mlp.num_params()];
    for (xc, wc) in x.chunks(100 * 8).zip(w.chunks(100 * 5)) {
        g.fill(0.0);
        mlp.forward(xc, &mut ws).unwrap();
        mlp.backward(xc, wc, &mut ws, &mut g, None).unwrap();
        for (s, v) in sum.iter_mut().zip(&g) {
            *s += f64::from(*v);
        }
    }
    let worst = grad
        .iter()
        .zip(&sum)
        .map(|(a, b)| (f64::from(*a) - b).abs() / b.abs().max(1.0))
        .fold(0f64, f64::max);
    assert!(worst < 1e-4, "worst {worst}");
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let mlp = Mlp::new(MlpConfig::relu(&[32, 64, 16]), 12).unwrap();
    let n = 3000;
    let x = test_weights(n * 32, 13);
    let w = test_weights(n * 16, 14);
    let run = |threads: usize| {
        on_threads(threads, || {
            let mut ws = MlpWorkspace::new();
            let y = mlp.forward(&x, &mut ws).unwrap().to_vec();
            let mut grad = vec![0f32; mlp.num_params()];
            let mut dx = vec![0f32; x.len()];
            mlp.backward(&x, &w, &mut ws, &mut grad, Some(&mut dx))
                .unwrap();
            (y, grad, dx)
        })
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(5));
}

#[test]
fn workspace_is_reused_without_reallocation() {
    let mlp = Mlp::new(MlpConfig::relu(&[32, 128, 16]), 15).unwrap();
    let x = test_weights(1000 * 32, 16);
    let w = test_weights(1000 * 16, 17);
    let mut ws = MlpWorkspace::new();
    let mut grad = vec![0f32; mlp.num_params()];
    mlp.forward(&x, &mut ws).unwrap();
    mlp.backward(&x, &w, &mut ws, &mut grad, None).unwrap();
    let ptrs: Vec<*const f32> = ws.acts.iter().map(|a| a.as_ptr()).collect();
    let first = ws.output().to_vec();
    // A smaller batch and the same batch again: no buffer moves, same result.
    mlp.forward(&x[..500 * 32], &mut ws).unwrap();
    mlp.forward(&x, &mut ws).unwrap();
    mlp.backward(&x, &w, &mut ws, &mut grad, None).unwrap();
    let after: Vec<*const f32> = ws.acts.iter().map(|a| a.as_ptr()).collect();
    assert_eq!(ptrs, after);
    assert_eq!(first, ws.output());
    assert_eq!(ws.hidden(0).len(), 1000 * 128);
}

#[test]
fn bad_input_gets_clear_errors() {
    assert!(Mlp::new(MlpConfig::relu(&[3]), 0).is_err());
    assert!(Mlp::new(MlpConfig::relu(&[3, 0, 2]), 0).is_err());
    assert!(Mlp::new(MlpConfig::relu(&[4; MAX_LAYERS + 2]), 0).is_err());
    assert!(Mlp::new(MlpConfig::relu(&[4; MAX_LAYERS + 1]), 0).is_ok());
    let sp = MlpConfig {
        dims: vec![3, 2],
        hidden_activation: Activation::Softplus { beta: -1.0 },
        output_activation: Activation::Identity,
    };
    assert!(Mlp::new(sp, 0).is_err());
    let mlp = Mlp::new(MlpConfig::relu(&[3, 4, 2]), 0).unwrap();
    let mut ws = MlpWorkspace::new();
    assert!(mlp.forward(&[0.0; 7], &mut ws).is_err());
    let mut grad = vec![0f32; mlp.num_params()];
    // Backward before any forward, or for another batch size, is refused.
    assert!(matches!(
        mlp.backward(&[0.0; 6], &[0.0; 4], &mut ws, &mut grad, None),
        Err(MlpError::StaleWorkspace { .. })
    ));
    mlp.forward(&[0.0; 6], &mut ws).unwrap();
    assert!(mlp
        .backward(&[0.0; 9], &[0.0; 6], &mut ws, &mut grad, None)
        .is_err());
    assert!(mlp
        .backward(&[0.0; 6], &[0.0; 5], &mut ws, &mut grad, None)
        .is_err());
    assert!(mlp
        .backward(&[0.0; 6], &[0.0; 4], &mut ws, &mut grad[..3], None)
        .is_err());
    let other = Mlp::new(MlpConfig::relu(&[3, 5, 2]), 0).unwrap();
    let mut g2 = vec![0f32; other.num_params()];
    assert!(other
        .backward(&[0.0; 6], &[0.0; 4], &mut ws, &mut g2, None)
        .is_err());
    assert!(Mlp::from_params(MlpConfig::relu(&[3, 4, 2]), vec![0.0; 5]).is_err());
    let mut p = mlp.params().to_vec();
    p[2] = f32::INFINITY;
    assert!(Mlp::from_params(MlpConfig::relu(&[3, 4, 2]), p).is_err());
}
