//! The furniture of a synthetic room, drawn from a seed: cabinets, shelves and a sofa against
//! the walls, a table with an object on it near the centre, leaving a ring of free space for
//! the cameras. The single room and every room of a building draw it the same way; a
//! building's rooms keep it out of the floor in front of their door.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::geometry::Aabb;

/// Tries per wall box to stand clear of the keep-out area; a box that never does is left out.
const PLACEMENT_TRIES: usize = 8;

/// Whether two boxes overlap in plan view (x, y) by more than a hair.
fn overlaps_xy(a: &Aabb, b: &Aabb) -> bool {
    (0..2).all(|i| a.min[i] < b.max[i] - 1e-9 && b.min[i] < a.max[i] - 1e-9)
}

/// Furniture of a room of half extent `[hx, hy]` centred on the z axis, floor at z = 0, none
/// of it over `keep_out` in plan view. Without a keep-out area every box stands at its first
/// draw, so the draws (and a seed's room) are those of one try per box.
pub(crate) fn furnish(
    [hx, hy]: [f64; 2],
    keep_out: Option<&Aabb>,
    rng: &mut ChaCha8Rng,
) -> Vec<Aabb> {
    let mut boxes = Vec::new();
    let wall_boxes = rng.gen_range(4..=6);
    for i in 0..wall_boxes {
        let wall = i % 4;
        let depth = rng.gen_range(0.3..0.55);
        let width = rng.gen_range(0.6..1.4);
        let height = rng.gen_range(0.45..2.0);
        // Walls 0, 1: x- and x+ (the box runs along y); walls 2, 3: y- and y+.
        let (along_half, across_half) = if wall < 2 { (hy, hx) } else { (hx, hy) };
        let (lo, hi) = if wall % 2 == 0 {
            (-across_half, -across_half + depth)
        } else {
            (across_half - depth, across_half)
        };
        let room_for = along_half - width / 2.0 - 0.05;
        for _ in 0..PLACEMENT_TRIES {
            let centre = rng.gen_range(-room_for..room_for);
            let (a_min, a_max) = (centre - width / 2.0, centre + width / 2.0);
            let b = if wall < 2 {
                Aabb {
                    min: [lo, a_min, 0.0],
                    max: [hi, a_max, height],
                }
            } else {
                Aabb {
                    min: [a_min, lo, 0.0],
                    max: [a_max, hi, height],
                }
            };
            if keep_out.is_none_or(|k| !overlaps_xy(&b, k)) {
                boxes.push(b);
                break;
            }
        }
    }
    // Near the centre: a table with an object on it (at most 0.3 hy from the centre).
    let tx = rng.gen_range(-0.1..0.1) * hx;
    let ty = rng.gen_range(-0.1..0.1) * hy;
    let (thx, thy) = (rng.gen_range(0.12..0.2) * hx, rng.gen_range(0.12..0.2) * hy);
    let th = rng.gen_range(0.7..0.8);
    boxes.push(Aabb {
        min: [tx - thx, ty - thy, 0.0],
        max: [tx + thx, ty + thy, th],
    });
    let (ox, oy) = (
        rng.gen_range(-0.5..0.5) * thx,
        rng.gen_range(-0.5..0.5) * thy,
    );
    let os = rng.gen_range(0.1..0.2);
    let top = th + rng.gen_range(0.15..0.4);
    boxes.push(Aabb {
        min: [tx + ox - os, ty + oy - os * 0.7, th],
        max: [tx + ox + os, ty + oy + os * 0.7, top],
    });
    boxes
}
