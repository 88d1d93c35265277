//! The robot's lower camera: a pinhole model mounted low on the robot and
//! pitched upwards (as on the paper's serving robot), rendered by ray casting
//! with simple Lambert shading from ceiling lights.

use super::light::Lighting;
use super::people::Person;
use super::texture::surface;
use super::world::{intersect_prism, Hit, Prism, Texture, World};
use crate::sensor::Pose2;
use image::RgbImage;
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics (pixels) and the mount on the robot.
///
/// Extrinsics: the optical centre sits `mount_x` metres ahead of the LiDAR
/// centre (robot frame origin), `mount_y` to the left and `mount_z` above the
/// floor; the optical axis points along the robot's x axis pitched **up** by
/// `pitch_deg` degrees; no roll. Image x runs to the robot's right, image y down.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub mount_x: f32,
    pub mount_y: f32,
    pub mount_z: f32,
    pub pitch_deg: f32,
}

impl Default for CameraSpec {
    /// 420 x 240 with a 69 degree horizontal field of view (the RealSense
    /// D435 colour camera), 0.35 m above the floor, pitched up 15 degrees.
    fn default() -> Self {
        Self {
            width: 420,
            height: 240,
            fx: 303.0,
            fy: 303.0,
            cx: 209.5,
            cy: 119.5,
            mount_x: 0.12,
            mount_y: 0.0,
            mount_z: 0.35,
            pitch_deg: 15.0,
        }
    }
}

impl CameraSpec {
    /// The same camera at another resolution (intrinsics scaled), for tests.
    pub fn scaled(&self, width: u32, height: u32) -> Self {
        let sx = width as f32 / self.width as f32;
        let sy = height as f32 / self.height as f32;
        Self {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
            ..self.clone()
        }
    }
}

/// Image degradations applied after rendering.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraNoise {
    /// Standard deviation of per-pixel gaussian noise, in 8-bit levels.
    pub pixel_std: f32,
    /// Exposure gain drawn uniformly from `[1 - e, 1 + e]` per frame.
    pub exposure_jitter: f32,
    /// Probability that a frame is blurred (3x3 binomial, motion/focus blur).
    pub blur_prob: f32,
}

impl Default for CameraNoise {
    fn default() -> Self {
        Self {
            pixel_std: 2.5,
            exposure_jitter: 0.15,
            blur_prob: 0.25,
        }
    }
}

impl CameraNoise {
    pub fn none() -> Self {
        Self {
            pixel_std: 0.0,
            exposure_jitter: 0.0,
            blur_prob: 0.0,
        }
    }
}

/// A camera with its per-pixel ray directions precomputed in the robot frame.
#[derive(Debug, Clone)]
pub struct Camera {
    pub spec: CameraSpec,
    /// Robot-frame ray direction per pixel, row-major, `(x, y, z)`.
    dirs: Vec<[f32; 3]>,
    vignette: Vec<f32>,
}

impl Camera {
    pub fn new(spec: CameraSpec) -> Self {
        let pitch = spec.pitch_deg.to_radians();
        let (sp, cp) = pitch.sin_cos();
        // Camera axes in the robot frame: forward f, right r, image-down dn.
        let f = nalgebra::Vector3::new(cp, 0.0, sp);
        let r = nalgebra::Vector3::new(0.0, -1.0, 0.0);
        let dn = nalgebra::Vector3::new(sp, 0.0, -cp);
        let mut dirs = Vec::with_capacity((spec.width * spec.height) as usize);
        let mut vignette = Vec::with_capacity(dirs.capacity());
        let diag2 = (spec.cx * spec.cx + spec.cy * spec.cy).max(1.0);
        for y in 0..spec.height {
            for x in 0..spec.width {
                let xc = (x as f32 - spec.cx) / spec.fx;
                let yc = (y as f32 - spec.cy) / spec.fy;
                let d = (f + r * xc + dn * yc).normalize();
                dirs.push([d.x, d.y, d.z]);
                let (px, py) = (x as f32 - spec.cx, y as f32 - spec.cy);
                vignette.push(1.0 - 0.22 * (px * px + py * py) / diag2);
            }
        }
        Self {
            spec,
            dirs,
            vignette,
        }
    }

    /// Optical centre in the map frame, metres.
    pub fn origin(&self, pose: &Pose2) -> [f32; 3] {
        let (x, y) = pose.transform_point(self.spec.mount_x as f64, self.spec.mount_y as f64);
        [x as f32, y as f32, self.spec.mount_z]
    }

    /// Renders the view from `pose` with the given people in the reference
    /// light, then applies `noise` with `rng` (pass `None` for a clean,
    /// deterministic image).
    pub fn render<R: Rng>(
        &self,
        world: &World,
        pose: &Pose2,
        people: &[Person],
        noise: Option<(&CameraNoise, &mut R)>,
    ) -> RgbImage {
        self.render_lit(world, pose, people, &Lighting::reference(), noise)
    }

    /// [`Camera::render`] in the given light.
    pub fn render_lit<R: Rng>(
        &self,
        world: &World,
        pose: &Pose2,
        people: &[Person],
        light: &Lighting,
        noise: Option<(&CameraNoise, &mut R)>,
    ) -> RgbImage {
        let o = self.origin(pose);
        let (s, c) = (pose.theta as f32).sin_cos();
        // People near enough to matter, as prisms.
        let mut person_prisms: Vec<(Prism, [f32; 3])> = Vec::new();
        for p in people {
            let (dx, dy) = (p.x - o[0], p.y - o[1]);
            if dx * dx + dy * dy < 30.0 * 30.0 {
                for part in p.prisms() {
                    let bb = part.shape.aabb();
                    person_prisms.push((
                        part,
                        [
                            (bb[0] + bb[2]) / 2.0,
                            (bb[1] + bb[3]) / 2.0,
                            (bb[2] - bb[0]) / 2.0,
                        ],
                    ));
                }
            }
        }
        let (w, h) = (self.spec.width as usize, self.spec.height as usize);
        let mut buf = vec![0f32; w * h * 3];
        buf.par_chunks_mut(w * 3)
            .enumerate()
            .for_each(|(row, out)| {
                for col in 0..w {
                    let i = row * w + col;
                    let dr = self.dirs[i];
                    let d = [c * dr[0] - s * dr[1], s * dr[0] + c * dr[1], dr[2]];
                    let mut hit = world.trace(o, d);
                    for (pp, bc) in &person_prisms {
                        // Cheap bounding-circle rejection before the exact test.
                        let (px, py) = (bc[0] - o[0], bc[1] - o[1]);
                        let along = px * d[0] + py * d[1];
                        if along < 0.0 {
                            continue;
                        }
                        let hd2 = d[0] * d[0] + d[1] * d[1];
                        let perp2 = px * px + py * py - along * along / hd2.max(1e-9);
                        if perp2 > bc[2] * bc[2] + 1e-4 {
                            continue;
                        }
                        if let Some(ph) = intersect_prism(pp, o, d) {
                            if ph.t < hit.t {
                                hit = ph;
                            }
                        }
                    }
                    let rgb = if light.is_reference() {
                        shade(world, &hit, o, d)
                    } else {
                        shade_lit(world, &hit, o, d, light)
                    };
                    let v = self.vignette[i];
                    out[col * 3] = rgb[0] * v;
                    out[col * 3 + 1] = rgb[1] * v;
                    out[col * 3 + 2] = rgb[2] * v;
                }
            });
        if let Some((cfg, rng)) = noise {
            apply_noise(&mut buf, w, h, cfg, rng);
        }
        let bytes: Vec<u8> = buf
            .iter()
            .map(|&v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
            .collect();
        RgbImage::from_raw(w as u32, h as u32, bytes)
            .unwrap_or_else(|| RgbImage::new(w as u32, h as u32))
    }
}

/// Shades a hit: ambient + a fixed fill direction + the four nearest ceiling
/// lights (cosine and inverse-square falloff), with mild distance haze.
#[inline]
pub fn shade(world: &World, hit: &Hit, o: [f32; 3], d: [f32; 3]) -> [f32; 3] {
    let p = [
        o[0] + d[0] * hit.t,
        o[1] + d[1] * hit.t,
        o[2] + d[2] * hit.t,
    ];
    let surf = surface(
        &hit.material,
        hit.u,
        hit.v,
        world.light_spacing,
        world.light_offset,
    );
    if surf.emissive {
        return surf.albedo;
    }
    let mut n = hit.normal;
    if n[0] * d[0] + n[1] * d[1] + n[2] * d[2] > 0.0 {
        n = [-n[0], -n[1], -n[2]];
    }
    let fill = [0.38f32, 0.62, 0.68];
    // Ambient, a fill direction and light bounced up from the floor.
    let mut light = 0.34
        + 0.22 * (n[0] * fill[0] + n[1] * fill[1] + n[2] * fill[2]).max(0.0)
        + 0.3 * (-n[2]).max(0.0);
    let [sx, sy] = world.light_spacing;
    let [ox, oy] = world.light_offset;
    let bx = ((p[0] - ox) / sx).floor();
    let by = ((p[1] - oy) / sy).floor();
    let lz = world.ceiling_height - 0.02;
    for (ix, iy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
        let lx = ox + (bx + ix) * sx;
        let ly = oy + (by + iy) * sy;
        let l = [lx - p[0], ly - p[1], lz - p[2]];
        let d2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2];
        let inv = 1.0 / d2.sqrt().max(1e-3);
        let cos = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]) * inv;
        if cos > 0.0 {
            light += 1.5 * cos / (1.0 + 0.45 * d2);
        }
    }
    let dist = hit.t * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let haze = 1.0 / (1.0 + 0.015 * dist);
    let k = light * haze;
    [surf.albedo[0] * k, surf.albedo[1] * k, surf.albedo[2] * k]
}

/// [`shade`] in a day's light: ceiling lights with their own power (dimmed,
/// off), the ambient terms scaled with the lights' mean power, daylight
/// through the open windows, and the windows' glass showing the sky.
#[inline]
pub fn shade_lit(world: &World, hit: &Hit, o: [f32; 3], d: [f32; 3], light: &Lighting) -> [f32; 3] {
    let p = [
        o[0] + d[0] * hit.t,
        o[1] + d[1] * hit.t,
        o[2] + d[2] * hit.t,
    ];
    let dist = hit.t * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let haze = 1.0 / (1.0 + 0.015 * dist);
    let [sx, sy] = world.light_spacing;
    let [ox, oy] = world.light_offset;
    if hit.material.texture == Texture::Window {
        let open = light
            .windows
            .get(hit.material.seed as usize)
            .is_some_and(|w| w.open);
        if open {
            let k = haze;
            return [
                light.sky_rgb[0] * k,
                light.sky_rgb[1] * k,
                light.sky_rgb[2] * k,
            ];
        }
    }
    let surf = surface(
        &hit.material,
        hit.u,
        hit.v,
        world.light_spacing,
        world.light_offset,
    );
    if surf.emissive {
        if hit.material.texture == Texture::Ceiling {
            let ix = ((hit.u - ox) / sx).round();
            let iy = ((hit.v - oy) / sy).round();
            let pw = light.lamp_power(ix as i32, iy as i32, ox + ix * sx, oy + iy * sy);
            let k = 0.25 + 0.75 * pw.min(1.0);
            return [surf.albedo[0] * k, surf.albedo[1] * k, surf.albedo[2] * k];
        }
        return surf.albedo;
    }
    let mut n = hit.normal;
    if n[0] * d[0] + n[1] * d[1] + n[2] * d[2] > 0.0 {
        n = [-n[0], -n[1], -n[2]];
    }
    let fill = [0.38f32, 0.62, 0.68];
    let bx = ((p[0] - ox) / sx).floor();
    let by = ((p[1] - oy) / sy).floor();
    let lz = world.ceiling_height - 0.02;
    let mut lamps = 0.0f32;
    let mut power_sum = 0.0f32;
    for (ix, iy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
        let lx = ox + (bx + ix) * sx;
        let ly = oy + (by + iy) * sy;
        let pw = light.lamp_power((bx + ix) as i32, (by + iy) as i32, lx, ly);
        power_sum += pw;
        if pw <= 0.0 {
            continue;
        }
        let l = [lx - p[0], ly - p[1], lz - p[2]];
        let d2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2];
        let inv = 1.0 / d2.sqrt().max(1e-3);
        let cos = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]) * inv;
        if cos > 0.0 {
            lamps += pw * 1.5 * cos / (1.0 + 0.45 * d2);
        }
    }
    // The ambient, fill and bounce terms come from the lights too: they
    // follow the mean power of the four nearest, with a floor for the rest
    // of the room.
    let amb = 0.3 + 0.7 * (power_sum / 4.0);
    let base = amb
        * (0.34
            + 0.22 * (n[0] * fill[0] + n[1] * fill[1] + n[2] * fill[2]).max(0.0)
            + 0.3 * (-n[2]).max(0.0))
        + lamps;
    let day = light.daylight(p, n);
    [
        surf.albedo[0] * (base + day[0]) * haze,
        surf.albedo[1] * (base + day[1]) * haze,
        surf.albedo[2] * (base + day[2]) * haze,
    ]
}

fn apply_noise<R: Rng>(buf: &mut [f32], w: usize, h: usize, cfg: &CameraNoise, rng: &mut R) {
    if cfg.blur_prob > 0.0 && rng.random::<f32>() < cfg.blur_prob {
        blur3(buf, w, h);
    }
    let gain = if cfg.exposure_jitter > 0.0 {
        rng.random_range(1.0 - cfg.exposure_jitter..=1.0 + cfg.exposure_jitter)
    } else {
        1.0
    };
    let std = cfg.pixel_std / 255.0;
    if std > 0.0 {
        // Approximately gaussian noise (Irwin-Hall, 4 uniforms) from a fast
        // per-frame xorshift stream: cheap and deterministic.
        let mut state: u64 = rng.random::<u64>() | 1;
        let k = std * (3.0f32).sqrt() / 2.0 / 32768.0;
        for v in buf.iter_mut() {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let s4 = (state & 0xffff)
                + ((state >> 16) & 0xffff)
                + ((state >> 32) & 0xffff)
                + (state >> 48);
            *v = *v * gain + (s4 as f32 - 131070.0) * k;
        }
    } else {
        for v in buf.iter_mut() {
            *v *= gain;
        }
    }
}

/// Separable [1 2 1]/4 blur of an interleaved RGB float image, clamped edges.
fn blur3(buf: &mut [f32], w: usize, h: usize) {
    let src = buf.to_vec();
    let mut tmp = vec![0f32; src.len()];
    for y in 0..h {
        for x in 0..w {
            let xl = x.saturating_sub(1);
            let xr = (x + 1).min(w - 1);
            for ch in 0..3 {
                let at = |xx: usize| src[(y * w + xx) * 3 + ch];
                tmp[(y * w + x) * 3 + ch] = 0.25 * at(xl) + 0.5 * at(x) + 0.25 * at(xr);
            }
        }
    }
    for y in 0..h {
        let yu = y.saturating_sub(1);
        let yd = (y + 1).min(h - 1);
        for x in 0..w {
            for ch in 0..3 {
                let at = |yy: usize| tmp[(yy * w + x) * 3 + ch];
                buf[(y * w + x) * 3 + ch] = 0.25 * at(yu) + 0.5 * at(y) + 0.25 * at(yd);
            }
        }
    }
}
