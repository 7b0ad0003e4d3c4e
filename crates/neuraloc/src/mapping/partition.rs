//! The partition of a place into submaps: which mapping frames each submap owns, which it
//! trains on, and its bounds. A room stays one submap; a building becomes one per room or
//! part of a corridor, each small enough for a field at the single-room resolution.
//!
//! The rule is covisibility clustering under an extent cap, from the depth alone:
//! - Each frame's *footprint* is the set of coarse voxels its depth observes (a regular sample
//!   of its back-projected pixels), each keyed also by the side it is seen from (the dominant
//!   axis of the direction to the camera): the two faces of a wall are thinner than a voxel,
//!   and without the side, rooms on either side of it would look covisible.
//! - Two clusters (single frames at first) are covisible by the share of the smaller one's
//!   observed voxels (the union of its frames' footprints) that the other observes too.
//! - Clusters grow by merging the most covisible pair first, as long as the share is at
//!   least `min_covisibility` and the robust bounds of what they observe together stay
//!   within `max_extent_m` on every axis. Walls cut covisibility, so rooms fall apart where
//!   they are separate spaces; the cap splits open spaces (a hall, a corridor) into pieces a
//!   field can hold.
//! - The share is the clusters' as they are, not their best pair of frames' (single linkage):
//!   a room's frame that looks out of the door shares much of its view with the corridor, but
//!   once it is part of its room, the room and the corridor share only the door's surroundings.
//!   On eight seeded 12-room buildings single linkage put two rooms, or a room and the
//!   corridor, into 2-5 submaps each; this rule into one submap on one building, none on the
//!   others (`map --plan`, 2026-12-24).
//! - Bounds are robust: the 5 % of a cluster's voxels at either end of an axis are left out, so
//!   that what a few frames see through a door or down a corridor does not stretch them.
//! - Clusters with too few frames to train a field join the cluster they share most with.
//! - A submap trains on its own frames and on every other frame that sees mostly its bounds,
//!   so its field covers its seams; its keyframes are those of its own frames only, so each
//!   keyframe is in exactly one submap. Of such a neighbour it trains only on the rays that
//!   end in what its own frames observe ([`ObservedRegion`]).
//! - Two submaps share a seam when a frame of one sees at least `min_covisibility` of its
//!   voxels among those the other's frames observe: localization matches a query in one
//!   against the best-retrieved keyframes of both.
//!
//! Why not tiles: a regular grid cuts rooms through the middle and puts both sides of a wall
//! in one tile; why not keyframe k-means on camera centres: cameras on either side of a wall
//! are close in space but see nothing in common.
//!
//! `max_extent_m` is derived from the depth: four times the median depth (a view's typical
//! reach, both ways across the place the camera stands in), at least [`MIN_EXTENT_M`]. Not the
//! far end of the depth range: one view down a corridor would let a submap span the building.
//! Voxels are a 64th of it.

use std::collections::{BinaryHeap, HashMap, HashSet};

use neuraloc_data::frame::back_project_world;
use neuraloc_data::stats::{dataset_stats, StatsOptions};
use neuraloc_data::{DataError, Dataset, FrameInfo};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// The smallest extent cap: a room of 6 m (with a margin) must never be split.
pub const MIN_EXTENT_M: f64 = 8.0;
/// Voxels per extent cap along one axis.
const VOXELS_PER_EXTENT: f64 = 64.0;
/// A voxel counts as observed by a frame when this many of its sampled points fall in it
/// (single points are often depth noise or flying pixels at edges).
const MIN_POINTS_PER_VOXEL: usize = 2;

/// The share of a frame's voxels left out at each end of each axis of its bounds.
const BOUNDS_QUANTILE: f64 = 0.05;

/// What the partition is derived from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PartitionSettings {
    /// No submap's footprint is larger than this on any axis (metres).
    pub max_extent_m: f64,
    /// Edge of the voxels the footprints are made of (metres).
    pub voxel_m: f64,
    /// Frames sharing less than this share of the smaller footprint are not linked.
    pub min_covisibility: f64,
    /// A submap needs at least this many frames of its own.
    pub min_frames: usize,
    /// A frame trains a submap it does not belong to when this share of its footprint lies
    /// within the submap's bounds.
    pub training_overlap: f64,
}

impl PartitionSettings {
    /// The settings for frames whose median depth is `median_depth_m`, and `frames` of them.
    pub fn derived(median_depth_m: f64, frames: usize) -> Self {
        let max_extent_m = (4.0 * median_depth_m).max(MIN_EXTENT_M);
        Self {
            max_extent_m,
            voxel_m: max_extent_m / VOXELS_PER_EXTENT,
            min_covisibility: 0.1,
            // A field needs views from several sides; 2 % of the frames, and never fewer than 8.
            min_frames: (frames / 50).max(8),
            training_overlap: 0.5,
        }
    }
}

/// The coarse voxels one frame observes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Footprint {
    /// Sorted voxel keys.
    voxels: Vec<u64>,
}

impl Footprint {
    /// The footprint of world points (a frame's sampled depth) seen from `camera` (the depth
    /// camera's centre), in voxels of `voxel_m`.
    pub fn of_points(points: &[[f32; 3]], camera: [f64; 3], voxel_m: f64) -> Self {
        let mut keys: Vec<u64> = points
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .map(|p| seen_voxel_key(p, camera, voxel_m))
            .collect();
        keys.sort_unstable();
        let mut voxels = Vec::new();
        let mut i = 0;
        while i < keys.len() {
            let run = keys[i..].iter().take_while(|&&k| k == keys[i]).count();
            if run >= MIN_POINTS_PER_VOXEL {
                voxels.push(keys[i]);
            }
            i += run;
        }
        Self { voxels }
    }

    pub fn is_empty(&self) -> bool {
        self.voxels.is_empty()
    }

    pub fn len(&self) -> usize {
        self.voxels.len()
    }
}

/// Bits per voxel coordinate in a key; the coordinates are offset by half the range, so
/// that +-5 km fits at 1 cm voxels.
const COORD_BITS: u32 = 20;
const COORD_MASK: u64 = (1 << COORD_BITS) - 1;
const COORD_OFFSET: i64 = 1 << (COORD_BITS - 1);
/// The side a voxel is seen from takes the three bits above the coordinates.
const SIDE_SHIFT: u32 = 3 * COORD_BITS;

/// The voxel of a point, its three coordinates packed in the low 60 bits.
fn voxel_key(p: &[f32; 3], voxel_m: f64) -> u64 {
    let mut key = 0u64;
    for v in p {
        let i = ((*v as f64 / voxel_m).floor() as i64 + COORD_OFFSET).clamp(0, COORD_MASK as i64);
        key = (key << COORD_BITS) | i as u64;
    }
    key
}

/// The key of a footprint's voxel: the voxel of `p` and the side `camera` sees it from.
fn seen_voxel_key(p: &[f32; 3], camera: [f64; 3], voxel_m: f64) -> u64 {
    voxel_key(p, voxel_m) | side_bits(p, camera)
}

/// The side a point is seen from, in the key's side bits: the dominant axis of the direction
/// from the point to the camera and its sign (six sides).
fn side_bits(p: &[f32; 3], camera: [f64; 3]) -> u64 {
    let d = [0, 1, 2].map(|a| camera[a] - p[a] as f64);
    let axis = (0..3)
        .max_by(|&a, &b| d[a].abs().total_cmp(&d[b].abs()))
        .unwrap_or(0);
    let side = 2 * axis as u64 + u64::from(d[axis] < 0.0);
    side << SIDE_SHIFT
}

/// The integer coordinates of a key's voxel (its side bits ignored).
fn voxel_index(key: u64) -> [i32; 3] {
    [2, 1, 0].map(|k| (((key >> (k * COORD_BITS)) & COORD_MASK) as i64 - COORD_OFFSET) as i32)
}

/// The centre of a key's voxel (its side bits ignored).
fn voxel_centre(key: u64, voxel_m: f64) -> [f64; 3] {
    voxel_index(key).map(|i| i as f64 * voxel_m + 0.5 * voxel_m)
}

/// One submap of a [`Partition`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubmapPlan {
    /// Indices of the mapping frames it owns (sorted): its keyframes come from these.
    pub frames: Vec<usize>,
    /// Indices of the mapping frames it trains on (sorted; its own frames and the neighbours
    /// that mostly see its bounds).
    pub training_frames: Vec<usize>,
    /// Bounds of its own frames' footprints (metres).
    pub min: [f64; 3],
    pub max: [f64; 3],
}

impl SubmapPlan {
    /// The largest side of its bounds (metres).
    pub fn extent(&self) -> f64 {
        (0..3)
            .map(|a| self.max[a] - self.min[a])
            .fold(0.0, f64::max)
    }
}

/// Submaps ordered by their first frame; every frame with a footprint is owned by exactly one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Partition {
    pub settings: PartitionSettings,
    pub submaps: Vec<SubmapPlan>,
    /// Frames without any observed voxel (no valid depth): owned and trained by none.
    pub unplaced: Vec<usize>,
    /// Each submap's seams (sorted): the submaps that observe some of what it observes, by a
    /// frame one of them owns (at least `min_covisibility` of that frame's voxels; see the
    /// module doc). Absent in plans made before it: none.
    #[serde(default)]
    pub seams: Vec<Vec<usize>>,
}

/// Clusters of frames under construction: union-find with each root's bounds, size and
/// observed voxels (the union of its frames' footprints).
struct Clusters {
    parent: Vec<usize>,
    /// Each root's voxel coordinates along each axis, sorted (one entry per voxel key): its
    /// robust bounds are quantiles of these.
    coords: Vec<[Vec<i32>; 3]>,
    voxel_m: f64,
    size: Vec<usize>,
    /// Sorted voxel keys of each root; emptied when it stops being one.
    voxels: Vec<Vec<u64>>,
    /// Bumped at each merge into a root, so that queued scores of its old self are skipped.
    version: Vec<u32>,
}

/// A queued merge: two roots at given versions and the share of the smaller one's voxels
/// that the other observes too.
#[derive(PartialEq)]
struct Candidate {
    score: f64,
    a: usize,
    b: usize,
    versions: (u32, u32),
}

impl Eq for Candidate {}

impl Ord for Candidate {
    /// Strongest first; ties by the lower roots, so that the partition is deterministic.
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.score
            .total_cmp(&other.score)
            .then_with(|| (other.a, other.b).cmp(&(self.a, self.b)))
    }
}

impl PartialOrd for Candidate {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Clusters {
    fn singletons(footprints: &[Footprint], voxel_m: f64) -> Self {
        let n = footprints.len();
        let coords = footprints
            .iter()
            .map(|f| {
                [0, 1, 2].map(|a| {
                    let mut v: Vec<i32> = f.voxels.iter().map(|&k| voxel_index(k)[a]).collect();
                    v.sort_unstable();
                    v
                })
            })
            .collect();
        Self {
            parent: (0..n).collect(),
            coords,
            voxel_m,
            size: vec![1; n],
            voxels: footprints.iter().map(|f| f.voxels.clone()).collect(),
            version: vec![0; n],
        }
    }

    fn root(&mut self, mut i: usize) -> usize {
        while self.parent[i] != i {
            self.parent[i] = self.parent[self.parent[i]];
            i = self.parent[i];
        }
        i
    }

    /// The robust bounds (metres) of what roots `a` and `b` observe together (one root when
    /// they are the same): per axis, the centres of the voxels at the [`BOUNDS_QUANTILE`] and
    /// its complement, widened by half a voxel. A voxel both observe counts twice, which moves
    /// a quantile by a little and saves building the union for every queued merge.
    fn bounds(&self, a: usize, b: usize) -> ([f64; 3], [f64; 3]) {
        let (mut min, mut max) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for k in 0..3 {
            let (x, y) = (&self.coords[a][k], &self.coords[b][k]);
            let y: &[i32] = if a == b { &[] } else { y };
            let n = x.len() + y.len();
            if n == 0 {
                continue;
            }
            let at = |q: f64| kth_of_two(x, y, ((n - 1) as f64 * q).round() as usize);
            min[k] = at(BOUNDS_QUANTILE) as f64 * self.voxel_m;
            max[k] = (at(1.0 - BOUNDS_QUANTILE) + 1) as f64 * self.voxel_m;
        }
        (min, max)
    }

    /// The largest side of [`Clusters::bounds`] of two roots.
    fn merged_extent(&self, a: usize, b: usize) -> f64 {
        let (min, max) = self.bounds(a, b);
        (0..3).map(|k| max[k] - min[k]).fold(0.0, f64::max)
    }

    /// The largest side of the box around two roots' own bounds.
    fn box_extent(&self, a: usize, b: usize) -> f64 {
        let ((amin, amax), (bmin, bmax)) = (self.bounds(a, a), self.bounds(b, b));
        (0..3)
            .map(|k| amax[k].max(bmax[k]) - amin[k].min(bmin[k]))
            .fold(0.0, f64::max)
    }

    /// Merges two roots; returns the one kept.
    fn union(&mut self, a: usize, b: usize) -> usize {
        let (keep, gone) = if self.size[a] >= self.size[b] {
            (a, b)
        } else {
            (b, a)
        };
        self.parent[gone] = keep;
        self.size[keep] += self.size[gone];
        let gone_coords = std::mem::take(&mut self.coords[gone]);
        for (k, gone_axis) in gone_coords.iter().enumerate() {
            let kept = std::mem::take(&mut self.coords[keep][k]);
            self.coords[keep][k] = merge_sorted_all(&kept, gone_axis);
        }
        let gone_voxels = std::mem::take(&mut self.voxels[gone]);
        let kept = std::mem::take(&mut self.voxels[keep]);
        self.voxels[keep] = merge_sorted(&kept, &gone_voxels);
        self.version[keep] += 1;
        keep
    }

    /// The queued merge of roots `a` and `b`, which share `shared` voxels, if it is strong
    /// enough to be considered.
    fn candidate(&self, a: usize, b: usize, shared: usize, min_share: f64) -> Option<Candidate> {
        let smaller = self.voxels[a].len().min(self.voxels[b].len()).max(1);
        let score = shared as f64 / smaller as f64;
        let (a, b) = (a.min(b), a.max(b));
        (score >= min_share).then(|| Candidate {
            score,
            a,
            b,
            versions: (self.version[a], self.version[b]),
        })
    }

    /// The voxels root `k` shares with every other root that observes any of them.
    fn shared_with(&mut self, k: usize, seen_by: &HashMap<u64, Vec<usize>>) -> Vec<(usize, usize)> {
        let mut counts: HashMap<usize, usize> = HashMap::new();
        let mut roots = Vec::new();
        let voxels = std::mem::take(&mut self.voxels[k]);
        for v in &voxels {
            roots.clear();
            for &f in &seen_by[v] {
                let r = self.root(f);
                if r != k {
                    roots.push(r);
                }
            }
            roots.sort_unstable();
            roots.dedup();
            for &r in &roots {
                *counts.entry(r).or_default() += 1;
            }
        }
        self.voxels[k] = voxels;
        let mut out: Vec<(usize, usize)> = counts.into_iter().collect();
        out.sort_unstable();
        out
    }

    /// Agglomeration on what clusters observe (see the module doc): the pair
    /// whose smaller member shares the largest part of its voxels with the other merges
    /// first, as long as the share is at least `min_covisibility` and the union stays within
    /// the extent cap. Scores are of the clusters as they are now, not of their best pair of
    /// frames, so a room and the corridor a few of its frames look into stay apart.
    fn agglomerate(
        &mut self,
        seen_by: &HashMap<u64, Vec<usize>>,
        shared: &HashMap<(usize, usize), usize>,
        settings: &PartitionSettings,
    ) {
        let mut queue: BinaryHeap<Candidate> = shared
            .iter()
            .filter_map(|(&(i, j), &s)| self.candidate(i, j, s, settings.min_covisibility))
            .collect();
        while let Some(m) = queue.pop() {
            let current = self.parent[m.a] == m.a
                && self.parent[m.b] == m.b
                && m.versions == (self.version[m.a], self.version[m.b]);
            if !current || self.merged_extent(m.a, m.b) > settings.max_extent_m {
                continue;
            }
            let k = self.union(m.a, m.b);
            for (r, s) in self.shared_with(k, seen_by) {
                if let Some(c) = self.candidate(k, r, s, settings.min_covisibility) {
                    queue.push(c);
                }
            }
        }
    }
}

/// The `k`-th smallest (from 0) of the elements of two sorted lists together, by bisection
/// on how many come from `a`.
fn kth_of_two(a: &[i32], b: &[i32], k: usize) -> i32 {
    debug_assert!(k < a.len() + b.len());
    let take = k + 1;
    let (mut lo, mut hi) = (take.saturating_sub(b.len()), take.min(a.len()));
    // The fewest taken from `a` such that the next of `a` is not below the last of `b`.
    while lo < hi {
        let i = (lo + hi) / 2;
        if a[i] < b[take - i - 1] {
            lo = i + 1;
        } else {
            hi = i;
        }
    }
    let j = take - lo;
    match (lo, j) {
        (0, _) => b[j - 1],
        (_, 0) => a[lo - 1],
        _ => a[lo - 1].max(b[j - 1]),
    }
}

/// The sorted merge of two sorted lists, duplicates kept.
fn merge_sorted_all(a: &[i32], b: &[i32]) -> Vec<i32> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        if a[i] <= b[j] {
            out.push(a[i]);
            i += 1;
        } else {
            out.push(b[j]);
            j += 1;
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
    out
}

/// The sorted union of two sorted, duplicate-free lists.
fn merge_sorted(a: &[u64], b: &[u64]) -> Vec<u64> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => {
                out.push(a[i]);
                i += 1;
            }
            std::cmp::Ordering::Greater => {
                out.push(b[j]);
                j += 1;
            }
            std::cmp::Ordering::Equal => {
                out.push(a[i]);
                i += 1;
                j += 1;
            }
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
    out
}

/// The partition of frames with these footprints (see the module doc).
pub fn partition(footprints: &[Footprint], settings: PartitionSettings) -> Partition {
    let n = footprints.len();
    let placed: Vec<usize> = (0..n).filter(|&i| !footprints[i].is_empty()).collect();
    let unplaced: Vec<usize> = (0..n).filter(|&i| footprints[i].is_empty()).collect();
    let seen_by = seen_by(footprints);
    let shared = shared_voxels(&seen_by);
    let mut c = Clusters::singletons(footprints, settings.voxel_m);
    c.agglomerate(&seen_by, &shared, &settings);
    // Clusters too small to train a field join their most covisible neighbour, smallest first,
    // until none is left (or only one cluster remains).
    loop {
        let mut roots: Vec<usize> = placed.iter().map(|&i| c.root(i)).collect();
        roots.sort_unstable();
        roots.dedup();
        let small = roots
            .iter()
            .copied()
            .filter(|&r| c.size[r] < settings.min_frames)
            .min_by_key(|&r| (c.size[r], r));
        let (Some(small), true) = (small, roots.len() > 1) else {
            break;
        };
        let mut with: HashMap<usize, usize> = HashMap::new();
        for (&(i, j), &s) in &shared {
            let (a, b) = (c.root(i), c.root(j));
            if a == small && b != small {
                *with.entry(b).or_default() += s;
            } else if b == small && a != small {
                *with.entry(a).or_default() += s;
            }
        }
        // The neighbour shared with most among those the merge keeps within the cap, else
        // among all: a cluster too small to train stays out of no submap.
        let fits = |r: usize, c: &Clusters| c.merged_extent(small, r) <= settings.max_extent_m;
        let best = |within: bool, c: &Clusters| {
            with.iter()
                .filter(|&(&r, _)| !within || fits(r, c))
                .max_by_key(|&(&r, &s)| (s, std::cmp::Reverse(r)))
                .map(|(&r, _)| r)
        };
        let target = best(true, &c)
            .or_else(|| best(false, &c))
            // Seeing nothing in common with anything: the nearest cluster by bounds (the box
            // around both clusters' bounds, which a few voxels of the small one do move).
            .unwrap_or_else(|| {
                *roots
                    .iter()
                    .filter(|&&r| r != small)
                    .min_by(|&&a, &&b| {
                        c.box_extent(small, a)
                            .total_cmp(&c.box_extent(small, b))
                            .then(a.cmp(&b))
                    })
                    .expect("more than one cluster")
            });
        c.union(small, target);
    }

    let mut by_root: HashMap<usize, Vec<usize>> = HashMap::new();
    for &i in &placed {
        let r = c.root(i);
        by_root.entry(r).or_default().push(i);
    }
    let mut submaps: Vec<SubmapPlan> = by_root
        .into_iter()
        .map(|(r, frames)| SubmapPlan {
            training_frames: Vec::new(),
            min: c.bounds(r, r).0,
            max: c.bounds(r, r).1,
            frames,
        })
        .collect();
    submaps.sort_by_key(|s| s.frames[0]);
    for s in &mut submaps {
        let own: std::collections::HashSet<usize> = s.frames.iter().copied().collect();
        s.training_frames = placed
            .iter()
            .copied()
            .filter(|i| {
                own.contains(i)
                    || share_inside(&footprints[*i], s, settings.voxel_m)
                        >= settings.training_overlap
            })
            .collect();
    }
    let seams = seams(footprints, &submaps, settings.min_covisibility);
    Partition {
        settings,
        submaps,
        unplaced,
        seams,
    }
}

/// Each submap's seams: submaps `a` and `b` share one when a frame that one of them owns
/// sees at least `min_share` of its voxels among those the other's own frames observe (the
/// covisibility that links clusters). A view across their seam then needs the keyframes of
/// both. Not the frames that train a submap: those are chosen by its bounds, which reach the
/// far face of a wall, while voxels are keyed by the side they are seen from, so rooms on
/// either side of a wall share none.
fn seams(footprints: &[Footprint], submaps: &[SubmapPlan], min_share: f64) -> Vec<Vec<usize>> {
    let n = submaps.len();
    let mut owner = vec![usize::MAX; footprints.len()];
    for (i, s) in submaps.iter().enumerate() {
        for &f in &s.frames {
            owner[f] = i;
        }
    }
    // Which submaps' own frames observe each voxel.
    let mut observed_by: HashMap<u64, Vec<usize>> = HashMap::new();
    for (i, s) in submaps.iter().enumerate() {
        for &f in &s.frames {
            for &v in &footprints[f].voxels {
                let by = observed_by.entry(v).or_default();
                if by.last() != Some(&i) {
                    by.push(i);
                }
            }
        }
    }
    let mut seams = vec![std::collections::BTreeSet::new(); n];
    let mut seen_in = vec![0usize; n];
    for (f, fp) in footprints.iter().enumerate() {
        let own = owner[f];
        if own == usize::MAX || fp.voxels.is_empty() {
            continue;
        }
        seen_in.fill(0);
        for v in &fp.voxels {
            for &s in observed_by.get(v).into_iter().flatten() {
                seen_in[s] += 1;
            }
        }
        for (s, &count) in seen_in.iter().enumerate() {
            if s != own && count as f64 >= min_share * fp.voxels.len() as f64 {
                seams[own].insert(s);
                seams[s].insert(own);
            }
        }
    }
    seams.into_iter().map(|s| s.into_iter().collect()).collect()
}

/// About this many depth pixels of each frame make its footprint: a 64th of the extent cap
/// is at least 12 cm, so a few thousand points cover a frame's view at that resolution.
const FOOTPRINT_POINTS: f64 = 4800.0;

/// The partition of a dataset's mapping frames, with settings derived from its depth.
pub fn plan(dataset: &dyn Dataset) -> Result<Partition, DataError> {
    plan_with_extent(dataset, None)
}

/// [`plan`], with the extent cap given (`None`: derived from the depth); voxels are a 64th of
/// it either way.
pub fn plan_with_extent(
    dataset: &dyn Dataset,
    max_extent_m: Option<f64>,
) -> Result<Partition, DataError> {
    let stats = dataset_stats(dataset, StatsOptions::default())?;
    let mapping = dataset.mapping();
    let mut settings = PartitionSettings::derived(stats.depth.median, mapping.len());
    if let Some(e) = max_extent_m {
        settings.max_extent_m = e;
        settings.voxel_m = e / VOXELS_PER_EXTENT;
    }
    let footprints = mapping
        .par_iter()
        .map(|info| frame_footprint(dataset, info, settings.voxel_m))
        .collect::<Result<Vec<_>, DataError>>()?;
    Ok(partition(&footprints, settings))
}

/// The footprint of one frame's depth, in voxels of `voxel_m`.
fn frame_footprint(
    dataset: &dyn Dataset,
    info: &FrameInfo,
    voxel_m: f64,
) -> Result<Footprint, DataError> {
    let depth = dataset.load_depth(info)?;
    let pixels = (info.k_depth.width as f64) * (info.k_depth.height as f64);
    let stride = (pixels / FOOTPRINT_POINTS).sqrt().floor().max(1.0) as u32;
    let points = back_project_world(info, &depth, stride);
    let c = info.pose_depth().translation.vector;
    Ok(Footprint::of_points(&points, [c.x, c.y, c.z], voxel_m))
}

/// What a submap's own frames observe: the union of their footprints. A neighbour frame
/// trains the submap only with the rays that end in it (other views of the submap's own
/// surfaces, which is what its seams need); the rest of what the neighbour sees belongs to
/// other submaps and would only spend the field's capacity.
#[derive(Debug, Clone, Default)]
pub struct ObservedRegion {
    voxels: HashSet<u64>,
    voxel_m: f64,
}

impl ObservedRegion {
    /// The voxels of `frames`' footprints (indices into `dataset.mapping()`).
    pub fn of_frames(
        dataset: &dyn Dataset,
        frames: &[usize],
        voxel_m: f64,
    ) -> Result<Self, DataError> {
        let mapping = dataset.mapping();
        let footprints = frames
            .par_iter()
            .map(|&i| frame_footprint(dataset, &mapping[i], voxel_m))
            .collect::<Result<Vec<_>, DataError>>()?;
        Ok(Self::of_footprints(&footprints, voxel_m))
    }

    fn of_footprints(footprints: &[Footprint], voxel_m: f64) -> Self {
        Self {
            voxels: footprints
                .iter()
                .flat_map(|f| f.voxels.iter().copied())
                .collect(),
            voxel_m,
        }
    }

    /// Whether `point`, seen from `camera`, lies in an observed voxel on the observed side.
    pub fn contains(&self, point: [f32; 3], camera: [f64; 3]) -> bool {
        point.iter().all(|v| v.is_finite())
            && self
                .voxels
                .contains(&seen_voxel_key(&point, camera, self.voxel_m))
    }
}

/// The frames observing each voxel, in increasing order.
fn seen_by(footprints: &[Footprint]) -> HashMap<u64, Vec<usize>> {
    let mut seen_by: HashMap<u64, Vec<usize>> = HashMap::new();
    for (i, f) in footprints.iter().enumerate() {
        for &v in &f.voxels {
            seen_by.entry(v).or_default().push(i);
        }
    }
    seen_by
}

/// Voxels shared by each pair of frames that share any, from the inverted index (voxel ->
/// frames): the cost grows with how many frames see each voxel, not with all pairs.
fn shared_voxels(seen_by: &HashMap<u64, Vec<usize>>) -> HashMap<(usize, usize), usize> {
    let mut shared: HashMap<(usize, usize), usize> = HashMap::new();
    for frames in seen_by.values() {
        for (a, &i) in frames.iter().enumerate() {
            for &j in &frames[a + 1..] {
                *shared.entry((i, j)).or_default() += 1;
            }
        }
    }
    shared
}

/// The share of a footprint's voxels whose centres lie within a submap's bounds.
fn share_inside(f: &Footprint, s: &SubmapPlan, voxel_m: f64) -> f64 {
    if f.voxels.is_empty() {
        return 0.0;
    }
    let inside = f
        .voxels
        .iter()
        .filter(|&&k| {
            let c = voxel_centre(k, voxel_m);
            (0..3).all(|a| c[a] >= s.min[a] && c[a] <= s.max[a])
        })
        .count();
    inside as f64 / f.voxels.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame in the room `[x0, x1] x [0, 4] x [0, 3]` at its centre looking along x (`dir`
    /// +1 or -1): a patch of the wall it faces, from `y0` to `y0 + 3`, and the floor around
    /// the room's centre (every frame of a room sees some of it, as tilted cameras do).
    fn view(x0: f64, x1: f64, dir: f64, y0: f64) -> (Vec<[f32; 3]>, [f64; 3]) {
        let centre = 0.5 * (x0 + x1);
        let wall = if dir > 0.0 { x1 } else { x0 };
        let mut pts = Vec::new();
        for iy in 0..30 {
            let y = (y0 + iy as f64 * 0.1).clamp(0.0, 4.0);
            for iz in 0..30 {
                pts.push([wall as f32, y as f32, (iz as f64 * 0.1) as f32]);
            }
        }
        for ix in -10..10 {
            for iy in 10..30 {
                let x = centre + dir * 0.5 + ix as f64 * 0.1;
                pts.push([x as f32, (iy as f64 * 0.1) as f32, 0.0]);
            }
        }
        (pts, [centre, 2.0, 1.5])
    }

    fn footprint(v: (Vec<[f32; 3]>, [f64; 3]), s: &PartitionSettings) -> Footprint {
        Footprint::of_points(&v.0, v.1, s.voxel_m)
    }

    fn settings(frames: usize) -> PartitionSettings {
        PartitionSettings {
            min_frames: 3,
            ..PartitionSettings::derived(1.75, frames)
        }
    }

    fn owned(p: &Partition) -> Vec<usize> {
        let mut all: Vec<usize> = p.submaps.iter().flat_map(|m| m.frames.clone()).collect();
        all.sort_unstable();
        all
    }

    #[test]
    fn one_room_is_one_submap_owning_and_training_on_every_frame() {
        let s = settings(10);
        let fps: Vec<Footprint> = (0..10)
            .map(|i| {
                let dir = if i % 2 == 0 { 1.0 } else { -1.0 };
                footprint(view(0.0, 5.0, dir, 0.1 * i as f64), &s)
            })
            .collect();
        let p = partition(&fps, s);
        assert_eq!(p.submaps.len(), 1, "{p:?}");
        assert_eq!(p.submaps[0].frames, (0..10).collect::<Vec<_>>());
        assert_eq!(p.submaps[0].training_frames, p.submaps[0].frames);
        assert!(p.submaps[0].extent() <= s.max_extent_m);
    }

    #[test]
    fn the_observed_region_holds_what_the_frames_saw_from_the_side_they_saw_it() {
        let s = settings(2);
        let fps: Vec<Footprint> = [1.0, -1.0]
            .into_iter()
            .map(|dir| footprint(view(0.0, 5.0, dir, 0.5), &s))
            .collect();
        let region = ObservedRegion::of_footprints(&fps, s.voxel_m);
        let inside = [2.5, 2.0, 1.5];
        // The far wall at x = 5, seen from the room and from the next room behind it.
        assert!(region.contains([5.0, 2.0, 1.0], inside));
        assert!(!region.contains([5.0, 2.0, 1.0], [7.5, 2.0, 1.5]));
        // The floor under the room's centre, and a point of the next room's floor.
        assert!(region.contains([3.0, 2.0, 0.0], inside));
        assert!(!region.contains([7.5, 2.0, 0.0], [7.5, 1.0, 1.5]));
        assert!(!region.contains([f32::NAN, 2.0, 0.0], inside));
    }

    #[test]
    fn rooms_either_side_of_a_wall_are_apart_and_frames_without_depth_stay_out() {
        let s = settings(40);
        // Ten rooms of 5 m in a row, sharing their walls, four frames each, and one frame
        // without depth.
        let mut fps = Vec::new();
        for room in 0..10 {
            let x0 = room as f64 * 5.0;
            for i in 0..4 {
                let dir = if i % 2 == 0 { 1.0 } else { -1.0 };
                fps.push(footprint(view(x0, x0 + 5.0, dir, 0.3 * i as f64), &s));
            }
        }
        fps.push(Footprint::default());
        let p = partition(&fps, s);
        assert_eq!(p.unplaced, vec![40]);
        assert_eq!(p.submaps.len(), 10, "{p:?}");
        for (room, m) in p.submaps.iter().enumerate() {
            assert_eq!(m.frames, (4 * room..4 * room + 4).collect::<Vec<_>>());
        }
        assert_eq!(owned(&p), (0..40).collect::<Vec<_>>());
        assert_eq!(partition(&fps, s), p, "deterministic");
        // Walls are no seams: no room's frame sees into the next.
        assert!(p.seams.iter().all(Vec::is_empty), "{:?}", p.seams);
    }

    #[test]
    fn a_long_hall_is_cut_within_the_extent_cap_and_submaps_train_across_their_seams() {
        let s = settings(60);
        // Frames sliding along a 40 m wall at y = 4, each seeing 4 m of it.
        let fps: Vec<Footprint> = (0..60)
            .map(|i| {
                let x = i as f64 * 0.6;
                let pts: Vec<[f32; 3]> = (0..40)
                    .flat_map(|ix| {
                        (0..30).map(move |iz| {
                            [(x + ix as f64 * 0.1) as f32, 4.0, (iz as f64 * 0.1) as f32]
                        })
                    })
                    .collect();
                Footprint::of_points(&pts, [x + 2.0, 1.0, 1.5], s.voxel_m)
            })
            .collect();
        let p = partition(&fps, s);
        assert!(p.submaps.len() >= 40 / s.max_extent_m as usize, "{p:?}");
        assert_eq!(owned(&p), (0..60).collect::<Vec<_>>());
        for m in &p.submaps {
            assert!(m.extent() <= s.max_extent_m + 1e-9, "{}", m.extent());
            assert!(m.frames.len() >= s.min_frames);
            assert!(m.frames.iter().all(|f| m.training_frames.contains(f)));
        }
        assert!(
            p.submaps
                .iter()
                .any(|m| m.training_frames.len() > m.frames.len()),
            "no submap trains on a neighbour's frames: {p:?}"
        );
        // Pieces of one hall share seams, both ways, each with a piece beside it only.
        let seams = &p.seams;
        for (i, beside) in seams.iter().enumerate() {
            for &j in beside {
                assert!(j != i && seams[j].contains(&i), "{seams:?}");
                let apart = (p.submaps[i].min[0] - p.submaps[j].min[0]).abs();
                assert!(apart <= 2.0 * s.max_extent_m, "{seams:?} {p:?}");
            }
        }
        assert!(seams.iter().any(|beside| !beside.is_empty()), "{seams:?}");
    }

    /// Points on the plane `y = y_wall`, `x` in `[x0, x1]`, `z` in `[0, z1]`, every 0.1 m.
    fn wall_y(y_wall: f64, x0: f64, x1: f64, z1: f64) -> Vec<[f32; 3]> {
        let (nx, nz) = (
            ((x1 - x0) / 0.1).round() as usize,
            (z1 / 0.1).round() as usize,
        );
        (0..=nx)
            .flat_map(|ix| {
                (0..=nz).map(move |iz| {
                    [
                        (x0 + ix as f64 * 0.1) as f32,
                        y_wall as f32,
                        iz as f32 * 0.1,
                    ]
                })
            })
            .collect()
    }

    #[test]
    fn a_frame_looking_out_of_the_door_does_not_join_its_room_to_the_corridor() {
        let s = settings(13);
        // The room [0, 5] x [0, 4] (frames 0-5), the corridor's wall at y = -2 seen by six
        // frames walking along it (6-11), and a frame in the room looking through its door at
        // the corridor's wall, seeing some of the room's floor on the way (12). Single linkage
        // would chain the room to the corridor through frame 12: it shares a fifth of its view
        // with the room and half with the corridor, and the whole fits within the cap.
        let mut fps: Vec<Footprint> = (0..6)
            .map(|i| {
                let dir = if i % 2 == 0 { 1.0 } else { -1.0 };
                footprint(view(0.0, 5.0, dir, 0.2 * i as f64), &s)
            })
            .collect();
        for i in 0..6 {
            let x = 0.5 + 0.8 * i as f64;
            fps.push(Footprint::of_points(
                &wall_y(-2.0, x - 1.3, x + 1.3, 3.0),
                [x, -0.5, 1.5],
                s.voxel_m,
            ));
        }
        let mut door = wall_y(-2.0, 1.5, 3.5, 2.0);
        for ix in 0..=20 {
            for iy in 0..=15 {
                door.push([1.5 + ix as f32 * 0.1, 1.0 + iy as f32 * 0.1, 0.0]);
            }
        }
        fps.push(Footprint::of_points(&door, [2.5, 3.0, 1.5], s.voxel_m));
        let door_fp = &fps[12];
        let shares = |with: std::ops::Range<usize>| {
            let mut seen: Vec<u64> = with.flat_map(|i| fps[i].voxels.clone()).collect();
            seen.sort_unstable();
            let n = door_fp
                .voxels
                .iter()
                .filter(|v| seen.binary_search(v).is_ok())
                .count();
            n as f64 / door_fp.len() as f64
        };
        assert!(shares(0..6) >= s.min_covisibility, "{}", shares(0..6));
        assert!(shares(6..12) > shares(0..6));

        let p = partition(&fps, s);
        assert_eq!(p.submaps.len(), 2, "{p:?}");
        assert_eq!(p.submaps[0].frames, (0..6).collect::<Vec<_>>(), "{p:?}");
        assert_eq!(p.submaps[1].frames, (6..13).collect::<Vec<_>>(), "{p:?}");
    }

    #[test]
    fn the_kth_of_two_sorted_lists_is_the_kth_of_their_merge() {
        let lists: [&[i32]; 5] = [
            &[],
            &[3],
            &[1, 1, 4, 9],
            &[-2, 0, 0, 5, 7, 7, 12],
            &[4, 4, 4],
        ];
        for a in lists {
            for b in lists {
                let merged = merge_sorted_all(a, b);
                let mut expected = [a, b].concat();
                expected.sort_unstable();
                assert_eq!(merged, expected);
                for (k, &e) in expected.iter().enumerate() {
                    assert_eq!(kth_of_two(a, b, k), e, "{a:?} {b:?} k {k}");
                }
            }
        }
    }

    #[test]
    fn a_frame_too_few_to_stand_alone_joins_the_cluster_it_sees_most_of() {
        let s = settings(9);
        let mut fps: Vec<Footprint> = (0..8)
            .map(|i| {
                let x0 = if i < 4 { 0.0 } else { 30.0 };
                let dir = if i % 2 == 0 { 1.0 } else { -1.0 };
                footprint(view(x0, x0 + 5.0, dir, 0.3 * i as f64), &s)
            })
            .collect();
        // Sees a corner of the second room's far wall only, from a step aside: linked to
        // nothing by covisibility, it still shares voxels with the second room only.
        let (pts, _) = view(30.0, 35.0, 1.0, 0.0);
        let corner: Vec<[f32; 3]> = pts.into_iter().filter(|p| p[0] > 34.9).take(40).collect();
        fps.push(Footprint::of_points(&corner, [32.5, 2.0, 1.5], s.voxel_m));
        let p = partition(&fps, s);
        assert_eq!(p.submaps.len(), 2, "{p:?}");
        assert!(p.submaps[1].frames.contains(&8), "{p:?}");
    }

    #[test]
    fn the_synthetic_room_is_one_submap() {
        let scene = neuraloc_data::SyntheticScene::new(
            neuraloc_data::SynthConfig::new(3, 96, 72).with_frames(16, 4),
        )
        .unwrap();
        let p = plan(&scene).unwrap();
        assert_eq!(p.submaps.len(), 1, "{p:?}");
        assert_eq!(p.submaps[0].frames.len(), 16);
        assert!(p.unplaced.is_empty());
    }

    #[test]
    fn derived_settings_follow_the_depth_and_never_split_a_room() {
        assert_eq!(
            PartitionSettings::derived(1.0, 100).max_extent_m,
            MIN_EXTENT_M
        );
        let far = PartitionSettings::derived(3.0, 1000);
        assert_eq!(far.max_extent_m, 12.0);
        assert_eq!(far.min_frames, 20);
        assert!((far.voxel_m - 12.0 / 64.0).abs() < 1e-12);
    }

    #[test]
    fn voxel_keys_round_trip_to_their_centres_and_sides_tell_the_faces_of_a_wall_apart() {
        for p in [[0.0f32, 0.0, 0.0], [-3.2, 7.9, 1.05], [120.0, -45.5, 2.0]] {
            let k = voxel_key(&p, 0.125) | side_bits(&p, [0.0, 0.0, 10.0]);
            let c = voxel_centre(k, 0.125);
            for a in 0..3 {
                assert!((c[a] - p[a] as f64).abs() <= 0.0625 + 1e-6, "{p:?} {c:?}");
            }
        }
        let p = [5.0f32, 2.0, 1.0];
        assert_ne!(
            side_bits(&p, [2.5, 2.0, 1.5]),
            side_bits(&p, [7.5, 2.0, 1.5])
        );
    }
}
