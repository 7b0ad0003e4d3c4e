//! Adam (Kingma & Ba) with bias correction and optional decoupled weight decay (off by
//! default), over one flat parameter slice and its gradient, and the learning-rate schedules
//! of the trainer. One [`Adam`] per parameter block (a hash grid, an MLP), so blocks can have
//! their own learning rates.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Errors of the optimiser.
#[derive(Debug, thiserror::Error)]
pub enum AdamError {
    #[error("bad Adam configuration: {0}")]
    BadConfig(String),
    #[error("{what}: expected {expected} values, got {got}")]
    WrongLength {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("bad learning-rate schedule: {0}")]
    BadSchedule(String),
}

/// Hyper-parameters of Adam.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// Decoupled (AdamW) decay per step, as a fraction of `lr`; 0 disables it.
    pub weight_decay: f32,
}

impl Default for AdamConfig {
    /// `beta = (0.9, 0.99)`, `eps = 1e-15`, no decay: instant-ngp's choice, whose small `eps`
    /// keeps rarely-touched hash entries from taking huge normalised steps less than 1e-8 would.
    fn default() -> Self {
        AdamConfig {
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-15,
            weight_decay: 0.0,
        }
    }
}

impl AdamConfig {
    pub fn validate(&self) -> Result<(), AdamError> {
        let ok = |b: f32| b.is_finite() && (0.0..1.0).contains(&b);
        if !ok(self.beta1) || !ok(self.beta2) {
            return Err(AdamError::BadConfig(format!(
                "betas ({}, {}) must lie in [0, 1)",
                self.beta1, self.beta2
            )));
        }
        if !(self.eps.is_finite() && self.eps >= 0.0) {
            return Err(AdamError::BadConfig(format!("eps = {}", self.eps)));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(AdamError::BadConfig(format!(
                "weight_decay = {}",
                self.weight_decay
            )));
        }
        Ok(())
    }
}

/// Elements per parallel chunk of the update (big enough to amortise task overhead).
const CHUNK: usize = 1 << 14;

/// Adam's state for one parameter block: first and second moments and the step count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    config: AdamConfig,
    step: u64,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Adam {
    /// A fresh optimiser for `n` parameters.
    pub fn new(n: usize, config: AdamConfig) -> Result<Self, AdamError> {
        config.validate()?;
        Ok(Adam {
            config,
            step: 0,
            m: vec![0.0; n],
            v: vec![0.0; n],
        })
    }

    /// An optimiser resumed from a checkpoint.
    pub fn from_state(
        config: AdamConfig,
        step: u64,
        m: Vec<f32>,
        v: Vec<f32>,
    ) -> Result<Self, AdamError> {
        config.validate()?;
        if m.len() != v.len() {
            return Err(AdamError::WrongLength {
                what: "Adam second moments",
                expected: m.len(),
                got: v.len(),
            });
        }
        if m.iter().chain(&v).any(|x| !x.is_finite()) || v.iter().any(|&x| x < 0.0) {
            return Err(AdamError::BadConfig(
                "checkpointed moments contain non-finite or negative values".into(),
            ));
        }
        Ok(Adam { config, step, m, v })
    }

    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    pub fn len(&self) -> usize {
        self.m.len()
    }

    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// First moments (for checkpoints).
    pub fn first_moments(&self) -> &[f32] {
        &self.m
    }

    /// Second moments (for checkpoints).
    pub fn second_moments(&self) -> &[f32] {
        &self.v
    }

    /// One step with learning rate `lr`: `params -= lr * m_hat / (sqrt(v_hat) + eps)`.
    /// Non-finite gradients are the caller's to catch (the trainer checks the loss).
    pub fn step(&mut self, params: &mut [f32], grads: &[f32], lr: f32) -> Result<(), AdamError> {
        let k = self.begin_step(params.len(), grads.len(), lr)?;
        params
            .par_chunks_mut(CHUNK)
            .zip(grads.par_chunks(CHUNK))
            .zip(self.m.par_chunks_mut(CHUNK))
            .zip(self.v.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| update(&k, p, Grad::Read(g), m, v));
        Ok(())
    }

    /// [`Adam::step`], and zeroes `grads` on the way (ready for the next accumulation): the
    /// same update, without a separate pass over a gradient of millions of table entries.
    pub fn step_and_clear(
        &mut self,
        params: &mut [f32],
        grads: &mut [f32],
        lr: f32,
    ) -> Result<(), AdamError> {
        let k = self.begin_step(params.len(), grads.len(), lr)?;
        params
            .par_chunks_mut(CHUNK)
            .zip(grads.par_chunks_mut(CHUNK))
            .zip(self.m.par_chunks_mut(CHUNK))
            .zip(self.v.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| update(&k, p, Grad::Clear(g), m, v));
        Ok(())
    }

    /// Checks the lengths, counts the step and returns its coefficients.
    fn begin_step(
        &mut self,
        params: usize,
        grads: usize,
        lr: f32,
    ) -> Result<Coefficients, AdamError> {
        let n = self.m.len();
        if params != n {
            return Err(AdamError::WrongLength {
                what: "Adam parameters",
                expected: n,
                got: params,
            });
        }
        if grads != n {
            return Err(AdamError::WrongLength {
                what: "Adam gradients",
                expected: n,
                got: grads,
            });
        }
        self.step += 1;
        let AdamConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.config;
        let t = self.step as f64;
        // Bias corrections folded into the step size and eps (the standard rearrangement).
        let c1 = 1.0 - f64::from(beta1).powf(t);
        let c2 = 1.0 - f64::from(beta2).powf(t);
        Ok(Coefficients {
            beta1,
            beta2,
            step_size: (f64::from(lr) * c2.sqrt() / c1) as f32,
            eps_hat: (f64::from(eps) * c2.sqrt()) as f32,
            decay: lr * weight_decay,
        })
    }
}

/// The scalars of one step.
struct Coefficients {
    beta1: f32,
    beta2: f32,
    step_size: f32,
    eps_hat: f32,
    decay: f32,
}

/// A chunk's gradient: read, or read and zeroed.
enum Grad<'a> {
    Read(&'a [f32]),
    Clear(&'a mut [f32]),
}

/// The update of one parameter.
#[inline(always)]
fn update_one(k: &Coefficients, p: &mut f32, g: f32, m: &mut f32, v: &mut f32) {
    let mi = k.beta1 * *m + (1.0 - k.beta1) * g;
    let vi = k.beta2 * *v + (1.0 - k.beta2) * g * g;
    *m = mi;
    *v = vi;
    *p -= k.step_size * mi / (vi.sqrt() + k.eps_hat) + k.decay * *p;
}

/// The update of one chunk, written over zipped slices so that it vectorises (no bounds
/// checks), and compiled for AVX-512 where the CPU has it (the square roots and divisions
/// take half the instructions there; the rest is memory traffic).
fn update(k: &Coefficients, p: &mut [f32], g: Grad, m: &mut [f32], v: &mut [f32]) {
    #[inline(always)]
    fn body(k: &Coefficients, p: &mut [f32], g: Grad, m: &mut [f32], v: &mut [f32]) {
        match g {
            Grad::Read(g) => {
                for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                    update_one(k, p, g, m, v);
                }
            }
            Grad::Clear(g) => {
                for (((p, g), m), v) in p
                    .iter_mut()
                    .zip(g.iter_mut())
                    .zip(m.iter_mut())
                    .zip(v.iter_mut())
                {
                    update_one(k, p, std::mem::take(g), m, v);
                }
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        unsafe fn wide(k: &Coefficients, p: &mut [f32], g: Grad, m: &mut [f32], v: &mut [f32]) {
            body(k, p, g, m, v)
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was detected on this CPU.
            unsafe { wide(k, p, g, m, v) };
            return;
        }
    }
    body(k, p, g, m, v)
}

/// How the learning rate evolves: a linear warm-up from 0 over `warmup_steps`, then a decay.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum LrSchedule {
    /// `lr` throughout (after the warm-up).
    Constant { lr: f32, warmup_steps: u64 },
    /// `lr * gamma^((step - warmup) / decay_steps)`, floored at `min_lr`.
    Exponential {
        lr: f32,
        warmup_steps: u64,
        gamma: f32,
        decay_steps: u64,
        min_lr: f32,
    },
    /// Cosine from `lr` down to `min_lr` at `total_steps`, then `min_lr`.
    Cosine {
        lr: f32,
        warmup_steps: u64,
        total_steps: u64,
        min_lr: f32,
    },
}

impl LrSchedule {
    pub fn validate(&self) -> Result<(), AdamError> {
        let pos = |x: f32| x.is_finite() && x >= 0.0;
        match *self {
            LrSchedule::Constant { lr, .. } if pos(lr) => Ok(()),
            LrSchedule::Exponential {
                lr,
                gamma,
                decay_steps,
                min_lr,
                ..
            } if pos(lr) && pos(min_lr) && gamma > 0.0 && gamma <= 1.0 && decay_steps > 0 => Ok(()),
            LrSchedule::Cosine {
                lr,
                warmup_steps,
                total_steps,
                min_lr,
            } if pos(lr) && pos(min_lr) && total_steps > warmup_steps => Ok(()),
            s => Err(AdamError::BadSchedule(format!("{s:?}"))),
        }
    }

    /// The learning rate for step `step` (0-based: the step about to be taken).
    pub fn lr(&self, step: u64) -> f32 {
        let (base, warmup) = match *self {
            LrSchedule::Constant { lr, warmup_steps }
            | LrSchedule::Exponential {
                lr, warmup_steps, ..
            }
            | LrSchedule::Cosine {
                lr, warmup_steps, ..
            } => (lr, warmup_steps),
        };
        if step < warmup {
            return base * (step + 1) as f32 / (warmup + 1) as f32;
        }
        let s = (step - warmup) as f64;
        match *self {
            LrSchedule::Constant { lr, .. } => lr,
            LrSchedule::Exponential {
                lr,
                gamma,
                decay_steps,
                min_lr,
                ..
            } => {
                ((f64::from(lr) * f64::from(gamma).powf(s / decay_steps as f64)) as f32).max(min_lr)
            }
            LrSchedule::Cosine {
                lr,
                total_steps,
                min_lr,
                ..
            } => {
                let span = (total_steps - warmup) as f64;
                let t = (s / span).min(1.0);
                let c = 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
                (f64::from(min_lr) + (f64::from(lr) - f64::from(min_lr)) * c) as f32
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Adam on f(x) = sum (x - c)^2 converges to c.
    #[test]
    fn minimises_a_quadratic() {
        let c = [1.5f32, -2.0, 0.25, 3.0];
        let mut x = vec![0f32; 4];
        let mut opt = Adam::new(
            4,
            AdamConfig {
                eps: 1e-8,
                ..Default::default()
            },
        )
        .unwrap();
        for _ in 0..2000 {
            let g: Vec<f32> = x.iter().zip(&c).map(|(x, c)| 2.0 * (x - c)).collect();
            opt.step(&mut x, &g, 0.01).unwrap();
        }
        for (x, c) in x.iter().zip(&c) {
            assert!((x - c).abs() < 1e-2, "{x} vs {c}");
        }
    }

    /// The first step of bias-corrected Adam moves every parameter by lr * sign(g).
    #[test]
    fn first_step_is_lr_times_sign() {
        let mut x = vec![0f32; 3];
        let mut opt = Adam::new(3, AdamConfig::default()).unwrap();
        opt.step(&mut x, &[3.0, -0.001, 50.0], 0.1).unwrap();
        for (x, e) in x.iter().zip([-0.1f32, 0.1, -0.1]) {
            assert!((x - e).abs() < 1e-5, "{x} vs {e}");
        }
        // A reference second step computed in f64 by the textbook formulas.
        let g2 = [1.0f64, 2.0, -4.0];
        let g1 = [3.0f64, -0.001, 50.0];
        let mut xr = [-0.1f64, 0.1, -0.1];
        for i in 0..3 {
            let m = 0.9 * (0.1 * g1[i]) + 0.1 * g2[i];
            let v = 0.99 * (0.01 * g1[i] * g1[i]) + 0.01 * g2[i] * g2[i];
            let mh = m / (1.0 - 0.81);
            let vh = v / (1.0 - 0.99f64.powi(2));
            xr[i] -= 0.1 * mh / (vh.sqrt() + 1e-15);
        }
        opt.step(&mut x, &[1.0, 2.0, -4.0], 0.1).unwrap();
        for (x, e) in x.iter().zip(xr) {
            assert!((f64::from(*x) - e).abs() < 1e-5, "{x} vs {e}");
        }
    }

    #[test]
    fn rejects_wrong_lengths_and_bad_config() {
        let mut opt = Adam::new(3, AdamConfig::default()).unwrap();
        assert!(opt.step(&mut [0.0; 2], &[0.0; 3], 0.1).is_err());
        assert!(opt.step(&mut [0.0; 3], &[0.0; 4], 0.1).is_err());
        assert!(Adam::new(
            3,
            AdamConfig {
                beta1: 1.0,
                ..Default::default()
            }
        )
        .is_err());
        assert!(Adam::from_state(AdamConfig::default(), 3, vec![0.0; 2], vec![0.0; 3]).is_err());
        assert!(
            Adam::from_state(AdamConfig::default(), 3, vec![0.0; 2], vec![f32::NAN; 2]).is_err()
        );
    }

    #[test]
    fn schedules() {
        let s = LrSchedule::Exponential {
            lr: 1e-2,
            warmup_steps: 10,
            gamma: 0.1,
            decay_steps: 100,
            min_lr: 1e-4,
        };
        s.validate().unwrap();
        assert!(s.lr(0) < s.lr(5) && s.lr(5) < s.lr(10));
        assert!((s.lr(10) - 1e-2).abs() < 1e-9);
        assert!((s.lr(110) - 1e-3).abs() < 1e-8);
        assert_eq!(s.lr(100_000), 1e-4);
        let c = LrSchedule::Cosine {
            lr: 1.0,
            warmup_steps: 0,
            total_steps: 100,
            min_lr: 0.0,
        };
        assert!((c.lr(0) - 1.0).abs() < 1e-6);
        assert!((c.lr(50) - 0.5).abs() < 1e-6);
        assert!(c.lr(100).abs() < 1e-6 && c.lr(1000).abs() < 1e-6);
        assert!(LrSchedule::Cosine {
            lr: 1.0,
            warmup_steps: 10,
            total_steps: 10,
            min_lr: 0.0
        }
        .validate()
        .is_err());
    }
}
