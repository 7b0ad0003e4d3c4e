//! Keypoints and descriptors on real redkitchen frames: mutual-nearest-neighbour matches
//! between frames 0-10 and 300-310 checked against the reprojection through depth and poses
//! (depth intrinsics for depth, colour intrinsics for keypoints, the depth camera's pose for
//! both). Randomly initialised networks must fall clearly below the same bounds.

use std::path::Path;

use nalgebra::{Matrix4, Point3};
use neuraloc_data::shared::require_shared;
use neuraloc_features::alike::{Alike, AlikeNet};
use neuraloc_features::image_input::RgbImage;
use neuraloc_features::local::{mutual_nearest_neighbours, LocalFeatureExtractor};
use neuraloc_features::xfeat::{XFeat, XFeatNet};

const DEPTH_F: f64 = 585.0;
const COLOUR_F: f64 = 525.0;
const CX: f64 = 320.0;
const CY: f64 = 240.0;

struct Frame {
    image: RgbImage,
    /// Depth in metres registered to the colour camera (0 = none), 640 x 480.
    depth_in_colour: Vec<f32>,
    t_world_cam: Matrix4<f64>,
}

fn load_frame(dir: &Path, i: usize) -> Frame {
    let stem = dir.join(format!("frame-{i:06}"));
    let image = RgbImage::load(&stem.with_extension("color.jpg")).unwrap();
    let depth = image::open(stem.with_extension("depth.png"))
        .unwrap()
        .into_luma16();
    let pose_text = std::fs::read_to_string(stem.with_extension("pose.txt")).unwrap();
    let v: Vec<f64> = pose_text
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    let t_world_cam = Matrix4::from_row_slice(&v[..16]);
    // Forward-warp depth into the colour camera (same pose, other focal length), keeping the
    // nearest surface per colour pixel.
    let (w, h) = (640usize, 480usize);
    let mut d = vec![f32::INFINITY; w * h];
    for (y, row) in depth.rows().enumerate() {
        for (x, p) in row.enumerate() {
            let mm = p.0[0];
            if mm == 0 || mm == 65535 {
                continue;
            }
            let z = mm as f64 / 1000.0;
            let (xc, yc) = ((x as f64 - CX) / DEPTH_F * z, (y as f64 - CY) / DEPTH_F * z);
            let (u, vv) = (COLOUR_F * xc / z + CX, COLOUR_F * yc / z + CY);
            let (ui, vi) = (u.round() as isize, vv.round() as isize);
            if ui >= 0 && vi >= 0 && (ui as usize) < w && (vi as usize) < h {
                let k = vi as usize * w + ui as usize;
                d[k] = d[k].min(z as f32);
            }
        }
    }
    d.iter_mut()
        .filter(|v| v.is_infinite())
        .for_each(|v| *v = 0.0);
    Frame {
        image,
        depth_in_colour: d,
        t_world_cam,
    }
}

/// Fraction of mutual-NN matches within `tol` px of the reprojection (among matches whose
/// first keypoint has depth), and the number of such matches.
fn match_accuracy(ex: &dyn LocalFeatureExtractor, a: &Frame, b: &Frame, tol: f64) -> (f64, usize) {
    let fa = ex.extract(&a.image);
    let fb = ex.extract(&b.image);
    let matches = mutual_nearest_neighbours(&fa.descriptors, &fb.descriptors, fa.dim);
    let t_b_a = b.t_world_cam.try_inverse().unwrap() * a.t_world_cam;
    let (mut good, mut total) = (0usize, 0usize);
    for (i, j) in matches {
        let [u, v] = fa.keypoints[i];
        let (ui, vi) = (u.round() as usize, v.round() as usize);
        let z = a.depth_in_colour[vi.min(479) * 640 + ui.min(639)] as f64;
        if z <= 0.0 {
            continue;
        }
        let p = Point3::new(
            (u as f64 - CX) / COLOUR_F * z,
            (v as f64 - CY) / COLOUR_F * z,
            z,
        );
        let q = t_b_a.transform_point(&p);
        if q.z <= 0.0 {
            continue;
        }
        let (pu, pv) = (COLOUR_F * q.x / q.z + CX, COLOUR_F * q.y / q.z + CY);
        let [mu, mv] = fb.keypoints[j];
        total += 1;
        if ((pu - mu as f64).powi(2) + (pv - mv as f64).powi(2)).sqrt() <= tol {
            good += 1;
        }
    }
    (good as f64 / total.max(1) as f64, total)
}

/// On two frame pairs, the trained extractor's matches must be accurate within 5 px at the
/// pair's bound and the randomly initialised one's must not.
fn assert_trained_passes_and_random_fails(
    name: &str,
    trained: &dyn LocalFeatureExtractor,
    random: &dyn LocalFeatureExtractor,
    bounds: [f64; 2],
) {
    let Some(dir) = require_shared("data/7scenes-redkitchen") else {
        return;
    };
    for (&(i, j), bound) in [(0usize, 10usize), (300, 310)].iter().zip(bounds) {
        let (a, b) = (load_frame(&dir, i), load_frame(&dir, j));
        let (acc, n) = match_accuracy(trained, &a, &b, 5.0);
        let (racc, rn) = match_accuracy(random, &a, &b, 5.0);
        eprintln!(
            "{name} frames {i}-{j}: {:.1} % of {n} matches within 5 px (random weights: {:.1} % of {rn})",
            acc * 100.0,
            racc * 100.0
        );
        assert!(n >= 200, "{name} {i}-{j}: only {n} matches");
        assert!(acc >= bound, "{name} {i}-{j}: {acc} < {bound}");
        // The test has teeth: untrained weights fail the same bound.
        assert!(racc < bound, "{name} {i}-{j}: random weights pass ({racc})");
    }
}

#[test]
fn xfeat_matches_reproject_through_depth() {
    let Some(models) = require_shared("models") else {
        return;
    };
    let mut trained = XFeat::load(&models.join("xfeat.pt")).unwrap();
    trained.top_k = 2048;
    let mut random = XFeat::new(XFeatNet::random(7));
    random.top_k = 2048;
    // An untrained keypoint head is near-uniform over its 65 cells (p ~ 1/65, under the 0.05
    // threshold): admit all NMS maxima so that the control is judged on its matches.
    random.detection_threshold = 0.0;
    // Measured 91.3 % and 82.9 % (an independent implementation: 90.8 %, 83.8 %).
    assert_trained_passes_and_random_fails("XFeat", &trained, &random, [0.85, 0.78]);
}

#[test]
fn alike_matches_reproject_through_depth() {
    let Some(models) = require_shared("models") else {
        return;
    };
    let mut trained = Alike::load(&models.join("alike-n.pth")).unwrap();
    trained.top_k = 2048;
    let mut random = Alike::new(AlikeNet::random(7));
    random.top_k = 2048;
    // Measured 89.9 % and 94.5 % (random weights: 74.6 % and 53.1 %).
    assert_trained_passes_and_random_fails("ALIKE-N", &trained, &random, [0.85, 0.88]);
}
