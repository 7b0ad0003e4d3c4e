//! Resizing an RGB image with a triangle (tent) filter: the query's input to the context
//! network at `localize.context_scale` of its resolution.
//!
//! The values are exactly those of `image::imageops::resize(.., FilterType::Triangle)` (the
//! tests compare every byte): the same taps and normalised weights, a vertical pass into f32
//! and a horizontal one rounded to u8, each sum taken in the same order. Written here because
//! that function reads every tap of every channel through the generic pixel interface,
//! carries an alpha channel for RGB and holds the vertical pass as a whole f32 image: 4.8 % of
//! a warm query's CPU under `perf` (about 6 ms), against 1.7 % here. Here the vertical pass of
//! one output row runs along contiguous source rows (vectorised) into one f32 row, which the
//! horizontal pass reads while it is in cache, and only three channels are carried.

use image::RgbImage;

/// The taps of one output sample along one axis: the first source index and the weights.
struct Taps {
    first: usize,
    weights: Vec<f32>,
}

/// The taps of every output sample when `src` samples become `dst`, computed as the `image`
/// crate computes them (support 1 scaled by the ratio when shrinking, weights normalised).
fn axis_taps(src: u32, dst: u32) -> Vec<Taps> {
    let ratio = src as f32 / dst as f32;
    let sratio = if ratio < 1.0 { 1.0 } else { ratio };
    let support = sratio;
    (0..dst)
        .map(|o| {
            let centre = (o as f32 + 0.5) * ratio;
            let left = ((centre - support).floor() as i64).clamp(0, src as i64 - 1);
            let right = ((centre + support).ceil() as i64).clamp(left + 1, src as i64);
            let centre = centre - 0.5;
            let mut weights: Vec<f32> = (left..right)
                .map(|i| {
                    let x = ((i as f32 - centre) / sratio).abs();
                    if x < 1.0 {
                        1.0 - x
                    } else {
                        0.0
                    }
                })
                .collect();
            let sum: f32 = weights.iter().sum();
            for w in weights.iter_mut() {
                *w /= sum;
            }
            Taps {
                first: left as usize,
                weights,
            }
        })
        .collect()
}

/// `image` resized to `width x height` with the triangle filter (an empty or same-size
/// request returns a copy, as `image::imageops::resize` does).
pub fn resize_triangle(image: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (sw, sh) = image.dimensions();
    if sw == 0 || sh == 0 || (width, height) == (sw, sh) || width == 0 || height == 0 {
        return image::imageops::resize(
            image,
            width,
            height,
            image::imageops::FilterType::Triangle,
        );
    }
    let src = image.as_raw();
    let row_len = sw as usize * 3;
    let across = axis_taps(sw, width);
    let mut out = vec![0u8; height as usize * width as usize * 3];
    // One output row at a time: its vertical pass into one f32 row (in cache, not a
    // megabyte-sized intermediate image), then the horizontal pass rounded to bytes.
    let mut tall = vec![0f32; row_len];
    for (orow, taps) in out
        .chunks_exact_mut(width as usize * 3)
        .zip(axis_taps(sh, height))
    {
        tall.fill(0.0);
        for (t, &w) in taps.weights.iter().enumerate() {
            let row = &src[(taps.first + t) * row_len..][..row_len];
            for (acc, &p) in tall.iter_mut().zip(row) {
                *acc += p as f32 * w;
            }
        }
        for (px, taps) in orow.chunks_exact_mut(3).zip(&across) {
            let mut acc = [0f32; 3];
            for (t, &w) in taps.weights.iter().enumerate() {
                let p = &tall[(taps.first + t) * 3..][..3];
                for c in 0..3 {
                    acc[c] += p[c] * w;
                }
            }
            for c in 0..3 {
                px[c] = acc[c].clamp(0.0, 255.0).round() as u8;
            }
        }
    }
    RgbImage::from_raw(width, height, out).expect("the buffer has width x height pixels")
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn reference(image: &RgbImage, w: u32, h: u32) -> RgbImage {
        image::imageops::resize(image, w, h, image::imageops::FilterType::Triangle)
    }

    #[test]
    fn every_byte_matches_the_image_crate_on_random_images() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let sizes = [
            ((64, 48), (32, 24)),
            ((37, 29), (12, 20)),
            ((10, 7), (23, 15)),
            ((1, 5), (3, 2)),
            ((641, 481), (320, 240)),
            ((50, 40), (50, 13)),
        ];
        for ((sw, sh), (w, h)) in sizes {
            let raw: Vec<u8> = (0..sw * sh * 3).map(|_| rng.gen()).collect();
            let img = RgbImage::from_raw(sw, sh, raw).unwrap();
            assert_eq!(
                resize_triangle(&img, w, h),
                reference(&img, w, h),
                "{sw}x{sh} -> {w}x{h}"
            );
        }
    }

    #[test]
    fn every_byte_matches_the_image_crate_on_a_real_frame() {
        let rel = "data/7scenes-redkitchen/frame-000000.color.jpg";
        let Some(path) = neuraloc_data::shared::require_shared(rel) else {
            return;
        };
        let img = image::open(&path).expect("redkitchen frame 0").to_rgb8();
        for (w, h) in [(320, 240), (160, 120), (480, 360), (213, 160)] {
            assert_eq!(
                resize_triangle(&img, w, h),
                reference(&img, w, h),
                "{w}x{h}"
            );
        }
    }
}
