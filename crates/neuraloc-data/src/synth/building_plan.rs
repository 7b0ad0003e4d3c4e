//! The plan of a synthetic building, drawn from a seed: the corridor's width and height, the
//! walls' thickness, and per room its size, its door, its furniture and its look (one texture
//! seed for its wallpaper, floor, ceiling and furniture). Rooms lie along one side of the
//! corridor (up to three rooms) or both. On purpose some rooms are near-duplicates: from four
//! rooms on, pairs of rooms on the same side of the corridor share size, door, furniture
//! layout and look (the copy's furniture is textured on its own, see
//! `building_scene`), so that image retrieval can confuse them; which ones is drawn from the
//! seed.
//!
//! Everything here is in each room's own frame (centred on its z axis, floor at z = 0, x along
//! the corridor); [`super::building::Building`] places the rooms and builds the solids.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::furniture;
use super::geometry::Aabb;

/// Width of every door opening (metres).
pub const DOOR_WIDTH: f64 = 0.9;
/// Height of every door opening (metres).
pub const DOOR_HEIGHT: f64 = 2.1;
/// The most rooms a building may have: a bound on generation time (about 5 s of CPU per room
/// at the default resolution) and on the size of a test fixture, not on the method.
pub const MAX_ROOMS: usize = 32;
/// Buildings with up to this many rooms have them on one side of the corridor.
const ONE_SIDE_UP_TO: usize = 3;
/// The smallest building with near-duplicate rooms.
pub const DUPLICATES_FROM: usize = 4;
/// Free floor kept in front of a door inside its room (metres from the door wall, and beside
/// the opening): furniture never blocks the way in.
const DOOR_KEEP_OUT_DEPTH: f64 = 0.8;
const DOOR_KEEP_OUT_SIDE: f64 = 0.4;
/// Wall left between a door and the room's corner (metres).
const DOOR_CORNER_MARGIN: f64 = 0.35;

/// Which side of the corridor (which runs along x) a room is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// y > 0: the door is in the room's y- wall.
    North,
    /// y < 0: the door is in the room's y+ wall.
    South,
}

/// One room in its own frame: its inside is `[-hx, hx] x [-hy, hy] x [0, height]`.
#[derive(Debug, Clone, PartialEq)]
pub struct RoomPlan {
    pub side: Side,
    /// (hx, hy): half the floor's extent along the corridor (x) and across it (y).
    pub half_extent: [f64; 2],
    pub height: f64,
    /// x of the door's centre in the room's frame.
    pub door_offset: f64,
    /// Furniture boxes in the room's frame.
    pub furniture: Vec<Aabb>,
    /// Seed of the room's textures (walls, floor, ceiling, furniture).
    pub style_seed: u64,
    /// The room this one copies (size, door, furniture, look), if any.
    pub duplicate_of: Option<usize>,
}

/// The whole building before placement.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildingPlan {
    pub wall_thickness: f64,
    pub corridor_width: f64,
    pub corridor_height: f64,
    pub corridor_style_seed: u64,
    /// North rooms first (in order along +x), then south rooms (in order along +x).
    pub rooms: Vec<RoomPlan>,
}

impl RoomPlan {
    /// The room's inside in its own frame.
    pub fn local_bounds(&self) -> Aabb {
        let [hx, hy] = self.half_extent;
        Aabb {
            min: [-hx, -hy, 0.0],
            max: [hx, hy, self.height],
        }
    }

    /// y of the wall with the door, in the room's frame.
    pub fn door_wall_y(&self) -> f64 {
        match self.side {
            Side::North => -self.half_extent[1],
            Side::South => self.half_extent[1],
        }
    }
}

/// How many rooms go north of the corridor (the rest go south).
pub fn north_rooms(rooms: usize) -> usize {
    if rooms <= ONE_SIDE_UP_TO {
        rooms
    } else {
        rooms.div_ceil(2)
    }
}

/// Pairs of near-duplicate rooms in a building of `rooms` rooms: one from 4 rooms, one more
/// per 6 rooms beyond.
pub fn duplicate_pairs(rooms: usize) -> usize {
    if rooms < DUPLICATES_FROM {
        0
    } else {
        1 + (rooms - DUPLICATES_FROM) / 6
    }
}

/// Furniture of a room of half extent (hx, hy) and height-free plan: cabinets, shelves and a
/// sofa against the walls (never in front of the door), a table with an object on it near the
/// centre, leaving a ring of free space for the cameras as the single room does.
fn furnish([hx, hy]: [f64; 2], door_x: f64, door_wall_y: f64, rng: &mut ChaCha8Rng) -> Vec<Aabb> {
    let keep_out = {
        let (x0, x1) = (
            door_x - DOOR_WIDTH / 2.0 - DOOR_KEEP_OUT_SIDE,
            door_x + DOOR_WIDTH / 2.0 + DOOR_KEEP_OUT_SIDE,
        );
        let (y0, y1) = if door_wall_y < 0.0 {
            (door_wall_y, door_wall_y + DOOR_KEEP_OUT_DEPTH)
        } else {
            (door_wall_y - DOOR_KEEP_OUT_DEPTH, door_wall_y)
        };
        Aabb {
            min: [x0, y0, 0.0],
            max: [x1, y1, DOOR_HEIGHT],
        }
    };
    // The table near the centre never reaches the keep-out: at most 0.3 hy from the centre,
    // and hy >= 1.5 m.
    furniture::furnish([hx, hy], Some(&keep_out), rng)
}

fn draw_room(side: Side, rng: &mut ChaCha8Rng) -> RoomPlan {
    // A 4-6 m by 3-5 m floor, its long side along or across the corridor.
    let long = rng.gen_range(4.0..6.0) / 2.0;
    let short = rng.gen_range(3.0..5.0) / 2.0;
    let half_extent = if rng.gen_bool(0.5) {
        [long, short]
    } else {
        [short, long]
    };
    let height = rng.gen_range(2.5..3.0);
    let door_room = half_extent[0] - DOOR_WIDTH / 2.0 - DOOR_CORNER_MARGIN;
    let door_offset = rng.gen_range(-door_room..door_room);
    let style_seed = rng.gen::<u32>() as u64;
    let door_wall_y = match side {
        Side::North => -half_extent[1],
        Side::South => half_extent[1],
    };
    let furniture = furnish(half_extent, door_offset, door_wall_y, rng);
    RoomPlan {
        side,
        half_extent,
        height,
        door_offset,
        furniture,
        style_seed,
        duplicate_of: None,
    }
}

/// Draws a building of `rooms` rooms (1..=[`MAX_ROOMS`], checked by the caller).
pub fn draw(rooms: usize, rng: &mut ChaCha8Rng) -> BuildingPlan {
    let wall_thickness = rng.gen_range(0.1..0.15);
    let corridor_width = rng.gen_range(1.5..2.0);
    let corridor_height = rng.gen_range(2.5..2.8);
    let corridor_style_seed = rng.gen::<u32>() as u64;
    let north = north_rooms(rooms);
    let mut plans: Vec<RoomPlan> = (0..rooms)
        .map(|i| draw_room(if i < north { Side::North } else { Side::South }, rng))
        .collect();
    // Near-duplicates: each pair on one side (a pure translation maps one room onto the
    // other), the lower id the original; sides alternate from a drawn start.
    let mut paired = vec![false; rooms];
    let mut side = if rng.gen_bool(0.5) {
        Side::North
    } else {
        Side::South
    };
    for _ in 0..duplicate_pairs(rooms) {
        let free_on = |s: Side, paired: &[bool]| -> Vec<usize> {
            (0..rooms)
                .filter(|&i| plans[i].side == s && !paired[i])
                .collect()
        };
        let mut free = free_on(side, &paired);
        if free.len() < 2 {
            side = if side == Side::North {
                Side::South
            } else {
                Side::North
            };
            free = free_on(side, &paired);
        }
        if free.len() < 2 {
            break;
        }
        let a = free.swap_remove(rng.gen_range(0..free.len()));
        let b = free[rng.gen_range(0..free.len())];
        let (original, copy) = (a.min(b), a.max(b));
        paired[original] = true;
        paired[copy] = true;
        let mut twin = plans[original].clone();
        twin.duplicate_of = Some(original);
        plans[copy] = twin;
        side = if side == Side::North {
            Side::South
        } else {
            Side::North
        };
    }
    BuildingPlan {
        wall_thickness,
        corridor_width,
        corridor_height,
        corridor_style_seed,
        rooms: plans,
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    #[test]
    fn sizes_doors_and_duplicates_follow_the_rules() {
        for seed in 0..20 {
            let n = 1 + seed as usize % 14;
            let plan = draw(n, &mut ChaCha8Rng::seed_from_u64(seed));
            assert_eq!(plan.rooms.len(), n);
            assert!((0.1..0.15).contains(&plan.wall_thickness));
            assert!((1.5..2.0).contains(&plan.corridor_width));
            let mut copies = 0;
            for (i, r) in plan.rooms.iter().enumerate() {
                let mut sides = [2.0 * r.half_extent[0], 2.0 * r.half_extent[1]];
                sides.sort_by(f64::total_cmp);
                assert!((3.0..5.0).contains(&sides[0]) && (4.0..6.0).contains(&sides[1]));
                assert!((2.5..3.0).contains(&r.height));
                assert!(r.door_offset.abs() + DOOR_WIDTH / 2.0 < r.half_extent[0]);
                if let Some(o) = r.duplicate_of {
                    copies += 1;
                    assert!(o < i && plan.rooms[o].side == r.side);
                    let orig = &plan.rooms[o];
                    assert_eq!(
                        (orig.half_extent, orig.furniture.clone(), orig.style_seed),
                        (r.half_extent, r.furniture.clone(), r.style_seed)
                    );
                }
                let bounds = r.local_bounds();
                for b in &r.furniture {
                    for a in 0..3 {
                        assert!(b.min[a] >= bounds.min[a] - 1e-9 && b.max[a] <= bounds.max[a]);
                    }
                }
            }
            assert_eq!(copies, duplicate_pairs(n), "seed {seed}, {n} rooms");
        }
    }
}
