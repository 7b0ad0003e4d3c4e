//! Mesh export: the zero level set of the field's SDF over its bounds, as a vertex-coloured
//! binary PLY.
//!
//! The SDF is sampled on a regular lattice and each lattice cube is split into six
//! tetrahedra around its main diagonal (the Kuhn triangulation, which neighbouring cubes
//! share face for face, so the surface is watertight). Marching the tetrahedra instead of the
//! cubes needs no 256-case table and has no ambiguous cases; the price is about twice the
//! triangles of classic marching cubes, which no Rust crate we could rely on offline provides
//! with colour support. Vertices on shared edges are welded; colours come from the colour MLP.

use std::collections::HashMap;
use std::path::Path;

use rayon::prelude::*;

use crate::field::{FieldError, NeuralField};
use crate::trainer::write_atomic;

/// Errors of mesh extraction.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error("bad mesh resolution: {0}")]
    BadResolution(String),
    #[error("writing {path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
}

/// A triangle mesh with per-vertex colours.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    /// RGB in [0, 1].
    pub colours: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

/// Corners of a unit cube: bit 0 = x, bit 1 = y, bit 2 = z.
const TETS: [[usize; 4]; 6] = [
    [0, 1, 3, 7],
    [0, 1, 5, 7],
    [0, 2, 3, 7],
    [0, 2, 6, 7],
    [0, 4, 5, 7],
    [0, 4, 6, 7],
];

/// Lattice points of at most this many would be evaluated (about 1 GB of SDF values).
const MAX_LATTICE: usize = 256 << 20;

/// Extracts the surface with lattice spacing `voxel` metres.
pub fn extract(field: &NeuralField, voxel: f32) -> Result<Mesh, MeshError> {
    let b = *field.bounds();
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(MeshError::BadResolution(format!("voxel size {voxel}")));
    }
    let ext = b.extent();
    let dims: Vec<usize> = ext
        .iter()
        .map(|e| (e / voxel).ceil() as usize + 1)
        .collect();
    let (nx, ny, nz) = (dims[0], dims[1], dims[2]);
    if nx.saturating_mul(ny).saturating_mul(nz) > MAX_LATTICE {
        return Err(MeshError::BadResolution(format!(
            "{nx} x {ny} x {nz} lattice points for voxel {voxel} m: too many"
        )));
    }
    let pos = |i: usize, j: usize, k: usize| -> [f32; 3] {
        [
            (b.min[0] + i as f32 * voxel).min(b.max[0]),
            (b.min[1] + j as f32 * voxel).min(b.max[1]),
            (b.min[2] + k as f32 * voxel).min(b.max[2]),
        ]
    };
    // SDF on the lattice, slice by slice (x fastest).
    let mut sdf = Vec::with_capacity(nx * ny * nz);
    let mut pts = Vec::with_capacity(nx * ny * 3);
    for k in 0..nz {
        pts.clear();
        for j in 0..ny {
            for i in 0..nx {
                pts.extend_from_slice(&pos(i, j, k));
            }
        }
        sdf.extend(field.sdf(&pts)?);
    }
    let id = |i: usize, j: usize, k: usize| (k * ny + j) * nx + i;

    // Triangles per z-layer of cubes, vertices keyed by their lattice edge.
    type Layer = (Vec<(u64, [f32; 3])>, Vec<[u64; 3]>);
    let layers: Vec<Layer> = (0..nz.saturating_sub(1))
        .into_par_iter()
        .map(|k| {
            let mut verts = Vec::new();
            let mut tris = Vec::new();
            for j in 0..ny - 1 {
                for i in 0..nx - 1 {
                    let corner = |c: usize| (i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1));
                    let ids: [usize; 8] = std::array::from_fn(|c| {
                        let (a, bb, cc) = corner(c);
                        id(a, bb, cc)
                    });
                    let vals: [f32; 8] = std::array::from_fn(|c| sdf[ids[c]]);
                    if vals.iter().all(|v| *v >= 0.0) || vals.iter().all(|v| *v < 0.0) {
                        continue;
                    }
                    let p: [[f32; 3]; 8] = std::array::from_fn(|c| {
                        let (a, bb, cc) = corner(c);
                        pos(a, bb, cc)
                    });
                    for t in TETS {
                        march_tet(&t, &ids, &vals, &p, &mut verts, &mut tris);
                    }
                }
            }
            (verts, tris)
        })
        .collect();

    // Weld.
    let mut index: HashMap<u64, u32> = HashMap::new();
    let mut mesh = Mesh::default();
    for (verts, tris) in layers {
        for (key, p) in verts {
            index.entry(key).or_insert_with(|| {
                mesh.vertices.push(p);
                (mesh.vertices.len() - 1) as u32
            });
        }
        for t in tris {
            let tri = [index[&t[0]], index[&t[1]], index[&t[2]]];
            if tri[0] != tri[1] && tri[1] != tri[2] && tri[0] != tri[2] {
                mesh.triangles.push(tri);
            }
        }
    }
    let flat: Vec<f32> = mesh.vertices.iter().flatten().copied().collect();
    mesh.colours = if flat.is_empty() {
        Vec::new()
    } else {
        field.colour(&flat)?
    };
    Ok(mesh)
}

fn edge_key(a: usize, b: usize) -> u64 {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    // Lattice ids stay below 2^32 (MAX_LATTICE), so the pair packs into one word.
    ((hi as u64) << 32) | lo as u64
}

/// Emits the 0, 1 or 2 triangles of one tetrahedron, oriented with normals towards positive
/// SDF (outside).
fn march_tet(
    t: &[usize; 4],
    ids: &[usize; 8],
    vals: &[f32; 8],
    p: &[[f32; 3]; 8],
    verts: &mut Vec<(u64, [f32; 3])>,
    tris: &mut Vec<[u64; 3]>,
) {
    let inside: Vec<usize> = t.iter().copied().filter(|&c| vals[c] < 0.0).collect();
    let outside: Vec<usize> = t.iter().copied().filter(|&c| vals[c] >= 0.0).collect();
    if inside.is_empty() || outside.is_empty() {
        return;
    }
    let mut vertex = |a: usize, b: usize| -> (u64, [f32; 3]) {
        let (sa, sb) = (vals[a], vals[b]);
        let s = sa / (sa - sb);
        let q = std::array::from_fn(|x| p[a][x] + s * (p[b][x] - p[a][x]));
        let key = edge_key(ids[a], ids[b]);
        verts.push((key, q));
        (key, q)
    };
    let centroid = |cs: &[usize]| -> [f32; 3] {
        let n = cs.len() as f32;
        std::array::from_fn(|x| cs.iter().map(|&c| p[c][x]).sum::<f32>() / n)
    };
    let (ci, co) = (centroid(&inside), centroid(&outside));
    let out_dir = [co[0] - ci[0], co[1] - ci[1], co[2] - ci[2]];
    let mut emit = |a: (u64, [f32; 3]), b: (u64, [f32; 3]), c: (u64, [f32; 3])| {
        let u = [b.1[0] - a.1[0], b.1[1] - a.1[1], b.1[2] - a.1[2]];
        let v = [c.1[0] - a.1[0], c.1[1] - a.1[1], c.1[2] - a.1[2]];
        let n = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        if n[0] * out_dir[0] + n[1] * out_dir[1] + n[2] * out_dir[2] >= 0.0 {
            tris.push([a.0, b.0, c.0]);
        } else {
            tris.push([a.0, c.0, b.0]);
        }
    };
    match (inside.len(), outside.len()) {
        (1, 3) => {
            let a = inside[0];
            let (x, y, z) = (
                vertex(a, outside[0]),
                vertex(a, outside[1]),
                vertex(a, outside[2]),
            );
            emit(x, y, z);
        }
        (3, 1) => {
            let a = outside[0];
            let (x, y, z) = (
                vertex(inside[0], a),
                vertex(inside[1], a),
                vertex(inside[2], a),
            );
            emit(x, y, z);
        }
        _ => {
            let (a, b) = (inside[0], inside[1]);
            let (c, d) = (outside[0], outside[1]);
            let (ac, ad, bd, bc) = (vertex(a, c), vertex(a, d), vertex(b, d), vertex(b, c));
            // The four crossings form a planar-ish quad ac-ad-bd-bc.
            emit(ac, ad, bd);
            emit(ac, bd, bc);
        }
    }
}

/// Serialises `mesh` as a binary little-endian PLY (float positions, uchar colours).
pub fn ply_bytes(mesh: &Mesh) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment neuraloc field mesh\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\nproperty uchar red\n\
         property uchar green\nproperty uchar blue\nelement face {}\n\
         property list uchar int vertex_indices\nend_header\n",
        mesh.vertices.len(),
        mesh.triangles.len()
    );
    let mut out =
        Vec::with_capacity(header.len() + mesh.vertices.len() * 15 + mesh.triangles.len() * 13);
    out.extend_from_slice(header.as_bytes());
    for (i, v) in mesh.vertices.iter().enumerate() {
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
        let c = mesh.colours.get(i).copied().unwrap_or([0.5; 3]);
        for x in c {
            out.push((x.clamp(0.0, 1.0) * 255.0).round() as u8);
        }
    }
    for t in &mesh.triangles {
        out.push(3);
        for i in t {
            out.extend_from_slice(&(*i as i32).to_le_bytes());
        }
    }
    out
}

/// Extracts the surface at `voxel` metres and writes it to `path` as a coloured binary PLY
/// (through a temporary file and a rename: never a partial file).
pub fn write_ply(field: &NeuralField, voxel: f32, path: &Path) -> Result<Mesh, MeshError> {
    let mesh = extract(field, voxel)?;
    write_atomic(path, &ply_bytes(&mesh)).map_err(|source| MeshError::Io {
        path: path.into(),
        source,
    })?;
    Ok(mesh)
}
