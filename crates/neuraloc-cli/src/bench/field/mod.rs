//! `neuraloc bench field`: the arguments, and the benchmarks of [`kernels`] (hash encoding and
//! MLP forward + backward throughput, GFLOP/s against plain sgemm, one training iteration of
//! the full field on a synthetic room) printed as one JSON object. Figures are medians of
//! several runs; run it on an otherwise idle machine.

mod kernels;

use clap::Args;
use kernels::{run as run_bench, BenchOptions};

#[derive(Args, Debug)]
pub struct FieldBenchArgs {
    /// Print one JSON object (the default output is the same object, pretty-printed).
    #[arg(long)]
    pub json: bool,
    /// Points per batch.
    #[arg(long, default_value_t = 1 << 18)]
    pub points: usize,
    /// Timed runs per figure (the median is reported).
    #[arg(long, default_value_t = 7)]
    pub runs: usize,
    /// Rayon threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Skip timing training iterations of the full field (`train_iter_ms`).
    #[arg(long)]
    pub no_train: bool,
}

pub fn run(args: FieldBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.points > 0, "--points must be positive");
    anyhow::ensure!(args.runs > 0, "--runs must be positive");
    let opts = BenchOptions {
        points: args.points,
        runs: args.runs,
        train: !args.no_train,
        ..BenchOptions::default()
    };
    let result = match args.threads {
        Some(t) => {
            anyhow::ensure!(t > 0, "--threads must be positive");
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()?
                .install(|| run_bench(&opts))
        }
        None => run_bench(&opts),
    };
    let text = if args.json {
        serde_json::to_string(&result)?
    } else {
        serde_json::to_string_pretty(&result)?
    };
    println!("{text}");
    Ok(())
}
