//! `neuraloc bench geometry`: the arguments and the printing of the absolute-pose and
//! assignment benchmark ([`problems`]), run on seeded synthetic problems or on a problem file
//! shared with `bench/poselib_compare.py`.

mod problems;

use anyhow::Context;
use clap::Args;
use problems::{
    read_problem_file, run_assignment_cases, run_pnp_case, standard_cases, write_problem_file,
    BenchRecord, BENCH_THRESHOLD_PX,
};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct GeometryArgs {
    /// Print a JSON array of records (one per case) instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Problems per absolute-pose case.
    #[arg(long, default_value_t = 100)]
    pub problems_per_case: usize,
    /// Seed of the synthetic problems.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Inlier threshold in pixels.
    #[arg(long, default_value_t = BENCH_THRESHOLD_PX)]
    pub threshold_px: f64,
    /// Run on the problems of this file (as written by --write-problems) instead.
    #[arg(long)]
    pub problems: Option<PathBuf>,
    /// Write the seeded problems to this file and exit (for bench/poselib_compare.py).
    #[arg(long)]
    pub write_problems: Option<PathBuf>,
    /// Skip the assignment cases.
    #[arg(long)]
    pub no_assignment: bool,
    /// Repetitions of each assignment case.
    #[arg(long, default_value_t = 10)]
    pub assignment_repeats: usize,
}

pub fn run(args: GeometryArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.threshold_px.is_finite() && args.threshold_px > 0.0,
        "--threshold-px must be a positive number (got {})",
        args.threshold_px
    );
    if let Some(path) = &args.write_problems {
        let cases = standard_cases(args.problems_per_case, args.seed);
        write_problem_file(path, &cases, args.threshold_px)
            .with_context(|| format!("writing the problem file {}", path.display()))?;
        eprintln!(
            "wrote {} cases x {} problems to {}",
            cases.len(),
            args.problems_per_case,
            path.display()
        );
        return Ok(());
    }
    let (threshold, cases) = match &args.problems {
        Some(path) => read_problem_file(path)
            .with_context(|| format!("reading the problem file {}", path.display()))?,
        None => (
            args.threshold_px,
            standard_cases(args.problems_per_case, args.seed),
        ),
    };
    let mut records: Vec<BenchRecord> = Vec::new();
    for case in &cases {
        let rec = run_pnp_case(case, threshold);
        if !args.json {
            print_row(&rec);
        }
        records.push(rec);
    }
    if !args.no_assignment {
        for rec in run_assignment_cases(args.assignment_repeats, args.seed) {
            if !args.json {
                print_row(&rec);
            }
            records.push(rec);
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&records)?);
    }
    Ok(())
}

fn print_row(r: &BenchRecord) {
    let opt = |v: Option<f64>, digits: usize| match v {
        Some(x) => format!("{x:.digits$}"),
        None => "-".into(),
    };
    println!(
        "{:<34} n={:<5} success={:<6} rot={:<8} trans_rel={:<9} {:.3} ms/call ({:.3} ms CPU)",
        r.case,
        r.n,
        opt(r.success_rate, 3),
        opt(r.median_rot_deg, 4),
        opt(r.median_trans_rel, 5),
        r.ms_per_call,
        r.cpu_ms_per_call
    );
}
