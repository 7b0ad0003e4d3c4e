//! Micro-benchmarks of the field's kernels, behind `neuraloc bench field --json`: hash
//! encoding forward + backward (points/s) at several table sizes, the MLP forward + backward
//! (points/s and GFLOP/s), and plain `gemm`-crate sgemm as the reference of what this CPU does.
//! Every figure is the median of several timed runs after a warm-up run; take them when the
//! machine is otherwise idle.

use std::time::Instant;

use serde::Serialize;

use crate::gemm_util::{sgemm, Strides};
use crate::hash_grid::{Aabb, HashGrid, HashGridConfig};
use crate::mlp::{Mlp, MlpConfig, MlpWorkspace};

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
}

impl Default for BenchOptions {
    /// 2^18 points, 7 runs, T in {15, 19, default}, the 32-128-128-16 MLP, 1024^3 sgemm.
    fn default() -> Self {
        BenchOptions {
            points: 1 << 18,
            runs: 7,
            log2_table_sizes: vec![15, 19],
            mlp_dims: vec![32, 128, 128, 16],
            sgemm_size: 1024,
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
    pub points: usize,
    pub runs: usize,
    pub threads: usize,
}

fn median_secs(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..runs.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[t.len() / 2]
}

/// Uniform points in a 6 x 4 x 3 m box, a room the size of a 7-Scenes scene.
fn room_points(n: usize, bounds: &Aabb) -> Vec<f32> {
    let w = crate::gradcheck::test_weights(n * 3, 42);
    let e = bounds.extent();
    w.chunks_exact(3)
        .flat_map(|p| (0..3).map(move |a| bounds.min[a] + (p[a] * 0.5 + 0.5) * e[a]))
        .collect()
}

/// Encoding throughput for one configuration.
pub fn bench_encode(config: &HashGridConfig, points: usize, runs: usize) -> EncodeFigure {
    let bounds = Aabb::new([-3.0, -2.0, -1.5], [3.0, 2.0, 1.5]).expect("valid box");
    let grid = HashGrid::new(config.clone(), bounds, 1).expect("valid config");
    let pts = room_points(points, &bounds);
    let mut out = vec![0f32; points * grid.output_dim()];
    let d_out = crate::gradcheck::test_weights(points * grid.output_dim(), 3);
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
    let input = crate::gradcheck::test_weights(points * dims[0], 5);
    let d_out = crate::gradcheck::test_weights(points * mlp.output_dim(), 6);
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
    let a = crate::gradcheck::test_weights(n * n, 7);
    let b = crate::gradcheck::test_weights(n * n, 8);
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

/// The MLP kernels' own shape as a bare product: one `BLOCK_ROWS x k x m` block on every
/// thread at once (what the MLP forward issues), GFLOP/s.
pub fn bench_sgemm_block(k: usize, m: usize, runs: usize) -> f64 {
    use rayon::prelude::*;
    let rows = crate::mlp::BLOCK_ROWS;
    let threads = rayon::current_num_threads();
    let reps = 64;
    let a = crate::gradcheck::test_weights(rows * k, 9);
    let b = crate::gradcheck::test_weights(k * m, 10);
    let mut cs: Vec<Vec<f32>> = (0..threads).map(|_| vec![0f32; rows * m]).collect();
    let t = median_secs(runs, || {
        cs.par_iter_mut().for_each(|c| {
            for _ in 0..reps {
                sgemm(
                    rows,
                    m,
                    k,
                    c,
                    Strides::row_major(m),
                    false,
                    &a,
                    Strides::row_major(k),
                    &b,
                    Strides::row_major(m),
                );
            }
        })
    });
    (2 * rows * k * m * reps * threads) as f64 / t / 1e9
}

/// Runs every benchmark. `train_iter_ms` is not measured here: the trainer lives above the
/// kernels and the CLI adds it.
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
        points: opts.points,
        runs: opts.runs,
        threads: rayon::current_num_threads(),
    }
}
