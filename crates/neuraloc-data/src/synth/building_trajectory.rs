//! The camera walk through the synthetic building: in every room the single room's mapping
//! loop and its query views between the mapping views (the same rules: clearance from walls
//! and furniture, no optical axis stuck against a near wall), run on the room alone in its own
//! frame and carried into the world; in the corridor stations along it (one every
//! [`CORRIDOR_METRES_PER_VIEW`]) looking up and down the corridor at varied headings (so the
//! doors are seen at an angle), with query views half-way between them. The frames are
//! ordered as a walk: along the corridor, into each room as its door comes up.

use nalgebra::{Point3, Translation3, Vector3};
use neuraloc_geometry::Pose;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::building::Building;
use super::scene_geometry::SceneGeometry;
use super::trajectory::{self, look_at, CLEARANCE, MIN_VIEW_DISTANCE};

/// One camera of the walk.
#[derive(Debug, Clone, PartialEq)]
pub struct WalkFrame {
    /// Camera-to-world pose (OpenCV axes).
    pub pose: Pose,
    /// The room the camera is in; `None` in the corridor.
    pub room: Option<usize>,
}

/// The mapping pass and the query pass.
#[derive(Debug, Clone, PartialEq)]
pub struct Walk {
    pub mapping: Vec<WalkFrame>,
    pub query: Vec<WalkFrame>,
}

/// How many views to take where.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WalkCounts {
    pub mapping_per_room: usize,
    pub query_per_room: usize,
    /// `None`: one per [`CORRIDOR_METRES_PER_VIEW`] of the corridor.
    pub corridor_mapping: Option<usize>,
    pub corridor_query: usize,
}

/// Metres of corridor per mapping view unless configured. The views alternate between
/// looking up and down the corridor, so each direction is seen every 1.5 m and a query
/// half-way between two views stands 0.4 m from a view looking its way. With one view per room
/// (2.3 m of corridor), every query of the 12-room benchmark building's corridor (seed 7, 2000
/// iterations) stood 1.1 m from the nearest view looking its way, and all 7 missed 5 cm (poses
/// up to metres off along the corridor); with one per 0.75 m, 5 of 7 are within 5 cm.
pub const CORRIDOR_METRES_PER_VIEW: f64 = 0.75;

/// How far the corridor's cameras stand from its ends (metres): the cameras' clearance from any
/// surface and as much again, so that a view at the end still sees down the corridor.
pub const CORRIDOR_END_CLEARANCE_M: f64 = CLEARANCE + 0.3;

/// The corridor's mapping views unless configured: one per [`CORRIDOR_METRES_PER_VIEW`] of the
/// stretch the cameras may stand in, at least two (one each way).
fn default_corridor_views(building: &Building) -> usize {
    let (x0, x1, _) = corridor_room(building);
    (((x1 - x0) / CORRIDOR_METRES_PER_VIEW).ceil() as usize).max(2)
}

/// A corridor view before it is turned into a pose.
#[derive(Debug, Clone, Copy)]
struct Station {
    x: f64,
    y: f64,
    height: f64,
    /// +1: looking along +x, -1: along -x.
    direction: f64,
    yaw: f64,
    /// Height of the point looked at, 3 m ahead.
    target_height: f64,
    roll: f64,
}

/// The corridor's free stretch for camera centres (x range) and half width (|y| bound).
fn corridor_room(building: &Building) -> (f64, f64, f64) {
    let c = &building.corridor;
    let margin = CORRIDOR_END_CLEARANCE_M;
    let (x0, x1) = (
        c.min[0] + margin,
        (c.max[0] - margin).max(c.min[0] + margin),
    );
    let half_width = (0.5 * (c.max[1] - c.min[1]) - CLEARANCE - 0.05).max(0.0);
    (x0, x1, half_width)
}

fn station_pose(building: &Building, s: &Station, rng: &mut ChaCha8Rng) -> Pose {
    let c = &building.corridor;
    let mut eye = Point3::new(s.x, s.y, s.height.clamp(0.9, c.max[2] - CLEARANCE - 0.2));
    // Toward the corridor's axis until clear (the stations are drawn clear; this is a guard).
    while !building.is_free(&eye, CLEARANCE) && eye.y.abs() > 0.01 {
        eye.y *= 0.8;
    }
    let pose_at = |yaw: f64| {
        let a = if s.direction > 0.0 {
            0.0
        } else {
            std::f64::consts::PI
        } + yaw;
        let target = Point3::new(
            eye.x + 3.0 * a.cos(),
            eye.y + 3.0 * a.sin(),
            s.target_height,
        );
        look_at(eye, target, s.roll)
    };
    let mut yaw = s.yaw;
    for _ in 0..20 {
        let pose = pose_at(yaw);
        let axis = pose.rotation * Vector3::z();
        if building
            .raycast(&eye, &axis, 0.0)
            .is_some_and(|h| h.t >= MIN_VIEW_DISTANCE)
        {
            return pose;
        }
        yaw = rng.gen_range(-0.6..0.6);
    }
    // Straight along the corridor, toward its longer part: always a long view.
    pose_at(0.0)
}

/// Mapping stations spread along the corridor, alternately looking up and down it (toward
/// its longer part near the ends).
fn corridor_stations(building: &Building, n: usize, rng: &mut ChaCha8Rng) -> Vec<Station> {
    let (x0, x1, half_width) = corridor_room(building);
    let step = (x1 - x0) / n.max(1) as f64;
    (0..n)
        .map(|i| {
            let x =
                (x0 + (i as f64 + 0.5) * step + rng.gen_range(-0.15..0.15) * step).clamp(x0, x1);
            let mut direction = if i % 2 == 0 { 1.0 } else { -1.0 };
            let ahead = if direction > 0.0 {
                building.corridor.max[0] - x
            } else {
                x - building.corridor.min[0]
            };
            if ahead < 2.0 {
                direction = -direction;
            }
            Station {
                x,
                y: rng.gen_range(-1.0..1.0) * half_width,
                height: rng.gen_range(1.2..1.7),
                direction,
                yaw: rng.gen_range(-0.6..0.6),
                target_height: rng.gen_range(0.9..1.6),
                roll: rng.gen_range(-0.05..0.05),
            }
        })
        .collect()
}

/// A query station half-way between mapping stations `k` and `k + 1` (or beyond the last),
/// looking the way station `k` looks, with its own height, heading and roll.
fn query_station(building: &Building, map: &[Station], k: usize, rng: &mut ChaCha8Rng) -> Station {
    let (x0, x1, half_width) = corridor_room(building);
    let s = map[k];
    let next_x = map.get(k + 1).map_or(s.x + 0.8, |n| n.x);
    Station {
        x: (0.5 * (s.x + next_x)).clamp(x0, x1),
        y: (s.y + rng.gen_range(-0.15..0.15)).clamp(-half_width, half_width),
        height: s.height + rng.gen_range(-0.15..0.15),
        direction: s.direction,
        yaw: s.yaw + rng.gen_range(-0.2..0.2),
        target_height: s.target_height + rng.gen_range(-0.2..0.2),
        roll: rng.gen_range(-0.1..0.1),
    }
}

/// Orders the rooms' and the corridor's frames as one walk: corridor frames up to a room's
/// door, then that room's frames, rooms in the order their doors come along the corridor.
fn as_walk(
    building: &Building,
    rooms: Vec<Vec<WalkFrame>>,
    corridor: Vec<(f64, WalkFrame)>,
) -> Vec<WalkFrame> {
    let mut order: Vec<usize> = (0..building.rooms.len()).collect();
    let door_x = |id: usize| {
        let d = &building.rooms[id].door;
        0.5 * (d.min[0] + d.max[0])
    };
    order.sort_by(|&a, &b| door_x(a).total_cmp(&door_x(b)).then(a.cmp(&b)));
    let mut corridor = corridor.into_iter().peekable();
    let mut rooms: Vec<Option<Vec<WalkFrame>>> = rooms.into_iter().map(Some).collect();
    let mut walk = Vec::new();
    for id in order {
        while let Some((_, f)) = corridor.next_if(|(x, _)| *x <= door_x(id)) {
            walk.push(f);
        }
        walk.extend(rooms[id].take().unwrap_or_default());
    }
    walk.extend(corridor.map(|(_, f)| f));
    walk
}

/// The walk through `building`, drawn from `rng`.
pub fn generate(building: &Building, counts: WalkCounts, rng: &mut ChaCha8Rng) -> Walk {
    let mut room_map = Vec::with_capacity(building.rooms.len());
    let mut room_query = Vec::with_capacity(building.rooms.len());
    for room in &building.rooms {
        let local = room.local_room();
        let (map, query) =
            trajectory::generate(&local, counts.mapping_per_room, counts.query_per_room, rng);
        let to_world = |poses: Vec<Pose>| -> Vec<WalkFrame> {
            poses
                .into_iter()
                .map(|p| WalkFrame {
                    pose: Pose::from_parts(
                        Translation3::from(
                            room.to_world(&Point3::from(p.translation.vector)).coords,
                        ),
                        p.rotation,
                    ),
                    room: Some(room.id),
                })
                .collect()
        };
        room_map.push(to_world(map));
        room_query.push(to_world(query));
    }
    let views = counts
        .corridor_mapping
        .unwrap_or_else(|| default_corridor_views(building));
    let stations = corridor_stations(building, views, rng);
    let corridor_map: Vec<(f64, WalkFrame)> = stations
        .iter()
        .map(|s| {
            let pose = station_pose(building, s, rng);
            (s.x, WalkFrame { pose, room: None })
        })
        .collect();
    let corridor_query: Vec<(f64, WalkFrame)> = if stations.is_empty() {
        Vec::new()
    } else {
        (0..counts.corridor_query)
            .map(|j| {
                let k = j * stations.len() / counts.corridor_query;
                let s = query_station(building, &stations, k, rng);
                let pose = station_pose(building, &s, rng);
                (s.x, WalkFrame { pose, room: None })
            })
            .collect()
    };
    Walk {
        mapping: as_walk(building, room_map, corridor_map),
        query: as_walk(building, room_query, corridor_query),
    }
}
