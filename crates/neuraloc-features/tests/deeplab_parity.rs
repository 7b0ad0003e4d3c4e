//! DeepLabV3-MobileNetV2 against `deeplabv3_mnv2_pascal.reference.safetensors` (a float
//! reference run of the converted graph) at 513x513 and 641x481, the pixel convention of the
//! context map, and the errors for bad weight / graph files and images.

use std::path::PathBuf;

use image::RgbImage;
use neuraloc_data::shared::require_shared;
use neuraloc_features::conv::Hwc;
use neuraloc_features::deeplab::{
    argmax, upsample_argmax, ContextEncoder, DeeplabError, GRAPH_FILE, WEIGHTS_FILE,
};
use safetensors::SafeTensors;

const REFERENCE: &str = "deeplabv3_mnv2_pascal.reference.safetensors";

fn models() -> Option<PathBuf> {
    require_shared("models/deeplabv3_mnv2_pascal.safetensors")
        .map(|p| p.parent().unwrap().to_path_buf())
}

fn f32s(t: &safetensors::tensor::TensorView<'_>) -> Vec<f32> {
    t.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn parity_with_reference_at_both_sizes() {
    let Some(dir) = models() else { return };
    let enc = ContextEncoder::load(&dir).unwrap();
    let bytes = std::fs::read(dir.join(REFERENCE)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    for (w, h) in [(513usize, 513usize), (641, 481)] {
        let input = st.tensor(&format!("input_rgb_{w}x{h}")).unwrap();
        assert_eq!(input.shape(), &[h, w, 3]);
        let img = RgbImage::from_raw(w as u32, h as u32, input.data().to_vec()).unwrap();
        let (ctx, logits) = enc.encode_with_logits(&img).unwrap();

        let want = st.tensor(&format!("concat_projection_{w}x{h}")).unwrap();
        let (c, fh, fw) = (want.shape()[0], want.shape()[1], want.shape()[2]);
        assert_eq!((ctx.channels(), ctx.height(), ctx.width()), (c, fh, fw));
        let want = f32s(&want);
        let got = ctx.to_chw();
        let max_ref = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let max_err = got
            .iter()
            .zip(&want)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        eprintln!("{w}x{h}: concat_projection max |err| {max_err:.2e}, feature max {max_ref:.3}");
        assert!(
            max_err < 1e-3 * max_ref,
            "{w}x{h}: {max_err} vs max {max_ref}"
        );

        // Segmentation: the arg-max of the logits per cell, and at full size.
        let want_l = st.tensor(&format!("logits_{w}x{h}")).unwrap();
        let k = want_l.shape()[0];
        let want_l = Hwc::from_chw(k, fh, fw, &f32s(&want_l)).unwrap();
        assert_eq!(logits.shape(), want_l.shape());
        let cells = fh * fw;
        let same = (0..cells)
            .filter(|&p| {
                argmax(&logits.data[p * k..(p + 1) * k]) == argmax(&want_l.data[p * k..(p + 1) * k])
            })
            .count();
        let full_got = upsample_argmax(&logits, w as u32, h as u32);
        let full_want = upsample_argmax(&want_l, w as u32, h as u32);
        let same_full = full_got
            .labels
            .iter()
            .zip(&full_want.labels)
            .filter(|(a, b)| a == b)
            .count();
        let (r_cells, r_full) = (
            same as f64 / cells as f64,
            same_full as f64 / full_got.labels.len() as f64,
        );
        eprintln!("{w}x{h}: argmax agreement {r_cells:.4} (cells), {r_full:.4} (pixels)");
        assert!(r_cells > 0.99 && r_full > 0.99);
        assert_eq!(enc.segment(&img).unwrap(), full_got);
    }
}

#[test]
fn context_sampling_follows_the_pixel_convention() {
    let Some(dir) = models() else { return };
    let enc = ContextEncoder::load(&dir).unwrap();
    // A 640x480 frame is padded to 641x481: cell (j, i) sits on pixel (16 j, 16 i).
    let frame = require_shared("data/7scenes-redkitchen/frame-000000.color.jpg").unwrap();
    let img = image::open(frame).unwrap().to_rgb8();
    let ctx = enc.encode(&img).unwrap();
    assert_eq!((ctx.width(), ctx.height(), ctx.channels()), (41, 31, 256));
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
    let cell = |x: usize, y: usize| {
        let mut v = ctx.map().pixel(x, y).to_vec();
        let n = norm(&v);
        v.iter_mut().for_each(|a| *a /= n);
        v
    };
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    // At a cell centre the sample is that cell; half-way, the normalised mean of two cells.
    assert!(close(&ctx.sample(16.0 * 7.0, 16.0 * 5.0), &cell(7, 5)));
    let mid = ctx.sample(16.0 * 7.5, 16.0 * 5.0);
    let mut expect: Vec<f32> = ctx
        .map()
        .pixel(7, 5)
        .iter()
        .zip(ctx.map().pixel(8, 5))
        .map(|(a, b)| 0.5 * (a + b))
        .collect();
    let n = norm(&expect);
    expect.iter_mut().for_each(|a| *a /= n);
    assert!(close(&mid, &expect));
    assert!((norm(&mid) - 1.0).abs() < 1e-5);
    // Outside the image the border cell is used.
    assert!(close(&ctx.sample(-30.0, 1e4), &cell(0, 30)));
}

fn expect_err(r: Result<ContextEncoder, DeeplabError>, needles: &[&str]) {
    let e = r.expect_err("must fail").to_string();
    for n in needles {
        assert!(e.contains(n), "error `{e}` lacks `{n}`");
    }
}

#[test]
fn bad_files_give_clear_errors() {
    let Some(dir) = models() else { return };
    let graph = dir.join(GRAPH_FILE);
    let weights = dir.join(WEIGHTS_FILE);
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope.safetensors");
    expect_err(
        ContextEncoder::load_files(&graph, &missing),
        &["nope.safetensors", "cannot read"],
    );
    expect_err(
        ContextEncoder::load_files(&tmp.path().join("g.json"), &weights),
        &["g.json"],
    );

    // Truncated weights.
    let bytes = std::fs::read(&weights).unwrap();
    let trunc = tmp.path().join("trunc.safetensors");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    expect_err(
        ContextEncoder::load_files(&graph, &trunc),
        &["trunc.safetensors", "safetensors"],
    );

    // Foreign files: the graph as weights, the XFeat weights' fixture, an image as the graph.
    expect_err(ContextEncoder::load_files(&graph, &graph), &[GRAPH_FILE]);
    let xfeat_ref = dir.join("xfeat.reference.safetensors");
    expect_err(
        ContextEncoder::load_files(&graph, &xfeat_ref),
        &[
            "xfeat.reference.safetensors",
            "Conv.weight",
            "missing",
            "[32, 3, 3, 3]",
        ],
    );
    let png = tmp.path().join("graph.png");
    std::fs::write(&png, [0x89u8, b'P', b'N', b'G', 0, 1, 2]).unwrap();
    expect_err(
        ContextEncoder::load_files(&png, &weights),
        &["graph.png", "not a DeepLab graph"],
    );

    // A tensor of the wrong shape: the error names it and the expected shape.
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.shape().to_vec(), t.data().to_vec()))
        .collect();
    for (n, shape, data) in owned.iter_mut() {
        if n == "expanded_conv_3.project.weight" {
            *shape = vec![32, 72, 1, 1];
            data.truncate(32 * 72 * 4);
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = owned
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)
                    .unwrap(),
            )
        })
        .collect();
    let bad = tmp.path().join("badshape.safetensors");
    safetensors::serialize_to_file(views, &None, &bad).unwrap();
    expect_err(
        ContextEncoder::load_files(&graph, &bad),
        &[
            "badshape.safetensors",
            "expanded_conv_3.project.weight",
            "[32, 144, 1, 1]",
            "[32, 72, 1, 1]",
        ],
    );

    // A graph with an unknown op, and one that reads an undefined tensor.
    let text = std::fs::read_to_string(&graph).unwrap();
    let g2 = tmp.path().join("g2.json");
    std::fs::write(&g2, text.replacen("\"add\"", "\"mystery_op\"", 1)).unwrap();
    expect_err(
        ContextEncoder::load_files(&g2, &weights),
        &["g2.json", "mystery_op"],
    );
    std::fs::write(&g2, text.replacen("\"x6\"\n", "\"x999\"\n", 1)).unwrap();
    expect_err(
        ContextEncoder::load_files(&g2, &weights),
        &["g2.json", "not defined"],
    );
}

#[test]
fn tiny_image_is_an_error() {
    let Some(dir) = models() else { return };
    let enc = ContextEncoder::load(&dir).unwrap();
    let e = enc.encode(&RgbImage::new(20, 200)).unwrap_err().to_string();
    assert!(e.contains("20x200"), "{e}");
}

#[test]
fn pooled_buffers_give_the_same_context_frame_after_frame() {
    let Some(dir) = models() else { return };
    let enc = ContextEncoder::load(&dir).unwrap();
    let frame = require_shared("data/7scenes-redkitchen/frame-000000.color.jpg").unwrap();
    let full = image::open(frame).unwrap().to_rgb8();
    let half = image::imageops::resize(&full, 320, 240, image::imageops::FilterType::Triangle);
    let pool = neuraloc_features::buffer_pool::BufferPool::new(24);
    // Sizes alternate, so buffers kept from a larger pass serve a smaller one and back.
    for img in [&half, &full, &half, &full] {
        let fresh = enc.encode(img).unwrap();
        let pooled = enc.encode_with(img, &pool).unwrap();
        assert_eq!(pooled.map(), fresh.map());
        assert!(pool.kept_bytes() > 0, "the pass gave its maps back");
    }
}
