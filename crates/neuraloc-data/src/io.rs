//! File-level reading and writing shared by every reader: colour and 16-bit depth images checked
//! against their intrinsics, 4x4 pose text files, and atomic writes (temporary file + rename, so
//! that a crash never leaves a partial output file).

use std::path::Path;

use image::{DynamicImage, ImageReader, RgbImage};
use nalgebra::Matrix4;
use neuraloc_geometry::pose::pose_from_matrix;
use neuraloc_geometry::{Intrinsics, Pose};
use neuraloc_util::fs::write_atomically;

use crate::error::{DataError, Result};
use crate::frame::DepthEncoding;

fn open_image(path: &Path) -> Result<DynamicImage> {
    if !path.is_file() {
        return Err(DataError::Missing {
            path: path.to_path_buf(),
            what: "image file".into(),
        });
    }
    // The format comes from the bytes, not the extension: a foreign file is refused by the
    // decoder with a message, and a PNG named .jpg still loads.
    let reader = ImageReader::open(path)
        .map_err(|e| DataError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DataError::io(path, e))?;
    reader.decode().map_err(|source| DataError::Image {
        path: path.to_path_buf(),
        source,
    })
}

fn check_size(path: &Path, what: &'static str, k: &Intrinsics, w: u32, h: u32) -> Result<()> {
    if (w, h) != (k.width, k.height) {
        return Err(DataError::ImageSize {
            path: path.to_path_buf(),
            what,
            expected_w: k.width,
            expected_h: k.height,
            found_w: w,
            found_h: h,
        });
    }
    Ok(())
}

/// Reads a colour image (PNG or JPEG, any 8-bit layout) as RGB8 and checks its size.
pub fn read_colour(path: &Path, k: &Intrinsics) -> Result<RgbImage> {
    let img = open_image(path)?;
    check_size(path, "colour", k, img.width(), img.height())?;
    Ok(match img {
        DynamicImage::ImageRgb8(rgb) => rgb,
        other => other.to_rgb8(),
    })
}

/// Reads a 16-bit depth PNG, checks its size, and converts it to metres (0.0 = invalid).
pub fn read_depth(path: &Path, k: &Intrinsics, encoding: &DepthEncoding) -> Result<Vec<f32>> {
    let img = open_image(path)?;
    let found = format!("{:?}", img.color());
    let DynamicImage::ImageLuma16(raw) = img else {
        return Err(DataError::NotSixteenBit {
            path: path.to_path_buf(),
            found,
        });
    };
    check_size(path, "depth", k, raw.width(), raw.height())?;
    Ok(raw.as_raw().iter().map(|&d| encoding.decode(d)).collect())
}

/// Parses the first 16 numbers of a text as a row-major 4x4 matrix (whitespace or commas).
pub fn parse_matrix4(text: &str, path: &Path) -> Result<Matrix4<f64>> {
    let mut values = Vec::with_capacity(16);
    for (line_no, line) in text.lines().enumerate() {
        for token in line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|t| !t.is_empty())
        {
            let v = parse_float(token).ok_or_else(|| {
                DataError::parse(path, line_no + 1, format!("not a number: {token:?}"))
            })?;
            values.push(v);
        }
    }
    if values.len() < 16 {
        return Err(DataError::parse(
            path,
            1,
            format!("a 4x4 matrix needs 16 numbers, found {}", values.len()),
        ));
    }
    Ok(Matrix4::from_row_slice(&values[..16]))
}

/// A float as written by C, Python or MATLAB, including `inf`, `-inf`, `nan` in any case.
pub fn parse_float(token: &str) -> Option<f64> {
    token.parse::<f64>().ok().or_else(|| {
        match token.to_ascii_lowercase().trim_start_matches(['+', '-']) {
            "inf" | "infinity" => Some(if token.starts_with('-') {
                f64::NEG_INFINITY
            } else {
                f64::INFINITY
            }),
            "nan" | "-nan(ind)" => Some(f64::NAN),
            _ => None,
        }
    })
}

/// Reads a 4x4 camera-to-world text file and validates it as a rigid transform.
pub fn read_pose_file(path: &Path) -> Result<Pose> {
    let text = read_text(path)?;
    let m = parse_matrix4(&text, path)?;
    pose_from_matrix(&m).map_err(|source| DataError::Pose {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a text file, naming it in the error.
pub fn read_text(path: &Path) -> Result<String> {
    if !path.is_file() {
        return Err(DataError::Missing {
            path: path.to_path_buf(),
            what: "file".into(),
        });
    }
    std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))
}

/// Writes `bytes` to `path` atomically (see [`neuraloc_util::fs::write_atomically`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomically(path, bytes).map_err(|e| DataError::io(path, e))
}

/// Encodes an image as PNG in memory (8-bit RGB or 16-bit grey) and writes it atomically.
pub fn write_png(path: &Path, image: &DynamicImage) -> Result<()> {
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|source| DataError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    write_atomic(path, &bytes)
}

/// A pose as the 4x4 text that [`read_pose_file`] reads.
pub fn pose_to_text(pose: &Pose) -> String {
    let m = pose.to_homogeneous();
    let mut s = String::new();
    for r in 0..4 {
        let row: Vec<String> = (0..4).map(|c| format!("{:.17e}", m[(r, c)])).collect();
        s.push_str(&row.join(" "));
        s.push('\n');
    }
    s
}
