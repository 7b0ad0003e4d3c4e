//! Measures retrieval on a dataset split: for each query, the top-1 mapping frame by each global
//! descriptor (GeM of the DeepLab context map, VLAD over XFeat descriptors with a codebook learnt
//! on the mapping frames, their concatenation), judged by the share of the query's surface the
//! retrieved frame sees (query depth reprojected through the poses into the mapping frame).
//!
//! `cargo run --release -p neuraloc-features --example retrieval_eval -- [DATASET_DIR] [SPLIT]`
//! (defaults: shared redkitchen, `redkitchen-dev-quick`; `redkitchen-dev` for all 500 queries).

use std::path::PathBuf;

use neuraloc_data::Dataset;
use neuraloc_features::deeplab::ContextEncoder;
use neuraloc_features::extractor::{load_extractor, LocalModel};
use neuraloc_features::global::{concat, gem, KMeansOptions, Vlad, GEM_P};
use neuraloc_features::retrieval::{
    overlap_matrix, score_retrieval, OverlapOptions, RetrievalIndex,
};
use rayon::prelude::*;

/// A descriptor's name, mapping-frame descriptors and query descriptors.
type Kind<'a> = (&'a str, Vec<Vec<f32>>, Vec<Vec<f32>>);

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let shared = neuraloc_data::shared::shared_dir();
    let dir = match args.first() {
        Some(d) => PathBuf::from(d),
        None => shared
            .clone()
            .ok_or_else(|| anyhow::anyhow!("no shared dir"))?
            .join("data/7scenes-redkitchen"),
    };
    let split = args
        .get(1)
        .map(String::as_str)
        .unwrap_or("redkitchen-dev-quick");
    let ds = neuraloc_data::open(&dir, None, Some(split))?;
    let models = neuraloc_data::shared::models_dir().ok_or_else(|| anyhow::anyhow!("no models"))?;
    let enc = ContextEncoder::load(&models)?;
    let xfeat = load_extractor(LocalModel::Xfeat, &models, 2048)?;
    let t0 = std::time::Instant::now();

    let describe = |infos: &[neuraloc_data::FrameInfo]| -> anyhow::Result<Vec<_>> {
        infos
            .iter()
            .map(|info| {
                let f = ds.load(info)?;
                let ctx = enc.encode(&f.colour)?;
                let g = gem(ctx.map(), GEM_P)?;
                let img =
                    neuraloc_features::image_input::RgbImage::from_image(&f.colour, &f.info.name)?;
                let local = xfeat.extract(&img);
                Ok((f.info.clone(), f.depth, g, local.descriptors, local.dim))
            })
            .collect()
    };
    let mapping = describe(ds.mapping())?;
    let queries = describe(ds.query())?;
    eprintln!(
        "{} mapping, {} queries described in {:.1} s",
        mapping.len(),
        queries.len(),
        t0.elapsed().as_secs_f64()
    );

    let dim = mapping[0].4;
    let all_local: Vec<f32> = mapping.iter().flat_map(|m| m.3.iter().copied()).collect();
    let vlad = Vlad::train(
        &all_local,
        dim,
        KMeansOptions {
            k: 64,
            iterations: 20,
            max_samples: 100_000,
            seed: 0,
        },
    )?;
    let vl = |d: &[f32]| vlad.encode(d);
    let map_vlad: Vec<Vec<f32>> = mapping
        .par_iter()
        .map(|m| vl(&m.3))
        .collect::<Result<_, _>>()?;
    let q_vlad: Vec<Vec<f32>> = queries
        .par_iter()
        .map(|m| vl(&m.3))
        .collect::<Result<_, _>>()?;

    let opts = OverlapOptions::default();
    let refs: Vec<_> = mapping.iter().map(|m| (m.0.clone(), m.1.clone())).collect();
    let qs: Vec<_> = queries.iter().map(|m| (m.0.clone(), m.1.clone())).collect();
    let overlap = overlap_matrix(&qs, &refs, opts);

    let kinds: Vec<Kind<'_>> = vec![
        (
            "gem-context",
            mapping.iter().map(|m| m.2.clone()).collect(),
            queries.iter().map(|q| q.2.clone()).collect(),
        ),
        ("vlad-xfeat", map_vlad.clone(), q_vlad.clone()),
        (
            "concat",
            mapping
                .iter()
                .zip(&map_vlad)
                .map(|(m, v)| concat(&[(&m.2, 0.5), (v, 0.5)]))
                .collect(),
            queries
                .iter()
                .zip(&q_vlad)
                .map(|(q, v)| concat(&[(&q.2, 0.5), (v, 0.5)]))
                .collect(),
        ),
    ];
    // The oracle: the best possible top-1 under this ground truth.
    let oracle: Vec<usize> = overlap
        .iter()
        .map(|row| {
            row.iter()
                .enumerate()
                .fold((0, -1.0), |a, (i, &v)| if v > a.1 { (i, v) } else { a })
                .0
        })
        .collect();
    let s0 = score_retrieval(&oracle, &overlap, 0.0);
    let s10 = score_retrieval(&oracle, &overlap, 0.1);
    let s30 = score_retrieval(&oracle, &overlap, 0.3);
    println!(
        "split {split}: {} queries x {} mapping frames",
        qs.len(),
        refs.len()
    );
    println!(
        "{:<12} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "descriptor", "share>0", "share>=10%", "share>=30%", "best", "rel.ovl"
    );
    println!(
        "{:<12} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>10.3}",
        "oracle", s0.shares_surface, s10.shares_surface, s30.shares_surface, 1.0, 1.0
    );
    for (name, m, q) in &kinds {
        let index = RetrievalIndex::new(m)?;
        let top: Vec<usize> = q
            .iter()
            .map(|d| index.top_k(d, 1).map(|r| r[0].0))
            .collect::<Result<_, _>>()?;
        let s0 = score_retrieval(&top, &overlap, 0.0);
        let s10 = score_retrieval(&top, &overlap, 0.1);
        let s30 = score_retrieval(&top, &overlap, 0.3);
        println!(
            "{name:<12} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>10.3}",
            s0.shares_surface,
            s10.shares_surface,
            s30.shares_surface,
            s0.best_found,
            s0.mean_relative_overlap
        );
    }
    Ok(())
}
