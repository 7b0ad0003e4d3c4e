//! `building.json`, written beside a synthetic building's frames: per room its id, side of
//! the corridor, inside (world bounds), frame origin, door opening, which room it duplicates
//! (if any), its texture seed and its furniture (in its own frame, so that duplicates compare
//! equal); the corridor's bounds; per frame its name, role and the room its camera is in
//! (`null` in the corridor). What later code needs to score retrieval by room (the wrong-submap
//! rate) without the geometry.
//!
//! Written and read with `serde_json` through the structs' derived traits (reading is exact
//! to the last bit with its `float_roundtrip` feature).

use serde::{Deserialize, Serialize};

use super::building::Building;
use super::building_plan::{Side, DOOR_HEIGHT, DOOR_WIDTH};
use super::geometry::Aabb;
use crate::frame::Role;

/// The metadata file's name in a building's folder.
pub const METADATA_FILE: &str = "building.json";
/// `format` of the file.
pub const METADATA_FORMAT: &str = "neuraloc-synthetic-building";
/// `version` of the file's schema.
pub const METADATA_VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildingMetadata {
    pub format: String,
    pub version: u32,
    pub seed: u64,
    pub wall_thickness: f64,
    pub door_width: f64,
    pub door_height: f64,
    /// The outer block of the building (world).
    pub extent: Aabb,
    pub corridor: CorridorRecord,
    pub rooms: Vec<RoomRecord>,
    /// Mapping frames then query frames, in the order of `mapping.txt` and `query.txt`.
    pub frames: Vec<FrameRecord>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorridorRecord {
    /// The corridor's inside (world).
    pub bounds: Aabb,
    pub style_seed: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoomRecord {
    pub id: usize,
    pub side: Side,
    /// The room's inside (world).
    pub bounds: Aabb,
    /// The room's frame origin (floor centre) in the world: world = room frame + origin.
    pub origin: [f64; 3],
    /// The door opening through the wall to the corridor (world).
    pub door: Aabb,
    /// The room whose size, door, furniture and textures this one copies.
    pub duplicate_of: Option<usize>,
    pub style_seed: u64,
    /// Furniture boxes in the room's frame.
    pub furniture_local: Vec<Aabb>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub name: String,
    pub role: Role,
    /// The room the camera is in; `None` (`null`) in the corridor.
    pub room: Option<usize>,
}

impl BuildingMetadata {
    pub fn new(seed: u64, building: &Building, frames: Vec<FrameRecord>) -> Self {
        Self {
            format: METADATA_FORMAT.to_string(),
            version: METADATA_VERSION,
            seed,
            wall_thickness: building.wall_thickness,
            door_width: DOOR_WIDTH,
            door_height: DOOR_HEIGHT,
            extent: building.extent,
            corridor: CorridorRecord {
                bounds: building.corridor,
                style_seed: building.corridor_style_seed,
            },
            rooms: building
                .rooms
                .iter()
                .map(|r| RoomRecord {
                    id: r.id,
                    side: r.plan.side,
                    bounds: r.bounds,
                    origin: r.origin,
                    door: r.door,
                    duplicate_of: r.plan.duplicate_of,
                    style_seed: r.plan.style_seed,
                    furniture_local: r.plan.furniture.clone(),
                })
                .collect(),
            frames,
        }
    }

    /// The pairs (original, copy) of near-duplicate rooms.
    pub fn duplicates(&self) -> Vec<(usize, usize)> {
        self.rooms
            .iter()
            .filter_map(|r| r.duplicate_of.map(|o| (o, r.id)))
            .collect()
    }

    /// The file's text: pretty JSON (numbers as the shortest decimals that read back as the
    /// same f64).
    pub fn to_json(&self) -> String {
        let mut text = serde_json::to_string_pretty(self)
            .expect("plain structs of numbers and strings always serialise");
        text.push('\n');
        text
    }
}
