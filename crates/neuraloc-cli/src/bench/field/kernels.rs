//! The field kernels' benchmarks behind `neuraloc bench field`: hash encoding forward + backward
//! (points/s) at several table sizes, the MLP forward + backward (points/s and GFLOP/s), plain
//! `gemm`-crate sgemm as the reference of what this CPU does, and one training iteration of the
//! full field on a synthetic box room. Every figure is the median of several timed runs after a
//! warm-up run; take them when the machine is otherwise idle.
//!
//! For comparing kernel variants on a machine shared with other jobs, the ignored tests at the
//! end print single-thread CPU-time figures per kernel and per training stage (`cargo test -p
//! neuraloc-cli --bin neuraloc bench::field::kernels -- --ignored --nocapture`).

use std::time::Instant;

use serde::Serialize;

use neuraloc_field::box_room::BoxRoom;
use neuraloc_field::field::NeuralField;
use neuraloc_field::gemm_util::{sgemm, Strides};
use neuraloc_field::gradcheck::test_weights;
use neuraloc_field::hash_grid::{Aabb, HashGrid, HashGridConfig};
use neuraloc_field::mlp::{Mlp, MlpConfig, MlpWorkspace, BLOCK_ROWS};
use neuraloc_field::rays::{FrameRays, RaySet};
use neuraloc_field::trainer::{
    default_field_config, default_truncation, TrainConfig, TrainError, Trainer, TrainingData,
};

/// What to measure and how long.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Points per encoding / MLP batch.
    pub points: usize,
    /// Timed runs per figure (the median is reported).
    pub runs: usize,
    /// Table sizes `T` for the encoding figures.
    pub log2_table_sizes: Vec<u32>,
    /// Layer sizes of the benchmarked MLP.
    pub mlp_dims: Vec<usize>,
    /// Square size of the reference sgemm.
    pub sgemm_size: usize,
    /// Also time training iterations of the full field.
    pub train: bool,
}

impl Default for BenchOptions {
    /// 2^18 points, 7 runs, T in {15, 19, default}, a 32-128-128-16 MLP (the hash encoding's 32
    /// features in, the semantic heads' width), 1024^3 sgemm, training iterations.
    fn default() -> Self {
        BenchOptions {
            points: 1 << 18,
            runs: 7,
            log2_table_sizes: vec![15, 19],
            mlp_dims: vec![32, 128, 128, 16],
            sgemm_size: 1024,
            train: true,
        }
    }
}

/// Encoding throughput at one table size.
#[derive(Clone, Debug, Serialize)]
pub struct EncodeFigure {
    pub log2_table_size: u32,
    pub params: usize,
    pub fwd_mpts_s: f64,
    pub fwd_bwd_mpts_s: f64,
}

/// The results; field names are the JSON keys.
#[derive(Clone, Debug, Serialize)]
pub struct FieldBench {
    /// Encode forward + backward (parameter gradient) at the default configuration, M points/s.
    pub encode_fwd_bwd_mpts_s: f64,
    /// The same per table size.
    pub encode: Vec<EncodeFigure>,
    /// MLP forward + backward (parameter and input gradients), M points/s.
    pub mlp_fwd_bwd_mpts_s: f64,
    /// The same in GFLOP/s (3 products per layer).
    pub mlp_gflops: f64,
    pub mlp_dims: Vec<usize>,
    /// Plain sgemm (`gemm` crate, all threads), GFLOP/s, square `sgemm_size`.
    pub sgemm_gflops: f64,
    /// Plain single-threaded sgemm on one block of the MLP's widest layer, times the threads.
    pub sgemm_block_gflops: f64,
    /// One training iteration at the default settings on a synthetic room, milliseconds
    /// (absent when not measured).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub train_iter_ms: Option<f64>,
    pub points: usize,
    pub runs: usize,
    pub threads: usize,
}

/// The median of `runs` (at least one) timings of `f` after an untimed warm-up call, each the
/// difference of `clock` (seconds) across the call.
fn median_timing(runs: usize, clock: impl Fn() -> f64, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let start = clock();
            f();
            clock() - start
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// [`median_timing`] in wall-clock seconds.
fn median_secs(runs: usize, f: impl FnMut()) -> f64 {
    let origin = Instant::now();
    median_timing(runs, || origin.elapsed().as_secs_f64(), f)
}

/// The benchmarks' scene: an empty room of 7-Scenes size.
fn room_bounds() -> Aabb {
    BoxRoom::SEVEN_SCENES.bounds(0.0).expect("a valid box")
}

/// `n` points spread uniformly over `bounds` (`n x 3`).
fn room_points(n: usize, bounds: &Aabb) -> Vec<f32> {
    let w = test_weights(n * 3, 42);
    let e = bounds.extent();
    w.chunks_exact(3)
        .flat_map(|p| (0..3).map(move |a| bounds.min[a] + (p[a] * 0.5 + 0.5) * e[a]))
        .collect()
}

/// Encoding throughput for one configuration.
pub fn bench_encode(config: &HashGridConfig, points: usize, runs: usize) -> EncodeFigure {
    let bounds = room_bounds();
    let grid = HashGrid::new(config.clone(), bounds, 1).expect("valid config");
    let pts = room_points(points, &bounds);
    let mut out = vec![0f32; points * grid.output_dim()];
    let d_out = test_weights(points * grid.output_dim(), 3);
    let mut grad = vec![0f32; grid.num_params()];
    let fwd = median_secs(runs, || grid.encode(&pts, &mut out).expect("encode"));
    let both = median_secs(runs, || {
        grid.encode(&pts, &mut out).expect("encode");
        grid.backward(&pts, &d_out, Some(&mut grad), None)
            .expect("backward");
    });
    EncodeFigure {
        log2_table_size: config.log2_table_size,
        params: grid.num_params(),
        fwd_mpts_s: points as f64 / fwd / 1e6,
        fwd_bwd_mpts_s: points as f64 / both / 1e6,
    }
}

/// MLP forward + backward throughput: (M points/s, GFLOP/s).
pub fn bench_mlp(dims: &[usize], points: usize, runs: usize) -> (f64, f64) {
    let cfg = MlpConfig::relu(dims);
    let mlp = Mlp::new(cfg.clone(), 1).expect("valid MLP");
    let input = test_weights(points * dims[0], 5);
    let d_out = test_weights(points * mlp.output_dim(), 6);
    let mut ws = MlpWorkspace::new();
    let mut grad = vec![0f32; mlp.num_params()];
    let mut d_in = vec![0f32; input.len()];
    let t = median_secs(runs, || {
        mlp.forward(&input, &mut ws).expect("forward");
        mlp.backward(&input, &d_out, &mut ws, &mut grad, Some(&mut d_in))
            .expect("backward");
    });
    let flops = (cfg.train_flops_per_point() * points) as f64;
    (points as f64 / t / 1e6, flops / t / 1e9)
}

/// Square sgemm with the `gemm` crate's own threading, GFLOP/s.
pub fn bench_sgemm(n: usize, runs: usize) -> f64 {
    let a = test_weights(n * n, 7);
    let b = test_weights(n * n, 8);
    let mut c = vec![0f32; n * n];
    let threads = rayon::current_num_threads();
    let t = median_secs(runs, || unsafe {
        // SAFETY: three n x n row-major buffers, c distinct from a and b.
        gemm::gemm(
            n,
            n,
            n,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            n as isize,
            b.as_ptr(),
            1,
            n as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(threads),
        )
    });
    2.0 * (n as f64).powi(3) / t / 1e9
}

/// `reps` row-major products `c (m x n) = a (m x k) b (k x n)` through the field's
/// [`sgemm`], on the calling thread.
fn repeated_sgemm(
    reps: usize,
    (m, n, k): (usize, usize, usize),
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
) {
    for _ in 0..reps {
        sgemm(
            m,
            n,
            k,
            c,
            Strides::row_major(n),
            false,
            a,
            Strides::row_major(k),
            b,
            Strides::row_major(n),
        );
    }
}

/// The MLP kernels' own shape as a bare product: one `BLOCK_ROWS x k x m` block on every
/// thread at once (what the MLP forward issues), GFLOP/s.
pub fn bench_sgemm_block(k: usize, m: usize, runs: usize) -> f64 {
    use rayon::prelude::*;
    let threads = rayon::current_num_threads();
    let reps = 64;
    let a = test_weights(BLOCK_ROWS * k, 9);
    let b = test_weights(k * m, 10);
    let mut cs: Vec<Vec<f32>> = (0..threads).map(|_| vec![0f32; BLOCK_ROWS * m]).collect();
    let t = median_secs(runs, || {
        cs.par_iter_mut()
            .for_each(|c| repeated_sgemm(reps, (BLOCK_ROWS, m, k), &a, &b, c))
    });
    (2 * BLOCK_ROWS * k * m * reps * threads) as f64 / t / 1e9
}

/// A synthetic scene for the trainer: cameras inside the empty 7-Scenes-sized box room looking
/// in random directions, exact depths to the walls, and colours, context features and keypoint
/// descriptors that are smooth functions of the hit point.
pub fn synthetic_training_data(
    frames: usize,
    rays_per_frame: usize,
    keypoints_per_frame: usize,
    desc_dim: usize,
    ctx_dim: usize,
    seed: u64,
) -> Result<TrainingData, TrainError> {
    let room = BoxRoom::SEVEN_SCENES;
    let feature = |h: [f32; 3], k: usize| -> f32 {
        let f = 1.0 + (k % 7) as f32;
        (f * h[0] + 0.7 * (k as f32) + 1.3 * f * h[1]).sin() * (0.5 * f * h[2] + k as f32).cos()
    };
    let rays = |n: usize, f: usize, stream: u64, with_desc: bool| -> RaySet {
        let r = test_weights(n * 3 + 3, seed ^ (stream << 20) ^ f as u64);
        let cam = [r[0] * 2.0, r[1] * 1.2, r[2] * 0.8];
        let mut set = RaySet::from_origin(cam);
        for i in 0..n {
            let v = [r[3 + 3 * i], r[4 + 3 * i], r[5 + 3 * i] + 1e-3];
            let norm = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-3);
            let d = [v[0] / norm, v[1] / norm, v[2] / norm];
            let t = room.cast(cam, d);
            let h = [cam[0] + t * d[0], cam[1] + t * d[1], cam[2] + t * d[2]];
            set.push(d, t);
            let c = ((h[0] * 2.0).floor() + (h[1] * 2.0).floor() + (h[2] * 2.0).floor()) as i32;
            let g = if c.rem_euclid(2) == 0 { 0.8 } else { 0.2 };
            set.push_colour([g, 0.5 + 0.4 * h[2] / 1.5, 1.0 - g]);
            set.contexts
                .extend_stored((0..ctx_dim).map(|k| feature(h, k)));
            if with_desc {
                let desc: Vec<f32> = (0..desc_dim).map(|k| feature(h, k + 1000)).collect();
                let n = desc.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
                let unit: Vec<f32> = desc.iter().map(|x| x / n).collect();
                set.push_descriptor(&unit);
            }
        }
        set
    };
    let frames = (0..frames)
        .map(|f| FrameRays {
            pixels: rays(rays_per_frame, f, 1, false),
            keypoints: rays(keypoints_per_frame, f, 2, true),
        })
        .collect();
    TrainingData::new(frames, room_bounds(), desc_dim, ctx_dim)
}

/// The trainer of the training benchmarks: the default settings (`TrainConfig::for_data`, the
/// paper's field) on 8 frames of [`synthetic_training_data`] with 64-d descriptors and 256-d
/// context, after one untimed iteration.
fn benchmark_trainer() -> Result<(TrainingData, Trainer), TrainError> {
    let data = synthetic_training_data(8, 8192, 512, 64, 256, 11)?;
    let field = NeuralField::new(default_field_config(&data), *data.bounds(), 1)?;
    let config = TrainConfig::for_data(&data, default_truncation(data.bounds()));
    let mut trainer = Trainer::new(field, config)?;
    trainer.step(&data)?;
    Ok((data, trainer))
}

/// Median wall-clock milliseconds of one training iteration of [`benchmark_trainer`].
pub fn bench_train_iter(runs: usize) -> Result<f64, TrainError> {
    let (data, mut trainer) = benchmark_trainer()?;
    let mut t = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let start = Instant::now();
        trainer.step(&data)?;
        t.push(start.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

/// Runs every benchmark.
pub fn run(opts: &BenchOptions) -> FieldBench {
    let default = HashGridConfig::default();
    let mut sizes = opts.log2_table_sizes.clone();
    if !sizes.contains(&default.log2_table_size) {
        sizes.push(default.log2_table_size);
    }
    let encode: Vec<EncodeFigure> = sizes
        .iter()
        .map(|&t| {
            let cfg = HashGridConfig {
                log2_table_size: t,
                ..default.clone()
            };
            bench_encode(&cfg, opts.points, opts.runs)
        })
        .collect();
    let encode_default = encode
        .iter()
        .find(|e| e.log2_table_size == default.log2_table_size)
        .map(|e| e.fwd_bwd_mpts_s)
        .unwrap_or(f64::NAN);
    let (mlp_mpts, mlp_gflops) = bench_mlp(&opts.mlp_dims, opts.points, opts.runs);
    let widest = opts
        .mlp_dims
        .windows(2)
        .max_by_key(|w| w[0] * w[1])
        .map(|w| (w[0], w[1]))
        .unwrap_or((1, 1));
    FieldBench {
        encode_fwd_bwd_mpts_s: encode_default,
        encode,
        mlp_fwd_bwd_mpts_s: mlp_mpts,
        mlp_gflops,
        mlp_dims: opts.mlp_dims.clone(),
        sgemm_gflops: bench_sgemm(opts.sgemm_size, opts.runs),
        sgemm_block_gflops: bench_sgemm_block(widest.0, widest.1, opts.runs),
        train_iter_ms: if opts.train {
            Some(bench_train_iter(opts.runs).expect("the synthetic training data is valid"))
        } else {
            None
        },
        points: opts.points,
        runs: opts.runs,
        threads: rayon::current_num_threads(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The benchmark runs end to end on tiny sizes and reports positive, finite figures.
    #[test]
    fn tiny_run_reports_finite_figures() {
        let r = run(&BenchOptions {
            points: 2000,
            runs: 1,
            log2_table_sizes: vec![12],
            mlp_dims: vec![8, 16, 4],
            sgemm_size: 64,
            train: false,
        });
        for v in [
            r.encode_fwd_bwd_mpts_s,
            r.mlp_fwd_bwd_mpts_s,
            r.mlp_gflops,
            r.sgemm_gflops,
            r.sgemm_block_gflops,
        ] {
            assert!(v.is_finite() && v > 0.0, "{r:?}");
        }
        assert_eq!(r.encode.len(), 2);
        let json = serde_json::to_value(&r).unwrap();
        assert!(json.get("mlp_gflops").is_some());
    }

    /// The synthetic scene is valid training data with exact depths inside the room.
    #[test]
    fn synthetic_scene_trains() {
        let data = synthetic_training_data(2, 256, 32, 8, 4, 1).unwrap();
        assert_eq!(data.frames().len(), 2);
        let (dmin, dmax) = data.depth_range();
        assert!(dmin > 0.0 && dmax < 8.0, "{dmin} {dmax}");
        for r in &data.frames()[0].pixels.depths {
            assert!(*r > 0.0);
        }
    }
}

/// Single-thread CPU-time figures, the steadiest measure on a machine shared with other jobs
/// for comparing kernel variants; printed, never asserted, and not part of the reported JSON.
#[cfg(test)]
mod single_thread_cpu_time {
    use neuraloc_field::adam::{Adam, AdamConfig};
    use neuraloc_field::gradcheck::on_threads;
    use neuraloc_util::clock::thread_cpu_seconds;

    use super::*;

    /// [`median_timing`] in CPU seconds of the calling thread.
    fn median_cpu_secs(runs: usize, f: impl FnMut()) -> f64 {
        median_timing(runs, thread_cpu_seconds, f)
    }

    /// Throughput of each kernel on one thread: the hash encoding per table size, MLPs of three
    /// shapes, sgemm on a square and on an MLP block, and an Adam step over a paper-sized grid.
    #[test]
    #[ignore = "a benchmark, not a test"]
    fn kernel_figures() {
        on_threads(1, || {
            let n = 1 << 16;
            let bounds = room_bounds();
            let pts = room_points(n, &bounds);
            for t in [12u32, 15, 16, 19] {
                let cfg = HashGridConfig {
                    log2_table_size: t,
                    ..Default::default()
                };
                let grid = HashGrid::new(cfg, bounds, 1).unwrap();
                let mut out = vec![0f32; n * grid.output_dim()];
                let d_out = test_weights(n * grid.output_dim(), 3);
                let mut grad = vec![0f32; grid.num_params()];
                let mut d_points = vec![0f32; n * 3];
                let fwd = median_cpu_secs(5, || grid.encode(&pts, &mut out).unwrap());
                let bwd_tables = median_cpu_secs(5, || {
                    grid.backward(&pts, &d_out, Some(&mut grad), None).unwrap()
                });
                let bwd_points = median_cpu_secs(5, || {
                    grid.backward(&pts, &d_out, None, Some(&mut d_points))
                        .unwrap()
                });
                let mpts = |secs: f64| n as f64 / secs / 1e6;
                println!(
                    "T={t}: fwd {:.2} Mpts/s, bwd(tables) {:.2}, bwd(points) {:.2}, fwd+bwd {:.2} (1 thread, CPU time)",
                    mpts(fwd),
                    mpts(bwd_tables),
                    mpts(bwd_points),
                    mpts(fwd + bwd_tables)
                );
            }
            for dims in [vec![32, 128, 128, 16], vec![32, 32, 16], vec![32, 128, 256]] {
                let cfg = MlpConfig::relu(&dims);
                let mlp = Mlp::new(cfg.clone(), 1).unwrap();
                let input = test_weights(n * dims[0], 5);
                let d_out = test_weights(n * mlp.output_dim(), 6);
                let mut ws = MlpWorkspace::new();
                let mut grad = vec![0f32; mlp.num_params()];
                let mut d_in = vec![0f32; input.len()];
                let fwd = median_cpu_secs(5, || {
                    mlp.forward(&input, &mut ws).unwrap();
                });
                let fwd_bwd = median_cpu_secs(5, || {
                    mlp.forward(&input, &mut ws).unwrap();
                    mlp.backward(&input, &d_out, &mut ws, &mut grad, Some(&mut d_in))
                        .unwrap();
                });
                let flops = cfg.train_flops_per_point() as f64 * n as f64;
                println!(
                    "MLP {dims:?}: fwd {:.2} Mpts/s, fwd+bwd {:.2} Mpts/s = {:.1} GFLOP/s (1 thread, CPU time)",
                    n as f64 / fwd / 1e6,
                    n as f64 / fwd_bwd / 1e6,
                    flops / fwd_bwd / 1e9
                );
            }
            for (reps, runs, (m, k, cols)) in
                [(1, 3, (1024, 1024, 1024)), (100, 5, (BLOCK_ROWS, 128, 128))]
            {
                let a = test_weights(m * k, 1);
                let b = test_weights(k * cols, 2);
                let mut c = vec![0f32; m * cols];
                let t =
                    median_cpu_secs(runs, || repeated_sgemm(reps, (m, cols, k), &a, &b, &mut c));
                println!(
                    "sgemm {m}x{k}x{cols}: {:.1} GFLOP/s (1 thread, CPU time)",
                    (2 * reps * m * k * cols) as f64 / t / 1e9
                );
            }
            let params = 2_900_000;
            let mut p = vec![0.1f32; params];
            let g = test_weights(params, 1);
            let mut adam = Adam::new(params, AdamConfig::default()).unwrap();
            let t = median_cpu_secs(5, || adam.step(&mut p, &g, 1e-3).unwrap());
            println!(
                "adam step over {params} parameters: {:.2} ms (1 thread, CPU time)",
                t * 1e3
            );
        });
    }

    /// CPU milliseconds of one training iteration of [`benchmark_trainer`] on one thread, and
    /// the wall time per stage. `NEURALOC_TRAIN_ITERS` sets the timed iterations (15).
    #[test]
    #[ignore = "a benchmark, not a test"]
    fn train_iter_figures() {
        on_threads(1, || {
            let (data, mut trainer) = benchmark_trainer().unwrap();
            for _ in 0..2 {
                trainer.step(&data).unwrap();
            }
            trainer.reset_times();
            let iters = std::env::var("NEURALOC_TRAIN_ITERS")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(15);
            let mut t: Vec<f64> = (0..iters)
                .map(|_| {
                    let start = thread_cpu_seconds();
                    trainer.step(&data).unwrap();
                    (thread_cpu_seconds() - start) * 1e3
                })
                .collect();
            t.sort_by(f64::total_cmp);
            let times = trainer.times();
            let per = |s: f64| 1e3 * s / times.iterations as f64;
            println!(
                "train iter: {:.2} ms CPU (median, 1 thread; min {:.2}); wall per stage: batches {:.2} geo_fwd {:.2} render {:.2} geo_mlp_bwd {:.2} geo_grid_bwd {:.2} sem_w {:.2} sem_enc {:.2} sem_mlps {:.2} sem_grid_bwd {:.2} adam {:.2}",
                t[t.len() / 2],
                t[0],
                per(times.batches),
                per(times.field.geo_forward),
                per(times.field.render_losses),
                per(times.field.geo_mlp_backward),
                per(times.field.geo_grid_backward),
                per(times.field.sem_weights),
                per(times.field.sem_encode),
                per(times.field.sem_mlps),
                per(times.field.sem_grid_backward),
                per(times.adam),
            );
        });
    }
}
