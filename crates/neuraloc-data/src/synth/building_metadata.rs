//! `building.json`, written beside a synthetic building's frames: per room its id, side of
//! the corridor, inside (world bounds), frame origin, door opening, which room it duplicates
//! (if any), its texture seed and its furniture (in its own frame, so that duplicates compare
//! equal); the corridor's bounds; per frame its name, role and the room its camera is in
//! (`null` in the corridor). What later code needs to score retrieval by room (the wrong-submap
//! rate) without the geometry.
//!
//! The structs derive serde's traits so that readers parse the file with `serde_json` (exact
//! to the last bit with its `float_roundtrip` feature: the numbers are written as the shortest
//! decimals that read back as the same f64); the writer is a few lines here because the data
//! crate does not depend on a JSON library (a test checks that `serde_json` reads it back).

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

    /// The file's text: pretty JSON, one line per frame.
    pub fn to_json(&self) -> String {
        let aabb = |b: &Aabb| {
            Json::Object(vec![
                ("min", Json::numbers(&b.min)),
                ("max", Json::numbers(&b.max)),
            ])
        };
        let opt = |v: Option<usize>| v.map_or(Json::Null, |v| Json::Int(v as u64));
        let side = |s: Side| {
            Json::Str(match s {
                Side::North => "north".into(),
                Side::South => "south".into(),
            })
        };
        let value = Json::Object(vec![
            ("format", Json::Str(self.format.clone())),
            ("version", Json::Int(self.version as u64)),
            ("seed", Json::Int(self.seed)),
            ("wall_thickness", Json::Num(self.wall_thickness)),
            ("door_width", Json::Num(self.door_width)),
            ("door_height", Json::Num(self.door_height)),
            ("extent", aabb(&self.extent)),
            (
                "corridor",
                Json::Object(vec![
                    ("bounds", aabb(&self.corridor.bounds)),
                    ("style_seed", Json::Int(self.corridor.style_seed)),
                ]),
            ),
            (
                "rooms",
                Json::Array(
                    self.rooms
                        .iter()
                        .map(|r| {
                            Json::Object(vec![
                                ("id", Json::Int(r.id as u64)),
                                ("side", side(r.side)),
                                ("bounds", aabb(&r.bounds)),
                                ("origin", Json::numbers(&r.origin)),
                                ("door", aabb(&r.door)),
                                ("duplicate_of", opt(r.duplicate_of)),
                                ("style_seed", Json::Int(r.style_seed)),
                                (
                                    "furniture_local",
                                    Json::Array(r.furniture_local.iter().map(aabb).collect()),
                                ),
                            ])
                        })
                        .collect(),
                ),
            ),
            (
                "frames",
                Json::Array(
                    self.frames
                        .iter()
                        .map(|f| {
                            Json::Object(vec![
                                ("name", Json::Str(f.name.clone())),
                                ("role", Json::Str(f.role.as_str().into())),
                                ("room", opt(f.room)),
                            ])
                        })
                        .collect(),
                ),
            ),
        ]);
        let mut out = String::new();
        value.write(&mut out, 0);
        out.push('\n');
        out
    }
}

/// Just enough JSON to write the metadata.
enum Json {
    Null,
    Int(u64),
    Num(f64),
    Str(String),
    Array(Vec<Json>),
    Object(Vec<(&'static str, Json)>),
}

impl Json {
    fn numbers(xs: &[f64]) -> Json {
        Json::Array(xs.iter().map(|&x| Json::Num(x)).collect())
    }

    /// Scalars and arrays of scalars go on one line.
    fn is_flat(&self) -> bool {
        match self {
            Json::Array(items) => items
                .iter()
                .all(|i| !matches!(i, Json::Array(_) | Json::Object(_))),
            Json::Object(_) => false,
            _ => true,
        }
    }

    fn write(&self, out: &mut String, indent: usize) {
        use std::fmt::Write;
        match self {
            Json::Null => out.push_str("null"),
            Json::Int(v) => {
                let _ = write!(out, "{v}");
            }
            // `{:?}` is the shortest text that reads back as the same f64 ("0.1", "2.0",
            // "1e-7"): all valid JSON numbers. The metadata has no infinities or NaNs.
            Json::Num(v) if v.is_finite() => {
                let _ = write!(out, "{v:?}");
            }
            Json::Num(_) => out.push_str("null"),
            Json::Str(s) => {
                out.push('"');
                for c in s.chars() {
                    match c {
                        '"' => out.push_str("\\\""),
                        '\\' => out.push_str("\\\\"),
                        c if (c as u32) < 0x20 => {
                            let _ = write!(out, "\\u{:04x}", c as u32);
                        }
                        c => out.push(c),
                    }
                }
                out.push('"');
            }
            Json::Array(items) => {
                let inline = self.is_flat();
                out.push('[');
                for (i, item) in items.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                        if inline {
                            out.push(' ');
                        }
                    }
                    if !inline {
                        newline(out, indent + 1);
                    }
                    item.write(out, indent + 1);
                }
                if !inline && !items.is_empty() {
                    newline(out, indent);
                }
                out.push(']');
            }
            Json::Object(members) => {
                // Objects of flat members (a box, a frame) go on one line.
                let inline = members.iter().all(|(_, v)| v.is_flat());
                out.push('{');
                for (i, (key, value)) in members.iter().enumerate() {
                    if i > 0 {
                        out.push(',');
                        if inline {
                            out.push(' ');
                        }
                    }
                    if !inline {
                        newline(out, indent + 1);
                    }
                    let _ = write!(out, "\"{key}\": ");
                    value.write(out, indent + 1);
                }
                if !inline && !members.is_empty() {
                    newline(out, indent);
                }
                out.push('}');
            }
        }
    }
}

fn newline(out: &mut String, indent: usize) {
    out.push('\n');
    for _ in 0..indent {
        out.push_str("  ");
    }
}
