//! nerfstudio's `transforms.json` (what `ns-process-data` and phone capture apps such as
//! Record3D or Polycam export): the camera (`fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`, and
//! `camera_model`) at the top level or per frame, and per frame `file_path`,
//! `depth_file_path` and `transform_matrix`, paths relative to the file.
//!
//! - `transform_matrix` is camera-to-world with OpenGL camera axes (x right, y up, z towards
//!   the viewer); neuraloc's are OpenCV's (y down, z forward), so its y and z columns are
//!   negated.
//! - Depth is a 16-bit PNG registered to the colour image, possibly at a lower resolution (a
//!   phone's LiDAR): its camera is the colour camera scaled to the depth image's size. Its unit
//!   is `depth_unit_scale_factor` (metres per unit) when the file gives it, else the
//!   dataset-opening option (`--depth-unit`), else nerfstudio's default, millimetres.
//! - Distortion coefficients are not read: neuraloc fits the colour lens from the mapping
//!   frames (`mapping.colour_distortion` sets it); a warning says so when the file has some.
//!   Fisheye and equirectangular cameras are refused.
//! - The split is the file's own when it lists `train_filenames` and `val_filenames` or
//!   `test_filenames` (nerfstudio's convention), else the block split over the frames in file
//!   name order.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use neuraloc_geometry::pose::pose_from_matrix;
use neuraloc_geometry::Intrinsics;
use serde_json::Value;

use super::{Cameras, Candidate, CandidatePose, Listing};
use crate::dataset::Format;
use crate::error::{DataError, Result};
use crate::frame::{DepthEncoding, Role};
use crate::io::read_text;

/// The file a nerfstudio dataset is.
pub const TRANSFORMS_JSON: &str = "transforms.json";

/// nerfstudio's default depth unit: millimetres.
const DEFAULT_DEPTH_UNIT_M: f64 = 1e-3;

/// Camera models whose images are pinhole up to radial and tangential distortion.
const PINHOLE_MODELS: [&str; 4] = ["OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL"];

/// Distortion keys that a warning names when they are non-zero.
const DISTORTION_KEYS: [&str; 6] = ["k1", "k2", "k3", "k4", "p1", "p2"];

pub(crate) fn is_nerfstudio(dir: &Path) -> bool {
    dir.join(TRANSFORMS_JSON).is_file()
}

/// A number of `obj` at `key`; `Ok(None)` when absent.
fn number(path: &Path, obj: &Value, key: &str, at: &str) -> Result<Option<f64>> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(v) => v
            .as_f64()
            .filter(|x| x.is_finite())
            .map(Some)
            .ok_or_else(|| DataError::config(path, format!("{at}{key}: not a number: {v}"))),
    }
}

/// The camera of `frame`: its own keys, else the file's.
fn camera(path: &Path, top: &Value, frame: &Value, at: &str) -> Result<Intrinsics> {
    let get = |key: &str| -> Result<f64> {
        match number(path, frame, key, at)? {
            Some(v) => Ok(v),
            None => number(path, top, key, "")?.ok_or_else(|| {
                DataError::config(
                    path,
                    format!("{at}{key} is missing (and no file-wide {key})"),
                )
            }),
        }
    };
    let fx = get("fl_x")?;
    // SIMPLE_PINHOLE exports give one focal.
    let fy = match number(path, frame, "fl_y", at)?.or(number(path, top, "fl_y", "")?) {
        Some(f) => f,
        None => fx,
    };
    let size = |key: &str| -> Result<u32> {
        let v = get(key)?;
        if v >= 1.0 && v.fract() == 0.0 && v <= u32::MAX as f64 {
            Ok(v as u32)
        } else {
            Err(DataError::config(
                path,
                format!("{at}{key}: an image size must be a positive whole number, found {v}"),
            ))
        }
    };
    Intrinsics::new(fx, fy, get("cx")?, get("cy")?, size("w")?, size("h")?).map_err(|source| {
        DataError::Intrinsics {
            path: path.to_path_buf(),
            source,
        }
    })
}

fn matrix(path: &Path, v: Option<&Value>, at: &str) -> Result<Matrix4<f64>> {
    let bad = |m: &str| DataError::config(path, format!("{at}transform_matrix: {m}"));
    let rows = v
        .and_then(Value::as_array)
        .ok_or_else(|| bad("missing or not a list of rows"))?;
    let mut values = Vec::with_capacity(16);
    for row in rows.iter().take(4) {
        let row = row.as_array().ok_or_else(|| bad("a row is not a list"))?;
        for x in row.iter().take(4) {
            // Non-finite entries are the pose check's to report.
            values.push(x.as_f64().unwrap_or(f64::NAN));
        }
    }
    // Some exporters write the 3x4 upper part only.
    if values.len() == 12 {
        values.extend([0.0, 0.0, 0.0, 1.0]);
    }
    if values.len() != 16 {
        return Err(bad(&format!(
            "expected 4 rows of 4 numbers, found {} numbers",
            values.len()
        )));
    }
    Ok(Matrix4::from_row_slice(&values))
}

/// A path of the file, relative to its folder.
fn file_of(path: &Path, dir: &Path, frame: &Value, key: &str, at: &str) -> Result<PathBuf> {
    let rel = frame
        .get(key)
        .and_then(Value::as_str)
        .ok_or_else(|| DataError::config(path, format!("{at}{key} is missing")))?;
    Ok(dir.join(rel))
}

/// The frame name: the image path without its extension (`images/frame_00001`).
fn name_of(file_path: &str) -> String {
    let p = Path::new(file_path);
    p.with_extension("").to_string_lossy().replace('\\', "/")
}

/// The file's own split, when it lists one: the names of its training and evaluation images.
fn file_split(path: &Path, top: &Value) -> Result<Option<(HashSet<String>, HashSet<String>)>> {
    let list = |key: &str| -> Result<Option<HashSet<String>>> {
        match top.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(Value::Array(a)) => a
                .iter()
                .map(|v| {
                    v.as_str().map(name_of).ok_or_else(|| {
                        DataError::config(path, format!("{key}: an entry is not a path: {v}"))
                    })
                })
                .collect::<Result<HashSet<_>>>()
                .map(Some),
            Some(v) => Err(DataError::config(path, format!("{key}: not a list: {v}"))),
        }
    };
    let train = list("train_filenames")?;
    let eval = match list("test_filenames")? {
        Some(t) => Some(t),
        None => list("val_filenames")?,
    };
    Ok(train.zip(eval))
}

pub(crate) fn list(dir: &Path, depth_unit_m: Option<f64>) -> Result<Listing> {
    let path = dir.join(TRANSFORMS_JSON);
    let top: Value = serde_json::from_str(&read_text(&path)?).map_err(|e| DataError::Parse {
        path: path.clone(),
        line: e.line(),
        message: e.to_string(),
    })?;
    let model = top
        .get("camera_model")
        .and_then(Value::as_str)
        .unwrap_or("OPENCV");
    if !PINHOLE_MODELS.contains(&model) {
        return Err(DataError::config(
            &path,
            format!(
                "camera_model {model:?} is not read (only pinhole cameras with radial \
                 distortion: {})",
                PINHOLE_MODELS.join(", ")
            ),
        ));
    }
    let unit = match number(&path, &top, "depth_unit_scale_factor", "")?.or(depth_unit_m) {
        Some(u) if u > 0.0 => u,
        Some(u) => {
            return Err(DataError::config(
                &path,
                format!("the depth unit must be positive, found {u} m"),
            ))
        }
        None => DEFAULT_DEPTH_UNIT_M,
    };
    let frames = top
        .get("frames")
        .and_then(Value::as_array)
        .filter(|f| !f.is_empty())
        .ok_or_else(|| DataError::Empty {
            path: path.clone(),
            detail: "no \"frames\" list".into(),
        })?;
    let mut warnings = Vec::new();
    let distorted: Vec<&str> = DISTORTION_KEYS
        .into_iter()
        .filter(|k| {
            top.get(*k)
                .and_then(Value::as_f64)
                .is_some_and(|v| v != 0.0)
        })
        .collect();
    if !distorted.is_empty() {
        warnings.push(format!(
            "{} of the file are not used: the colour lens is fitted from the mapping frames \
             (set mapping.colour_distortion to give it)",
            distorted.join(", ")
        ));
    }
    let split = file_split(&path, &top)?;

    // Frames in file name order: nerfstudio's, and the capture order of exporters' names.
    let mut order: Vec<(String, usize)> = frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let at = format!("frames[{i}].");
            let file = f
                .get("file_path")
                .and_then(Value::as_str)
                .ok_or_else(|| DataError::config(&path, format!("{at}file_path is missing")))?;
            Ok((file.to_string(), i))
        })
        .collect::<Result<_>>()?;
    order.sort();

    // The cameras of the frames that give their own, and (once needed) the file-wide one,
    // each with the depth camera of its frame's depth image size.
    let cameras_of = |frame: &Value, depth: &Path, at: &str| -> Result<Cameras> {
        let k = camera(&path, &top, frame, at)?;
        let (dw, dh) = image::image_dimensions(depth).map_err(|source| DataError::Image {
            path: depth.to_path_buf(),
            source,
        })?;
        Ok(Cameras {
            k_colour: k,
            k_depth: k.resized(dw, dh),
            t_colour_depth: nalgebra::Isometry3::identity(),
            depth_encoding: DepthEncoding::new(1.0 / unit, vec![]),
        })
    };
    let mut file_wide: Option<Cameras> = None;
    let mut first_own: Option<Cameras> = None;
    let mut candidates = Vec::with_capacity(order.len());
    for (index, (file, i)) in order.iter().enumerate() {
        let frame = &frames[*i];
        let at = format!("frames[{i}].");
        let colour = file_of(&path, dir, frame, "file_path", &at)?;
        let depth = file_of(&path, dir, frame, "depth_file_path", &at)?;
        if depth.extension().and_then(|e| e.to_str()) != Some("png") {
            return Err(DataError::config(
                &path,
                format!(
                    "{at}depth_file_path {}: only 16-bit PNG depth is read",
                    depth.display()
                ),
            ));
        }
        let own_camera = ["fl_x", "fl_y", "cx", "cy", "w", "h"]
            .iter()
            .any(|k| frame.get(*k).is_some());
        let cameras = if own_camera {
            let c = cameras_of(frame, &depth, &at)?;
            first_own.get_or_insert_with(|| c.clone());
            Some(c)
        } else {
            if file_wide.is_none() {
                file_wide = Some(cameras_of(&Value::Null, &depth, &at)?);
            }
            None
        };
        let gl = matrix(&path, frame.get("transform_matrix"), &at)?;
        let cv = gl * Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, -1.0, 1.0));
        let pose = pose_from_matrix(&cv).map_err(|e| {
            DataError::config(
                &path,
                format!("{at}transform_matrix: not a camera pose: {e}"),
            )
        })?;
        let name = name_of(file);
        let official = split.as_ref().and_then(|(train, eval)| {
            if eval.contains(&name) {
                Some(Role::Query)
            } else if train.contains(&name) {
                Some(Role::Mapping)
            } else {
                None
            }
        });
        candidates.push(Candidate {
            name,
            sequence: String::new(),
            index,
            colour,
            depth,
            pose: CandidatePose::Given(Ok(pose), path.clone(), i + 1),
            official,
            cameras,
        });
    }
    Ok(Listing {
        format: Format::Nerfstudio,
        root: dir.to_path_buf(),
        cameras: file_wide.or(first_own).expect("at least one frame"),
        candidates,
        has_official_split: split.is_some(),
        skip_nonfinite_poses: false,
        warnings,
    })
}
