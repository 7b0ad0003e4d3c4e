//! An evaluation's localized queries as a COLMAP model (see
//! `neuraloc_data::colmap_model`), for the CLI's and the Python package's `evaluate`.

use crate::data::colmap_model::ColmapImage;
use crate::data::{Dataset, DiskDataset, FrameSource};
use crate::evaluate::score::exchange_entries;
use crate::evaluate::Results;
use crate::localize::pipeline::{query_lens, LocalizationMap};
use crate::localize::LocalizeConfig;

/// The full method's localized queries as COLMAP images: the poses as in `estimates.txt` (the
/// pose source's units), each with its camera and the lens it was localized with, named by
/// its colour image's path in the dataset folder (so COLMAP finds the images there).
pub fn colmap_images(
    results: &Results,
    dataset: &DiskDataset,
    map: &dyn LocalizationMap,
    cfg: &LocalizeConfig,
) -> Vec<ColmapImage> {
    results
        .records
        .iter()
        .filter_map(|r| {
            let frame = dataset.frame(&r.name)?;
            let entry = exchange_entries([(r.name.as_str(), r.estimate?)], &dataset.poses).pop()?;
            let name = match &frame.source {
                FrameSource::Files { colour, .. } => colour
                    .strip_prefix(&dataset.root)
                    .map(|p| p.to_string_lossy().replace('\\', "/"))
                    .unwrap_or(entry.name),
                FrameSource::Synthetic { .. } => entry.name,
            };
            Some(ColmapImage {
                name,
                pose: entry.pose,
                camera: frame.k_colour,
                distortion: query_lens(map, cfg, &frame.k_colour),
            })
        })
        .collect()
}
