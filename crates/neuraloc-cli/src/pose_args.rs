//! The pose-source flags that every command opening a dataset takes (`--poses`, `--pgt-dir`,
//! `--pose-scale`, `--t-colour-depth`, `--depth-unit`), over the config's `[poses]` section.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use neuraloc::config::Auto;
use neuraloc::data::{DiskDataset, Format};
use neuraloc::poses::{open_dataset, PosesConfig};

/// Where the frames' poses come from.
#[derive(Args, Debug, Clone, Default)]
pub struct PoseArgs {
    /// The frames' poses: dataset (its own pose files), sfm or dslam (the pseudo ground truth of
    /// 7-Scenes / 12-Scenes, from the pGT folder), or a pose list FILE (`NAME qw qx qy qz tx ty
    /// tz [f]`, world to camera). Config: poses.source.
    #[arg(long, value_name = "SOURCE")]
    pub poses: Option<String>,
    /// Folder of the pseudo ground truth (config: poses.pgt_dir; default NEURALOC_PGT or
    /// shared/data/pgt).
    #[arg(long)]
    pub pgt_dir: Option<PathBuf>,
    /// Metres per unit of the poses (config: poses.scale; default 1 for dataset and dslam, else
    /// fitted onto the dataset's own poses).
    #[arg(long)]
    pub pose_scale: Option<f64>,
    /// The depth camera's pose in the colour camera's frame, `QW,QX,QY,QZ,TX,TY,TZ` (metres),
    /// used when the poses are the colour camera's (config: poses.t_colour_depth; default the
    /// sensor's calibration, the Kinect's for 7-Scenes).
    #[arg(long, value_name = "QW,QX,QY,QZ,TX,TY,TZ", value_parser = seven_numbers, allow_hyphen_values = true)]
    pub t_colour_depth: Option<[f64; 7]>,
    /// Metres per raw depth unit for formats whose files do not say it (nerfstudio; config:
    /// poses.depth_unit; default the format's convention, millimetres for nerfstudio).
    #[arg(long, value_name = "METRES")]
    pub depth_unit: Option<f64>,
}

/// `QW,QX,QY,QZ,TX,TY,TZ` as seven numbers (the checks of their values are the config's).
fn seven_numbers(s: &str) -> Result<[f64; 7], String> {
    let values = s
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<f64>()
                .map_err(|_| format!("{v:?} is not a number"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    values
        .try_into()
        .map_err(|v: Vec<f64>| format!("expected 7 comma-separated numbers, found {}", v.len()))
}

impl PoseArgs {
    /// Whether any of the flags was given.
    pub fn any_given(&self) -> bool {
        self.poses.is_some()
            || self.pgt_dir.is_some()
            || self.pose_scale.is_some()
            || self.t_colour_depth.is_some()
            || self.depth_unit.is_some()
    }

    /// The flags given, written over the config's section.
    pub fn apply(&self, cfg: &mut PosesConfig) {
        if let Some(p) = &self.poses {
            cfg.source = p.clone();
        }
        if let Some(d) = &self.pgt_dir {
            cfg.pgt_dir = Auto::Value(d.clone());
        }
        if let Some(s) = self.pose_scale {
            cfg.scale = Auto::Value(s);
        }
        if let Some(e) = self.t_colour_depth {
            cfg.t_colour_depth = Auto::Value(e);
        }
        if let Some(u) = self.depth_unit {
            cfg.depth_unit = Auto::Value(u);
        }
    }

    /// Opens `dir` with the configured poses, says where they come from when they are not
    /// the dataset's own, and prints the reader's warnings.
    pub fn open(
        cfg: &PosesConfig,
        dir: &Path,
        format: Option<Format>,
        split: Option<&str>,
    ) -> anyhow::Result<DiskDataset> {
        cfg.validate().map_err(|e| anyhow::anyhow!("poses.{e}"))?;
        let dataset = open_dataset(dir, format, split, cfg)
            .with_context(|| format!("cannot open the dataset {}", dir.display()))?;
        if dataset.poses.source != neuraloc::data::PoseSource::Dataset {
            eprintln!("{}", dataset.poses.describe());
        }
        Ok(dataset)
    }

    /// [`Self::open`] with these flags over the default `[poses]` section: the commands that
    /// read no config file.
    pub fn open_with_flags(
        &self,
        dir: &Path,
        format: Option<Format>,
        split: Option<&str>,
    ) -> anyhow::Result<DiskDataset> {
        let mut cfg = PosesConfig::default();
        self.apply(&mut cfg);
        Self::open(&cfg, dir, format, split)
    }
}
