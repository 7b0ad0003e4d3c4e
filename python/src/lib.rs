//! `neuraloc._neuraloc`, the native module of the Python package: thin bindings over the
//! `neuraloc` crate, for `neuraloc/__init__.py`, which is the documented API.
//!
//! - Every call releases the GIL while Rust works (mapping, localizing and evaluating are
//!   parallel inside and take from milliseconds to minutes).
//! - Results cross as JSON text: the crate already writes every result as JSON (the service's
//!   answer, the map report, `results.json`), so the Python side parses one string instead of
//!   this module keeping a second, hand-written conversion of every field in step.
//! - Images cross as RGB bytes with their size; `__init__.py` turns numpy arrays into them
//!   and the answers' matrices back into numpy arrays.
//! - Every error is a `neuraloc.NeuralocError` carrying the Rust message with its causes.

use std::path::{Path, PathBuf};

use neuraloc::config::{map_config_path, write_config, Auto};
use neuraloc::data::colmap_model::write_colmap_model;
use neuraloc::data::synth::{SynthConfig, SyntheticScene};
use neuraloc::evaluate::colmap::colmap_images;
use neuraloc::evaluate::score::write_exchange_files;
use neuraloc::evaluate::{evaluate_variants, write_report};
use neuraloc::geometry::pose::{pose_from_matrix, pose_to_wxyz_t};
use neuraloc::geometry::Intrinsics;
use neuraloc::localize::Variant;
use neuraloc::mapping::{build_map as build, sidecar_path, MappingEvent};
use neuraloc::poses::open_dataset;
use neuraloc::{Config, Localizer};
use pyo3::create_exception;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use serde_json::json;

create_exception!(
    _neuraloc,
    NeuralocError,
    pyo3::exceptions::PyRuntimeError,
    "An error of neuraloc: a missing or bad file, a bad setting or argument, a failed run."
);

/// An error with its chain of causes, as the CLI prints it.
fn error(e: impl Into<anyhow::Error>) -> PyErr {
    NeuralocError::new_err(format!("{:#}", e.into()))
}

/// The config file's settings (or the defaults), with the weights folder resolved.
fn config_and_models(
    config: Option<&Path>,
    models: Option<PathBuf>,
) -> anyhow::Result<(Config, PathBuf)> {
    let mut cfg = Config::load_or_default(config)?;
    let models = cfg.resolve_models_dir(models, "models=...")?;
    cfg.validate_with_overrides(config, "the arguments")?;
    Ok((cfg, models))
}

/// Builds the map of a dataset folder's mapping frames into `out`; returns the map report
/// (`<out>.json`) as JSON. `progress(phase, done, total, message)` is called as it goes;
/// `iterations` replaces the config's training iterations (a quick map to try things out).
#[pyfunction]
#[pyo3(signature = (dataset_dir, out, split="official", config=None, models=None, progress=None, iterations=None))]
#[allow(clippy::too_many_arguments)]
fn build_map(
    py: Python<'_>,
    dataset_dir: PathBuf,
    out: PathBuf,
    split: &str,
    config: Option<PathBuf>,
    models: Option<PathBuf>,
    progress: Option<PyObject>,
    iterations: Option<u64>,
) -> PyResult<String> {
    let mut callback_error: Option<PyErr> = None;
    let result = py.allow_threads(|| -> anyhow::Result<String> {
        let (mut cfg, models) = config_and_models(config.as_deref(), models)?;
        if let Some(n) = iterations {
            anyhow::ensure!(n > 0, "iterations must be positive");
            cfg.mapping.iterations = Auto::Value(n);
        }
        let dataset = open_dataset(&dataset_dir, None, Some(split), &cfg.poses)?;
        let mut job = cfg.mapping_job(models, cfg.cache_dir());
        // As `neuraloc map`: a checkpoint of this very run is resumed.
        job.resume = true;
        let (mut phase, mut total) = ("", 0u64);
        let mut on_event = |e: MappingEvent| {
            let Some(f) = &progress else { return };
            let (done, message) = match e {
                MappingEvent::Phase { name, total: t } => {
                    (phase, total) = (name, t);
                    (0, String::new())
                }
                MappingEvent::Progress { done, message } => (done, message),
                MappingEvent::Resumed { iteration, .. } => {
                    (iteration, format!("resumed at iteration {iteration}"))
                }
            };
            if callback_error.is_none() {
                Python::with_gil(|py| {
                    if let Err(e) = f.call1(py, (phase, done, total, message)) {
                        callback_error = Some(e);
                    }
                });
            }
        };
        let label = dataset_dir.display().to_string();
        build(&dataset, &label, split, &job, &out, &mut on_event)?;
        write_config(&map_config_path(&out), &cfg)?;
        let report = sidecar_path(&out);
        std::fs::read_to_string(&report).map_err(|e| anyhow::anyhow!("{}: {e}", report.display()))
    });
    if let Some(e) = callback_error {
        return Err(e);
    }
    result.map_err(error)
}

/// Evaluates a map on a dataset folder's query frames; returns `results.json` as JSON, and
/// writes the report (and `estimates.txt` / `truth.txt`) into `out` when given.
#[pyfunction]
#[pyo3(signature = (map_path, dataset_dir, split="official", out=None, config=None, models=None, limit=None))]
#[allow(clippy::too_many_arguments)]
fn evaluate(
    py: Python<'_>,
    map_path: PathBuf,
    dataset_dir: PathBuf,
    split: &str,
    out: Option<PathBuf>,
    config: Option<PathBuf>,
    models: Option<PathBuf>,
    limit: Option<usize>,
) -> PyResult<String> {
    py.allow_threads(|| -> anyhow::Result<String> {
        let (cfg, models) = config_and_models(config.as_deref(), models)?;
        let dataset = open_dataset(&dataset_dir, None, Some(split), &cfg.poses)?;
        let localizer = Localizer::open(&map_path, &cfg.localize, &models)?;
        let name = format!("{}/{}", localizer.map().kind(), Variant::Full.name());
        let mut results = evaluate_variants(
            localizer.opened(),
            localizer.featurizer(),
            &dataset,
            &cfg.localize,
            &[Variant::Full],
            &[name],
            split,
            limit,
            &mut |_| {},
        )?
        .remove(0);
        let poses = &dataset.poses;
        if poses.source != neuraloc::data::PoseSource::Dataset || poses.scale != 1.0 {
            results.ground_truth = Some(poses.describe());
        }
        if let Some(out) = &out {
            write_report(&results, out)?;
            write_exchange_files(&results, poses, out)?;
            let colmap = colmap_images(&results, &dataset, localizer.map(), &cfg.localize);
            write_colmap_model(&out.join("colmap"), &colmap)?;
        }
        Ok(serde_json::to_string(&results)?)
    })
    .map_err(error)
}

/// Reads an image file (PNG or JPEG) as RGB: `(bytes, width, height)`.
#[pyfunction]
fn read_rgb(py: Python<'_>, path: PathBuf) -> PyResult<(Py<PyBytes>, u32, u32)> {
    let (rgb, w, h) = py
        .allow_threads(|| {
            let img = image::open(&path)
                .map_err(|e| anyhow::anyhow!("cannot read the image {}: {e}", path.display()))?
                .to_rgb8();
            let (w, h) = img.dimensions();
            Ok::<_, anyhow::Error>((img.into_raw(), w, h))
        })
        .map_err(error)?;
    Ok((PyBytes::new(py, &rgb).unbind(), w, h))
}

/// Writes a synthetic room (rendered RGB-D frames with exact poses) in the own-data format, as
/// `neuraloc dataset synth` does: `frames` mapping and `queries` query frames.
#[pyfunction]
#[pyo3(signature = (out, seed=0, frames=20, queries=10, width=640, height=480))]
fn synth_room(
    py: Python<'_>,
    out: PathBuf,
    seed: u64,
    frames: usize,
    queries: usize,
    width: u32,
    height: u32,
) -> PyResult<()> {
    py.allow_threads(|| -> anyhow::Result<()> {
        anyhow::ensure!(width > 0 && height > 0, "width and height must be positive");
        let config = SynthConfig::new(seed, width, height).with_frames(frames, queries);
        SyntheticScene::new(config)?.write(&out)?;
        Ok(())
    })
    .map_err(error)
}

/// A map opened with the networks it was built with, ready to localize images.
#[pyclass(frozen, name = "Localizer", module = "neuraloc._neuraloc")]
struct NativeLocalizer {
    inner: Localizer,
}

#[pymethods]
impl NativeLocalizer {
    #[new]
    #[pyo3(signature = (map_path, config=None, models=None))]
    fn new(
        py: Python<'_>,
        map_path: PathBuf,
        config: Option<PathBuf>,
        models: Option<PathBuf>,
    ) -> PyResult<Self> {
        py.allow_threads(|| -> anyhow::Result<Self> {
            let (cfg, models) = config_and_models(config.as_deref(), models)?;
            let inner = Localizer::open(&map_path, &cfg.localize, &models)
                .map_err(|e| anyhow::anyhow!("cannot open the map {}: {e}", map_path.display()))?;
            neuraloc_util::process::return_large_frees_promptly();
            Ok(Self { inner })
        })
        .map_err(error)
    }

    /// The mapping camera: `(fx, fy, cx, cy, width, height)`.
    fn camera(&self) -> (f64, f64, f64, f64, u32, u32) {
        let k = self.inner.map_camera();
        (k.fx, k.fy, k.cx, k.cy, k.width, k.height)
    }

    /// Localizes an RGB image (`width * height * 3` bytes) taken with intrinsics
    /// `(fx, fy, cx, cy)`; `prior`: a camera-to-world 4x4 matrix (16 numbers, row-major) near
    /// which to search first. Returns the answer as JSON.
    #[pyo3(signature = (rgb, width, height, intrinsics, prior=None))]
    fn localize(
        &self,
        py: Python<'_>,
        rgb: &[u8],
        width: u32,
        height: u32,
        intrinsics: [f64; 4],
        prior: Option<[f64; 16]>,
    ) -> PyResult<String> {
        py.allow_threads(|| -> anyhow::Result<String> {
            let image =
                image::RgbImage::from_raw(width, height, rgb.to_vec()).ok_or_else(|| {
                    anyhow::anyhow!(
                        "image: {} bytes for {width}x{height} RGB ({} expected)",
                        rgb.len(),
                        width as usize * height as usize * 3
                    )
                })?;
            let [fx, fy, cx, cy] = intrinsics;
            let k = Intrinsics::new(fx, fy, cx, cy, width, height)
                .map_err(|e| anyhow::anyhow!("intrinsics: {e}"))?;
            let prior = prior
                .map(|m| {
                    pose_from_matrix(&nalgebra::Matrix4::from_row_slice(&m))
                        .map_err(|e| anyhow::anyhow!("prior: not a camera pose: {e}"))
                })
                .transpose()?;
            let l = self.inner.localize_near(&image, &k, prior.as_ref())?;
            let mut v = self.inner.to_json(&l);
            // COLMAP's convention beside ours: world to camera.
            if let Some(p) = l.pose {
                let [qw, qx, qy, qz, tx, ty, tz] = pose_to_wxyz_t(&p.inverse());
                v["qvec"] = json!([qw, qx, qy, qz]);
                v["tvec"] = json!([tx, ty, tz]);
            }
            let inliers = l.correspondences.iter().filter(|c| c.inlier);
            v["points2D"] = json!(inliers.clone().map(|c| c.pixel).collect::<Vec<_>>());
            v["points3D"] = json!(inliers.clone().map(|c| c.point).collect::<Vec<_>>());
            v["point_ids"] = json!(inliers.map(|c| c.point_id).collect::<Vec<_>>());
            Ok(v.to_string())
        })
        .map_err(error)
    }
}

#[pymodule]
fn _neuraloc(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("NeuralocError", m.py().get_type::<NeuralocError>())?;
    m.add_function(wrap_pyfunction!(build_map, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(read_rgb, m)?)?;
    m.add_function(wrap_pyfunction!(synth_room, m)?)?;
    m.add_class::<NativeLocalizer>()?;
    Ok(())
}
