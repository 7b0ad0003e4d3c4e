//! `neuraloc localize scene.nlmap IMAGE... [--intrinsics fx,fy,cx,cy] [--json]`: the
//! camera-to-world pose of each image, as a 4x4 matrix and as qw qx qy qz tx ty tz; with
//! `--json`, also inliers, matches, the retrieved keyframe and milliseconds per stage.

use anyhow::{bail, Context};
use clap::Args;
use neuraloc::data::shared::models_dir;
use neuraloc::geometry::pose::pose_to_wxyz_t;
use neuraloc::geometry::Intrinsics;
use neuraloc::localize::candidates::CandidateSettings;
use neuraloc::localize::{localize_image, open_map, LocalizeConfig, ModelFeaturizer};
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
    /// Print JSON (one array entry per image) with inliers, matches and timings.
    #[arg(long)]
    pub json: bool,
    /// Localization settings (TOML, any subset of the keys of `LocalizeConfig`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Model weights folder (default: NEURALOC_MODELS or shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
}

pub fn load_config(path: Option<&PathBuf>) -> anyhow::Result<LocalizeConfig> {
    let cfg = match path {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text)
                .with_context(|| format!("{}: not a localization config", p.display()))?
        }
        None => LocalizeConfig::default(),
    };
    cfg.validate().map_err(anyhow::Error::msg)?;
    Ok(cfg)
}

fn parse_intrinsics(s: &str, width: u32, height: u32) -> anyhow::Result<Intrinsics> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--intrinsics {s:?}: expected four numbers fx,fy,cx,cy"))?;
    if v.len() != 4 {
        bail!(
            "--intrinsics {s:?}: expected four numbers fx,fy,cx,cy, got {}",
            v.len()
        );
    }
    Intrinsics::new(v[0], v[1], v[2], v[3], width, height)
        .with_context(|| format!("--intrinsics {s:?}"))
}

pub fn run(args: LocalizeArgs) -> anyhow::Result<()> {
    let cfg = load_config(args.config.as_ref())?;
    let models = match &args.models {
        Some(m) => m.clone(),
        None => models_dir().context(
            "no model weights folder: pass --models or set NEURALOC_MODELS (or NEURALOC_SHARED)",
        )?,
    };
    let opened = open_map(
        &args.map,
        CandidateSettings {
            visibility_rel_tol: cfg.visibility_rel_tol,
            ..Default::default()
        },
    )
    .with_context(|| format!("cannot open the map {}", args.map.display()))?;
    let featurizer = ModelFeaturizer::for_map(
        &opened.header.features,
        &models,
        cfg.max_keypoints,
        cfg.context_scale,
    )?;
    let map = opened.map.as_ref();
    if map.num_keyframes() == 0 {
        bail!("{}: the map has no keyframes", args.map.display());
    }
    let mut records = Vec::new();
    for path in &args.images {
        let image = image::open(path)
            .with_context(|| format!("cannot read the image {}", path.display()))?
            .to_rgb8();
        let k = match &args.intrinsics {
            Some(s) => parse_intrinsics(s, image.width(), image.height())?,
            None => {
                let k = *map.keyframe(0).intrinsics;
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
        let l = localize_image(map, &featurizer, &image, &k, &cfg)
            .with_context(|| format!("localizing {}", path.display()))?;
        let retrieved: Vec<serde_json::Value> = l
            .retrieved
            .iter()
            .map(
                |&(i, s)| serde_json::json!({"index": i, "name": map.keyframe(i).name, "score": s}),
            )
            .collect();
        let matrix = l.pose.map(|p| {
            let m = p.to_homogeneous();
            (0..4)
                .map(|r| (0..4).map(|c| m[(r, c)]).collect::<Vec<f64>>())
                .collect::<Vec<_>>()
        });
        if args.json {
            records.push(serde_json::json!({
                "image": path.display().to_string(),
                "success": l.pose.is_some(),
                "failure": l.failure,
                "t_world_cam": matrix,
                "qw_qx_qy_qz_tx_ty_tz": l.pose.map(|p| pose_to_wxyz_t(&p)),
                "inliers": l.inliers,
                "matches": l.matches,
                "keypoints": l.keypoints,
                "candidates": l.candidates,
                "retrieved": retrieved,
                "stage_ms": l.stage_ms,
                "total_ms": l.total_ms,
            }));
            continue;
        }
        println!("{}", path.display());
        match (l.pose, matrix) {
            (Some(p), Some(m)) => {
                println!("  T_world_cam (camera-to-world):");
                for row in m {
                    println!(
                        "    {:>11.6} {:>11.6} {:>11.6} {:>11.6}",
                        row[0], row[1], row[2], row[3]
                    );
                }
                let q = pose_to_wxyz_t(&p);
                println!(
                    "  qw qx qy qz tx ty tz: {:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6}",
                    q[0], q[1], q[2], q[3], q[4], q[5], q[6]
                );
            }
            _ => println!(
                "  no pose: {}",
                l.failure.as_deref().unwrap_or("unknown reason")
            ),
        }
        let kf = l
            .retrieved
            .first()
            .map(|&(i, _)| map.keyframe(i).name.to_string())
            .unwrap_or_else(|| "-".into());
        println!(
            "  inliers {} / matches {}, keyframe {kf}, {:.1} ms",
            l.inliers, l.matches, l.total_ms
        );
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&records)?);
    }
    Ok(())
}
