//! The geometry benchmark behind `neuraloc bench geometry`: seeded absolute-pose cases
//! (500 / 1000 / 2000 correspondences, 1 px noise, 10 / 50 / 80 % outliers) and assignment
//! cases, one JSON record per case, plus the binary problem file shared with
//! `bench/poselib_compare.py` so that PoseLib sees exactly the same problems.
//!
//! Problem file (little endian): magic `NLPNPv1\n`, u64 problem count, f64 threshold in pixels;
//! then per problem: u32 label length and label bytes, u64 n, 16 f64 (fx fy cx cy width height
//! outlier_ratio noise_px scene_depth qw qx qy qz tx ty tz of `T_world_cam`), 2n f64 pixels
//! (u, v interleaved), 3n f64 world points (x, y, z interleaved).

use nalgebra::{Point2, Point3};
use neuraloc_geometry::assignment::{max_weight_matching_dense, max_weight_matching_sparse};
use neuraloc_geometry::camera::Intrinsics;
use neuraloc_geometry::metrics::{median, median_with_failures};
use neuraloc_geometry::pose::{pose_from_quaternion, pose_to_wxyz_t};
use neuraloc_geometry::ransac::{estimate_absolute_pose, RansacConfig};
use neuraloc_geometry::synthetic::{sparse_assignment_problem, PnpProblem, PnpProblemSpec};
use neuraloc_util::clock::thread_cpu_seconds;
use neuraloc_util::fs::write_atomically;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Success: rotation below this (degrees) ...
pub const SUCCESS_ROT_DEG: f64 = 1.0;
/// ... and camera-centre error below this fraction of the scene depth.
pub const SUCCESS_TRANS_REL: f64 = 0.01;
/// Pixel threshold used by the benchmark (for both implementations).
pub const BENCH_THRESHOLD_PX: f64 = 4.0;

const MAGIC: &[u8; 8] = b"NLPNPv1\n";

/// One benchmark record (a JSON object).
#[derive(Debug, Clone, Serialize)]
pub struct BenchRecord {
    #[serde(rename = "impl")]
    pub implementation: String,
    pub case: String,
    pub n: usize,
    pub outlier_ratio: Option<f64>,
    pub noise_px: Option<f64>,
    pub threshold_px: Option<f64>,
    pub problems: usize,
    pub success_rate: Option<f64>,
    pub median_rot_deg: Option<f64>,
    pub median_trans_rel: Option<f64>,
    /// Mean wall-clock milliseconds per call.
    pub ms_per_call: f64,
    pub median_ms: f64,
    /// Mean CPU milliseconds per call of the calling thread (robust to other processes).
    pub cpu_ms_per_call: f64,
    pub median_iterations: Option<f64>,
    /// Free-form details (assignment sizes, checks).
    pub note: String,
}

/// A labelled set of problems.
#[derive(Debug, Clone)]
pub struct PnpCase {
    pub label: String,
    pub outlier_ratio: f64,
    pub noise_px: f64,
    pub problems: Vec<PnpProblem>,
}

/// The standard cases, `per_case` problems each, seeded from `seed`.
pub fn standard_cases(per_case: usize, seed: u64) -> Vec<PnpCase> {
    let mut cases = Vec::new();
    for (ci, &n) in [500usize, 1000, 2000].iter().enumerate() {
        for (oi, &ratio) in [0.1, 0.5, 0.8].iter().enumerate() {
            let spec = PnpProblemSpec {
                n,
                outlier_ratio: ratio,
                noise_px: 1.0,
                ..PnpProblemSpec::default()
            };
            let base = seed
                .wrapping_mul(1_000_003)
                .wrapping_add((ci * 3 + oi) as u64 * 100_000);
            let problems = (0..per_case)
                .map(|k| PnpProblem::generate(&spec, base + k as u64))
                .collect();
            cases.push(PnpCase {
                label: format!("pnp_n{n}_out{}", (ratio * 100.0).round() as u32),
                outlier_ratio: ratio,
                noise_px: 1.0,
                problems,
            });
        }
    }
    cases
}

/// CPU time of the calling thread, in milliseconds (NaN where the clock is not available).
fn thread_cpu_ms() -> f64 {
    thread_cpu_seconds() * 1e3
}

/// The timings of the calls of one case: wall-clock milliseconds per call, and the CPU
/// milliseconds of the calling thread over all calls.
#[derive(Default)]
struct Timings {
    wall_ms: Vec<f64>,
    cpu_ms: f64,
}

impl Timings {
    /// Runs `f` once and records its wall-clock and CPU time.
    fn time<T>(&mut self, f: impl FnOnce() -> T) -> T {
        let (t0, c0) = (Instant::now(), thread_cpu_ms());
        let out = f();
        self.wall_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        self.cpu_ms += thread_cpu_ms() - c0;
        out
    }

    /// (mean wall-clock ms per call, median wall-clock ms, mean CPU ms per call).
    fn per_call(self) -> (f64, f64, f64) {
        let calls = self.wall_ms.len().max(1) as f64;
        let mean = self.wall_ms.iter().sum::<f64>() / calls;
        (mean, median(self.wall_ms), self.cpu_ms / calls)
    }
}

/// Runs neuraloc's LO-RANSAC on every problem of a case, sequentially (timings are per call on
/// one thread, as PoseLib's are).
pub fn run_pnp_case(case: &PnpCase, threshold_px: f64) -> BenchRecord {
    let mut rot = Vec::with_capacity(case.problems.len());
    let mut trans = Vec::with_capacity(case.problems.len());
    let mut timings = Timings {
        wall_ms: Vec::with_capacity(case.problems.len()),
        cpu_ms: 0.0,
    };
    let mut iters = Vec::with_capacity(case.problems.len());
    let mut successes = 0usize;
    for (k, p) in case.problems.iter().enumerate() {
        let cfg = RansacConfig {
            seed: k as u64,
            ..RansacConfig::with_threshold(threshold_px)
        };
        let out = timings.time(|| estimate_absolute_pose(&p.pixels, &p.world, &p.intrinsics, &cfg));
        match out.ok().as_ref().and_then(|o| {
            iters.push(o.iterations() as f64);
            o.pose().cloned()
        }) {
            Some(est) => {
                let (r, t) = p.errors(&est.t_world_cam);
                if r < SUCCESS_ROT_DEG && t < SUCCESS_TRANS_REL {
                    successes += 1;
                }
                rot.push(Some(r));
                trans.push(Some(t));
            }
            None => {
                rot.push(None);
                trans.push(None);
            }
        }
    }
    let count = case.problems.len();
    let n = case.problems.first().map_or(0, |p| p.pixels.len());
    let (ms_per_call, median_ms, cpu_ms_per_call) = timings.per_call();
    BenchRecord {
        implementation: "neuraloc".into(),
        case: case.label.clone(),
        n,
        outlier_ratio: Some(case.outlier_ratio),
        noise_px: Some(case.noise_px),
        threshold_px: Some(threshold_px),
        problems: count,
        success_rate: (count > 0).then(|| successes as f64 / count as f64),
        median_rot_deg: median_with_failures(&rot),
        median_trans_rel: median_with_failures(&trans),
        ms_per_call,
        median_ms,
        cpu_ms_per_call,
        median_iterations: (!iters.is_empty()).then(|| median(iters)),
        note: String::new(),
    }
}

/// Assignment cases: sparse 2000 x 3000 with 5 candidates per row (the localization shape),
/// checked against the dense solver on a smaller instance, and a dense 500 x 500 full matrix.
pub fn run_assignment_cases(repeats: usize, seed: u64) -> Vec<BenchRecord> {
    let mut out = Vec::new();
    let repeats = repeats.max(1);
    // Sparse, timed.
    let (rows, cols, per_row) = (2000, 3000, 5);
    let problems: Vec<_> = (0..repeats)
        .map(|k| sparse_assignment_problem(rows, cols, per_row, seed + k as u64))
        .collect();
    let mut timings = Timings::default();
    let mut matched = Vec::new();
    for cands in &problems {
        let m = timings.time(|| max_weight_matching_sparse(rows, cols, cands, 0.0));
        matched.push(m.expect("well-formed problem").pairs.len() as f64);
    }
    // Sparse == dense on a size the dense solver handles quickly.
    let (vr, vc) = (300, 450);
    let mut agree = 0;
    for k in 0..repeats {
        let cands = sparse_assignment_problem(vr, vc, per_row, seed + 1000 + k as u64);
        let mut dense = vec![f64::NEG_INFINITY; vr * vc];
        for &(r, c, s) in &cands {
            dense[r * vc + c] = s;
        }
        let d = max_weight_matching_dense(&dense, vr, vc, 0.0).expect("well-formed");
        let s = max_weight_matching_sparse(vr, vc, &cands, 0.0).expect("well-formed");
        if (d.total - s.total).abs() <= 1e-9 * d.total.abs().max(1.0) {
            agree += 1;
        }
    }
    out.push(assignment_record(
        format!("assignment_sparse_{rows}x{cols}_k{per_row}"),
        rows,
        timings,
        Some(agree as f64 / repeats as f64),
        format!(
            "success_rate = fraction of {vr}x{vc} sparse problems where sparse total == dense total; median pairs matched {}",
            median(matched)
        ),
    ));
    // Dense full matrix, timed.
    let dn = 500;
    let mut timings = Timings::default();
    for k in 0..repeats.min(5) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 5000 + k as u64);
        let dense: Vec<f64> = (0..dn * dn).map(|_| rng.gen_range(0.0..1.0)).collect();
        let m = timings.time(|| max_weight_matching_dense(&dense, dn, dn, 0.0));
        assert!(m.expect("well-formed").pairs.len() <= dn);
    }
    out.push(assignment_record(
        format!("assignment_dense_{dn}x{dn}"),
        dn,
        timings,
        None,
        "uniform random scores in [0, 1)".into(),
    ));
    out
}

/// The record of an assignment case of `n` rows: one problem per timed call.
fn assignment_record(
    case: String,
    n: usize,
    timings: Timings,
    success_rate: Option<f64>,
    note: String,
) -> BenchRecord {
    let problems = timings.wall_ms.len();
    let (ms_per_call, median_ms, cpu_ms_per_call) = timings.per_call();
    BenchRecord {
        implementation: "neuraloc".into(),
        case,
        n,
        outlier_ratio: None,
        noise_px: None,
        threshold_px: None,
        problems,
        success_rate,
        median_rot_deg: None,
        median_trans_rel: None,
        ms_per_call,
        median_ms,
        cpu_ms_per_call,
        median_iterations: None,
        note,
    }
}

/// Why a problem file could not be read or written.
#[derive(Debug)]
pub enum ProblemFileError {
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    BadMagic {
        path: PathBuf,
    },
    Corrupt {
        path: PathBuf,
        what: String,
    },
}

impl std::fmt::Display for ProblemFileError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Io { path, source } => write!(f, "{}: {source}", path.display()),
            Self::BadMagic { path } => write!(
                f,
                "{}: not a neuraloc PnP problem file (bad magic)",
                path.display()
            ),
            Self::Corrupt { path, what } => {
                write!(f, "{}: truncated or corrupt ({what})", path.display())
            }
        }
    }
}

impl std::error::Error for ProblemFileError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Io { source, .. } => Some(source),
            Self::BadMagic { .. } | Self::Corrupt { .. } => None,
        }
    }
}

fn put_f64(buf: &mut Vec<u8>, v: f64) {
    buf.extend_from_slice(&v.to_le_bytes());
}

/// Writes the cases to `path`, atomically (a temporary file renamed at the end).
pub fn write_problem_file(
    path: &Path,
    cases: &[PnpCase],
    threshold_px: f64,
) -> Result<(), ProblemFileError> {
    let total: usize = cases.iter().map(|c| c.problems.len()).sum();
    let mut buf = Vec::new();
    buf.extend_from_slice(MAGIC);
    buf.extend_from_slice(&(total as u64).to_le_bytes());
    put_f64(&mut buf, threshold_px);
    for case in cases {
        for p in &case.problems {
            buf.extend_from_slice(&(case.label.len() as u32).to_le_bytes());
            buf.extend_from_slice(case.label.as_bytes());
            buf.extend_from_slice(&(p.pixels.len() as u64).to_le_bytes());
            let k = &p.intrinsics;
            let q = pose_to_wxyz_t(&p.t_world_cam);
            for v in [
                k.fx,
                k.fy,
                k.cx,
                k.cy,
                k.width as f64,
                k.height as f64,
                case.outlier_ratio,
                case.noise_px,
                p.scene_depth,
            ]
            .into_iter()
            .chain(q)
            {
                put_f64(&mut buf, v);
            }
            for px in &p.pixels {
                put_f64(&mut buf, px.x);
                put_f64(&mut buf, px.y);
            }
            for x in &p.world {
                put_f64(&mut buf, x.x);
                put_f64(&mut buf, x.y);
                put_f64(&mut buf, x.z);
            }
        }
    }
    write_atomically(path, &buf).map_err(|source| ProblemFileError::Io {
        path: path.to_path_buf(),
        source,
    })
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl Reader<'_> {
    fn take(&mut self, n: usize, what: &str) -> Result<&[u8], ProblemFileError> {
        if self.data.len() - self.pos < n {
            return Err(ProblemFileError::Corrupt {
                path: self.path.to_path_buf(),
                what: format!("file ends inside {what}"),
            });
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u64(&mut self, what: &str) -> Result<u64, ProblemFileError> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
    fn u32(&mut self, what: &str) -> Result<u32, ProblemFileError> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn f64(&mut self, what: &str) -> Result<f64, ProblemFileError> {
        let v = f64::from_le_bytes(self.take(8, what)?.try_into().unwrap());
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.corrupt(&format!("non-finite value in {what}")))
        }
    }
    fn corrupt(&self, what: &str) -> ProblemFileError {
        ProblemFileError::Corrupt {
            path: self.path.to_path_buf(),
            what: what.to_string(),
        }
    }
}

/// Reads a problem file; problems with the same label, in file order, form one case.
pub fn read_problem_file(path: &Path) -> Result<(f64, Vec<PnpCase>), ProblemFileError> {
    let data = std::fs::read(path).map_err(|source| ProblemFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if data.len() < 8 || &data[..8] != MAGIC {
        return Err(ProblemFileError::BadMagic {
            path: path.to_path_buf(),
        });
    }
    let mut r = Reader {
        data: &data,
        pos: 8,
        path,
    };
    let count = r.u64("the header")? as usize;
    let threshold = r.f64("the header")?;
    if threshold <= 0.0 {
        return Err(r.corrupt("threshold must be positive"));
    }
    let mut cases: Vec<PnpCase> = Vec::new();
    for index in 0..count {
        let what = format!("problem {index}");
        let len = r.u32(&what)? as usize;
        let label = String::from_utf8(r.take(len, &what)?.to_vec())
            .map_err(|_| r.corrupt(&format!("{what}: label is not UTF-8")))?;
        let n = r.u64(&what)? as usize;
        if n.saturating_mul(40) > data.len() {
            return Err(r.corrupt(&format!("{what}: implausible point count {n}")));
        }
        let mut h = [0.0; 16];
        for v in h.iter_mut() {
            *v = r.f64(&what)?;
        }
        let intrinsics = Intrinsics::new(h[0], h[1], h[2], h[3], h[4] as u32, h[5] as u32)
            .map_err(|e| r.corrupt(&format!("{what}: {e}")))?;
        let t_world_cam = pose_from_quaternion([h[13], h[14], h[15]], [h[9], h[10], h[11], h[12]])
            .map_err(|e| r.corrupt(&format!("{what}: {e}")))?;
        let mut pixels = Vec::with_capacity(n);
        for _ in 0..n {
            pixels.push(Point2::new(r.f64(&what)?, r.f64(&what)?));
        }
        let mut world = Vec::with_capacity(n);
        for _ in 0..n {
            world.push(Point3::new(r.f64(&what)?, r.f64(&what)?, r.f64(&what)?));
        }
        let problem = PnpProblem {
            intrinsics,
            pixels,
            world,
            is_inlier: Vec::new(),
            t_world_cam,
            scene_depth: h[8],
        };
        match cases.last_mut() {
            Some(c) if c.label == label => c.problems.push(problem),
            _ => cases.push(PnpCase {
                label,
                outlier_ratio: h[6],
                noise_px: h[7],
                problems: vec![problem],
            }),
        }
    }
    if r.pos != data.len() {
        return Err(r.corrupt("trailing bytes after the last problem"));
    }
    Ok((threshold, cases))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problem_file_round_trips_and_rejects_garbage() {
        let dir = std::env::temp_dir().join(format!("nl-geom-bench-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("problems.bin");
        let mut cases = standard_cases(2, 1);
        cases.truncate(2);
        write_problem_file(&path, &cases, 3.5).unwrap();
        let (thr, back) = read_problem_file(&path).unwrap();
        assert_eq!(thr, 3.5);
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].problems[1].pixels, cases[1].problems[1].pixels);
        assert_eq!(back[0].problems[0].world, cases[0].problems[0].world);
        let (r, t) = back[0].problems[0].errors(&cases[0].problems[0].t_world_cam);
        assert!(r < 1e-6 && t < 1e-9);
        // Truncated.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 5]).unwrap();
        assert!(matches!(
            read_problem_file(&path),
            Err(ProblemFileError::Corrupt { .. })
        ));
        std::fs::write(&path, b"hello world").unwrap();
        assert!(matches!(
            read_problem_file(&path),
            Err(ProblemFileError::BadMagic { .. })
        ));
        assert!(matches!(
            read_problem_file(&dir.join("missing.bin")),
            Err(ProblemFileError::Io { .. })
        ));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn small_case_runs_and_succeeds() {
        let mut case = standard_cases(3, 2).swap_remove(1); // 500 points, 50 % outliers
        case.problems.truncate(3);
        let rec = run_pnp_case(&case, BENCH_THRESHOLD_PX);
        assert_eq!(rec.problems, 3);
        assert_eq!(rec.success_rate, Some(1.0));
        assert!(rec.median_rot_deg.unwrap() < 0.5);
    }
}
