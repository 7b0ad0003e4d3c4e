//! `neuraloc dataset consistency` on a written synthetic scene: exact poses need no correction,
//! and a query whose pose file was moved 4 cm is reported at about 4 cm.

use std::process::Command;

use neuraloc_data::{SynthConfig, SyntheticScene};

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");

#[test]
fn exact_poses_are_consistent_and_a_moved_pose_is_caught() {
    let dir = tempfile::tempdir().unwrap();
    let scene = SyntheticScene::new(SynthConfig::new(5, 160, 120).with_frames(20, 4)).unwrap();
    scene.write(dir.path()).unwrap();
    // Move one query's pose file by 4 cm along x: its depth no longer agrees with the map's.
    let moved = std::fs::read_dir(dir.path().join("query"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".pose.txt"))
        .min()
        .expect("a query pose file");
    let text = std::fs::read_to_string(&moved).unwrap();
    let mut rows: Vec<Vec<f64>> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
        .collect();
    rows[0][3] += 0.04;
    let shifted: Vec<String> = rows
        .iter()
        .map(|r| {
            r.iter()
                .map(|v| format!("{v:.9}"))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    std::fs::write(&moved, shifted.join("\n") + "\n").unwrap();

    let out = dir.path().join("report.json");
    let run = Command::new(BIN)
        .args(["dataset", "consistency"])
        .arg(dir.path())
        .args(["--stride", "2", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("ground-truth correction"), "{stdout}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(report["frames"], 4);
    assert_eq!(report["aligned"], 4, "{report:#}");
    let stem = moved
        .file_name()
        .unwrap()
        .to_string_lossy()
        .replace(".pose.txt", "");
    for f in report["per_frame"].as_array().unwrap() {
        let cm = f["alignment"]["translation_m"].as_f64().unwrap() * 100.0;
        if f["name"].as_str().unwrap().ends_with(&stem) {
            assert!((cm - 4.0).abs() < 0.3, "{}: {cm} cm", f["name"]);
        } else {
            assert!(cm < 0.1, "{}: {cm} cm", f["name"]);
        }
    }
}

#[test]
fn a_split_without_queries_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let run = Command::new(BIN)
        .args(["dataset", "consistency"])
        .arg(dir.path().join("nowhere"))
        .output()
        .unwrap();
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("nowhere"), "{err}");
}
