//! Writes an in-memory synthetic dataset (the room or the building) to a folder in the own-data
//! format: per frame `NAME.color.png`, `NAME.depth.png` (16-bit, the given depth encoding) and
//! `NAME.pose.txt`; `mapping.txt`, `query.txt`, any extra files the scene adds (the building's
//! metadata) and `camera.toml` last, so that a folder without it is not mistaken for a complete
//! dataset. Every file is written atomically; frames are rendered and written in parallel.

use std::path::Path;

use image::{DynamicImage, ImageBuffer, Luma};
use rayon::prelude::*;

use crate::dataset::Dataset;
use crate::error::{DataError, Result};
use crate::formats::{write_camera_toml, CameraConfig};
use crate::frame::{DepthEncoding, FrameInfo};
use crate::io::{pose_to_text, write_atomic, write_png};

/// Metres to raw depth units; values beyond the 16-bit range are clamped (the scenes choose a
/// scale at which their farthest surface fits).
fn raw_depth(depth: &[f32], scale: f64) -> Vec<u16> {
    depth
        .iter()
        .map(|&z| (z as f64 * scale).round().clamp(0.0, 65534.0) as u16)
        .collect()
}

/// Writes `dataset`'s frames into `dir` (created, with `mapping/` and `query/`), then
/// `extra` files (name, bytes) and `camera.toml`.
pub(crate) fn write_own_data<D: Dataset + ?Sized>(
    dataset: &D,
    dir: &Path,
    cameras: &CameraConfig,
    extra: &[(&str, Vec<u8>)],
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    for sub in ["mapping", "query"] {
        let d = dir.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| DataError::io(&d, e))?;
    }
    let encoding = DepthEncoding::new(cameras.depth_scale, cameras.invalid_depth.clone());
    let frames: Vec<&FrameInfo> = dataset.mapping().iter().chain(dataset.query()).collect();
    frames.par_iter().try_for_each(|info| -> Result<()> {
        let frame = dataset.load(info)?;
        write_png(
            &dir.join(format!("{}.color.png", info.name)),
            &DynamicImage::ImageRgb8(frame.colour),
        )?;
        let depth: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(
            info.k_depth.width,
            info.k_depth.height,
            raw_depth(&frame.depth, encoding.scale),
        )
        .expect("depth has the image's size");
        write_png(
            &dir.join(format!("{}.depth.png", info.name)),
            &DynamicImage::ImageLuma16(depth),
        )?;
        write_atomic(
            &dir.join(format!("{}.pose.txt", info.name)),
            pose_to_text(&info.pose).as_bytes(),
        )
    })?;
    let list = |frames: &[FrameInfo]| {
        frames
            .iter()
            .map(|f| format!("{}\n", f.name))
            .collect::<String>()
    };
    write_atomic(&dir.join("mapping.txt"), list(dataset.mapping()).as_bytes())?;
    write_atomic(&dir.join("query.txt"), list(dataset.query()).as_bytes())?;
    for (name, bytes) in extra {
        write_atomic(&dir.join(name), bytes)?;
    }
    write_camera_toml(dir, cameras)
}
