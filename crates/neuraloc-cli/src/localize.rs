//! `neuraloc localize scene.nlmap IMAGE... [--intrinsics fx,fy,cx,cy] [--json]`: the
//! camera-to-world pose of each image, as a 4x4 matrix and as qw qx qy qz tx ty tz; with
//! `--json`, also inliers, matches, the retrieved keyframe and milliseconds per stage. Runs
//! through the library's [`neuraloc::Localizer`].

use anyhow::{bail, Context};
use clap::Args;
use neuraloc::geometry::pose::pose_to_wxyz_t;
use neuraloc::geometry::Intrinsics;
use neuraloc::localize::wire::parse_intrinsics;
use neuraloc::Localizer;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct LocalizeArgs {
    /// The map (`neuraloc map` output, neural or explicit).
    pub map: PathBuf,
    /// Query colour images.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// Colour intrinsics of the query camera; default: the map's mapping camera (the image must
    /// then have its size).
    #[arg(long, value_name = "FX,FY,CX,CY")]
    pub intrinsics: Option<String>,
    /// Radial distortion of the query camera (config: localize.query_distortion; default: the
    /// map's for the mapping camera, none for another camera).
    #[arg(long, value_name = "K1,K2", allow_hyphen_values = true)]
    pub distortion: Option<String>,
    /// Print JSON (one array entry per image) with inliers, matches and timings.
    #[arg(long)]
    pub json: bool,
    /// Also write the localized images as a COLMAP text model (cameras.txt, images.txt,
    /// points3D.txt) into this folder, named by their paths as given.
    #[arg(long, value_name = "DIR")]
    pub colmap: Option<PathBuf>,
    /// Settings (TOML; `[localize]` and `[features]` are used here; see `neuraloc config
    /// print`). Flags given here win over the file.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model weights folder (config: features.models_dir; default NEURALOC_MODELS or
    /// shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
}

fn intrinsics_of(s: &str, width: u32, height: u32) -> anyhow::Result<Intrinsics> {
    let [fx, fy, cx, cy] =
        parse_intrinsics(s).map_err(|e| anyhow::anyhow!("--intrinsics {s:?}: {e}"))?;
    Intrinsics::new(fx, fy, cx, cy, width, height).with_context(|| format!("--intrinsics {s:?}"))
}

pub fn run(args: LocalizeArgs) -> anyhow::Result<()> {
    let mut cfg = crate::config::load(args.config.as_deref())?;
    if let Some(s) = &args.distortion {
        let v: Vec<f64> = s
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("--distortion {s:?}: expected two numbers k1,k2"))?;
        let [k1, k2] = v[..] else {
            bail!("--distortion {s:?}: expected two numbers k1,k2");
        };
        cfg.localize.query_distortion = neuraloc::config::Auto::Value([k1, k2]);
    }
    let models = crate::config::models_dir(&mut cfg, args.models.as_ref())?;
    crate::config::validate(&cfg, args.config.as_deref())?;
    let localizer = Localizer::open(&args.map, &cfg.localize, &models)
        .with_context(|| format!("cannot open the map {}", args.map.display()))?;
    let mut records = Vec::new();
    let mut colmap = Vec::new();
    for path in &args.images {
        let image = image::open(path)
            .with_context(|| format!("cannot read the image {}", path.display()))?
            .to_rgb8();
        let k = match &args.intrinsics {
            Some(s) => intrinsics_of(s, image.width(), image.height())?,
            None => {
                let k = localizer.map_camera();
                if (k.width, k.height) != (image.width(), image.height()) {
                    bail!(
                        "{}: the image is {}x{} but the map's camera is {}x{}; pass --intrinsics fx,fy,cx,cy",
                        path.display(),
                        image.width(),
                        image.height(),
                        k.width,
                        k.height
                    );
                }
                k
            }
        };
        let l = localizer
            .localize(&image, &k)
            .with_context(|| format!("localizing {}", path.display()))?;
        if let Some(pose) = l.pose {
            colmap.push(neuraloc::data::colmap_model::ColmapImage {
                name: path.display().to_string(),
                pose,
                camera: k,
                distortion: localizer.query_lens(&k),
            });
        }
        if args.json {
            let mut v = localizer.to_json(&l);
            v["image"] = serde_json::json!(path.display().to_string());
            records.push(v);
            continue;
        }
        println!("{}", path.display());
        match l.pose {
            Some(p) => {
                println!("  T_world_cam (camera-to-world):");
                let m = p.to_homogeneous();
                for r in 0..4 {
                    println!(
                        "    {:>11.6} {:>11.6} {:>11.6} {:>11.6}",
                        m[(r, 0)],
                        m[(r, 1)],
                        m[(r, 2)],
                        m[(r, 3)]
                    );
                }
                let q = pose_to_wxyz_t(&p);
                println!(
                    "  qw qx qy qz tx ty tz: {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6}",
                    q[0], q[1], q[2], q[3], q[4], q[5], q[6]
                );
            }
            None => println!(
                "  no pose: {}",
                l.failure.as_deref().unwrap_or("unknown reason")
            ),
        }
        let kf = l
            .retrieved
            .first()
            .map(|&(i, _)| localizer.keyframe_name(i).to_string())
            .unwrap_or_else(|| "-".into());
        println!(
            "  inliers {} / matches {}, keyframe {kf}, {:.1} ms",
            l.inliers, l.matches, l.total_ms
        );
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&records)?);
    }
    if let Some(dir) = &args.colmap {
        neuraloc::data::colmap_model::write_colmap_model(dir, &colmap)?;
        eprintln!(
            "COLMAP model of {} localized image(s): {}",
            colmap.len(),
            dir.display()
        );
    }
    Ok(())
}
