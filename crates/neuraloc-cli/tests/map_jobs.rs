//! A building mapped as separate jobs, each its own process of the real binary, as a scheduler
//! would run them: `--plan`, then `--submap I` for every submap (one of them killed with
//! SIGKILL after its first checkpoint and rerun: it resumes), then `--merge`. A merge before
//! every part is built, a submap the plan does not have and a job with other settings are
//! refused with errors that say so; the merged map holds one field per submap and the parts
//! are gone.
//!
//! Needs the model weights in shared/models (skipped locally without them, fails under CI).

#![cfg(unix)]

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use neuraloc::map::NeuralMap;
use neuraloc::mapping::report::MappingReport;
use neuraloc::mapping::sidecar_path;
use neuraloc::mapping::submapped::{part_path, parts_dir, plan_path, MappingPlan};

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");

fn map(dataset: &Path, out: &Path, config: &Path, log: &Path, extra: &[&str]) -> Child {
    let log = std::fs::File::create(log).unwrap();
    Command::new(BIN)
        .arg("map")
        .arg(dataset)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(config)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap()
}

/// Runs a job to its end: whether it succeeded, and its log.
fn run(dataset: &Path, out: &Path, config: &Path, log: &Path, extra: &[&str]) -> (bool, String) {
    let ok = map(dataset, out, config, log, extra)
        .wait()
        .unwrap()
        .success();
    (ok, std::fs::read_to_string(log).unwrap_or_default())
}

#[test]
fn a_building_maps_as_plan_jobs_and_merge_and_a_killed_job_resumes() {
    let Some(models) = neuraloc::data::shared::require_shared("models") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let building = tmp.path().join("building");
    let st = Command::new(BIN)
        .args(["dataset", "synth"])
        .arg(&building)
        .args([
            "--building",
            "2",
            "--frames-per-room",
            "10",
            "--queries-per-room",
            "1",
        ])
        .args(["--width", "160", "--height", "120", "--seed", "5"])
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    let out = tmp.path().join("maps").join("building.nlmap");
    std::fs::create_dir(out.parent().unwrap()).unwrap();
    let config = tmp.path().join("run.toml");
    // With its corridor mapped every 0.75 m this building plans as one submap under the
    // derived extent cap (8 m); a 4 m cap keeps it at two or more.
    std::fs::write(
        &config,
        format!(
            "[features]\nmapping_keypoints = 256\nmodels_dir = {:?}\ncache_dir = {:?}\n\
             [mapping]\niterations = 240\ncheckpoint_every = 40\nsubmap_extent_m = 4.0\n",
            models.display().to_string(),
            tmp.path().join("cache").display().to_string()
        ),
    )
    .unwrap();
    let log = tmp.path().join("log.txt");

    // 1. The plan.
    let (ok, text) = run(&building, &out, &config, &log, &["--plan"]);
    assert!(ok, "{text}");
    let plan = MappingPlan::read(&plan_path(&out)).unwrap();
    let n = plan.partition.submaps.len();
    assert!(n >= 2, "{n} submaps");
    assert!(!out.exists());

    // Refused: a merge before the parts, a submap the plan lacks, other settings.
    let (ok, text) = run(&building, &out, &config, &log, &["--merge"]);
    assert!(!ok && text.contains("not built yet"), "{text}");
    let (ok, text) = run(&building, &out, &config, &log, &["--submap", "99"]);
    assert!(!ok && text.contains("no submap 99"), "{text}");
    let (ok, text) = run(
        &building,
        &out,
        &config,
        &log,
        &["--submap", "0", "--seed", "9"],
    );
    assert!(!ok && text.contains("other mapping settings"), "{text}");

    // 2. Every job but the first runs to its end.
    for i in 1..n {
        let (ok, text) = run(
            &building,
            &out,
            &config,
            &log,
            &["--submap", &i.to_string()],
        );
        assert!(ok, "submap {i}: {text}");
        assert!(part_path(&out, i).exists());
    }
    // The first is killed after its first checkpoint, and rerun: it resumes.
    let part = part_path(&out, 0);
    let ckpt = neuraloc::mapping::checkpoint_path(&part);
    let mut child = map(&building, &out, &config, &log, &["--submap", "0"]);
    let t = Instant::now();
    while !ckpt.exists() {
        if let Ok(Some(status)) = child.try_wait() {
            panic!(
                "the job ended ({status}) before a checkpoint: {}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        assert!(t.elapsed() < Duration::from_secs(180), "no checkpoint");
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!part.exists(), "a killed job leaves no part");
    let (ok, text) = run(&building, &out, &config, &log, &["--submap", "0"]);
    assert!(ok, "{text}");
    assert!(text.contains("resuming at iteration"), "{text}");
    assert!(part.exists() && !ckpt.exists());

    // 3. The merge.
    let (ok, text) = run(&building, &out, &config, &log, &["--merge"]);
    assert!(ok, "{text}");
    assert!(!parts_dir(&out).exists(), "the parts are removed");
    let m = NeuralMap::load(&out).unwrap();
    assert_eq!(m.submaps.len(), n);
    let owned: usize = plan.partition.submaps.iter().map(|s| s.frames.len()).sum();
    assert_eq!(m.keyframes.len(), owned);
    let report = MappingReport::read(&sidecar_path(&out)).unwrap();
    assert_eq!(report.submaps.len(), n);
    assert_eq!(report.map_bytes, std::fs::metadata(&out).unwrap().len());
    // Each submap trained for its share of the 240 iterations (its own frames against the
    // median submap's).
    for (i, s) in report.submaps.iter().enumerate() {
        let share = neuraloc::mapping::submapped::iteration_share(&plan.partition, i);
        assert_eq!(s.iterations, (240.0 * share).round() as u64, "{report:?}");
    }
}
