//! The evaluation report in an output folder: `results.json`, `results.md` (one table row per
//! variant: the method, each ablation, the baseline map), `trajectory.png` (top view of the
//! ground-truth and estimated camera centres of the main variant, failures marked),
//! `error_cdf.png` (cumulative translation and rotation errors, one curve per variant) and
//! `index.html` showing the table and the plots together. Every file is written atomically.

use super::plot::{self, Panel, BLUE, DARK_GREY, GREEN, PALETTE, RED};
use super::results::{write_atomic, Results, ResultsError};
use crate::geometry::metrics::markdown_table;
use nalgebra::{Matrix3, Vector3};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Results(#[from] ResultsError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: could not encode the PNG: {source}")]
    Png {
        path: PathBuf,
        source: image::ImageError,
    },
}

/// Writes every report file into `out` (created if missing).
pub fn write_report(results: &Results, out: &Path) -> Result<(), ReportError> {
    std::fs::create_dir_all(out).map_err(|source| ReportError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    results.write_json(&out.join("results.json"))?;
    let md = markdown(results);
    write_text(&out.join("results.md"), &md)?;
    write_png(&out.join("trajectory.png"), &trajectory_plot(results))?;
    write_png(&out.join("error_cdf.png"), &cdf_plot(results))?;
    write_text(&out.join("index.html"), &html(results))?;
    Ok(())
}

fn write_text(path: &Path, text: &str) -> Result<(), ReportError> {
    write_atomic(path, text.as_bytes()).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn write_png(path: &Path, img: &image::RgbImage) -> Result<(), ReportError> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|source| ReportError::Png {
        path: path.to_path_buf(),
        source,
    })?;
    write_atomic(path, &bytes).map_err(|source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The accuracy table (from the metrics module) and a second table with size and speed.
pub fn markdown(results: &Results) -> String {
    let variants = results.all_variants();
    let rows: Vec<(String, _)> = variants
        .iter()
        .map(|r| (r.variant.clone(), r.summary.clone()))
        .collect();
    let truth = match &results.ground_truth {
        Some(t) => format!("Ground truth: {t}."),
        None => "Ground truth: the dataset's own poses.".to_string(),
    };
    let mut md = format!(
        "# Localization results: split `{}`\n\nMap: `{}`. {truth} Medians count failed queries as infinite (`inf`).\n\n",
        results.split, results.map
    );
    md.push_str(&markdown_table(&rows));
    md.push_str(
        "\n| variant | map | map (MB) | mapping (s) | localize median (ms) | localize p95 (ms) | stage medians (ms) |\n|---|---|---:|---:|---:|---:|---|\n",
    );
    for r in &variants {
        let stages: Vec<String> = r
            .stage_ms_median
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect();
        md.push_str(&format!(
            "| {} | `{}` | {:.2} | {} | {:.1} | {:.1} | {} |\n",
            r.variant,
            r.map,
            r.map_bytes as f64 / 1e6,
            r.mapping_seconds
                .map(|s| format!("{s:.0}"))
                .unwrap_or_else(|| "n/a".into()),
            r.localize_ms_median,
            r.localize_ms_p95,
            stages.join(", ")
        ));
    }
    for o in &results.other_truths {
        let aligned = match &o.alignment {
            Some(a) => format!(
                "the estimates carried into its world by a similarity fitted on {} mapping frames (scale {:.4}, centres within {:.2} cm median, {:.2} cm at 90 %)",
                a.frames, a.scale, a.median_residual_cm, a.p90_residual_cm
            ),
            None => "the same world as the map's poses".to_string(),
        };
        md.push_str(&format!(
            "\nUnder another ground truth: {}; {aligned}.\n\n{}",
            o.ground_truth,
            markdown_table(&[(results.variant.clone(), o.summary.clone())])
        ));
    }
    if let Some(q) = &results.retrieval {
        md.push_str(&format!(
            "\nRetrieval (`{}`, {} queries): the top-1 keyframe sees >= 10 % of the query's surface for {:.1} %, is the best keyframe for {:.1} % (mean {:.3} of the best overlap); one of the retrieved keyframes does for {:.1} %.\n",
            results.map,
            q.queries,
            100.0 * q.top1_shares_surface,
            100.0 * q.top1_is_best,
            q.top1_relative_overlap,
            100.0 * q.any_retrieved_shares_surface
        ));
        if let Some(w) = q.wrong_submap {
            md.push_str(&format!(
                "Submaps: {:.1} % of the localized queries were answered in a submap none of whose keyframes sees them (the wrong submap).\n",
                100.0 * w
            ));
        }
    }
    md
}

/// The two horizontal axes of a top view, derived from the ground-truth camera centres: the
/// two principal directions of largest spread (a camera moving through a room spreads most in
/// the floor plane), so no gravity direction need be assumed.
fn top_view_axes(centres: &[Vector3<f64>]) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let n = centres.len().max(1) as f64;
    let mean = centres.iter().fold(Vector3::zeros(), |a, c| a + c) / n;
    let mut cov = Matrix3::zeros();
    for c in centres {
        let d = c - mean;
        cov += d * d.transpose();
    }
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let e0: Vector3<f64> = eig.eigenvectors.column(order[0]).into_owned();
    let e1: Vector3<f64> = eig.eigenvectors.column(order[1]).into_owned();
    (mean, e0, e1)
}

/// Top view of the main variant: ground truth as a grey line with green dots, estimates as
/// blue dots joined to their truth by a red segment when off by more than 5 cm, failures as red
/// crosses at the true position.
pub fn trajectory_plot(results: &Results) -> image::RgbImage {
    let (w, h) = (900u32, 760u32);
    let mut img = plot::blank(w, h);
    let centre = |q: &[f64; 7]| Vector3::new(q[4], q[5], q[6]);
    let truths: Vec<Vector3<f64>> = results.records.iter().map(|r| centre(&r.truth)).collect();
    if truths.is_empty() {
        return img;
    }
    let (mean, e0, e1) = top_view_axes(&truths);
    let flat = |p: &Vector3<f64>| ((p - mean).dot(&e0), (p - mean).dot(&e1));
    let gt2: Vec<(f64, f64)> = truths.iter().map(flat).collect();
    let est2: Vec<Option<(f64, f64)>> = results
        .records
        .iter()
        .map(|r| r.estimate.as_ref().map(|q| flat(&centre(q))))
        .collect();
    // The range covers the ground truth with a margin; wild estimates are clipped at the border.
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in &gt2 {
        xmin = xmin.min(x);
        xmax = xmax.max(x);
        ymin = ymin.min(y);
        ymax = ymax.max(y);
    }
    let span = (xmax - xmin).max(ymax - ymin).max(0.1) * 1.15;
    let (cx, cy) = (0.5 * (xmin + xmax), 0.5 * (ymin + ymax));
    let (pw, ph) = (w - 110, h - 90);
    let aspect = pw as f64 / ph as f64;
    let panel = Panel {
        x0: 80,
        y0: 30,
        w: pw,
        h: ph,
        xmin: cx - 0.5 * span * aspect,
        xmax: cx + 0.5 * span * aspect,
        ymin: cy - 0.5 * span,
        ymax: cy + 0.5 * span,
    };
    panel.draw_axes(&mut img);
    panel.polyline(&mut img, &gt2, DARK_GREY, 1);
    for (i, rec) in results.records.iter().enumerate() {
        let (gx, gy) = gt2[i];
        match est2[i] {
            Some((ex, ey)) => {
                if rec.t_cm.unwrap_or(f64::INFINITY) > 5.0 {
                    panel.polyline(&mut img, &[(gx, gy), (ex, ey)], RED, 1);
                }
                panel.dot(&mut img, gx, gy, 2.0, GREEN);
                let (ex, ey) = (
                    ex.clamp(panel.xmin, panel.xmax),
                    ey.clamp(panel.ymin, panel.ymax),
                );
                panel.dot(&mut img, ex, ey, 2.0, BLUE);
            }
            None => panel.cross(&mut img, gx, gy, 6.0, RED),
        }
    }
    img
}

/// Cumulative distribution of translation (left, 0-10 cm) and rotation (right, 0-5 deg)
/// errors, one curve per variant in [`PALETTE`] order; failures never reach the curve.
pub fn cdf_plot(results: &Results) -> image::RgbImage {
    let (w, h) = (1100u32, 480u32);
    let mut img = plot::blank(w, h);
    let panels = [
        Panel {
            x0: 70,
            y0: 20,
            w: 450,
            h: 400,
            xmin: 0.0,
            xmax: 10.0,
            ymin: 0.0,
            ymax: 1.0,
        },
        Panel {
            x0: 620,
            y0: 20,
            w: 450,
            h: 400,
            xmin: 0.0,
            xmax: 5.0,
            ymin: 0.0,
            ymax: 1.0,
        },
    ];
    for p in &panels {
        p.draw_axes(&mut img);
    }
    for (k, r) in results.all_variants().iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let n = r.records.len().max(1) as f64;
        for (p, pick) in panels.iter().zip([0usize, 1]) {
            let mut e: Vec<f64> = r
                .records
                .iter()
                .filter_map(|q| if pick == 0 { q.t_cm } else { q.r_deg })
                .collect();
            e.sort_by(|a, b| a.total_cmp(b));
            p.polyline(&mut img, &plot::staircase(&e, n, p.xmax), colour, 2);
        }
    }
    img
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// index.html: the tables as html, the legend, and both plots.
pub fn html(results: &Results) -> String {
    let variants = results.all_variants();
    let fmt = |v: Option<f64>, d: usize| v.map(|v| format!("{v:.d$}")).unwrap_or("inf".into());
    let pct = |v: f64| format!("{:.1}", 100.0 * v);
    let mut rows = String::new();
    for (k, r) in variants.iter().enumerate() {
        rows.push_str(&format!(
            "<tr><td><span style=\"color:{}\">&#9632;</span> {}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.2}</td><td>{:.1}</td><td>{:.1}</td></tr>\n",
            plot::css(PALETTE[k % PALETTE.len()]),
            escape(&r.variant),
            r.summary.queries,
            r.summary.failures,
            fmt(r.summary.median_t_cm, 2),
            fmt(r.summary.median_r_deg, 3),
            pct(r.summary.recall_1cm_1deg),
            pct(r.summary.recall_2cm_2deg),
            pct(r.summary.recall_5cm_5deg),
            pct(r.summary.recall_10cm_5deg),
            r.map_bytes as f64 / 1e6,
            r.localize_ms_median,
            r.localize_ms_p95,
        ));
    }
    format!(
        r#"<!doctype html>
<html><head><meta charset="utf-8"><title>neuraloc results: {split}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse}} td,th{{border:1px solid #bbb;padding:4px 8px;text-align:right}} td:first-child{{text-align:left}}</style>
</head><body>
<h1>Localization results: split <code>{split}</code></h1>
<p>Map: <code>{map}</code>. Medians count failed queries as infinite (inf). Recalls in %.</p>
<table><tr><th>variant</th><th>queries</th><th>failures</th><th>median t (cm)</th><th>median R (deg)</th><th>1cm/1deg</th><th>2cm/2deg</th><th>5cm/5deg</th><th>10cm/5deg</th><th>map (MB)</th><th>ms median</th><th>ms p95</th></tr>
{rows}</table>
<h2>Trajectory (top view, variant <code>{main}</code>)</h2>
<p>Grey line and green dots: ground truth; blue dots: estimates (a red segment joins an estimate more than 5 cm off to its truth); red crosses: failed queries. Axes in metres, in the plane of the two main directions of the camera path.</p>
<img src="trajectory.png" alt="trajectory top view">
<h2>Error CDF</h2>
<p>Fraction of queries with translation error (left, cm) and rotation error (right, degrees) below the value; one curve per variant, coloured as in the table.</p>
<img src="error_cdf.png" alt="error CDF">
</body></html>
"#,
        split = escape(&results.split),
        map = escape(&results.map),
        main = escape(&results.variant),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::QueryRecord;
    use crate::geometry::Pose;
    use nalgebra::{Isometry3, Vector3};
    use std::collections::BTreeMap;

    fn circle_results(fail_every: usize, offset_cm: f64, name: &str) -> Results {
        let records = (0..60)
            .map(|i| {
                let a = i as f64 * 0.1;
                let truth: Pose = Isometry3::new(
                    Vector3::new(a.cos(), 0.1 * a.sin(), a.sin()),
                    Vector3::new(0.0, a, 0.0),
                );
                let est = if i % fail_every == 0 {
                    Err("no keypoints".into())
                } else {
                    let mut p = truth;
                    p.translation.vector.z += offset_cm * (i % 7) as f64 / 100.0;
                    Ok(p)
                };
                QueryRecord::new(
                    format!("q{i}"),
                    est,
                    &truth,
                    30,
                    60,
                    vec![0],
                    12.0,
                    BTreeMap::new(),
                )
            })
            .collect();
        Results::from_records(name, "scene.nlmap", "dev", 4_000_000, Some(300.0), records).unwrap()
    }

    #[test]
    fn report_files_are_written_and_hold_the_rows() {
        let mut r = circle_results(10, 1.0, "full");
        r.variants.push(circle_results(4, 3.0, "descriptors_nn"));
        let dir = tempfile::tempdir().unwrap();
        write_report(&r, dir.path()).unwrap();
        for f in [
            "results.json",
            "results.md",
            "trajectory.png",
            "error_cdf.png",
            "index.html",
        ] {
            assert!(dir.path().join(f).is_file(), "{f} missing");
        }
        let md = std::fs::read_to_string(dir.path().join("results.md")).unwrap();
        assert!(
            md.contains("| full | 60 | 6 |") && md.contains("| descriptors_nn | 60 | 15 |"),
            "{md}"
        );
        let html = std::fs::read_to_string(dir.path().join("index.html")).unwrap();
        assert!(html.contains("trajectory.png") && html.contains("descriptors_nn"));
        let traj = image::open(dir.path().join("trajectory.png"))
            .unwrap()
            .to_rgb8();
        let count = |img: &image::RgbImage, c| img.pixels().filter(|p| **p == c).count();
        // Failures are drawn as red crosses, estimates as blue dots.
        assert!(
            count(&traj, RED) > 6 * 10,
            "red pixels {}",
            count(&traj, RED)
        );
        assert!(count(&traj, BLUE) > 50);
        let cdf = image::open(dir.path().join("error_cdf.png"))
            .unwrap()
            .to_rgb8();
        assert!(count(&cdf, PALETTE[0]) > 100 && count(&cdf, PALETTE[1]) > 100);
    }

    #[test]
    fn unwritable_output_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("not_a_dir");
        std::fs::write(&file, b"x").unwrap();
        let e = write_report(&circle_results(10, 1.0, "full"), &file.join("out")).unwrap_err();
        assert!(e.to_string().contains("not_a_dir"), "{e}");
    }

    #[test]
    fn top_view_plane_contains_the_circle() {
        let pts: Vec<Vector3<f64>> = (0..40)
            .map(|i| {
                let a = i as f64 * 0.157;
                Vector3::new(2.0 * a.cos(), 0.01 * a.sin(), 2.0 * a.sin())
            })
            .collect();
        let (_, e0, e1) = top_view_axes(&pts);
        // The normal of the found plane is the y axis.
        assert!(e0.cross(&e1).normalize().y.abs() > 0.99);
    }
}
