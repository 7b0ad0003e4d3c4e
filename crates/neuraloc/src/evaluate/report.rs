//! The evaluation report in an output folder: `results.json`, `results.md` (one table row per
//! variant: the method, each ablation, the baseline map), `trajectory.svg` (top view of the
//! ground-truth and estimated camera centres of the main variant, failures marked),
//! `error_cdf.svg` (cumulative translation and rotation errors, one curve per variant) and
//! `index.html` showing the table (sortable by any column) and the figures together, the
//! figures inline so that the page is one file. Every file is written atomically.

use super::match_view::QueryFigure;
use super::plot::{self, CdfSeries, TopViewQuery, PALETTE};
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
    #[error("{path}: {message}")]
    Plot { path: PathBuf, message: String },
}

/// Writes every report file into `out` (created if missing).
pub fn write_report(results: &Results, out: &Path) -> Result<(), ReportError> {
    write_report_with(results, out, &[])
}

/// [`write_report`], with `index.html` also showing the given query figures (written before,
/// see [`super::match_view::write_query_views`]).
pub fn write_report_with(
    results: &Results,
    out: &Path,
    queries: &[QueryFigure],
) -> Result<(), ReportError> {
    std::fs::create_dir_all(out).map_err(|source| ReportError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    results.write_json(&out.join("results.json"))?;
    let md = markdown(results);
    write_text(&out.join("results.md"), &md)?;
    let figure = |name: &str, svg: Result<String, String>| {
        let path = out.join(name);
        svg.map_err(|message| ReportError::Plot {
            path: path.clone(),
            message,
        })
        .and_then(|svg| write_text(&path, &svg).map(|()| svg))
    };
    let trajectory = figure("trajectory.svg", trajectory_svg(results))?;
    let cdf = figure("error_cdf.svg", cdf_svg(results))?;
    write_text(
        &out.join("index.html"),
        &html(results, &trajectory, &cdf, queries),
    )?;
    Ok(())
}

fn write_text(path: &Path, text: &str) -> Result<(), ReportError> {
    write_atomic(path, text.as_bytes()).map_err(|source| ReportError::Io {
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

/// Top view of the main variant (see [`plot::trajectory_svg`]), in the plane of the two main
/// directions of the camera path.
pub fn trajectory_svg(results: &Results) -> Result<String, String> {
    let centre = |q: &[f64; 7]| Vector3::new(q[4], q[5], q[6]);
    let truths: Vec<Vector3<f64>> = results.records.iter().map(|r| centre(&r.truth)).collect();
    let (mean, e0, e1) = top_view_axes(&truths);
    let flat = |p: &Vector3<f64>| ((p - mean).dot(&e0), (p - mean).dot(&e1));
    let queries: Vec<TopViewQuery> = results
        .records
        .iter()
        .zip(&truths)
        .map(|(r, t)| TopViewQuery {
            truth: flat(t),
            estimate: r.estimate.as_ref().map(|q| flat(&centre(q))),
            off: r.t_cm.unwrap_or(f64::INFINITY) > TRAJECTORY_OFF_CM,
        })
        .collect();
    plot::trajectory_svg(
        &format!("Trajectory, top view: {}", results.variant),
        &queries,
        (
            "metres along the path's main direction",
            "metres along its second direction",
        ),
        TRAJECTORY_OFF_CM,
    )
}

/// An estimate further than this from its truth is joined to it in the top view.
const TRAJECTORY_OFF_CM: f64 = 5.0;

/// Cumulative translation and rotation errors, one curve per variant in [`PALETTE`] order.
pub fn cdf_svg(results: &Results) -> Result<String, String> {
    let variants = results.all_variants();
    let series: Vec<CdfSeries> = variants
        .iter()
        .enumerate()
        .map(|(k, r)| CdfSeries {
            label: &r.variant,
            colour: PALETTE[k % PALETTE.len()],
            t_cm: r.records.iter().filter_map(|q| q.t_cm).collect(),
            r_deg: r.records.iter().filter_map(|q| q.r_deg).collect(),
            frames: r.records.len(),
        })
        .collect();
    plot::error_cdf_svg(
        &format!("Cumulative localization error, split {}", results.split),
        &series,
    )
}

/// An SVG document without its XML prolog, to inline it into html.
fn inline_svg(svg: &str) -> &str {
    svg.find("<svg").map_or(svg, |i| &svg[i..])
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// index.html: the table (click a header to sort by it) and both figures, inline.
pub fn html(
    results: &Results,
    trajectory_svg: &str,
    cdf_svg: &str,
    queries: &[QueryFigure],
) -> String {
    let variants = results.all_variants();
    let fmt = |v: Option<f64>, d: usize| v.map(|v| format!("{v:.d$}")).unwrap_or("inf".into());
    let pct = |v: f64| format!("{:.1}", 100.0 * v);
    let mut rows = String::new();
    for (k, r) in variants.iter().enumerate() {
        rows.push_str(&format!(
            "<tr><td data-v=\"{k}\"><span style=\"color:{}\">&#9632;</span> {}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.2}</td><td>{:.1}</td><td>{:.1}</td></tr>\n",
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
    let query_section = if queries.is_empty() {
        String::new()
    } else {
        let figures: String = queries
            .iter()
            .map(|q| {
                format!(
                    "<figure><object data=\"{href}\" type=\"image/svg+xml\" style=\"max-width:100%\">{name}</object></figure>\n",
                    href = escape(&q.href),
                    name = escape(&q.name)
                )
            })
            .collect();
        format!(
            "<h2>Queries</h2>\n<p>The worst queries of <code>{}</code> (and those asked for with <code>--show-query</code>): inlier matches green, outliers red, each inlier joined to where its map point lands in the retrieved keyframe (right).</p>\n{figures}",
            escape(&results.variant)
        )
    };
    format!(
        r##"<!doctype html>
<html><head><meta charset="utf-8"><title>neuraloc results: {split}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1150px}} table{{border-collapse:collapse}} td,th{{border:1px solid #bbb;padding:4px 8px;text-align:right}} td:first-child,th:first-child{{text-align:left}} th{{cursor:pointer;background:#f2f2f2;user-select:none}} th[aria-sort]::after{{content:" \25B4"}} th[aria-sort=descending]::after{{content:" \25BE"}} figure{{margin:1em 0}} svg{{max-width:100%;height:auto}}</style>
</head><body>
<h1>Localization results: split <code>{split}</code></h1>
<p>Map: <code>{map}</code>. Medians count failed queries as infinite (inf). Recalls in %. Click a column header to sort.</p>
<table id="results"><thead><tr><th>variant</th><th>queries</th><th>failures</th><th>median t (cm)</th><th>median R (deg)</th><th>1cm/1deg</th><th>2cm/2deg</th><th>5cm/5deg</th><th>10cm/5deg</th><th>map (MB)</th><th>ms median</th><th>ms p95</th></tr></thead>
<tbody>
{rows}</tbody></table>
<h2>Error CDF</h2>
<figure id="error-cdf">{cdf}</figure>
<h2>Trajectory</h2>
<figure id="trajectory">{trajectory}</figure>
{query_section}
<script>
// Sorts the table by a column: numbers as numbers ("inf" last), text as text; a second click
// reverses the order.
document.querySelectorAll("#results th").forEach((th, col) => th.addEventListener("click", () => {{
  const body = document.querySelector("#results tbody");
  const down = th.getAttribute("aria-sort") === "ascending";
  document.querySelectorAll("#results th").forEach(h => h.removeAttribute("aria-sort"));
  th.setAttribute("aria-sort", down ? "descending" : "ascending");
  const key = td => {{ const t = td.dataset.v ?? td.textContent.trim(); const n = t === "inf" ? Infinity : parseFloat(t); return isNaN(n) ? t : n; }};
  const rows = [...body.rows].sort((a, b) => {{
    const x = key(a.cells[col]), y = key(b.cells[col]);
    const c = typeof x === "number" && typeof y === "number" ? x - y : String(x).localeCompare(String(y));
    return down ? -c : c;
  }});
  rows.forEach(r => body.appendChild(r));
}}));
</script>
</body></html>
"##,
        split = escape(&results.split),
        map = escape(&results.map),
        cdf = inline_svg(cdf_svg),
        trajectory = inline_svg(trajectory_svg),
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
            "trajectory.svg",
            "error_cdf.svg",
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
        assert!(html.contains("descriptors_nn") && html.contains("aria-sort"));
        // Both figures are inline, with their legends: a curve per variant, and in the top
        // view a marker per failure (6 of 60) and per estimate (54).
        assert_eq!(html.matches("<svg").count(), 2);
        let traj = std::fs::read_to_string(dir.path().join("trajectory.svg")).unwrap();
        assert!(traj.contains("failed query") && traj.contains("estimated camera centre"));
        let cdf = std::fs::read_to_string(dir.path().join("error_cdf.svg")).unwrap();
        for (k, name) in ["full", "descriptors_nn"].iter().enumerate() {
            assert!(cdf.contains(name), "{name} not in the legend");
            let stroke = plot::css(PALETTE[k]).to_uppercase();
            assert!(
                cdf.to_uppercase().matches(&stroke).count() >= 3,
                "no curve in {stroke}"
            );
        }
        // A marker per estimate: 54 triangles (the legend's own is one more).
        assert!(
            traj.matches("<polygon").count() >= 54,
            "estimates not drawn"
        );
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
