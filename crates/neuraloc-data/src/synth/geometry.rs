//! The analytic geometry of the synthetic room: an axis-aligned room (floor, ceiling, four
//! walls) seen from inside, holding axis-aligned furniture boxes. Exact ray casting (slab
//! tests) and the exact signed distance, for renderers and for tests of the neural field.
//!
//! World axes: z up, floor at z = 0, the room centred on the z axis.

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Aabb {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl Aabb {
    /// Signed distance: negative inside, exact everywhere.
    pub fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        let mut outside = 0.0f64;
        let mut inside = f64::NEG_INFINITY;
        for a in 0..3 {
            let half = 0.5 * (self.max[a] - self.min[a]);
            let c = 0.5 * (self.max[a] + self.min[a]);
            let q = (p[a] - c).abs() - half;
            outside += q.max(0.0).powi(2);
            inside = inside.max(q);
        }
        if outside > 0.0 {
            outside.sqrt()
        } else {
            inside
        }
    }

    pub fn contains(&self, p: &Point3<f64>) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }
}

/// Which surface a ray hit: the room's faces are 0..6 (x-, x+, y-, y+, floor, ceiling), then
/// each box's six faces (6 + 6 * box + face, same face order).
pub type SurfaceId = u32;

/// A ray-surface intersection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Ray parameter: the hit is `origin + t * direction` (metres when `direction` is unit).
    pub t: f64,
    pub point: Point3<f64>,
    /// Unit normal facing the free space the ray came from.
    pub normal: Vector3<f64>,
    pub surface: SurfaceId,
}

/// The room and its furniture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Room {
    /// The inside of the room.
    pub bounds: Aabb,
    pub boxes: Vec<Aabb>,
}

/// The outward normal of face `face` of a box (the face order of [`SurfaceId`]).
pub(crate) fn face_normal(face: u32) -> Vector3<f64> {
    let mut n = Vector3::zeros();
    n[(face / 2) as usize] = if face.is_multiple_of(2) { -1.0 } else { 1.0 };
    n
}

impl Room {
    /// Signed distance to the nearest surface: positive in free space, negative inside the
    /// walls or a box. Exact in free space (the distance to a union is the minimum distance).
    pub fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        let walls = -self.bounds.signed_distance(p);
        self.boxes
            .iter()
            .map(|b| b.signed_distance(p))
            .fold(walls, f64::min)
    }

    /// The first surface along the ray (`t > t_min`); `None` when the origin is outside the room.
    pub fn raycast(
        &self,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
        t_min: f64,
    ) -> Option<Hit> {
        // Leaving the room: the smallest exit distance over the three slabs.
        let mut best_t = f64::INFINITY;
        let mut best_face = 0u32;
        for a in 0..3 {
            let d = direction[a];
            if d == 0.0 {
                continue;
            }
            let (bound, face) = if d > 0.0 {
                (self.bounds.max[a], 2 * a as u32 + 1)
            } else {
                (self.bounds.min[a], 2 * a as u32)
            };
            let t = (bound - origin[a]) / d;
            if t < best_t {
                best_t = t;
                best_face = face;
            }
        }
        if !best_t.is_finite() || best_t <= t_min {
            return None;
        }
        // The room face's normal points inward, toward the viewer.
        let mut normal = -face_normal(best_face);
        let mut surface = best_face;
        for (i, b) in self.boxes.iter().enumerate() {
            if let Some((t, face)) = enter_box(b, origin, direction) {
                if t > t_min && t < best_t {
                    best_t = t;
                    normal = face_normal(face);
                    surface = 6 + 6 * i as u32 + face;
                }
            }
        }
        Some(Hit {
            t: best_t,
            point: origin + direction * best_t,
            normal,
            surface,
        })
    }

    /// The surface hit that a depth sensor at `origin` would measure along `direction`, as the
    /// distance along the (normalised) ray.
    pub fn distance_along_ray(
        &self,
        origin: &Point3<f64>,
        direction: &Vector3<f64>,
    ) -> Option<f64> {
        let n = direction.norm();
        self.raycast(origin, &(direction / n), 0.0).map(|h| h.t)
    }

    /// Whether a point is in free space at least `clearance` from every surface.
    pub fn is_free(&self, p: &Point3<f64>, clearance: f64) -> bool {
        self.signed_distance(p) >= clearance
    }
}

/// Entry distance and entry face of a ray into a box (slab method), if it enters ahead.
pub(crate) fn enter_box(b: &Aabb, o: &Point3<f64>, d: &Vector3<f64>) -> Option<(f64, u32)> {
    let mut t_enter = f64::NEG_INFINITY;
    let mut t_exit = f64::INFINITY;
    let mut face = 0u32;
    for a in 0..3 {
        if d[a] == 0.0 {
            if o[a] < b.min[a] || o[a] > b.max[a] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[a];
        let (t0, t1, f) = if inv > 0.0 {
            (
                (b.min[a] - o[a]) * inv,
                (b.max[a] - o[a]) * inv,
                2 * a as u32,
            )
        } else {
            (
                (b.max[a] - o[a]) * inv,
                (b.min[a] - o[a]) * inv,
                2 * a as u32 + 1,
            )
        };
        if t0 > t_enter {
            t_enter = t0;
            face = f;
        }
        t_exit = t_exit.min(t1);
    }
    (t_enter <= t_exit && t_enter > 0.0).then_some((t_enter, face))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn room() -> Room {
        Room {
            bounds: Aabb {
                min: [-2.0, -1.5, 0.0],
                max: [2.0, 1.5, 2.5],
            },
            boxes: vec![Aabb {
                min: [-0.5, -0.5, 0.0],
                max: [0.5, 0.5, 0.8],
            }],
        }
    }

    #[test]
    fn rays_hit_the_expected_surfaces() {
        let r = room();
        let o = Point3::new(-1.5, 0.0, 0.4);
        let hit = r.raycast(&o, &Vector3::new(1.0, 0.0, 0.0), 0.0).unwrap();
        assert!((hit.t - 1.0).abs() < 1e-12 && hit.surface == 6);
        assert_eq!(hit.normal, Vector3::new(-1.0, 0.0, 0.0));
        let up = r.raycast(&o, &Vector3::new(0.0, 0.0, 1.0), 0.0).unwrap();
        assert!((up.t - 2.1).abs() < 1e-12 && up.surface == 5);
        let back = r.raycast(&o, &Vector3::new(-1.0, 0.0, 0.0), 0.0).unwrap();
        assert!((back.t - 0.5).abs() < 1e-12 && back.surface == 0);
    }

    #[test]
    fn sdf_is_zero_on_hits_and_matches_brute_force() {
        let r = room();
        let o = Point3::new(1.2, -0.9, 1.7);
        for i in 0..50 {
            let a = i as f64 * 0.37;
            let d = Vector3::new(a.cos(), a.sin(), (a * 0.7).sin() * 0.8).normalize();
            let hit = r.raycast(&o, &d, 0.0).unwrap();
            assert!(r.signed_distance(&hit.point).abs() < 1e-9);
            // Sphere tracing with the SDF reaches the same hit: the SDF never overshoots.
            let mut t = 0.0;
            for _ in 0..500 {
                let s = r.signed_distance(&(o + d * t));
                if s < 1e-9 {
                    break;
                }
                t += s;
            }
            assert!((t - hit.t).abs() < 1e-6, "{t} vs {}", hit.t);
        }
        assert!(r.signed_distance(&Point3::new(0.0, 0.0, 0.4)) < 0.0);
        assert!((r.signed_distance(&Point3::new(0.0, 0.0, 1.0)) - 0.2).abs() < 1e-12);
    }
}
