//! A crash or Ctrl-C during `neuraloc map` leaves no partial map, and the next run resumes:
//! the real binary maps a small synthetic scene, is killed (SIGKILL) after its first
//! checkpoint, rerun (it resumes) and interrupted (SIGINT) after a later checkpoint, refused
//! when rerun with other settings, and finally rerun to completion. Each time: no map file,
//! no sidecar, no temporary file; at the end a complete map whose report says where it resumed.
//!
//! Needs the model weights in shared/models (skipped locally without them, fails under CI).

#![cfg(unix)]

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

use neuraloc::config::Config;
use neuraloc::map::NeuralMap;
use neuraloc::mapping::report::MappingReport;
use neuraloc::mapping::{checkpoint_path, sidecar_path};

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");
const ITERATIONS: u64 = 280;
const EVERY: u64 = 40;

fn start_map(scene: &Path, out: &Path, config: &Path, log: &Path, extra: &[&str]) -> Child {
    let log = std::fs::File::create(log).unwrap();
    let mut cmd = Command::new(BIN);
    // A command a non-interactive shell runs in the background (`cmd &`) starts with SIGINT
    // ignored, and its children inherit that: the map would then shrug off the test's Ctrl-C.
    // Restore the default action, which is what a terminal's Ctrl-C meets.
    // SAFETY: `signal` is async-signal-safe, and nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    cmd.arg("map")
        .arg(scene)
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

fn modified(p: &Path) -> Option<SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

/// Waits until `ckpt` exists and differs from `before` (a new checkpoint was written).
fn wait_for_checkpoint(child: &mut Child, ckpt: &Path, before: Option<SystemTime>, log: &Path) {
    let t = Instant::now();
    loop {
        if let Some(m) = modified(ckpt) {
            if Some(m) != before {
                return;
            }
        }
        if let Ok(Some(status)) = child.try_wait() {
            panic!(
                "neuraloc map ended ({status}) before a checkpoint: {}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
        }
        assert!(t.elapsed() < Duration::from_secs(120), "no checkpoint");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Files beside the map other than the checkpoint and its fingerprint.
fn leftovers(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".room.nlmap") || n.starts_with("room.nlmap"))
        .filter(|n| n != "room.nlmap.ckpt" && n != "room.nlmap.ckpt.fit.json")
        .collect();
    v.sort();
    v
}

#[test]
fn killed_and_interrupted_mapping_resumes_to_a_complete_map() {
    let Some(models) = neuraloc::data::shared::require_shared("models") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    let st = Command::new(BIN)
        .args(["dataset", "synth"])
        .arg(&scene)
        .args([
            "--seed",
            "3",
            "--frames",
            "6",
            "--queries",
            "1",
            "--width",
            "160",
            "--height",
            "120",
        ])
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    // The map's folder does not exist yet: `map` makes it.
    let maps = tmp.path().join("maps");
    let out: PathBuf = maps.join("room.nlmap");
    let ckpt = checkpoint_path(&out);
    let config = tmp.path().join("run.toml");
    std::fs::write(
        &config,
        format!(
            "[features]\nmapping_keypoints = 256\nmodels_dir = {:?}\ncache_dir = {:?}\n\
             [mapping]\niterations = {ITERATIONS}\ncheckpoint_every = {EVERY}\n",
            models.display().to_string(),
            tmp.path().join("cache").display().to_string()
        ),
    )
    .unwrap();
    let log = tmp.path().join("log.txt");
    let no_map = |when: &str| {
        assert!(!out.exists(), "{when}: a map file");
        assert!(!sidecar_path(&out).exists(), "{when}: a sidecar");
        assert!(ckpt.exists(), "{when}: no checkpoint");
        assert_eq!(leftovers(&maps), Vec::<String>::new(), "{when}");
    };

    // 1. SIGKILL after the first checkpoint.
    let mut child = start_map(&scene, &out, &config, &log, &[]);
    wait_for_checkpoint(&mut child, &ckpt, None, &log);
    child.kill().unwrap();
    child.wait().unwrap();
    no_map("after SIGKILL");

    // 2. The rerun resumes; SIGINT (Ctrl-C) after its next checkpoint.
    let before = modified(&ckpt);
    let mut child = start_map(&scene, &out, &config, &log, &[]);
    wait_for_checkpoint(&mut child, &ckpt, before, &log);
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let status = child.wait().unwrap();
    assert!(
        !status.success(),
        "the run ended ({status}) before SIGINT reached it"
    );
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("resuming at iteration"), "{text}");
    no_map("after SIGINT");

    // 3. Other settings do not fit the checkpoint: refused, naming what differs.
    let kept = std::fs::read(&ckpt).unwrap();
    let st = start_map(&scene, &out, &config, &log, &["--seed", "9"])
        .wait()
        .unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(!st.success(), "{text}");
    assert!(
        text.contains("does not fit") && text.contains("seed") && text.contains("--restart"),
        "{text}"
    );
    assert_eq!(
        std::fs::read(&ckpt).unwrap(),
        kept,
        "the checkpoint is kept"
    );
    no_map("after a refused rerun");

    // 4. The last run resumes and completes.
    let st = start_map(&scene, &out, &config, &log, &[]).wait().unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(st.success(), "{text}");
    let resumed: u64 = text
        .split("resuming at iteration ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("did not resume: {text}"));
    assert!(
        resumed >= 2 * EVERY && (resumed / EVERY) * EVERY == resumed,
        "{resumed}"
    );
    let report = MappingReport::read(&sidecar_path(&out)).unwrap();
    assert_eq!(report.resumed_from, Some(resumed));
    assert_eq!(report.iterations, ITERATIONS);
    let map = NeuralMap::load(&out).unwrap();
    assert_eq!(map.keyframes.len(), 6);
    assert!(!ckpt.exists(), "a finished run removes its checkpoint");
    assert_eq!(
        leftovers(&maps),
        ["room.nlmap", "room.nlmap.config.toml", "room.nlmap.json"]
    );
    // The effective config beside the map reruns the same settings.
    let cfg = Config::load(&neuraloc::config::map_config_path(&out)).unwrap();
    assert_eq!(cfg.mapping.iterations.get(), Some(ITERATIONS));
    assert_eq!(cfg.mapping.checkpoint_every, EVERY);
    let p = cfg.provenance.unwrap();
    assert_eq!(p.neuraloc_version, env!("CARGO_PKG_VERSION"));
    assert!(
        p.models.iter().any(|m| m.name == "xfeat.pt" && m.bytes > 0),
        "{p:?}"
    );
}
