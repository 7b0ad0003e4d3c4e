//! Times the DeepLab context encoder on a redkitchen frame (640x480, run at 641x481) and prints
//! the median total and the median time of each op kind and of the slowest layers.
//!
//! `cargo run --release -p neuraloc-features --example deeplab_profile [-- RUNS]`

use std::collections::BTreeMap;

use neuraloc_features::deeplab::ContextEncoder;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let runs: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(7);
    let shared =
        neuraloc_data::shared::shared_dir().ok_or_else(|| anyhow::anyhow!("no shared dir"))?;
    let img = image::open(shared.join("data/7scenes-redkitchen/frame-000000.color.jpg"))?.to_rgb8();
    let enc = ContextEncoder::load_default()?;
    enc.encode(&img)?; // warm-up
    let mut totals = Vec::new();
    let mut per_step: Vec<Vec<f64>> = Vec::new();
    let mut names = Vec::new();
    for _ in 0..runs {
        let t = std::time::Instant::now();
        enc.encode(&img)?;
        totals.push(t.elapsed().as_secs_f64() * 1e3);
        let prof = enc.profile(&img)?;
        if per_step.is_empty() {
            per_step = vec![Vec::new(); prof.len()];
            names = prof.iter().map(|s| s.name.clone()).collect();
        }
        for (v, s) in per_step.iter_mut().zip(&prof) {
            v.push(s.seconds * 1e3);
        }
    }
    println!(
        "deeplab encode 640x480 (net 641x481): median {:.1} ms over {runs} runs, {} threads",
        median(&mut totals),
        rayon::current_num_threads()
    );
    let mut by_kind: BTreeMap<String, f64> = BTreeMap::new();
    let mut steps: Vec<(String, f64)> = Vec::new();
    for (name, v) in names.iter().zip(per_step.iter_mut()) {
        let m = median(v);
        let kind = name.rsplit('.').next().unwrap_or(name).to_string();
        *by_kind.entry(kind).or_default() += m;
        steps.push((name.clone(), m));
    }
    println!("per op kind (ms, with logits):");
    for (k, v) in &by_kind {
        println!("  {k:<22} {v:8.2}");
    }
    steps.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("slowest steps (ms):");
    for (n, v) in steps.iter().take(12) {
        println!("  {n:<28} {v:8.2}");
    }
    Ok(())
}
