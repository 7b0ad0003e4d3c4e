//! Renders a few views of a synthetic scene to PNG files, to look at the textures:
//! `cargo run -p neuraloc-data --example synth_preview -- OUT_DIR [SEED]`.

use neuraloc_data::{Dataset, SynthConfig, SyntheticScene};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let out = std::path::PathBuf::from(args.get(1).ok_or("usage: synth_preview OUT_DIR [SEED]")?);
    let seed = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(0);
    std::fs::create_dir_all(&out)?;
    let scene = SyntheticScene::new(SynthConfig::new(seed, 640, 480).with_frames(8, 4))?;
    for info in scene
        .mapping()
        .iter()
        .step_by(2)
        .chain(scene.query().iter().take(1))
    {
        let start = std::time::Instant::now();
        let img = scene.load_colour(info)?;
        let colour_s = start.elapsed().as_secs_f64();
        let start = std::time::Instant::now();
        let _depth = scene.load_depth(info)?;
        eprintln!(
            "{}: colour {colour_s:.3} s, depth {:.3} s",
            info.name,
            start.elapsed().as_secs_f64()
        );
        let name = info.name.replace('/', "-");
        img.save(out.join(format!("{name}.png")))?;
    }
    Ok(())
}
