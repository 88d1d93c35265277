//! Procedural textures: cheap hash-based value noise and pattern functions
//! evaluated per pixel from surface coordinates in metres.

use super::world::{Material, Texture};

#[inline]
fn hash2(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    h
}

/// Uniform value in [0, 1) for an integer lattice point.
#[inline]
pub fn hash01(x: i32, y: i32, seed: u32) -> f32 {
    (hash2(x, y, seed) >> 8) as f32 / (1u32 << 24) as f32
}

/// Bilinear value noise in [0, 1).
#[inline]
pub fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i32, fy as i32);
    let (tx, ty) = (x - fx, y - fy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hash01(ix, iy, seed);
    let b = hash01(ix + 1, iy, seed);
    let c = hash01(ix, iy + 1, seed);
    let d = hash01(ix + 1, iy + 1, seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

#[inline]
fn scale(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

const PALETTE: [[f32; 3]; 10] = [
    [0.85, 0.20, 0.18],
    [0.95, 0.75, 0.20],
    [0.20, 0.45, 0.80],
    [0.15, 0.60, 0.35],
    [0.90, 0.50, 0.15],
    [0.55, 0.25, 0.65],
    [0.95, 0.92, 0.85],
    [0.10, 0.10, 0.12],
    [0.30, 0.75, 0.80],
    [0.85, 0.40, 0.55],
];

/// The emitted light of a surface point, if it is a light source.
pub struct Surface {
    pub albedo: [f32; 3],
    /// Self-lit surfaces (ceiling light panels, backlit signs) skip shading.
    pub emissive: bool,
}

/// Albedo of a material at surface coordinates `(u, v)` metres. For vertical
/// sides `u` runs along the side and `v` up from the prism's bottom; for caps
/// and the floor/ceiling they are footprint or map coordinates.
#[inline]
pub fn surface(
    m: &Material,
    u: f32,
    v: f32,
    light_spacing: [f32; 2],
    light_offset: [f32; 2],
) -> Surface {
    let c = m.color;
    let albedo = match m.texture {
        Texture::Plain => c,
        Texture::Plaster => {
            if v < 0.1 {
                // Skirting board.
                [0.3, 0.25, 0.2]
            } else {
                scale(c, 0.92 + 0.08 * value_noise(u * 6.0, v * 6.0, m.seed))
            }
        }
        Texture::Wood => {
            let n = value_noise(u * 1.5, v * 18.0, m.seed ^ 0x55);
            let ring = ((v * 55.0 + n * 9.0).sin() * 0.5 + 0.5).powi(2);
            scale(c, 0.78 + 0.22 * ring)
        }
        Texture::Planks => {
            let w = 0.18;
            let row = (v / w).floor();
            let off = hash01(row as i32, 0, m.seed) * 2.0;
            let len = 1.2;
            let col = ((u + off) / len).floor();
            let fu = (u + off) / len - col;
            let fv = v / w - row;
            let k = 0.8 + 0.2 * hash01(col as i32, row as i32, m.seed ^ 7);
            let grain =
                0.9 + 0.1 * (fv * 31.0 + value_noise(u * 3.0, v * 30.0, m.seed) * 6.0).sin();
            if fv < 0.04 || fu < 0.01 {
                scale(c, 0.45)
            } else {
                scale(c, k * grain)
            }
        }
        Texture::Tiles => {
            let t = 0.5;
            let (tu, tv) = ((u / t).floor(), (v / t).floor());
            let (fu, fv) = (u / t - tu, v / t - tv);
            if fu < 0.03 || fv < 0.03 {
                [0.42, 0.42, 0.40]
            } else {
                let checker = ((tu as i32 + tv as i32) & 1) as f32;
                let k = 0.9 + 0.1 * hash01(tu as i32, tv as i32, m.seed);
                let stain = 0.94 + 0.06 * value_noise(u * 3.0, v * 3.0, m.seed ^ 3);
                scale(c, k * stain * (1.0 - 0.22 * checker))
            }
        }
        Texture::Fabric => {
            let w = ((u * 70.0).sin() * (v * 70.0).sin()) * 0.5 + 0.5;
            scale(c, 0.85 + 0.15 * w)
        }
        Texture::Metal => scale(c, 0.75 + 0.25 * (0.5 + 0.5 * (v * 4.0).sin())),
        Texture::Foliage => {
            let n = value_noise(u * 9.0, v * 9.0, m.seed);
            scale(c, 0.55 + 0.6 * n)
        }
        Texture::Door => {
            // Door slab: two recessed panels and a metal handle.
            let x = u.abs();
            let panel = x < 0.32 && ((0.25..0.95).contains(&v) || (1.1..1.9).contains(&v));
            let handle = (0.28..0.38).contains(&u) && (0.95..1.08).contains(&v);
            if handle {
                [0.8, 0.8, 0.78]
            } else if panel {
                scale(c, 0.78)
            } else {
                let n = value_noise(u * 1.5, v * 20.0, m.seed);
                scale(c, 0.9 + 0.1 * n)
            }
        }
        Texture::Poster => poster(m, u, v),
        // A blind; open windows are drawn by the day's light (`camera::shade`).
        Texture::Window => scale(c, 0.92 + 0.08 * value_noise(u * 30.0, v * 2.0, 5)),
        Texture::Sign => sign(m, u, v),
        Texture::Ceiling => {
            // Acoustic tiles with light panels on the light grid.
            let (sx, sy) = (light_spacing[0], light_spacing[1]);
            let lx = u - light_offset[0] - ((u - light_offset[0]) / sx).round() * sx;
            let ly = v - light_offset[1] - ((v - light_offset[1]) / sy).round() * sy;
            if lx.abs() < 0.3 && ly.abs() < 0.3 {
                return Surface {
                    albedo: [1.0, 0.98, 0.92],
                    emissive: true,
                };
            }
            let t = 0.6;
            let (fu, fv) = ((u / t).fract().abs(), (v / t).fract().abs());
            if fu < 0.02 || fv < 0.02 {
                scale(c, 0.7)
            } else {
                scale(c, 0.93 + 0.07 * value_noise(u * 12.0, v * 12.0, 11))
            }
        }
    };
    Surface {
        albedo,
        emissive: false,
    }
}

/// A poster: a coloured background, a big disc or band, a title block and
/// lines of "text", all placed by the material seed so posters differ.
fn poster(m: &Material, u: f32, v: f32) -> [f32; 3] {
    let s = m.seed;
    let r = |k: i32| hash01(k, 17, s);
    let bg = PALETTE[(r(0) * 10.0) as usize % 10];
    let fg = PALETTE[(r(1) * 10.0) as usize % 10];
    let fg2 = PALETTE[(r(2) * 10.0) as usize % 10];
    // `u` spans about [-w/2, w/2], `v` [0, h].
    let border = 0.025;
    let half_w = 0.2 + 0.4 * r(9);
    if v < border || v > 0.9 - border || u.abs() > half_w + 0.25 {
        return [0.12, 0.1, 0.08];
    }
    let (cx, cy, cr) = (-0.15 + 0.3 * r(3), 0.5 + 0.2 * r(4), 0.12 + 0.12 * r(5));
    let (du, dv) = (u - cx, v - cy);
    if du * du + dv * dv < cr * cr {
        return fg;
    }
    if r(6) > 0.5 && (v - (0.25 + 0.1 * r(7))).abs() < 0.04 {
        return fg2;
    }
    if v < 0.2 && v > 0.06 {
        let line = ((v - 0.06) / 0.035).floor() as i32;
        let f = ((v - 0.06) / 0.035).fract();
        let len = 0.1 + 0.25 * hash01(line, 3, s);
        if f < 0.55 && u > -0.3 && u < -0.3 + len * 2.0 {
            return [0.95, 0.95, 0.92];
        }
    }
    bg
}

/// A sign plate with bars of "lettering" and a pictogram.
fn sign(m: &Material, u: f32, v: f32) -> [f32; 3] {
    let s = m.seed;
    let plate = PALETTE[(hash01(0, 5, s) * 10.0) as usize % 10];
    let ink = if plate[0] + plate[1] + plate[2] > 1.8 {
        [0.08, 0.08, 0.1]
    } else {
        [0.97, 0.97, 0.95]
    };
    if !(0.02..=0.28).contains(&v) {
        return scale(plate, 0.6);
    }
    // Pictogram square on the left, letters as blocks on the right.
    let cell = (u / 0.07).floor() as i32;
    if (-0.35..-0.2).contains(&u) && (0.07..0.23).contains(&v) {
        return ink;
    }
    if u > -0.15 && (0.1..0.2).contains(&v) && hash01(cell, 9, s) > 0.35 {
        let f = (u / 0.07).fract().abs();
        if f > 0.15 {
            return ink;
        }
    }
    plate
}
