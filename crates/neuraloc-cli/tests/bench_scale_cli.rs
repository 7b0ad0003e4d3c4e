//! `neuraloc bench scale --keep DIR --reuse`: a kept building from other settings is refused,
//! naming its file, instead of being judged against the rooms these settings give.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");

#[test]
fn reuse_refuses_a_kept_building_of_other_settings() {
    let dir = tempfile::tempdir().unwrap();
    let size = dir.path().join("rooms-1");
    let building = size.join("building");
    // A one-room building of seed 5, where the benchmark below asks for seed 7.
    let out = Command::new(BIN)
        .args(["dataset", "synth"])
        .arg(&building)
        .args([
            "--building",
            "1",
            "--width",
            "48",
            "--height",
            "36",
            "--seed",
            "5",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // What a finished run leaves besides the building (the map is never read here).
    std::fs::write(size.join("building.nlmap"), b"").unwrap();
    std::fs::write(
        size.join("mapping_usage.json"),
        r#"{"wall_seconds": 1.0, "cpu_seconds": 1.0, "peak_rss_bytes": 1}"#,
    )
    .unwrap();
    let before = std::fs::read(building.join("building.json")).unwrap();

    let out = Command::new(BIN)
        .args([
            "bench", "scale", "--rooms", "1", "--width", "48", "--height", "36",
        ])
        .args(["--seed", "7", "--reuse", "--keep"])
        .arg(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("building.json"), "{err}");
    assert!(err.contains("another building"), "{err}");
    assert!(err.contains("without --reuse"), "{err}");
    // Nothing kept was touched.
    assert_eq!(
        std::fs::read(building.join("building.json")).unwrap(),
        before
    );
    assert!(size.join("building.nlmap").is_file());
}
