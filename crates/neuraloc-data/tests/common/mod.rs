//! Helpers shared by the integration tests.
#![allow(dead_code)]

use neuraloc_data::Frame;

/// `b`'s depth at a sub-pixel position, interpolated bilinearly in inverse depth (exact on a
/// plane); `None` near missing depth or a depth edge.
fn depth_bilinear(b: &Frame, x: f64, y: f64) -> Option<f64> {
    let (x0, y0) = (x.floor(), y.floor());
    if x0 < 0.0 || y0 < 0.0 {
        return None;
    }
    let (u, v) = (x0 as u32, y0 as u32);
    let z = [
        b.depth_at(u, v)?,
        b.depth_at(u + 1, v)?,
        b.depth_at(u, v + 1)?,
        b.depth_at(u + 1, v + 1)?,
    ]
    .map(|z| z as f64);
    let (lo, hi) = z
        .iter()
        .fold((f64::MAX, 0.0f64), |(l, h), &z| (l.min(z), h.max(z)));
    if hi > lo * 1.05 {
        return None;
    }
    let (tx, ty) = (x - x0, y - y0);
    let inv = |i: usize| 1.0 / z[i];
    let top = inv(0) + (inv(1) - inv(0)) * tx;
    let bottom = inv(2) + (inv(3) - inv(2)) * tx;
    Some(1.0 / (top + (bottom - top) * ty))
}

/// Median |z_measured - z_predicted| (metres) when the depth of `a` is warped into `b`'s depth
/// camera with both poses and the depth intrinsics, and the number of pixels compared. Every
/// `stride`-th pixel of `a` is used.
pub fn median_reprojection_disagreement(a: &Frame, b: &Frame, stride: u32) -> (f64, usize) {
    let t_b_world = b.info.pose_depth().inverse();
    let mut diffs = Vec::new();
    for p in a.world_points(stride) {
        let q = t_b_world * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        let Some(px) = b.info.k_depth.project(&q) else {
            continue;
        };
        if let Some(z) = depth_bilinear(b, px.x, px.y) {
            diffs.push((z - q.z).abs());
        }
    }
    let n = diffs.len();
    diffs.sort_by(f64::total_cmp);
    (if n == 0 { f64::INFINITY } else { diffs[n / 2] }, n)
}

use std::path::Path;

use image::{DynamicImage, ImageBuffer, Luma, Rgb, RgbImage};
use nalgebra::{Isometry3, Vector3};
use neuraloc_geometry::Pose;

/// A test colour image with a gradient (PNG or JPEG from the extension).
pub fn write_colour(path: &Path, w: u32, h: u32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let img: RgbImage = ImageBuffer::from_fn(w, h, |x, y| Rgb([(x * 7) as u8, (y * 5) as u8, 128]));
    img.save(path).unwrap();
}

/// A 16-bit depth PNG whose every pixel is `raw`, except pixel (0, 0) which is `corner`.
pub fn write_depth(path: &Path, w: u32, h: u32, raw: u16, corner: u16) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let mut img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_pixel(w, h, Luma([raw]));
    img.put_pixel(0, 0, Luma([corner]));
    DynamicImage::ImageLuma16(img).save(path).unwrap();
}

/// Frame `i` in the 7-Scenes layout in `dir`: `frame-{i:06}.color.{colour_ext}` (640x480),
/// a depth PNG of `depth_raw` with `depth_corner` at pixel (0, 0) (see [`write_depth`]) and the
/// pose file of [`pose`]`(i)`.
pub fn write_seven_scenes_frame(
    dir: &Path,
    i: usize,
    colour_ext: &str,
    depth_raw: u16,
    depth_corner: u16,
) {
    write_colour(
        &dir.join(format!("frame-{i:06}.color.{colour_ext}")),
        640,
        480,
    );
    write_depth(
        &dir.join(format!("frame-{i:06}.depth.png")),
        640,
        480,
        depth_raw,
        depth_corner,
    );
    write(
        &dir.join(format!("frame-{i:06}.pose.txt")),
        &pose_text(&pose(i)),
    );
}

/// A distinct rigid pose per index.
pub fn pose(i: usize) -> Pose {
    let f = i as f64;
    Isometry3::new(
        Vector3::new(0.1 * f, -0.05 * f, 1.0 + 0.01 * f),
        Vector3::new(0.02 * f, 0.3 + 0.01 * f, -0.1),
    )
}

/// The pose as a 4x4 text file (rows on lines).
pub fn pose_text(p: &Pose) -> String {
    let m = p.to_homogeneous();
    (0..4)
        .map(|r| {
            (0..4)
                .map(|c| format!("{:.12}", m[(r, c)]))
                .collect::<Vec<_>>()
                .join(" ")
                + "\n"
        })
        .collect()
}

/// The pose as one row-major line (trajectory files).
pub fn pose_line(p: &Pose) -> String {
    let m = p.to_homogeneous();
    let v: Vec<String> = (0..4)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| format!("{:.12}", m[(r, c)]))
        .collect();
    v.join(" ") + "\n"
}

pub fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

pub fn assert_pose_eq(a: &Pose, b: &Pose) {
    let d = (a.to_homogeneous() - b.to_homogeneous()).abs().max();
    assert!(d < 1e-9, "poses differ by {d}");
}
