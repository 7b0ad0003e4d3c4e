//! Scene bounds and the per-level geometry of a multi-resolution grid: how many cells each
//! level has along each axis, whether its table is dense or hashed, and where it lives in the
//! flat parameter vector. Kept apart from the kernels so that a map reader can rebuild the exact
//! layout from the header alone.

use serde::{Deserialize, Serialize};

use super::HashGridError;

/// An axis-aligned box in world coordinates (metres): the region a grid covers.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

/// Larger than any room-scale or building-scale scene; bounds beyond this are a bug upstream
/// (a point at infinity, a depth in millimetres read as metres), not a scene.
pub const MAX_EXTENT_M: f32 = 10_000.0;

impl Aabb {
    /// A box from its corners; every coordinate finite, `max > min` on every axis, extents
    /// below [`MAX_EXTENT_M`].
    pub fn new(min: [f32; 3], max: [f32; 3]) -> Result<Self, HashGridError> {
        let b = Aabb { min, max };
        b.validate()?;
        Ok(b)
    }

    /// The tight box around a batch of points (`n x 3`, row-major), grown by `margin` metres on
    /// every side. Errors on an empty batch or non-finite coordinates.
    pub fn from_points(points: &[f32], margin: f32) -> Result<Self, HashGridError> {
        if points.is_empty() || !points.len().is_multiple_of(3) {
            return Err(HashGridError::BadBounds(format!(
                "cannot derive bounds from {} floats (need a non-empty multiple of 3)",
                points.len()
            )));
        }
        let mut min = [f32::INFINITY; 3];
        let mut max = [f32::NEG_INFINITY; 3];
        for (i, p) in points.chunks_exact(3).enumerate() {
            for a in 0..3 {
                if !p[a].is_finite() {
                    return Err(HashGridError::NonFinitePoint { index: i });
                }
                min[a] = min[a].min(p[a]);
                max[a] = max[a].max(p[a]);
            }
        }
        for a in 0..3 {
            min[a] -= margin;
            max[a] += margin;
        }
        Aabb::new(min, max)
    }

    /// Checks the invariants of [`Aabb::new`] (for boxes built field by field or deserialised).
    pub fn validate(&self) -> Result<(), HashGridError> {
        for a in 0..3 {
            let (lo, hi) = (self.min[a], self.max[a]);
            if !lo.is_finite() || !hi.is_finite() {
                return Err(HashGridError::BadBounds(format!(
                    "axis {a}: non-finite bounds [{lo}, {hi}]"
                )));
            }
            if hi <= lo {
                return Err(HashGridError::BadBounds(format!(
                    "axis {a}: empty bounds [{lo}, {hi}] (max must exceed min)"
                )));
            }
            if hi - lo > MAX_EXTENT_M {
                return Err(HashGridError::BadBounds(format!(
                    "axis {a}: extent {} m exceeds {MAX_EXTENT_M} m",
                    hi - lo
                )));
            }
        }
        Ok(())
    }

    /// Side lengths in metres.
    pub fn extent(&self) -> [f32; 3] {
        [
            self.max[0] - self.min[0],
            self.max[1] - self.min[1],
            self.max[2] - self.min[2],
        ]
    }

    /// The longest side in metres.
    pub fn max_extent(&self) -> f32 {
        let e = self.extent();
        e[0].max(e[1]).max(e[2])
    }

    /// Whether a point lies inside (borders included).
    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }
}

/// The geometry of one level: cells are cubes of `1 / scale` metres, so a level is isotropic
/// even when the scene box is not (instant-ngp normalises each axis to [0, 1] instead, which
/// stretches cells along the short axes of a room).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LevelLayout {
    /// Cells per metre.
    pub scale: f32,
    /// Grid vertices along each axis (cells + 1).
    pub dims: [u32; 3],
    /// Dense levels index vertices directly; hashed ones use the spatial hash modulo `size`.
    pub dense: bool,
    /// Table entries (each holds [`super::FEATURES_PER_LEVEL`] features).
    pub size: usize,
    /// First entry of this level in the grid's table (in entries, not floats).
    pub offset: usize,
}

/// The levels of a grid: resolution `base * growth^l` cells along the longest axis, from
/// `base_resolution` to `max_extent / finest_cell_size` (never below the base: a scene smaller
/// than `base_resolution` finest cells simply gets the same resolution at every level).
pub(crate) fn build_levels(
    bounds: &Aabb,
    levels: usize,
    log2_table_size: u32,
    base_resolution: u32,
    finest_cell_size: f32,
) -> Result<Vec<LevelLayout>, HashGridError> {
    bounds.validate()?;
    if levels == 0 || levels > 32 {
        return Err(HashGridError::BadConfig(format!(
            "levels = {levels} (need 1..=32)"
        )));
    }
    if !(1..=26).contains(&log2_table_size) {
        return Err(HashGridError::BadConfig(format!(
            "log2_table_size = {log2_table_size} (need 1..=26)"
        )));
    }
    if base_resolution < 1 {
        return Err(HashGridError::BadConfig("base_resolution = 0".into()));
    }
    if !(finest_cell_size.is_finite() && finest_cell_size > 0.0) {
        return Err(HashGridError::BadConfig(format!(
            "finest_cell_size = {finest_cell_size} m (need a positive finite length)"
        )));
    }
    let max_extent = f64::from(bounds.max_extent());
    let base = f64::from(base_resolution);
    let finest = (max_extent / f64::from(finest_cell_size)).max(base);
    // Cell counts above 2^22 per axis would overflow the u32 vertex coordinates' products used by
    // dense indexing and mean a cell size far below anything a depth camera resolves.
    if finest > f64::from(1u32 << 22) {
        return Err(HashGridError::BadConfig(format!(
            "finest resolution {finest:.0} cells per axis ({max_extent} m / {finest_cell_size} m) is absurd"
        )));
    }
    let growth = if levels > 1 {
        (finest / base).powf(1.0 / (levels - 1) as f64)
    } else {
        1.0
    };
    let table = 1usize << log2_table_size;
    let extent = bounds.extent();
    let mut out = Vec::with_capacity(levels);
    let mut offset = 0usize;
    for l in 0..levels {
        let res = base * growth.powi(l as i32);
        let scale = res / max_extent;
        let mut dims = [0u32; 3];
        for a in 0..3 {
            // At least one cell per axis, so every point has two vertices to interpolate between.
            dims[a] = ((f64::from(extent[a]) * scale).ceil().max(1.0) as u32) + 1;
        }
        let dense_size = dims.iter().map(|&d| d as u64).product::<u64>();
        let dense = dense_size <= table as u64;
        let size = if dense { dense_size as usize } else { table };
        out.push(LevelLayout {
            scale: scale as f32,
            dims,
            dense,
            size,
            offset,
        });
        offset += size;
    }
    Ok(out)
}
