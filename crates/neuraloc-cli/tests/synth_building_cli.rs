//! `neuraloc dataset synth --building ROOMS`: writes a building that reads back as own data with
//! its metadata, and bad values are errors that name their flag.

use std::process::Command;

use neuraloc::data::synth::{CORRIDOR_END_CLEARANCE_M, CORRIDOR_METRES_PER_VIEW};

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");

fn synth(args: &[&str]) -> (bool, String) {
    let out = Command::new(BIN)
        .args(["dataset", "synth"])
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn building_is_written_and_bad_flags_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("b");
    let out_str = out.to_str().unwrap();
    let tiny = ["--width", "48", "--height", "36", "--seed", "3"];
    let (ok, err) = synth(
        &[
            &[out_str, "--building", "2", "--frames-per-room", "2"][..],
            &tiny,
            &["--depth-noise", "kinect"],
        ]
        .concat(),
    );
    assert!(ok, "{err}");
    assert!(err.contains("2-room building"), "{err}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("building.json")).unwrap()).unwrap();
    assert_eq!(meta["rooms"].as_array().unwrap().len(), 2);
    // 2 rooms x 2 mapping views + a corridor view every 0.75 m of the corridor (less the
    // cameras' clearance from each end); 2 x 1 queries + 2 corridor queries.
    let corridor = &meta["corridor"]["bounds"];
    let length = corridor["max"][0].as_f64().unwrap() - corridor["min"][0].as_f64().unwrap();
    let corridor_views =
        ((length - 2.0 * CORRIDOR_END_CLEARANCE_M) / CORRIDOR_METRES_PER_VIEW).ceil() as usize;
    let frames = meta["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 4 + corridor_views + 4);
    let listed = std::fs::read_to_string(out.join("mapping.txt")).unwrap();
    assert_eq!(listed.lines().count(), 4 + corridor_views);
    assert!(out.join("camera.toml").is_file());

    let other = dir.path().join("other");
    let other_str = other.to_str().unwrap();
    for (args, flag) in [
        (vec!["--building", "0"], "--building"),
        (vec!["--building", "1000"], "--building"),
        (
            vec!["--building", "2", "--frames-per-room", "0"],
            "--frames-per-room",
        ),
        (
            vec!["--building", "2", "--queries-per-room", "5000"],
            "--queries-per-room",
        ),
        // Flags of the building need it, and the room's frame counts do not go with it.
        (vec!["--frames-per-room", "3"], "--building"),
        (vec!["--building", "2", "--frames", "3"], "--frames"),
        (vec!["--depth-noise", "sonar"], "--depth-noise"),
    ] {
        let (ok, err) = synth(&[&[other_str][..], &args, &tiny].concat());
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(flag), "{args:?}: {err}");
    }
}
