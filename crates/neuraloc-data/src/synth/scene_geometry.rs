//! What the synthetic renderer, the camera paths and the tests need of a scene's exact
//! geometry, whatever its shape: the first surface along a ray and the signed distance. The
//! single room ([`Room`]) and the building ([`super::building::Building`]) both implement it,
//! so that one renderer and one writer serve both.

use nalgebra::{Point3, Vector3};

use super::geometry::{Hit, Room};

/// Exact geometry seen from its free space.
pub trait SceneGeometry: Sync {
    /// The first surface along the ray with `t > t_min`; `None` when nothing is hit ahead
    /// (e.g. the origin is outside the scene). `direction` need not be unit: `t` is in its units.
    fn raycast(&self, origin: &Point3<f64>, direction: &Vector3<f64>, t_min: f64) -> Option<Hit>;

    /// Distance to the nearest surface: positive in free space (exact there), negative inside
    /// solids.
    fn signed_distance(&self, p: &Point3<f64>) -> f64;

    /// Whether a point is in free space at least `clearance` from every surface.
    fn is_free(&self, p: &Point3<f64>, clearance: f64) -> bool {
        self.signed_distance(p) >= clearance
    }
}

impl SceneGeometry for Room {
    fn raycast(&self, origin: &Point3<f64>, direction: &Vector3<f64>, t_min: f64) -> Option<Hit> {
        Room::raycast(self, origin, direction, t_min)
    }

    fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        Room::signed_distance(self, p)
    }

    fn is_free(&self, p: &Point3<f64>, clearance: f64) -> bool {
        Room::is_free(self, p, clearance)
    }
}
