//! One query's matches as a figure: the query image with its inlier (green) and outlier (red)
//! matches, and beside it the retrieved keyframe with a line from each inlier to where its map
//! point lands in that keyframe, captioned with the errors. The report shows the worst queries
//! (and any asked for by name) this way, to see *why* a query failed: too few matches,
//! matches on one plane, the wrong place retrieved.
//!
//! SVG written by hand: a figure of two `<image>`s, circles, lines and two lines of text,
//! where a plotting crate's chart frame (axes, margins) would only be in the way.

use std::fmt::Write as _;

use nalgebra::Point3;

use crate::geometry::{Intrinsics, Pose, RadialDistortion};
use crate::localize::Correspondence;

/// At most this many inlier lines are drawn (evenly chosen), so that a view stays readable.
const MAX_LINES: usize = 150;
/// Height of the caption band under the images.
const CAPTION_PX: u32 = 48;
/// Gap between the two images.
const GAP_PX: u32 = 16;

/// The keyframe beside the query: its image file (relative to the figure) and camera.
pub struct KeyframeSide<'a> {
    pub name: &'a str,
    pub image_href: &'a str,
    pub t_world_cam: &'a Pose,
    pub intrinsics: &'a Intrinsics,
    pub distortion: RadialDistortion,
}

/// What a view shows of one query.
pub struct MatchView<'a> {
    pub name: &'a str,
    /// The query image file, relative to the figure.
    pub image_href: &'a str,
    pub width: u32,
    pub height: u32,
    pub correspondences: &'a [Correspondence],
    /// The first line of the caption (errors, or the failure).
    pub caption: String,
    pub keyframe: Option<KeyframeSide<'a>>,
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Where a world point is observed in a camera, if in front of it and inside its image.
fn observe(
    point: &[f64; 3],
    t_world_cam: &Pose,
    k: &Intrinsics,
    lens: &RadialDistortion,
) -> Option<(f64, f64)> {
    let cam = t_world_cam.inverse() * Point3::new(point[0], point[1], point[2]);
    let pinhole = k.project(&cam)?;
    let seen = lens.distort(k, &pinhole);
    k.contains(&seen).then_some((seen.x, seen.y))
}

/// The figure as an SVG document.
pub fn match_view_svg(v: &MatchView) -> String {
    let (kw, kh) = v
        .keyframe
        .as_ref()
        .map_or((0, 0), |k| (k.intrinsics.width, k.intrinsics.height));
    let offset = if v.keyframe.is_some() {
        v.width + GAP_PX
    } else {
        0
    };
    let (w, h) = (
        if v.keyframe.is_some() {
            offset + kw
        } else {
            v.width
        },
        v.height.max(kh),
    );
    let mut s = String::with_capacity(64 * 1024);
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{}" viewBox="0 0 {w} {}" font-family="sans-serif">"#,
        h + CAPTION_PX,
        h + CAPTION_PX
    );
    s.push_str(r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = write!(
        s,
        r#"<image href="{}" x="0" y="0" width="{}" height="{}"/>"#,
        escape(v.image_href),
        v.width,
        v.height
    );
    let inliers: Vec<&Correspondence> = v.correspondences.iter().filter(|c| c.inlier).collect();
    let outliers = v.correspondences.len() - inliers.len();
    if let Some(k) = &v.keyframe {
        let _ = write!(
            s,
            r#"<image href="{}" x="{offset}" y="0" width="{kw}" height="{kh}"/>"#,
            escape(k.image_href)
        );
        let step = inliers.len().div_ceil(MAX_LINES).max(1);
        s.push_str(r#"<g stroke="rgb(20,170,60)" stroke-opacity="0.7" stroke-width="1">"#);
        for c in inliers.iter().step_by(step) {
            if let Some((x, y)) = observe(&c.point, k.t_world_cam, k.intrinsics, &k.distortion) {
                let _ = write!(
                    s,
                    r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{y:.1}"/>"#,
                    c.pixel[0],
                    c.pixel[1],
                    x + offset as f64
                );
            }
        }
        s.push_str("</g>");
    }
    for (class, colour, set) in [
        (
            "outlier",
            "rgb(220,30,30)",
            v.correspondences
                .iter()
                .filter(|c| !c.inlier)
                .collect::<Vec<_>>(),
        ),
        ("inlier", "rgb(20,170,60)", inliers.clone()),
    ] {
        let _ = write!(s, r#"<g class="{class}" fill="{colour}">"#);
        for c in set {
            let _ = write!(
                s,
                r#"<circle cx="{:.1}" cy="{:.1}" r="2.5"/>"#,
                c.pixel[0], c.pixel[1]
            );
        }
        s.push_str("</g>");
    }
    let mut second = format!(
        "{} inliers (green) and {outliers} outliers (red) of {} matches",
        inliers.len(),
        v.correspondences.len()
    );
    if let Some(k) = &v.keyframe {
        let _ = write!(second, "; right: retrieved keyframe {}", k.name);
    }
    let _ = write!(
        s,
        r#"<text x="4" y="{}" font-size="15">{}: {}</text><text x="4" y="{}" font-size="13">{}</text></svg>"#,
        h + 19,
        escape(v.name),
        escape(&v.caption),
        h + 40,
        escape(&second)
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    #[test]
    fn inliers_are_joined_to_where_their_points_land_in_the_keyframe() {
        let k = Intrinsics::new(100.0, 100.0, 50.0, 40.0, 100, 80).unwrap();
        // The keyframe looks down +z from the origin; a point 2 m ahead lands at its centre.
        let kf_pose: Pose = Isometry3::identity();
        let corr = [
            Correspondence {
                pixel: [10.0, 20.0],
                point_id: 0,
                point: [0.0, 0.0, 2.0],
                score: 1.0,
                inlier: true,
            },
            Correspondence {
                pixel: [30.0, 30.0],
                point_id: 1,
                point: [0.0, 0.0, -2.0],
                score: 0.5,
                inlier: true,
            },
            Correspondence {
                pixel: [60.0, 70.0],
                point_id: 2,
                point: [0.1, 0.1, 2.0],
                score: 0.2,
                inlier: false,
            },
        ];
        let v = MatchView {
            name: "seq-01/frame-000001",
            image_href: "q.jpg",
            width: 120,
            height: 90,
            correspondences: &corr,
            caption: "1.20 cm, 0.300 deg".into(),
            keyframe: Some(KeyframeSide {
                name: "seq-01/frame-000000",
                image_href: "k.jpg",
                t_world_cam: &kf_pose,
                intrinsics: &k,
                distortion: RadialDistortion::NONE,
            }),
        };
        let svg = match_view_svg(&v);
        // One line: the point behind the keyframe is not drawn; the keyframe's centre pixel
        // (50, 40) sits right of the query image and the gap.
        assert_eq!(svg.matches("<line").count(), 1, "{svg}");
        assert!(
            svg.contains(r#"x1="10.0" y1="20.0" x2="186.0" y2="40.0""#),
            "{svg}"
        );
        assert_eq!(svg.matches("<circle").count(), 3);
        assert!(
            svg.contains(r#"class="outlier""#) && svg.contains("2 inliers (green) and 1 outliers")
        );
        assert!(svg.contains(r#"href="k.jpg""#) && svg.contains("seq-01/frame-000000"));
        assert!(
            svg.contains(r#"width="236""#),
            "the figure holds both images: {svg}"
        );
    }
}

/// A query's figure as the report lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryFigure {
    pub name: String,
    /// The SVG, relative to the report folder.
    pub href: String,
}

/// What an evaluation keeps of a query to draw it later.
#[derive(Debug, Clone, Default)]
pub struct KeptMatches {
    pub correspondences: Vec<Correspondence>,
    /// The best retrieved keyframe (index into the map's keyframes).
    pub keyframe: Option<usize>,
}

/// Which queries a report shows: the `worst` (failures first, then by translation error) and
/// those named, each once, in that order.
pub fn chosen_queries(
    records: &[super::QueryRecord],
    worst: usize,
    named: &[String],
) -> Vec<String> {
    let mut order: Vec<&super::QueryRecord> = records.iter().collect();
    order.sort_by(|a, b| {
        let err = |r: &super::QueryRecord| r.t_cm.unwrap_or(f64::INFINITY);
        err(b).total_cmp(&err(a))
    });
    let mut out: Vec<String> = order.iter().take(worst).map(|r| r.name.clone()).collect();
    for n in named {
        if !out.contains(n) {
            out.push(n.clone());
        }
    }
    out
}

fn encode_jpeg(img: &image::RgbImage) -> Result<Vec<u8>, String> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Jpeg,
    )
    .map_err(|e| e.to_string())?;
    Ok(bytes)
}

/// Writes `out/queries/<name>.svg` (with the query's and its keyframe's images as JPEG beside
/// it) for each of `names`; a name that is not a query of the results is an error naming it.
pub fn write_query_views(
    out: &std::path::Path,
    results: &super::Results,
    kept: &std::collections::HashMap<String, KeptMatches>,
    names: &[String],
    dataset: &dyn crate::data::Dataset,
    map: &dyn crate::localize::LocalizationMap,
) -> Result<Vec<QueryFigure>, String> {
    let dir = out.join("queries");
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let write = |name: &str, bytes: &[u8]| {
        let p = dir.join(name);
        neuraloc_util::fs::write_atomically(&p, bytes).map_err(|e| format!("{}: {e}", p.display()))
    };
    let mut figures = Vec::new();
    for name in names {
        let record = results
            .records
            .iter()
            .find(|r| &r.name == name)
            .ok_or_else(|| format!("--show-query {name:?}: not a query of this evaluation"))?;
        let info = dataset
            .frame(name)
            .ok_or_else(|| format!("{name}: not a frame of the dataset"))?;
        let stem = name.replace(['/', '\\'], "_");
        let colour = dataset.load_colour(info).map_err(|e| e.to_string())?;
        write(&format!("{stem}.query.jpg"), &encode_jpeg(&colour)?)?;
        let none = KeptMatches::default();
        let k = kept.get(name).unwrap_or(&none);
        // The keyframe's image, when it is a frame of this dataset.
        let kf = k.keyframe.map(|i| map.keyframe(i));
        let kf_image = match kf.as_ref().and_then(|kf| dataset.frame(kf.name)) {
            Some(f) => {
                let img = dataset.load_colour(f).map_err(|e| e.to_string())?;
                write(&format!("{stem}.keyframe.jpg"), &encode_jpeg(&img)?)?;
                true
            }
            None => false,
        };
        let caption = match (record.t_cm, record.r_deg) {
            (Some(t), Some(r)) => format!("error {t:.2} cm, {r:.3} deg"),
            _ => format!(
                "no pose ({})",
                record.failure.as_deref().unwrap_or("failed")
            ),
        };
        let kf_href = format!("{stem}.keyframe.jpg");
        let view = MatchView {
            name,
            image_href: &format!("{stem}.query.jpg"),
            width: colour.width(),
            height: colour.height(),
            correspondences: &k.correspondences,
            caption,
            keyframe: kf.filter(|_| kf_image).map(|kf| KeyframeSide {
                name: kf.name,
                image_href: &kf_href,
                t_world_cam: kf.t_world_cam,
                intrinsics: kf.intrinsics,
                distortion: map.query_distortion(kf.intrinsics),
            }),
        };
        write(&format!("{stem}.svg"), match_view_svg(&view).as_bytes())?;
        figures.push(QueryFigure {
            name: name.clone(),
            href: format!("queries/{stem}.svg"),
        });
    }
    Ok(figures)
}
