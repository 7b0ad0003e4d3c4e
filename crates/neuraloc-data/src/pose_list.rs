//! Pose lists in the exchange format of the visual-localization field: one image per line,
//! `NAME qw qx qy qz tx ty tz [f]`, the pose mapping world to camera (`p_cam = R(q) p_world +
//! t`, COLMAP's convention) and `f` the colour camera's focal length in pixels (columns after
//! a tenth are a producer's own, e.g. DSAC*'s errors, and are ignored). The pseudo
//! ground truth of 7-Scenes and 12-Scenes (Brachmann et al., ICCV 2021) is published in it, and
//! so are other methods' estimates; `neuraloc evaluate` writes its own estimates in it.
//!
//! Names are image paths such as `seq-01/frame-000000.color.png`; [`frame_key`] drops the
//! image extension so that they meet the dataset's frame names (`seq-01/frame-000000`).

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use neuraloc_geometry::pose::{pose_from_quaternion, pose_to_wxyz_t};
use neuraloc_geometry::Pose;

use crate::error::{DataError, Result};
use crate::io::{read_text, write_atomic};

/// One line of a pose list.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEntry {
    /// The image name as written in the file.
    pub name: String,
    /// `T_world_cam` of the colour camera (the inverse of what the line holds).
    pub pose: Pose,
    /// The colour focal length in pixels, when the line gives one.
    pub focal: Option<f64>,
}

/// A pose list read from a file, in file order, with a lookup by [`frame_key`].
#[derive(Debug, Clone)]
pub struct PoseList {
    pub path: PathBuf,
    pub entries: Vec<PoseEntry>,
    by_key: HashMap<String, usize>,
}

/// The image extensions a pose list's names carry and the dataset's frame names do not.
const IMAGE_SUFFIXES: [&str; 6] = [
    ".color.png",
    ".color.jpg",
    ".png",
    ".jpg",
    ".jpeg",
    ".color",
];

/// A name without its image extension: `seq-01/frame-000000.color.png` -> `seq-01/frame-000000`.
pub fn frame_key(name: &str) -> &str {
    IMAGE_SUFFIXES
        .iter()
        .find_map(|s| name.strip_suffix(s))
        .unwrap_or(name)
}

impl PoseList {
    /// Builds a list from entries (names must be unique by [`frame_key`]).
    pub fn new(path: impl Into<PathBuf>, entries: Vec<PoseEntry>) -> Result<Self> {
        let path = path.into();
        let mut by_key = HashMap::with_capacity(entries.len());
        for (i, e) in entries.iter().enumerate() {
            if by_key.insert(frame_key(&e.name).to_string(), i).is_some() {
                return Err(DataError::config(
                    &path,
                    format!("the image {:?} is listed twice", e.name),
                ));
            }
        }
        Ok(Self {
            path,
            entries,
            by_key,
        })
    }

    /// Reads a pose list. Empty lines and `#` comments are skipped; a line that is not a name
    /// and seven or eight numbers, a non-finite value, a zero quaternion, a focal that is not
    /// positive or a name listed twice is an error naming the file and line.
    pub fn read(path: &Path) -> Result<Self> {
        let text = read_text(path)?;
        let mut entries = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            entries.push(parse_line(line).map_err(|m| DataError::parse(path, i + 1, m))?);
        }
        if entries.is_empty() {
            return Err(DataError::config(path, "the pose list holds no pose"));
        }
        Self::new(path, entries)
    }

    /// The entry for a frame key (a name without image extension).
    pub fn get(&self, key: &str) -> Option<&PoseEntry> {
        self.by_key.get(key).map(|&i| &self.entries[i])
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The keys of all entries.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|e| frame_key(&e.name))
    }
}

fn parse_line(line: &str) -> std::result::Result<PoseEntry, String> {
    let fields: Vec<&str> = line.split_whitespace().collect();
    if fields.len() < 8 {
        return Err(format!(
            "expected `NAME qw qx qy qz tx ty tz [f]`, found {} fields",
            fields.len()
        ));
    }
    // A ninth field is the focal length (the pGT lists); lines of ten or more carry their
    // producer's own columns after the pose (DSAC* writes its errors there): ignored.
    let numbers = if fields.len() == 9 { 8 } else { 7 };
    let mut v = [0.0f64; 8];
    for (slot, (k, text)) in v.iter_mut().zip(fields[1..=numbers].iter().enumerate()) {
        let what = ["qw", "qx", "qy", "qz", "tx", "ty", "tz", "f"][k];
        *slot = text
            .parse::<f64>()
            .map_err(|_| format!("{what} is not a number: {text:?}"))?;
        if !slot.is_finite() {
            return Err(format!("{what} is not finite: {text}"));
        }
    }
    let cam_from_world = pose_from_quaternion([v[4], v[5], v[6]], [v[0], v[1], v[2], v[3]])
        .map_err(|_| "the quaternion is zero".to_string())?;
    let focal = if numbers == 8 {
        if v[7] <= 0.0 {
            return Err(format!("the focal length must be positive, found {}", v[7]));
        }
        Some(v[7])
    } else {
        None
    };
    Ok(PoseEntry {
        name: fields[0].to_string(),
        pose: cam_from_world.inverse(),
        focal,
    })
}

/// The text of a pose list: one line per entry, world-to-camera, full precision.
pub fn format_pose_list(entries: &[PoseEntry]) -> String {
    let mut out = String::with_capacity(entries.len() * 96);
    for e in entries {
        let [qw, qx, qy, qz, tx, ty, tz] = pose_to_wxyz_t(&e.pose.inverse());
        let _ = write!(out, "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz}", e.name);
        if let Some(f) = e.focal {
            let _ = write!(out, " {f}");
        }
        out.push('\n');
    }
    out
}

/// Writes a pose list atomically.
pub fn write_pose_list(path: &Path, entries: &[PoseEntry]) -> Result<()> {
    write_atomic(path, format_pose_list(entries).as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, UnitQuaternion, Vector3};

    fn write(dir: &Path, text: &str) -> PathBuf {
        let p = dir.join("poses.txt");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn a_line_is_world_to_camera_with_the_quaternion_first_and_w_leading() {
        let dir = tempfile::tempdir().unwrap();
        // 90 degrees about z: q = (cos 45, 0, 0, sin 45). p_cam = R p_world + t.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let text = format!(
            "# comment\n\nseq-01/frame-000007.color.png {h} 0 0 {h} 1 2 3 525.505\nseq-02/frame-000000.color.png 1 0 0 0 0 0 0\n"
        );
        let list = PoseList::read(&write(dir.path(), &text)).unwrap();
        assert_eq!(list.len(), 2);
        let e = list.get("seq-01/frame-000007").unwrap();
        assert_eq!(e.focal, Some(525.505));
        // The camera centre is -R^T t: R^T rotates by -90 deg about z, (1,2,3) -> (2,-1,3).
        let c = e.pose.translation.vector;
        assert!((c - Vector3::new(-2.0, 1.0, -3.0)).norm() < 1e-12, "{c}");
        // A world point maps into the camera as the line says.
        let p = Point3::new(0.3, -0.2, 1.5);
        let in_cam = e.pose.inverse() * p;
        let expected =
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2) * p
                + Vector3::new(1.0, 2.0, 3.0);
        assert!((in_cam - expected).norm() < 1e-12);
        assert_eq!(list.get("seq-02/frame-000000").unwrap().focal, None);
        // DSAC*'s lines carry two error columns after the pose: no focal, pose as written.
        let dsac = PoseList::read(&write(dir.path(), "a.png 1 0 0 0 1 2 3 0.65 0.03\n")).unwrap();
        assert_eq!(dsac.entries[0].focal, None);
        assert!(
            (dsac.entries[0].pose.translation.vector + Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-12
        );
        assert!(list.get("seq-01/frame-000008").is_none());
    }

    #[test]
    fn bad_lines_name_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        for (text, needle) in [
            ("a.png 1 0 0 0 0 0\n", "found 7 fields"),
            ("a.png 1 0 0 0 0 0 x\n", "tz is not a number"),
            ("a.png 1 0 0 0 0 0 NaN\n", "tz is not finite"),
            ("a.png 0 0 0 0 0 0 0\n", "quaternion is zero"),
            ("a.png 1 0 0 0 0 0 0 -5\n", "focal length must be positive"),
        ] {
            let path = write(dir.path(), &format!("# header\n{text}"));
            let err = PoseList::read(&path).unwrap_err().to_string();
            assert!(err.contains("poses.txt:2") && err.contains(needle), "{err}");
        }
        let path = write(dir.path(), "a.png 1 0 0 0 0 0 0\na.png 1 0 0 0 0 0 1\n");
        let err = PoseList::read(&path).unwrap_err().to_string();
        assert!(err.contains("listed twice"), "{err}");
        let path = write(dir.path(), "# nothing\n");
        assert!(PoseList::read(&path)
            .unwrap_err()
            .to_string()
            .contains("no pose"));
    }

    #[test]
    fn written_lists_read_back_to_the_same_poses() {
        let dir = tempfile::tempdir().unwrap();
        let entries: Vec<PoseEntry> = (0..5)
            .map(|i| PoseEntry {
                name: format!("seq-03/frame-{i:06}.color.png"),
                pose: Pose::from_parts(
                    Vector3::new(0.1 * i as f64, -0.7, 1.3).into(),
                    UnitQuaternion::from_euler_angles(0.2 * i as f64, -0.4, 1.1),
                ),
                focal: (i % 2 == 0).then_some(525.0),
            })
            .collect();
        let path = dir.path().join("out.txt");
        write_pose_list(&path, &entries).unwrap();
        let back = PoseList::read(&path).unwrap();
        for (a, b) in entries.iter().zip(&back.entries) {
            assert_eq!(a.name, b.name);
            assert_eq!(a.focal, b.focal);
            assert!((a.pose.translation.vector - b.pose.translation.vector).norm() < 1e-12);
            assert!(a.pose.rotation.angle_to(&b.pose.rotation) < 1e-12);
        }
    }

    #[test]
    fn frame_keys_drop_the_image_extension_only() {
        assert_eq!(
            frame_key("seq-01/frame-000000.color.png"),
            "seq-01/frame-000000"
        );
        assert_eq!(frame_key("frame-000001.color.jpg"), "frame-000001");
        assert_eq!(frame_key("office/rgb_17.png"), "office/rgb_17");
        assert_eq!(frame_key("seq-01/frame-000002"), "seq-01/frame-000002");
    }
}
