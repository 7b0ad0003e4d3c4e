//! Runs the localizer over a dataset's query frames and collects [`QueryRecord`]s, for one or
//! several variants at once: each query's features are extracted once and every variant runs
//! on them, so an ablation sweep costs one feature pass; each variant's time includes that
//! feature time, as a real query would pay it.
//!
//! Queries run one after another: each stage is itself parallel, and the per-query timings
//! then measure what one query costs on the machine.

use super::record::QueryRecord;
use crate::data::{Dataset, FrameInfo};
use crate::localize::{
    localize_features, Localization, LocalizationMap, LocalizeConfig, LocalizeError,
    QueryFeaturizer, Variant,
};
use std::collections::BTreeMap;
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("the split has no query frames")]
    NoQueries,
    #[error(transparent)]
    Localize(#[from] LocalizeError),
    #[error(transparent)]
    Results(#[from] super::results::ResultsError),
}

/// What [`run_queries`] reports as it goes.
pub enum RunEvent<'a> {
    /// Variant `variant` of a query was localized (or failed to be) from its features: what
    /// the records leave out, e.g. the matches, can be kept from here.
    Localized {
        variant: usize,
        query: &'a FrameInfo,
        localization: &'a Localization,
    },
    /// A query is finished (all variants); `done` queries so far (for a progress bar).
    QueryDone { done: usize, query: &'a FrameInfo },
}

/// Localizes every query of `dataset` for each variant; returns one record list per variant,
/// in the order given, and reports each step to `on_event`.
/// A query whose image cannot be read or that cannot be localized is a failure with its
/// reason; a misconfiguration aborts the run.
pub fn run_queries(
    map: &dyn LocalizationMap,
    featurizer: &dyn QueryFeaturizer,
    dataset: &dyn Dataset,
    cfg: &LocalizeConfig,
    variants: &[Variant],
    limit: Option<usize>,
    on_event: &mut dyn FnMut(RunEvent),
) -> Result<Vec<Vec<QueryRecord>>, EvalError> {
    cfg.validate()
        .map_err(|e| LocalizeError::Config(e.in_section("localize").to_string()))?;
    let queries = dataset.query();
    let n = limit.map_or(queries.len(), |l| l.min(queries.len()));
    if n == 0 {
        return Err(EvalError::NoQueries);
    }
    let cfgs: Vec<LocalizeConfig> = variants
        .iter()
        .map(|&v| cfg.clone().with_variant(v))
        .collect();
    let mut out: Vec<Vec<QueryRecord>> = vec![Vec::with_capacity(n); variants.len()];
    let need_context = map.context_dim() > 0
        && cfgs
            .iter()
            .any(|c| c.graph.use_context || c.graph.context_filter);
    for (qi, info) in queries[..n].iter().enumerate() {
        let k = info.k_colour;
        let fail_all = |out: &mut Vec<Vec<QueryRecord>>, why: String, ms: f64| {
            for recs in out.iter_mut() {
                recs.push(QueryRecord::new(
                    info.name.clone(),
                    Err(why.clone()),
                    &info.pose,
                    0,
                    0,
                    vec![],
                    ms,
                    BTreeMap::new(),
                ));
            }
        };
        let image = match dataset.load_colour(info) {
            Ok(img) => img,
            Err(e) => {
                fail_all(&mut out, format!("reading the image: {e}"), 0.0);
                on_event(RunEvent::QueryDone {
                    done: qi + 1,
                    query: info,
                });
                continue;
            }
        };
        // Reading the file is not localization: the clock starts at the decoded image.
        let t_feat = Instant::now();
        if image.width() != k.width || image.height() != k.height {
            let e = LocalizeError::ImageSize {
                image_w: image.width(),
                image_h: image.height(),
                k_w: k.width,
                k_h: k.height,
            };
            fail_all(&mut out, e.to_string(), 0.0);
            on_event(RunEvent::QueryDone {
                done: qi + 1,
                query: info,
            });
            continue;
        }
        let feats = match featurizer.featurize(&image, &k, need_context) {
            Ok(f) => f,
            Err(e) => {
                fail_all(
                    &mut out,
                    e.to_string(),
                    t_feat.elapsed().as_secs_f64() * 1e3,
                );
                on_event(RunEvent::QueryDone {
                    done: qi + 1,
                    query: info,
                });
                continue;
            }
        };
        let features_ms = t_feat.elapsed().as_secs_f64() * 1e3;
        for (vi, vcfg) in cfgs.iter().enumerate() {
            let rec = match localize_features(map, &feats, &k, vcfg) {
                Ok(l) => {
                    on_event(RunEvent::Localized {
                        variant: vi,
                        query: info,
                        localization: &l,
                    });
                    let mut stage_ms = l.stage_ms.clone();
                    stage_ms.insert("features".into(), features_ms);
                    for (name, ms) in &feats.stage_ms {
                        stage_ms.insert(name.clone(), *ms);
                    }
                    let est = l
                        .pose
                        .ok_or_else(|| l.failure.clone().unwrap_or_else(|| "no pose".into()));
                    QueryRecord::new(
                        info.name.clone(),
                        est,
                        &info.pose,
                        l.inliers,
                        l.matches,
                        l.retrieved.iter().map(|r| r.0).collect(),
                        features_ms + l.total_ms,
                        stage_ms,
                    )
                    .with_submap(l.submap.filter(|_| map.num_submaps() > 1))
                }
                Err(e @ LocalizeError::Config(_)) => return Err(e.into()),
                Err(e) => QueryRecord::new(
                    info.name.clone(),
                    Err(e.to_string()),
                    &info.pose,
                    0,
                    0,
                    vec![],
                    features_ms,
                    BTreeMap::new(),
                ),
            };
            out[vi].push(rec);
        }
        on_event(RunEvent::QueryDone {
            done: qi + 1,
            query: info,
        });
    }
    Ok(out)
}

/// [`run_queries`] on an opened map, each variant's records gathered into [`Results`] named by
/// `names` (one per variant), with the retrieval quality attached: an evaluation as the CLI
/// and the Python package report it.
///
/// [`Results`]: super::results::Results
#[allow(clippy::too_many_arguments)]
pub fn evaluate_variants(
    opened: &crate::localize::OpenedMap,
    featurizer: &dyn QueryFeaturizer,
    dataset: &dyn Dataset,
    cfg: &LocalizeConfig,
    variants: &[Variant],
    names: &[String],
    split: &str,
    limit: Option<usize>,
    on_event: &mut dyn FnMut(RunEvent),
) -> Result<Vec<super::results::Results>, EvalError> {
    let records = run_queries(
        opened.map.as_ref(),
        featurizer,
        dataset,
        cfg,
        variants,
        limit,
        on_event,
    )?;
    let map_name = opened.path.display().to_string();
    let mut results = records
        .into_iter()
        .zip(names)
        .map(|(recs, name)| {
            super::results::Results::from_records(
                name.clone(),
                map_name.clone(),
                split,
                opened.bytes,
                opened.mapping_seconds,
                recs,
            )
        })
        .collect::<Result<Vec<_>, _>>()?;
    super::results::attach_retrieval_quality(&mut results, opened.map.as_ref(), dataset);
    Ok(results)
}
