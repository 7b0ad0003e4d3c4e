//! Times XFeat's full extraction on a redkitchen frame (640x480): median wall and CPU time per
//! frame, and the median wall time of every stage (network layers, input, detection).
//!
//! `cargo run --release -p neuraloc-features --example xfeat_profile [-- RUNS]`

use neuraloc_features::extractor::LocalFeatureExtractor;
use neuraloc_features::image_input::RgbImage;
use neuraloc_features::xfeat::{Profile, XFeat};

/// CPU time (user + system) of this process in ms, from /proc (Linux; 0 elsewhere). On a
/// machine shared with other jobs wall time says little; CPU time / threads estimates the wall
/// time on idle cores.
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
        .unwrap_or(15);
    let shared =
        neuraloc_data::shared::shared_dir().ok_or_else(|| anyhow::anyhow!("no shared dir"))?;
    let img = RgbImage::load(&shared.join("data/7scenes-redkitchen/frame-000000.color.jpg"))?;
    let xfeat = XFeat::load(&shared.join("models/xfeat.pt"))?;
    let n = xfeat.extract(&img).len(); // warm-up
    let (mut wall, mut cpu) = (Vec::new(), Vec::new());
    for _ in 0..runs {
        let (t, c0) = (std::time::Instant::now(), cpu_ms());
        xfeat.extract(&img);
        wall.push(t.elapsed().as_secs_f64() * 1e3);
        cpu.push(cpu_ms() - c0);
    }
    let mut per_stage: Vec<Vec<f64>> = Vec::new();
    let mut names = Vec::new();
    for _ in 0..runs {
        let mut prof = Profile::on();
        xfeat.extract_profiled(&img, &mut prof);
        if per_stage.is_empty() {
            per_stage = vec![Vec::new(); prof.stages.len()];
            names = prof.stages.iter().map(|s| s.0).collect();
        }
        for (v, s) in per_stage.iter_mut().zip(&prof.stages) {
            v.push(s.1 * 1e3);
        }
    }
    println!(
        "XFeat 640x480, {} threads, {n} keypoints, median of {runs}: wall {:.1} ms, CPU {:.1} ms",
        rayon::current_num_threads(),
        median(&mut wall),
        median(&mut cpu)
    );
    let mut sum = 0.0;
    for (name, v) in names.iter().zip(per_stage.iter_mut()) {
        let m = median(v);
        sum += m;
        println!("  {name:<18} {m:7.2} ms");
    }
    println!("  {:<18} {sum:7.2} ms", "sum of medians");
    Ok(())
}
