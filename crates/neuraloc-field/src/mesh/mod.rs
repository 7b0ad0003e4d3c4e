//! Mesh export: the zero level set of the field's SDF over its bounds, as a vertex-coloured
//! binary PLY.
//!
//! The SDF is sampled on a regular lattice over the field's bounds and marched cube by cube
//! (`march.rs`): each cube's eight corner signs give a case 0..255, the surface vertices lie on
//! the cube edges with a sign change (linear interpolation, one vertex per lattice edge shared by
//! all the cubes around it), and the triangles come from a case table generated from the cube's
//! geometry at first use (`table.rs`, which says why it is generated rather than written out).
//! Ambiguous faces are resolved from the face's own four values, so neighbouring cubes agree and
//! the surface is watertight. Colours come from the colour MLP at the vertices.
//!
//! Written by hand, without a meshing dependency: the table and the two-pass march are short.

mod march;
mod table;
#[cfg(test)]
mod tests;

use std::path::Path;

use neuraloc_util::fs::write_atomically;

use crate::field::{FieldError, NeuralField};

pub use march::{march, Lattice};

/// Errors of mesh extraction.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error(transparent)]
    Field(#[from] FieldError),
    #[error("bad mesh resolution: {0}")]
    BadResolution(String),
    #[error("SDF value {value} at {position:?}: not finite")]
    NonFinite { position: [f32; 3], value: f32 },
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

/// Lattice points of at most this many would be evaluated (about 1 GB of SDF values).
const MAX_LATTICE: usize = 256 << 20;

/// Extracts the surface with lattice spacing `voxel` metres.
pub fn extract(field: &NeuralField, voxel: f32) -> Result<Mesh, MeshError> {
    let b = *field.bounds();
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(MeshError::BadResolution(format!("voxel size {voxel}")));
    }
    let ext = b.extent();
    let dims: [usize; 3] =
        std::array::from_fn(|a| ((ext[a] / voxel).ceil() as usize).saturating_add(1));
    let [nx, ny, nz] = dims;
    if nx.saturating_mul(ny).saturating_mul(nz) > MAX_LATTICE {
        return Err(MeshError::BadResolution(format!(
            "{nx} x {ny} x {nz} lattice points for voxel {voxel} m: too many"
        )));
    }
    let mut lattice = Lattice {
        origin: b.min,
        voxel,
        max: b.max,
        dims,
        values: &[],
    };
    // SDF on the lattice, slice by slice (x fastest), in batches the field evaluates in
    // parallel.
    let mut sdf = Vec::with_capacity(nx * ny * nz);
    let mut pts = Vec::with_capacity(nx * ny * 3);
    for k in 0..nz {
        pts.clear();
        for j in 0..ny {
            for i in 0..nx {
                pts.extend_from_slice(&lattice.position(i, j, k));
            }
        }
        sdf.extend(field.sdf(&pts)?);
    }
    lattice.values = &sdf;
    let mut mesh = march(&lattice)?;
    let flat: Vec<f32> = mesh.vertices.iter().flatten().copied().collect();
    mesh.colours = if flat.is_empty() {
        Vec::new()
    } else {
        field.colour(&flat)?
    };
    Ok(mesh)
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
    write_atomically(path, &ply_bytes(&mesh)).map_err(|source| MeshError::Io {
        path: path.into(),
        source,
    })?;
    Ok(mesh)
}
