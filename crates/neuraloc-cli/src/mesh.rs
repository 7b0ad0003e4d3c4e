//! `neuraloc mesh scene.nlmap --out scene.ply [--voxel M]`: the zero level set of a neural
//! map's SDF as a vertex-coloured binary PLY (written whole or not at all).

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use neuraloc::map::NeuralMap;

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
    let field = map.field(&args.map)?;
    let voxel = args
        .voxel
        .unwrap_or(field.config().geo_grid.finest_cell_size);
    let mesh = neuraloc::field::mesh::write_ply(&field, voxel, &args.out)
        .with_context(|| format!("meshing {}", args.map.display()))?;
    println!(
        "wrote {}: {} vertices, {} triangles (voxel {:.3} m)",
        args.out.display(),
        mesh.vertices.len(),
        mesh.triangles.len(),
        voxel
    );
    Ok(())
}
