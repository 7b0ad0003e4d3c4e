//! Where the time of a training iteration goes, at the default (paper) settings: a synthetic
//! room of 7-Scenes size (6 x 4 x 3 m, depths 0.3-5 m) with 64-d descriptors and 256-d
//! context, timed per stage. This backs `train_iter_ms` of `neuraloc bench field`; the figures
//! mean something only on an otherwise idle machine.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::field::NeuralField;
use crate::hash_grid::Aabb;
use crate::trainer::{
    default_field_config, FrameRays, TrainConfig, TrainError, TrainTimes, Trainer, TrainingData,
};

/// What to profile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProfileOptions {
    /// Untimed iterations first (buffers grow, caches warm).
    pub warmup: u64,
    /// Timed iterations.
    pub iterations: u64,
    pub desc_dim: usize,
    pub ctx_dim: usize,
    pub seed: u64,
}

impl Default for ProfileOptions {
    fn default() -> Self {
        ProfileOptions {
            warmup: 5,
            iterations: 30,
            desc_dim: 64,
            ctx_dim: 256,
            seed: 0,
        }
    }
}

/// Milliseconds per iteration, by stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainProfile {
    pub train_iter_ms: f64,
    pub batches_ms: f64,
    pub geo_forward_ms: f64,
    pub render_losses_ms: f64,
    pub geo_mlp_backward_ms: f64,
    pub geo_grid_backward_ms: f64,
    pub sem_weights_ms: f64,
    pub sem_encode_ms: f64,
    pub sem_mlps_ms: f64,
    pub sem_grid_backward_ms: f64,
    pub adam_ms: f64,
    /// Samples through the geometry branch per iteration.
    pub geometry_samples: usize,
    /// Samples through the semantic branch per iteration.
    pub semantic_samples: usize,
    pub field_params: usize,
    pub iterations: u64,
    pub threads: usize,
}

const ROOM_MIN: [f32; 3] = [-3.0, -2.0, -1.5];
const ROOM_MAX: [f32; 3] = [3.0, 2.0, 1.5];

/// Distance to the wall of the room along a unit ray from inside it.
fn cast(o: [f32; 3], d: [f32; 3]) -> f32 {
    (0..3)
        .filter(|&a| d[a].abs() > 1e-9)
        .map(|a| {
            let wall = if d[a] > 0.0 { ROOM_MAX[a] } else { ROOM_MIN[a] };
            (wall - o[a]) / d[a]
        })
        .fold(f32::INFINITY, f32::min)
}

/// Frames of rays from random cameras in the room: 40 x 30 pixel rays, 300 keypoints each.
fn synthetic_data(opts: &ProfileOptions) -> Result<TrainingData, TrainError> {
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let unit = |rng: &mut ChaCha8Rng| {
        let v: [f32; 3] = std::array::from_fn(|_| rng.gen_range(-1.0f32..1.0));
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-6);
        [v[0] / n, v[1] / n, v[2] / n]
    };
    let mut frames = Vec::new();
    for _ in 0..8 {
        let o: [f32; 3] =
            std::array::from_fn(|a| rng.gen_range(ROOM_MIN[a] + 0.5..ROOM_MAX[a] - 0.5));
        let mut fr = FrameRays::default();
        for k in 0..(40 * 30 + 300) {
            let d = unit(&mut rng);
            let t = cast(o, d).min(5.0);
            let set = if k < 1200 {
                &mut fr.pixels
            } else {
                &mut fr.keypoints
            };
            set.origins.push(o);
            set.directions.push(d);
            set.depths.push(t);
            if k < 1200 {
                set.colours.push([0.5, 0.4, 0.3]);
            } else {
                set.descriptors
                    .extend((0..opts.desc_dim).map(|_| rng.gen_range(-1.0f32..1.0)));
            }
            set.contexts
                .extend((0..opts.ctx_dim).map(|_| rng.gen_range(0.0f32..1.0)));
        }
        frames.push(fr);
    }
    let bounds = Aabb::new(ROOM_MIN, ROOM_MAX)
        .map_err(|e| TrainError::BadData(format!("profile room: {e}")))?;
    TrainingData::new(frames, bounds, opts.desc_dim, opts.ctx_dim)
}

/// Trains the default field on the synthetic room and reports the time per iteration.
pub fn profile_training(opts: &ProfileOptions) -> Result<TrainProfile, TrainError> {
    let data = synthetic_data(opts)?;
    let fc = default_field_config(&data);
    let tc =
        TrainConfig::for_data(&data, fc.truncation).with_iterations(opts.warmup + opts.iterations);
    let field = NeuralField::new(fc, *data.bounds(), opts.seed)?;
    let field_params = field.num_params();
    let geometry_samples = tc.rays_per_batch * tc.sampling.samples_per_ray();
    let semantic_samples =
        (tc.keypoints_per_batch + tc.context_rays_per_batch) * tc.semantic_samples;
    let mut trainer = Trainer::new(field, tc)?;
    for _ in 0..opts.warmup {
        trainer.step(&data)?;
    }
    trainer.reset_times();
    for _ in 0..opts.iterations {
        trainer.step(&data)?;
    }
    let t: TrainTimes = trainer.times();
    let per = |s: f64| 1e3 * s / t.iterations.max(1) as f64;
    Ok(TrainProfile {
        train_iter_ms: per(t.total()),
        batches_ms: per(t.batches),
        geo_forward_ms: per(t.field.geo_forward),
        render_losses_ms: per(t.field.render_losses),
        geo_mlp_backward_ms: per(t.field.geo_mlp_backward),
        geo_grid_backward_ms: per(t.field.geo_grid_backward),
        sem_weights_ms: per(t.field.sem_weights),
        sem_encode_ms: per(t.field.sem_encode),
        sem_mlps_ms: per(t.field.sem_mlps),
        sem_grid_backward_ms: per(t.field.sem_grid_backward),
        adam_ms: per(t.adam),
        geometry_samples,
        semantic_samples,
        field_params,
        iterations: t.iterations,
        threads: rayon::current_num_threads(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The profile runs and its stages add up (two timed iterations keep it cheap).
    #[test]
    fn profile_runs_and_accounts_for_its_time() {
        let p = profile_training(&ProfileOptions {
            warmup: 1,
            iterations: 2,
            desc_dim: 8,
            ctx_dim: 8,
            seed: 1,
        })
        .unwrap();
        let parts = p.batches_ms
            + p.geo_forward_ms
            + p.render_losses_ms
            + p.geo_mlp_backward_ms
            + p.geo_grid_backward_ms
            + p.sem_weights_ms
            + p.sem_encode_ms
            + p.sem_mlps_ms
            + p.sem_grid_backward_ms
            + p.adam_ms;
        assert!(
            p.train_iter_ms > 0.0
                && (parts - p.train_iter_ms).abs() < 1e-6 * p.train_iter_ms.max(1.0)
        );
        assert_eq!(p.iterations, 2);
        assert!(p.geometry_samples > 0 && p.semantic_samples > 0);
    }

    /// The default profile, printed (manual: `cargo test -p neuraloc-field --release
    /// print_default_profile -- --ignored --nocapture`).
    #[test]
    #[ignore]
    fn print_default_profile() {
        let mut opts = ProfileOptions::default();
        if let Some(n) = std::env::var("NEURALOC_PROFILE_ITERS")
            .ok()
            .and_then(|v| v.parse().ok())
        {
            opts.iterations = n;
        }
        let p = profile_training(&opts).unwrap();
        println!("{}", serde_json::to_string_pretty(&p).unwrap());
    }
}
