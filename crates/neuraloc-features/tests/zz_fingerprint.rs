use neuraloc_features::deeplab::ContextEncoder;
use neuraloc_features::extractor::{load_extractor, mutual_nearest_neighbours, LocalModel};
use neuraloc_features::image_input::RgbImage;
use sha2::{Digest, Sha256};

#[test]
fn fingerprint() {
    let shared = neuraloc_data::shared::shared_dir().unwrap();
    let models = shared.join("models");
    let mut h = Sha256::new();
    let mut imgs = Vec::new();
    for i in [0usize, 10] {
        let p = shared.join(format!("data/7scenes-redkitchen/frame-{i:06}.color.jpg"));
        let img = image::open(&p).unwrap().to_rgb8();
        imgs.push(img);
    }
    for model in [LocalModel::Xfeat, LocalModel::AlikeN] {
        let x = load_extractor(model, &models, 1024).unwrap();
        let f: Vec<_> = imgs
            .iter()
            .map(|im| x.extract(&RgbImage::from_image(im, "f").unwrap()))
            .collect();
        for ff in &f {
            for v in ff.keypoints.iter().flatten().chain(&ff.scores).chain(&ff.descriptors) {
                h.update(v.to_le_bytes());
            }
            h.update(ff.model.as_bytes());
            h.update(ff.image_width.to_le_bytes());
            h.update(ff.dense.stride_x.to_le_bytes());
            for v in &ff.dense.map.data {
                h.update(v.to_le_bytes());
            }
        }
        let m = mutual_nearest_neighbours(&f[0].descriptors, &f[1].descriptors, f[0].dim);
        for (a, b) in m {
            h.update((a as u64).to_le_bytes());
            h.update((b as u64).to_le_bytes());
        }
        println!("FP {model:?} {:x}", h.clone().finalize());
    }
    let enc = ContextEncoder::load(&models).unwrap();
    for im in &imgs {
        let (c, l) = enc.encode_with_logits(im).unwrap();
        for v in c.map().data.iter().chain(&l.data) {
            h.update(v.to_le_bytes());
        }
    }
    println!("FP all {:x}", h.finalize());
}
