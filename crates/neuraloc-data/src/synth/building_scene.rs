//! A synthetic RGB-D building with exact ground truth, for building-scale maps (submaps,
//! cross-room retrieval): the procedural building of [`super::building`] with its rooms'
//! textures, rendered along the walk of `building_trajectory` (a mapping pass and a
//! separate query pass through every room and the corridor), optionally with a depth sensor's
//! noise, all deterministic from a seed.
//!
//! [`SyntheticBuilding`] implements [`Dataset`] in memory like the single room's
//! [`super::SyntheticScene`]; [`SyntheticBuilding::write`] saves it in the own-data format with
//! `building.json` ([`BuildingMetadata`]: the rooms, their doors and duplicates, each frame's
//! room).

use std::path::Path;

use image::RgbImage;
use nalgebra::Point3;
use neuraloc_geometry::{Intrinsics, Pose};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::building::Building;
use super::building_metadata::{BuildingMetadata, FrameRecord, METADATA_FILE};
use super::building_plan::{self, MAX_ROOMS};
use super::building_trajectory::{self, WalkCounts, WalkFrame};
pub use super::building_trajectory::{CORRIDOR_END_CLEARANCE_M, CORRIDOR_METRES_PER_VIEW};
use super::default_intrinsics;
use super::depth_noise::DepthNoise;
use super::geometry::Hit;
use super::render::{self, Sampling};
use super::texture::{derived_seed, Textures};
use super::writer::write_own_data;
use crate::dataset::{Dataset, Format};
use crate::error::{DataError, Result};
use crate::formats::CameraConfig;
use crate::frame::{DepthEncoding, Frame, FrameInfo, FrameSource, Role};

/// Mapping views per room unless configured.
pub const DEFAULT_MAPPING_PER_ROOM: usize = 30;
/// The most views per room (mapping or query) a configuration may ask for.
pub const MAX_FRAMES_PER_ROOM: usize = 1000;
/// Image size unless configured: the demo's. A 12-room building has some 560 frames; at this
/// size they render in well under a minute on two cores (four times longer at 640x480).
pub const DEFAULT_SIZE: (u32, u32) = (320, 240);
/// Colour sampling unless configured: 2x2 samples where surfaces meet (silhouettes, corners),
/// one elsewhere. The busy textures would have a colour threshold supersample a third of the
/// pixels at 320x240 (13 levels) and cost 2.3 times as much; uniform 2x2 costs 3.4 times.
pub const DEFAULT_SAMPLING: Sampling = Sampling::Adaptive {
    colour_threshold: None,
};
/// Raw depth units per metre the building may use, finest first: the finest at which its
/// farthest possible surface (its diagonal) still fits in 16 bits is chosen.
const DEPTH_SCALES: [f64; 5] = [5000.0, 2000.0, 1000.0, 500.0, 200.0];

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct BuildingConfig {
    pub seed: u64,
    pub rooms: usize,
    pub mapping_per_room: usize,
    pub query_per_room: usize,
    /// Mapping views in the corridor; `None`: one per [`CORRIDOR_METRES_PER_VIEW`] of its
    /// length.
    pub corridor_mapping: Option<usize>,
    pub corridor_query: usize,
    pub k_colour: Intrinsics,
    pub k_depth: Intrinsics,
    /// Depth camera to colour camera (identity: registered).
    pub t_colour_depth: Pose,
    /// Colour samples per pixel along each axis where a pixel is supersampled (anti-aliasing;
    /// depth always uses the centre).
    pub supersampling: u32,
    /// Which pixels are supersampled.
    pub sampling: Sampling,
    /// The depth sensor's errors; `None`: exact depth.
    pub depth_noise: Option<DepthNoise>,
}

impl BuildingConfig {
    /// `rooms` rooms seen by registered colour and depth cameras of `width` x `height`:
    /// [`DEFAULT_MAPPING_PER_ROOM`] mapping views per room and half as many queries, a
    /// corridor view every [`CORRIDOR_METRES_PER_VIEW`] and a corridor query for every other
    /// room, 2x2 samples at surface edges ([`DEFAULT_SAMPLING`]), exact depth.
    pub fn new(seed: u64, rooms: usize, width: u32, height: u32) -> Self {
        let k = default_intrinsics(width, height);
        Self {
            seed,
            rooms,
            mapping_per_room: DEFAULT_MAPPING_PER_ROOM,
            query_per_room: DEFAULT_MAPPING_PER_ROOM / 2,
            corridor_mapping: None,
            corridor_query: (rooms + 2) / 2,
            k_colour: k,
            k_depth: k,
            t_colour_depth: Pose::identity(),
            supersampling: 2,
            sampling: DEFAULT_SAMPLING,
            depth_noise: None,
        }
    }

    pub fn with_frames_per_room(mut self, mapping: usize, query: usize) -> Self {
        self.mapping_per_room = mapping;
        self.query_per_room = query;
        self
    }

    pub fn with_corridor_frames(mut self, mapping: usize, query: usize) -> Self {
        self.corridor_mapping = Some(mapping);
        self.corridor_query = query;
        self
    }

    /// A colour camera different from the depth camera (e.g. another resolution or focal).
    pub fn with_colour_camera(mut self, k_colour: Intrinsics) -> Self {
        self.k_colour = k_colour;
        self
    }

    /// A depth camera displaced from the colour camera (`t_colour_depth`: depth to colour).
    pub fn with_extrinsic(mut self, t_colour_depth: Pose) -> Self {
        self.t_colour_depth = t_colour_depth;
        self
    }

    pub fn with_depth_noise(mut self, noise: Option<DepthNoise>) -> Self {
        self.depth_noise = noise;
        self
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(DataError::Setting(format!("synthetic building: {m}")));
        if !(1..=MAX_ROOMS).contains(&self.rooms) {
            return bad(format!(
                "rooms must be 1 to {MAX_ROOMS}, not {}",
                self.rooms
            ));
        }
        if !(1..=MAX_FRAMES_PER_ROOM).contains(&self.mapping_per_room) {
            return bad(format!(
                "mapping views per room must be 1 to {MAX_FRAMES_PER_ROOM}, not {}",
                self.mapping_per_room
            ));
        }
        for (what, n) in [
            ("query views per room", self.query_per_room),
            ("corridor mapping views", self.corridor_mapping.unwrap_or(0)),
            ("corridor query views", self.corridor_query),
        ] {
            if n > MAX_FRAMES_PER_ROOM {
                return bad(format!(
                    "{what} must be at most {MAX_FRAMES_PER_ROOM}, not {n}"
                ));
            }
        }
        for k in [&self.k_colour, &self.k_depth] {
            k.validate()
                .map_err(|e| DataError::Setting(format!("synthetic building camera: {e}")))?;
        }
        if self.supersampling == 0 || self.supersampling > 8 {
            return bad("supersampling must be 1..=8".into());
        }
        if let Sampling::Adaptive {
            colour_threshold: Some(t),
        } = self.sampling
        {
            if !(t.is_finite() && t >= 0.0) {
                return bad(format!("the colour threshold must be >= 0, not {t}"));
            }
        }
        if let Some(noise) = &self.depth_noise {
            noise.validate()?;
        }
        Ok(())
    }
}

/// A procedural building with its walk.
#[derive(Debug, Clone)]
pub struct SyntheticBuilding {
    config: BuildingConfig,
    building: Building,
    /// Per space (rooms by id, then the corridor).
    textures: Vec<Textures>,
    mapping: Vec<FrameInfo>,
    query: Vec<FrameInfo>,
    /// The room of every frame, mapping then query (`None`: the corridor).
    rooms_of_frames: Vec<Option<usize>>,
    encoding: DepthEncoding,
}

impl SyntheticBuilding {
    pub fn new(config: BuildingConfig) -> Result<Self> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let plan = building_plan::draw(config.rooms, &mut rng);
        let building = Building::from_plan(&plan);
        let walk = building_trajectory::generate(
            &building,
            WalkCounts {
                mapping_per_room: config.mapping_per_room,
                query_per_room: config.query_per_room,
                corridor_mapping: config.corridor_mapping,
                corridor_query: config.corridor_query,
            },
            &mut rng,
        );
        let diagonal = (0..3)
            .map(|a| (building.extent.max[a] - building.extent.min[a]).powi(2))
            .sum::<f64>()
            .sqrt();
        let scale = DEPTH_SCALES
            .into_iter()
            .find(|s| diagonal * s < 65000.0)
            .unwrap_or(DEPTH_SCALES[DEPTH_SCALES.len() - 1]);
        let encoding = DepthEncoding::new(scale, vec![0]);
        let make = |role: Role, offset: usize, i: usize, f: &WalkFrame| FrameInfo {
            name: format!("{}/frame-{i:06}", role.as_str()),
            role,
            sequence: role.as_str().to_string(),
            index: i,
            source: FrameSource::Synthetic { index: offset + i },
            pose: f.pose,
            k_colour: config.k_colour,
            k_depth: config.k_depth,
            t_colour_depth: config.t_colour_depth,
            depth_encoding: encoding.clone(),
        };
        let mapping: Vec<FrameInfo> = walk
            .mapping
            .iter()
            .enumerate()
            .map(|(i, f)| make(Role::Mapping, 0, i, f))
            .collect();
        let query = walk
            .query
            .iter()
            .enumerate()
            .map(|(i, f)| make(Role::Query, mapping.len(), i, f))
            .collect();
        let rooms_of_frames = walk
            .mapping
            .iter()
            .chain(&walk.query)
            .map(|f| f.room)
            .collect();
        let textures = building
            .rooms
            .iter()
            .map(|r| {
                let surfaces = 6 * (r.plan.furniture.len() + 1);
                match r.plan.duplicate_of {
                    // A near-duplicate: its original's walls, floor and ceiling, and furniture
                    // laid out the same but looking its own, as two offices of one building
                    // differ in what is in them.
                    Some(_) => Textures::with_detail(
                        r.plan.style_seed,
                        surfaces,
                        6,
                        derived_seed(r.plan.style_seed, r.id as u64 + 1),
                    ),
                    None => Textures::new(r.plan.style_seed, surfaces),
                }
            })
            .chain(std::iter::once(Textures::new(
                building.corridor_style_seed,
                6,
            )))
            .collect();
        Ok(Self {
            config,
            building,
            textures,
            mapping,
            query,
            rooms_of_frames,
            encoding,
        })
    }

    pub fn config(&self) -> &BuildingConfig {
        &self.config
    }

    /// The exact geometry.
    pub fn building(&self) -> &Building {
        &self.building
    }

    /// How raw depth is stored when written (its scale fits the building's size).
    pub fn depth_encoding(&self) -> &DepthEncoding {
        &self.encoding
    }

    /// The room a frame's camera is in (`None`: the corridor, or not a frame of this scene).
    pub fn room_of(&self, info: &FrameInfo) -> Option<usize> {
        self.check(info).ok().and_then(|i| self.rooms_of_frames[i])
    }

    /// What `building.json` holds.
    pub fn metadata(&self) -> BuildingMetadata {
        let frames = self
            .mapping
            .iter()
            .chain(&self.query)
            .zip(&self.rooms_of_frames)
            .map(|(f, &room)| FrameRecord {
                name: f.name.clone(),
                role: f.role,
                room,
            })
            .collect();
        BuildingMetadata::new(self.config.seed, &self.building, frames)
    }

    /// The colour of a surface point (before anti-aliasing): its space's texture, evaluated
    /// in that space's frame.
    pub fn surface_colour(&self, hit: &Hit) -> [f32; 3] {
        let (space, local) = self.building.surface_space(hit.surface);
        let o = self.building.space_origin(space);
        let p = Point3::new(hit.point.x - o[0], hit.point.y - o[1], hit.point.z - o[2]);
        self.textures[self.building.space_index(space) as usize].colour(local, &p, &hit.normal)
    }

    /// Exact z-depth (metres along the optical axis, row-major) seen by a camera.
    pub fn render_depth(&self, t_world_cam: &Pose, k: &Intrinsics) -> Vec<f32> {
        render::depth(&self.building, t_world_cam, k)
    }

    /// The colour image seen by a camera.
    pub fn render_colour(&self, t_world_cam: &Pose, k: &Intrinsics) -> RgbImage {
        let shade = |hit: &Hit| self.surface_colour(hit);
        match self.config.sampling {
            Sampling::Adaptive { colour_threshold } => {
                render::colour_adaptive(
                    &self.building,
                    &shade,
                    t_world_cam,
                    k,
                    self.config.supersampling,
                    colour_threshold,
                )
                .0
            }
            Sampling::Uniform => render::colour(
                &self.building,
                &shade,
                t_world_cam,
                k,
                self.config.supersampling,
            ),
        }
    }

    /// The depth a frame's sensor gives: exact, or with the configured noise.
    fn sensor_depth(&self, info: &FrameInfo, index: usize) -> Vec<f32> {
        match &self.config.depth_noise {
            None => self.render_depth(&info.pose_depth(), &info.k_depth),
            Some(noise) => {
                let exact =
                    render::depth_samples(&self.building, &info.pose_depth(), &info.k_depth);
                noise.apply(self.config.seed, index as u64, &exact)
            }
        }
    }

    /// The frame's colour and sensor depth; one ray per pixel serves both when the cameras
    /// coincide and the colour is rendered adaptively.
    fn render_frame(&self, info: &FrameInfo, index: usize) -> (RgbImage, Vec<f32>) {
        let registered = info.k_colour == info.k_depth && info.t_colour_depth == Pose::identity();
        match self.config.sampling {
            Sampling::Adaptive { colour_threshold } if registered => {
                let shade = |hit: &Hit| self.surface_colour(hit);
                let (colour, exact) = render::colour_adaptive(
                    &self.building,
                    &shade,
                    &info.pose,
                    &info.k_colour,
                    self.config.supersampling,
                    colour_threshold,
                );
                let depth = match &self.config.depth_noise {
                    None => exact.depth,
                    Some(noise) => noise.apply(self.config.seed, index as u64, &exact),
                };
                (colour, depth)
            }
            _ => (
                self.render_colour(&info.pose, &info.k_colour),
                self.sensor_depth(info, index),
            ),
        }
    }

    fn check(&self, info: &FrameInfo) -> Result<usize> {
        let FrameSource::Synthetic { index } = info.source else {
            return Err(DataError::ForeignFrame {
                name: info.name.clone(),
                detail: "a file-based frame given to a synthetic building".into(),
            });
        };
        let own = self.mapping.iter().chain(&self.query).nth(index);
        if own.map(|f| f.name == info.name && f.pose == info.pose) != Some(true) {
            return Err(DataError::ForeignFrame {
                name: info.name.clone(),
                detail: format!(
                    "not a frame of the synthetic building with seed {}",
                    self.config.seed
                ),
            });
        }
        Ok(index)
    }

    /// Writes the building in the own-data format (`camera.toml`, frames, `mapping.txt`,
    /// `query.txt`) with `building.json` into `dir`, which is created.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let cameras = CameraConfig::from_cameras(
            self.config.k_colour,
            self.config.k_depth,
            &self.config.t_colour_depth,
            &self.encoding,
        );
        let metadata = self.metadata().to_json().into_bytes();
        write_own_data(self, dir, &cameras, &[(METADATA_FILE, metadata)])
    }
}

impl Dataset for SyntheticBuilding {
    fn format(&self) -> Format {
        Format::Synthetic
    }
    fn root(&self) -> Option<&Path> {
        None
    }
    fn mapping(&self) -> &[FrameInfo] {
        &self.mapping
    }
    fn query(&self) -> &[FrameInfo] {
        &self.query
    }
    fn load(&self, info: &FrameInfo) -> Result<Frame> {
        let index = self.check(info)?;
        let (colour, depth) = self.render_frame(info, index);
        Ok(Frame {
            info: info.clone(),
            colour,
            depth,
        })
    }
    fn load_depth(&self, info: &FrameInfo) -> Result<Vec<f32>> {
        let index = self.check(info)?;
        Ok(self.sensor_depth(info, index))
    }
    fn load_colour(&self, info: &FrameInfo) -> Result<RgbImage> {
        self.check(info)?;
        Ok(self.render_colour(&info.pose, &info.k_colour))
    }
}
