//! Localized cameras as a COLMAP text model (`cameras.txt`, `images.txt`, `points3D.txt`), the
//! format that COLMAP's GUI imports and `pycolmap.Reconstruction(dir)` reads.
//!
//! - `images.txt`: per image `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, the pose mapping
//!   world to camera (as in the exchange format), then its 2D points line (empty: the model
//!   holds cameras, not a point cloud, so `points3D.txt` has only its header).
//! - `cameras.txt`: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS`, one per distinct camera:
//!   `PINHOLE fx fy cx cy`, or `OPENCV fx fy cx cy k1 k2 0 0` when the lens has radial
//!   distortion (neuraloc's two-term model is OpenCV's without tangential terms).
//! - COLMAP puts the centre of the upper-left pixel at (0.5, 0.5), neuraloc (like OpenCV) at
//!   (0, 0): the principal point is written shifted by half a pixel.
//!
//! Written by hand: three short text files; no crate writes them.

use std::fmt::Write as _;
use std::path::Path;

use neuraloc_geometry::pose::pose_to_wxyz_t;
use neuraloc_geometry::{Intrinsics, Pose, RadialDistortion};

use crate::error::{DataError, Result};
use crate::io::write_atomic;

/// One localized image.
#[derive(Debug, Clone, PartialEq)]
pub struct ColmapImage {
    /// The image's name (its path, as the user knows it).
    pub name: String,
    /// `T_world_cam`.
    pub pose: Pose,
    pub camera: Intrinsics,
    pub distortion: RadialDistortion,
}

/// The three files' text: `(cameras.txt, images.txt, points3D.txt)`.
pub fn format_colmap_model(images: &[ColmapImage]) -> (String, String, String) {
    let mut cameras: Vec<(Intrinsics, RadialDistortion)> = Vec::new();
    let mut images_txt = String::from(
        "# Image list with two lines of data per image:\n\
         #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
         #   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    let _ = writeln!(
        images_txt,
        "# Number of images: {}, mean observations per image: 0",
        images.len()
    );
    for (i, im) in images.iter().enumerate() {
        let key = (im.camera, im.distortion);
        let camera_id = match cameras.iter().position(|c| *c == key) {
            Some(j) => j + 1,
            None => {
                cameras.push(key);
                cameras.len()
            }
        };
        let [qw, qx, qy, qz, tx, ty, tz] = pose_to_wxyz_t(&im.pose.inverse());
        let _ = writeln!(
            images_txt,
            "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {camera_id} {}\n",
            i + 1,
            im.name
        );
    }
    let mut cameras_txt = String::from(
        "# Camera list with one line of data per camera:\n\
         #   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    let _ = writeln!(cameras_txt, "# Number of cameras: {}", cameras.len());
    for (j, (k, d)) in cameras.iter().enumerate() {
        let (cx, cy) = (k.cx + 0.5, k.cy + 0.5);
        let _ = if d.is_none() {
            writeln!(
                cameras_txt,
                "{} PINHOLE {} {} {} {} {cx} {cy}",
                j + 1,
                k.width,
                k.height,
                k.fx,
                k.fy
            )
        } else {
            writeln!(
                cameras_txt,
                "{} OPENCV {} {} {} {} {cx} {cy} {} {} 0 0",
                j + 1,
                k.width,
                k.height,
                k.fx,
                k.fy,
                d.k1,
                d.k2
            )
        };
    }
    let points = "# 3D point list with one line of data per point:\n\
                  #   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n\
                  # Number of points: 0, mean track length: 0\n"
        .to_string();
    (cameras_txt, images_txt, points)
}

/// Writes the model into `dir` (created when missing), each file atomically. Names must not
/// hold whitespace or line breaks (COLMAP's format separates fields by spaces).
pub fn write_colmap_model(dir: &Path, images: &[ColmapImage]) -> Result<()> {
    if let Some(bad) = images
        .iter()
        .find(|im| im.name.is_empty() || im.name.chars().any(char::is_whitespace))
    {
        return Err(DataError::Setting(format!(
            "COLMAP model {}: image name {:?} is empty or holds whitespace, which the format \
             cannot carry",
            dir.display(),
            bad.name
        )));
    }
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let (cameras, images, points) = format_colmap_model(images);
    write_atomic(&dir.join("cameras.txt"), cameras.as_bytes())?;
    write_atomic(&dir.join("images.txt"), images.as_bytes())?;
    write_atomic(&dir.join("points3D.txt"), points.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point3, Translation3, UnitQuaternion};

    fn image(name: &str, k: Intrinsics, d: RadialDistortion) -> ColmapImage {
        ColmapImage {
            name: name.into(),
            pose: Pose::from_parts(
                Translation3::new(0.5, -0.25, 2.0),
                UnitQuaternion::from_euler_angles(0.1, 0.2, -0.3),
            ),
            camera: k,
            distortion: d,
        }
    }

    #[test]
    fn images_are_world_to_camera_and_cameras_are_shared_and_shifted_by_half_a_pixel() {
        let k = Intrinsics::new(525.0, 520.0, 319.5, 239.5, 640, 480).unwrap();
        let lens = RadialDistortion {
            k1: -0.06,
            k2: 0.01,
        };
        let ims = [
            image("seq-01/frame-000000.color.png", k, RadialDistortion::NONE),
            image("seq-01/frame-000010.color.png", k, RadialDistortion::NONE),
            image("phone/IMG_1.jpg", k, lens),
        ];
        let (cameras, images, points) = format_colmap_model(&ims);
        let data = |t: &str| -> Vec<String> {
            t.lines()
                .filter(|l| !l.starts_with('#'))
                .map(str::to_string)
                .collect()
        };
        assert_eq!(
            data(&cameras),
            [
                "1 PINHOLE 640 480 525 520 320 240",
                "2 OPENCV 640 480 525 520 320 240 -0.06 0.01 0 0"
            ]
        );
        let lines = data(&images);
        // Two lines per image, the second (its 2D points) empty.
        assert_eq!(lines.len(), 6);
        assert!(lines[1].is_empty() && lines[3].is_empty() && lines[5].is_empty());
        let fields: Vec<&str> = lines[4].split(' ').collect();
        assert_eq!(
            (fields[0], fields[8], fields[9]),
            ("3", "2", "phone/IMG_1.jpg")
        );
        let v: Vec<f64> = fields[1..8].iter().map(|x| x.parse().unwrap()).collect();
        // q, t map a world point into the camera: the camera centre goes to the origin.
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(v[0], v[1], v[2], v[3]));
        let t = nalgebra::Vector3::new(v[4], v[5], v[6]);
        let centre = Point3::from(ims[2].pose.translation.vector);
        assert!((q * centre.coords + t).norm() < 1e-12);
        assert!(data(&points).is_empty());
    }

    #[test]
    fn names_that_the_format_cannot_carry_are_refused_and_nothing_is_written() {
        let k = Intrinsics::new(500.0, 500.0, 320.0, 240.0, 640, 480).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("model");
        let err = write_colmap_model(&out, &[image("my image.png", k, RadialDistortion::NONE)])
            .unwrap_err();
        assert!(err.to_string().contains("\"my image.png\""), "{err}");
        assert!(!out.exists());
        write_colmap_model(&out, &[image("a.png", k, RadialDistortion::NONE)]).unwrap();
        for f in ["cameras.txt", "images.txt", "points3D.txt"] {
            assert!(out.join(f).is_file(), "{f}");
        }
    }
}
