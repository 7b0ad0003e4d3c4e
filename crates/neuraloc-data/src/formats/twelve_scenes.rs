//! 12-Scenes (Valentin et al. 2016): `SCENE/data/frame-XXXXXX.{color.jpg,depth.png,pose.txt}`,
//! `SCENE/info.txt` (colour 1296x968 and depth 640x480 intrinsics as 4x4 matrices, depth
//! shift) and `SCENE/split.txt` (`sequenceN [frames=..] [start=a ; end=b]` per line; the frames
//! of `sequence0` are the queries, the others map). Depth is registered to the colour camera
//! (identity extrinsic). Frames that the tracker lost have INF poses: they are skipped, with
//! one warning that counts them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use neuraloc_geometry::Intrinsics;

use super::seven_scenes::frames_in;
use super::{Cameras, Candidate, CandidatePose, Listing};
use crate::dataset::Format;
use crate::error::{DataError, Result};
use crate::frame::{DepthEncoding, Role};
use crate::io::{parse_float, read_text};

fn info_path(dir: &Path) -> Option<PathBuf> {
    [dir.join("info.txt"), dir.join("data").join("info.txt")]
        .into_iter()
        .find(|p| p.is_file())
}

pub(crate) fn is_twelve_scenes(dir: &Path) -> bool {
    dir.join("data").is_dir() && info_path(dir).is_some()
}

/// `key = value` lines, keys without their `m_` prefix.
fn read_info(path: &Path) -> Result<HashMap<String, (usize, String)>> {
    let text = read_text(path)?;
    let mut map = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        if let Some((k, v)) = line.split_once('=') {
            let key = k.trim().trim_start_matches("m_").to_string();
            map.insert(key, (i + 1, v.trim().to_string()));
        }
    }
    Ok(map)
}

fn numbers(path: &Path, info: &HashMap<String, (usize, String)>, key: &str) -> Result<Vec<f64>> {
    let (line, value) = info
        .get(key)
        .ok_or_else(|| DataError::config(path, format!("missing key m_{key}")))?;
    value
        .split_whitespace()
        .map(|t| {
            parse_float(t).filter(|v| v.is_finite()).ok_or_else(|| {
                DataError::parse(path, *line, format!("m_{key}: not a number: {t:?}"))
            })
        })
        .collect()
}

fn camera(path: &Path, info: &HashMap<String, (usize, String)>, which: &str) -> Result<Intrinsics> {
    let size = |k: &str| -> Result<u32> {
        let v = numbers(path, info, &format!("{which}{k}"))?;
        v.first()
            .filter(|x| **x >= 1.0 && x.fract() == 0.0)
            .map(|x| *x as u32)
            .ok_or_else(|| {
                DataError::config(path, format!("m_{which}{k} must be a positive integer"))
            })
    };
    let (width, height) = (size("Width")?, size("Height")?);
    let cap = format!(
        "calibration{}{}Intrinsic",
        which[..1].to_uppercase(),
        &which[1..]
    );
    let m = numbers(path, info, &cap)?;
    if m.len() < 9 {
        return Err(DataError::config(
            path,
            format!("m_{cap} needs a 3x3 or 4x4 matrix"),
        ));
    }
    let stride = if m.len() >= 16 { 4 } else { 3 };
    Intrinsics::new(m[0], m[stride + 1], m[2], m[stride + 2], width, height).map_err(|source| {
        DataError::Intrinsics {
            path: path.to_path_buf(),
            source,
        }
    })
}

/// (sequence name, first frame, last frame) per line of `split.txt`.
fn read_split(path: &Path) -> Result<Vec<(String, usize, usize)>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let err = || {
            DataError::parse(
                path,
                i + 1,
                format!("expected `sequenceN [frames=..] [start=a ; end=b]`, found {line:?}"),
            )
        };
        let name = line.split_whitespace().next().ok_or_else(err)?.to_string();
        let value = |key: &str| -> Option<usize> {
            let rest = &line[line.find(key)? + key.len()..];
            let rest = rest.trim_start().strip_prefix('=')?.trim_start();
            rest.chars()
                .take_while(|c| c.is_ascii_digit())
                .collect::<String>()
                .parse()
                .ok()
        };
        let (start, end) = (
            value("start").ok_or_else(err)?,
            value("end").ok_or_else(err)?,
        );
        out.push((name, start, end));
    }
    Ok(out)
}

pub(crate) fn list(dir: &Path) -> Result<Listing> {
    let info_file = info_path(dir).ok_or_else(|| DataError::Missing {
        path: dir.join("info.txt"),
        what: "12-Scenes camera description".into(),
    })?;
    let info = read_info(&info_file)?;
    let k_colour = camera(&info_file, &info, "color")?;
    let k_depth = camera(&info_file, &info, "depth")?;
    let scale = match info.get("depthShift") {
        Some(_) => numbers(&info_file, &info, "depthShift")?[0],
        None => 1000.0,
    };
    if scale <= 0.0 {
        return Err(DataError::config(
            &info_file,
            "m_depthShift must be positive",
        ));
    }
    let sequences = read_split(&dir.join("split.txt"))?;
    let data = dir.join("data");
    let candidates = frames_in(&data)?
        .into_iter()
        .map(|(stem, index, colour)| {
            let seq = sequences
                .iter()
                .find(|(_, a, b)| (*a..=*b).contains(&index));
            Candidate {
                name: stem.clone(),
                sequence: seq.map(|s| s.0.clone()).unwrap_or_default(),
                index,
                colour: data.join(colour),
                depth: data.join(format!("{stem}.depth.png")),
                pose: CandidatePose::File(data.join(format!("{stem}.pose.txt"))),
                official: seq.map(|s| {
                    if s.0 == "sequence0" {
                        Role::Query
                    } else {
                        Role::Mapping
                    }
                }),
                cameras: None,
            }
        })
        .collect();
    Ok(Listing {
        format: Format::TwelveScenes,
        root: dir.to_path_buf(),
        cameras: Cameras {
            k_colour,
            k_depth,
            t_colour_depth: Isometry3::identity(),
            depth_encoding: DepthEncoding::new(scale, vec![0]),
        },
        candidates,
        has_official_split: true,
        skip_nonfinite_poses: true,
        warnings: Vec::new(),
    })
}
