//! The analytic scene of the field's tests and benchmarks: the inside of an axis-aligned box
//! room, optionally with a sphere standing in it. A ray cast from inside gets its exact distance
//! to the first surface and a point its exact signed distance, so rays with true depths can be
//! made for the trainer and a trained field can be checked against the truth.

use crate::hash_grid::{Aabb, HashGridError};

/// A sphere standing in a [`BoxRoom`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sphere {
    pub centre: [f32; 3],
    pub radius: f32,
}

impl Sphere {
    /// Signed distance to the sphere's surface (positive outside it).
    pub fn sdf(&self, p: [f32; 3]) -> f32 {
        let c = self.centre;
        ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt() - self.radius
    }
}

/// The inside of the box with walls at `min` and `max` (metres), and an optional sphere in it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxRoom {
    pub min: [f32; 3],
    pub max: [f32; 3],
    pub sphere: Option<Sphere>,
}

/// Direction components at most this small are parallel to the walls of their axis.
const PARALLEL: f32 = 1e-9;

impl BoxRoom {
    /// An empty room the size of a 7-Scenes scene: 6 x 4 x 3 m, centred on the origin.
    pub const SEVEN_SCENES: BoxRoom = BoxRoom {
        min: [-3.0, -2.0, -1.5],
        max: [3.0, 2.0, 1.5],
        sphere: None,
    };

    /// The room's box grown by `margin` metres on every side: the bounds of a field over it.
    pub fn bounds(&self, margin: f32) -> Result<Aabb, HashGridError> {
        Aabb::new(
            std::array::from_fn(|a| self.min[a] - margin),
            std::array::from_fn(|a| self.max[a] + margin),
        )
    }

    /// Distance along the unit ray `o + t d`, `o` inside the room, to the first surface it
    /// meets: the nearest wall ahead, or the sphere where the ray enters it first.
    pub fn cast(&self, o: [f32; 3], d: [f32; 3]) -> f32 {
        let mut t = f32::INFINITY;
        for a in 0..3 {
            if d[a] > PARALLEL {
                t = t.min((self.max[a] - o[a]) / d[a]);
            } else if d[a] < -PARALLEL {
                t = t.min((self.min[a] - o[a]) / d[a]);
            }
        }
        if let Some(s) = &self.sphere {
            let oc = [o[0] - s.centre[0], o[1] - s.centre[1], o[2] - s.centre[2]];
            let b = oc[0] * d[0] + oc[1] * d[1] + oc[2] * d[2];
            let c = oc[0] * oc[0] + oc[1] * oc[1] + oc[2] * oc[2] - s.radius * s.radius;
            let disc = b * b - c;
            if disc > 0.0 {
                let ts = -b - disc.sqrt();
                if ts > 0.0 {
                    t = t.min(ts);
                }
            }
        }
        t
    }

    /// Signed distance to the nearest surface at `p` inside the room, positive in its free
    /// space (between the walls and outside the sphere).
    pub fn sdf(&self, p: [f32; 3]) -> f32 {
        let walls = (0..3)
            .map(|a| (p[a] - self.min[a]).min(self.max[a] - p[a]))
            .fold(f32::INFINITY, f32::min);
        match &self.sphere {
            Some(s) => walls.min(s.sdf(p)),
            None => walls,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gradcheck::test_weights;

    fn room_with_sphere() -> BoxRoom {
        BoxRoom {
            min: [-1.5, -1.1, -1.5],
            max: [1.5, 1.1, 1.5],
            sphere: Some(Sphere {
                centre: [0.25, 0.1, 0.35],
                radius: 0.45,
            }),
        }
    }

    /// Random unit rays from points of the free space end on a surface (SDF 0 at the hit, and
    /// positive half-way there), and the SDF is the distance to the walls far from the sphere.
    #[test]
    fn rays_end_on_the_surface_and_the_sdf_is_exact() {
        let room = room_with_sphere();
        let w = test_weights(6 * 500, 3);
        let mut hits = 0;
        for r in w.chunks_exact(6) {
            let o = [r[0] * 1.2, r[1] * 0.9, r[2] * 1.2];
            if room.sdf(o) < 0.05 {
                continue;
            }
            let n = (r[3] * r[3] + r[4] * r[4] + r[5] * r[5]).sqrt().max(1e-3);
            let d = [r[3] / n, r[4] / n, r[5] / n];
            let t = room.cast(o, d);
            let at = |s: f32| [o[0] + s * d[0], o[1] + s * d[1], o[2] + s * d[2]];
            assert!(t.is_finite() && t > 0.0, "{o:?} {d:?}: {t}");
            assert!(
                room.sdf(at(t)).abs() < 1e-5,
                "{o:?} {d:?}: sdf {}",
                room.sdf(at(t))
            );
            assert!(room.sdf(at(0.5 * t)) > 0.0);
            hits += 1;
        }
        assert!(hits > 200, "{hits} rays cast");
        assert!((room.sdf([-1.2, 0.0, 0.0]) - 0.3).abs() < 1e-6);
        assert_eq!(room.sdf([0.25, 0.1, 0.35]), -0.45);
        let empty = BoxRoom::SEVEN_SCENES;
        assert_eq!(empty.cast([0.0; 3], [0.0, 0.0, -1.0]), 1.5);
        assert_eq!(empty.sdf([2.5, 0.0, 0.0]), 0.5);
        let b = empty.bounds(0.0).unwrap();
        assert_eq!((b.min, b.max), (empty.min, empty.max));
    }
}
