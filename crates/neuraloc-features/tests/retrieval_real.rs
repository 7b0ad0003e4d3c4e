//! Retrieval on real redkitchen frames, a small subset of the dev split (20 mapping frames, 10
//! queries) to stay in the test budget: the top-1 frame by the GeM context descriptor must see
//! the query's surface, and must beat picking a mapping frame at random by a wide margin (so
//! the test fails for a descriptor that carries no information about place). The full split's
//! figures come from `examples/retrieval_eval.rs`.

use neuraloc_data::shared::require_shared;
use neuraloc_data::Dataset;
use neuraloc_features::deeplab::ContextEncoder;
use neuraloc_features::global::{gem, GEM_P};
use neuraloc_features::retrieval::{
    overlap_matrix, score_retrieval, OverlapOptions, RetrievalIndex,
};

#[test]
fn gem_context_retrieves_overlapping_frames() {
    let Some(dir) = require_shared("data/7scenes-redkitchen") else {
        return;
    };
    let Some(models) = require_shared("models") else {
        return;
    };
    let ds = neuraloc_data::open(&dir, None, Some("redkitchen-dev-quick")).unwrap();
    let enc = ContextEncoder::load(&models).unwrap();
    let pick = |infos: &[neuraloc_data::FrameInfo], step: usize| -> Vec<_> {
        infos
            .iter()
            .step_by(step)
            .map(|info| {
                let f = ds.load(info).unwrap();
                let g = gem(enc.encode(&f.colour).unwrap().map(), GEM_P).unwrap();
                ((f.info, f.depth), g)
            })
            .collect()
    };
    let mapping = pick(ds.mapping(), ds.mapping().len() / 20);
    let queries = pick(ds.query(), ds.query().len() / 10);
    assert!(mapping.len() >= 20 && queries.len() >= 10);

    let refs: Vec<_> = mapping.iter().map(|m| m.0.clone()).collect();
    let qs: Vec<_> = queries.iter().map(|q| q.0.clone()).collect();
    let overlap = overlap_matrix(&qs, &refs, OverlapOptions::default());
    let index =
        RetrievalIndex::new(&mapping.iter().map(|m| m.1.clone()).collect::<Vec<_>>()).unwrap();
    let top: Vec<usize> = queries
        .iter()
        .map(|q| index.top_k(&q.1, 1).unwrap()[0].0)
        .collect();
    let s = score_retrieval(&top, &overlap, 0.1);
    // What a random pick would get: the mean over queries of the mean overlap of a row.
    let random_rel: f64 = overlap
        .iter()
        .map(|row| {
            let best = row.iter().cloned().fold(0.0, f64::max);
            row.iter().sum::<f64>() / row.len() as f64 / best.max(1e-9)
        })
        .sum::<f64>()
        / overlap.len() as f64;
    eprintln!(
        "subset: top-1 shares >= 10% of the surface for {:.2} of queries, best {:.2}, relative overlap {:.2} (random {:.2})",
        s.shares_surface, s.best_found, s.mean_relative_overlap, random_rel
    );
    assert!(s.shares_surface >= 0.9, "{s:?}");
    assert!(
        s.mean_relative_overlap > random_rel + 0.3,
        "{s:?} vs random {random_rel}"
    );
}
