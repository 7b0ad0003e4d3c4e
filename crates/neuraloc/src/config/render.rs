//! The config as documented TOML: every key under a comment saying what it does and its
//! default. The descriptions live in [`DOCS`], keyed by the dotted path; a test checks that
//! every key of [`Config`](super::Config) has one and that no description is stale.

use super::Config;

/// What each section and key does, by dotted path.
pub const DOCS: &[(&str, &str)] = &[
    ("features", "The 2D feature networks, their weights and the feature cache."),
    ("features.extractor", "Local features of mapping: \"xfeat\" or \"alike-n\" (queries use what the map was built with)."),
    ("features.mapping_keypoints", "Keypoints kept per mapping frame; 0: the extractor's own default."),
    ("features.models_dir", "Folder of the network weights; \"auto\": NEURALOC_MODELS, else shared/models beside the checkout."),
    ("features.cache_dir", "Folder of the per-frame feature cache; \"auto\": NEURALOC_CACHE, else ~/.cache/neuraloc/features."),
    ("mapping", "Building the map (`neuraloc map`, `demo`). Scene bounds, depth range and truncation always come from the data."),
    ("mapping.seed", "Seed of the field's initialisation and of the training samples."),
    ("mapping.iterations", "Training iterations; \"auto\": the trainer's default (10,000)."),
    ("mapping.checkpoint_every", "Iterations between training checkpoints (`<map>.ckpt`, from which an interrupted run resumes)."),
    ("mapping.points_per_keyframe", "Surface points kept per keyframe (its best-scoring lifted keypoints, spread over the image); \"auto\": what the map budget leaves after the field and keyframes, at most 4096."),
    ("mapping.max_relative_depth_step", "A keypoint whose 3x3 depth spread exceeds this fraction of its depth sits on a depth edge and is not lifted."),
    ("mapping.map_budget_bytes", "Byte budget of the map file: the hash tables are sized from it and the scene bounds."),
    ("mapping.ray_pixel_stride", "Every n-th depth pixel in both directions becomes a training ray; \"auto\": about 160 rays per image row."),
    ("mapping.retrieval", "Global descriptor of the keyframes, which queries are retrieved with: \"vlad\" (over the local descriptors, codebook learnt on the mapping frames and stored in the map) or \"gem\" (of the context map)."),
    ("mapping.vlad_clusters", "Centres of the VLAD codebook; a keyframe descriptor has this many times the local descriptor's dimension (f16 in the map)."),
    ("mapping.colour_distortion", "Radial distortion [k1, k2] of the colour camera. \"auto\": k1 estimated from the mapping frames' poses and depth (keypoints of frame pairs lifted and reprojected), kept only when it explains their matches clearly and consistently better than a pinhole camera; [0.0, 0.0]: a pinhole camera. Queries with the mapping camera's intrinsics are undistorted with it."),
    ("mapping.keyframe_corrections", "Neural maps: after training, localize every keyframe's own image (with the [localize] settings) and store the rigid correction from that pose to its recorded one; localization applies the retrieved keyframes' corrections, weighted by their share of the inliers (localize.keyframe_correction). It aligns the estimate with the recorded poses near the keyframe where the field's consensus of all views departs from them."),
    ("mapping.ray_context_stride", "Training rays on this coarser grid also carry the context target; \"auto\": twice ray_pixel_stride."),
    ("train", "Batch settings of training; \"auto\": what the trainer derives for the data. The sampling range and truncation always come from the data."),
    ("train.rays_per_batch", "Pixel rays per iteration (colour, depth, SDF, free-space losses)."),
    ("train.keypoints_per_batch", "Keypoints of one frame per iteration (descriptor, context and KL losses)."),
    ("train.context_rays_per_batch", "Pixel rays per iteration that also train the context head."),
    ("train.stratified_samples", "Stratified samples per ray over the sampling range."),
    ("train.surface_samples", "Samples per ray near the measured surface."),
    ("train.semantic_samples", "Samples of the semantic branch per ray, around the surface."),
    ("train.kl_temperature", "Temperature of the 2D-3D similarity distributions of the KL loss."),
    ("train.loss", "Weights of the loss terms (the paper's values)."),
    ("train.loss.colour", "Colour loss weight."),
    ("train.loss.depth", "Depth loss weight."),
    ("train.loss.sdf", "SDF loss weight (inside the truncation band)."),
    ("train.loss.free_space", "Free-space loss weight (in front of the truncation band)."),
    ("train.loss.distill", "Descriptor and context distillation weight (lambda_dis)."),
    ("train.loss.kl", "KL loss weight aligning the 2D-3D similarity distributions."),
    ("localize", "Localizing a query (`localize`, `evaluate`, `serve`, the library's Localizer)."),
    ("localize.top_k", "Reference keyframes retrieved by the global descriptor; their candidates are merged."),
    ("localize.max_keypoints", "Query keypoints kept (highest scores first)."),
    ("localize.matcher", "\"assignment\" (maximum-weight matching) or \"nearest_neighbour\"."),
    ("localize.ransac_threshold_px", "RANSAC inlier threshold on the reprojection error, in pixels of a 640x480 image (scaled with the query's diagonal)."),
    ("localize.ransac_confidence", "RANSAC stops once it is this sure to have drawn an all-inlier sample."),
    ("localize.ransac_max_iterations", "Upper bound of RANSAC iterations."),
    ("localize.min_inliers", "Fewer inliers than this is a failure, not a pose."),
    ("localize.visibility_rel_tol", "A candidate point is visible from the reference camera when its depth is within this fraction of the rendered depth."),
    ("localize.seed", "Seed of RANSAC's sampling."),
    ("localize.context_scale", "Resolution factor of the query image given to the context network (1 = full)."),
    ("localize.query_distortion", "Radial distortion [k1, k2] of the query camera. \"auto\": the map's colour distortion for queries with the mapping camera's intrinsics, none (a pinhole camera) for any other camera."),
    ("localize.keyframe_correction", "Whether the retrieved keyframes' localization corrections (measured at mapping, mapping.keyframe_corrections), weighted by their share of the inliers, are applied to the pose."),
    ("localize.candidate_cache_mib", "Memory budget of the rendered candidates kept per keyframe, in MiB; the least recently used keyframes are dropped beyond it (about 1.3 kB per candidate point)."),
    ("localize.preload_candidates", "Render the keyframes' candidates when the map is opened (as many as the budget holds): a flat latency for a longer start."),
    ("localize.graph", "The matching graph e_ij = cos(g2D, g3D) + alpha cos(f2D, f3D)."),
    ("localize.graph.alpha", "Weight of the context similarity in the score."),
    ("localize.graph.context_threshold", "Pairs whose context cosine is below this are dropped (the context filter)."),
    ("localize.graph.use_context", "Whether the context term is in the score."),
    ("localize.graph.context_filter", "Whether the context filter is applied."),
    ("localize.graph.shortlist", "Candidates kept per keypoint by descriptor similarity before the context term is added."),
    ("localize.graph.edges_per_keypoint", "Edges kept per keypoint in the sparse graph of the assignment."),
    ("localize.graph.min_score", "Edges scoring at or below this are left out of the graph."),
    ("serve", "Limits of the HTTP service (`neuraloc serve`)."),
    ("serve.addr", "Address to listen on (port 0: any free port, printed at start)."),
    ("serve.threads", "HTTP worker threads; \"auto\": the number of cores, 2 to 16."),
    ("serve.max_in_flight", "Localizations running at once (timed-out ones included) beyond which requests get a 503; \"auto\": twice the threads."),
    ("serve.max_body_mib", "Largest accepted request body, in MiB (larger ones get a 413 before they are read)."),
    ("serve.time_limit_s", "Longest a localization may take before the client gets a 503, in seconds."),
    ("serve.read_timeout_s", "Longest silence of a client while it sends its request before it gets a 408, in seconds."),
    ("serve.request_read_limit_s", "Longest a client may take to send its whole request (head and body) before it gets a 408, in seconds: a slow trickle cannot hold a worker."),
];

/// The description of a dotted path.
pub fn doc(path: &str) -> Option<&'static str> {
    DOCS.iter().find(|(p, _)| *p == path).map(|(_, d)| *d)
}

/// A TOML value as written in the file; f32 settings print with their own shortest digits.
fn format_value(v: &toml::Value) -> String {
    match v {
        toml::Value::Float(f) if f.is_finite() => {
            let narrow = *f as f32;
            if narrow as f64 == *f {
                format!("{narrow:?}")
            } else {
                format!("{f:?}")
            }
        }
        other => other.to_string(),
    }
}

fn lookup<'a>(t: Option<&'a toml::Table>, key: &str) -> Option<&'a toml::Value> {
    t.and_then(|t| t.get(key))
}

fn comment(out: &mut String, text: &str) {
    // Wrapped at about 96 columns so that the file reads in a terminal.
    let mut line = String::from("#");
    for word in text.split_whitespace() {
        if line.len() + word.len() > 96 && line.len() > 1 {
            out.push_str(&line);
            out.push('\n');
            line = String::from("#");
        }
        line.push(' ');
        line.push_str(word);
    }
    out.push_str(&line);
    out.push('\n');
}

fn table(out: &mut String, path: &str, t: &toml::Table, defaults: Option<&toml::Table>) {
    let join = |k: &str| {
        if path.is_empty() {
            k.to_string()
        } else {
            format!("{path}.{k}")
        }
    };
    for (k, v) in t.iter().filter(|(_, v)| !v.is_table()) {
        let p = join(k);
        let mut text = doc(&p).unwrap_or("(no description)").to_string();
        if let Some(d) = lookup(defaults, k) {
            text.push_str(&format!(" Default: {}.", format_value(d)));
        }
        comment(out, &text);
        out.push_str(&format!("{k} = {}\n", format_value(v)));
    }
    for (k, v) in t.iter() {
        let Some(sub) = v.as_table() else { continue };
        let p = join(k);
        out.push('\n');
        match (p.as_str(), doc(&p)) {
            ("provenance", _) => comment(
                out,
                "What produced this file: written by runs, ignored when read (rerun with --config).",
            ),
            (_, Some(d)) => comment(out, d),
            _ => {}
        }
        out.push_str(&format!("[{p}]\n"));
        let sub_defaults = lookup(defaults, k).and_then(|d| d.as_table());
        table(out, &p, sub, sub_defaults);
    }
}

/// The config as commented TOML (parses back to the same config).
pub fn render(config: &Config) -> String {
    let value = toml::Table::try_from(config).expect("the config serializes to a TOML table");
    let defaults = toml::Table::try_from(Config::default()).expect("defaults serialize");
    let mut out = String::new();
    comment(
        &mut out,
        "neuraloc configuration. Every key is optional: a file may hold any subset, the rest \
         takes the defaults shown here. Command-line flags win over the file. \
         `neuraloc config print [--config FILE]` prints the effective configuration.",
    );
    table(&mut out, "", &value, Some(&defaults));
    out
}
