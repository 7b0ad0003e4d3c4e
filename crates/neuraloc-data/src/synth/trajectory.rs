//! Camera paths through the synthetic room: a mapping loop around the centre looking inward
//! across the room at varied heights and headings, and query views placed between consecutive
//! mapping views with their own height, heading and roll, so that every query is seen from a
//! new viewpoint but overlaps the map.

use nalgebra::{Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use neuraloc_geometry::Pose;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::geometry::Room;

/// Free space required around a camera centre (metres).
pub(crate) const CLEARANCE: f64 = 0.3;
/// The nearest surface the optical axis may hit (metres): views into a wall are useless.
pub(crate) const MIN_VIEW_DISTANCE: f64 = 0.8;

/// Camera-to-world pose at `eye` looking at `target`, OpenCV axes, world z up, rolled by `roll`.
pub(crate) fn look_at(eye: Point3<f64>, target: Point3<f64>, roll: f64) -> Pose {
    let z = (target - eye).normalize();
    let x = z.cross(&Vector3::z()).normalize();
    let y = z.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]))
        * Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
    Pose::from_parts(
        Translation3::from(eye.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

struct View {
    angle: f64,
    radius: f64,
    height: f64,
    heading: f64,
    target_height: f64,
    roll: f64,
}

fn pose_of(room: &Room, v: &View, rng: &mut ChaCha8Rng) -> Pose {
    let b = &room.bounds;
    let (hx, hy) = (0.5 * (b.max[0] - b.min[0]), 0.5 * (b.max[1] - b.min[1]));
    let top = b.max[2];
    let mut radius = v.radius;
    let mut heading = v.heading;
    loop {
        let eye = Point3::new(
            radius * hx * v.angle.cos(),
            radius * hy * v.angle.sin(),
            v.height.clamp(0.6, top - 0.4),
        );
        if !room.is_free(&eye, CLEARANCE) && radius > 0.2 {
            radius -= 0.03;
            continue;
        }
        for _ in 0..20 {
            let a = v.angle + std::f64::consts::PI + heading;
            let target = Point3::new(0.5 * hx * a.cos(), 0.5 * hy * a.sin(), v.target_height);
            let pose = look_at(eye, target, v.roll);
            let axis = pose.rotation * Vector3::z();
            if room
                .raycast(&eye, &axis, 0.0)
                .is_some_and(|h| h.t >= MIN_VIEW_DISTANCE)
            {
                return pose;
            }
            heading = rng.gen_range(-0.6..0.6);
        }
        return look_at(eye, Point3::new(0.0, 0.0, v.target_height), v.roll);
    }
}

/// (mapping poses, query poses).
pub(crate) fn generate(
    room: &Room,
    n_map: usize,
    n_query: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<Pose>, Vec<Pose>) {
    use std::f64::consts::TAU;
    let phase = [
        rng.gen_range(0.0..TAU),
        rng.gen_range(0.0..TAU),
        rng.gen_range(0.0..TAU),
    ];
    let base_height = rng.gen_range(1.2..1.6);
    let step = TAU / n_map as f64;
    let mapping_view = |angle: f64, rng: &mut ChaCha8Rng| View {
        angle,
        radius: 0.5 + 0.08 * (2.0 * angle + phase[0]).sin(),
        height: base_height + 0.25 * (3.0 * angle + phase[1]).sin(),
        heading: 0.35 * (angle + phase[2]).sin() + rng.gen_range(-0.1..0.1),
        target_height: rng.gen_range(0.5..1.3),
        roll: rng.gen_range(-0.05..0.05),
    };
    let mapping: Vec<Pose> = (0..n_map)
        .map(|i| {
            let angle = i as f64 * step + rng.gen_range(-0.1..0.1) * step;
            let v = mapping_view(angle, rng);
            pose_of(room, &v, rng)
        })
        .collect();
    let query = (0..n_query)
        .map(|j| {
            // Half-way between two consecutive mapping views, with its own viewpoint.
            let k = j * n_map / n_query.max(1);
            let angle = (k as f64 + 0.5) * step;
            let mut v = mapping_view(angle, rng);
            v.radius += rng.gen_range(-0.06..0.06);
            v.height += rng.gen_range(-0.15..0.15);
            v.heading += rng.gen_range(-0.2..0.2);
            v.roll = rng.gen_range(-0.1..0.1);
            pose_of(room, &v, rng)
        })
        .collect();
    (mapping, query)
}
