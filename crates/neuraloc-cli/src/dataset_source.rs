//! A dataset folder with its format and split, as the dataset subcommands take it on the
//! command line (`DIR [--format F] [--split S] [--poses SOURCE]`).

use std::path::PathBuf;

use clap::Args;
use neuraloc_data::{DiskDataset, Format};

use crate::pose_args::PoseArgs;

/// A dataset folder with its format and split: what the dataset subcommands read.
#[derive(Args)]
pub struct DatasetSource {
    /// The dataset folder.
    pub dir: PathBuf,
    /// The format (7scenes, 7scenes-flat, 12scenes, replica-semnerf, replica-niceslam, tum,
    /// scannet, nerfstudio, own); detected from the files when not given.
    #[arg(long)]
    pub format: Option<String>,
    /// The split: official (default), all, blocks, blocks-quick, redkitchen-dev,
    /// redkitchen-dev-quick, or the path of a split file (`mapping NAME` / `query NAME` lines).
    #[arg(long)]
    pub split: Option<String>,
    #[command(flatten)]
    pub poses: PoseArgs,
}

impl DatasetSource {
    /// Opens the folder with the given (or detected) format and split.
    pub fn open(&self) -> anyhow::Result<DiskDataset> {
        let format = self
            .format
            .as_deref()
            .map(str::parse::<Format>)
            .transpose()?;
        self.poses
            .open_with_flags(&self.dir, format, self.split.as_deref())
    }
}
