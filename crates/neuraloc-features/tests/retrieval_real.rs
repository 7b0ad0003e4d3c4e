//! Retrieval on real redkitchen frames, a small subset of the dev split (20 mapping frames, 10
//! queries) to stay in the test budget: the top-1 frame by each global descriptor (GeM of the
//! DeepLab context map; VLAD over XFeat descriptors with a codebook learnt on the 20 mapping
//! frames, as mapping does it) must see the query's surface, and must beat picking a mapping
//! frame at random by a wide margin (so the test fails for a descriptor that carries no
//! information about place). On a whole split, `neuraloc evaluate` reports the same scores for
//! the retrieval a map was built with.

use neuraloc_data::shared::require_shared;
use neuraloc_data::Dataset;
use neuraloc_features::deeplab::ContextEncoder;
use neuraloc_features::extractor::{load_extractor, LocalModel};
use neuraloc_features::global::{dot, gem, KMeansOptions, Vlad, GEM_P};
use neuraloc_features::image_input::RgbImage;
use neuraloc_features::retrieval::{overlap_matrix, score_retrieval, OverlapOptions};

/// A descriptor's name, mapping-frame descriptors and query descriptors.
type DescriptorSets<'a> = (&'a str, Vec<Vec<f32>>, Vec<Vec<f32>>);

/// The reference whose descriptor has the largest cosine with `query` (the first on ties).
fn top1(refs: &[Vec<f32>], query: &[f32]) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, r) in refs.iter().enumerate() {
        let s = dot(r, query);
        if s > best.1 {
            best = (i, s);
        }
    }
    best.0
}

#[test]
fn gem_context_and_vlad_retrieve_overlapping_frames() {
    let Some(dir) = require_shared("data/7scenes-redkitchen") else {
        return;
    };
    let Some(models) = require_shared("models") else {
        return;
    };
    let ds = neuraloc_data::open(&dir, None, Some("redkitchen-dev-quick")).unwrap();
    let enc = ContextEncoder::load(&models).unwrap();
    let xfeat = load_extractor(LocalModel::Xfeat, &models, 2048).unwrap();
    let pick = |infos: &[neuraloc_data::FrameInfo], step: usize| -> Vec<_> {
        infos
            .iter()
            .step_by(step)
            .map(|info| {
                let f = ds.load(info).unwrap();
                let g = gem(enc.encode(&f.colour).unwrap().map(), GEM_P).unwrap();
                let img = RgbImage::from_image(&f.colour, &f.info.name).unwrap();
                let local = xfeat.extract(&img).descriptors;
                ((f.info, f.depth), g, local)
            })
            .collect()
    };
    let mapping = pick(ds.mapping(), ds.mapping().len() / 20);
    let queries = pick(ds.query(), ds.query().len() / 10);
    assert!(mapping.len() >= 20 && queries.len() >= 10);

    let refs: Vec<_> = mapping.iter().map(|m| m.0.clone()).collect();
    let qs: Vec<_> = queries.iter().map(|q| q.0.clone()).collect();
    let overlap = overlap_matrix(&qs, &refs, OverlapOptions::default());
    // What a random pick would get: the mean over queries of the mean overlap of a row.
    let random_rel: f64 = overlap
        .iter()
        .map(|row| {
            let best = row.iter().cloned().fold(0.0, f64::max);
            row.iter().sum::<f64>() / row.len() as f64 / best.max(1e-9)
        })
        .sum::<f64>()
        / overlap.len() as f64;

    // VLAD as mapping builds it: a seeded codebook on the mapping frames' descriptors.
    let all: Vec<f32> = mapping.iter().flat_map(|m| m.2.iter().copied()).collect();
    let vlad = Vlad::train(
        &all,
        64,
        KMeansOptions {
            k: 64,
            iterations: 10,
            max_samples: 20_000,
            seed: 0,
        },
    )
    .unwrap();
    let encode = |d: &[f32]| vlad.encode(d).unwrap();
    let kinds: [DescriptorSets<'_>; 2] = [
        (
            "gem-context",
            mapping.iter().map(|m| m.1.clone()).collect(),
            queries.iter().map(|q| q.1.clone()).collect(),
        ),
        (
            "vlad-xfeat",
            mapping.iter().map(|m| encode(&m.2)).collect(),
            queries.iter().map(|q| encode(&q.2)).collect(),
        ),
    ];
    for (name, refs, qs) in &kinds {
        let top: Vec<usize> = qs.iter().map(|q| top1(refs, q)).collect();
        let s = score_retrieval(&top, &overlap, 0.1);
        eprintln!(
            "{name}, subset: top-1 shares >= 10% of the surface for {:.2} of queries, best {:.2}, relative overlap {:.2} (random {:.2})",
            s.shares_surface, s.best_found, s.mean_relative_overlap, random_rel
        );
        assert!(s.shares_surface >= 0.9, "{name}: {s:?}");
        assert!(
            s.mean_relative_overlap > random_rel + 0.3,
            "{name}: {s:?} vs random {random_rel}"
        );
    }
}
