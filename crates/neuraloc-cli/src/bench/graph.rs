//! `neuraloc bench graph`: the matching graph's scoring (`localize::build_graph`) on seeded
//! random unit features at a query's sizes (redkitchen's: 2048 keypoints against about 4,500
//! candidates, 64-d descriptors, 256-d context), median and p95 milliseconds over repeats. The
//! stage alone, without the noise of the networks that run before it in `bench localize`.

use clap::Args;
use neuraloc::localize::{build_graph, GraphConfig, Side};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

#[derive(Args, Debug)]
pub struct GraphBenchArgs {
    /// Query keypoints (rows).
    #[arg(long, default_value_t = 2048)]
    pub keypoints: usize,
    /// Candidate points (columns).
    #[arg(long, default_value_t = 4500)]
    pub candidates: usize,
    /// Descriptor dimension.
    #[arg(long, default_value_t = 64)]
    pub desc_dim: usize,
    /// Context dimension.
    #[arg(long, default_value_t = 256)]
    pub ctx_dim: usize,
    /// Timed repeats (after one warm-up).
    #[arg(long, default_value_t = 30)]
    pub repeats: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print JSON instead of a line of text.
    #[arg(long)]
    pub json: bool,
}

/// Unit rows: a shared direction (weight `shared`) plus independent noise, so that rows
/// agree as much as a scene's context features do (random 256-d rows would be orthogonal and
/// the context filter would drop every pair).
fn unit_rows(rng: &mut ChaCha8Rng, rows: usize, dim: usize, shared: f32) -> Vec<f32> {
    let base: Vec<f32> = (0..dim)
        .map(|k| ((k * 7 % 11) as f32 - 5.0) / 5.0)
        .collect();
    let mut v: Vec<f32> = (0..rows * dim)
        .map(|i| shared * base[i % dim] + rng.gen_range(-1.0..1.0))
        .collect();
    for r in v.chunks_mut(dim) {
        let n = r.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
        r.iter_mut().for_each(|x| *x /= n);
    }
    v
}

pub fn run(args: GraphBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.keypoints > 0 && args.candidates > 0 && args.desc_dim > 0 && args.repeats > 0,
        "--keypoints, --candidates, --desc-dim and --repeats must be at least 1"
    );
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let (m, n) = (args.keypoints, args.candidates);
    let qd = unit_rows(&mut rng, m, args.desc_dim, 0.0);
    let qc = unit_rows(&mut rng, m, args.ctx_dim, 1.5);
    let md = unit_rows(&mut rng, n, args.desc_dim, 0.0);
    let mc = unit_rows(&mut rng, n, args.ctx_dim, 1.5);
    let side = |desc: &'static [f32], ctx: &'static [f32]| Side {
        desc,
        desc_dim: args.desc_dim,
        ctx,
        ctx_dim: args.ctx_dim,
    };
    // The features live for the whole run.
    let (qd, qc, md, mc) = (qd.leak(), qc.leak(), md.leak(), mc.leak());
    let cfg = GraphConfig::default();
    let mut ms = Vec::with_capacity(args.repeats);
    let mut edges = 0;
    for r in 0..=args.repeats {
        let t = std::time::Instant::now();
        let g = build_graph(side(qd, qc), side(md, mc), &cfg)?;
        if r > 0 {
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        edges = g.edges();
    }
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    let gmac = (m * n * args.desc_dim) as f64 * 1e-9;
    let out = json!({
        "keypoints": m,
        "candidates": n,
        "desc_dim": args.desc_dim,
        "ctx_dim": args.ctx_dim,
        "repeats": args.repeats,
        "threads": rayon::current_num_threads(),
        "median_ms": at(0.5),
        "p95_ms": at(0.95),
        "descriptor_gflops_at_median": 2.0 * gmac / (at(0.5) * 1e-3),
        "edges": edges,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "graph {m} x {n}: median {:.2} ms, p95 {:.2} ms ({:.1} GFLOP/s of descriptor products), {edges} edges",
            at(0.5),
            at(0.95),
            out["descriptor_gflops_at_median"].as_f64().unwrap_or(0.0)
        );
    }
    Ok(())
}
