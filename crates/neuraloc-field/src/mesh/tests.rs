//! Marching cubes on analytic SDFs: topology (closed oriented 2-manifolds with the right Euler
//! characteristic), accuracy, orientation, and the triangle count against marching tetrahedra.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};

use super::{march, Lattice, Mesh, MeshError};

/// Samples `f` on a lattice with spacing `voxel` over [lo, hi].
fn sample(
    lo: [f32; 3],
    hi: [f32; 3],
    voxel: f32,
    f: impl Fn([f32; 3]) -> f32,
) -> (Vec<f32>, Lattice<'static>) {
    let dims: [usize; 3] = std::array::from_fn(|a| ((hi[a] - lo[a]) / voxel).ceil() as usize + 1);
    let proto = Lattice {
        origin: lo,
        voxel,
        max: hi,
        dims,
        values: &[],
    };
    let mut values = Vec::with_capacity(dims.iter().product());
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                values.push(f(proto.position(i, j, k)));
            }
        }
    }
    (values, proto)
}

fn march_fn(
    lo: [f32; 3],
    hi: [f32; 3],
    voxel: f32,
    f: impl Fn([f32; 3]) -> f32,
) -> (Mesh, Vec<f32>, [usize; 3]) {
    let (values, proto) = sample(lo, hi, voxel, f);
    let mesh = march(&Lattice {
        values: &values,
        ..proto
    })
    .unwrap();
    (mesh, values, proto.dims)
}

const SPHERE_C: [f32; 3] = [0.03, -0.02, 0.01];
const SPHERE_R: f32 = 0.37;

fn sphere(p: [f32; 3]) -> f32 {
    norm(sub(p, SPHERE_C)) - SPHERE_R
}

/// A torus about a slightly tilted axis (so no lattice plane is a symmetry plane).
fn torus(p: [f32; 3]) -> f32 {
    let (c, s) = (0.2f32.cos(), 0.2f32.sin());
    // Rotate about x.
    let q = [p[0], c * p[1] - s * p[2], s * p[1] + c * p[2]];
    let ring = (q[0] * q[0] + q[1] * q[1]).sqrt() - 0.4;
    (ring * ring + q[2] * q[2]).sqrt() - 0.15
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    std::array::from_fn(|x| a[x] - b[x])
}

fn norm(a: [f32; 3]) -> f32 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn cross(u: [f32; 3], v: [f32; 3]) -> [f32; 3] {
    [
        u[1] * v[2] - u[2] * v[1],
        u[2] * v[0] - u[0] * v[2],
        u[0] * v[1] - u[1] * v[0],
    ]
}

/// Asserts a closed, oriented 2-manifold: every edge is in exactly two triangles, traversed in
/// opposite directions, and the triangles round every vertex form a single fan (one cycle).
/// Returns the Euler characteristic V - E + F.
fn assert_closed_oriented_manifold(mesh: &Mesh) -> i64 {
    let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
    for t in &mesh.triangles {
        assert!(
            t[0] != t[1] && t[1] != t[2] && t[0] != t[2],
            "degenerate {t:?}"
        );
        for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
            *directed.entry((a, b)).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &directed {
        assert_eq!(n, 1, "directed edge {a}->{b} used {n} times");
        assert_eq!(
            directed.get(&(b, a)),
            Some(&1),
            "edge {a}-{b} has one triangle"
        );
    }
    // Vertex links: for triangle (v, a, b) the link of v has the arc a -> b.
    let mut link: Vec<Vec<(u32, u32)>> = vec![Vec::new(); mesh.vertices.len()];
    for t in &mesh.triangles {
        for r in 0..3 {
            link[t[r] as usize].push((t[(r + 1) % 3], t[(r + 2) % 3]));
        }
    }
    for (v, arcs) in link.iter().enumerate() {
        assert!(arcs.len() >= 3, "vertex {v} in {} triangles", arcs.len());
        let next: HashMap<u32, u32> = arcs.iter().copied().collect();
        assert_eq!(next.len(), arcs.len(), "vertex {v}: link is not a cycle");
        let (start, mut x, mut steps) = (arcs[0].0, arcs[0].1, 1);
        while x != start {
            x = next[&x];
            steps += 1;
            assert!(steps <= arcs.len(), "vertex {v}: link does not close");
        }
        assert_eq!(steps, arcs.len(), "vertex {v}: link has several cycles");
    }
    let edges = directed.len() as i64 / 2;
    mesh.vertices.len() as i64 - edges + mesh.triangles.len() as i64
}

/// The fraction of triangles whose winding normal points along `grad` at their centroid.
fn outward_fraction(mesh: &Mesh, f: impl Fn([f32; 3]) -> f32) -> f32 {
    let h = 1e-3;
    let good = mesh
        .triangles
        .iter()
        .filter(|t| {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
            let n = cross(sub(b, a), sub(c, a));
            let m: [f32; 3] = std::array::from_fn(|x| (a[x] + b[x] + c[x]) / 3.0);
            let g: [f32; 3] = std::array::from_fn(|x| {
                let (mut p, mut q) = (m, m);
                p[x] += h;
                q[x] -= h;
                f(p) - f(q)
            });
            n[0] * g[0] + n[1] * g[1] + n[2] * g[2] > 0.0
        })
        .count();
    good as f32 / mesh.triangles.len() as f32
}

/// Triangles that marching the Kuhn tetrahedra (six per cube around the main diagonal) would
/// emit on the same lattice: one per tetrahedron split 1:3, two per tetrahedron split 2:2.
fn tetrahedra_triangle_count(values: &[f32], dims: [usize; 3]) -> usize {
    const TETS: [[usize; 4]; 6] = [
        [0, 1, 3, 7],
        [0, 1, 5, 7],
        [0, 2, 3, 7],
        [0, 2, 6, 7],
        [0, 4, 5, 7],
        [0, 4, 6, 7],
    ];
    let [nx, ny, nz] = dims;
    let mut n = 0;
    for k in 0..nz - 1 {
        for j in 0..ny - 1 {
            for i in 0..nx - 1 {
                let v = |c: usize| {
                    values[((k + (c >> 2)) * ny + j + ((c >> 1) & 1)) * nx + i + (c & 1)]
                };
                for t in TETS {
                    n += match t.iter().filter(|&&c| v(c) < 0.0).count() {
                        1 | 3 => 1,
                        2 => 2,
                        _ => 0,
                    };
                }
            }
        }
    }
    n
}

#[test]
fn sphere_is_a_closed_outward_sphere_with_a_third_of_the_tetrahedra_triangles() {
    let voxel = 0.04;
    let (mesh, values, dims) = march_fn([-0.6; 3], [0.6; 3], voxel, sphere);
    assert!(
        mesh.triangles.len() > 1000,
        "{} triangles",
        mesh.triangles.len()
    );
    assert!(mesh.colours.is_empty());
    assert_eq!(assert_closed_oriented_manifold(&mesh), 2);
    let worst = mesh
        .vertices
        .iter()
        .map(|&v| sphere(v).abs())
        .fold(0.0, f32::max);
    assert!(worst < 0.02 * voxel, "vertex {worst} m off the sphere");
    let out = outward_fraction(&mesh, sphere);
    assert!(out > 0.99, "{out} of the normals point outward");
    let tets = tetrahedra_triangle_count(&values, dims);
    let ratio = mesh.triangles.len() as f32 / tets as f32;
    eprintln!(
        "sphere r {SPHERE_R} m, voxel {voxel} m: {} triangles by marching cubes, {tets} by \
         marching tetrahedra (ratio {ratio:.3}), worst vertex {worst:.2e} m off",
        mesh.triangles.len()
    );
    // A cube crossed by a smooth surface gives about 2 triangles, its six tetrahedra about 6.
    assert!((0.25..0.45).contains(&ratio), "ratio {ratio}");
}

#[test]
fn torus_is_a_closed_outward_torus() {
    let voxel = 0.03;
    let (mesh, _, _) = march_fn([-0.62, -0.62, -0.3], [0.62, 0.62, 0.3], voxel, torus);
    assert!(
        mesh.triangles.len() > 1000,
        "{} triangles",
        mesh.triangles.len()
    );
    assert_eq!(assert_closed_oriented_manifold(&mesh), 0);
    let worst = mesh
        .vertices
        .iter()
        .map(|&v| torus(v).abs())
        .fold(0.0, f32::max);
    assert!(worst < 0.05 * voxel, "vertex {worst} m off the torus");
    let out = outward_fraction(&mesh, torus);
    assert!(out > 0.99, "{out} of the normals point outward");
}

/// Random values exercise every case and every choice on ambiguous faces, including the loops
/// that need an extra vertex; positive values on the lattice border close the surface.
#[test]
fn random_lattices_give_closed_oriented_manifolds() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut extras = 0;
    for trial in 0..4 {
        let dims = [9 + trial, 8, 7 + trial];
        let mut values = Vec::new();
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let border = [i, j, k]
                        .iter()
                        .zip(dims)
                        .any(|(&x, n)| x == 0 || x == n - 1);
                    // Some exact zeros (outside, with the vertex on the corner).
                    let v = match rng.gen_range(0..10) {
                        0 => 0.0,
                        _ => rng.gen_range(-1.0f32..1.0),
                    };
                    values.push(if border { v.abs() + 0.1 } else { v });
                }
            }
        }
        let lattice = Lattice {
            origin: [0.0; 3],
            voxel: 0.1,
            max: [10.0; 3],
            dims,
            values: &values,
        };
        let mesh = march(&lattice).unwrap();
        let chi = assert_closed_oriented_manifold(&mesh);
        assert_eq!(chi % 2, 0, "trial {trial}: Euler characteristic {chi}");
        // Every lattice edge with a sign change has one vertex; the rest are extra vertices.
        let [nx, ny, nz] = dims;
        let mut crossings = 0;
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let n = (k * ny + j) * nx + i;
                    for (step, ok) in [(1, i + 1 < nx), (nx, j + 1 < ny), (nx * ny, k + 1 < nz)] {
                        crossings +=
                            usize::from(ok && (values[n] < 0.0) != (values[n + step] < 0.0));
                    }
                }
            }
        }
        assert!(mesh.vertices.len() >= crossings);
        extras += mesh.vertices.len() - crossings;
    }
    assert!(extras > 0, "no loop needed an extra vertex");
}

#[test]
fn bad_lattices_are_refused() {
    let values = vec![1.0f32; 27];
    let ok = Lattice {
        origin: [0.0; 3],
        voxel: 0.5,
        max: [1.0; 3],
        dims: [3, 3, 3],
        values: &values,
    };
    assert!(march(&ok).unwrap().triangles.is_empty());
    let short = Lattice {
        values: &values[..26],
        ..ok
    };
    let e = march(&short).unwrap_err();
    assert!(matches!(e, MeshError::BadResolution(_)), "{e}");
    assert!(e.to_string().contains("26 SDF values"), "{e}");
    let bad_voxel = Lattice {
        voxel: f32::NAN,
        ..ok
    };
    assert!(matches!(
        march(&bad_voxel),
        Err(MeshError::BadResolution(_))
    ));
    let inverted = Lattice {
        max: [1.0, -1.0, 1.0],
        ..ok
    };
    assert!(matches!(march(&inverted), Err(MeshError::BadResolution(_))));
    let mut nan = values.clone();
    nan[1 + 3 * 2] = f32::NAN;
    let e = march(&Lattice { values: &nan, ..ok }).unwrap_err();
    assert!(e.to_string().contains("[0.5, 1.0, 0.0]"), "{e}");
    assert!(e.to_string().contains("not finite"), "{e}");
    // A flat lattice has no cubes.
    let flat = Lattice {
        dims: [27, 1, 1],
        ..ok
    };
    assert!(march(&flat).unwrap().vertices.is_empty());
}
