//! Training rays and their targets, the trainer's input: a frame's rays as sets cast from one
//! camera centre ([`RaySet`], [`FrameRays`]), their directions stored or derived from a camera's
//! pixels ([`RayDirections`], [`RayCamera`]), and context targets stored or read from a frame's
//! feature map when a batch is drawn ([`ContextTargets`], [`ContextImage`]).
//!
//! A submap's rays are most of mapping's memory, and they grow with the frames a submap trains
//! on, so what can be recomputed cheaply when a ray is drawn is not stored per ray.

use std::sync::Arc;

/// A frame's dense context features, read where a ray needs its target.
pub trait ContextImage: Send + Sync {
    /// Values per feature.
    fn dim(&self) -> usize;
    /// The (unit) feature at image pixel (u, v) into `out` (`dim()` values).
    fn sample(&self, u: f64, v: f64, out: &mut [f32]);
    /// Whether every stored value is finite.
    fn all_finite(&self) -> bool;
}

/// Where the rays of a set find their context targets.
///
/// A context feature is 256 floats (1 KB) against a pixel ray's 14 bytes of geometry and
/// colour, so a frame's context rays are best kept as pixels into the frame's coarse feature
/// map (a DeepLab map at stride 16 is a few hundred cells) and read when a batch is drawn: that
/// keeps the training state of a frame near its geometry's size, and mapping's memory with it.
#[derive(Clone, Default)]
pub enum ContextTargets {
    /// The rays carry no context.
    #[default]
    None,
    /// One target per ray, stored: `len x ctx_dim` values.
    Stored(Vec<f32>),
    /// Ray `i`'s target is `image.sample(pixels[i])`.
    Sampled {
        image: Arc<dyn ContextImage>,
        pixels: Vec<[f32; 2]>,
    },
}

impl std::fmt::Debug for ContextTargets {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::None => write!(f, "None"),
            Self::Stored(v) => write!(f, "Stored({} values)", v.len()),
            Self::Sampled { image, pixels } => {
                write!(f, "Sampled({} rays, dim {})", pixels.len(), image.dim())
            }
        }
    }
}

impl ContextTargets {
    /// Whether the rays carry no context.
    pub fn is_empty(&self) -> bool {
        match self {
            Self::None => true,
            Self::Stored(v) => v.is_empty(),
            Self::Sampled { pixels, .. } => pixels.is_empty(),
        }
    }

    /// Appends stored targets (a `None` set becomes `Stored`).
    pub fn extend_stored(&mut self, values: impl IntoIterator<Item = f32>) {
        if matches!(self, Self::None) {
            *self = Self::Stored(Vec::new());
        }
        match self {
            Self::Stored(v) => v.extend(values),
            _ => panic!("extend_stored on sampled context targets"),
        }
    }

    /// Appends ray `i`'s target (`dim` values) to `out`.
    pub fn push_target(&self, i: usize, dim: usize, out: &mut Vec<f32>) {
        match self {
            Self::None => {}
            Self::Stored(v) if v.is_empty() => {}
            Self::Stored(v) => out.extend_from_slice(&v[i * dim..(i + 1) * dim]),
            Self::Sampled { image, pixels } => {
                let start = out.len();
                out.resize(start + dim, 0.0);
                let [u, v] = pixels[i];
                image.sample(u as f64, v as f64, &mut out[start..]);
            }
        }
    }

    fn validate(&self, n: usize, dim: usize) -> Result<(), String> {
        match self {
            Self::None => Ok(()),
            Self::Stored(v) if v.is_empty() => Ok(()),
            Self::Stored(v) if v.len() != n * dim => {
                Err(format!("{} context values for {n} rays x {dim}", v.len()))
            }
            Self::Stored(v) if !v.iter().all(|x| x.is_finite()) => {
                Err("non-finite context target".into())
            }
            Self::Stored(_) => Ok(()),
            Self::Sampled { image, pixels } => {
                if pixels.len() != n {
                    Err(format!("{} context pixels for {n} rays", pixels.len()))
                } else if image.dim() != dim {
                    Err(format!(
                        "context image of dim {}, expected {dim}",
                        image.dim()
                    ))
                } else if !pixels.iter().flatten().all(|x| x.is_finite()) {
                    Err("non-finite context pixel".into())
                } else if !image.all_finite() {
                    Err("non-finite value in the context image".into())
                } else {
                    Ok(())
                }
            }
        }
    }
}

/// A camera that casts a set's rays through its pixels: the world direction (a unit vector)
/// of the ray through the pixel of index `pixel`, an index the camera defines (row-major for
/// the mapping crate's depth camera). Implemented by the caller, so that the directions the
/// trainer draws are the very values that would have been stored.
pub trait RayCamera: Send + Sync {
    fn direction(&self, pixel: u32) -> [f32; 3];
}

/// Where the directions of a set's rays come from.
///
/// Pixel rays are cast through a regular grid of a camera's pixels, so their directions follow
/// from the pixel and the camera: 4 bytes a ray instead of 12, about a third of a frame's rays'
/// memory (the direction is computed again when a ray is drawn, a few multiplications against
/// the hundreds of a ray's samples).
#[derive(Clone)]
pub enum RayDirections {
    /// One unit vector per ray (keypoint rays: through undistorted, sub-pixel keypoints).
    Stored(Vec<[f32; 3]>),
    /// Ray `i` goes through pixel `pixels[i]` of `camera`.
    Through {
        camera: Arc<dyn RayCamera>,
        pixels: Vec<u32>,
    },
}

impl Default for RayDirections {
    fn default() -> Self {
        Self::Stored(Vec::new())
    }
}

impl std::fmt::Debug for RayDirections {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Stored(d) => write!(f, "Stored({} rays)", d.len()),
            Self::Through { pixels, .. } => write!(f, "Through({} pixels)", pixels.len()),
        }
    }
}

impl RayDirections {
    pub fn len(&self) -> usize {
        match self {
            Self::Stored(d) => d.len(),
            Self::Through { pixels, .. } => pixels.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Ray `i`'s unit direction.
    #[inline]
    pub fn get(&self, i: usize) -> [f32; 3] {
        match self {
            Self::Stored(d) => d[i],
            Self::Through { camera, pixels } => camera.direction(pixels[i]),
        }
    }

    fn shrink_to_fit(&mut self) {
        match self {
            Self::Stored(d) => d.shrink_to_fit(),
            Self::Through { pixels, .. } => pixels.shrink_to_fit(),
        }
    }

    fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        match self {
            Self::Stored(d) => d.capacity() * size_of::<[f32; 3]>(),
            Self::Through { pixels, .. } => pixels.capacity() * size_of::<u32>(),
        }
    }
}

/// Rays of one kind of one frame, cast from one camera centre, structure of arrays. Directions
/// are unit vectors in world coordinates; `depths` are distances along them (0: no
/// measurement), not z-depths.
///
/// A frame's rays are most of mapping's memory (the peak follows the frames a submap trains
/// on), so each value is kept at the precision of its source and no finer: one origin per set
/// instead of one per ray, colours in 16-bit fixed point (the images are 8-bit; the rounding is
/// 1/256 of an image level), descriptors in f16 (the precision of the feature cache they are
/// read from, so nothing is lost), and the directions of pixel rays as pixels of their camera
/// ([`RayDirections::Through`]).
#[derive(Clone, Debug, Default)]
pub struct RaySet {
    /// The camera centre every ray starts from.
    pub origin: [f32; 3],
    pub directions: RayDirections,
    pub depths: Vec<f32>,
    /// Target colours, one per ray or none: [0, 1] in 16-bit fixed point
    /// ([`RaySet::push_colour`], [`RaySet::colour`]).
    pub colours: Vec<[u16; 3]>,
    /// Target context features, or none.
    pub contexts: ContextTargets,
    /// Target descriptors (`len x desc_dim`), or empty.
    pub descriptors: Vec<half::f16>,
}

/// One unit of the colours' fixed point.
const COLOUR_SCALE: f32 = u16::MAX as f32;

impl RaySet {
    /// An empty set of rays from `origin`, with stored directions ([`RaySet::push`]).
    pub fn from_origin(origin: [f32; 3]) -> Self {
        Self {
            origin,
            ..Default::default()
        }
    }

    /// An empty set of rays from `origin` through pixels of `camera` ([`RaySet::push_pixel`]).
    pub fn through_camera(origin: [f32; 3], camera: Arc<dyn RayCamera>) -> Self {
        Self {
            origin,
            directions: RayDirections::Through {
                camera,
                pixels: Vec::new(),
            },
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.directions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.directions.is_empty()
    }

    /// Appends a ray: its unit direction and its depth along it (0: none). Panics on a set
    /// made by [`RaySet::through_camera`].
    pub fn push(&mut self, direction: [f32; 3], depth: f32) {
        match &mut self.directions {
            RayDirections::Stored(d) => d.push(direction),
            RayDirections::Through { .. } => panic!("RaySet::push on a set of camera pixels"),
        }
        self.depths.push(depth);
    }

    /// Appends the ray through pixel `pixel` (the camera's index) of the set's camera and its
    /// depth along it (0: none). Panics on a set made by [`RaySet::from_origin`].
    pub fn push_pixel(&mut self, pixel: u32, depth: f32) {
        match &mut self.directions {
            RayDirections::Through { pixels, .. } => pixels.push(pixel),
            RayDirections::Stored(_) => panic!("RaySet::push_pixel on a set of stored directions"),
        }
        self.depths.push(depth);
    }

    /// Ray `i`'s unit direction.
    #[inline]
    pub fn direction(&self, i: usize) -> [f32; 3] {
        self.directions.get(i)
    }

    /// Appends a colour target, clamped to [0, 1] (NaN reads as 0).
    pub fn push_colour(&mut self, rgb: [f32; 3]) {
        self.colours
            .push(rgb.map(|v| (v.clamp(0.0, 1.0) * COLOUR_SCALE).round() as u16));
    }

    /// Ray `i`'s colour target in [0, 1].
    pub fn colour(&self, i: usize) -> [f32; 3] {
        self.colours[i].map(|v| v as f32 / COLOUR_SCALE)
    }

    /// Appends a descriptor target (rounded to f16).
    pub fn push_descriptor(&mut self, values: &[f32]) {
        self.descriptors
            .extend(values.iter().map(|&v| half::f16::from_f32(v)));
    }

    /// Appends ray `i`'s descriptor (`dim` values) to `out`.
    pub fn descriptor_into(&self, i: usize, dim: usize, out: &mut Vec<f32>) {
        out.extend(
            self.descriptors[i * dim..(i + 1) * dim]
                .iter()
                .map(|v| v.to_f32()),
        );
    }

    /// Keeps the rays `keep` says yes to (given the set and a ray's index), in order, with all
    /// their targets.
    pub fn retain(&mut self, mut keep: impl FnMut(&Self, usize) -> bool) {
        let n = self.len();
        let mask: Vec<bool> = (0..n).map(|i| keep(self, i)).collect();
        // Nothing to drop (an empty set included: below, n > 0).
        if mask.iter().all(|&k| k) {
            return;
        }
        fn compact<T: Copy>(v: &mut Vec<T>, mask: &[bool], per_ray: usize) {
            if v.is_empty() || per_ray == 0 {
                return;
            }
            let mut w = 0;
            for (i, &k) in mask.iter().enumerate() {
                if k {
                    v.copy_within(i * per_ray..(i + 1) * per_ray, w * per_ray);
                    w += 1;
                }
            }
            v.truncate(w * per_ray);
        }
        match &mut self.directions {
            RayDirections::Stored(d) => compact(d, &mask, 1),
            RayDirections::Through { pixels, .. } => compact(pixels, &mask, 1),
        }
        compact(&mut self.depths, &mask, 1);
        compact(&mut self.colours, &mask, 1);
        // Values per ray of the flattened targets.
        let desc_dim = self.descriptors.len() / n;
        compact(&mut self.descriptors, &mask, desc_dim);
        match &mut self.contexts {
            ContextTargets::None => {}
            ContextTargets::Stored(v) => {
                let dim = v.len() / n;
                compact(v, &mask, dim);
            }
            ContextTargets::Sampled { pixels, .. } => compact(pixels, &mask, 1),
        }
    }

    /// Drops the spare capacity the pushes left (up to half of each buffer).
    pub fn shrink_to_fit(&mut self) {
        self.directions.shrink_to_fit();
        self.depths.shrink_to_fit();
        self.colours.shrink_to_fit();
        self.descriptors.shrink_to_fit();
        match &mut self.contexts {
            ContextTargets::None => {}
            ContextTargets::Stored(v) => v.shrink_to_fit(),
            ContextTargets::Sampled { pixels, .. } => pixels.shrink_to_fit(),
        }
    }

    /// Heap bytes held by the rays' own buffers (not by a shared context image).
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        let ctx = match &self.contexts {
            ContextTargets::None => 0,
            ContextTargets::Stored(v) => v.capacity() * size_of::<f32>(),
            ContextTargets::Sampled { pixels, .. } => pixels.capacity() * size_of::<[f32; 2]>(),
        };
        self.directions.heap_bytes()
            + self.depths.capacity() * size_of::<f32>()
            + self.colours.capacity() * size_of::<[u16; 3]>()
            + self.descriptors.capacity() * size_of::<half::f16>()
            + ctx
    }

    /// Checks lengths and values; the error says what is wrong.
    pub(crate) fn validate(&self, desc_dim: usize, ctx_dim: usize) -> Result<(), String> {
        let n = self.len();
        if self.depths.len() != n {
            return Err(format!("{n} directions, {} depths", self.depths.len()));
        }
        if self.origin.iter().any(|v| !v.is_finite()) {
            return Err(format!("non-finite origin {:?}", self.origin));
        }
        if !self.colours.is_empty() && self.colours.len() != n {
            return Err(format!("{} colours for {n} rays", self.colours.len()));
        }
        self.contexts.validate(n, ctx_dim)?;
        if !self.descriptors.is_empty() && self.descriptors.len() != n * desc_dim {
            return Err(format!(
                "{} descriptor values for {n} rays x {desc_dim}",
                self.descriptors.len()
            ));
        }
        for i in 0..n {
            let d = self.direction(i);
            if d.iter().any(|v| !v.is_finite()) {
                return Err(format!("ray {i} has a non-finite direction"));
            }
            let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if (norm - 1.0).abs() > 1e-3 {
                return Err(format!("ray {i} direction has norm {norm}, expected 1"));
            }
            if self.depths[i].is_nan() || self.depths[i] < 0.0 || self.depths[i].is_infinite() {
                return Err(format!(
                    "ray {i} depth {} (0 marks no depth)",
                    self.depths[i]
                ));
            }
        }
        if !self.descriptors.iter().all(|x| x.is_finite()) {
            return Err("non-finite feature target".into());
        }
        Ok(())
    }
}

/// The rays of one mapping frame: pixel rays (depth camera; colour and context registered to
/// them) and keypoint rays (colour camera; descriptors, optional context, depth at the
/// keypoint, 0 where unknown).
#[derive(Clone, Debug, Default)]
pub struct FrameRays {
    pub pixels: RaySet,
    pub keypoints: RaySet,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ray `i` of a set of five: direction along x, depth `i`, colour, 2-d descriptor and 3-d
    /// stored context all marked with `i`.
    fn marked_set() -> RaySet {
        let mut s = RaySet::from_origin([1.0, 2.0, 3.0]);
        for i in 0..5 {
            let v = i as f32;
            s.push([1.0, 0.0, 0.0], v);
            s.push_colour([v / 8.0; 3]);
            s.push_descriptor(&[v, -v]);
            s.contexts.extend_stored([v, 10.0 * v, 100.0 * v]);
        }
        s
    }

    #[test]
    fn retain_keeps_the_chosen_rays_with_every_target_in_order() {
        let original = marked_set();
        let mut s = marked_set();
        s.retain(|s, i| s.depths[i] != 1.0 && i != 4);
        assert_eq!(s.len(), 3);
        assert_eq!(s.depths, vec![0.0, 2.0, 3.0]);
        let mut desc = Vec::new();
        let mut ctx = Vec::new();
        for (k, was) in [0, 2, 3].into_iter().enumerate() {
            assert_eq!(s.colour(k), original.colour(was));
            s.contexts.push_target(k, 3, &mut ctx);
            s.descriptor_into(k, 2, &mut desc);
        }
        assert_eq!(desc, vec![0.0, -0.0, 2.0, -2.0, 3.0, -3.0]);
        assert_eq!(ctx, vec![0.0, 0.0, 0.0, 2.0, 20.0, 200.0, 3.0, 30.0, 300.0]);
        s.validate(2, 3).unwrap();

        let mut all = marked_set();
        all.retain(|_, _| true);
        assert_eq!(all.depths, marked_set().depths);
        let mut none = marked_set();
        none.retain(|_, _| false);
        assert!(none.is_empty() && none.colours.is_empty() && none.descriptors.is_empty());
        none.validate(2, 3).unwrap();
    }
}
