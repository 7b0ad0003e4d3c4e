//! `neuraloc config print`: prints the committed example (the documented defaults), prints a
//! file's values over the defaults, and refuses unknown keys and bad values naming the file and
//! the key.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");

fn print(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(BIN)
        .args(["config", "print"])
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn config_print_matches_the_example_and_refuses_bad_files() {
    let example =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../neuraloc.toml.example");
    let (ok, text, err) = print(&[]);
    assert!(ok, "{err}");
    assert_eq!(text, std::fs::read_to_string(&example).unwrap());

    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("mine.toml");
    std::fs::write(&file, "[localize]\ntop_k = 7\n").unwrap();
    let (ok, text, err) = print(&["--config", file.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(text.contains("\ntop_k = 7\n"), "{text}");
    // What it prints is itself a config that reads back.
    std::fs::write(&file, &text).unwrap();
    let (ok, again, err) = print(&["--config", file.to_str().unwrap()]);
    assert!(ok && again == text, "{err}");

    std::fs::write(&file, "[serve]\nthreds = 4\n").unwrap();
    let (ok, _, err) = print(&["--config", file.to_str().unwrap()]);
    assert!(
        !ok && err.contains("mine.toml") && err.contains("threds"),
        "{err}"
    );
    std::fs::write(&file, "[localize]\nmin_inliers = 2\n").unwrap();
    let (ok, _, err) = print(&["--config", file.to_str().unwrap()]);
    assert!(
        !ok && err.contains("mine.toml") && err.contains("min_inliers"),
        "{err}"
    );
}
