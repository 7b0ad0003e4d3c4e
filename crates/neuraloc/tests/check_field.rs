//! `check_field` on a small synthetic room: a trained map renders the held-out queries' depth
//! to within centimetres and descriptors that agree with XFeat's; a field with the same shape
//! and untrained weights does neither (the check has teeth).

use neuraloc::check_field::{check_field, FieldCheckOptions, MapFields};
use neuraloc::data::synth::{SynthConfig, SyntheticScene};
use neuraloc::field::field::NeuralField;
use neuraloc::localize::ModelFeaturizer;
use neuraloc::map::NeuralMap;
use neuraloc::mapping::{build_map, MappingJob};

#[test]
fn a_trained_map_renders_held_out_views_and_an_untrained_one_does_not() {
    let Some(models) = neuraloc::data::shared::require_shared("models") else {
        return;
    };
    let scene = SyntheticScene::new(SynthConfig::small(11).with_frames(12, 3)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("room.nlmap");
    let mut opts = MappingJob::new(models.clone(), dir.path().join("cache"));
    opts.mapping.iterations = neuraloc::config::Auto::Value(400);
    opts.features.mapping_keypoints = 512;
    build_map(&scene, "synthetic", "official", &opts, &out, &mut |_| {}).unwrap();
    let map = NeuralMap::load(&out).unwrap();
    let fields = MapFields::of(&map, &out).unwrap();
    let field = map.submaps[0].field(&out).unwrap();
    let featurizer = ModelFeaturizer::for_map(&map.header.features, &models, 512, 0.5).unwrap();
    let frames = std::sync::atomic::AtomicUsize::new(0);
    let tick = || {
        frames.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    };
    let cfg = FieldCheckOptions {
        depth_stride: 4,
        ..Default::default()
    };
    let trained = check_field(&fields, &featurizer, &scene, &cfg, &tick).unwrap();
    assert_eq!(trained.frames, 3);
    assert_eq!(frames.into_inner(), 3);
    assert!(trained.depth_hit_fraction > 0.9, "{trained:?}");
    assert!(trained.depth_median_error_cm < 3.0, "{trained:?}");
    // The signed median lies within the absolute one.
    assert!(
        trained.depth_median_signed_error_cm.abs() <= trained.depth_median_error_cm + 1e-9,
        "{trained:?}"
    );
    assert!(trained.descriptor_cosine_mean > 0.6, "{trained:?}");
    assert!(trained.context_cosine_mean > 0.6, "{trained:?}");

    let untrained = NeuralField::new(field.config().clone(), *field.bounds(), 1).unwrap();
    let raw = check_field(
        &MapFields::single(untrained),
        &featurizer,
        &scene,
        &cfg,
        &|| {},
    )
    .unwrap();
    assert!(
        raw.descriptor_cosine_mean < trained.descriptor_cosine_mean - 0.3,
        "untrained {} vs trained {}",
        raw.descriptor_cosine_mean,
        trained.descriptor_cosine_mean
    );
    let raw_depth_ok = raw.depth_hit_fraction * raw.depth_within_2cm;
    assert!(
        raw_depth_ok < 0.5 * trained.depth_hit_fraction * trained.depth_within_2cm,
        "untrained depth {raw:?}"
    );
}
