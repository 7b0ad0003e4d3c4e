//! Multi-resolution hash encoding (instant-ngp, Müller et al. 2022): `L` levels of feature
//! tables, 2 features per entry, trilinear interpolation of the 8 vertices of the cell around a
//! point, the per-level results concatenated into an `L x 2` feature vector.
//!
//! Written by hand rather than with an autograd framework: the forward is a gather and the
//! backward a scatter-add, neither of which a tensor library does without materialising the
//! `n x L x 8` indices (the repository README gives the measurements).
//!
//! Conventions, which a map reader must reproduce exactly:
//! - Cells are cubes (see [`LevelLayout`]): the coarsest level has `base_resolution` cells
//!   along the scene box's longest axis, the finest has cells of `finest_cell_size` metres,
//!   and the resolution grows geometrically in between.
//! - A level whose dense vertex grid fits in `2^T` entries is indexed densely (`x + y dx + z dx
//!   dy`), the others through the spatial hash `x ^ y·2654435761 ^ z·805459861 mod 2^T`.
//! - Points outside the bounds are clamped onto the box: they get the encoding of the nearest
//!   point of the box, and zero gradient along the clamped axes.
//! - Parameters are one flat `f32` vector, level after level, features interleaved per entry,
//!   so Adam and the map file see one contiguous slice.

mod kernels;
mod layout;
#[cfg(target_arch = "x86_64")]
mod simd;

pub use layout::{Aabb, LevelLayout, MAX_EXTENT_M};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Features stored per table entry (and produced per level).
pub const FEATURES_PER_LEVEL: usize = 2;

/// Errors of the hash encoding.
#[derive(Debug, thiserror::Error)]
pub enum HashGridError {
    #[error("bad scene bounds: {0}")]
    BadBounds(String),
    #[error("bad hash-grid configuration: {0}")]
    BadConfig(String),
    #[error("{what}: expected {expected} floats, got {got}")]
    WrongLength {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("point {index} has a non-finite coordinate")]
    NonFinitePoint { index: usize },
    #[error("hash-grid parameter {index} is not finite")]
    NonFiniteParam { index: usize },
}

/// Hyper-parameters of one encoding.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HashGridConfig {
    /// Number of levels `L` (the paper: 16).
    pub levels: usize,
    /// `T`: at most `2^T` entries per level.
    pub log2_table_size: u32,
    /// Cells along the longest axis of the bounds at the coarsest level.
    pub base_resolution: u32,
    /// Cell size of the finest level in metres (the paper: 2 cm).
    pub finest_cell_size: f32,
    /// Parameters start uniform in `[-init_range, init_range]`.
    pub init_range: f32,
}

impl Default for HashGridConfig {
    /// 16 levels, 2^16 entries, base 16, 2 cm, init 1e-4. With `T = 16` one grid stores at most
    /// `16 * 2^16 * 2` parameters (4 MiB in f16) and, in a room of a few metres, the coarse
    /// levels are dense and much smaller; use [`HashGridConfig::fit_to_budget`] to enforce a
    /// byte budget on any scene.
    fn default() -> Self {
        HashGridConfig {
            levels: 16,
            log2_table_size: 16,
            base_resolution: 16,
            finest_cell_size: 0.02,
            init_range: 1e-4,
        }
    }
}

impl HashGridConfig {
    /// The level layouts this configuration gives over `bounds`.
    pub fn layout(&self, bounds: &Aabb) -> Result<Vec<LevelLayout>, HashGridError> {
        layout::build_levels(
            bounds,
            self.levels,
            self.log2_table_size,
            self.base_resolution,
            self.finest_cell_size,
        )
    }

    /// Number of `f32` parameters of a grid with this configuration over `bounds`.
    pub fn num_params(&self, bounds: &Aabb) -> Result<usize, HashGridError> {
        Ok(self.layout(bounds)?.iter().map(|l| l.size).sum::<usize>() * FEATURES_PER_LEVEL)
    }

    /// This configuration with the largest `T <= self.log2_table_size` whose parameters, at
    /// `bytes_per_param` bytes each (2 for f16), fit in `max_bytes`. Errors when even `T = 1`
    /// does not fit.
    pub fn fit_to_budget(
        &self,
        bounds: &Aabb,
        max_bytes: usize,
        bytes_per_param: usize,
    ) -> Result<Self, HashGridError> {
        let mut cfg = self.clone();
        while cfg.log2_table_size >= 1 {
            if cfg.num_params(bounds)? * bytes_per_param <= max_bytes {
                return Ok(cfg);
            }
            cfg.log2_table_size -= 1;
        }
        Err(HashGridError::BadConfig(format!(
            "no table size fits {max_bytes} bytes with {} levels",
            self.levels
        )))
    }
}

/// One multi-resolution hash encoding with its parameters.
#[derive(Clone, Debug)]
pub struct HashGrid {
    config: HashGridConfig,
    bounds: Aabb,
    levels: Vec<LevelLayout>,
    params: Vec<f32>,
}

impl HashGrid {
    /// A grid over `bounds`, parameters uniform in `[-init_range, init_range]` from `seed`.
    pub fn new(config: HashGridConfig, bounds: Aabb, seed: u64) -> Result<Self, HashGridError> {
        if !(config.init_range.is_finite() && config.init_range >= 0.0) {
            return Err(HashGridError::BadConfig(format!(
                "init_range = {}",
                config.init_range
            )));
        }
        let levels = config.layout(&bounds)?;
        let n = levels.iter().map(|l| l.size).sum::<usize>() * FEATURES_PER_LEVEL;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let r = config.init_range;
        let params = (0..n)
            .map(|_| if r > 0.0 { rng.gen_range(-r..=r) } else { 0.0 })
            .collect();
        Ok(HashGrid {
            config,
            bounds,
            levels,
            params,
        })
    }

    /// A grid with given parameters (read from a map file): the length must match the layout and
    /// every value must be finite.
    pub fn from_params(
        config: HashGridConfig,
        bounds: Aabb,
        params: Vec<f32>,
    ) -> Result<Self, HashGridError> {
        let levels = config.layout(&bounds)?;
        let n = levels.iter().map(|l| l.size).sum::<usize>() * FEATURES_PER_LEVEL;
        if params.len() != n {
            return Err(HashGridError::WrongLength {
                what: "hash-grid parameters",
                expected: n,
                got: params.len(),
            });
        }
        if let Some(index) = params.iter().position(|v| !v.is_finite()) {
            return Err(HashGridError::NonFiniteParam { index });
        }
        Ok(HashGrid {
            config,
            bounds,
            levels,
            params,
        })
    }

    pub fn config(&self) -> &HashGridConfig {
        &self.config
    }

    pub fn bounds(&self) -> &Aabb {
        &self.bounds
    }

    /// The per-level layouts, coarsest first.
    pub fn levels(&self) -> &[LevelLayout] {
        &self.levels
    }

    /// Features per point: `levels * 2`.
    pub fn output_dim(&self) -> usize {
        self.levels.len() * FEATURES_PER_LEVEL
    }

    pub fn num_params(&self) -> usize {
        self.params.len()
    }

    /// All parameters, level after level, `[entry][feature]` within a level.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    pub fn into_params(self) -> Vec<f32> {
        self.params
    }

    /// Encodes `n` points (`points`: `n x 3` row-major, metres) into `out` (`n x output_dim`,
    /// row-major; level `l` in columns `2l, 2l+1`). Parallel over blocks of points. Errors on
    /// wrong lengths or a non-finite coordinate (nothing is written then).
    pub fn encode(&self, points: &[f32], out: &mut [f32]) -> Result<(), HashGridError> {
        let n = self.check_points(points)?;
        self.check_len("encoding output", out.len(), n * self.output_dim())?;
        kernels::encode(self, points, out, true);
        Ok(())
    }

    /// Backward of [`HashGrid::encode`] for the same `points`, given `d_out` (`n x output_dim`,
    /// the loss gradient w.r.t. the encoding). ADDS the gradient w.r.t. the parameters into
    /// `grad_params` (length [`HashGrid::num_params`]; zero it between steps) and, if asked,
    /// WRITES the gradient w.r.t. the points into `d_points` (`n x 3`). The parameter gradient
    /// is computed by threads over levels (each level's table is disjoint, so no atomics and
    /// the result does not depend on the thread count).
    pub fn backward(
        &self,
        points: &[f32],
        d_out: &[f32],
        grad_params: Option<&mut [f32]>,
        d_points: Option<&mut [f32]>,
    ) -> Result<(), HashGridError> {
        let n = self.check_points(points)?;
        self.check_len("encoding gradient", d_out.len(), n * self.output_dim())?;
        if let Some(g) = grad_params.as_deref() {
            self.check_len("hash-grid parameter gradient", g.len(), self.num_params())?;
        }
        if let Some(d) = d_points.as_deref() {
            self.check_len("point gradient", d.len(), n * 3)?;
        }
        if let Some(g) = grad_params {
            kernels::backward_params(self, points, d_out, g, true);
        }
        if let Some(d) = d_points {
            kernels::backward_points(self, points, d_out, d);
        }
        Ok(())
    }

    fn check_points(&self, points: &[f32]) -> Result<usize, HashGridError> {
        if !points.len().is_multiple_of(3) {
            return Err(HashGridError::WrongLength {
                what: "points (n x 3)",
                expected: points.len() / 3 * 3,
                got: points.len(),
            });
        }
        if let Some(i) = points.iter().position(|v| !v.is_finite()) {
            return Err(HashGridError::NonFinitePoint { index: i / 3 });
        }
        Ok(points.len() / 3)
    }

    fn check_len(
        &self,
        what: &'static str,
        got: usize,
        expected: usize,
    ) -> Result<(), HashGridError> {
        if got != expected {
            return Err(HashGridError::WrongLength {
                what,
                expected,
                got,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
