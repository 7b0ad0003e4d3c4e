//! XFeat's raw network outputs against the independent reference in
//! `models/xfeat.reference.safetensors` (redkitchen frame 0).

use neuraloc_data::shared::require_shared;
use neuraloc_features::gemm_conv::FeatureMap;
use neuraloc_features::weights::Weights;
use neuraloc_features::xfeat::XFeatNet;

#[test]
fn xfeat_matches_reference_outputs() {
    let Some(models) = require_shared("models") else {
        return;
    };
    let net = XFeatNet::load(&models.join("xfeat.pt")).unwrap();
    let reference = Weights::load(&models.join("xfeat.reference.safetensors"), "fixture").unwrap();
    let rgb = reference.get("input_rgb_640x480", &[480, 640, 3]).unwrap();
    let grey: Vec<f32> = rgb
        .chunks_exact(3)
        .map(|p| (p[0] + p[1] + p[2]) / 3.0)
        .collect();
    let out = net.forward(&FeatureMap::from_vec(1, 480, 640, grey));
    for (name, ours, c) in [
        ("feats", &out.feats, 64),
        ("keypoint_logits", &out.keypoint_logits, 65),
        ("heatmap", &out.heatmap, 1),
    ] {
        let expected = reference.get(name, &[c, 60, 80]).unwrap();
        let scale = expected.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let err = ours
            .data
            .iter()
            .zip(expected)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        eprintln!("{name}: max abs error {err:.2e} (max |value| {scale:.3})");
        assert!(err < 1e-4 * scale.max(1.0), "{name}: max abs error {err}");
    }
}

#[test]
fn extraction_is_the_same_frame_after_frame_with_kept_buffers() {
    use neuraloc_features::image_input::RgbImage;
    use neuraloc_features::local::LocalFeatureExtractor;
    let Some(models) = require_shared("models") else {
        return;
    };
    let Some(frame) = require_shared("data/7scenes-redkitchen/frame-000000.color.jpg") else {
        return;
    };
    let xfeat = neuraloc_features::xfeat::XFeat::load(&models.join("xfeat.pt")).unwrap();
    let full = image::open(frame).unwrap().to_rgb8();
    let small = image::imageops::resize(&full, 320, 256, image::imageops::FilterType::Triangle);
    let full = RgbImage::from_image(&full, "full").unwrap();
    let small = RgbImage::from_image(&small, "small").unwrap();
    // The first pass of each size runs on fresh buffers; the later ones on kept ones, of the
    // other size in between, and on the dense maps given back (unlike the intermediate maps,
    // they leave with the features: a query gives them back through `recycle`).
    let first_full = xfeat.extract(&full);
    let first_small = xfeat.extract(&small);
    assert!(first_full.keypoints.len() > 1000);
    for _ in 0..2 {
        let again = xfeat.extract(&full);
        assert_eq!(again, first_full);
        xfeat.recycle(again.dense);
        let again = xfeat.extract(&small);
        assert_eq!(again, first_small);
        xfeat.recycle(again.dense);
    }
}
