//! End to end on a small synthetic room: real XFeat and DeepLab features, a short training
//! run, the map file and its sidecar, then the loaded map renders the depth of mapping views
//! close to the exact rendered depth.

use nalgebra::Point2;
use neuraloc::data::synth::{SynthConfig, SyntheticScene};
use neuraloc::data::Dataset;
use neuraloc::field::field::RenderOptions;
use neuraloc::map::ExplicitMap;
use neuraloc::map::NeuralMap;
use neuraloc::mapping::report::MappingReport;
use neuraloc::mapping::{build_map, checkpoint_path, sidecar_path, MappingError, MappingJob};

/// Files under `dir`, recursively.
fn count_files(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| {
                    let p = e.path();
                    if p.is_dir() {
                        count_files(&p)
                    } else {
                        1
                    }
                })
                .sum()
        })
        .unwrap_or(0)
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

#[test]
fn maps_a_synthetic_room_and_renders_its_depth() {
    let Some(models) = neuraloc::data::shared::require_shared("models") else {
        return;
    };
    let scene = SyntheticScene::new(SynthConfig::small(7).with_frames(8, 2)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("room.nlmap");
    let mut opts = MappingJob::new(models, dir.path().join("cache"));
    opts.mapping.iterations = neuraloc::config::Auto::Value(120);
    opts.features.mapping_keypoints = 256;
    opts.mapping.checkpoint_every = 60;
    let mut phases = Vec::new();
    let report = build_map(&scene, "synthetic", "official", &opts, &out, &mut |e| {
        if let neuraloc::mapping::MappingEvent::Phase { name, .. } = e {
            phases.push(name);
        }
    })
    .unwrap();
    assert_eq!(
        phases,
        [
            "lens",
            "features",
            "triangulation",
            "training",
            "keyframe corrections"
        ]
    );
    assert!(
        !checkpoint_path(&out).exists(),
        "a finished run removes its checkpoint"
    );

    // The sidecar says what was done.
    let side = MappingReport::read(&sidecar_path(&out)).unwrap();
    assert_eq!(side.iterations, 120);
    assert_eq!(side.mapping_frames, 8);
    assert_eq!(side.keyframes, 8);
    // Every keyframe was localized with its own image; what was kept is in the map.
    let c = side.keyframe_corrections.clone().unwrap();
    assert_eq!(c.keyframes, 8);
    assert_eq!(c.corrected + c.failed + c.refused, 8, "{c:?}");
    let stored = NeuralMap::load(&out).unwrap();
    let with = stored.keyframes.iter().filter(|k| k.correction.is_some());
    assert_eq!(with.count(), c.corrected);
    // The synthetic camera is a pinhole one: no distortion is invented for it.
    assert_eq!(
        side.lens.source,
        neuraloc::mapping::lens::LensSource::None,
        "{:?}",
        side.lens
    );
    assert_eq!(side.lens.k1, 0.0);
    // The depth is exact here: the other frames' observations confirm it. Refined points move
    // by well under the prior's 2 %, and they explain those observations better than before.
    let t = side.triangulation.clone().unwrap();
    assert!(t.refined > 0 && t.refined <= t.points, "{t:?}");
    assert!(t.median_relative_change < 0.01, "{t:?}");
    assert!(
        t.median_residual_after_px <= t.median_residual_before_px,
        "{t:?}"
    );
    assert!(
        stored.header.points_placed,
        "the map says its points were placed"
    );
    assert_eq!(side.map_bytes, std::fs::metadata(&out).unwrap().len());
    assert!(side.timings_s.training_s > 0.0 && side.timings_s.total_s >= side.timings_s.training_s);
    assert!(side.final_losses["total"].as_f64().unwrap().is_finite());
    assert!(side.surface_points > 100 && side.surface_points <= side.keypoints_with_depth);
    assert_eq!(side.surface_points, report.surface_points);

    // The loaded map renders the depth of a mapping view close to the truth.
    let map = NeuralMap::load(&out).unwrap();
    assert_eq!(map.keyframes.len(), 8);
    assert_eq!(map.header.features.local.dim, 64);
    // Retrieval by VLAD (the default): the codebook learnt on the mapping frames travels with
    // the map, and every keyframe holds its unit-length VLAD vector.
    let vlad = map
        .header
        .vlad
        .as_ref()
        .expect("a VLAD codebook in the map");
    assert_eq!(vlad.dim(), 64);
    assert_eq!(map.header.features.global.dim, vlad.output_dim());
    for kf in &map.keyframes {
        let n = kf.global.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-2, "keyframe {} norm {n}", kf.name);
    }
    assert_eq!(map.submaps.len(), 1, "a room is one submap");
    let field = map.submaps[0].field(&out).unwrap();
    let info = &scene.mapping()[3];
    eprintln!("phase timings: {:?}", side.timings_s);
    let truth = scene.load(info).unwrap();
    let k = info.k_depth;
    let t = info.pose_depth();
    let (mut origins, mut dirs, mut want) = (Vec::new(), Vec::new(), Vec::new());
    for v in (2..k.height).step_by(6) {
        for u in (2..k.width).step_by(6) {
            let z = truth.depth[(v * k.width + u) as usize];
            if z <= 0.0 {
                continue;
            }
            let d = k.ray_direction(&Point2::new(u as f64, v as f64));
            let n = d.norm();
            let w = t.rotation * (d / n);
            origins.push(t.translation.vector.map(|x| x as f32).into());
            dirs.push([w.x as f32, w.y as f32, w.z as f32]);
            want.push(z * n as f32);
        }
    }
    let mut ro = RenderOptions::for_field(&field, 0.05, 8.0);
    ro.descriptor = false;
    ro.context = false;
    let r = field.render_rays(&origins, &dirs, &ro).unwrap();
    let errors: Vec<f32> = (0..want.len())
        .map(|i| {
            if r.hit[i] {
                (r.depth[i] - want[i]).abs()
            } else {
                f32::INFINITY
            }
        })
        .collect();
    let med = median(errors);
    eprintln!(
        "median rendered-depth error after 120 iterations: {:.2} cm",
        med * 100.0
    );
    assert!(med < 0.03, "median depth error {med} m");

    // A leftover checkpoint is an interrupted run: refused unless resuming.
    std::fs::write(checkpoint_path(&out), b"x").unwrap();
    let err = build_map(&scene, "synthetic", "official", &opts, &out, &mut |_| {}).unwrap_err();
    assert!(matches!(err, MappingError::Interrupted { .. }), "{err}");
    assert!(err.to_string().contains("--resume"));
    // Resuming from a broken checkpoint fails with its name, and the old map is untouched.
    let before = std::fs::read(&out).unwrap();
    opts.resume = true;
    let err = build_map(&scene, "synthetic", "official", &opts, &out, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("room.nlmap.ckpt"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), before);
    std::fs::remove_file(checkpoint_path(&out)).unwrap();

    // The explicit baseline from the same (now cached) features.
    let cache_entries = count_files(&dir.path().join("cache"));
    assert_eq!(cache_entries, 8, "one cache entry per mapping frame");
    let ex_path = dir.path().join("room-explicit.nlmap");
    opts.resume = false;
    opts.explicit = true;
    let ex_report = build_map(
        &scene,
        "synthetic",
        "official",
        &opts,
        &ex_path,
        &mut |_| {},
    )
    .unwrap();
    let ex = ExplicitMap::load(&ex_path).unwrap();
    assert_eq!(ex.points.len(), side.keypoints_with_depth);
    assert_eq!(ex_report.surface_points, ex.points.len());
    assert_eq!(ex.descriptors.len(), ex.points.len() * 64);
    // The same seeded codebook from the same features.
    assert_eq!(ex.header.vlad, map.header.vlad);
    // The features came from the cache: no entry was added (a wall-time comparison would
    // be at the mercy of the machine's load).
    assert_eq!(
        count_files(&dir.path().join("cache")),
        cache_entries,
        "cached features"
    );
}
