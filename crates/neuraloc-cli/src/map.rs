//! `neuraloc map DIR --split S --out scene.nlmap [--explicit] [--config FILE]`: builds the
//! neural map (or the explicit baseline) of a dataset's mapping frames, with a progress bar
//! per phase, and writes `scene.nlmap.json` (the report) and `scene.nlmap.config.toml` (the
//! effective config with its provenance) beside it.
//!
//! A building (several submaps, see `neuraloc::mapping::partition`) is mapped submap by
//! submap through `<out>.parts/`; `--plan`, `--submap I` and `--merge` run those steps as
//! separate jobs (`deploy/` has a Kubernetes Indexed Job and a Slurm array job for them).
//!
//! A crash or Ctrl-C leaves no map file, only the training checkpoint (`<out>.ckpt`, with its
//! fingerprint `<out>.ckpt.fit.json`; a building's finished parts and its current submap's
//! checkpoint in `<out>.parts/`). The next run over the same dataset and settings resumes
//! from it and says so; `--restart` discards it; a checkpoint of other data or settings is an
//! error that says what differs. Temporary files of a killed run are removed by the next one.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use neuraloc::config::{map_config_path, Auto};
use neuraloc::features::extractor::LocalModel;
use neuraloc::mapping::checkpoint_fingerprint::fingerprint_path;
use neuraloc::mapping::lens::LensSource;
use neuraloc::mapping::look_alikes::mark_look_alikes;
use neuraloc::mapping::submapped::{parts_dir, plan_path};
use neuraloc::mapping::{
    build_map, checkpoint_path, map_submap, merge_map, plan_map, sidecar_path, MappingError,
    MappingEvent,
};

use crate::pose_args::PoseArgs;

#[derive(Args, Debug)]
pub struct MapArgs {
    /// The dataset folder (format detected from its layout).
    pub dir: PathBuf,
    /// Which frames map: official, blocks, blocks-quick, redkitchen-dev, all, or a split file.
    #[arg(long, default_value = "official")]
    pub split: String,
    /// The map file to write.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub poses: PoseArgs,
    /// Build the explicit baseline (one f32 descriptor per mapping keypoint) instead.
    #[arg(long)]
    pub explicit: bool,
    /// Settings (TOML; see `neuraloc config print`). Flags given here win over the file.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Local features: xfeat or alike-n (default: the config's features.extractor).
    #[arg(long)]
    pub features: Option<String>,
    /// Keypoints per frame, 0: the extractor's default (config: features.mapping_keypoints).
    #[arg(long)]
    pub top_k: Option<usize>,
    /// Training iterations (config: mapping.iterations; default the trainer's, 10,000).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Seed of mapping (config: mapping.seed, default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Model weights folder (config: features.models_dir; default NEURALOC_MODELS or
    /// shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Feature cache folder (config: features.cache_dir; default NEURALOC_CACHE or
    /// ~/.cache/neuraloc/features).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Resume an interrupted run from its checkpoint (the default; kept for scripts).
    #[arg(long, conflicts_with = "restart")]
    pub resume: bool,
    /// Discard the checkpoint of an interrupted run and start over.
    #[arg(long)]
    pub restart: bool,
    /// Keyframe descriptors for retrieval: vlad or gem (overrides `mapping.retrieval`).
    #[arg(long)]
    pub retrieval: Option<String>,
    /// Train without the alignment loss L_kl (the baseline of the ablation (c) row of
    /// `evaluate --ablation-map-no-kl`).
    #[arg(long)]
    pub no_kl: bool,
    /// A building as separate jobs, step 1: partition it into submaps and write what every job
    /// needs to `<out>.parts/plan.json`, then stop.
    #[arg(long, conflicts_with_all = ["submap", "merge", "explicit"])]
    pub plan: bool,
    /// Step 2: build submap I of the plan as `<out>.parts/submap-I.nlmap` (any machine that
    /// sees the same storage; a killed job resumes from its checkpoint), then stop.
    #[arg(long, value_name = "I", conflicts_with_all = ["merge", "explicit"])]
    pub submap: Option<usize>,
    /// Step 3: merge the plan's submap parts into the map.
    #[arg(long, conflicts_with = "explicit")]
    pub merge: bool,
    /// Find the look-alike submaps of the existing map `--out` (a map built before mapping
    /// found them, or for other `[localize]` settings) with the dataset's mapping frames, and
    /// record them in the map, then stop. Mapping a building does this itself.
    #[arg(long, conflicts_with_all = ["plan", "submap", "merge", "explicit"])]
    pub look_alikes: bool,
}

/// Removes the temporary files that a killed run left beside `out` (`.<name>.<pid>.partial`,
/// `.<name>.ckpt.tmp-<pid>`), unless their process still runs.
fn remove_stale_temp_files(out: &Path) {
    let Some(name) = out.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return;
    };
    let dir = match out.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    // Without /proc there is no telling whether the writer still runs: leave the files.
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return;
    };
    let prefix = format!(".{name}.");
    for e in entries.flatten() {
        let f = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = f.strip_prefix(&prefix) else {
            continue;
        };
        let pid = if let Some(r) = rest.strip_suffix(".partial") {
            r.rsplit('.').next()
        } else {
            rest.rsplit_once(".tmp-").map(|(_, p)| p)
        };
        let Some(pid) = pid.and_then(|p| p.parse::<u32>().ok()) else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let p = e.path();
            if std::fs::remove_file(&p).is_ok() {
                eprintln!("removed {} (left by an interrupted run)", p.display());
            }
        }
    }
}

pub fn run(args: MapArgs) -> anyhow::Result<()> {
    let mut cfg = crate::config::load(args.config.as_deref())?;
    if let Some(f) = &args.features {
        cfg.features.extractor = LocalModel::parse(f)
            .with_context(|| format!("unknown --features {f:?} (xfeat or alike-n)"))?;
    }
    if let Some(k) = args.top_k {
        cfg.features.mapping_keypoints = k;
    }
    if let Some(n) = args.iterations {
        cfg.mapping.iterations = Auto::Value(n);
    }
    if let Some(s) = args.seed {
        cfg.mapping.seed = s;
    }
    if let Some(c) = &args.cache {
        cfg.features.cache_dir = Auto::Value(c.clone());
    }
    args.poses.apply(&mut cfg.poses);
    let models = crate::config::models_dir(&mut cfg, args.models.as_ref())?;
    crate::config::validate(&cfg, args.config.as_deref())?;

    let dataset = PoseArgs::open(&cfg.poses, &args.dir, None, Some(&args.split))?;
    for w in &dataset.warnings {
        eprintln!("warning: {w}");
    }
    // The map's folder is made here, as `evaluate` makes its output folder: the checkpoint,
    // the parts and the map itself are written beside `out`.
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the map's folder {}", dir.display()))?;
    }
    remove_stale_temp_files(&args.out);
    let ckpt = checkpoint_path(&args.out);
    if args.restart {
        for p in [ckpt.clone(), fingerprint_path(&args.out)] {
            if p.exists() {
                std::fs::remove_file(&p)
                    .with_context(|| format!("cannot remove {}", p.display()))?;
                eprintln!("--restart: removed {}", p.display());
            }
        }
        let parts = parts_dir(&args.out);
        if parts.exists() && args.submap.is_none() && !args.merge {
            std::fs::remove_dir_all(&parts)
                .with_context(|| format!("cannot remove {}", parts.display()))?;
            eprintln!("--restart: removed {}", parts.display());
        }
    }
    let mut job = cfg.mapping_job(models.clone(), cfg.cache_dir());
    job.explicit = args.explicit;
    if let Some(r) = &args.retrieval {
        job.mapping.retrieval = neuraloc::map::RetrievalKind::parse(r)
            .with_context(|| format!("unknown --retrieval {r:?} (vlad or gem)"))?;
    }
    job.no_kl |= args.no_kl;
    // A checkpoint that fits this run is resumed; one that does not is an error below.
    job.resume = true;

    let mut bar: Option<ProgressBar> = None;
    let style = ProgressStyle::with_template(
        "{prefix:>9} [{elapsed_precise}] {bar:30} {pos}/{len} ETA {eta} {msg}",
    )
    .expect("static template");
    let mut on_event = |e: MappingEvent| match e {
        MappingEvent::Phase { name, total } => {
            if let Some(b) = bar.take() {
                b.finish();
            }
            // A job's log (a scheduler, a pipe) has no progress bar: a line per phase says
            // where the run is and what it holds.
            if !std::io::stderr().is_terminal() {
                eprintln!(
                    "{name}: {total} to do (resident {:.0} MiB)",
                    neuraloc_util::process::resident_bytes() as f64 / (1u64 << 20) as f64
                );
            }
            let b = ProgressBar::new(total).with_style(style.clone());
            b.set_prefix(name);
            bar = Some(b);
        }
        MappingEvent::Progress { done, message } => {
            if let Some(b) = &bar {
                b.set_position(done);
                b.set_message(message);
            }
        }
        MappingEvent::Resumed {
            iteration,
            checkpoint,
        } => eprintln!(
            "resuming at iteration {iteration} from {} (pass --restart to start over)",
            checkpoint.display()
        ),
    };
    let label = args.dir.display().to_string();
    if args.look_alikes {
        let (bytes, found) = mark_look_alikes(&dataset, &job, &args.out, &mut on_event)
            .with_context(|| format!("finding the look-alikes of {}", args.out.display()))?;
        if let Some(b) = bar.take() {
            b.finish();
        }
        println!(
            "{}: {} look-alike pair(s) of submaps {:?} ({} of {} keyframe views fooled; {} \
             pair(s) repeat rigidly), {:.2} MB, {:.1} s",
            args.out.display(),
            found.pairs.len(),
            found.pairs,
            found.fooled,
            found.tested,
            found.rigid_pairs.len(),
            bytes as f64 / 1e6,
            found.seconds
        );
        return Ok(());
    }
    if args.plan {
        let plan = plan_map(&dataset, &job, &args.out, &mut on_event)
            .with_context(|| format!("planning {} failed", args.dir.display()))?;
        if let Some(b) = bar.take() {
            b.finish();
        }
        let n = plan.partition.submaps.len();
        println!(
            "wrote {}: {n} submap(s) (extent cap {:.1} m); next: `--submap I` for I in 0..{n}, \
             then `--merge`",
            plan_path(&args.out).display(),
            plan.partition.settings.max_extent_m
        );
        return Ok(());
    }
    if let Some(i) = args.submap {
        let r = map_submap(&dataset, &job, &args.out, i, &mut on_event)
            .with_context(|| format!("mapping submap {i} of {} failed", args.dir.display()))?;
        if let Some(b) = bar.take() {
            b.finish();
        }
        println!(
            "{} submap {i}: {} keyframes ({} training frames), {} surface points, {:.2} MB in \
             {:.1} s",
            if r.reused { "kept" } else { "built" },
            r.keyframes,
            r.training_frames,
            r.surface_points,
            r.part_bytes as f64 / 1e6,
            r.seconds
        );
        return Ok(());
    }
    let result = if args.merge {
        merge_map(
            &dataset,
            &label,
            &args.split,
            &job,
            &args.out,
            &mut on_event,
        )
    } else {
        build_map(
            &dataset,
            &label,
            &args.split,
            &job,
            &args.out,
            &mut on_event,
        )
    };
    let report = match result {
        Ok(r) => r,
        Err(e @ MappingError::CheckpointMismatch { .. }) => {
            return Err(anyhow::Error::new(e).context(format!(
                "mapping {} failed: the leftover checkpoint is not this run's; pass --restart \
                 to discard it",
                args.dir.display()
            )))
        }
        Err(e) => {
            return Err(
                anyhow::Error::new(e).context(format!("mapping {} failed", args.dir.display()))
            )
        }
    };
    if let Some(b) = bar.take() {
        b.finish();
    }
    let lens = &report.lens;
    match lens.source {
        LensSource::Estimated => println!(
            "colour lens: k1 = {:+.3}, estimated from {} matches in {} frame pairs (median \
             reprojection {:.2} px, {:.2} px as a pinhole camera)",
            lens.k1,
            lens.matches,
            lens.pairs,
            lens.median_residual_px_fitted,
            lens.median_residual_px_pinhole
        ),
        LensSource::Given => println!(
            "colour lens: k1 = {:+.3}, k2 = {:+.3} (given)",
            lens.k1, lens.k2
        ),
        _ if lens.pairs > 0 => println!(
            "colour lens: pinhole (the fitted k1 {:+.3} did not explain {} matches clearly \
             better)",
            lens.fitted_k1, lens.matches
        ),
        _ => println!("colour lens: pinhole"),
    }
    if let Some(c) = &report.keyframe_corrections {
        println!(
            "keyframe corrections: {} of {} keyframes (median {:.2} cm / {:.2} deg, 90 % within \
             {:.2} cm; {} self-localizations failed, {} too large to keep)",
            c.corrected,
            c.keyframes,
            c.median_translation_cm,
            c.median_rotation_deg,
            c.p90_translation_cm,
            c.failed,
            c.refused
        );
    }
    let config_file = map_config_path(&args.out);
    crate::config::write_effective(&config_file, &cfg, Some(&models))?;
    println!(
        "wrote {} ({:.2} MB, {} keyframes, {} surface points) in {:.1} s; report {}, config {}",
        args.out.display(),
        report.map_bytes as f64 / 1e6,
        report.keyframes,
        report.surface_points,
        report.timings_s.total_s,
        sidecar_path(&args.out).display(),
        config_file.display()
    );
    Ok(())
}
