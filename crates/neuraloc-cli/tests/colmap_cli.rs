//! `evaluate` and `localize --colmap` write the localized queries as a COLMAP text model: the
//! same poses as `estimates.txt` and as `localize` prints, the cameras of the dataset, image
//! names that point into the dataset folder.

use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_neuraloc");

fn run(args: &[&std::ffi::OsStr]) {
    let out = Command::new(BIN)
        .args(args)
        .stdout(Stdio::null())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `name -> [qw qx qy qz tx ty tz]` and the camera ids of an `images.txt`.
fn images(dir: &Path) -> HashMap<String, ([f64; 7], String)> {
    let text = std::fs::read_to_string(dir.join("images.txt")).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(lines.len() % 2, 0, "two lines per image:\n{text}");
    lines
        .chunks(2)
        .map(|pair| {
            let f: Vec<&str> = pair[0].split(' ').collect();
            assert_eq!(f.len(), 10, "{}", pair[0]);
            let q: Vec<f64> = f[1..8].iter().map(|x| x.parse().unwrap()).collect();
            (f[9].to_string(), (q.try_into().unwrap(), f[8].to_string()))
        })
        .collect()
}

#[test]
fn evaluate_and_localize_write_the_same_poses_as_a_colmap_model() {
    let Some(models) = neuraloc::data::shared::require_shared("models") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let room = tmp.path().join("room");
    let os = |s: &str| std::ffi::OsString::from(s);
    run(&[
        &os("dataset"),
        &os("synth"),
        room.as_os_str(),
        &os("--seed"),
        &os("6"),
        &os("--frames"),
        &os("10"),
        &os("--queries"),
        &os("2"),
        &os("--width"),
        &os("320"),
        &os("--height"),
        &os("240"),
    ]);
    let config = tmp.path().join("run.toml");
    std::fs::write(
        &config,
        format!(
            "[features]\nmodels_dir = {:?}\ncache_dir = {:?}\n",
            models.display().to_string(),
            tmp.path().join("cache").display().to_string()
        ),
    )
    .unwrap();
    let map = tmp.path().join("room.nlmap");
    run(&[
        &os("map"),
        room.as_os_str(),
        &os("--out"),
        map.as_os_str(),
        &os("--config"),
        config.as_os_str(),
        &os("--explicit"),
    ]);
    let out = tmp.path().join("eval");
    run(&[
        &os("evaluate"),
        map.as_os_str(),
        room.as_os_str(),
        &os("--split"),
        &os("official"),
        &os("--out"),
        out.as_os_str(),
        &os("--config"),
        config.as_os_str(),
    ]);

    // The model's images are the estimates, under the colour images' names.
    let model = images(&out.join("colmap"));
    let estimates = std::fs::read_to_string(out.join("estimates.txt")).unwrap();
    assert_eq!(model.len(), estimates.lines().count());
    assert!(!model.is_empty(), "no query was localized");
    for line in estimates.lines() {
        let f: Vec<&str> = line.split(' ').collect();
        let (q, camera) = &model[&format!("{}.color.png", f[0])];
        for (a, b) in q.iter().zip(&f[1..8]) {
            assert!((a - b.parse::<f64>().unwrap()).abs() < 1e-12, "{line}");
        }
        assert_eq!(camera, "1");
        assert!(room.join(format!("{}.color.png", f[0])).is_file());
    }
    let ds = neuraloc::data::open(&room, None, Some("official")).unwrap();
    let k = neuraloc::data::Dataset::query(&ds)[0].k_colour;
    let cameras = std::fs::read_to_string(out.join("colmap/cameras.txt")).unwrap();
    let camera = cameras.lines().find(|l| !l.starts_with('#')).unwrap();
    assert_eq!(
        camera,
        format!(
            "1 PINHOLE 320 240 {} {} {} {}",
            k.fx,
            k.fy,
            k.cx + 0.5,
            k.cy + 0.5
        )
    );
    assert!(out.join("colmap/points3D.txt").is_file());
    // The report draws its worst queries (all two here): matches and keyframe beside.
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    for q in neuraloc::data::Dataset::query(&ds) {
        let stem = q.name.replace('/', "_");
        let svg = std::fs::read_to_string(out.join(format!("queries/{stem}.svg"))).unwrap();
        assert!(
            svg.contains("inliers (green)") && svg.contains("<line"),
            "{svg:.300}"
        );
        assert!(out.join(format!("queries/{stem}.keyframe.jpg")).is_file());
        assert!(html.contains(&format!("queries/{stem}.svg")));
    }

    // `localize --colmap` gives the same poses for the same images.
    let queries: Vec<std::path::PathBuf> = neuraloc::data::Dataset::query(&ds)
        .iter()
        .map(|q| room.join(format!("{}.color.png", q.name)))
        .collect();
    let from_localize = tmp.path().join("localized");
    let mut args = vec![os("localize"), map.clone().into_os_string()];
    args.extend(queries.iter().map(|q| q.clone().into_os_string()));
    args.extend([
        os("--colmap"),
        from_localize.clone().into_os_string(),
        os("--config"),
        config.clone().into_os_string(),
    ]);
    run(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    let localized = images(&from_localize);
    assert_eq!(localized.len(), model.len());
    for (path, (q, _)) in &localized {
        let name = Path::new(path)
            .strip_prefix(&room)
            .unwrap()
            .to_str()
            .unwrap();
        let (e, _) = &model[name];
        for (a, b) in q.iter().zip(e) {
            assert!((a - b).abs() < 1e-6, "{path}: {q:?} vs {e:?}");
        }
    }
}
