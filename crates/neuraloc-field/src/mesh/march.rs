//! Marching cubes over a sampled SDF lattice: vertices on lattice edges, welded by
//! construction, triangles from the generated case table (`table.rs`).
//!
//! Two passes, both parallel over z-planes with rayon:
//! 1. per lattice plane, the surface vertex of every lattice edge with a sign change that starts
//!    in the plane (its x- and y-edges and the z-edges to the next plane), interpolated linearly
//!    from the lower corner, kept in edge order; a prefix sum over planes numbers them, so a
//!    vertex exists once however many cubes share its edge;
//! 2. per layer of cubes, the case of each cube, the choice on its ambiguous faces, and the
//!    table's triangles, whose corners are found by binary search in the two planes' edge lists.
//!
//! Ambiguous faces use the asymptotic decider: the bilinear interpolant of the face's four
//! values has a saddle, and the inside corners are joined when the saddle value is negative,
//! which for inside values a, c and outside values b, d reduces to a*c > b*d. It depends only
//! on the face's values (products of the same two numbers are exact and symmetric in IEEE
//! arithmetic), so both cubes on a face choose alike; and unlike a fixed rule it follows the
//! interpolated surface, so thin walls and thin gaps are not cut at random.

use rayon::prelude::*;

use super::table::{edge_axis, CaseTable, EDGES, EXTRA_BASE, FACES};
use super::{Mesh, MeshError};

/// A regular lattice of SDF samples, x fastest, then y, then z.
#[derive(Clone, Copy, Debug)]
pub struct Lattice<'a> {
    /// Position of sample (0, 0, 0).
    pub origin: [f32; 3],
    /// Spacing in metres.
    pub voxel: f32,
    /// Positions are clamped to this corner, so the last sample of each axis may lie closer
    /// than `voxel` to its neighbour (the bounds need not be a whole number of voxels).
    pub max: [f32; 3],
    /// Samples per axis.
    pub dims: [usize; 3],
    /// SDF values, `dims[0] * dims[1] * dims[2]` of them.
    pub values: &'a [f32],
}

impl Lattice<'_> {
    /// Position of sample (i, j, k).
    #[inline]
    pub fn position(&self, i: usize, j: usize, k: usize) -> [f32; 3] {
        let idx = [i, j, k];
        std::array::from_fn(|a| (self.origin[a] + idx[a] as f32 * self.voxel).min(self.max[a]))
    }

    fn validate(&self) -> Result<(), MeshError> {
        let [nx, ny, nz] = self.dims;
        if !(self.voxel.is_finite() && self.voxel > 0.0) {
            return Err(MeshError::BadResolution(format!(
                "voxel size {}",
                self.voxel
            )));
        }
        if (0..3).any(|a| !(self.origin[a].is_finite() && self.max[a] >= self.origin[a])) {
            return Err(MeshError::BadResolution(format!(
                "lattice from {:?} to {:?}",
                self.origin, self.max
            )));
        }
        if nx.checked_mul(ny).and_then(|n| n.checked_mul(nz)) != Some(self.values.len()) {
            return Err(MeshError::BadResolution(format!(
                "{} SDF values for a {nx} x {ny} x {nz} lattice",
                self.values.len()
            )));
        }
        if self.values.len() > super::MAX_LATTICE {
            return Err(MeshError::BadResolution(format!(
                "{nx} x {ny} x {nz} lattice points: too many"
            )));
        }
        if let Some(n) = self.values.iter().position(|v| !v.is_finite()) {
            let (i, j, k) = (n % nx, (n / nx) % ny, n / (nx * ny));
            return Err(MeshError::NonFinite {
                position: self.position(i, j, k),
                value: self.values[n],
            });
        }
        Ok(())
    }
}

/// The surface vertices of the lattice edges starting in one z-plane.
struct Plane {
    /// Edge ids `(j * nx + i) * 3 + axis`, increasing.
    edges: Vec<u32>,
    positions: Vec<[f32; 3]>,
}

/// One layer of cubes' output: triangles over global edge-vertex ids, or over the layer's own
/// extra vertices when the top bit is set.
struct Layer {
    triangles: Vec<[u32; 3]>,
    extras: Vec<[f32; 3]>,
}

const EXTRA_TAG: u32 = 1 << 31;

/// Marches the lattice. Triangles are oriented with normals towards positive SDF; the mesh has
/// no colours. Inside is SDF < 0.
pub fn march(lattice: &Lattice) -> Result<Mesh, MeshError> {
    lattice.validate()?;
    let [nx, ny, nz] = lattice.dims;
    if nx < 2 || ny < 2 || nz < 2 {
        return Ok(Mesh::default());
    }
    let values = lattice.values;
    let planes: Vec<Plane> = (0..nz)
        .into_par_iter()
        .map(|k| plane_vertices(lattice, k))
        .collect();
    let mut plane_offset = Vec::with_capacity(nz + 1);
    plane_offset.push(0u32);
    for p in &planes {
        plane_offset.push(plane_offset.last().unwrap() + p.edges.len() as u32);
    }
    let n_edge_vertices = *plane_offset.last().unwrap();

    let table = CaseTable::get();
    let layers: Vec<Layer> = (0..nz - 1)
        .into_par_iter()
        .map(|k| {
            let mut out = Layer {
                triangles: Vec::new(),
                extras: Vec::new(),
            };
            let planes = [&planes[k], &planes[k + 1]];
            let offsets = [plane_offset[k], plane_offset[k + 1]];
            for j in 0..ny - 1 {
                for i in 0..nx - 1 {
                    let corner_id = |c: u8| {
                        let c = c as usize;
                        ((k + (c >> 2)) * ny + j + ((c >> 1) & 1)) * nx + i + (c & 1)
                    };
                    let vals: [f32; 8] = std::array::from_fn(|c| values[corner_id(c as u8)]);
                    let case = vals
                        .iter()
                        .enumerate()
                        .fold(0u8, |m, (c, &v)| m | (u8::from(v < 0.0) << c));
                    if case == 0 || case == 255 {
                        continue;
                    }
                    let amb = table.ambiguous(case);
                    let joined = if amb == 0 { 0 } else { decide(amb, &vals) };
                    let (tris, extras) = table.lookup(case, joined);
                    // Global id of the vertex on cube edge e.
                    let edge_vertex = |e: u8| -> u32 {
                        let (lo, _) = EDGES[e as usize];
                        let (ci, cj, ck) = (
                            i + (lo & 1) as usize,
                            j + ((lo >> 1) & 1) as usize,
                            (lo >> 2) as usize,
                        );
                        let axis = edge_axis(e as usize);
                        let id = ((cj * nx + ci) * 3 + axis) as u32;
                        let plane = planes[ck];
                        match plane.edges.binary_search(&id) {
                            Ok(n) => offsets[ck] + n as u32,
                            // The table only names edges with a sign change, and pass 1
                            // recorded every one of them.
                            Err(_) => unreachable!("edge without a surface vertex"),
                        }
                    };
                    let extra_base = out.extras.len() as u32;
                    for &mask in extras {
                        let mut sum = [0.0f32; 3];
                        for e in 0..12u8 {
                            if (mask >> e) & 1 == 1 {
                                let v = edge_vertex(e);
                                let p = position_of(&planes, &offsets, v);
                                (0..3).for_each(|x| sum[x] += p[x]);
                            }
                        }
                        let n = mask.count_ones() as f32;
                        out.extras.push(sum.map(|s| s / n));
                    }
                    for t in tris {
                        out.triangles.push(t.map(|v| {
                            if v < EXTRA_BASE {
                                edge_vertex(v)
                            } else {
                                EXTRA_TAG | (extra_base + (v - EXTRA_BASE) as u32)
                            }
                        }));
                    }
                }
            }
            out
        })
        .collect();

    let n_extras: usize = layers.iter().map(|l| l.extras.len()).sum();
    let n_triangles: usize = layers.iter().map(|l| l.triangles.len()).sum();
    let mut mesh = Mesh {
        vertices: Vec::with_capacity(n_edge_vertices as usize + n_extras),
        colours: Vec::new(),
        triangles: Vec::with_capacity(n_triangles),
    };
    for p in &planes {
        mesh.vertices.extend_from_slice(&p.positions);
    }
    for layer in layers {
        let base = mesh.vertices.len() as u32;
        mesh.vertices.extend_from_slice(&layer.extras);
        mesh.triangles.extend(layer.triangles.iter().map(|t| {
            t.map(|v| {
                if v & EXTRA_TAG != 0 {
                    base + (v & !EXTRA_TAG)
                } else {
                    v
                }
            })
        }));
    }
    Ok(mesh)
}

/// The position of global edge vertex `v`, which lies in one of the layer's two planes.
fn position_of(planes: &[&Plane; 2], offsets: &[u32; 2], v: u32) -> [f32; 3] {
    if v >= offsets[1] {
        planes[1].positions[(v - offsets[1]) as usize]
    } else {
        planes[0].positions[(v - offsets[0]) as usize]
    }
}

/// The ambiguous faces (of `amb`) on which the asymptotic decider joins the inside corners.
#[inline]
fn decide(amb: u8, vals: &[f32; 8]) -> u8 {
    let mut joined = 0u8;
    for (f, face) in FACES.iter().enumerate() {
        if (amb >> f) & 1 == 0 {
            continue;
        }
        let [a, b, c, d] = face.map(|q| vals[q as usize]);
        // a and c are diagonal, as are b and d; one pair is inside (negative).
        let (inside, outside) = if a < 0.0 {
            (a * c, b * d)
        } else {
            (b * d, a * c)
        };
        if inside > outside {
            joined |= 1 << f;
        }
    }
    joined
}

/// Pass 1 for plane `k`.
fn plane_vertices(lattice: &Lattice, k: usize) -> Plane {
    let [nx, ny, nz] = lattice.dims;
    let values = lattice.values;
    let mut plane = Plane {
        edges: Vec::new(),
        positions: Vec::new(),
    };
    let strides = [1, nx, nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let n = (k * ny + j) * nx + i;
            let v = values[n];
            let has_next = [i + 1 < nx, j + 1 < ny, k + 1 < nz];
            for axis in 0..3 {
                if !has_next[axis] {
                    continue;
                }
                let w = values[n + strides[axis]];
                if (v < 0.0) == (w < 0.0) {
                    continue;
                }
                let p = lattice.position(i, j, k);
                let mut idx = [i, j, k];
                idx[axis] += 1;
                let q = lattice.position(idx[0], idx[1], idx[2]);
                // Signs differ, so v != w; interpolating from the lower corner keeps the vertex
                // identical for every cube that shares the edge.
                let t = v / (v - w);
                plane.edges.push(((j * nx + i) * 3 + axis) as u32);
                plane
                    .positions
                    .push(std::array::from_fn(|x| p[x] + t * (q[x] - p[x])));
            }
        }
    }
    plane
}
