//! `neuraloc mesh scene.nlmap --out scene.ply [--voxel M]`: the zero level set of a neural
//! map's SDF as a vertex-coloured binary PLY (written whole or not at all). A map of several
//! submaps gives each submap's surface over its own box, in one file: where boxes overlap, both
//! surfaces are there.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use neuraloc::field::mesh::{extract, ply_bytes, Mesh};
use neuraloc::map::NeuralMap;
use neuraloc_util::fs::write_atomically;

#[derive(Args, Debug)]
pub struct MeshArgs {
    /// The neural map (`neuraloc map` output).
    pub map: PathBuf,
    /// The PLY file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Lattice spacing in metres (default: the finest hash-grid cell of the geometry branch).
    #[arg(long)]
    pub voxel: Option<f32>,
}

pub fn run(args: MeshArgs) -> anyhow::Result<()> {
    let map = NeuralMap::load(&args.map)?;
    let mut mesh = Mesh::default();
    let mut voxel = args.voxel.unwrap_or(f32::INFINITY);
    for (i, sub) in map.submaps.iter().enumerate() {
        let field = sub.field(&args.map)?;
        if args.voxel.is_none() {
            voxel = voxel.min(field.config().geo_grid.finest_cell_size);
        }
        let part = extract(
            &field,
            args.voxel
                .unwrap_or(field.config().geo_grid.finest_cell_size),
        )
        .with_context(|| format!("meshing submap {i} of {}", args.map.display()))?;
        append(&mut mesh, part);
    }
    write_atomically(&args.out, &ply_bytes(&mesh))
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "wrote {}: {} vertices, {} triangles (voxel {:.3} m)",
        args.out.display(),
        mesh.vertices.len(),
        mesh.triangles.len(),
        voxel
    );
    Ok(())
}

/// Appends `part` to `mesh` (its triangles re-indexed).
fn append(mesh: &mut Mesh, part: Mesh) {
    let base = mesh.vertices.len() as u32;
    mesh.vertices.extend(part.vertices);
    mesh.colours.extend(part.colours);
    mesh.triangles
        .extend(part.triangles.iter().map(|t| t.map(|v| v + base)));
}
