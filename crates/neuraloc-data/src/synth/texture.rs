//! Procedural, non-repeating surface textures for the synthetic room, so that a keypoint
//! detector finds many distinctive features: per surface a palette, multi-scale value noise,
//! a cellular pattern of discs, rings and squares, optional stripes and a gradient. Everything
//! is a pure function of (seed, surface, position on the surface): the colour of a world point
//! does not depend on the view (Lambertian shading with a fixed light).
//!
//! Written by hand because it is a few hashes and interpolations, and must be bit-identical for
//! a seed on every machine (no crate's noise gives that guarantee across versions).

use nalgebra::{Point3, Vector3};

use super::geometry::SurfaceId;

#[inline]
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A well-mixed hash of a lattice cell: one multiply-xorshift round per call, because the
/// noise evaluates it dozens of times per colour sample.
#[inline]
fn hash3(seed: u64, a: i64, b: i64, c: u64) -> u64 {
    mix64(
        seed.wrapping_mul(0x9e37_79b9_7f4a_7c15)
            ^ (a as u64).wrapping_mul(0xd6e8_feb8_6659_fd93)
            ^ (b as u64).wrapping_mul(0xa076_1d64_78bd_642f)
            ^ c.wrapping_mul(0xe703_7ed1_a0b4_28db),
    )
}

#[inline]
fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Smooth lattice value noise in [0, 1].
fn value_noise(seed: u64, salt: u64, x: f64, y: f64) -> f64 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i64, yf as i64);
    let (tx, ty) = (fade(x - xf), fade(y - yf));
    let v = |dx: i64, dy: i64| unit(hash3(seed, ix + dx, iy + dy, salt));
    let a = v(0, 0) + (v(1, 0) - v(0, 0)) * tx;
    let b = v(0, 1) + (v(1, 1) - v(0, 1)) * tx;
    a + (b - a) * ty
}

/// Fractal sum of `octaves` value-noise layers, in [0, 1].
fn fbm(seed: u64, salt: u64, x: f64, y: f64, freq: f64, octaves: u32) -> f64 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, freq);
    for o in 0..octaves {
        sum += amp * value_noise(seed, salt.wrapping_add(o as u64 * 7919), x * f, y * f);
        norm += amp;
        amp *= 0.55;
        f *= 2.03;
    }
    sum / norm
}

fn hsv(h: f64, s: f64, v: f64) -> [f64; 3] {
    let h6 = (h.fract() + 1.0).fract() * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as u32 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

fn lerp3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [0, 1, 2].map(|i| a[i] + (b[i] - a[i]) * t)
}

#[inline]
fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// The per-surface look, drawn from the seed.
#[derive(Debug, Clone)]
pub struct Look {
    base: [f64; 3],
    second: [f64; 3],
    noise_freq: f64,
    cell: f64,
    /// (frequency, cos angle, sin angle, strength).
    stripes: Option<(f64, f64, f64, f64)>,
    gradient: (f64, f64),
}

fn look(seed: u64, surface: SurfaceId) -> Look {
    let seed = mix64(seed);
    let r = |k: u64| unit(hash3(seed, surface as i64, 0x51ab, k));
    let hue = r(0);
    Look {
        base: hsv(hue, 0.25 + 0.5 * r(1), 0.45 + 0.4 * r(2)),
        second: hsv(hue + 0.25 + 0.5 * r(3), 0.3 + 0.6 * r(4), 0.3 + 0.6 * r(5)),
        noise_freq: 1.5 + 2.5 * r(6),
        cell: 0.18 + 0.22 * r(7),
        stripes: (r(8) < 0.5).then(|| {
            let angle = std::f64::consts::PI * r(10);
            (
                5.0 + 10.0 * r(9),
                angle.cos(),
                angle.sin(),
                0.15 + 0.2 * r(11),
            )
        }),
        gradient: (r(12) - 0.5, r(13) - 0.5),
    }
}

/// Light direction (unit) for the Lambertian shading.
const LIGHT: [f64; 3] = [0.36, 0.48, 0.8];

/// The colour (0..1 per channel) of a point on `surface` with outward normal `normal`.
pub fn surface_colour(
    seed: u64,
    surface: SurfaceId,
    p: &Point3<f64>,
    normal: &Vector3<f64>,
) -> [f32; 3] {
    shade(seed, surface, &look(seed, surface), p, normal)
}

/// The looks of a scene's surfaces, drawn once: [`Textures::colour`] is what the renderer
/// calls per sample.
#[derive(Debug, Clone)]
pub struct Textures {
    seed: u64,
    /// Each surface's seed and look.
    looks: Vec<(u64, Look)>,
}

impl Textures {
    pub fn new(seed: u64, surfaces: usize) -> Self {
        Self::with_detail(seed, surfaces, surfaces, seed)
    }

    /// Surfaces `0..first_detail` drawn from `seed`, the rest from `detail_seed` (a room with
    /// another room's walls but furniture of its own).
    pub fn with_detail(seed: u64, surfaces: usize, first_detail: usize, detail_seed: u64) -> Self {
        let looks = (0..surfaces as SurfaceId)
            .map(|s| {
                let seed = if (s as usize) < first_detail {
                    seed
                } else {
                    detail_seed
                };
                (seed, look(seed, s))
            })
            .collect();
        Self { seed, looks }
    }

    /// Same value as [`surface_colour`] (with the surface's own seed).
    #[inline]
    pub fn colour(&self, surface: SurfaceId, p: &Point3<f64>, normal: &Vector3<f64>) -> [f32; 3] {
        match self.looks.get(surface as usize) {
            Some((seed, lk)) => shade(*seed, surface, lk, p, normal),
            None => surface_colour(self.seed, surface, p, normal),
        }
    }
}

/// A seed derived from `seed` and `salt` (independent of it for any salt but 0).
pub fn derived_seed(seed: u64, salt: u64) -> u64 {
    mix64(seed ^ salt.wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

fn shade(
    seed: u64,
    surface: SurfaceId,
    lk: &Look,
    p: &Point3<f64>,
    normal: &Vector3<f64>,
) -> [f32; 3] {
    let axis = normal.iamax();
    let (u, v) = match axis {
        0 => (p.y, p.z),
        1 => (p.x, p.z),
        _ => (p.x, p.y),
    };
    let salt = surface as u64 * 131;
    let n1 = fbm(seed, salt, u, v, lk.noise_freq, 4);
    let n2 = fbm(seed, salt + 17, u + 3.1, v - 1.7, lk.noise_freq * 2.3, 3);
    let mut c = lerp3(lk.base, lk.second, smoothstep(0.3, 0.7, n1));
    let detail = 0.7 + 0.6 * n2;
    c = c.map(|x| x * detail);
    // Gradient across the surface.
    let g = 1.0 + 0.25 * (lk.gradient.0 * u + lk.gradient.1 * v).tanh();
    c = c.map(|x| x * g);
    if let Some((freq, cos, sin, depth)) = lk.stripes {
        let s = u * cos + v * sin + 0.08 * n1;
        let band = smoothstep(-0.2, 0.2, (s * freq * std::f64::consts::TAU).sin());
        c = c.map(|x| x * (1.0 - depth * band));
    }
    // Cellular blobs: discs, rings and squares of random colours, at most one per cell.
    let (cu, cv) = ((u / lk.cell).floor() as i64, (v / lk.cell).floor() as i64);
    for dy in -1..=1 {
        for dx in -1..=1 {
            let (gx, gy) = (cu + dx, cv + dy);
            let h = hash3(seed, gx, gy, salt + 0x0b10);
            if unit(h) > 0.65 {
                continue;
            }
            // Eight 16-bit random fractions from two hashes.
            let h2 = mix64(h);
            let r = |k: u64| {
                let word = if k < 4 { h } else { h2 };
                ((word >> (16 * (k % 4))) & 0xffff) as f64 / 65536.0
            };
            let centre = ((gx as f64 + r(1)) * lk.cell, (gy as f64 + r(2)) * lk.cell);
            let radius = lk.cell * (0.15 + 0.3 * r(3));
            let (du, dv) = (u - centre.0, v - centre.1);
            let shape = (r(4) * 3.0) as u32;
            let dist = match shape {
                0 => (du * du + dv * dv).sqrt() - radius,
                1 => ((du * du + dv * dv).sqrt() - radius).abs() - 0.3 * radius,
                _ => du.abs().max(dv.abs()) - radius,
            };
            let w = 1.0 - smoothstep(-0.004, 0.004, dist);
            if w > 0.0 {
                let blob = hsv(r(5), 0.4 + 0.6 * r(6), 0.15 + 0.85 * r(7));
                c = lerp3(c, blob, w);
            }
        }
    }
    let n_dot_l = (normal.x * LIGHT[0] + normal.y * LIGHT[1] + normal.z * LIGHT[2]).abs();
    let shade = 0.55 + 0.45 * n_dot_l;
    c.map(|x| (x * shade).clamp(0.0, 1.0) as f32)
}
