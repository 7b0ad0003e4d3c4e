//! Central finite-difference gradient checks for the hand-written backward passes, shared by
//! every test of the crate, and the inputs those tests (and the kernel benchmarks) share. The
//! loss is evaluated in `f64` from `f32` kernels, so the step has to be large enough for f32
//! rounding to vanish against it (`1e-3` relative is typical) and the tolerance must be set per
//! test: the checker reports, the test decides.

/// The outcome of a check: the worst disagreement and where it happened.
#[derive(Clone, Debug, PartialEq)]
pub struct GradCheckReport {
    /// Coordinates checked.
    pub checked: usize,
    /// Largest `|analytic - numeric|`.
    pub max_abs_err: f64,
    /// Largest `|a - n| / max(|a|, |n|, floor)`.
    pub max_rel_err: f64,
    /// Coordinate of the worst combined error and its two values.
    pub worst: Option<(usize, f64, f64)>,
    /// Coordinates that fail `|a - n| <= atol + rtol * max(|a|, |n|)`.
    pub failures: usize,
}

impl GradCheckReport {
    /// Ok when no coordinate failed; otherwise a message for the test to panic with.
    pub fn ok(&self) -> Result<(), String> {
        if self.failures == 0 && self.checked > 0 {
            Ok(())
        } else {
            Err(format!("gradient check failed: {self:?}"))
        }
    }
}

/// Compares `analytic[i]` with `(loss(x + h e_i) - loss(x - h e_i)) / 2h` for each `i` in
/// `indices`, perturbing `x` in place (restored afterwards). `h` is `step * max(1, |x_i|)`.
/// A coordinate passes when `|a - n| <= atol + rtol * max(|a|, |n|)`.
pub fn check_gradient(
    x: &mut [f32],
    analytic: &[f32],
    indices: impl IntoIterator<Item = usize>,
    step: f32,
    atol: f64,
    rtol: f64,
    mut loss: impl FnMut(&[f32]) -> f64,
) -> GradCheckReport {
    assert_eq!(
        x.len(),
        analytic.len(),
        "gradient and variable lengths differ"
    );
    let mut r = GradCheckReport {
        checked: 0,
        max_abs_err: 0.0,
        max_rel_err: 0.0,
        worst: None,
        failures: 0,
    };
    let mut worst_score = f64::NEG_INFINITY;
    for i in indices {
        let x0 = x[i];
        let h = step * x0.abs().max(1.0);
        x[i] = x0 + h;
        let up_h = f64::from(x[i] - x0);
        let lp = loss(x);
        x[i] = x0 - h;
        let dn_h = f64::from(x0 - x[i]);
        let lm = loss(x);
        x[i] = x0;
        // The realised steps, not the nominal ones: x0 + h is rounded to f32.
        let num = (lp - lm) / (up_h + dn_h);
        let a = f64::from(analytic[i]);
        let err = (a - num).abs();
        let scale = a.abs().max(num.abs());
        let rel = err / scale.max(1e-12);
        r.checked += 1;
        r.max_abs_err = r.max_abs_err.max(err);
        if scale > atol {
            r.max_rel_err = r.max_rel_err.max(rel);
        }
        let bound = atol + rtol * scale;
        // Written so that a NaN on either side counts as a failure.
        let pass = err <= bound;
        if !pass {
            r.failures += 1;
        }
        let score = err / bound;
        if score > worst_score {
            worst_score = score;
            r.worst = Some((i, a, num));
        }
    }
    r
}

/// Deterministic pseudo-random weights in [-1, 1] for test losses of the form
/// `sum_i w_i y_i` (whose gradient w.r.t. `y` is `w`): a SplitMix64 stream, no RNG crate needed.
pub fn test_weights(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Runs `f` on a rayon pool of `threads` threads: for checking that a kernel's results do not
/// depend on the thread count, and for single-thread timings.
pub fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a rayon thread pool")
        .install(f)
}

/// `sum_i w_i y_i` in f64.
pub fn weighted_sum(y: &[f32], w: &[f32]) -> f64 {
    y.iter()
        .zip(w)
        .map(|(&a, &b)| f64::from(a) * f64::from(b))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_a_right_gradient_and_rejects_a_wrong_one() {
        let mut x = vec![0.3f32, -1.2, 2.0];
        let f = |x: &[f32]| x.iter().map(|&v| f64::from(v).powi(3)).sum::<f64>();
        let good: Vec<f32> = x.iter().map(|v| 3.0 * v * v).collect();
        let r = check_gradient(&mut x, &good, 0..3, 1e-3, 1e-4, 1e-3, f);
        r.ok().unwrap();
        let mut bad = good.clone();
        bad[1] *= 1.01;
        let r = check_gradient(&mut x, &bad, 0..3, 1e-3, 1e-4, 1e-3, f);
        assert_eq!(r.failures, 1);
        assert_eq!(r.worst.unwrap().0, 1);
        assert_eq!(x, vec![0.3f32, -1.2, 2.0], "x restored");
    }

    #[test]
    fn test_weights_are_deterministic_and_spread() {
        let a = test_weights(1000, 7);
        assert_eq!(a, test_weights(1000, 7));
        assert_ne!(a, test_weights(1000, 8));
        assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
        let mean = a.iter().sum::<f32>() / 1000.0;
        assert!(mean.abs() < 0.1);
    }
}
