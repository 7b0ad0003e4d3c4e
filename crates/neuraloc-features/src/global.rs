//! Global image descriptors for retrieval, without NetVLAD weights (none exist here):
//!
//! - [`gem`]: generalised-mean pooling of the DeepLab context map (the features are ReLU
//!   outputs, so non-negative), `g_c = (mean_p x_pc^p)^(1/p)`, L2-normalised. p = 3 sits between
//!   average (p = 1) and max pooling (p -> inf), the usual choice for GeM.
//! - [`Vlad`]: VLAD over local descriptors (e.g. XFeat's 64-d) with a codebook learnt by seeded
//!   k-means (k-means++ seeding, Lloyd iterations) on the mapping frames' descriptors:
//!   residuals to the nearest centre summed per centre, each block L2-normalised
//!   (intra-normalisation), signed square root, then the whole vector L2-normalised.
//!
//! Every descriptor is L2-normalised, so similarity is a dot product.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::conv::Hwc;
use crate::matmul::matmul_transposed;

/// The GeM exponent of the keyframes' and the queries' global descriptors (see the module doc).
pub const GEM_P: f32 = 3.0;

/// Why a global descriptor cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GlobalError {
    #[error("descriptor buffer of {len} values is not a multiple of the dimension {dim}")]
    Ragged { len: usize, dim: usize },
    #[error("k-means needs at least {k} descriptors, got {n}")]
    TooFewDescriptors { n: usize, k: usize },
    #[error("bad parameter: {0}")]
    Parameter(String),
    #[error("descriptors contain NaN or infinite values")]
    NonFinite,
    #[error("codebook has dimension {codebook}, descriptors have {found}")]
    Dimension { codebook: usize, found: usize },
}

/// L2-normalises in place; a zero vector stays zero.
pub fn l2_normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

/// Dot product (the cosine of two normalised descriptors).
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    lane_sum(a, b, |x, y| x * y)
}

/// GeM pooling of a feature map over all cells (negative values are clamped to zero first).
pub fn gem(map: &Hwc, p: f32) -> Result<Vec<f32>, GlobalError> {
    if !(p.is_finite() && p >= 1.0) {
        return Err(GlobalError::Parameter(format!(
            "GeM exponent {p} must be >= 1"
        )));
    }
    let c = map.channels;
    let n = map.height * map.width;
    if n == 0 || c == 0 {
        return Err(GlobalError::Parameter("empty feature map".into()));
    }
    let mut acc = vec![0.0f64; c];
    for px in map.data.chunks_exact(c) {
        for (a, &x) in acc.iter_mut().zip(px) {
            if !x.is_finite() {
                return Err(GlobalError::NonFinite);
            }
            *a += (x.max(0.0) as f64).powf(p as f64);
        }
    }
    let mut g: Vec<f32> = acc
        .iter()
        .map(|a| (a / n as f64).powf(1.0 / p as f64) as f32)
        .collect();
    l2_normalise(&mut g);
    Ok(g)
}

/// A VLAD codebook.
#[derive(Debug, Clone, PartialEq)]
pub struct Vlad {
    /// `k` centres of dimension `dim`, row-major.
    centres: Vec<f32>,
    k: usize,
    dim: usize,
}

/// k-means settings.
#[derive(Debug, Clone, Copy)]
pub struct KMeansOptions {
    pub k: usize,
    pub iterations: usize,
    /// At most this many descriptors (a seeded random subset) are used for training.
    pub max_samples: usize,
    pub seed: u64,
}

impl Default for KMeansOptions {
    fn default() -> Self {
        Self {
            k: 64,
            iterations: 20,
            max_samples: 100_000,
            seed: 0,
        }
    }
}

impl Vlad {
    /// Learns the codebook from descriptors (`n x dim`, row-major).
    pub fn train(
        descriptors: &[f32],
        dim: usize,
        opts: KMeansOptions,
    ) -> Result<Self, GlobalError> {
        check_descriptors(descriptors, dim)?;
        if opts.k == 0 {
            return Err(GlobalError::Parameter("k must be positive".into()));
        }
        let n = descriptors.len() / dim;
        if n < opts.k {
            return Err(GlobalError::TooFewDescriptors { n, k: opts.k });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        // A seeded subset keeps training time bounded.
        let data: Vec<f32> = if n > opts.max_samples.max(opts.k) {
            let m = opts.max_samples.max(opts.k);
            let idx = rand::seq::index::sample(&mut rng, n, m);
            idx.iter()
                .flat_map(|i| descriptors[i * dim..(i + 1) * dim].iter().copied())
                .collect()
        } else {
            descriptors.to_vec()
        };
        let n = data.len() / dim;
        let k = opts.k;

        // k-means++ seeding.
        let mut centres = Vec::with_capacity(k * dim);
        let first = rng.gen_range(0..n);
        centres.extend_from_slice(&data[first * dim..(first + 1) * dim]);
        let mut d2: Vec<f32> = (0..n)
            .map(|i| sq_dist(&data[i * dim..(i + 1) * dim], &centres[..dim]))
            .collect();
        while centres.len() < k * dim {
            let total: f64 = d2.iter().map(|&x| x as f64).sum();
            let pick = if total > 0.0 {
                let mut t = rng.gen::<f64>() * total;
                let mut pick = n - 1;
                for (i, &x) in d2.iter().enumerate() {
                    t -= x as f64;
                    if t <= 0.0 {
                        pick = i;
                        break;
                    }
                }
                pick
            } else {
                rng.gen_range(0..n)
            };
            let c = data[pick * dim..(pick + 1) * dim].to_vec();
            d2.par_iter_mut().enumerate().for_each(|(i, d)| {
                *d = d.min(sq_dist(&data[i * dim..(i + 1) * dim], &c));
            });
            centres.extend_from_slice(&c);
        }

        // Lloyd iterations; an emptied cluster takes the point farthest from its centre.
        let mut assign = vec![0usize; n];
        for _ in 0..opts.iterations {
            let dists = nearest_centres(&centres, k, dim, &data);
            let mut changed = 0usize;
            for (a, &(c, _)) in assign.iter_mut().zip(&dists) {
                changed += (*a != c) as usize;
                *a = c;
            }
            let mut sums = vec![0.0f64; k * dim];
            let mut counts = vec![0usize; k];
            for (i, &(c, _)) in dists.iter().enumerate() {
                counts[c] += 1;
                for (s, &x) in sums[c * dim..(c + 1) * dim]
                    .iter_mut()
                    .zip(&data[i * dim..(i + 1) * dim])
                {
                    *s += x as f64;
                }
            }
            let mut far: Vec<usize> = (0..n).collect();
            far.sort_by(|&a, &b| dists[b].1.total_cmp(&dists[a].1));
            let mut far = far.into_iter();
            for c in 0..k {
                let centre = &mut centres[c * dim..(c + 1) * dim];
                if counts[c] == 0 {
                    if let Some(p) = far.next() {
                        centre.copy_from_slice(&data[p * dim..(p + 1) * dim]);
                    }
                } else {
                    for (x, s) in centre.iter_mut().zip(&sums[c * dim..(c + 1) * dim]) {
                        *x = (s / counts[c] as f64) as f32;
                    }
                }
            }
            if changed == 0 {
                break;
            }
        }
        Ok(Self { centres, k, dim })
    }

    /// From a stored codebook (`k x dim`, row-major).
    pub fn from_centres(centres: Vec<f32>, dim: usize) -> Result<Self, GlobalError> {
        check_descriptors(&centres, dim)?;
        let k = centres.len() / dim;
        if k == 0 {
            return Err(GlobalError::Parameter("empty codebook".into()));
        }
        Ok(Self { centres, k, dim })
    }

    pub fn centres(&self) -> &[f32] {
        &self.centres
    }

    pub fn k(&self) -> usize {
        self.k
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Descriptor length (`k * dim`).
    pub fn output_dim(&self) -> usize {
        self.k * self.dim
    }

    /// The VLAD vector of one image's local descriptors (`n x dim`); all zero when `n = 0`.
    pub fn encode(&self, descriptors: &[f32]) -> Result<Vec<f32>, GlobalError> {
        if !descriptors.len().is_multiple_of(self.dim) {
            return Err(GlobalError::Dimension {
                codebook: self.dim,
                found: descriptors.len(),
            });
        }
        check_descriptors(descriptors, self.dim)?;
        let (k, dim) = (self.k, self.dim);
        // The nearest centre of every descriptor (n x k distances, nearly all the cost); the
        // residuals are then summed in the descriptors' order.
        let assigned = nearest_centres(&self.centres, k, dim, descriptors);
        let mut v = vec![0.0f32; k * dim];
        for (x, &(c, _)) in descriptors.chunks_exact(dim).zip(&assigned) {
            let centre = &self.centres[c * dim..(c + 1) * dim];
            for ((o, &xi), &ci) in v[c * dim..(c + 1) * dim].iter_mut().zip(x).zip(centre) {
                *o += xi - ci;
            }
        }
        for block in v.chunks_exact_mut(dim) {
            l2_normalise(block);
        }
        for x in v.iter_mut() {
            *x = x.signum() * x.abs().sqrt();
        }
        l2_normalise(&mut v);
        Ok(v)
    }
}

/// A descriptor buffer must be whole rows of `dim` values, all finite.
fn check_descriptors(data: &[f32], dim: usize) -> Result<(), GlobalError> {
    if dim == 0 || !data.len().is_multiple_of(dim) {
        return Err(GlobalError::Ragged {
            len: data.len(),
            dim,
        });
    }
    if data.iter().any(|x| !x.is_finite()) {
        return Err(GlobalError::NonFinite);
    }
    Ok(())
}

/// The squared distance of two rows.
#[inline]
fn sq_dist(a: &[f32], b: &[f32]) -> f32 {
    lane_sum(a, b, |x, y| (x - y) * (x - y))
}

/// The sum of `term` over two rows' pairs of values, in eight independent partial sums: a
/// single running sum is a chain of dependent additions the compiler may not reorder, eight
/// fill a vector register.
#[inline(always)]
fn lane_sum(a: &[f32], b: &[f32], term: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += term(x[l], y[l]);
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += term(*x, *y);
    }
    s
}

/// Rows of `data` whose distances to the centres one matrix product gives (a 1,024 x 64
/// block of them is 256 KiB, within a core's L2).
const NEAREST_BLOCK_ROWS: usize = 1024;

/// The nearest of the `k` centres (`k x dim`, row-major) to each row of `data` (`n x dim`),
/// with its squared distance. The distances are `|x|^2 + |c|^2 - 2 x.c`, the dot products of a
/// block of rows with every centre from one matrix product (`matmul_transposed`, on the rayon
/// threads): a query's VLAD (2,048 x 64 distances of 64-d rows) took about 1 ms on 2 cores as
/// one distance at a time, each a sum over the row. A tie goes to the first centre.
fn nearest_centres(centres: &[f32], k: usize, dim: usize, data: &[f32]) -> Vec<(usize, f32)> {
    let centre_sq: Vec<f32> = centres.chunks_exact(dim).map(|c| dot(c, c)).collect();
    let mut out = Vec::with_capacity(data.len() / dim.max(1));
    let mut dots = Vec::new();
    for block in data.chunks(NEAREST_BLOCK_ROWS * dim) {
        let rows = block.len() / dim;
        dots.clear();
        dots.resize(rows * k, 0.0);
        matmul_transposed(&mut dots, block, centres, rows, dim, k);
        out.extend(
            block
                .chunks_exact(dim)
                .zip(dots.chunks_exact(k))
                .map(|(x, d)| {
                    let x_sq = dot(x, x);
                    let mut best = (0, f32::INFINITY);
                    for (c, (&dot, &c_sq)) in d.iter().zip(&centre_sq).enumerate() {
                        let dist = c_sq - 2.0 * dot;
                        if dist < best.1 {
                            best = (c, dist);
                        }
                    }
                    (best.0, (best.1 + x_sq).max(0.0))
                }),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs(seed: u64, per: usize) -> (Vec<f32>, Vec<[f32; 2]>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let centres = [[0.0f32, 0.0], [5.0, 5.0], [-5.0, 5.0], [5.0, -5.0]];
        let mut data = Vec::new();
        for c in &centres {
            for _ in 0..per {
                data.push(c[0] + rng.gen_range(-0.5..0.5));
                data.push(c[1] + rng.gen_range(-0.5..0.5));
            }
        }
        (data, centres.to_vec())
    }

    #[test]
    fn kmeans_finds_separated_clusters_and_is_seeded() {
        let (data, truth) = blobs(1, 50);
        let opts = KMeansOptions {
            k: 4,
            iterations: 30,
            max_samples: 1000,
            seed: 7,
        };
        let v = Vlad::train(&data, 2, opts).unwrap();
        for t in &truth {
            let (c, d) = nearest_centres(v.centres(), 4, 2, t)[0];
            assert!(d < 0.1, "centre {c} is {d} from {t:?}");
        }
        assert_eq!(v, Vlad::train(&data, 2, opts).unwrap());
        assert!(matches!(
            Vlad::train(&data[..6], 2, opts),
            Err(GlobalError::TooFewDescriptors { n: 3, k: 4 })
        ));
        assert!(Vlad::train(&data[..7], 2, opts).is_err());
    }

    #[test]
    fn nearest_centres_agree_with_the_distances_one_by_one() {
        // More rows than a block, a dimension that is not a multiple of the lanes.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (k, dim, n) = (13, 19, NEAREST_BLOCK_ROWS * 2 + 37);
        let centres: Vec<f32> = (0..k * dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let data: Vec<f32> = (0..n * dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let got = nearest_centres(&centres, k, dim, &data);
        assert_eq!(got.len(), n);
        for (x, &(c, d)) in data.chunks_exact(dim).zip(&got) {
            let dists: Vec<f32> = centres.chunks_exact(dim).map(|m| sq_dist(x, m)).collect();
            let best = dists.iter().copied().fold(f32::INFINITY, f32::min);
            // The chosen centre is the nearest, up to the rounding of the two formulas.
            assert!(dists[c] <= best + 1e-5, "{c}: {} against {best}", dists[c]);
            assert!((d - dists[c]).abs() < 1e-4, "{d} against {}", dists[c]);
        }
        assert!(nearest_centres(&centres, k, dim, &[]).is_empty());
    }

    #[test]
    fn vlad_is_normalised_and_separates_images() {
        let (data, _) = blobs(2, 50);
        let v = Vlad::train(
            &data,
            2,
            KMeansOptions {
                k: 4,
                ..Default::default()
            },
        )
        .unwrap();
        // Two "images" drawn from the same clusters agree more than one from other clusters.
        let a = v.encode(&data[..200]).unwrap();
        let b = v.encode(&data[20..220]).unwrap();
        let c = v.encode(&data[200..]).unwrap();
        assert!((dot(&a, &a) - 1.0).abs() < 1e-5);
        assert!(dot(&a, &b) > dot(&a, &c) + 0.2);
        assert!(v.encode(&[f32::NAN, 0.0]).is_err());
        assert!(v.encode(&[0.0; 3]).is_err());
        assert!(v.encode(&[]).unwrap().iter().all(|&x| x == 0.0));
    }

    #[test]
    fn gem_between_mean_and_max() {
        let map = Hwc::from_vec(1, 4, 2, vec![1.0, 0.0, 3.0, 0.0, 0.0, 2.0, 0.0, 2.0]).unwrap();
        let g1 = gem(&map, 1.0).unwrap();
        // p = 1 is the mean: (1, 1) before normalisation.
        assert!((g1[0] - g1[1]).abs() < 1e-6);
        // Larger p moves toward the max (3 vs 2): channel 0 wins.
        let g3 = gem(&map, 3.0).unwrap();
        assert!(g3[0] > g3[1]);
        assert!((dot(&g3, &g3) - 1.0).abs() < 1e-6);
        assert!(gem(&map, 0.5).is_err());
    }
}
