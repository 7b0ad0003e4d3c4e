//! `neuraloc score` on the committed excerpt of hloc's published redkitchen estimates (figures
//! from numpy), its files and threshold flags; `--poses` reaching the dataset commands and
//! `bench localize`.

use std::path::Path;
use std::process::Command;

use neuraloc_data::{SynthConfig, SyntheticScene};

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../neuraloc/tests/fixtures/score")
        .join(name)
}

#[test]
fn scores_the_excerpt_and_writes_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(BIN)
        .arg("score")
        .arg(fixture("redkitchen_hloc_sfm_excerpt.txt"))
        .arg("--truth")
        .arg(fixture("redkitchen_sfm_test_excerpt.txt"))
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("100 frames, 2 without an estimate"),
        "{stdout}"
    );
    assert!(
        stdout.contains("| 1.14 | 0.137 | 32.0 | 87.0 | 97.0 | 97.0 |"),
        "{stdout}"
    );
    for f in ["score.json", "score.md", "error_cdf.svg"] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }

    let out = Command::new(BIN)
        .arg("score")
        .arg(fixture("redkitchen_hloc_sfm_excerpt.txt"))
        .arg("--truth")
        .arg(fixture("redkitchen_sfm_test_excerpt.txt"))
        .args(["--thresholds", "3,3", "0.5,0.5"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("3cm/3deg %") && stdout.contains("0.5cm/0.5deg %"),
        "{stdout}"
    );

    let out = Command::new(BIN)
        .arg("score")
        .arg(fixture("redkitchen_hloc_sfm_excerpt.txt"))
        .arg("--truth")
        .arg(fixture("redkitchen_sfm_test_excerpt.txt"))
        .args(["--thresholds", "5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("is not CM,DEG"));
}

#[test]
fn a_pose_list_of_other_frames_is_refused_by_the_dataset_commands() {
    let dir = tempfile::tempdir().unwrap();
    let scene = SyntheticScene::new(SynthConfig::new(2, 96, 72).with_frames(4, 2)).unwrap();
    scene.write(dir.path()).unwrap();
    let list = dir.path().join("other.txt");
    std::fs::write(&list, "office/rgb_1.png 1 0 0 0 0 0 0\n").unwrap();
    // `bench localize` opens the dataset with the pose list before it reads the map: the
    // list's error comes first.
    let no_map = dir.path().join("no-map.nlmap");
    let commands: [Vec<&std::ffi::OsStr>; 2] = [
        vec!["dataset".as_ref(), "info".as_ref()],
        vec!["bench".as_ref(), "localize".as_ref(), no_map.as_os_str()],
    ];
    for command in commands {
        let out = Command::new(BIN)
            .args(&command)
            .arg(dir.path())
            .arg("--poses")
            .arg(&list)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{command:?}");
        assert!(
            stderr.contains("other.txt") && stderr.contains("names none of"),
            "{command:?}: {stderr}"
        );
    }
}

#[test]
fn bench_localize_refuses_the_pose_flags_without_a_dataset() {
    let out = Command::new(BIN)
        .args(["bench", "localize", "--poses", "sfm"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("need MAP and DIR"), "{stderr}");
}

#[test]
fn t_colour_depth_places_the_depth_of_a_pose_list_and_bad_values_are_refused() {
    use neuraloc_data::pose_list::write_pose_list;
    use neuraloc_data::{Dataset, PoseEntry};
    let dir = tempfile::tempdir().unwrap();
    let scene = SyntheticScene::new(SynthConfig::new(2, 96, 72).with_frames(4, 2)).unwrap();
    scene.write(dir.path()).unwrap();
    let entries: Vec<PoseEntry> = scene
        .mapping()
        .iter()
        .chain(scene.query())
        .map(|f| PoseEntry {
            name: format!("{}.png", f.name),
            pose: f.pose,
            focal: None,
        })
        .collect();
    let list = dir.path().join("exact.txt");
    write_pose_list(&list, &entries).unwrap();
    let info = |extrinsic: &str| {
        Command::new(BIN)
            .args(["dataset", "info"])
            .arg(dir.path())
            .arg("--poses")
            .arg(&list)
            .arg(format!("--t-colour-depth={extrinsic}"))
            .output()
            .unwrap()
    };
    let out = info("1,0,0,0,-0.02,0,0");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("depth placed 2.00 cm / 0.00 deg"),
        "{stderr}"
    );

    let out = info("1,0,0");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("expected 7 comma-separated numbers"),
        "{stderr}"
    );
    let out = info("0.5,0,0,0,0,0,0");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("poses.t_colour_depth") && stderr.contains("unit length"),
        "{stderr}"
    );
}
