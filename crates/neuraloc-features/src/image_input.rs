//! Colour images into network inputs: decoding with checks (8-bit colour only, big enough),
//! XFeat's grey input resized to multiples of 32 with the factors that scale keypoints back,
//! and ALIKE's RGB input zero-padded to multiples of 32.

use std::path::{Path, PathBuf};

use crate::gemm_conv::{resize_bilinear, FeatureMap};

/// The smallest side a keypoint network accepts: its coarsest feature map is 1/32.
pub const MIN_SIDE: u32 = 32;

/// Why an image cannot be used as a network input.
#[derive(Debug, thiserror::Error)]
pub enum ImageInputError {
    #[error("image {path}: cannot be read: {reason}")]
    Unreadable { path: PathBuf, reason: String },
    #[error("image {path}: is {kind}; an 8-bit colour (RGB) image is expected")]
    WrongKind { path: PathBuf, kind: String },
    #[error("image {path}: {width}x{height} is too small; at least {MIN_SIDE}x{MIN_SIDE} pixels are needed")]
    TooSmall {
        path: PathBuf,
        width: u32,
        height: u32,
    },
}

/// An 8-bit RGB image of at least `MIN_SIDE` pixels a side, row-major, 3 bytes per pixel.
/// Construction checks the size, so extraction from it cannot fail.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// Wraps raw RGB bytes; `name` identifies the image in errors.
    pub fn new(
        width: u32,
        height: u32,
        data: Vec<u8>,
        name: &str,
    ) -> Result<Self, ImageInputError> {
        if data.len() != width as usize * height as usize * 3 {
            return Err(ImageInputError::WrongKind {
                path: PathBuf::from(name),
                kind: format!(
                    "{} bytes for {width}x{height} (not 3 bytes per pixel)",
                    data.len()
                ),
            });
        }
        if width < MIN_SIDE || height < MIN_SIDE {
            return Err(ImageInputError::TooSmall {
                path: PathBuf::from(name),
                width,
                height,
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// From the `image` crate's buffer (copies the pixels).
    pub fn from_image(img: &image::RgbImage, name: &str) -> Result<Self, ImageInputError> {
        Self::new(img.width(), img.height(), img.as_raw().clone(), name)
    }

    /// As the `image` crate's buffer.
    pub fn to_image(&self) -> image::RgbImage {
        image::RgbImage::from_raw(self.width, self.height, self.data.clone())
            .expect("size checked at construction")
    }

    /// Decodes a colour image file (JPEG or PNG). Grey, 16-bit or float images are refused:
    /// feeding a depth map or a mask by mistake must not silently produce features.
    pub fn load(path: &Path) -> Result<Self, ImageInputError> {
        let unreadable = |reason: String| ImageInputError::Unreadable {
            path: path.to_path_buf(),
            reason,
        };
        let reader = image::ImageReader::open(path)
            .map_err(|e| unreadable(e.to_string()))?
            .with_guessed_format()
            .map_err(|e| unreadable(e.to_string()))?;
        let img = reader.decode().map_err(|e| unreadable(e.to_string()))?;
        let wrong = |kind: &str| ImageInputError::WrongKind {
            path: path.to_path_buf(),
            kind: kind.to_string(),
        };
        let rgb = match img {
            image::DynamicImage::ImageRgb8(i) => i,
            image::DynamicImage::ImageRgba8(i) => image::DynamicImage::ImageRgba8(i).to_rgb8(),
            image::DynamicImage::ImageLuma8(_) | image::DynamicImage::ImageLumaA8(_) => {
                return Err(wrong("a grayscale image"))
            }
            image::DynamicImage::ImageLuma16(_) | image::DynamicImage::ImageLumaA16(_) => {
                return Err(wrong("a 16-bit grayscale image (a depth map?)"))
            }
            image::DynamicImage::ImageRgb16(_) | image::DynamicImage::ImageRgba16(_) => {
                return Err(wrong("a 16-bit colour image"))
            }
            _ => return Err(wrong("a floating-point or unusual pixel format")),
        };
        let (width, height) = rgb.dimensions();
        Self::new(width, height, rgb.into_raw(), &path.display().to_string())
    }
}

/// Checks that an `image` crate buffer is big enough for the networks (`name` is used in the
/// error); `RgbImage::from_image` does the same and converts.
pub fn check_image(img: &image::RgbImage, name: &str) -> Result<(), ImageInputError> {
    let (width, height) = img.dimensions();
    if width < MIN_SIDE || height < MIN_SIDE {
        return Err(ImageInputError::TooSmall {
            path: PathBuf::from(name),
            width,
            height,
        });
    }
    Ok(())
}

/// Read access to 8-bit RGB pixels, for code that hashes either image type.
pub trait RgbPixels {
    fn size(&self) -> (u32, u32);
    fn bytes(&self) -> &[u8];
}

impl RgbPixels for RgbImage {
    fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }
    fn bytes(&self) -> &[u8] {
        &self.data
    }
}

impl RgbPixels for image::RgbImage {
    fn size(&self) -> (u32, u32) {
        self.dimensions()
    }
    fn bytes(&self) -> &[u8] {
        self.as_raw()
    }
}

/// XFeat's input: the grey image (mean of RGB, 0-255) resized (bilinear, half-pixel) to the
/// largest multiples of 32, and the factors `(sx, sy)` mapping network pixels back to image
/// pixels (`x_image = x_net * sx`).
pub fn xfeat_input(img: &RgbImage) -> (FeatureMap, f32, f32) {
    xfeat_input_in(img, Vec::new())
}

/// [`xfeat_input`], the grey image written into `buf`'s storage (contents overwritten).
pub fn xfeat_input_in(img: &RgbImage, mut grey: Vec<f32>) -> (FeatureMap, f32, f32) {
    let (w, h) = (img.width as usize, img.height as usize);
    grey.clear();
    grey.extend(
        img.data
            .chunks_exact(3)
            .map(|p| (p[0] as f32 + p[1] as f32 + p[2] as f32) / 3.0),
    );
    let grey = FeatureMap::from_vec(1, h, w, grey);
    let (hn, wn) = (h / 32 * 32, w / 32 * 32);
    let (sx, sy) = (w as f32 / wn as f32, h as f32 / hn as f32);
    if (hn, wn) == (h, w) {
        (grey, sx, sy)
    } else {
        (resize_bilinear(&grey, hn, wn, false), sx, sy)
    }
}

/// ALIKE's input: RGB in 0-1, zero-padded at the bottom and right to multiples of 32. The
/// outputs are cropped back to `img`'s size, so coordinates need no scaling.
pub fn alike_input(img: &RgbImage) -> FeatureMap {
    let (w, h) = (img.width as usize, img.height as usize);
    let (hp, wp) = (h.div_ceil(32) * 32, w.div_ceil(32) * 32);
    let mut x = FeatureMap::zeros(3, hp, wp);
    for y in 0..h {
        for xx in 0..w {
            let p = &img.data[(y * w + xx) * 3..];
            for (c, &v) in p[..3].iter().enumerate() {
                x.data[(c * hp + y) * wp + xx] = v as f32 / 255.0;
            }
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_round_down_to_32_and_scale_back() {
        let img = RgbImage::new(100, 70, vec![128; 100 * 70 * 3], "t").unwrap();
        let (x, sx, sy) = xfeat_input(&img);
        assert_eq!((x.c, x.h, x.w), (1, 64, 96));
        assert!((sx - 100.0 / 96.0).abs() < 1e-6 && (sy - 70.0 / 64.0).abs() < 1e-6);
        assert!(x.data.iter().all(|&v| (v - 128.0).abs() < 1e-4));
        let a = alike_input(&img);
        assert_eq!((a.c, a.h, a.w), (3, 96, 128));
        assert_eq!(a.data[(2 * 96 + 80) * 128 + 5], 0.0);
    }

    #[test]
    fn bad_images_are_refused_with_the_reason() {
        let e = RgbImage::new(16, 64, vec![0; 16 * 64 * 3], "small.png").unwrap_err();
        assert!(e.to_string().contains("too small"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let grey = dir.path().join("grey.png");
        image::GrayImage::new(64, 64).save(&grey).unwrap();
        let e = RgbImage::load(&grey).unwrap_err().to_string();
        assert!(e.contains("grayscale") && e.contains("grey.png"), "{e}");
        let deep = dir.path().join("depth.png");
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(64, 64)
            .save(&deep)
            .unwrap();
        let e = RgbImage::load(&deep).unwrap_err().to_string();
        assert!(e.contains("16-bit"), "{e}");
        let junk = dir.path().join("junk.jpg");
        std::fs::write(&junk, b"not an image at all").unwrap();
        let e = RgbImage::load(&junk).unwrap_err().to_string();
        assert!(
            e.contains("cannot be read") && e.contains("junk.jpg"),
            "{e}"
        );
        let e = RgbImage::load(&dir.path().join("missing.jpg")).unwrap_err();
        assert!(e.to_string().contains("missing.jpg"));
    }
}
