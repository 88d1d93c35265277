//! The light of one frame: ceiling lights (dimmed, partly off, a lamp out)
//! and daylight through the site's windows (sun direction and colour by the
//! time of day, blinds up or down). [`Lighting::reference`] is the light of
//! the reference day, shaded exactly as before the day model existed.
//!
//! Map frame throughout: x/y metres on the floor plan, z metres up.

use std::sync::Arc;

/// One window as the light model sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowLight {
    /// Centre of the glass, map frame, metres.
    pub centre: [f32; 3],
    /// Unit normal pointing into the room (xy).
    pub normal: [f32; 2],
    /// Half the width and the glass's bottom and top, metres.
    pub half_width: f32,
    pub z: [f32; 2],
    /// Blinds up: the sky shows and daylight comes in.
    pub open: bool,
}

impl WindowLight {
    fn area(&self) -> f32 {
        2.0 * self.half_width * (self.z[1] - self.z[0])
    }
}

/// The light of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Lighting {
    /// Power of the ceiling lights against the reference day (1.0).
    pub lamp_gain: f32,
    /// Each ceiling light is out with this probability, decided by a hash of
    /// its grid index and `lamp_seed` (so the same lamps stay out all day).
    pub lamp_out: f32,
    pub lamp_seed: u32,
    /// Ceiling lights with `a x + b y > c` (their centre, map metres) are
    /// switched off: part of the room left dark.
    pub zone_off: Option<[f32; 3]>,
    /// Unit vector towards the sun, map frame.
    pub sun_dir: [f32; 3],
    /// Direct sunlight through an open window (linear RGB; zero at night).
    pub sun_rgb: [f32; 3],
    /// Radiance of the sky seen through an open window.
    pub sky_rgb: [f32; 3],
    /// The site's windows (index = the window material's seed).
    pub windows: Arc<[WindowLight]>,
    reference: bool,
}

impl Default for Lighting {
    fn default() -> Self {
        Self::reference()
    }
}

impl Lighting {
    /// The reference day's light: every ceiling light at full power, no daylight.
    pub fn reference() -> Self {
        Self {
            lamp_gain: 1.0,
            lamp_out: 0.0,
            lamp_seed: 0,
            zone_off: None,
            sun_dir: [0.0, 0.0, 1.0],
            sun_rgb: [0.0; 3],
            sky_rgb: [0.0; 3],
            windows: Arc::from(Vec::new()),
            reference: true,
        }
    }

    /// A light other than the reference (the fields say which).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        lamp_gain: f32,
        lamp_out: f32,
        lamp_seed: u32,
        zone_off: Option<[f32; 3]>,
        sun_dir: [f32; 3],
        sun_rgb: [f32; 3],
        sky_rgb: [f32; 3],
        windows: Arc<[WindowLight]>,
    ) -> Self {
        Self {
            lamp_gain,
            lamp_out,
            lamp_seed,
            zone_off,
            sun_dir,
            sun_rgb,
            sky_rgb,
            windows,
            reference: false,
        }
    }

    pub fn is_reference(&self) -> bool {
        self.reference
    }

    /// Power (0 = off, 1 = reference) of the ceiling light with grid index
    /// `(ix, iy)` centred at `(x, y)`.
    #[inline]
    pub fn lamp_power(&self, ix: i32, iy: i32, x: f32, y: f32) -> f32 {
        if self.reference {
            return 1.0;
        }
        if let Some([a, b, c]) = self.zone_off {
            if a * x + b * y > c {
                return 0.0;
            }
        }
        if self.lamp_out > 0.0 && super::texture::hash01(ix, iy, self.lamp_seed) < self.lamp_out {
            return 0.0;
        }
        self.lamp_gain
    }

    /// Daylight (RGB irradiance factor) at point `p` with unit normal `n`:
    /// the sky through every open window as an area light, and the sun where
    /// the ray from `p` towards it passes through a window (no other shadows).
    #[inline]
    pub fn daylight(&self, p: [f32; 3], n: [f32; 3]) -> [f32; 3] {
        let mut out = [0.0f32; 3];
        let sun_on = self.sun_rgb.iter().any(|&c| c > 0.0);
        let s = self.sun_dir;
        let sn = n[0] * s[0] + n[1] * s[1] + n[2] * s[2];
        for w in self.windows.iter().filter(|w| w.open) {
            let v = [w.centre[0] - p[0], w.centre[1] - p[1], w.centre[2] - p[2]];
            let d2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
            if d2 > 144.0 {
                continue;
            }
            let dist = d2.sqrt().max(1e-3);
            let cos_s = (n[0] * v[0] + n[1] * v[1] + n[2] * v[2]) / dist;
            let cos_w = -(w.normal[0] * v[0] + w.normal[1] * v[1]) / dist;
            if cos_s > 0.0 && cos_w > 0.0 {
                let a = w.area();
                let e = 1.6 * a * cos_s * cos_w / (std::f32::consts::PI * d2 + a);
                for (o, c) in out.iter_mut().zip(self.sky_rgb) {
                    *o += c * e;
                }
            }
            if sun_on && sn > 0.0 {
                let ds = w.normal[0] * s[0] + w.normal[1] * s[1];
                if ds < -1e-3 {
                    let off =
                        w.normal[0] * (p[0] - w.centre[0]) + w.normal[1] * (p[1] - w.centre[1]);
                    let t = -off / ds;
                    if t > 0.0 {
                        let q = [p[0] + t * s[0], p[1] + t * s[1], p[2] + t * s[2]];
                        let along = -w.normal[1] * (q[0] - w.centre[0])
                            + w.normal[0] * (q[1] - w.centre[1]);
                        if along.abs() <= w.half_width && q[2] >= w.z[0] && q[2] <= w.z[1] {
                            for (o, c) in out.iter_mut().zip(self.sun_rgb) {
                                *o += c * sn;
                            }
                        }
                    }
                }
            }
        }
        out
    }
}
