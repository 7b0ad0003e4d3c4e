//! `neuraloc bench features`: median wall and CPU time per frame of XFeat and ALIKE-N
//! (640x480, full extraction: network, detection, descriptors) and of the DeepLab context
//! encoder (641x481), on a redkitchen frame (or a seeded synthetic image when the data set is
//! absent).

use anyhow::Context;
use clap::Args;
use neuraloc_features::deeplab::ContextEncoder;
use neuraloc_features::extractor::{load_extractor, LocalModel};
use neuraloc_features::image_input::RgbImage;
use neuraloc_util::clock::process_cpu_seconds;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct FeaturesBenchArgs {
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    /// Timed runs per network (after one warm-up run).
    #[arg(long, default_value_t = 7)]
    pub runs: usize,
    /// Folder with the weights (default: shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
}

/// Median wall and CPU (user + system, all threads) milliseconds per call of `f`, after one
/// warm-up call. CPU time is the figure to trust on a machine shared with other jobs.
fn median_ms(runs: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let (mut wall, mut cpu): (Vec<f64>, Vec<f64>) = (0..runs.max(1))
        .map(|_| {
            let (s, c) = (Instant::now(), process_cpu_seconds());
            f();
            (
                s.elapsed().as_secs_f64() * 1e3,
                (process_cpu_seconds() - c) * 1e3,
            )
        })
        .unzip();
    wall.sort_by(f64::total_cmp);
    cpu.sort_by(f64::total_cmp);
    (wall[wall.len() / 2], cpu[cpu.len() / 2])
}

fn test_image() -> anyhow::Result<(image::RgbImage, &'static str)> {
    if let Some(dir) = neuraloc_data::shared::shared_dir() {
        let p = dir.join("data/7scenes-redkitchen/frame-000000.color.jpg");
        if p.is_file() {
            let img = image::open(&p)
                .with_context(|| format!("reading {}", p.display()))?
                .to_rgb8();
            return Ok((img, "redkitchen frame 0"));
        }
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let img = image::RgbImage::from_fn(640, 480, |_, _| image::Rgb(rng.gen()));
    Ok((img, "synthetic noise"))
}

pub fn run(args: FeaturesBenchArgs) -> anyhow::Result<()> {
    let models = match &args.models {
        Some(m) => m.clone(),
        None => neuraloc_data::shared::models_dir()
            .context("no models folder found: pass --models or set NEURALOC_MODELS")?,
    };
    let (img, source) = test_image()?;
    let vga = image::imageops::resize(&img, 640, 480, image::imageops::FilterType::Triangle);
    let deeplab_img =
        image::imageops::resize(&img, 641, 481, image::imageops::FilterType::Triangle);
    let xfeat = load_extractor(LocalModel::Xfeat, &models, 0)?;
    let alike = load_extractor(LocalModel::AlikeN, &models, 0)?;
    let deeplab = ContextEncoder::load(&models)?;
    let mut n_xfeat = 0;
    let rgb = RgbImage::from_image(&vga, source)?;
    let (xfeat_ms, xfeat_cpu_ms) = median_ms(args.runs, || n_xfeat = xfeat.extract(&rgb).len());
    let mut n_alike = 0;
    let (alike_ms, alike_cpu_ms) = median_ms(args.runs, || n_alike = alike.extract(&rgb).len());
    let mut deeplab_err = None;
    let (deeplab_ms, deeplab_cpu_ms) = median_ms(args.runs, || {
        if let Err(e) = deeplab.encode(&deeplab_img) {
            deeplab_err = Some(e);
        }
    });
    if let Some(e) = deeplab_err {
        return Err(e.into());
    }
    let threads = rayon::current_num_threads();
    if args.json {
        let v = serde_json::json!({
            "xfeat_ms": xfeat_ms,
            "alike_ms": alike_ms,
            "deeplab_ms": deeplab_ms,
            "xfeat_cpu_ms": xfeat_cpu_ms,
            "alike_cpu_ms": alike_cpu_ms,
            "deeplab_cpu_ms": deeplab_cpu_ms,
            "threads": threads,
            "runs": args.runs,
            "image": source,
            "xfeat_keypoints": n_xfeat,
            "alike_keypoints": n_alike,
        });
        println!("{v}");
    } else {
        println!(
            "features on {source}, {threads} threads, median of {} runs:",
            args.runs
        );
        println!(
            "  XFeat   640x480  {xfeat_ms:8.1} ms wall {xfeat_cpu_ms:8.1} ms CPU  ({n_xfeat} keypoints)"
        );
        println!(
            "  ALIKE-N 640x480  {alike_ms:8.1} ms wall {alike_cpu_ms:8.1} ms CPU  ({n_alike} keypoints)"
        );
        println!("  DeepLab 641x481  {deeplab_ms:8.1} ms wall {deeplab_cpu_ms:8.1} ms CPU");
    }
    Ok(())
}
