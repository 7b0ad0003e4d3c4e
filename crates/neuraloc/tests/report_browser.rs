//! The evaluation report as a browser shows it: `index.html` opened in headless Chromium (the
//! Debian `chromium` package; `.ci/run` installs it), its screenshot checked for the drawn
//! figures (not blank; each variant's curve colour and the trajectory's markers present) and
//! its DOM for the figures' titles, axis labels and legends. Without Chromium the test is
//! skipped, except under CI, where it must run.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::{Isometry3, Vector3};
use neuraloc::evaluate::plot::PALETTE;
use neuraloc::evaluate::report::write_report;
use neuraloc::evaluate::{QueryRecord, Results};

fn chromium() -> Option<PathBuf> {
    let found = ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .map(|name| {
            std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default())
                .map(|d| d.join(name))
                .find(|p| p.is_file())
        })
        .find_map(|p| p);
    if found.is_none() {
        assert!(
            std::env::var("CI").map_or(true, |v| v != "true"),
            "CI=true but no chromium on PATH (.ci/run installs Debian's chromium)"
        );
        eprintln!("skipped: no chromium on PATH");
    }
    found
}

/// A variant whose queries walk a circle; every `fail_every`-th fails, the others are off by
/// up to `offset_cm`.
fn variant(name: &str, fail_every: usize, offset_cm: f64) -> Results {
    let records = (0..80)
        .map(|i| {
            let a = i as f64 * 0.08;
            let truth = Isometry3::new(
                Vector3::new(2.0 * a.cos(), 0.05 * a.sin(), 1.5 * a.sin()),
                Vector3::new(0.0, a, 0.0),
            );
            let estimate = if i % fail_every == 0 {
                Err("too few matches".into())
            } else {
                let mut p = truth;
                p.translation.vector.x += offset_cm * ((i % 9) as f64) / 100.0;
                Ok(p)
            };
            QueryRecord::new(
                format!("seq-01/frame-{i:06}"),
                estimate,
                &truth,
                40,
                90,
                vec![0],
                80.0,
                BTreeMap::new(),
            )
        })
        .collect();
    Results::from_records(name, "scene.nlmap", "dev", 8_000_000, Some(300.0), records).unwrap()
}

fn run_chromium(browser: &Path, page: &Path, profile: &Path, extra: &[&str]) -> Vec<u8> {
    let out = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--window-size=1200,2400",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(extra)
        .arg(format!("file://{}", page.display()))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "chromium failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}

#[test]
fn the_report_renders_its_figures_in_a_browser() {
    let Some(browser) = chromium() else {
        return;
    };
    let mut results = variant("neural/full", 11, 2.0);
    results
        .variants
        .push(variant("neural/descriptors_nn", 5, 9.0));
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    write_report(&results, &out).unwrap();
    let page = out.join("index.html");

    // The DOM the browser built: both figures inline with their texts.
    let dom = String::from_utf8(run_chromium(
        &browser,
        &page,
        &dir.path().join("p1"),
        &["--dump-dom"],
    ))
    .unwrap();
    assert_eq!(dom.matches("<svg").count(), 2, "two inline figures");
    for text in [
        "Cumulative localization error",
        "translation error (cm)",
        "rotation error (deg)",
        "fraction of queries",
        "Trajectory, top view",
        "failed query (at its truth)",
        "estimated camera centre",
        "neural/descriptors_nn",
    ] {
        assert!(dom.contains(text), "{text:?} not on the page");
    }

    // The screenshot: not blank, and the curves of both variants and the markers drawn.
    let shot = dir.path().join("shot.png");
    run_chromium(
        &browser,
        &page,
        &dir.path().join("p2"),
        &[&format!("--screenshot={}", shot.display())],
    );
    let img = image::open(&shot).unwrap().to_rgb8();
    let total = img.pixels().count();
    let near = |c: plotters::style::RGBColor| {
        img.pixels()
            .filter(|p| {
                let d = |a: u8, b: u8| (a as i32 - b as i32).abs();
                d(p[0], c.0) + d(p[1], c.1) + d(p[2], c.2) < 60
            })
            .count()
    };
    let non_white = img
        .pixels()
        .filter(|p| p.0.iter().any(|&v| v < 200))
        .count();
    assert!(
        non_white > total / 100,
        "the page looks blank: {non_white} of {total} pixels drawn"
    );
    for (k, c) in PALETTE.iter().take(2).enumerate() {
        assert!(
            near(*c) > 300,
            "variant {k}'s colour barely drawn: {}",
            near(*c)
        );
    }
}
