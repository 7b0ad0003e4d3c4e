//! Which ground truth a dataset's frames carry: the dataset's own pose files, or a pose list in
//! the exchange format ([`crate::pose_list`]) such as the SfM or D-SLAM pseudo ground truth of
//! 7-Scenes and 12-Scenes.
//!
//! A pose list gives the colour camera's pose. The depth is then placed through the sensor's
//! depth-to-colour extrinsic ([`sensor_t_colour_depth`]: for the Kinect of 7-Scenes the
//! calibration that the D-SLAM list and the dataset's own (depth-camera) pose files imply), the
//! list's focal length becomes the colour camera's, and poses that are metric only up to a
//! scale (SfM) are brought to metres by the scale of the similarity that maps their camera
//! centres onto the dataset's own, which were tracked on the depth (KinectFusion,
//! BundleFusion) and so are in its metres. The fit runs that way round (errors measured in the
//! dataset's metres) because the drift is in the dataset's poses: fitted the other way, the
//! drift inflates the source's spread and biases the scale (redkitchen, all 1000 frames:
//! 0.9933 m per SfM unit this way, 0.9996 the other). The dataset's own convention (depth-camera pose, identity extrinsic, the
//! published intrinsics) stays as it is for its own pose files.
//!
//! Why not a scale fitted to the depth alone (ICP between the depth of frame pairs, the
//! displacement along their baseline): on redkitchen under the SfM poses that fit gave 1.055
//! with a spread of 3 % between pairs, and the median ICP correction of the consistency check
//! is smallest at 1.02, against 0.991-1.004 from the trajectories. Localization decides: maps
//! built at 0.98 / 0.9933 (this fit) / 1.02 localize the dev queries to 0.66 / 0.65 / 0.93 cm
//! (recall (1 cm, 1 deg) 73.2 / 73.8 / 57.0 %), and their keyframes' self-localization
//! corrections are smallest at this fit. Depth against depth measures the depth camera's own
//! lens and noise; localization matches colour against depth, as the trajectory tracked on
//! the depth does. The same runs keep the calibrated extrinsic over none (57.0 against
//! 53.2 % at 1.02), which the consistency check also preferred the other way.
//!
//! Frames meet the list's lines by name without the image extension (`seq-01/frame-000000`). A
//! flat folder of one sequence (`frame-000000`, as `shared/data/7scenes-redkitchen`) meets the
//! lines of the one sequence of the list whose trajectory it is: the sequences holding all its
//! frame names are told apart by how well a similarity transform maps the folder's own camera
//! centres onto theirs. A frame the list lacks, a list that names none of the frames, and a
//! list whose trajectory does not fit the frames' (a list of another scene) are errors.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use nalgebra::{Point3, UnitQuaternion, Vector3};
use neuraloc_geometry::metrics::median;
use neuraloc_geometry::Pose;

use crate::dataset::{DiskDataset, Format};
use crate::error::{DataError, Result};
use crate::frame::{FrameInfo, FrameSource};
use crate::pose_list::{frame_key, PoseEntry, PoseList};
pub use crate::pose_provenance::{
    trajectory_agreement, PoseProvenance, PoseSource, TrajectoryAgreement,
};

/// The options of [`apply_pose_source`].
#[derive(Debug, Clone, PartialEq)]
pub struct PoseOptions {
    pub source: PoseSource,
    /// The pGT folder (`sfm/`, `dslam/` inside); `None`: [`crate::shared::pgt_dir`].
    pub pgt_dir: Option<PathBuf>,
    /// Metres per unit of the source; `None`: 1 for metric sources, else fitted onto the
    /// dataset's own poses.
    pub scale: Option<f64>,
    /// The depth-to-colour extrinsic `T_colour_depth` that places the depth when a pose list
    /// gives the colour camera's poses; `None`: [`sensor_t_colour_depth`], else the reader's.
    pub t_colour_depth: Option<Pose>,
}

impl Default for PoseOptions {
    fn default() -> Self {
        Self {
            source: PoseSource::Dataset,
            pgt_dir: None,
            scale: None,
            t_colour_depth: None,
        }
    }
}

/// The depth-to-colour extrinsic of the sensor a format was recorded with, to use when the
/// poses are the colour camera's. `None`: the reader's own `t_colour_depth` is the sensor's.
pub fn sensor_t_colour_depth(format: Format) -> Option<Pose> {
    match format {
        Format::SevenScenes | Format::SevenScenesFlat => {
            Some(crate::formats::kinect_t_depth_colour().inverse())
        }
        _ => None,
    }
}

/// The dataset family folder of the pGT (`7scenes`, `12scenes`) for a format.
fn pgt_family(format: Format) -> Option<&'static str> {
    match format {
        Format::SevenScenes | Format::SevenScenesFlat => Some("7scenes"),
        Format::TwelveScenes => Some("12scenes"),
        _ => None,
    }
}

/// The scene a dataset folder holds, told from its path by the scene names the pGT folder
/// knows (`.../redkitchen`, `.../7scenes-redkitchen`, `.../apt1/kitchen`): the longest scene
/// name that ends the folder's path, its components joined by `_`, or is one of its `-`/`_`
/// separated words.
pub fn scene_of(root: &Path, known: &[String]) -> Option<String> {
    let path: Vec<String> = root
        .components()
        .filter_map(|c| c.as_os_str().to_str())
        .map(|c| c.to_ascii_lowercase().replace('-', "_"))
        .collect();
    let joined = path.join("_");
    let last = path.last().cloned().unwrap_or_default();
    let words: Vec<&str> = last.split('_').collect();
    known
        .iter()
        .filter(|scene| {
            let s = scene.to_ascii_lowercase();
            joined == s || joined.ends_with(&format!("_{s}")) || words.contains(&s.as_str())
        })
        .max_by_key(|s| s.len())
        .cloned()
}

/// The pose list files of a pGT kind for the dataset: `<pgt>/<kind>/<family>/<scene>_train.txt`
/// and `_test.txt`.
fn pgt_files(
    dataset: &DiskDataset,
    source: &PoseSource,
    pgt_dir: Option<&Path>,
) -> Result<Vec<PathBuf>> {
    let kind = source.pgt_kind().expect("a pGT source");
    let family = pgt_family(dataset.format).ok_or_else(|| {
        DataError::Setting(format!(
            "{kind} poses are published for 7-Scenes and 12-Scenes; {} is a {} dataset: give a pose file (--poses FILE)",
            dataset.root.display(),
            dataset.format
        ))
    })?;
    let pgt = match pgt_dir {
        Some(d) => d.to_path_buf(),
        None => crate::shared::pgt_dir().ok_or_else(|| {
            DataError::Setting(
                "the pGT folder was not found (shared/data/pgt beside the checkout, NEURALOC_PGT, or poses.pgt_dir)".into(),
            )
        })?,
    };
    let dir = pgt.join(kind).join(family);
    if !dir.is_dir() {
        return Err(DataError::Missing {
            path: dir,
            what: format!("{kind} pose folder for {family}"),
        });
    }
    let mut known: Vec<String> = std::fs::read_dir(&dir)
        .map_err(|e| DataError::io(&dir, e))?
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter_map(|n| n.strip_suffix("_train.txt").map(str::to_string))
        .collect();
    known.sort();
    let scene = scene_of(&dataset.root, &known).ok_or_else(|| {
        DataError::Setting(format!(
            "cannot tell which {family} scene {} is (its path names none of {}): give the pose file (--poses FILE)",
            dataset.root.display(),
            known.join(", ")
        ))
    })?;
    Ok(["train", "test"]
        .iter()
        .map(|part| dir.join(format!("{scene}_{part}.txt")))
        .filter(|p| p.is_file())
        .collect())
}

/// The list's sequence prefixes (`seq-01` of `seq-01/frame-000000`) with the frame basenames
/// each holds.
fn sequences_of(list: &PoseList) -> BTreeMap<&str, HashMap<&str, &PoseEntry>> {
    let mut out: BTreeMap<&str, HashMap<&str, &PoseEntry>> = BTreeMap::new();
    for e in &list.entries {
        let key = frame_key(&e.name);
        let (prefix, base) = key.rsplit_once('/').unwrap_or(("", key));
        out.entry(prefix).or_default().insert(base, e);
    }
    out
}

fn centres<'a>(poses: impl Iterator<Item = &'a Pose>) -> Vec<Point3<f64>> {
    poses.map(|p| Point3::from(p.translation.vector)).collect()
}

/// Pairs every frame with its line of `list`: by full name, else (a flat folder) by basename
/// within the one sequence whose trajectory fits the frames'. Returns the entries in frame
/// order and the sequence chosen.
fn match_frames<'a>(
    frames: &[&FrameInfo],
    list: &'a PoseList,
) -> Result<(Vec<&'a PoseEntry>, Option<String>)> {
    let direct: Vec<Option<&PoseEntry>> = frames.iter().map(|f| list.get(&f.name)).collect();
    let found = direct.iter().filter(|e| e.is_some()).count();
    let flat = frames.iter().all(|f| !f.name.contains('/'));
    if found == frames.len() || !flat {
        return require_all(frames, direct, list).map(|e| (e, None));
    }
    let sequences = sequences_of(list);
    let coverage: Vec<(&str, usize)> = sequences
        .iter()
        .map(|(seq, names)| {
            (
                *seq,
                frames
                    .iter()
                    .filter(|f| names.contains_key(f.name.as_str()))
                    .count(),
            )
        })
        .collect();
    let best = coverage.iter().map(|(_, n)| *n).max().unwrap_or(0);
    if best <= found {
        return require_all(frames, direct, list).map(|e| (e, None));
    }
    // The sequences that hold most of the frames' names (a list may lack a frame: that is
    // reported below, once the sequence is known).
    let candidates: Vec<&str> = coverage
        .iter()
        .filter(|(_, n)| 2 * *n >= best)
        .map(|(s, _)| *s)
        .collect();
    let pick = |seq: &str| -> Vec<Option<&'a PoseEntry>> {
        let names = &sequences[seq];
        frames
            .iter()
            .map(|f| names.get(f.name.as_str()).copied())
            .collect()
    };
    let chosen = if candidates.len() == 1 {
        candidates[0]
    } else {
        // Several sequences hold the names (each 7-Scenes sequence has frame-000000...): the
        // folder's trajectory tells which one it is.
        let own = centres(frames.iter().map(|f| &f.pose));
        // Listed centres onto the frames' own: the residuals are in the frames' metres.
        let mut fits: Vec<(f64, &str)> = candidates
            .iter()
            .map(|seq| {
                let entries = pick(seq);
                let (src, dst): (Vec<_>, Vec<_>) = own
                    .iter()
                    .zip(&entries)
                    .filter_map(|(c, e)| e.map(|e| (Point3::from(e.pose.translation.vector), *c)))
                    .unzip();
                let r =
                    trajectory_agreement(&src, &dst).map_or(f64::INFINITY, |a| a.median_residual_m);
                (r, *seq)
            })
            .collect();
        fits.sort_by(|a, b| a.0.total_cmp(&b.0));
        fits[0].1
    };
    let entries = require_all(frames, pick(chosen), list)?;
    Ok((entries, (!chosen.is_empty()).then(|| chosen.to_string())))
}

fn require_all<'a>(
    frames: &[&FrameInfo],
    entries: Vec<Option<&'a PoseEntry>>,
    list: &PoseList,
) -> Result<Vec<&'a PoseEntry>> {
    let missing: Vec<&str> = frames
        .iter()
        .zip(&entries)
        .filter(|(_, e)| e.is_none())
        .map(|(f, _)| f.name.as_str())
        .collect();
    if missing.len() == frames.len() {
        return Err(DataError::config(
            &list.path,
            format!(
                "names none of the dataset's {} frames (e.g. {:?}; the list has e.g. {:?}): a pose list of another scene?",
                frames.len(),
                frames[0].name,
                list.entries[0].name
            ),
        ));
    }
    if let Some(first) = missing.first() {
        return Err(DataError::config(
            &list.path,
            format!(
                "has no pose for frame {first:?}{}",
                if missing.len() > 1 {
                    format!(" (nor for {} other frames)", missing.len() - 1)
                } else {
                    String::new()
                }
            ),
        ));
    }
    Ok(entries.into_iter().map(|e| e.expect("checked")).collect())
}

/// Reads and merges the lists (a scene's train and test files).
fn read_lists(files: &[PathBuf]) -> Result<PoseList> {
    let mut entries = Vec::new();
    for f in files {
        entries.extend(PoseList::read(f)?.entries);
    }
    PoseList::new(files.first().cloned().unwrap_or_default(), entries)
}

/// Gives the dataset's frames the poses of `opts.source` (see the module doc). The dataset's
/// own poses are kept for [`PoseSource::Dataset`] unless a scale is given.
pub fn apply_pose_source(mut dataset: DiskDataset, opts: &PoseOptions) -> Result<DiskDataset> {
    let own_extrinsic = dataset
        .mapping
        .iter()
        .chain(&dataset.query)
        .next()
        .map(|f| f.t_colour_depth)
        .unwrap_or_else(Pose::identity);
    let mut provenance = PoseProvenance::dataset(&own_extrinsic);
    provenance.source = opts.source.clone();
    let files = match &opts.source {
        PoseSource::Dataset => Vec::new(),
        PoseSource::File(p) => vec![p.clone()],
        pgt => pgt_files(&dataset, pgt, opts.pgt_dir.as_deref())?,
    };
    let mut list_for_scale = None;
    if opts.source != PoseSource::Dataset {
        if files.is_empty() {
            return Err(DataError::Setting(format!(
                "no {} pose list found for {}",
                opts.source,
                dataset.root.display()
            )));
        }
        let list = read_lists(&files)?;
        let frames: Vec<&FrameInfo> = dataset.mapping.iter().chain(&dataset.query).collect();
        let (entries, sequence) = match_frames(&frames, &list)?;
        let own = centres(frames.iter().map(|f| &f.pose));
        let given = centres(entries.iter().map(|e| &e.pose));
        let agreement = trajectory_agreement(&given, &own);
        if let Some(a) = &agreement {
            check_same_scene(&own, a, &list.path)?;
        }
        let extrinsic = opts
            .t_colour_depth
            .or_else(|| sensor_t_colour_depth(dataset.format))
            .unwrap_or(own_extrinsic);
        let entries: Vec<PoseEntry> = entries.into_iter().cloned().collect();
        for (f, e) in dataset
            .mapping
            .iter_mut()
            .chain(dataset.query.iter_mut())
            .zip(&entries)
        {
            f.pose = e.pose;
            f.t_colour_depth = extrinsic;
            if let Some(focal) = e.focal {
                f.k_colour.fx = focal;
                f.k_colour.fy = focal;
            }
            if let FrameSource::Files { pose, .. } = &mut f.source {
                *pose = None;
            }
        }
        provenance.files = files;
        provenance.sequence = sequence;
        provenance.colour_camera = true;
        provenance.t_colour_depth = neuraloc_geometry::pose::pose_to_wxyz_t(&extrinsic);
        provenance.focal = entries.iter().find_map(|e| e.focal);
        provenance.agreement = agreement;
        list_for_scale = Some((list, provenance.sequence.clone()));
    }
    let scale = match opts.scale {
        Some(s) if !(s.is_finite() && s > 0.0) => {
            return Err(DataError::Setting(format!(
                "poses.scale must be a positive number, found {s}"
            )))
        }
        Some(s) => s,
        None if opts.source.is_metric() => 1.0,
        None => {
            let a = scale_fit(&dataset, &list_for_scale)?.ok_or_else(|| {
                DataError::Setting(format!(
                    "cannot fit the scale of {}: too few frames, or their own poses are degenerate; give poses.scale",
                    opts.source
                ))
            })?;
            provenance.scale_fitted = true;
            provenance.scale_fit = Some(a);
            a.similarity.scale
        }
    };
    if scale != 1.0 {
        for f in dataset.mapping.iter_mut().chain(dataset.query.iter_mut()) {
            f.pose.translation.vector *= scale;
        }
    }
    provenance.scale = scale;
    dataset.poses = provenance;
    Ok(dataset)
}

/// The similarity of the listed camera centres onto the dataset's own over every frame of the
/// folder that the list has (the folder opened whole: the split's frames alone make the
/// scale depend on the split, by 0.7 % on redkitchen). `None` without a pose list or with too
/// few frames.
fn scale_fit(
    dataset: &DiskDataset,
    list: &Option<(PoseList, Option<String>)>,
) -> Result<Option<TrajectoryAgreement>> {
    let Some((list, sequence)) = list else {
        return Ok(None);
    };
    let whole = crate::formats::open(&dataset.root, Some(dataset.format), Some("all"))?;
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for f in whole.mapping.iter().chain(&whole.query) {
        let key = match sequence {
            Some(seq) if !f.name.contains('/') => format!("{seq}/{}", f.name),
            _ => f.name.clone(),
        };
        if let Some(e) = list.get(&key) {
            src.push(Point3::from(e.pose.translation.vector));
            dst.push(Point3::from(f.pose.translation.vector));
        }
    }
    Ok(trajectory_agreement(&src, &dst))
}

/// A list of another scene can share every frame name (each 7-Scenes sequence starts at
/// `frame-000000`); its trajectory then does not fit the frames' own. Two ground truths of one
/// scene disagree by centimetres where a tracker drifts, far below a quarter of the extent of
/// the trajectory.
fn check_same_scene(
    own: &[Point3<f64>],
    agreement: &TrajectoryAgreement,
    list: &Path,
) -> Result<()> {
    let mean = own.iter().map(|p| p.coords).sum::<Vector3<f64>>() / own.len().max(1) as f64;
    let extent = median(own.iter().map(|p| (p.coords - mean).norm()).collect());
    let residual = agreement.median_residual_m;
    if extent > 0.0 && residual > 0.25 * extent {
        return Err(DataError::config(
            list,
            format!(
                "its trajectory does not fit the dataset's own poses (similarity residual {:.2} m median over a trajectory of {:.2} m radius): a pose list of another scene?",
                residual, extent
            ),
        ));
    }
    Ok(())
}

/// The mean of rigid transforms that should be one (e.g. `T_depth_colour` measured per frame):
/// the translations' mean and the rotations' chordal mean (the normalised sum of the
/// quaternions, signs aligned), with the largest deviations from it in metres and radians.
pub fn mean_transform(transforms: &[Pose]) -> Option<(Pose, f64, f64)> {
    let first = transforms.first()?.rotation.into_inner();
    let mut q_sum = nalgebra::Quaternion::new(0.0, 0.0, 0.0, 0.0);
    let mut t_sum = Vector3::zeros();
    for t in transforms {
        let q = t.rotation.into_inner();
        q_sum += if q.dot(&first) < 0.0 { -q } else { q };
        t_sum += t.translation.vector;
    }
    let mean = Pose::from_parts(
        (t_sum / transforms.len() as f64).into(),
        UnitQuaternion::from_quaternion(q_sum),
    );
    let dt = transforms
        .iter()
        .map(|t| (t.translation.vector - mean.translation.vector).norm())
        .fold(0.0, f64::max);
    let dr = transforms
        .iter()
        .map(|t| t.rotation.angle_to(&mean.rotation))
        .fold(0.0, f64::max);
    Some((mean, dt, dr))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_parse_from_their_names_and_anything_else_is_a_file() {
        assert_eq!(
            "dataset".parse::<PoseSource>().unwrap(),
            PoseSource::Dataset
        );
        assert_eq!("sfm".parse::<PoseSource>().unwrap(), PoseSource::Sfm);
        assert_eq!("dslam".parse::<PoseSource>().unwrap(), PoseSource::Dslam);
        assert_eq!(
            "poses/x.txt".parse::<PoseSource>().unwrap(),
            PoseSource::File("poses/x.txt".into())
        );
        assert!("".parse::<PoseSource>().is_err());
    }

    #[test]
    fn scenes_are_told_from_the_folder_path() {
        let seven: Vec<String> = [
            "chess",
            "fire",
            "heads",
            "office",
            "pumpkin",
            "redkitchen",
            "stairs",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let twelve: Vec<String> = ["apt1_kitchen", "apt1_living", "apt2_kitchen", "office2_5a"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let s = |p: &str, k: &[String]| scene_of(Path::new(p), k);
        assert_eq!(
            s("/data/7scenes/redkitchen", &seven).as_deref(),
            Some("redkitchen")
        );
        assert_eq!(
            s("../shared/data/7scenes-redkitchen", &seven).as_deref(),
            Some("redkitchen")
        );
        assert_eq!(
            s("/d/12scenes/apt1/kitchen", &twelve).as_deref(),
            Some("apt1_kitchen")
        );
        assert_eq!(
            s("/d/apt2_kitchen", &twelve).as_deref(),
            Some("apt2_kitchen")
        );
        assert_eq!(s("/d/office2/5a", &twelve).as_deref(), Some("office2_5a"));
        assert_eq!(s("/d/my-room", &seven), None);
    }

    #[test]
    fn the_mean_of_equal_transforms_is_that_transform() {
        let t = Pose::from_parts(
            Vector3::new(0.025, 0.0, -0.002).into(),
            UnitQuaternion::from_euler_angles(0.008, -0.008, 0.003),
        );
        let (mean, dt, dr) = mean_transform(&[t, t, t]).unwrap();
        assert!((mean.translation.vector - t.translation.vector).norm() < 1e-15);
        assert!(mean.rotation.angle_to(&t.rotation) < 1e-12 && dt < 1e-15 && dr < 1e-12);
        assert!(mean_transform(&[]).is_none());
    }
}
