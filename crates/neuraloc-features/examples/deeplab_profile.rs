//! Times the DeepLab context encoder on a redkitchen frame (640x480, run at 641x481) and prints
//! the median total and the median time of each op kind and of the slowest layers.
//!
//! `cargo run --release -p neuraloc-features --example deeplab_profile [-- RUNS]`

use std::collections::BTreeMap;

use neuraloc_features::deeplab::ContextEncoder;

/// CPU time (user + system) of this process in ms, from /proc (Linux; 0 elsewhere). On a
/// machine shared with other jobs the wall time says little; CPU time / threads estimates the
/// wall time on idle cores.
fn cpu_ms() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|s| s.parse().ok()).unwrap_or(0.0)
        + f.get(12).and_then(|s| s.parse().ok()).unwrap_or(0.0);
    ticks * 10.0
}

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
    let mut cpu = Vec::new();
    let mut per_step: Vec<Vec<f64>> = Vec::new();
    let mut names = Vec::new();
    for _ in 0..runs {
        let t = std::time::Instant::now();
        let c0 = cpu_ms();
        enc.encode(&img)?;
        totals.push(t.elapsed().as_secs_f64() * 1e3);
        cpu.push(cpu_ms() - c0);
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
        "deeplab encode 640x480 (net 641x481): median {:.1} ms wall, {:.1} ms CPU over {runs} runs, {} threads",
        median(&mut totals),
        median(&mut cpu),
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
