//! The neural implicit map as stored: its header, the keyframes and its submaps (each a field
//! of f16 tensors on disk and its home keyframes' surface points, u16 per axis in its box).
//!
//! Three ways in: [`NeuralMap`] holds a whole map in memory (what tests and tools use);
//! [`NeuralMapFile`] opens a map by its index and reads one submap at a time (what a localizer
//! of a building uses); [`NeuralMapWriter`] writes a map one submap at a time (what mapping
//! uses, holding one submap's training state at a time).

use std::path::{Path, PathBuf};

use nalgebra::Point3;

use super::container::{Container, ContainerWriter};
use super::error::{corrupt, invalid, MapFileError};
use super::header::{Keyframe, MapHeader, MapKind};
use super::submap::{
    bounds_of, check_keyframe_start, check_submaps_tile, LookAlikeMotion, Submap, SubmapInfo,
    Tensor,
};

/// The section of a submap's keyframe point offsets (u32, one per home keyframe plus the end).
pub const KEYFRAME_START_SECTION: &str = "points.keyframe_start";
/// The section of a submap's quantized surface points (u16 [N, 3]).
const POINTS_SECTION: &str = "points.q16";
/// The prefix of a submap's field tensors.
const FIELD_PREFIX: &str = "field.";

/// The name of a section of submap `i` in a file of `version` (version 3 maps are one submap
/// whose sections carry no prefix).
fn section_name(version: u32, i: usize, name: &str) -> String {
    if version <= 3 {
        name.to_string()
    } else {
        format!("submap.{i}.{name}")
    }
}

/// The neural implicit map in memory: header, keyframes (grouped by submap) and submaps.
#[derive(Debug, Clone)]
pub struct NeuralMap {
    pub header: MapHeader,
    pub keyframes: Vec<Keyframe>,
    /// The submaps, owning the keyframes in order (see [`SubmapInfo::keyframes`]).
    pub submaps: Vec<Submap>,
}

impl NeuralMap {
    /// The submap that keyframe `i` belongs to (`None` out of range).
    pub fn submap_of(&self, i: usize) -> Option<usize> {
        self.submaps
            .iter()
            .position(|s| s.info.keyframe_range().contains(&i))
    }

    /// The surface points observed by keyframe `i` (empty for an index out of range).
    pub fn keyframe_points(&self, i: usize) -> &[Point3<f64>] {
        match self.submap_of(i) {
            Some(s) => {
                let sub = &self.submaps[s];
                sub.keyframe_points(i - sub.info.keyframes[0])
            }
            None => &[],
        }
    }

    /// Every surface point, submap after submap.
    pub fn num_surface_points(&self) -> usize {
        self.submaps.iter().map(|s| s.surface_points.len()).sum()
    }

    /// The same map with its field tensors rounded to f16, as [`NeuralMap::save`] stores them
    /// and [`NeuralMap::load`] gives them back.
    pub fn as_stored(&self) -> Self {
        let mut map = self.clone();
        for s in &mut map.submaps {
            for t in &mut s.field_tensors {
                t.data
                    .iter_mut()
                    .for_each(|v| *v = half::f16::from_f32(*v).to_f32());
            }
        }
        map
    }

    /// Writes the map atomically; returns the file's size in bytes.
    pub fn save(&self, path: &Path) -> Result<u64, MapFileError> {
        let mut w = NeuralMapWriter::create(path)?;
        for s in &self.submaps {
            w.add(s)?;
        }
        w.finish(&self.header, &self.keyframes)
    }

    /// Reads and verifies a neural map, every submap.
    pub fn load(path: &Path) -> Result<Self, MapFileError> {
        let file = NeuralMapFile::open(path)?;
        let submaps = (0..file.submaps().len())
            .map(|i| file.load_submap(i))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            header: file.header().clone(),
            keyframes: file.keyframes()?,
            submaps,
        })
    }
}

/// A neural map opened by its index: header, keyframes and submap records at once, each
/// submap's sections read and verified when asked for.
pub struct NeuralMapFile {
    container: Container,
    submaps: Vec<SubmapInfo>,
}

impl NeuralMapFile {
    /// Opens a neural map (either version) and checks its index.
    pub fn open(path: &Path) -> Result<Self, MapFileError> {
        let mut container = Container::open(path)?;
        container.expect_kind(MapKind::Neural)?;
        let n = container.num_keyframes();
        let submaps = if container.version <= 3 {
            vec![v3_submap(&mut container, n)?]
        } else {
            std::mem::take(&mut container.submaps)
        };
        check_submaps_tile(&submaps, n).map_err(|e| corrupt(path, e))?;
        Ok(Self { container, submaps })
    }

    pub fn path(&self) -> &Path {
        self.container.path()
    }

    pub fn header(&self) -> &MapHeader {
        &self.container.header
    }

    /// The format version of the file.
    pub fn version(&self) -> u32 {
        self.container.version
    }

    pub fn submaps(&self) -> &[SubmapInfo] {
        &self.submaps
    }

    /// The keyframes, with their global descriptors.
    pub fn keyframes(&self) -> Result<Vec<Keyframe>, MapFileError> {
        self.container.keyframes()
    }

    /// The number of surface points of submap `i`, from the index alone.
    pub fn num_surface_points(&self, i: usize) -> usize {
        let name = section_name(self.container.version, i, POINTS_SECTION);
        self.container
            .shape(&name)
            .and_then(|s| s.first().copied())
            .unwrap_or(0)
    }

    /// Reads and verifies submap `i`: its field tensors and its keyframes' surface points.
    pub fn load_submap(&self, i: usize) -> Result<Submap, MapFileError> {
        let c = &self.container;
        let path = c.path();
        let info = self
            .submaps
            .get(i)
            .ok_or_else(|| corrupt(path, format!("submap {i} does not exist")))?
            .clone();
        let name = |n: &str| section_name(c.version, i, n);
        let q = c.u16(&name(POINTS_SECTION), Some(3))?;
        let keyframe_start = c.u32(&name(KEYFRAME_START_SECTION), None)?;
        let bounds = info.bounds;
        let surface_points: Vec<_> = q
            .chunks_exact(3)
            .map(|c| bounds.dequantize([c[0], c[1], c[2]]))
            .collect();
        check_keyframe_start(&keyframe_start, info.num_keyframes(), surface_points.len())
            .map_err(|e| corrupt(path, format!("submap {i}: {e}")))?;
        let prefix = name(FIELD_PREFIX);
        let mut field_tensors = Vec::new();
        for section in c.section_names().filter(|s| s.starts_with(&prefix)) {
            let (shape, data) = c.f16_as_f32(section)?;
            field_tensors.push(Tensor::new(&section[prefix.len()..], shape, data));
        }
        if field_tensors.is_empty() {
            return Err(corrupt(path, format!("submap {i} has no field tensors")));
        }
        Ok(Submap {
            info,
            field_tensors,
            surface_points,
            keyframe_start,
        })
    }
}

/// A version 3 map's one submap: its field's record moves from the header to the submap, its
/// points are quantized in the scene bounds, and it owns every keyframe.
fn v3_submap(c: &mut Container, keyframes: usize) -> Result<SubmapInfo, MapFileError> {
    let path = c.path().to_path_buf();
    let hyper = &mut c.header.hyper;
    let field = hyper
        .field
        .take()
        .ok_or_else(|| corrupt(&path, "field configuration: the header records no field"))?;
    let field_bounds = hyper
        .field_bounds
        .take()
        .ok_or_else(|| corrupt(&path, "field bounds: the header records none"))?;
    // Every section of a version 3 neural map is known; anything else is not ours.
    for name in c.section_names() {
        let known = name.starts_with(FIELD_PREFIX)
            || [POINTS_SECTION, KEYFRAME_START_SECTION, "keyframes.global"].contains(&name)
            || name == super::container::VLAD_SECTION;
        if !known {
            return Err(corrupt(&path, format!("unexpected section {name:?}")));
        }
    }
    Ok(SubmapInfo {
        field,
        field_bounds,
        bounds: c.header.bounds,
        keyframes: [0, keyframes],
        training_frames: keyframes,
        look_alikes: Vec::new(),
        look_alike_motions: Vec::new(),
        seams: Vec::new(),
    })
}

/// Writes a neural map one submap at a time: each [`NeuralMapWriter::add`]ed submap goes to
/// the file at once, so that only the submap being added is in memory; the keyframes and the
/// header, which mapping completes last, go in with [`NeuralMapWriter::finish`].
pub struct NeuralMapWriter {
    path: PathBuf,
    out: ContainerWriter,
    submaps: Vec<SubmapInfo>,
}

impl NeuralMapWriter {
    pub fn create(path: &Path) -> Result<Self, MapFileError> {
        Ok(Self {
            path: path.to_path_buf(),
            out: ContainerWriter::create(path)?,
            submaps: Vec::new(),
        })
    }

    /// Appends the next submap, whose home keyframes must follow the previous submap's.
    /// Surface points outside its box are refused (mapping keeps only points its field
    /// covers).
    pub fn add(&mut self, s: &Submap) -> Result<(), MapFileError> {
        let path = &self.path;
        let i = self.submaps.len();
        let expected_start = self.submaps.last().map_or(0, |p| p.keyframes[1]);
        if s.info.keyframes[0] != expected_start || s.info.keyframes[1] < s.info.keyframes[0] {
            return Err(invalid(
                path,
                format!(
                    "submap {i} owns keyframes {}..{}, expected them to start at {expected_start}",
                    s.info.keyframes[0], s.info.keyframes[1]
                ),
            ));
        }
        s.info.bounds.validate().map_err(|e| invalid(path, e))?;
        s.check_grouping()
            .map_err(|e| invalid(path, format!("submap {i}: {e}")))?;
        let name = |n: &str| section_name(4, i, n);
        for t in &s.field_tensors {
            self.out.push_f16(
                &name(&format!("{FIELD_PREFIX}{}", t.name)),
                &t.shape,
                &t.data,
            )?;
        }
        self.out.push_u32(
            &name(KEYFRAME_START_SECTION),
            &[s.keyframe_start.len()],
            &s.keyframe_start,
        )?;
        let mut q = Vec::with_capacity(s.surface_points.len() * 3);
        for p in &s.surface_points {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(invalid(path, "a surface point is not finite"));
            }
            q.extend_from_slice(&s.info.bounds.quantize(p));
        }
        self.out
            .push_u16(&name(POINTS_SECTION), &[s.surface_points.len(), 3], &q)?;
        self.submaps.push(s.info.clone());
        Ok(())
    }

    /// Appends submap `i` of another map file (a part that one mapping job wrote) as the next
    /// submap: its sections verified and copied as they are, its keyframes renumbered to
    /// follow the previous submap's. Returns its keyframes, for [`NeuralMapWriter::finish`].
    pub fn add_from(
        &mut self,
        file: &NeuralMapFile,
        i: usize,
    ) -> Result<Vec<Keyframe>, MapFileError> {
        let c = &file.container;
        let mut info = file
            .submaps
            .get(i)
            .ok_or_else(|| corrupt(c.path(), format!("submap {i} does not exist")))?
            .clone();
        let keyframes = file.keyframes()?[info.keyframe_range()].to_vec();
        let n = self.submaps.len();
        let start = self.submaps.last().map_or(0, |p| p.keyframes[1]);
        info.keyframes = [start, start + keyframes.len()];
        let own = |name: &str| -> Option<String> {
            if c.version <= 3 {
                let submap_section = name.starts_with(FIELD_PREFIX)
                    || name == POINTS_SECTION
                    || name == KEYFRAME_START_SECTION;
                submap_section.then(|| name.to_string())
            } else {
                name.strip_prefix(&format!("submap.{i}."))
                    .map(str::to_string)
            }
        };
        let names: Vec<(String, String)> = c
            .section_names()
            .filter_map(|name| own(name).map(|suffix| (name.to_string(), suffix)))
            .collect();
        for (name, suffix) in names {
            self.out
                .copy_section(c, &name, &section_name(4, n, &suffix))?;
        }
        self.submaps.push(info);
        Ok(keyframes)
    }

    /// Records each submap's look-alikes (`look_alikes[i]` for submap `i`, as
    /// [`SubmapInfo::look_alikes`]), replacing what the added submaps brought.
    pub fn set_look_alikes(&mut self, look_alikes: &[Vec<usize>]) {
        for (info, l) in self.submaps.iter_mut().zip(look_alikes) {
            info.look_alikes = l.clone();
            info.look_alike_motions.retain(|m| l.contains(&m.submap));
        }
    }

    /// Records the motions to each submap's look-alikes (`motions[i]` for submap `i`, as
    /// [`SubmapInfo::look_alike_motions`]), replacing what the added submaps brought; call it
    /// after [`Self::set_look_alikes`].
    pub fn set_look_alike_motions(&mut self, motions: &[Vec<LookAlikeMotion>]) {
        for (info, m) in self.submaps.iter_mut().zip(motions) {
            info.look_alike_motions = m.clone();
        }
    }

    /// Records each submap's seams (`seams[i]` for submap `i`, as [`SubmapInfo::seams`]),
    /// replacing what the added submaps brought.
    pub fn set_seams(&mut self, seams: &[Vec<usize>]) {
        for (info, s) in self.submaps.iter_mut().zip(seams) {
            info.seams = s.clone();
        }
    }

    /// Writes the index (header, keyframes, the submaps' records) and publishes the file;
    /// returns its size in bytes.
    pub fn finish(self, header: &MapHeader, keyframes: &[Keyframe]) -> Result<u64, MapFileError> {
        if header.kind != MapKind::Neural {
            return Err(invalid(&self.path, "a NeuralMap must have kind `neural`"));
        }
        check_submaps_tile(&self.submaps, keyframes.len()).map_err(|e| invalid(&self.path, e))?;
        self.out.finish(header, keyframes, &self.submaps)
    }
}

/// The record of a submap covering a field's box, owning `keyframes`, trained on
/// `training_frames` frames.
pub fn submap_info(
    field: neuraloc_field::field::FieldConfig,
    field_bounds: neuraloc_field::hash_grid::Aabb,
    keyframes: std::ops::Range<usize>,
    training_frames: usize,
) -> Result<SubmapInfo, String> {
    Ok(SubmapInfo {
        bounds: bounds_of(&field_bounds)?,
        field,
        field_bounds,
        keyframes: [keyframes.start, keyframes.end],
        training_frames,
        look_alikes: Vec::new(),
        look_alike_motions: Vec::new(),
        seams: Vec::new(),
    })
}
