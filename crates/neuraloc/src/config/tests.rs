use super::*;

fn leaf_paths(t: &toml::Table, prefix: &str, out: &mut Vec<String>, sections: &mut Vec<String>) {
    for (k, v) in t {
        let p = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v.as_table() {
            Some(sub) => {
                sections.push(p.clone());
                leaf_paths(sub, &p, out, sections);
            }
            None => out.push(p),
        }
    }
}

#[test]
fn every_key_is_documented_and_no_description_is_stale() {
    let t = toml::Table::try_from(Config::default()).unwrap();
    let (mut leaves, mut sections) = (Vec::new(), Vec::new());
    leaf_paths(&t, "", &mut leaves, &mut sections);
    assert!(leaves.len() > 40, "{leaves:?}");
    let docs = describe();
    let undocumented: Vec<_> = leaves
        .iter()
        .chain(&sections)
        .filter(|p| docs.get(*p).is_none_or(|d| d.len() < 10))
        .collect();
    assert!(undocumented.is_empty(), "no description: {undocumented:?}");
    // Every description belongs to a key of the file (the schema and the TOML agree).
    let stale: Vec<_> = docs
        .keys()
        .filter(|p| !leaves.contains(p) && !sections.contains(p))
        .collect();
    assert!(stale.is_empty(), "described but not a key: {stale:?}");
}

#[test]
fn rendered_config_parses_back_and_comments_every_key() {
    let mut c = Config::default();
    c.mapping.iterations = Auto::Value(1500);
    c.mapping.points_per_keyframe = Auto::Value(1000);
    c.train.kl_temperature = Auto::Value(0.2);
    c.features.cache_dir = Auto::Value("/tmp/some cache".into());
    c.localize.graph.alpha = 0.3;
    c.provenance = Some(Provenance::of_this_run(None, 1, 2));
    let text = render(&c);
    let back = Config::parse(&text, Path::new("rendered.toml")).unwrap();
    assert_eq!(back, c);
    // Each key line sits under a comment line, which ends with the default.
    let lines: Vec<&str> = text.lines().collect();
    let mut in_provenance = false;
    for (i, l) in lines.iter().enumerate() {
        if l.starts_with('[') {
            in_provenance = *l == "[provenance]";
        } else if l.contains(" = ") && !l.starts_with('#') && !in_provenance {
            assert!(lines[i - 1].starts_with('#'), "no comment above {l:?}");
        }
    }
    assert!(text.contains("# Training iterations; \"auto\": the trainer's default (10,000). Default: \"auto\".\niterations = 1500\n"), "{text}");
    // f32 values print with their own digits, not widened to f64.
    assert!(text.contains("kl_temperature = 0.2\n"), "{text}");
    assert!(text.contains("max_relative_depth_step = 0.05\n"), "{text}");
}

#[test]
fn the_example_file_is_the_documented_defaults() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../neuraloc.toml.example");
    let text = std::fs::read_to_string(&path).unwrap();
    assert_eq!(Config::parse(&text, &path).unwrap(), Config::default());
    assert_eq!(
        text,
        render(&Config::default()),
        "neuraloc.toml.example is out of date: regenerate it with `neuraloc config print > neuraloc.toml.example`"
    );
}

#[test]
fn partial_files_take_defaults_and_unknown_keys_or_bad_values_name_the_key() {
    let p = Path::new("my.toml");
    let c = Config::parse(
        "[mapping]\niterations = 300\n[localize]\ntop_k = 5\n[localize.graph]\nalpha = 0.25\n\
         [features]\nextractor = \"alike-n\"\nmodels_dir = \"/w/models\"\n",
        p,
    )
    .unwrap();
    assert_eq!(c.mapping.iterations, Auto::Value(300));
    assert_eq!(c.mapping.seed, 0);
    assert_eq!(c.localize.top_k, 5);
    assert_eq!(c.localize.graph.alpha, 0.25);
    assert_eq!(
        c.features.extractor,
        neuraloc_features::extractor::LocalModel::AlikeN
    );
    assert_eq!(c.models_dir(), Some(PathBuf::from("/w/models")));
    assert_eq!(c.serve, ServeConfig::default());

    let bad = |text: &str| Config::parse(text, p).unwrap_err().to_string();
    for (text, words) in [
        ("[mapping]\niteration = 3\n", &["my.toml", "iteration"][..]),
        ("[localize.graph]\nalfa = 3\n", &["my.toml", "alfa"]),
        ("[nonsense]\n", &["my.toml", "nonsense"]),
        (
            "[mapping]\niterations = \"lots\"\n",
            &["my.toml", "iterations", "auto"],
        ),
        (
            "[mapping]\npoints_per_keyframe = \"big\"\n",
            &["my.toml", "points_per_keyframe"],
        ),
        (
            "[mapping]\npoints_per_keyframe = 0\n",
            &["my.toml", "mapping.points_per_keyframe"],
        ),
        ("[mapping]\niterations = 0\n", &["mapping.iterations"]),
        ("[localize.graph]\nalpha = nan\n", &["localize.graph.alpha"]),
        (
            "[serve]\nread_timeout_s = 0.0\n",
            &["serve.", "read_timeout_s"],
        ),
        ("[features]\nextractor = \"sift\"\n", &["my.toml", "sift"]),
        (
            "[mapping]\nray_pixel_stride = 4\nray_context_stride = 6\n",
            &["ray_context_stride"],
        ),
    ] {
        let e = bad(text);
        for w in words {
            assert!(e.contains(w), "{text:?}: {e:?} lacks {w:?}");
        }
    }
    let e = Config::load(Path::new("/nonexistent/x.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/x.toml"), "{e}");
}

#[test]
fn the_mapping_job_and_the_service_limits_follow_the_config() {
    let mut c = Config::default();
    let d = c.mapping_job("m".into(), "c".into());
    assert_eq!(d, MappingJob::new("m".into(), "c".into()));
    assert_eq!(
        d.mapping.rays(640),
        crate::mapping::rays::RayOptions::for_width(640)
    );
    c.mapping.ray_pixel_stride = Auto::Value(3);
    c.mapping.iterations = Auto::Value(7);
    c.train.rays_per_batch = Auto::Value(99);
    c.train.loss.kl = 0.5;
    c.mapping.retrieval = crate::map::RetrievalKind::Gem;
    c.mapping.vlad_clusters = 32;
    c.localize.top_k = 5;
    let d = c.mapping_job("m".into(), "c".into());
    let r = d.mapping.retrieval_options();
    assert_eq!((r.kind, r.clusters), (crate::map::RetrievalKind::Gem, 32));
    assert_eq!(
        d.mapping.rays(640),
        crate::mapping::rays::RayOptions {
            pixel_stride: 3,
            context_stride: 6
        }
    );
    assert_eq!(d.mapping.iterations, Auto::Value(7));
    assert_eq!(d.train.rays_per_batch, Auto::Value(99));
    assert_eq!((d.train.loss.kl, d.localize.top_k), (0.5, 5));
    // The lens: estimated by default, or given.
    assert_eq!(d.mapping.given_colour_distortion(), None);
    let given = Config::parse(
        "[mapping]\ncolour_distortion = [-0.05, 0.01]\n",
        Path::new("lens.toml"),
    )
    .unwrap();
    assert_eq!(
        given
            .mapping_job("m".into(), "c".into())
            .mapping
            .given_colour_distortion(),
        Some(crate::geometry::RadialDistortion::new(-0.05, 0.01))
    );
    let e = Config::parse(
        "[mapping]\ncolour_distortion = [nan, 0.0]\n",
        Path::new("nan.toml"),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("mapping.colour_distortion") && e.contains("nan.toml"),
        "{e}"
    );
    c.serve.threads = Auto::Value(3);
    c.serve.read_timeout_s = 1.5;
    let s = c.serve.limits();
    assert_eq!((s.threads, s.max_in_flight), (3, 6));
    assert_eq!(s.read_timeout, std::time::Duration::from_millis(1500));
}

#[test]
fn an_override_of_the_weights_folder_goes_into_the_config_and_errors_name_the_file_and_the_flags() {
    let mut cfg = Config::default();
    let dir = cfg
        .resolve_models_dir(Some(PathBuf::from("/weights")), "--models")
        .unwrap();
    assert_eq!(dir, PathBuf::from("/weights"));
    assert_eq!(
        cfg.features.models_dir,
        Auto::Value(PathBuf::from("/weights"))
    );
    let e = ConfigError::NoModels {
        flag: "models=...".into(),
    }
    .to_string();
    assert!(e.contains("pass models=..."), "{e}");

    cfg.localize.top_k = 0;
    let e = cfg
        .validate_with_overrides(Some(Path::new("run.toml")), "the command-line flags")
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("run.toml with the command-line flags: localize.top_k"),
        "{e}"
    );
    let e = cfg
        .validate_with_overrides(None, "the arguments")
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("the arguments: localize.top_k"), "{e}");
}
