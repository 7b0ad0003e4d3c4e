//! TUM RGB-D (Sturm et al. 2012): `rgb.txt` and `depth.txt` (`timestamp file` per line),
//! `groundtruth.txt` (`timestamp tx ty tz qx qy qz qw`, camera-to-world of the colour camera's
//! optical centre). Each colour image is paired with the nearest depth image and the nearest
//! ground-truth pose, each within 20 ms; unpaired images are skipped (one counted warning).
//! Depth is registered to colour, 16-bit, 5000 per metre. Intrinsics are the published ones of
//! the Freiburg 1, 2 and 3 sensors, told apart by the folder name (`..._freiburg1_...`, `fr1`).
//! One sequence: the block split.

use std::path::Path;

use neuraloc_geometry::pose::pose_from_quaternion;
use neuraloc_geometry::Intrinsics;

use super::{Cameras, Candidate, CandidatePose, Listing};
use crate::dataset::Format;
use crate::error::{DataError, Result};
use crate::io::{parse_float, read_text};

/// Largest time difference between associated colour, depth and pose (seconds).
pub const MAX_TIME_DIFFERENCE: f64 = 0.02;

/// The published intrinsics of the Freiburg sensor `n` (1, 2 or 3).
pub(crate) fn freiburg_intrinsics(n: u32) -> Option<Intrinsics> {
    let (fx, fy, cx, cy) = match n {
        1 => (517.3, 516.5, 318.6, 255.3),
        2 => (520.9, 521.0, 325.1, 249.7),
        3 => (535.4, 539.2, 320.1, 247.6),
        _ => return None,
    };
    Some(Intrinsics {
        fx,
        fy,
        cx,
        cy,
        width: 640,
        height: 480,
    })
}

fn sensor_of(dir: &Path) -> Option<u32> {
    let abs = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    abs.ancestors()
        .find_map(|a| sensor_in_name(a.file_name()?.to_str()?))
}

/// The sensor named by one folder name: `freiburg2` anywhere, or `fr2` as a whole word
/// (`fr2_desk`, `tum-fr2`). The short form must stand alone because random names such as a
/// temporary folder `.tmpyWfR2d` contain it by chance.
fn sensor_in_name(name: &str) -> Option<u32> {
    let name = name.to_ascii_lowercase();
    let words: Vec<&str> = name.split(|c: char| !c.is_ascii_alphanumeric()).collect();
    (1..=3).find(|n| {
        name.contains(&format!("freiburg{n}")) || words.iter().any(|w| *w == format!("fr{n}"))
    })
}

/// (timestamp, the rest of the line's fields) of a TUM list file.
fn read_stamped(path: &Path, fields: usize) -> Result<Vec<(f64, Vec<String>, usize)>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let parts: Vec<&str> = line.split_whitespace().collect();
        let t = parts.first().and_then(|t| t.parse::<f64>().ok());
        match t {
            Some(t) if parts.len() > fields && t.is_finite() => out.push((
                t,
                parts[1..=fields].iter().map(|s| s.to_string()).collect(),
                i + 1,
            )),
            _ => {
                return Err(DataError::parse(
                    path,
                    i + 1,
                    format!("expected a timestamp and {fields} field(s), found {line:?}"),
                ))
            }
        }
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

/// Index of the entry nearest in time to `t`, if within [`MAX_TIME_DIFFERENCE`].
fn nearest<T>(sorted: &[(f64, T, usize)], t: f64) -> Option<usize> {
    let i = sorted.partition_point(|e| e.0 < t);
    [i.checked_sub(1), (i < sorted.len()).then_some(i)]
        .into_iter()
        .flatten()
        .min_by(|&a, &b| (sorted[a].0 - t).abs().total_cmp(&(sorted[b].0 - t).abs()))
        .filter(|&j| (sorted[j].0 - t).abs() <= MAX_TIME_DIFFERENCE)
}

pub(crate) fn list(dir: &Path) -> Result<Listing> {
    let sensor = sensor_of(dir).ok_or_else(|| {
        DataError::config(
            dir,
            "cannot tell the TUM sensor (freiburg1, 2 or 3) from the folder name; keep the \
             published name (e.g. rgbd_dataset_freiburg1_xyz) or convert to the own-data format",
        )
    })?;
    let k = freiburg_intrinsics(sensor).expect("sensor is 1, 2 or 3");
    let rgb = read_stamped(&dir.join("rgb.txt"), 1)?;
    let depth = read_stamped(&dir.join("depth.txt"), 1)?;
    let gt_path = dir.join("groundtruth.txt");
    let gt = read_stamped(&gt_path, 7)?;
    let mut candidates = Vec::new();
    let mut unpaired = 0usize;
    for (t, fields, _) in &rgb {
        let (Some(d), Some(g)) = (nearest(&depth, *t), nearest(&gt, *t)) else {
            unpaired += 1;
            continue;
        };
        let (_, v, line) = &gt[g];
        let num = |i: usize| -> Result<f64> {
            parse_float(&v[i]).ok_or_else(|| {
                DataError::parse(&gt_path, *line, format!("not a number: {:?}", v[i]))
            })
        };
        let tr = [num(0)?, num(1)?, num(2)?];
        // TUM writes qx qy qz qw.
        let q = [num(6)?, num(3)?, num(4)?, num(5)?];
        let name = Path::new(&fields[0])
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or(&fields[0])
            .to_string();
        candidates.push(Candidate {
            name,
            sequence: String::new(),
            index: candidates.len(),
            colour: dir.join(&fields[0]),
            depth: dir.join(&depth[d].1[0]),
            pose: CandidatePose::Given(pose_from_quaternion(tr, q), gt_path.clone(), *line),
            official: None,
            cameras: None,
        });
    }
    let mut warnings = Vec::new();
    if unpaired > 0 {
        warnings.push(format!(
            "skipped {unpaired} colour image(s) without depth and ground truth within {} ms",
            MAX_TIME_DIFFERENCE * 1000.0
        ));
    }
    Ok(Listing {
        format: Format::Tum,
        root: dir.to_path_buf(),
        cameras: Cameras::registered(k, 5000.0, vec![0]),
        candidates,
        has_official_split: false,
        skip_nonfinite_poses: false,
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::sensor_in_name;

    #[test]
    fn sensor_from_folder_names() {
        assert_eq!(sensor_in_name("rgbd_dataset_freiburg1_xyz"), Some(1));
        assert_eq!(sensor_in_name("fr3_office"), Some(3));
        assert_eq!(sensor_in_name("tum-FR2"), Some(2));
        assert_eq!(
            sensor_in_name(".tmpyWfR2d"),
            None,
            "fr2 inside a random word"
        );
        assert_eq!(sensor_in_name("frame2"), None);
        assert_eq!(sensor_in_name("desk"), None);
    }
}
