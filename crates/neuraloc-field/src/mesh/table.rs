//! The marching-cubes case table, generated at first use from the cube's geometry.
//!
//! Why generated: the classic 256-case tables are long lists of numbers that cannot be reviewed
//! by eye, and their ambiguous cases are resolved per cube, which can leave holes between
//! neighbouring cubes. Building the table from a few rules makes every entry follow from them:
//!
//! 1. A case is the set of corners inside the surface (SDF < 0), one bit per corner.
//! 2. On each of the six faces, the edges whose corners differ in sign carry a surface vertex
//!    (0, 2 or 4 of them). A face with two crossings gets one segment joining them. A face with
//!    four crossings (diagonal corners of equal sign) is ambiguous; it gets two segments that
//!    either cut off the two inside corners ("separated") or the two outside ones ("joined").
//!    Which one is decided per face by the caller (the asymptotic decider, `decide` in
//!    `march.rs`) from the face's four values alone, so the two cubes sharing the face agree
//!    and the mesh is watertight. The table therefore holds one entry per case and per choice
//!    on its ambiguous faces (656 entries in all; a fixed rule would need 256).
//! 3. Segments are directed from the edge where a counter-clockwise walk round the face (seen
//!    from outside the cube) enters the inside to the edge where it leaves, so each crossing edge
//!    starts exactly one segment and ends exactly one: the segments chain into closed loops.
//! 4. Each loop is triangulated in loop order, which orients every triangle with its normal
//!    towards positive SDF. The triangulation uses no diagonal between two vertices of one face:
//!    such a diagonal could be emitted by the neighbouring cube too and would then be shared by
//!    four triangles. Among the valid triangulations the one with the shortest diagonals (on
//!    edge midpoints) is kept. A loop that has none (116 loops, all in cubes with two ambiguous
//!    faces decided differently) is fanned around an extra vertex at its centroid, as the
//!    extended marching-cubes variants do.

use std::sync::OnceLock;

/// The 12 cube edges as (lower corner, upper corner): 0-3 along x, 4-7 along y, 8-11 along z.
/// Corners are numbered by bits: bit 0 = x, bit 1 = y, bit 2 = z.
pub(super) const EDGES: [(u8, u8); 12] = edges();

const fn edges() -> [(u8, u8); 12] {
    let mut out = [(0u8, 0u8); 12];
    let mut n = 0;
    let mut axis = 0;
    while axis < 3 {
        let mut c = 0u8;
        while c < 8 {
            if (c >> axis) & 1 == 0 {
                out[n] = (c, c | (1 << axis));
                n += 1;
            }
            c += 1;
        }
        axis += 1;
    }
    out
}

/// The axis (0 = x, 1 = y, 2 = z) of cube edge `e`.
pub(super) const fn edge_axis(e: usize) -> usize {
    e / 4
}

/// The six faces, each as its four corners counter-clockwise seen from outside the cube.
/// Face `2 * axis + side` lies at coordinate `side` along `axis`.
pub(super) const FACES: [[u8; 4]; 6] = faces();

const fn faces() -> [[u8; 4]; 6] {
    let mut out = [[0u8; 4]; 6];
    let mut axis = 0;
    while axis < 3 {
        let u = 1u8 << ((axis + 1) % 3);
        let v = 1u8 << ((axis + 2) % 3);
        let base = 1u8 << axis;
        // (u, v) is right-handed about +axis: this order is counter-clockwise seen from the
        // +axis side, so the face at side 0 (outward normal -axis) takes it reversed.
        out[2 * axis + 1] = [base, base | u, base | u | v, base | v];
        out[2 * axis] = [v, u | v, u, 0];
        axis += 1;
    }
    out
}

/// The cube edge joining corners `a` and `b` (which must differ in one bit).
const fn edge_between(a: u8, b: u8) -> usize {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    let mut e = 0;
    while e < 12 {
        if EDGES[e].0 == lo && EDGES[e].1 == hi {
            return e;
        }
        e += 1;
    }
    panic!("corners do not share a cube edge");
}

/// For each face, its four edges in the face's corner order (edge k joins corners k and k+1).
const FACE_EDGES: [[usize; 4]; 6] = face_edges();

const fn face_edges() -> [[usize; 4]; 6] {
    let mut out = [[0usize; 4]; 6];
    let mut f = 0;
    while f < 6 {
        let mut k = 0;
        while k < 4 {
            out[f][k] = edge_between(FACES[f][k], FACES[f][(k + 1) % 4]);
            k += 1;
        }
        f += 1;
    }
    out
}

/// Bit `f` set when edge `e` lies on face `f`.
const EDGE_FACES: [u8; 12] = edge_faces();

const fn edge_faces() -> [u8; 12] {
    let mut out = [0u8; 12];
    let mut f = 0;
    while f < 6 {
        let mut k = 0;
        while k < 4 {
            out[FACE_EDGES[f][k]] |= 1 << f;
            k += 1;
        }
        f += 1;
    }
    out
}

/// Bit `f` set for every face of `case` with four crossings.
pub(super) fn ambiguous_faces(case: u8) -> u8 {
    let mut m = 0u8;
    for (f, face) in FACES.iter().enumerate() {
        let inside = face.map(|c| (case >> c) & 1);
        if inside[0] == inside[2] && inside[1] == inside[3] && inside[0] != inside[1] {
            m |= 1 << f;
        }
    }
    m
}

/// A triangle corner in a table entry: 0..12 are the cube's edges, `12 + k` the entry's k-th
/// extra (centroid) vertex.
pub(super) const EXTRA_BASE: u8 = 12;

/// What one case, under one choice on its ambiguous faces, produces.
#[derive(Clone, Copy, Debug)]
pub(super) struct Entry {
    tri_start: u32,
    tri_len: u8,
    extra_start: u32,
    extra_len: u8,
}

/// The generated table: entries per case, sub-indexed by the choice on its ambiguous faces.
pub(super) struct CaseTable {
    ambiguous: [u8; 256],
    first_entry: [u16; 256],
    entries: Vec<Entry>,
    triangles: Vec<[u8; 3]>,
    /// Per extra vertex: the edges (bit mask) whose vertices it is the mean of.
    extras: Vec<u16>,
}

impl CaseTable {
    /// The table, built on first use.
    pub(super) fn get() -> &'static CaseTable {
        static TABLE: OnceLock<CaseTable> = OnceLock::new();
        TABLE.get_or_init(CaseTable::build)
    }

    /// The faces of `case` (bit mask) on which the caller must choose.
    #[inline]
    pub(super) fn ambiguous(&self, case: u8) -> u8 {
        self.ambiguous[case as usize]
    }

    /// The triangles and extra vertices of `case` when the ambiguous faces in `joined` (a bit
    /// mask over faces; bits outside `ambiguous(case)` are ignored) join their inside corners.
    #[inline]
    pub(super) fn lookup(&self, case: u8, joined: u8) -> (&[[u8; 3]], &[u16]) {
        let amb = self.ambiguous[case as usize];
        let e = &self.entries[self.first_entry[case as usize] as usize + compact(joined, amb)];
        let t = e.tri_start as usize;
        let x = e.extra_start as usize;
        (
            &self.triangles[t..t + e.tri_len as usize],
            &self.extras[x..x + e.extra_len as usize],
        )
    }

    fn build() -> CaseTable {
        let mut table = CaseTable {
            ambiguous: [0; 256],
            first_entry: [0; 256],
            entries: Vec::new(),
            triangles: Vec::new(),
            extras: Vec::new(),
        };
        for case in 0..=255u8 {
            let amb = ambiguous_faces(case);
            table.ambiguous[case as usize] = amb;
            table.first_entry[case as usize] = table.entries.len() as u16;
            for sub in 0..1usize << amb.count_ones() {
                let joined = expand(sub, amb);
                let (tris, extras) = triangulate_case(case, joined);
                table.entries.push(Entry {
                    tri_start: table.triangles.len() as u32,
                    tri_len: tris.len() as u8,
                    extra_start: table.extras.len() as u32,
                    extra_len: extras.len() as u8,
                });
                table.triangles.extend(tris);
                table.extras.extend(extras);
            }
        }
        table
    }
}

/// Packs the bits of `mask` selected by `select` into the low bits (in order).
fn compact(mask: u8, select: u8) -> usize {
    let (mut out, mut n) = (0usize, 0);
    for f in 0..6 {
        if (select >> f) & 1 == 1 {
            out |= (((mask >> f) & 1) as usize) << n;
            n += 1;
        }
    }
    out
}

/// The inverse of `compact`: spreads the low bits of `sub` onto the bits of `select`.
fn expand(sub: usize, select: u8) -> u8 {
    let (mut out, mut n) = (0u8, 0);
    for f in 0..6 {
        if (select >> f) & 1 == 1 {
            out |= (((sub >> n) & 1) as u8) << f;
            n += 1;
        }
    }
    out
}

/// The closed loops of crossing edges for `case`, each in the orientation of rule 3.
fn loops(case: u8, joined: u8) -> Vec<Vec<u8>> {
    // next[e]: the edge that the segment starting at crossing edge e ends on.
    let mut next = [u8::MAX; 12];
    for (f, face) in FACES.iter().enumerate() {
        let inside = face.map(|c| (case >> c) & 1 == 1);
        // Crossings in counter-clockwise order: (edge, entering the inside?).
        let mut cross = [(0u8, false); 4];
        let mut n = 0;
        for k in 0..4 {
            if inside[k] != inside[(k + 1) % 4] {
                cross[n] = (FACE_EDGES[f][k] as u8, inside[(k + 1) % 4]);
                n += 1;
            }
        }
        let join = (joined >> f) & 1 == 1 && n == 4;
        for i in 0..n {
            let (edge, entering) = cross[i];
            if !entering {
                continue;
            }
            // Separated: the exit right after the entry (the arc holds one inside corner).
            // Joined: the exit right before it (the segment cuts off an outside corner).
            let exit = if join {
                cross[(i + n - 1) % n]
            } else {
                cross[(i + 1) % n]
            };
            debug_assert!(!exit.1 && next[edge as usize] == u8::MAX);
            next[edge as usize] = exit.0;
        }
    }
    let mut seen = 0u16;
    let mut out = Vec::new();
    for start in 0..12u8 {
        if next[start as usize] == u8::MAX || (seen >> start) & 1 == 1 {
            continue;
        }
        let mut l = vec![start];
        seen |= 1 << start;
        let mut e = next[start as usize];
        while e != start {
            l.push(e);
            seen |= 1 << e;
            e = next[e as usize];
        }
        out.push(l);
    }
    out
}

/// Whether cube edges `a` and `b` lie on a common face.
fn share_face(a: u8, b: u8) -> bool {
    EDGE_FACES[a as usize] & EDGE_FACES[b as usize] != 0
}

/// The midpoint of cube edge `e` in unit-cube coordinates.
fn midpoint(e: u8) -> [f32; 3] {
    let (a, b) = EDGES[e as usize];
    std::array::from_fn(|x| 0.5 * (((a >> x) & 1) as f32 + ((b >> x) & 1) as f32))
}

/// Triangles (and extra vertices) of one case under one choice on its ambiguous faces.
fn triangulate_case(case: u8, joined: u8) -> (Vec<[u8; 3]>, Vec<u16>) {
    let mut tris = Vec::new();
    let mut extras = Vec::new();
    for l in loops(case, joined) {
        match best_triangulation(&l) {
            Some(t) => tris.extend(t),
            None => {
                let x = EXTRA_BASE + extras.len() as u8;
                extras.push(l.iter().fold(0u16, |m, &e| m | 1 << e));
                for i in 0..l.len() {
                    tris.push([x, l[i], l[(i + 1) % l.len()]]);
                }
            }
        }
    }
    (tris, extras)
}

/// The triangulation of polygon `l` (in its order) with the shortest total diagonal length
/// among those with no diagonal inside a cube face, or `None` when there is none. Interval
/// dynamic programming: loops have at most 12 vertices.
fn best_triangulation(l: &[u8]) -> Option<Vec<[u8; 3]>> {
    let n = l.len();
    let allowed =
        |i: usize, j: usize| j == i + 1 || (i == 0 && j == n - 1) || !share_face(l[i], l[j]);
    let length = |i: usize, j: usize| {
        if j == i + 1 || (i == 0 && j == n - 1) {
            return 0.0;
        }
        let (p, q) = (midpoint(l[i]), midpoint(l[j]));
        ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
    };
    // cost[i][j]: best cost of triangulating the sub-polygon i..=j (closed by chord i-j);
    // split[i][j]: the apex k of the triangle on chord i-j.
    let mut cost = [[f32::INFINITY; 12]; 12];
    let mut split = [[0usize; 12]; 12];
    for i in 0..n - 1 {
        cost[i][i + 1] = 0.0;
    }
    for span in 2..n {
        for i in 0..n - span {
            let j = i + span;
            if !allowed(i, j) {
                continue;
            }
            for k in i + 1..j {
                let c = cost[i][k] + cost[k][j] + length(i, k) + length(k, j);
                // Strictly better only: ties keep the smallest k, so the table is deterministic.
                if c < cost[i][j] {
                    cost[i][j] = c;
                    split[i][j] = k;
                }
            }
        }
    }
    if !cost[0][n - 1].is_finite() {
        return None;
    }
    let mut out = Vec::with_capacity(n - 2);
    let mut stack = vec![(0, n - 1)];
    while let Some((i, j)) = stack.pop() {
        if j < i + 2 {
            continue;
        }
        let k = split[i][j];
        out.push([l[i], l[k], l[j]]);
        stack.push((i, k));
        stack.push((k, j));
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Bit `e` set for every edge whose corners differ in sign under `case`.
    fn crossing_edges(case: u8) -> u16 {
        let mut m = 0u16;
        for (e, &(a, b)) in EDGES.iter().enumerate() {
            if (case >> a) & 1 != (case >> b) & 1 {
                m |= 1 << e;
            }
        }
        m
    }

    /// Every (case, choice) pair with its loops and generated output.
    fn all_entries() -> Vec<(u8, u8)> {
        let mut out = Vec::new();
        for case in 0..=255u8 {
            let amb = ambiguous_faces(case);
            for sub in 0..1usize << amb.count_ones() {
                out.push((case, expand(sub, amb)));
            }
        }
        out
    }

    fn used_edges(tris: &[[u8; 3]], extras: &[u16]) -> u16 {
        let mut m = 0u16;
        for &v in tris.iter().flatten() {
            m |= if v < EXTRA_BASE {
                1 << v
            } else {
                extras[(v - EXTRA_BASE) as usize]
            };
        }
        m
    }

    #[test]
    fn cube_geometry_is_consistent() {
        // Each edge joins corners one bit apart along its axis, on exactly two faces.
        for (e, &(a, b)) in EDGES.iter().enumerate() {
            assert_eq!(b ^ a, 1 << edge_axis(e));
            assert_eq!(EDGE_FACES[e].count_ones(), 2, "edge {e}");
        }
        // Faces are counter-clockwise seen from outside: (q1 - q0) x (q3 - q0) is the outward
        // normal.
        for (f, face) in FACES.iter().enumerate() {
            let p = |c: u8| std::array::from_fn::<f32, 3, _>(|x| ((c >> x) & 1) as f32);
            let (q0, q1, q3) = (p(face[0]), p(face[1]), p(face[3]));
            let u: [f32; 3] = std::array::from_fn(|x| q1[x] - q0[x]);
            let v: [f32; 3] = std::array::from_fn(|x| q3[x] - q0[x]);
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            let mut outward = [0.0; 3];
            outward[f / 2] = if f % 2 == 1 { 1.0 } else { -1.0 };
            assert_eq!(n, outward, "face {f}");
        }
    }

    #[test]
    fn table_uses_exactly_the_sign_change_edges() {
        let table = CaseTable::get();
        assert_eq!(table.entries.len(), all_entries().len());
        for (case, joined) in all_entries() {
            let (tris, extras) = table.lookup(case, joined);
            assert_eq!(
                used_edges(tris, extras),
                crossing_edges(case),
                "case {case:#010b}, joined {joined:#08b}"
            );
            let complement = table.lookup(!case, joined);
            assert_eq!(
                used_edges(complement.0, complement.1),
                used_edges(tris, extras),
                "complement of case {case:#010b}"
            );
        }
        for joined in 0..64 {
            assert!(table.lookup(0, joined).0.is_empty());
            assert!(table.lookup(255, joined).0.is_empty());
        }
        // A single inside corner is one triangle; the checkerboard with every face separated is
        // four corner triangles, with every face joined four as well (around the outside ones).
        assert_eq!(table.lookup(0b0000_0001, 0).0.len(), 1);
        assert_eq!(table.lookup(0b1001_0110, 0).0.len(), 4);
        assert_eq!(table.lookup(0b1001_0110, 0b11_1111).0.len(), 4);
        assert_eq!(table.ambiguous(0b1001_0110), 0b11_1111);
    }

    /// Each entry is a surface patch whose boundary is exactly its face segments (each used
    /// once, in the direction of rule 3) and whose interior edges are shared by exactly two of
    /// its triangles with opposite directions, none of them lying on a face.
    #[test]
    fn every_entry_is_an_oriented_patch_bounded_by_face_segments() {
        let table = CaseTable::get();
        for (case, joined) in all_entries() {
            let (tris, _) = table.lookup(case, joined);
            let mut directed: Vec<(u8, u8)> = tris
                .iter()
                .flat_map(|t| [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])])
                .collect();
            directed.sort();
            let before = directed.len();
            directed.dedup();
            assert_eq!(
                before,
                directed.len(),
                "case {case}: repeated directed edge"
            );
            let mut boundary: Vec<(u8, u8)> = directed
                .iter()
                .copied()
                .filter(|&(a, b)| !directed.contains(&(b, a)))
                .collect();
            for &(a, b) in &directed {
                if directed.contains(&(b, a)) && a < EXTRA_BASE && b < EXTRA_BASE {
                    assert!(!share_face(a, b), "case {case}: diagonal {a}-{b} on a face");
                }
            }
            let mut segments: Vec<(u8, u8)> = loops(case, joined)
                .iter()
                .flat_map(|l| (0..l.len()).map(move |i| (l[i], l[(i + 1) % l.len()])))
                .collect();
            for &(a, b) in &segments {
                assert!(
                    share_face(a, b),
                    "case {case}: segment {a}-{b} off the faces"
                );
            }
            boundary.sort();
            segments.sort();
            assert_eq!(
                boundary, segments,
                "case {case:#010b}, joined {joined:#08b}"
            );
        }
    }

    #[test]
    fn extra_vertices_only_where_ambiguous_faces_are_decided_differently() {
        let table = CaseTable::get();
        let mut with_extras = 0;
        for (case, joined) in all_entries() {
            let amb = table.ambiguous(case);
            let (_, extras) = table.lookup(case, joined);
            if !extras.is_empty() {
                with_extras += extras.len();
                assert!(joined & amb != 0 && joined & amb != amb, "case {case}");
            }
        }
        // The figures the module doc quotes.
        assert_eq!(with_extras, 116);
        assert_eq!(table.entries.len(), 656);
        for case in 0..=255u8 {
            for joined in [0, 0b11_1111] {
                assert!(table.lookup(case, joined).1.is_empty(), "case {case}");
            }
        }
    }

    #[test]
    fn single_corner_triangle_faces_away_from_the_corner() {
        let table = CaseTable::get();
        for corner in 0..8u8 {
            let (tris, _) = table.lookup(1 << corner, 0);
            let [a, b, c] = tris[0].map(midpoint);
            let u: [f32; 3] = std::array::from_fn(|x| b[x] - a[x]);
            let v: [f32; 3] = std::array::from_fn(|x| c[x] - a[x]);
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            let p: [f32; 3] = std::array::from_fn(|x| ((corner >> x) & 1) as f32);
            // Outside is away from the inside corner.
            let away: f32 = (0..3).map(|x| n[x] * (a[x] - p[x])).sum();
            assert!(away > 0.0, "corner {corner}");
        }
    }
}
