//! Times XFeat's full extraction on a redkitchen frame (640x480): median wall and CPU time per
//! frame, and the median wall and CPU time of every stage (network layers, input, detection).
//!
//! `cargo run --release -p neuraloc-features --example xfeat_profile [-- RUNS]`

use neuraloc_features::extractor::LocalFeatureExtractor;
use neuraloc_features::image_input::RgbImage;
use neuraloc_features::xfeat::{process_cpu_seconds, Profile, XFeat};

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
        let (t, c0) = (std::time::Instant::now(), process_cpu_seconds());
        xfeat.extract(&img);
        wall.push(t.elapsed().as_secs_f64() * 1e3);
        cpu.push((process_cpu_seconds() - c0) * 1e3);
    }
    let mut per_stage: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
    let mut names = Vec::new();
    for _ in 0..runs {
        let mut prof = Profile::on();
        xfeat.extract_profiled(&img, &mut prof);
        if per_stage.is_empty() {
            per_stage = vec![(Vec::new(), Vec::new()); prof.stages.len()];
            names = prof.stages.iter().map(|s| s.name).collect();
        }
        for (v, s) in per_stage.iter_mut().zip(&prof.stages) {
            v.0.push(s.wall_s * 1e3);
            v.1.push(s.cpu_s * 1e3);
        }
    }
    println!(
        "XFeat 640x480, {} threads, {n} keypoints, median of {runs}: wall {:.1} ms, CPU {:.1} ms",
        rayon::current_num_threads(),
        median(&mut wall),
        median(&mut cpu)
    );
    println!("  {:<18} {:>8} {:>8}", "stage", "wall ms", "CPU ms");
    let (mut sw, mut sc) = (0.0, 0.0);
    for (name, (w, c)) in names.iter().zip(per_stage.iter_mut()) {
        let (w, c) = (median(w), median(c));
        (sw, sc) = (sw + w, sc + c);
        println!("  {name:<18} {w:8.2} {c:8.2}");
    }
    println!("  {:<18} {sw:8.2} {sc:8.2}", "sum of medians");
    Ok(())
}
