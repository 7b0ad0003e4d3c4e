//! The steps of XFeat's forward pass that are not convolutions, on bordered HWC maps
//! ([`BorderedMap`]): the instance-normalised grey input, its 4x4 average pool (the skip
//! branch), its 8x8 space-to-depth (the keypoint head's input) and the bilinear upsample-and-add
//! that fuses the three pyramid levels. Each is one pass over memory, threads over rows; the
//! producers write into a caller's (reused) buffer and overwrite every interior value.

use rayon::prelude::*;

use crate::conv::BorderedMap;
use crate::gemm_conv::source_taps;

const INSTANCE_NORM_EPS: f64 = 1e-5;

/// The grey image normalised to zero mean and unit (biased) variance, as PyTorch's
/// `InstanceNorm2d` without affine parameters, as a one-channel bordered map.
pub fn instance_norm(grey: &[f32], h: usize, w: usize, buf: Vec<f32>) -> BorderedMap {
    assert_eq!(grey.len(), h * w, "grey image size");
    let n = grey.len() as f64;
    // Sums in f64 per row, then over rows: exact enough for any image size.
    let mean = grey
        .par_chunks(w)
        .map(|r| r.iter().map(|&v| v as f64).sum::<f64>())
        .sum::<f64>()
        / n;
    let var = grey
        .par_chunks(w)
        .map(|r| r.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>())
        .sum::<f64>()
        / n;
    let inv = 1.0 / (var + INSTANCE_NORM_EPS).sqrt();
    let mut out = BorderedMap::with_buffer(h, w, 1, buf);
    let rows: Vec<&mut [f32]> = out.data.chunks_mut(w + 2).skip(1).take(h).collect();
    rows.into_par_iter().enumerate().for_each(|(y, row)| {
        for (d, &v) in row[1..=w].iter_mut().zip(&grey[y * w..(y + 1) * w]) {
            *d = ((v as f64 - mean) * inv) as f32;
        }
    });
    out
}

/// Non-overlapping `k x k` average pooling of a one-channel map (sizes divisible by `k`).
pub fn avg_pool(x: &BorderedMap, k: usize, buf: Vec<f32>) -> BorderedMap {
    assert!(
        x.c == 1 && x.h.is_multiple_of(k) && x.w.is_multiple_of(k),
        "avg_pool input"
    );
    let (ho, wo) = (x.h / k, x.w / k);
    let mut out = BorderedMap::with_buffer(ho, wo, 1, buf);
    let inv = 1.0 / (k * k) as f32;
    let rows: Vec<&mut [f32]> = out.data.chunks_mut(wo + 2).skip(1).take(ho).collect();
    rows.into_par_iter().enumerate().for_each(|(oy, row)| {
        for (ox, d) in row[1..=wo].iter_mut().enumerate() {
            let mut s = 0.0f32;
            for dy in 0..k {
                s += x.row(oy * k + dy)[ox * k..(ox + 1) * k].iter().sum::<f32>();
            }
            *d = s * inv;
        }
    });
    out
}

/// Space-to-depth of a one-channel map: `(h/s) x (w/s) x s*s`, channel `dy * s + dx` of cell
/// `(cx, cy)` is pixel `(cx*s + dx, cy*s + dy)` (the layout of XFeat's `_unfold2d`).
pub fn pixel_unshuffle(x: &BorderedMap, s: usize, buf: Vec<f32>) -> BorderedMap {
    assert!(
        x.c == 1 && x.h.is_multiple_of(s) && x.w.is_multiple_of(s),
        "pixel_unshuffle input"
    );
    let (ho, wo, c) = (x.h / s, x.w / s, s * s);
    let mut out = BorderedMap::with_buffer(ho, wo, c, buf);
    let rows: Vec<&mut [f32]> = out.data.chunks_mut((wo + 2) * c).skip(1).take(ho).collect();
    rows.into_par_iter().enumerate().for_each(|(cy, row)| {
        for dy in 0..s {
            let src = x.row(cy * s + dy);
            for cx in 0..wo {
                let d = &mut row[(cx + 1) * c + dy * s..][..s];
                d.copy_from_slice(&src[cx * s..(cx + 1) * s]);
            }
        }
    });
    out
}

/// `dst += bilinear(src)` resized to `dst`'s size with `align_corners = false` (PyTorch's
/// `F.interpolate(..., mode="bilinear")`), over all channels.
pub fn add_upsampled(dst: &mut BorderedMap, src: &BorderedMap) {
    assert_eq!(dst.c, src.c, "add_upsampled channels");
    let (h, w, c) = (dst.h, dst.w, dst.c);
    let ys = source_taps(src.h, h, false);
    let xs = source_taps(src.w, w, false);
    let rows: Vec<&mut [f32]> = dst.data.chunks_mut((w + 2) * c).skip(1).take(h).collect();
    rows.into_par_iter().enumerate().for_each(|(y, row)| {
        let (y0, y1, fy) = ys[y];
        let (r0, r1) = (src.row(y0), src.row(y1));
        for (x, &(x0, x1, fx)) in xs.iter().enumerate() {
            let d = &mut row[(x + 1) * c..(x + 2) * c];
            let (a, b) = (&r0[x0 * c..(x0 + 1) * c], &r0[x1 * c..(x1 + 1) * c]);
            let (e, f) = (&r1[x0 * c..(x0 + 1) * c], &r1[x1 * c..(x1 + 1) * c]);
            for ch in 0..c {
                let top = a[ch] + (b[ch] - a[ch]) * fx;
                let bot = e[ch] + (f[ch] - e[ch]) * fx;
                d[ch] += top + (bot - top) * fy;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gemm_conv::{avg_pool as chw_avg_pool, resize_bilinear, FeatureMap};

    fn ramp(c: usize, h: usize, w: usize) -> Vec<f32> {
        (0..c * h * w)
            .map(|i| ((i * 37) % 101) as f32 * 0.1 - 3.0)
            .collect()
    }

    #[test]
    fn ops_match_the_channel_major_versions() {
        let (h, w) = (16, 24);
        let g = ramp(1, h, w);
        let x = instance_norm(&g, h, w, vec![f32::NAN; 7]);
        let m: f32 = x.to_chw(1).iter().sum::<f32>() / (h * w) as f32;
        let v: f32 = x.to_chw(1).iter().map(|v| (v - m).powi(2)).sum::<f32>() / (h * w) as f32;
        assert!(m.abs() < 1e-5 && (v - 1.0).abs() < 1e-4, "{m} {v}");
        let chw = FeatureMap::from_vec(1, h, w, x.to_chw(1));
        let pooled = avg_pool(&x, 4, vec![f32::NAN; 2000]).to_chw(1);
        let expect = chw_avg_pool(&chw, 4).data;
        assert_eq!(pooled.len(), expect.len());
        assert!(pooled
            .iter()
            .zip(&expect)
            .all(|(a, b)| (a - b).abs() < 1e-6));
        let u = pixel_unshuffle(&x, 8, Vec::new());
        assert_eq!(
            u.to_chw(64),
            crate::keypoints::pixel_unshuffle(&chw, 8).data
        );
        // Upsampling 2x and 4x, as the fusion does, on three channels.
        for f in [2, 4] {
            let small = ramp(3, h / f, w / f);
            let base = ramp(3, h, w);
            let mut dst = BorderedMap::from_chw(3, h, w, &base, 3);
            add_upsampled(&mut dst, &BorderedMap::from_chw(3, h / f, w / f, &small, 3));
            let up = resize_bilinear(&FeatureMap::from_vec(3, h / f, w / f, small), h, w, false);
            let err = dst
                .to_chw(3)
                .iter()
                .zip(base.iter().zip(&up.data))
                .fold(0.0f32, |e, (d, (b, u))| e.max((d - (b + u)).abs()));
            assert!(err < 1e-5, "{err}");
        }
        // The border is still zero after every op.
        assert!(u.data[..(u.w + 2) * 64].iter().all(|&v| v == 0.0));
    }
}
