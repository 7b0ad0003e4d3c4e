//! Turning dense network outputs into sparse keypoints: softmax over cell logits with the
//! dustbin dropped, 8x8 pixel (un)shuffle, non-maximum suppression (XFeat's single pass and
//! ALIKE's iterated `simple_nms`), thresholding, top-k, and sampling dense maps at keypoints
//! with PyTorch `grid_sample` conventions (nearest, bilinear, bicubic; zero padding).

use rayon::prelude::*;

use crate::gemm_conv::FeatureMap;

/// Space-to-depth: C x H x W -> (C*s*s) x H/s x W/s, channel `c*s*s + dy*s + dx` (the layout of
/// XFeat's `_unfold2d`).
pub fn pixel_unshuffle(x: &FeatureMap, s: usize) -> FeatureMap {
    let (ho, wo) = (x.h / s, x.w / s);
    let mut out = FeatureMap::zeros(x.c * s * s, ho, wo);
    out.data
        .par_chunks_mut(ho * wo)
        .enumerate()
        .for_each(|(oc, dst)| {
            let (c, r) = (oc / (s * s), oc % (s * s));
            let (dy, dx) = (r / s, r % s);
            let plane = x.plane(c);
            for oy in 0..ho {
                let src = &plane[(oy * s + dy) * x.w..];
                for ox in 0..wo {
                    dst[oy * wo + ox] = src[ox * s + dx];
                }
            }
        });
    out
}

/// Keypoint probability at full resolution (H x W, row-major) from 65 x h x w logits: softmax
/// over the 65 channels, dustbin dropped, each cell's 64 values spread over its 8x8 block.
pub fn heatmap_from_logits(logits: &FeatureMap) -> Vec<f32> {
    assert_eq!(logits.c, 65, "keypoint logits need 65 channels");
    let (h, w) = (logits.h, logits.w);
    let (big_h, big_w) = (h * 8, w * 8);
    let mut out = vec![0.0f32; big_h * big_w];
    let n = h * w;
    out.par_chunks_mut(8 * big_w)
        .enumerate()
        .for_each(|(cy, rows)| {
            let mut p = [0.0f32; 65];
            for cx in 0..w {
                let idx = cy * w + cx;
                let mut m = f32::NEG_INFINITY;
                for (k, v) in p.iter_mut().enumerate() {
                    *v = logits.data[k * n + idx];
                    m = m.max(*v);
                }
                let mut sum = 0.0;
                for v in p.iter_mut() {
                    *v = (*v - m).exp();
                    sum += *v;
                }
                let inv = 1.0 / sum;
                for dy in 0..8 {
                    for dx in 0..8 {
                        rows[dy * big_w + cx * 8 + dx] = p[dy * 8 + dx] * inv;
                    }
                }
            }
        });
    out
}

/// Keypoint probability at full resolution (H x W, row-major) from logits stored pixel-major:
/// cell `(cx, cy)` of the `h x w` grid has its 65 logits at
/// `logits[offset(cx, cy)..][..65]` (the layout of a bordered HWC map). Same result as
/// [`heatmap_from_logits`] without a channel-major copy of the logits.
pub fn heatmap_from_pixel_logits(
    logits: &[f32],
    h: usize,
    w: usize,
    offset: impl Fn(usize, usize) -> usize + Sync,
    mut out: Vec<f32>,
) -> Vec<f32> {
    let big_w = w * 8;
    out.clear();
    out.resize(h * 8 * big_w, 0.0);
    out.par_chunks_mut(8 * big_w)
        .enumerate()
        .for_each(|(cy, rows)| {
            let mut p = [0.0f32; 65];
            for cx in 0..w {
                let l = &logits[offset(cx, cy)..][..65];
                let m = l.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0;
                for (v, &x) in p.iter_mut().zip(l) {
                    *v = (x - m).exp();
                    sum += *v;
                }
                let inv = 1.0 / sum;
                for dy in 0..8 {
                    let dst = &mut rows[dy * big_w + cx * 8..][..8];
                    for (d, &v) in dst.iter_mut().zip(&p[dy * 8..dy * 8 + 8]) {
                        *d = v * inv;
                    }
                }
            }
        });
    out
}

/// Max over a (2r+1)^2 window, ignoring pixels outside (PyTorch max-pool padding).
fn max_filter(map: &[f32], h: usize, w: usize, r: usize) -> Vec<f32> {
    // Separable: rows then columns.
    let mut tmp = vec![0.0f32; h * w];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, dst)| {
        let row = &map[y * w..(y + 1) * w];
        for (x, d) in dst.iter_mut().enumerate() {
            let (a, b) = (x.saturating_sub(r), (x + r).min(w - 1));
            *d = row[a..=b].iter().copied().fold(f32::NEG_INFINITY, f32::max);
        }
    });
    let mut out = vec![0.0f32; h * w];
    out.par_chunks_mut(w).enumerate().for_each(|(y, dst)| {
        let (a, b) = (y.saturating_sub(r), (y + r).min(h - 1));
        dst.copy_from_slice(&tmp[a * w..(a + 1) * w]);
        for yy in a + 1..=b {
            for (d, &v) in dst.iter_mut().zip(&tmp[yy * w..(yy + 1) * w]) {
                *d = d.max(v);
            }
        }
    });
    out
}

/// XFeat's NMS: pixels equal to the max of their (2r+1)^2 window (clipped to the map) and
/// above `threshold`, in row-major order, as integer `(x, y)`.
///
/// Only pixels above the threshold can survive, and after XFeat's per-cell softmax they are
/// few, so each one's window is checked directly instead of max-filtering the whole map: a
/// pixel equals its window's max exactly when no pixel of the window is larger.
pub fn nms_positions(map: &[f32], h: usize, w: usize, r: usize, threshold: f32) -> Vec<[u32; 2]> {
    assert_eq!(map.len(), h * w, "nms map size");
    let rows: Vec<Vec<[u32; 2]>> = (0..h)
        .into_par_iter()
        .map(|y| {
            let row = &map[y * w..(y + 1) * w];
            let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
            let mut out = Vec::new();
            for (x, &v) in row.iter().enumerate() {
                // NaN is dropped, as the max-filter comparison did.
                if v.partial_cmp(&threshold) != Some(std::cmp::Ordering::Greater) {
                    continue;
                }
                let (x0, x1) = (x.saturating_sub(r), (x + r).min(w - 1));
                let is_max = (y0..=y1).all(|yy| {
                    map[yy * w + x0..=yy * w + x1]
                        .iter()
                        .all(|&u| u.partial_cmp(&v) != Some(std::cmp::Ordering::Greater))
                });
                if is_max {
                    out.push([x as u32, y as u32]);
                }
            }
            out
        })
        .collect();
    rows.concat()
}

/// ALIKE's `simple_nms`: keeps window maxima, then twice re-admits maxima of what the kept
/// points do not suppress. Returns the map with non-maxima set to 0.
pub fn simple_nms(scores: &[f32], h: usize, w: usize, r: usize) -> Vec<f32> {
    let mut max_mask: Vec<bool> = scores
        .iter()
        .zip(&max_filter(scores, h, w, r))
        .map(|(a, b)| a == b)
        .collect();
    for _ in 0..2 {
        let mask_f: Vec<f32> = max_mask.iter().map(|&m| m as u8 as f32).collect();
        let supp: Vec<bool> = max_filter(&mask_f, h, w, r)
            .iter()
            .map(|&v| v > 0.0)
            .collect();
        let supp_scores: Vec<f32> = scores
            .iter()
            .zip(&supp)
            .map(|(&s, &m)| if m { 0.0 } else { s })
            .collect();
        let supp_max = max_filter(&supp_scores, h, w, r);
        for i in 0..scores.len() {
            let new_max = supp_scores[i] == supp_max[i];
            max_mask[i] |= new_max && !supp[i];
        }
    }
    scores
        .iter()
        .zip(&max_mask)
        .map(|(&s, &m)| if m { s } else { 0.0 })
        .collect()
}

/// Indices of the `k` largest scores, best first (all when `k` is 0 or exceeds the count).
/// Ties keep the earlier index first, so the order is deterministic.
pub fn top_k(scores: &[f32], k: usize) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    let k = if k == 0 {
        scores.len()
    } else {
        k.min(scores.len())
    };
    let cmp = |a: &usize, b: &usize| scores[*b].total_cmp(&scores[*a]).then(a.cmp(b));
    if k < idx.len() && k > 0 {
        idx.select_nth_unstable_by(k - 1, cmp);
        idx.truncate(k);
    }
    idx.sort_by(cmp);
    idx
}

/// How sampling coordinates map onto a dense map, following `grid_sample`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interp {
    Nearest,
    Bilinear,
    Bicubic,
}

/// A dense map stored pixel-major (H x W x C) so that sampling reads contiguous channels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DenseMap {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl DenseMap {
    pub fn from_chw(x: &FeatureMap) -> Self {
        let n = x.h * x.w;
        let mut data = vec![0.0f32; n * x.c];
        data.par_chunks_mut(x.c).enumerate().for_each(|(p, dst)| {
            for (c, d) in dst.iter_mut().enumerate() {
                *d = x.data[c * n + p];
            }
        });
        Self {
            c: x.c,
            h: x.h,
            w: x.w,
            data,
        }
    }

    pub fn pixel(&self, x: usize, y: usize) -> &[f32] {
        let i = (y * self.w + x) * self.c;
        &self.data[i..i + self.c]
    }

    /// Adds `weight * value(x, y)` into `acc`; pixels outside contribute zero.
    #[inline]
    fn accumulate(&self, x: isize, y: isize, weight: f32, acc: &mut [f32]) {
        if x < 0 || y < 0 || x >= self.w as isize || y >= self.h as isize || weight == 0.0 {
            return;
        }
        for (a, &v) in acc.iter_mut().zip(self.pixel(x as usize, y as usize)) {
            *a += weight * v;
        }
    }

    /// Samples at map pixel coordinates `(u, v)` (pixel centres at integers) into `out`.
    pub fn sample(&self, u: f32, v: f32, interp: Interp, out: &mut [f32]) {
        out.fill(0.0);
        match interp {
            Interp::Nearest => {
                let (x, y) = (u.round_ties_even() as isize, v.round_ties_even() as isize);
                self.accumulate(x, y, 1.0, out);
            }
            Interp::Bilinear => {
                for (x, y, w) in bilinear_taps(u, v) {
                    self.accumulate(x, y, w, out);
                }
            }
            Interp::Bicubic => {
                let (x0, y0) = (u.floor(), v.floor());
                let wx = cubic_weights(u - x0);
                let wy = cubic_weights(v - y0);
                let (x0, y0) = (x0 as isize, y0 as isize);
                for (j, wyj) in wy.iter().enumerate() {
                    for (i, wxi) in wx.iter().enumerate() {
                        self.accumulate(x0 - 1 + i as isize, y0 - 1 + j as isize, wxi * wyj, out);
                    }
                }
            }
        }
    }
}

/// The four pixels bilinear sampling at `(u, v)` reads (pixel centres at integers) with their
/// weights, in the order the sums take them (maps of other element types sample alike).
pub fn bilinear_taps(u: f32, v: f32) -> [(isize, isize, f32); 4] {
    let (x0, y0) = (u.floor(), v.floor());
    let (fx, fy) = (u - x0, v - y0);
    let (x0, y0) = (x0 as isize, y0 as isize);
    [
        (x0, y0, (1.0 - fx) * (1.0 - fy)),
        (x0 + 1, y0, fx * (1.0 - fy)),
        (x0, y0 + 1, (1.0 - fx) * fy),
        (x0 + 1, y0 + 1, fx * fy),
    ]
}

/// Keys' cubic convolution weights with A = -0.75 (PyTorch's bicubic) for taps -1, 0, 1, 2.
fn cubic_weights(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Converts an image-pixel coordinate on a `size`-pixel axis to the coordinate on a map with
/// `map_size` pixels, as `grid_sample` sees a grid normalised by `2 x / (size - 1) - 1`.
pub fn grid_coord(x: f32, size: usize, map_size: usize, align_corners: bool) -> f32 {
    let g = 2.0 * x / (size as f32 - 1.0) - 1.0;
    if align_corners {
        (g + 1.0) / 2.0 * (map_size as f32 - 1.0)
    } else {
        ((g + 1.0) * map_size as f32 - 1.0) / 2.0
    }
}

/// L2-normalises each `dim`-long row in place (zero rows stay zero).
pub fn l2_normalize_rows(data: &mut [f32], dim: usize) {
    data.par_chunks_mut(dim).for_each(|row| {
        let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        // F.normalize's eps: rows with a tiny norm are divided by 1e-12 instead.
        let inv = 1.0 / n.max(1e-12);
        row.iter_mut().for_each(|v| *v *= inv);
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unshuffle_then_heatmap_round_trip() {
        // Logits with one dominant cell per block land on that pixel after the shuffle.
        let (h, w) = (2, 3);
        let mut logits = FeatureMap::zeros(65, h, w);
        for cy in 0..h {
            for cx in 0..w {
                let k = (cy * 3 + cx * 5) % 64;
                logits.data[k * h * w + cy * w + cx] = 20.0;
            }
        }
        let hm = heatmap_from_logits(&logits);
        for cy in 0..h {
            for cx in 0..w {
                let k = (cy * 3 + cx * 5) % 64;
                let (y, x) = (cy * 8 + k / 8, cx * 8 + k % 8);
                assert!(hm[y * w * 8 + x] > 0.99);
            }
        }
        // Unshuffle maps pixel (y, x) to channel (y%8)*8 + x%8 of cell (y/8, x/8).
        let img = FeatureMap::from_vec(1, 16, 24, (0..16 * 24).map(|v| v as f32).collect());
        let u = pixel_unshuffle(&img, 8);
        assert_eq!((u.c, u.h, u.w), (64, 2, 3));
        let (y, x) = (13, 19);
        let ch = (y % 8) * 8 + x % 8;
        assert_eq!(u.data[ch * 6 + (y / 8) * 3 + x / 8], (y * 24 + x) as f32);
    }

    #[test]
    fn nms_keeps_strict_maxima_above_threshold() {
        let (h, w) = (7, 9);
        let mut m = vec![0.01f32; h * w];
        m[3 * w + 3] = 0.5;
        m[3 * w + 4] = 0.4; // suppressed by its neighbour
        m[3 * w + 8] = 0.3; // 4 px away: kept
        m[0] = 0.04; // below threshold
        let p = nms_positions(&m, h, w, 2, 0.05);
        assert_eq!(p, vec![[3, 3], [8, 3]]);
        let s = simple_nms(&m, h, w, 2);
        assert_eq!(s[3 * w + 3], 0.5);
        assert_eq!(s[3 * w + 4], 0.0);
        assert_eq!(s[3 * w + 8], 0.3);
    }

    #[test]
    fn sparse_nms_equals_max_filter_nms() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for &(h, w, r) in &[(17, 23, 2), (8, 8, 1), (5, 40, 3)] {
            // Quantised values make ties (plateaus), which must survive as in the max filter.
            let m: Vec<f32> = (0..h * w)
                .map(|_| (rng.gen_range(0..12) as f32) * 0.01)
                .collect();
            let local_max = max_filter(&m, h, w, r);
            let expect: Vec<[u32; 2]> = (0..h * w)
                .filter(|&i| m[i] == local_max[i] && m[i] > 0.05)
                .map(|i| [(i % w) as u32, (i / w) as u32])
                .collect();
            assert_eq!(nms_positions(&m, h, w, r, 0.05), expect);
        }
    }

    #[test]
    fn pixel_major_heatmap_equals_channel_major() {
        let (h, w) = (3, 4);
        let chw = FeatureMap::from_vec(
            65,
            h,
            w,
            (0..65 * h * w)
                .map(|i| ((i * 7919) % 61) as f32 * 0.3)
                .collect(),
        );
        // Pixel-major with 72 channels of storage per cell.
        let mut hwc = vec![0.0f32; h * w * 72];
        for c in 0..65 {
            for p in 0..h * w {
                hwc[p * 72 + c] = chw.data[c * h * w + p];
            }
        }
        let a = heatmap_from_logits(&chw);
        let b = heatmap_from_pixel_logits(&hwc, h, w, |x, y| (y * w + x) * 72, vec![1.0; 3]);
        assert_eq!(a.len(), b.len());
        assert!(a.iter().zip(&b).all(|(a, b)| (a - b).abs() < 1e-7));
    }

    #[test]
    fn top_k_orders_and_truncates() {
        let s = [0.1, 0.9, 0.5, 0.9, 0.2];
        assert_eq!(top_k(&s, 3), vec![1, 3, 2]);
        assert_eq!(top_k(&s, 0), vec![1, 3, 2, 4, 0]);
    }

    #[test]
    fn interpolation_reproduces_linear_ramps() {
        // Bilinear and bicubic (Keys, A=-0.75) are exact on linear functions away from borders.
        let (h, w) = (6, 7);
        let x = FeatureMap::from_vec(
            1,
            h,
            w,
            (0..h * w)
                .map(|i| (i % w) as f32 * 2.0 + (i / w) as f32)
                .collect(),
        );
        let d = DenseMap::from_chw(&x);
        let mut out = [0.0f32];
        d.sample(2.3, 2.6, Interp::Bilinear, &mut out);
        assert!((out[0] - (2.3 * 2.0 + 2.6)).abs() < 1e-5, "{}", out[0]);
        // Bicubic (A = -0.75, not linear-exact) interpolates the nodes and keeps constants.
        d.sample(3.0, 2.0, Interp::Bicubic, &mut out);
        assert!((out[0] - 8.0).abs() < 1e-5, "{}", out[0]);
        let ones = DenseMap::from_chw(&FeatureMap::from_vec(1, h, w, vec![1.0; h * w]));
        ones.sample(2.3, 2.6, Interp::Bicubic, &mut out);
        assert!((out[0] - 1.0).abs() < 1e-5, "{}", out[0]);
        // Against a hand evaluation of the 1D kernel at t = 0.3 along x.
        let wx = cubic_weights(0.3);
        let expect: f32 = (0..4).map(|i| wx[i] * ((1 + i) as f32 * 2.0 + 2.0)).sum();
        d.sample(2.3, 2.0, Interp::Bicubic, &mut out);
        assert!((out[0] - expect).abs() < 1e-5);
        assert!((wx[1] - 0.83125).abs() < 1e-4, "{wx:?}");
        d.sample(2.5, 1.4, Interp::Nearest, &mut out);
        assert_eq!(out[0], 2.0 * 2.0 + 1.0);
        // Zero padding: half a pixel outside the corner, bilinear halves the value squared.
        d.sample(-0.5, -0.5, Interp::Bilinear, &mut out);
        assert!((out[0] - 0.0).abs() < 1e-6);
        assert!((cubic_weights(0.3).iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn grid_coordinates_follow_pytorch() {
        // align_corners=false with the (size - 1) normalisation XFeat uses.
        assert!((grid_coord(0.0, 640, 80, false) + 0.5).abs() < 1e-6);
        assert!((grid_coord(639.0, 640, 80, false) - 79.5).abs() < 1e-4);
        assert!((grid_coord(639.0, 640, 640, true) - 639.0).abs() < 1e-3);
    }
}
