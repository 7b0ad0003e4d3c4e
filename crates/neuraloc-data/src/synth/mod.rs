//! A synthetic RGB-D scene with exact ground truth: a procedural room (floor, ceiling, walls,
//! furniture boxes) with rich textures, ray-cast analytically to colour and depth at any
//! resolution, along a mapping trajectory and a separate query trajectory (queries sit between
//! mapping views), all deterministic from a seed; and a procedural building of such rooms
//! along a corridor ([`SyntheticBuilding`]), for building-scale maps.
//!
//! [`SyntheticScene`] implements [`Dataset`] in memory (frames are rendered on load, nothing
//! touches the disk); [`SyntheticScene::write`] saves it in the own-data format. The exact
//! geometry ([`Room::raycast`], [`Room::signed_distance`]) is public for tests of the field.
//! Both scenes' geometries implement [`SceneGeometry`], which the renderer ([`render`]) and the
//! own-data writer serve; either can add a depth sensor's noise ([`DepthNoise`]).

pub mod building;
pub mod building_metadata;
pub mod building_plan;
pub mod building_scene;
mod building_trajectory;
mod bvh;
pub mod depth_noise;
mod furniture;
pub mod geometry;
pub mod render;
pub mod scene_geometry;
pub mod texture;
mod trajectory;
mod writer;

use std::path::Path;

use image::RgbImage;
use neuraloc_geometry::{Intrinsics, Pose};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use building::{Building, BuildingRoom, Space};
pub use building_metadata::{BuildingMetadata, FrameRecord, RoomRecord, METADATA_FILE};
pub use building_plan::{Side, DOOR_HEIGHT, DOOR_WIDTH, MAX_ROOMS};
pub use building_scene::{
    BuildingConfig, SyntheticBuilding, CORRIDOR_END_CLEARANCE_M, CORRIDOR_METRES_PER_VIEW,
    MAX_FRAMES_PER_ROOM,
};
pub use depth_noise::{DepthNoise, Disparity};
pub use geometry::{Aabb, Hit, Room, SurfaceId};
pub use render::Sampling;
pub use scene_geometry::SceneGeometry;

use crate::dataset::{Dataset, Format};
use crate::error::{DataError, Result};
use crate::formats::CameraConfig;
use crate::frame::{DepthEncoding, Frame, FrameInfo, FrameSource, Role};

/// Raw depth units per metre when a synthetic scene is written to disk (0.2 mm steps; rooms
/// are small enough that the farthest surface stays below 65535 / 5000 = 13 m).
pub const DEPTH_SCALE: f64 = 5000.0;

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    pub seed: u64,
    pub mapping_frames: usize,
    pub query_frames: usize,
    pub k_colour: Intrinsics,
    pub k_depth: Intrinsics,
    /// Depth camera to colour camera (identity: registered, as a rendered dataset would be).
    pub t_colour_depth: Pose,
    /// Colour samples per pixel along each axis (anti-aliasing; depth always uses the centre).
    pub supersampling: u32,
    /// The depth sensor's errors; `None`: exact depth.
    pub depth_noise: Option<DepthNoise>,
}

/// A pinhole camera of the given size with a horizontal field of view of about 65 degrees.
pub fn default_intrinsics(width: u32, height: u32) -> Intrinsics {
    let fx = width as f64 / (2.0 * (65f64.to_radians() / 2.0).tan());
    Intrinsics {
        fx,
        fy: fx,
        cx: (width as f64 - 1.0) / 2.0,
        cy: (height as f64 - 1.0) / 2.0,
        width,
        height,
    }
}

impl SynthConfig {
    /// Registered colour and depth cameras of `width` x `height`.
    pub fn new(seed: u64, width: u32, height: u32) -> Self {
        let k = default_intrinsics(width, height);
        Self {
            seed,
            mapping_frames: 24,
            query_frames: 12,
            k_colour: k,
            k_depth: k,
            t_colour_depth: Pose::identity(),
            supersampling: 2,
            depth_noise: None,
        }
    }

    /// The small default for tests: 160x120, 24 mapping and 12 query frames.
    pub fn small(seed: u64) -> Self {
        Self::new(seed, 160, 120)
    }

    pub fn with_frames(mut self, mapping: usize, query: usize) -> Self {
        self.mapping_frames = mapping;
        self.query_frames = query;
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

    /// A depth sensor model applied to the rendered depth (`None`: exact depth).
    pub fn with_depth_noise(mut self, noise: Option<DepthNoise>) -> Self {
        self.depth_noise = noise;
        self
    }

    fn validate(&self) -> Result<()> {
        if let Some(noise) = &self.depth_noise {
            noise.validate()?;
        }
        for k in [&self.k_colour, &self.k_depth] {
            k.validate()
                .map_err(|e| DataError::Setting(format!("synthetic camera: {e}")))?;
        }
        if self.mapping_frames == 0 {
            return Err(DataError::Setting(
                "a synthetic scene needs mapping frames".into(),
            ));
        }
        if self.supersampling == 0 || self.supersampling > 8 {
            return Err(DataError::Setting("supersampling must be 1..=8".into()));
        }
        Ok(())
    }
}

/// A procedural room with its two trajectories.
#[derive(Debug, Clone)]
pub struct SyntheticScene {
    config: SynthConfig,
    room: Room,
    textures: texture::Textures,
    mapping: Vec<FrameInfo>,
    query: Vec<FrameInfo>,
}

/// Draws the room: its size and furniture from the seed. Boxes stand against the walls or
/// near the centre, leaving a ring of free space for the cameras.
fn generate_room(rng: &mut ChaCha8Rng) -> Room {
    let hx = rng.gen_range(2.0..3.0);
    let hy = rng.gen_range(1.7..2.5);
    let h = rng.gen_range(2.4..3.0);
    let boxes = furniture::furnish([hx, hy], None, rng);
    Room {
        bounds: Aabb {
            min: [-hx, -hy, 0.0],
            max: [hx, hy, h],
        },
        boxes,
    }
}

impl SyntheticScene {
    pub fn new(config: SynthConfig) -> Result<Self> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let room = generate_room(&mut rng);
        let (map_poses, query_poses) =
            trajectory::generate(&room, config.mapping_frames, config.query_frames, &mut rng);
        let encoding = DepthEncoding::new(DEPTH_SCALE, vec![0]);
        let make = |role: Role, offset: usize, i: usize, pose: Pose| FrameInfo {
            name: format!("{}/frame-{i:06}", role.as_str()),
            role,
            sequence: role.as_str().to_string(),
            index: i,
            source: FrameSource::Synthetic { index: offset + i },
            pose,
            k_colour: config.k_colour,
            k_depth: config.k_depth,
            t_colour_depth: config.t_colour_depth,
            depth_encoding: encoding.clone(),
        };
        let mapping = map_poses
            .into_iter()
            .enumerate()
            .map(|(i, p)| make(Role::Mapping, 0, i, p))
            .collect::<Vec<_>>();
        let query = query_poses
            .into_iter()
            .enumerate()
            .map(|(i, p)| make(Role::Query, mapping.len(), i, p))
            .collect();
        let textures = texture::Textures::new(config.seed, 6 * (room.boxes.len() + 1));
        Ok(Self {
            config,
            room,
            textures,
            mapping,
            query,
        })
    }

    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// The exact geometry.
    pub fn room(&self) -> &Room {
        &self.room
    }

    /// The colour of a surface point (before anti-aliasing): the texture ground truth.
    pub fn surface_colour(&self, hit: &Hit) -> [f32; 3] {
        self.textures.colour(hit.surface, &hit.point, &hit.normal)
    }

    /// Renders z-depth (metres along the optical axis, row-major) seen by a camera.
    pub fn render_depth(&self, t_world_cam: &Pose, k: &Intrinsics) -> Vec<f32> {
        render::depth(&self.room, t_world_cam, k)
    }

    /// Renders the colour image seen by a camera (supersampled box filter).
    pub fn render_colour(&self, t_world_cam: &Pose, k: &Intrinsics) -> RgbImage {
        let shade = |hit: &Hit| self.surface_colour(hit);
        render::colour(
            &self.room,
            &shade,
            t_world_cam,
            k,
            self.config.supersampling,
        )
    }

    /// The depth a frame's sensor gives: exact, or with the configured noise (seeded by the
    /// scene's seed and the frame's index).
    fn sensor_depth(&self, info: &FrameInfo, index: usize) -> Vec<f32> {
        match &self.config.depth_noise {
            None => self.render_depth(&info.pose_depth(), &info.k_depth),
            Some(noise) => {
                let exact = render::depth_samples(&self.room, &info.pose_depth(), &info.k_depth);
                noise.apply(self.config.seed, index as u64, &exact)
            }
        }
    }

    fn check(&self, info: &FrameInfo) -> Result<usize> {
        let FrameSource::Synthetic { index } = info.source else {
            return Err(DataError::ForeignFrame {
                name: info.name.clone(),
                detail: "a file-based frame given to a synthetic scene".into(),
            });
        };
        let own = self.mapping.iter().chain(&self.query).nth(index);
        if own.map(|f| f.name == info.name && f.pose == info.pose) != Some(true) {
            return Err(DataError::ForeignFrame {
                name: info.name.clone(),
                detail: format!(
                    "not a frame of the synthetic scene with seed {}",
                    self.config.seed
                ),
            });
        }
        Ok(index)
    }

    /// Writes the scene in the own-data format (`camera.toml`, frames, `mapping.txt`,
    /// `query.txt`) into `dir`, which is created; each file is written atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let encoding = DepthEncoding::new(DEPTH_SCALE, vec![0]);
        let cameras = CameraConfig::from_cameras(
            self.config.k_colour,
            self.config.k_depth,
            &self.config.t_colour_depth,
            &encoding,
        );
        writer::write_own_data(self, dir, &cameras, &[])
    }
}

impl Dataset for SyntheticScene {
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
        Ok(Frame {
            info: info.clone(),
            colour: self.render_colour(&info.pose, &info.k_colour),
            depth: self.sensor_depth(info, index),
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
