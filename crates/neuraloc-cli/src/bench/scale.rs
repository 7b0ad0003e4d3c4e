//! `neuraloc bench scale --rooms 1,4,12 --json`: how the cost of a map grows with the place.
//! Per building size it writes a seeded synthetic building (`dataset synth --building`), maps
//! it with `neuraloc map` and localizes its query frames with `neuraloc bench localize`, each a
//! child process of this binary so that its peak resident memory is its own (a process's peak
//! only grows, and its allocator keeps what an earlier size freed). Reported per size: mapping
//! wall and CPU seconds, map bytes, the peak memory of mapping and of localization, the
//! localization latency (median and p95 warm; median and p95 of the first queries into a
//! submap that was not resident), accuracy, and the wrong-submap rate: a localized query whose
//! answer's submap holds no keyframe of the query's room (the corridor counts as a room);
//! accuracy also for the rooms' queries and the corridor's apart. Then the ratios the scaling
//! targets are about, largest size against smallest: per-room mapping time and map bytes, peak
//! mapping memory, warm latency, median error. A small building gets more query views per room
//! (`--min-queries` in all), so that the smallest building's median is not left to a handful.
//!
//! Localization is measured in rounds (`--rounds`, 3) that alternate between the sizes once
//! all are mapped, and a size's warm latency is the median and p95 over the timed
//! localizations of all its rounds (each round's median is reported too): this machine's
//! speed drifts by a fifth from one minute to the next, and a one-room and a 12-room run a
//! few minutes apart gave warm ratios of 1.01 and 1.31 on the same maps and binary.
//!
//! Every size maps with its own empty feature cache, so mapping time includes the features. A
//! size whose mapping takes under two minutes is mapped three times, and its mapping times are
//! the median run's (the peak memory the largest): a short run samples one minute of that
//! drift. Its second and third runs come after every size's first, so that they bracket the
//! long mappings' minutes.
//! `--keep DIR --reuse` measures localization again on the buildings and maps of an earlier
//! run in DIR (with its mapping figures).
//! `--iterations` shortens training for a quick run (the ratios, not the accuracy, are then the
//! point); the default is the mapping default.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{bail, Context};
use clap::Args;
use neuraloc::data::synth::{BuildingConfig, SyntheticBuilding, METADATA_FILE};
use neuraloc::data::Dataset;
use neuraloc::geometry::metrics::{summarize, PoseErrorMetric};
use neuraloc::map::NeuralMapFile;
use neuraloc::mapping::report::MappingReport;
use neuraloc::mapping::sidecar_path;
use neuraloc_util::process::{wait_measured, ChildUsage};

use super::localize::median_p95;
use serde_json::{json, Map, Value};

#[derive(Args, Debug)]
pub struct ScaleBenchArgs {
    /// Building sizes, in rooms (ascending; 1 to 32 each).
    #[arg(long, value_delimiter = ',', default_value = "1,4,12")]
    pub rooms: Vec<usize>,
    /// Mapping views per room.
    #[arg(long, default_value_t = 12)]
    pub frames_per_room: usize,
    /// Query views per room.
    #[arg(long, default_value_t = 8)]
    pub queries_per_room: usize,
    /// Query views of a building at least (more per room in small buildings): the ratios
    /// divide by the smallest building's median error, which a handful of queries leave to
    /// chance (a one-room building's median was 0.32 cm over 9 queries, 0.52 cm over 41).
    #[arg(long, default_value_t = 40)]
    pub min_queries: usize,
    /// Image width and height.
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Training iterations per submap (default: the mapping default).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// The localizer's budget of resident submaps, in MiB (localize.submap_cache_mib).
    #[arg(long, default_value_t = 64.0)]
    pub submap_cache_mib: f64,
    /// The localizer's budget of rendered candidates, in MiB (localize.candidate_cache_mib;
    /// default: its default).
    #[arg(long)]
    pub candidate_cache_mib: Option<f64>,
    /// Model weights folder (default: NEURALOC_MODELS or shared/models).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Work in this folder and keep it (buildings, maps, logs); default: a temporary folder,
    /// removed at the end.
    #[arg(long)]
    pub keep: Option<PathBuf>,
    /// With --keep: reuse the buildings and maps a previous run left there (its mapping
    /// figures too), and measure localization again.
    #[arg(long, requires = "keep")]
    pub reuse: bool,
    /// Localization rounds per size, alternating between the sizes (each a `bench localize`
    /// of all the queries): the warm latency is over all of a size's rounds, so that the
    /// machine's drift from minute to minute falls on every size alike.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    pub rounds: u64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// What mapping one building cost, kept beside its map for `--reuse`: the median of its
/// runs' times, the largest peak.
#[derive(Default, serde::Serialize, serde::Deserialize)]
struct MappingUsage {
    wall_seconds: f64,
    cpu_seconds: f64,
    peak_rss_bytes: u64,
    #[serde(default = "one_run")]
    runs: usize,
}

fn one_run() -> usize {
    1
}

/// A building whose mapping took less than this (wall seconds) is mapped again (after the
/// others, see `finish_mapping`)...
const SHORT_MAPPING_S: f64 = 120.0;
/// ...until it has been mapped this many times.
const SHORT_MAPPING_RUNS: usize = 3;

fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1u64 << 20) as f64
}

/// Runs this binary with `args`, stdout to `stdout`, stderr to `log`; a failure quotes the
/// log's end.
fn run_child(args: &[&std::ffi::OsStr], stdout: &Path, log: &Path) -> anyhow::Result<ChildUsage> {
    let exe = std::env::current_exe().context("cannot find this binary")?;
    let open = |p: &Path| {
        std::fs::File::create(p).with_context(|| format!("cannot create {}", p.display()))
    };
    let child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(open(stdout)?)
        .stderr(open(log)?)
        .spawn()
        .context("cannot start a child process")?;
    let usage = wait_measured(child).context("waiting for a child process")?;
    if !usage.status.success() {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(15).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        bail!(
            "`neuraloc {}` failed ({}); the end of {}:\n{}",
            args.iter()
                .map(|a| a.to_string_lossy())
                .collect::<Vec<_>>()
                .join(" "),
            usage.status,
            log.display(),
            tail.join("\n")
        );
    }
    Ok(usage)
}

/// The query views per room of a building of `rooms` rooms: `asked`, or more to reach
/// `min_queries` in all.
fn queries_per_room(asked: usize, min_queries: usize, rooms: usize) -> usize {
    asked.max(min_queries.div_ceil(rooms.max(1)))
}

/// One building size, written and mapped (or kept from an earlier run).
struct Size {
    rooms: usize,
    dir: PathBuf,
    building: SyntheticBuilding,
    data: PathBuf,
    map: PathBuf,
    /// The settings file every child of this size runs with.
    config: PathBuf,
    synth_s: f64,
    /// This run's mappings of the building (none when `--reuse` kept an earlier run's).
    runs: Vec<ChildUsage>,
    mapping: MappingUsage,
}

/// One localization round of a size: the child's usage and its `bench localize` JSON.
struct Round {
    usage: ChildUsage,
    loc: Value,
}

/// Writes one building size and maps it once (or reuses what `--reuse` finds); the short
/// sizes are mapped again by `finish_mapping`.
fn prepare(args: &ScaleBenchArgs, models: &Path, rooms: usize, dir: &Path) -> anyhow::Result<Size> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let t = std::time::Instant::now();
    let building = SyntheticBuilding::new(
        BuildingConfig::new(args.seed, rooms, args.width, args.height).with_frames_per_room(
            args.frames_per_room,
            queries_per_room(args.queries_per_room, args.min_queries, rooms),
        ),
    )?;
    let data = dir.join("building");
    let map = dir.join("building.nlmap");
    let usage_file = dir.join("mapping_usage.json");
    let reused: Option<MappingUsage> = args
        .reuse
        .then(|| std::fs::read(&usage_file).ok())
        .flatten()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .filter(|_| map.exists() && data.exists());
    if reused.is_some() {
        // The room of each query comes from the building these settings give: a kept one
        // from other settings (seed, rooms, views per room) would be judged against the
        // wrong rooms.
        let kept = data.join(METADATA_FILE);
        let text = std::fs::read_to_string(&kept)
            .with_context(|| format!("reading {}", kept.display()))?;
        if text != building.metadata().to_json() {
            bail!(
                "{} is another building than these settings give (seed, rooms, views per \
                 room): run without --reuse to map this one",
                kept.display()
            );
        }
    } else {
        // A fresh building and an empty feature cache: mapping time includes the features.
        for old in [&data, &dir.join("cache")] {
            if old.exists() {
                std::fs::remove_dir_all(old)
                    .with_context(|| format!("removing {}", old.display()))?;
            }
        }
        building.write(&data)?;
    }
    let synth_s = t.elapsed().as_secs_f64();

    let config = dir.join("run.toml");
    let mut toml = format!(
        "[features]\nmodels_dir = {:?}\ncache_dir = {:?}\n",
        models.display().to_string(),
        dir.join("cache").display().to_string()
    );
    if let Some(n) = args.iterations {
        toml.push_str(&format!("[mapping]\niterations = {n}\n"));
    }
    std::fs::write(&config, toml).with_context(|| format!("writing {}", config.display()))?;

    let fresh = reused.is_none();
    let mut size = Size {
        rooms,
        dir: dir.to_path_buf(),
        building,
        data,
        map,
        config,
        synth_s,
        runs: Vec::new(),
        mapping: reused.unwrap_or_default(),
    };
    if fresh {
        let first = map_once(&size)?;
        size.runs.push(first);
    }
    Ok(size)
}

/// Maps the building of `size` once more, from an empty feature cache.
fn map_once(size: &Size) -> anyhow::Result<ChildUsage> {
    let cache = size.dir.join("cache");
    if cache.exists() {
        std::fs::remove_dir_all(&cache).with_context(|| format!("removing {}", cache.display()))?;
    }
    run_child(
        &[
            "map".as_ref(),
            size.data.as_os_str(),
            "--out".as_ref(),
            size.map.as_os_str(),
            "--config".as_ref(),
            size.config.as_os_str(),
            "--restart".as_ref(),
        ],
        &size.dir.join("map.out"),
        &size.dir.join("map.log"),
    )
}

/// Whether `size` is to be mapped again: a short mapping samples a minute of a machine whose
/// speed drifts by a fifth (one room: 50 to 67 s of CPU in four runs of the same binary), so
/// it is run [`SHORT_MAPPING_RUNS`] times and the median run is its figure.
fn wants_another_run(size: &Size) -> bool {
    matches!(size.runs.first(), Some(first) if first.wall_seconds < SHORT_MAPPING_S)
        && size.runs.len() < SHORT_MAPPING_RUNS
}

/// Maps the short sizes again after every size has been mapped once, and records each size's
/// mapping figures (beside its map, for `--reuse`). The reruns come after the long mappings
/// so that a short size's median spans the minutes the long ones were measured in: with its
/// runs all before them, a slower quarter of an hour falls on the large building alone.
fn finish_mapping(sizes: &mut [Size]) -> anyhow::Result<()> {
    while sizes.iter().any(wants_another_run) {
        for size in sizes.iter_mut().filter(|s| wants_another_run(s)) {
            let run = map_once(size)?;
            size.runs.push(run);
        }
    }
    for size in sizes.iter_mut().filter(|s| !s.runs.is_empty()) {
        let runs = &size.runs;
        let median = |f: fn(&ChildUsage) -> f64| median_p95(runs.iter().map(f).collect()).0;
        size.mapping = MappingUsage {
            wall_seconds: median(|u| u.wall_seconds),
            cpu_seconds: median(|u| u.cpu_seconds),
            peak_rss_bytes: runs.iter().map(|u| u.peak_rss_bytes).max().unwrap_or(0),
            runs: runs.len(),
        };
        let usage_file = size.dir.join("mapping_usage.json");
        std::fs::write(&usage_file, serde_json::to_vec(&size.mapping)?)
            .with_context(|| format!("writing {}", usage_file.display()))?;
    }
    Ok(())
}

/// Localizes the queries of `size` once, in a child process (round `round`: its JSON is
/// `localize.json` for the first, `localize-<round>.json` after).
fn localize_round(
    args: &ScaleBenchArgs,
    models: &Path,
    size: &Size,
    round: usize,
) -> anyhow::Result<Round> {
    let (map, data, dir) = (&size.map, &size.data, &size.dir);
    let name = match round {
        0 => "localize".to_string(),
        r => format!("localize-{r}"),
    };
    let loc_json = dir.join(format!("{name}.json"));
    let budget = args.submap_cache_mib.to_string();
    let mut child_args: Vec<std::ffi::OsString> = [
        "bench".as_ref(),
        "localize".as_ref(),
        map.as_os_str(),
        data.as_os_str(),
        "--queries".as_ref(),
        "100000".as_ref(),
        "--models".as_ref(),
        models.as_os_str(),
        "--submap-cache-mib".as_ref(),
        budget.as_ref(),
        "--per-query".as_ref(),
        "--json".as_ref(),
    ]
    .iter()
    .map(|a: &&std::ffi::OsStr| a.to_os_string())
    .collect();
    if let Some(mib) = args.candidate_cache_mib {
        child_args.extend(["--candidate-cache-mib".into(), mib.to_string().into()]);
    }
    let child_refs: Vec<&std::ffi::OsStr> = child_args.iter().map(|a| a.as_os_str()).collect();
    let usage = run_child(&child_refs, &loc_json, &dir.join(format!("{name}.log")))?;
    let loc: Value = serde_json::from_slice(
        &std::fs::read(&loc_json).with_context(|| format!("reading {}", loc_json.display()))?,
    )
    .with_context(|| {
        format!(
            "{} is not the localize benchmark's JSON",
            loc_json.display()
        )
    })?;
    Ok(Round { usage, loc })
}

/// The figures of one size: mapping's, and localization's over its `rounds` (accuracy,
/// submaps and memory from the first, which every round repeats: localization is seeded;
/// the warm latency over the timed localizations of all rounds, the peak memory the largest).
fn summarize_size(size: &Size, rounds: &[Round]) -> anyhow::Result<Value> {
    let (building, map, rooms) = (&size.building, &size.map, size.rooms);
    let (mapping, synth_s) = (&size.mapping, size.synth_s);
    let map_bytes = std::fs::metadata(map)
        .with_context(|| format!("reading {}", map.display()))?
        .len();
    let report = MappingReport::read(&sidecar_path(map))?;
    let loc = &rounds.first().context("no localization round")?.loc;
    let peak_rss_bytes = rounds.iter().map(|r| r.usage.peak_rss_bytes).max();

    // The wrong-submap rate: rooms of the answer's submap's keyframes against the query's.
    let room: HashMap<&str, Option<usize>> = building
        .mapping()
        .iter()
        .chain(building.query())
        .map(|f| (f.name.as_str(), building.room_of(f)))
        .collect();
    let file = NeuralMapFile::open(map)?;
    let keyframes = file.keyframes()?;
    let submap_rooms: Vec<Vec<Option<usize>>> = file
        .submaps()
        .iter()
        .map(|s| {
            s.keyframe_range()
                .map(|k| room.get(keyframes[k].name.as_str()).copied().flatten())
                .collect()
        })
        .collect();
    let per_query = loc["per_query"]
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or(&[]);
    let (mut judged, mut wrong) = (0usize, 0usize);
    for q in per_query {
        let (Some(name), Some(s)) = (q["name"].as_str(), q["submap"].as_u64()) else {
            continue;
        };
        if q["trans_cm"].is_null() {
            continue;
        }
        judged += 1;
        let here = room.get(name).copied().flatten();
        if !submap_rooms
            .get(s as usize)
            .is_some_and(|r| r.contains(&here))
        {
            wrong += 1;
        }
    }

    let frames = building.mapping().len();
    let mut out = Map::new();
    out.insert("rooms".into(), json!(rooms));
    out.insert("mapping_frames".into(), json!(frames));
    out.insert("query_frames".into(), json!(building.query().len()));
    out.insert(
        "near_duplicate_rooms".into(),
        json!(building.metadata().duplicates().len()),
    );
    out.insert("synth_s".into(), json!(synth_s));
    out.insert("submaps".into(), json!(report.submaps.len().max(1)));
    out.insert("mapping_runs".into(), json!(mapping.runs));
    out.insert("mapping_s".into(), json!(mapping.wall_seconds));
    out.insert("mapping_cpu_s".into(), json!(mapping.cpu_seconds));
    out.insert(
        "mapping_s_per_room".into(),
        json!(mapping.wall_seconds / rooms as f64),
    );
    out.insert(
        "mapping_cpu_s_per_room".into(),
        json!(mapping.cpu_seconds / rooms as f64),
    );
    out.insert(
        "mapping_peak_rss_mib".into(),
        json!(mib(mapping.peak_rss_bytes)),
    );
    out.insert("map_bytes".into(), json!(map_bytes));
    out.insert(
        "map_bytes_per_room".into(),
        json!(map_bytes as f64 / rooms as f64),
    );
    out.insert(
        "localization_peak_rss_mib".into(),
        json!(peak_rss_bytes.map(mib)),
    );
    // The machine's speed drifts by a fifth within minutes: the rounds alternate between the
    // sizes, and each size's warm latency is over all its rounds' timed localizations.
    let locs: Vec<&Value> = rounds.iter().map(|r| &r.loc).collect();
    let (median, p95, per_round) = pooled_latency(&locs)?;
    out.insert("localize_rounds".into(), json!(rounds.len()));
    out.insert("localize_total_ms_median".into(), json!(median));
    out.insert("localize_total_ms_p95".into(), json!(p95));
    out.insert(
        "localize_total_ms_median_per_round".into(),
        json!(per_round),
    );
    for key in [
        "queries",
        "failures",
        "timed_localizations",
        "cold_total_ms_median",
        "cold_submap_queries",
        "cold_submap_ms_median",
        "cold_submap_ms_p95",
        "accuracy",
        "max_resident_submap_mib",
        "submap_budget_mib",
        "candidate_cache_mib",
        "candidate_cache_budget_mib",
    ] {
        out.insert(format!("localize_{key}"), loc[key].clone());
    }
    let in_rooms = |q: &Value| {
        q["name"]
            .as_str()
            .and_then(|n| room.get(n).copied().flatten())
            .is_some()
    };
    out.insert(
        "localize_rooms_accuracy".into(),
        space_accuracy(per_query.iter().filter(|q| in_rooms(q))),
    );
    out.insert(
        "localize_corridor_accuracy".into(),
        space_accuracy(per_query.iter().filter(|q| !in_rooms(q))),
    );
    out.insert("wrong_submap_judged".into(), json!(judged));
    out.insert(
        "wrong_submap_rate".into(),
        json!((judged > 0).then(|| wrong as f64 / judged as f64)),
    );
    Ok(Value::Object(out))
}

/// The median and p95 of the timed localizations of all `rounds` (`bench localize` JSONs
/// with `timed_ms`), and each round's median.
fn pooled_latency(rounds: &[&Value]) -> anyhow::Result<(f64, f64, Vec<f64>)> {
    let mut timed: Vec<f64> = Vec::new();
    let mut per_round = Vec::new();
    for r in rounds {
        let ms: Vec<f64> = r["timed_ms"]
            .as_array()
            .context("the localize benchmark's JSON has no timed_ms")?
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        per_round.push(median_p95(ms.clone()).0);
        timed.extend(ms);
    }
    let (median, p95) = median_p95(timed);
    Ok((median, p95, per_round))
}

/// The accuracy of some of the queries (the rooms' or the corridor's), as `bench localize`
/// gives it for all of them: a query without a pose is a failure.
fn space_accuracy<'a>(queries: impl Iterator<Item = &'a Value>) -> Value {
    let errors: Vec<Option<PoseErrorMetric>> = queries
        .map(|q| {
            Some(PoseErrorMetric {
                trans_cm: q["trans_cm"].as_f64()?,
                rot_deg: q["rot_deg"].as_f64()?,
            })
        })
        .collect();
    json!(summarize(&errors))
}

/// `largest / smallest` of a per-size figure (`None` where either is missing or zero).
fn ratio(first: &Value, last: &Value, key: &str) -> Value {
    let get = |v: &Value| v.pointer(key).and_then(Value::as_f64);
    match (get(first), get(last)) {
        (Some(a), Some(b)) if a > 0.0 => json!(b / a),
        _ => Value::Null,
    }
}

pub fn run(args: ScaleBenchArgs) -> anyhow::Result<()> {
    if args.rooms.is_empty() || args.rooms.windows(2).any(|w| w[0] >= w[1]) {
        bail!("--rooms must be ascending sizes, e.g. 1,4,12");
    }
    if let Some(&r) = args.rooms.iter().find(|&&r| !(1..=32).contains(&r)) {
        bail!("--rooms: {r} is not 1 to 32 rooms");
    }
    if !(args.submap_cache_mib.is_finite() && args.submap_cache_mib >= 0.0) {
        bail!("--submap-cache-mib must be a finite number of MiB, 0 or more");
    }
    let models = super::models_dir(args.models.as_ref())?;
    let work = match &args.keep {
        Some(p) => super::ScratchDir::kept(p),
        None => super::ScratchDir::temporary("scale"),
    };
    let mut prepared = Vec::new();
    for &rooms in &args.rooms {
        eprintln!("bench scale: {rooms} room(s): building and map");
        let dir = work.path.join(format!("rooms-{rooms}"));
        prepared.push(
            prepare(&args, &models, rooms, &dir)
                .with_context(|| format!("the {rooms}-room building"))?,
        );
    }
    finish_mapping(&mut prepared).context("mapping the buildings again")?;
    let mut rounds: Vec<Vec<Round>> = prepared.iter().map(|_| Vec::new()).collect();
    for round in 0..args.rounds as usize {
        for (size, done) in prepared.iter().zip(&mut rounds) {
            let rooms = size.rooms;
            eprintln!(
                "bench scale: {rooms} room(s): localization round {}",
                round + 1
            );
            done.push(
                localize_round(&args, &models, size, round)
                    .with_context(|| format!("the {rooms}-room building"))?,
            );
        }
    }
    let mut sizes = Vec::new();
    for (size, done) in prepared.iter().zip(&rounds) {
        let v = summarize_size(size, done)
            .with_context(|| format!("the {}-room building", size.rooms))?;
        eprintln!("bench scale: {} room(s): {v}", size.rooms);
        sizes.push(v);
    }
    let (first, last) = (&sizes[0], &sizes[sizes.len() - 1]);
    let mut ratios = Map::new();
    for (name, key) in [
        ("mapping_s_per_room", "/mapping_s_per_room"),
        ("mapping_cpu_s_per_room", "/mapping_cpu_s_per_room"),
        ("map_bytes_per_room", "/map_bytes_per_room"),
        ("mapping_peak_rss", "/mapping_peak_rss_mib"),
        ("localization_peak_rss", "/localization_peak_rss_mib"),
        ("warm_latency_median", "/localize_total_ms_median"),
        ("median_trans_error", "/localize_accuracy/median_t_cm"),
        ("median_rot_error", "/localize_accuracy/median_r_deg"),
    ] {
        ratios.insert(name.into(), ratio(first, last, key));
    }
    let recall = |v: &Value| {
        v.pointer("/localize_accuracy/recall_5cm_5deg")
            .and_then(Value::as_f64)
    };
    ratios.insert(
        "recall_5cm_5deg_points_lost".into(),
        match (recall(first), recall(last)) {
            (Some(a), Some(b)) => json!(100.0 * (a - b)),
            _ => Value::Null,
        },
    );
    let v = json!({
        "benchmark": "scale",
        "threads": rayon::current_num_threads(),
        "frames_per_room": args.frames_per_room,
        "queries_per_room": args.queries_per_room,
        "min_queries": args.min_queries,
        "image": [args.width, args.height],
        "seed": args.seed,
        "iterations": args.iterations,
        "submap_cache_mib": args.submap_cache_mib,
        "candidate_cache_mib": args.candidate_cache_mib,
        "localize_rounds": args.rounds,
        "sizes": sizes,
        "largest_over_smallest": ratios,
    });
    super::print_json(&v, args.json)
}

#[cfg(test)]
mod tests {
    use super::{pooled_latency, queries_per_room, ratio, space_accuracy};
    use serde_json::json;

    #[test]
    fn a_space_s_accuracy_counts_a_query_without_a_pose_as_a_failure() {
        let q = [
            json!({"name": "a", "trans_cm": 1.0, "rot_deg": 0.1}),
            json!({"name": "b", "trans_cm": 7.0, "rot_deg": 0.5}),
            json!({"name": "c", "trans_cm": null, "rot_deg": null}),
        ];
        let a = space_accuracy(q.iter());
        assert_eq!(a["queries"], json!(3));
        assert_eq!(a["failures"], json!(1));
        assert_eq!(a["median_t_cm"], json!(7.0), "the failure ranks last");
        let within = a["recall_5cm_5deg"].as_f64().unwrap();
        assert!((within - 1.0 / 3.0).abs() < 1e-12, "{within}");
        assert_eq!(space_accuracy([].iter())["queries"], json!(0));
    }

    #[test]
    fn small_buildings_get_more_queries_per_room_up_to_the_minimum() {
        assert_eq!(queries_per_room(8, 40, 1), 40);
        assert_eq!(queries_per_room(8, 40, 4), 10);
        assert_eq!(queries_per_room(8, 40, 12), 8);
        assert_eq!(queries_per_room(8, 40, 7), 8, "ceil(40 / 7) = 6 < 8");
        assert_eq!(queries_per_room(8, 0, 1), 8);
    }

    #[test]
    fn latency_is_pooled_over_the_rounds() {
        // A slow round and a fast one: the pooled median is between their medians.
        let slow = json!({"timed_ms": [30.0, 31.0, 32.0, 90.0]});
        let fast = json!({"timed_ms": [20.0, 21.0, 22.0]});
        let (median, p95, per_round) = pooled_latency(&[&slow, &fast]).unwrap();
        assert_eq!(per_round, [31.0, 21.0]);
        assert_eq!(median, 30.0, "the 4th of 7");
        assert_eq!(p95, 90.0);
        assert!(pooled_latency(&[&json!({"total_ms_median": 3.0})]).is_err());
    }

    #[test]
    fn ratios_are_largest_over_smallest_and_null_when_undefined() {
        let a = json!({"x": 2.0, "acc": {"m": 1.0}, "z": 0.0});
        let b = json!({"x": 3.0, "acc": {"m": 1.5}, "z": 1.0});
        assert_eq!(ratio(&a, &b, "/x"), json!(1.5));
        assert_eq!(ratio(&a, &b, "/acc/m"), json!(1.5));
        assert_eq!(ratio(&a, &b, "/z"), json!(null));
        assert_eq!(ratio(&a, &b, "/missing"), json!(null));
    }
}
