//! `neuraloc features IMAGE_OR_DIR --out DIR`: extracts local features (XFeat or ALIKE-N) from
//! one colour image or every colour image of a folder, and writes per image
//! `<stem>.<model>.safetensors` (keypoints, scores, descriptors) and `<stem>.<model>.png`
//! (keypoints drawn over the DeepLab segmentation).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use neuraloc_features::deeplab::{pascal_colour, ContextEncoder};
use neuraloc_features::extractor::{load_extractor, LocalFeatures, LocalModel};
use neuraloc_features::image_input::RgbImage;

#[derive(Args, Debug)]
pub struct FeaturesArgs {
    /// A colour image, or a folder of them (names containing "depth" are skipped).
    pub input: PathBuf,
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Local feature network: xfeat or alike-n.
    #[arg(long, default_value = "xfeat")]
    pub model: String,
    /// Keypoints kept per image (0: the model's default).
    #[arg(long, default_value_t = 0)]
    pub top_k: usize,
    /// Folder with the weights (default: shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Skip the segmentation overlay in the pictures (faster).
    #[arg(long)]
    pub no_segmentation: bool,
}

fn list_images(input: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_path_buf()]);
    }
    if !input.is_dir() {
        bail!("{}: no such image or folder", input.display());
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(input).with_context(|| format!("listing {}", input.display()))? {
        let p = e?.path();
        let name = p
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        let image_ext = [".jpg", ".jpeg", ".png"].iter().any(|x| name.ends_with(x));
        if p.is_file() && image_ext && !name.contains("depth") {
            out.push(p);
        }
    }
    out.sort();
    if out.is_empty() {
        bail!(
            "{}: no colour images (.jpg, .jpeg, .png) in this folder",
            input.display()
        );
    }
    Ok(out)
}

/// Writes `bytes` to `path` atomically (temporary file, sync, rename).
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    neuraloc_util::fs::write_atomically(path, bytes)
        .with_context(|| format!("writing {}", path.display()))
}

/// The picture: the image, the segmentation blended in where it is not background, and each
/// keypoint as a small cross, brighter for higher scores.
fn picture(img: &RgbImage, f: &LocalFeatures, labels: Option<&[u8]>) -> image::RgbImage {
    let (w, h) = (img.width, img.height);
    let mut out = img.to_image();
    if let Some(labels) = labels {
        for (p, &l) in out.pixels_mut().zip(labels) {
            if l != 0 {
                let c = pascal_colour(l);
                for (v, &cv) in p.0.iter_mut().zip(&c) {
                    *v = ((*v as u16 + cv as u16) / 2) as u8;
                }
            }
        }
    }
    let max = f.scores.iter().copied().fold(f32::MIN_POSITIVE, f32::max);
    for (kp, &s) in f.keypoints.iter().zip(&f.scores) {
        let t = (s / max).clamp(0.0, 1.0).sqrt();
        let colour = image::Rgb([255, (255.0 * t) as u8, 0]);
        let (x, y) = (kp[0].round() as i64, kp[1].round() as i64);
        for d in -2i64..=2 {
            for (px, py) in [(x + d, y), (x, y + d)] {
                if px >= 0 && py >= 0 && px < w as i64 && py < h as i64 {
                    out.put_pixel(px as u32, py as u32, colour);
                }
            }
        }
    }
    out
}

pub fn run(args: FeaturesArgs) -> anyhow::Result<()> {
    let model = LocalModel::parse(&args.model).with_context(|| {
        format!(
            "unknown --model `{}` (expected xfeat or alike-n)",
            args.model
        )
    })?;
    let models = match &args.models {
        Some(m) => m.clone(),
        None => neuraloc_data::shared::models_dir()
            .context("no models folder found: pass --models or set NEURALOC_MODELS")?,
    };
    let extractor = load_extractor(model, &models, args.top_k)?;
    let segmenter = if args.no_segmentation {
        None
    } else {
        Some(ContextEncoder::load(&models)?)
    };
    let images = list_images(&args.input)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let tag = match model {
        LocalModel::Xfeat => "xfeat",
        LocalModel::AlikeN => "alike-n",
    };
    for path in &images {
        let img = RgbImage::load(path)?;
        let f = extractor.extract(&img);
        let labels = match &segmenter {
            Some(s) => Some(s.segment(&img.to_image())?.labels),
            None => None,
        };
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("image");
        let base = args.out.join(format!("{stem}.{tag}"));
        write_atomic(
            &base.with_extension(format!("{tag}.safetensors")),
            &f.to_safetensors(),
        )?;
        let pic = picture(&img, &f, labels.as_deref());
        let mut png = Vec::new();
        pic.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .context("encoding the picture")?;
        write_atomic(&base.with_extension(format!("{tag}.png")), &png)?;
        println!("{}: {} keypoints", path.display(), f.len());
    }
    Ok(())
}
