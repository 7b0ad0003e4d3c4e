//! The analytic geometry of the synthetic building: rooms placed side by side along a
//! corridor (see [`super::building_plan`]), separated by walls with thickness, each joined to
//! the corridor by a door opening. A camera in one room sees the others only through doors.
//!
//! The free space is a few boxes: the corridor, every room's inside and every door opening
//! (through the wall's thickness), joined at portals (a door's faces toward its room and the
//! corridor), holding the furniture. A ray is cast as in the single room, one free box at a
//! time: the first furniture box it enters, else where it leaves the free box, which is a wall
//! unless that point lies in a portal, where the ray goes on in the next box. The solid is also
//! kept as boxes, the building's outer block minus the free boxes cut into disjoint boxes
//! (walls with door gaps, floor and ceiling slabs) plus the furniture, for the signed
//! distance, exact in free space (the distance to a union of boxes is the least distance to
//! one). The tests check that the two agree.
//!
//! Each visible surface belongs to the room or the corridor whose free space it faces: its
//! [`SurfaceId`] says which, and which of that space's surfaces it is, numbered as in the
//! single [`super::geometry::Room`] (walls, floor and ceiling 0..6, then six per furniture
//! box), so that a room's textures are a function of its own frame and a duplicated room's walls
//! look the same as its original's.
//!
//! World axes: z up, floor at z = 0, the corridor along x from x = 0, centred on y = 0; rooms
//! north of it have y > 0.

use nalgebra::{Point3, Vector3};

use super::building_plan::{BuildingPlan, RoomPlan, Side, DOOR_HEIGHT, DOOR_WIDTH};
use super::bvh::Bvh;
use super::geometry::{enter_box, face_normal, Aabb, Hit, Room, SurfaceId};
use super::scene_geometry::SceneGeometry;

/// Thickness of the floor under and the slab above the building (metres): never seen.
const SLAB: f64 = 0.2;
/// Surface ids per room (and for the corridor): 6 for the room's walls, floor and ceiling,
/// 6 per furniture box.
pub const SURFACES_PER_SPACE: u32 = 64;
/// The most free boxes a ray crosses: room, door, corridor, door, room.
const MAX_CELLS_PER_RAY: usize = 8;

/// A room placed in the building.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildingRoom {
    pub id: usize,
    /// The room as planned, in its own frame.
    pub plan: RoomPlan,
    /// Where the room's frame origin (floor centre) lies in the world.
    pub origin: [f64; 3],
    /// The room's inside in the world.
    pub bounds: Aabb,
    /// The door opening (through the wall between the room and the corridor) in the world.
    pub door: Aabb,
}

impl BuildingRoom {
    /// The room alone, in its own frame, with its door closed: what the single-room camera
    /// rules see (it is never less free than the room in the building).
    pub fn local_room(&self) -> Room {
        Room {
            bounds: self.plan.local_bounds(),
            boxes: self.plan.furniture.clone(),
        }
    }

    /// A point of the room's frame in the world.
    pub fn to_world(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::new(
            p.x + self.origin[0],
            p.y + self.origin[1],
            p.z + self.origin[2],
        )
    }

    /// A box of the room's frame in the world.
    pub fn box_to_world(&self, b: &Aabb) -> Aabb {
        Aabb {
            min: [0, 1, 2].map(|a| b.min[a] + self.origin[a]),
            max: [0, 1, 2].map(|a| b.max[a] + self.origin[a]),
        }
    }
}

/// The free space a surface faces: it wears that space's textures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Space {
    Room(usize),
    Corridor,
}

/// One free box: the corridor, a room's inside or a door opening.
#[derive(Debug, Clone, PartialEq)]
struct Cell {
    bounds: Aabb,
    /// Whose surfaces its walls are (a door's are its room's).
    space: Space,
    /// Its furniture: a range of `Building::furniture`.
    furniture: std::ops::Range<usize>,
    /// Portals: (face of this box in the face order of [`SurfaceId`], the cell beyond).
    portals: Vec<(u32, usize)>,
}

/// The building's exact geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct Building {
    pub rooms: Vec<BuildingRoom>,
    /// The corridor's inside.
    pub corridor: Aabb,
    pub corridor_style_seed: u64,
    pub wall_thickness: f64,
    /// The outer block: everything lies inside it.
    pub extent: Aabb,
    /// Free boxes: the corridor (0), then per room its inside (1 + 2 id) and door (2 + 2 id).
    cells: Vec<Cell>,
    /// Every room's furniture in the world, room by room; with each box the room and the
    /// box's index in that room.
    furniture: Vec<(Aabb, usize, u32)>,
    /// The solid: structure boxes, then the furniture.
    solids: Vec<Aabb>,
    bvh: Bvh,
    /// Per side, room ids in order along x (for the room of a point).
    rows: [Vec<usize>; 2],
}

/// `a` minus `b` as up to six disjoint boxes (slabs below and above `b` along x, then y, then
/// z); `[a]` when they do not overlap.
fn subtract(a: &Aabb, b: &Aabb) -> Vec<Aabb> {
    if (0..3).any(|i| b.min[i] >= a.max[i] || b.max[i] <= a.min[i]) {
        return vec![*a];
    }
    let mut out = Vec::new();
    let mut rest = *a;
    for axis in 0..3 {
        if b.min[axis] > rest.min[axis] {
            let mut lower = rest;
            lower.max[axis] = b.min[axis];
            out.push(lower);
            rest.min[axis] = b.min[axis];
        }
        if b.max[axis] < rest.max[axis] {
            let mut upper = rest;
            upper.min[axis] = b.max[axis];
            out.push(upper);
            rest.max[axis] = b.max[axis];
        }
    }
    out
}

/// The ray parameter at which a ray inside `b` leaves it, and through which face (the face
/// order of [`SurfaceId`]); `None` for a zero direction.
#[inline]
fn exit_box(b: &Aabb, o: &Point3<f64>, d: &Vector3<f64>) -> Option<(f64, u32)> {
    let mut best = (f64::INFINITY, 0u32);
    for a in 0..3 {
        if d[a] == 0.0 {
            continue;
        }
        let (bound, face) = if d[a] > 0.0 {
            (b.max[a], 2 * a as u32 + 1)
        } else {
            (b.min[a], 2 * a as u32)
        };
        let t = (bound - o[a]) / d[a];
        if t < best.0 {
            best = (t, face);
        }
    }
    best.0.is_finite().then_some(best)
}

/// Whether `p` lies within `b` on the two axes other than `axis` (inclusive).
#[inline]
fn within_across(b: &Aabb, p: &Point3<f64>, axis: usize) -> bool {
    (0..3).all(|a| a == axis || (p[a] >= b.min[a] && p[a] <= b.max[a]))
}

impl Building {
    /// Places the planned rooms along the corridor and builds the free boxes and the solids.
    pub fn from_plan(plan: &BuildingPlan) -> Self {
        let t = plan.wall_thickness;
        let half_corridor = plan.corridor_width / 2.0;
        let mut cursor = [0.0f64; 2];
        let mut rows: [Vec<usize>; 2] = [Vec::new(), Vec::new()];
        let mut rooms = Vec::with_capacity(plan.rooms.len());
        for (id, rp) in plan.rooms.iter().enumerate() {
            let row = usize::from(rp.side == Side::South);
            let [hx, hy] = rp.half_extent;
            let origin_y = match rp.side {
                Side::North => half_corridor + t + hy,
                Side::South => -(half_corridor + t + hy),
            };
            let origin = [cursor[row] + hx, origin_y, 0.0];
            let bounds = Aabb {
                min: [origin[0] - hx, origin[1] - hy, 0.0],
                max: [origin[0] + hx, origin[1] + hy, rp.height],
            };
            cursor[row] = bounds.max[0] + t;
            let door_x = origin[0] + rp.door_offset;
            // The opening spans exactly the wall between the corridor and the room.
            let (y0, y1) = match rp.side {
                Side::North => (half_corridor, bounds.min[1]),
                Side::South => (bounds.max[1], -half_corridor),
            };
            let door = Aabb {
                min: [door_x - DOOR_WIDTH / 2.0, y0, 0.0],
                max: [door_x + DOOR_WIDTH / 2.0, y1, DOOR_HEIGHT],
            };
            rows[row].push(id);
            rooms.push(BuildingRoom {
                id,
                plan: rp.clone(),
                origin,
                bounds,
                door,
            });
        }
        let length = rooms.iter().map(|r| r.bounds.max[0]).fold(0.0f64, f64::max);
        let corridor = Aabb {
            min: [0.0, -half_corridor, 0.0],
            max: [length, half_corridor, plan.corridor_height],
        };
        let top = rooms
            .iter()
            .map(|r| r.bounds.max[2])
            .fold(corridor.max[2], f64::max);
        let north = rooms
            .iter()
            .map(|r| r.bounds.max[1])
            .fold(corridor.max[1], f64::max);
        let south = rooms
            .iter()
            .map(|r| r.bounds.min[1])
            .fold(corridor.min[1], f64::min);
        let extent = Aabb {
            min: [-t, south - t, -SLAB],
            max: [length + t, north + t, top + SLAB],
        };

        // Free boxes and their portals: a north door's y- face opens to the corridor and its
        // y+ face to its room (the other way round in the south).
        let mut furniture = Vec::new();
        let mut cells = vec![Cell {
            bounds: corridor,
            space: Space::Corridor,
            furniture: 0..0,
            portals: Vec::new(),
        }];
        for r in &rooms {
            let (room_cell, door_cell) = (cells.len(), cells.len() + 1);
            let (to_corridor, to_room) = match r.plan.side {
                Side::North => (2, 3),
                Side::South => (3, 2),
            };
            let start = furniture.len();
            // Each furniture box takes six surface ids after the room's own six.
            debug_assert!(6 * (r.plan.furniture.len() as u32 + 1) <= SURFACES_PER_SPACE);
            for (i, f) in r.plan.furniture.iter().enumerate() {
                furniture.push((r.box_to_world(f), r.id, i as u32));
            }
            cells.push(Cell {
                bounds: r.bounds,
                space: Space::Room(r.id),
                furniture: start..furniture.len(),
                portals: vec![(to_corridor, door_cell)],
            });
            cells.push(Cell {
                bounds: r.door,
                space: Space::Room(r.id),
                furniture: 0..0,
                portals: vec![(to_corridor, 0), (to_room, room_cell)],
            });
            cells[0].portals.push((to_room, door_cell));
        }

        // The solid: the block minus every free box, as disjoint boxes, and the furniture.
        let mut solids = vec![extent];
        for cell in &cells {
            solids = solids
                .iter()
                .flat_map(|b| subtract(b, &cell.bounds))
                .collect();
        }
        solids.retain(|b| (0..3).all(|a| b.max[a] - b.min[a] > 1e-9));
        solids.extend(furniture.iter().map(|f| f.0));
        let bvh = Bvh::build(&solids);
        Self {
            rooms,
            corridor,
            corridor_style_seed: plan.corridor_style_seed,
            wall_thickness: t,
            extent,
            cells,
            furniture,
            solids,
            bvh,
            rows,
        }
    }

    /// Every solid box: structure (walls, slabs) and furniture, in the world.
    pub fn solids(&self) -> &[Aabb] {
        &self.solids
    }

    /// The room whose inside holds `p`, if any.
    pub fn room_at(&self, p: &Point3<f64>) -> Option<usize> {
        match self.cell_at(p)? {
            0 => None,
            c if c % 2 == 1 => Some((c - 1) / 2),
            _ => None,
        }
    }

    /// Whether `p` is in the corridor.
    pub fn in_corridor(&self, p: &Point3<f64>) -> bool {
        self.corridor.contains(p)
    }

    /// The free box holding `p` (boundaries inclusive), if any.
    fn cell_at(&self, p: &Point3<f64>) -> Option<usize> {
        if self.corridor.contains(p) {
            return Some(0);
        }
        let row = &self.rows[usize::from(p.y < 0.0)];
        // The last room of the row that starts (with its partition) before p.
        let k =
            row.partition_point(|&id| self.rooms[id].bounds.min[0] - self.wall_thickness <= p.x);
        let id = row[k.checked_sub(1)?];
        let r = &self.rooms[id];
        if r.bounds.contains(p) {
            Some(1 + 2 * id)
        } else if r.door.contains(p) {
            Some(2 + 2 * id)
        } else {
            None
        }
    }

    /// The index of a space in surface ids: rooms by id, then the corridor.
    pub fn space_index(&self, space: Space) -> u32 {
        match space {
            Space::Room(id) => id as u32,
            Space::Corridor => self.rooms.len() as u32,
        }
    }

    /// The space a surface belongs to and its number within that space (as in
    /// [`super::geometry::Room`]: 0..6 walls, floor, ceiling; then 6 per furniture box).
    pub fn surface_space(&self, surface: SurfaceId) -> (Space, u32) {
        let index = (surface / SURFACES_PER_SPACE) as usize;
        let local = surface % SURFACES_PER_SPACE;
        let space = if index < self.rooms.len() {
            Space::Room(index)
        } else {
            Space::Corridor
        };
        (space, local)
    }

    /// Where a space's frame origin lies (textures are evaluated in that frame).
    pub fn space_origin(&self, space: Space) -> [f64; 3] {
        match space {
            Space::Room(id) => self.rooms[id].origin,
            Space::Corridor => [0.0; 3],
        }
    }
}

impl SceneGeometry for Building {
    /// `None` when the origin is in no free box (inside a solid or outside the building), or
    /// when the wall ahead is not beyond `t_min`.
    fn raycast(&self, origin: &Point3<f64>, direction: &Vector3<f64>, t_min: f64) -> Option<Hit> {
        let mut cell = self.cell_at(origin)?;
        for _ in 0..MAX_CELLS_PER_RAY {
            let c = &self.cells[cell];
            // Furniture lies inside its room, so a box entered is entered before the exit.
            let mut best: Option<(f64, u32, usize)> = None;
            for (i, (b, _, _)) in self.furniture[c.furniture.clone()].iter().enumerate() {
                if let Some((t, face)) = enter_box(b, origin, direction) {
                    if t > t_min && best.is_none_or(|(bt, _, _)| t < bt) {
                        best = Some((t, face, c.furniture.start + i));
                    }
                }
            }
            if let Some((t, face, i)) = best {
                let (_, room, index) = self.furniture[i];
                return Some(Hit {
                    t,
                    point: origin + direction * t,
                    normal: face_normal(face),
                    surface: room as u32 * SURFACES_PER_SPACE + 6 + 6 * index + face,
                });
            }
            let (t, face) = exit_box(&c.bounds, origin, direction)?;
            let point = origin + direction * t;
            let axis = (face / 2) as usize;
            let next = c.portals.iter().find_map(|&(f, to)| {
                (f == face && within_across(&self.cells[to].bounds, &point, axis)).then_some(to)
            });
            match next {
                Some(to) => cell = to,
                None if t > t_min => {
                    // The wall's normal points back into this box, toward the viewer.
                    return Some(Hit {
                        t,
                        point,
                        normal: -face_normal(face),
                        surface: self.space_index(c.space) * SURFACES_PER_SPACE + face,
                    });
                }
                None => return None,
            }
        }
        None
    }

    fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        self.bvh
            .min_distance(p, |i| self.solids[i as usize].signed_distance(p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subtraction_tiles_the_difference() {
        let a = Aabb {
            min: [0.0, 0.0, 0.0],
            max: [4.0, 3.0, 2.0],
        };
        let b = Aabb {
            min: [1.0, -1.0, 0.5],
            max: [2.0, 1.0, 1.5],
        };
        let parts = subtract(&a, &b);
        let volume = |x: &Aabb| (0..3).map(|i| x.max[i] - x.min[i]).product::<f64>();
        let total: f64 = parts.iter().map(volume).sum();
        assert!((total - (24.0 - 1.0)).abs() < 1e-12, "{total}");
        // Disjoint: no two parts share volume.
        for (i, p) in parts.iter().enumerate() {
            for q in &parts[i + 1..] {
                assert!((0..3).any(|k| p.max[k] <= q.min[k] || q.max[k] <= p.min[k]));
            }
        }
        let away = Aabb {
            min: [5.0; 3],
            max: [6.0; 3],
        };
        assert_eq!(subtract(&a, &away), vec![a]);
    }
}
