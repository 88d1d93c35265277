//! The 3D world: vertical prisms (2D floor-plan shapes extruded between two
//! heights) with procedural materials, a coarse 2D grid for ray casting, and
//! the floor and ceiling planes.
//!
//! Everything here is in the site's map frame: x/y metres on the floor plan,
//! z metres up from the floor. Hot loops use plain `f32` arithmetic; the
//! furniture placement in [`super::site`] uses nalgebra isometries.

use serde::{Deserialize, Serialize};

/// Procedural texture families. Each one maps surface coordinates `(u, v)`
/// (metres along the surface) to an albedo; see [`Material::albedo`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Texture {
    #[default]
    Plain,
    Plaster,
    Wood,
    Tiles,
    Planks,
    Fabric,
    Metal,
    Poster,
    Sign,
    Door,
    Foliage,
    Ceiling,
    /// A window: glass showing the sky when the day's light has its blinds
    /// up, else a blind in the material's colour.
    Window,
}

/// A surface material: texture family, base colour (linear-ish RGB in [0, 1])
/// and a seed that makes posters and signs differ from one another.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Material {
    #[serde(default)]
    pub texture: Texture,
    pub color: [f32; 3],
    #[serde(default)]
    pub seed: u32,
}

impl Material {
    pub const fn new(texture: Texture, color: [f32; 3]) -> Self {
        Self {
            texture,
            color,
            seed: 0,
        }
    }

    pub const fn seeded(texture: Texture, color: [f32; 3], seed: u32) -> Self {
        Self {
            texture,
            color,
            seed,
        }
    }
}

/// A 2D footprint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Rectangle centred at `(cx, cy)` with half sizes `(hx, hy)` along its own
    /// axes, rotated by `yaw` (stored as cos/sin).
    Rect {
        cx: f32,
        cy: f32,
        hx: f32,
        hy: f32,
        cos: f32,
        sin: f32,
    },
    /// Circle centred at `(cx, cy)` with radius `r`.
    Circle { cx: f32, cy: f32, r: f32 },
}

impl Shape {
    pub fn rect(cx: f64, cy: f64, w: f64, d: f64, yaw: f64) -> Self {
        let (s, c) = yaw.sin_cos();
        Shape::Rect {
            cx: cx as f32,
            cy: cy as f32,
            hx: (w / 2.0) as f32,
            hy: (d / 2.0) as f32,
            cos: c as f32,
            sin: s as f32,
        }
    }

    pub fn circle(cx: f64, cy: f64, r: f64) -> Self {
        Shape::Circle {
            cx: cx as f32,
            cy: cy as f32,
            r: r as f32,
        }
    }

    /// Axis-aligned bounding box `(xmin, ymin, xmax, ymax)`.
    pub fn aabb(&self) -> [f32; 4] {
        match *self {
            Shape::Rect {
                cx,
                cy,
                hx,
                hy,
                cos,
                sin,
            } => {
                let ex = hx * cos.abs() + hy * sin.abs();
                let ey = hx * sin.abs() + hy * cos.abs();
                [cx - ex, cy - ey, cx + ex, cy + ey]
            }
            Shape::Circle { cx, cy, r } => [cx - r, cy - r, cx + r, cy + r],
        }
    }

    /// Whether the point lies inside the footprint grown by `margin` metres
    /// (rectangles grow as rounded rectangles).
    pub fn contains(&self, x: f32, y: f32, margin: f32) -> bool {
        match *self {
            Shape::Rect {
                cx,
                cy,
                hx,
                hy,
                cos,
                sin,
            } => {
                let (px, py) = (x - cx, y - cy);
                let lx = (cos * px + sin * py).abs() - hx;
                let ly = (-sin * px + cos * py).abs() - hy;
                let (ox, oy) = (lx.max(0.0), ly.max(0.0));
                (ox * ox + oy * oy).sqrt() <= margin && lx.max(ly) <= margin
            }
            Shape::Circle { cx, cy, r } => {
                let (px, py) = (x - cx, y - cy);
                (px * px + py * py).sqrt() <= r + margin
            }
        }
    }

    /// 2D ray intersection: the parameter interval `[t_in, t_out]` where the
    /// ray `o + t d` is inside, the outward 2D normal at entry and the surface
    /// coordinate `u` along the entered face. `None` when missed.
    #[inline]
    pub fn intersect(&self, ox: f32, oy: f32, dx: f32, dy: f32) -> Option<ShapeHit> {
        match *self {
            Shape::Rect {
                cx,
                cy,
                hx,
                hy,
                cos,
                sin,
            } => {
                let (px, py) = (ox - cx, oy - cy);
                let lx = cos * px + sin * py;
                let ly = -sin * px + cos * py;
                let ldx = cos * dx + sin * dy;
                let ldy = -sin * dx + cos * dy;
                let (txn, txf) = slab(lx, ldx, hx)?;
                let (tyn, tyf) = slab(ly, ldy, hy)?;
                let t_in = txn.max(tyn);
                let t_out = txf.min(tyf);
                if t_out < t_in || t_out < 0.0 {
                    return None;
                }
                // Entry face: the slab that was entered last.
                let (nlx, nly, u) = if txn > tyn {
                    (-ldx.signum(), 0.0, ly + ldy * t_in)
                } else {
                    (0.0, -ldy.signum(), lx + ldx * t_in)
                };
                // Back to the world frame.
                let nx = cos * nlx - sin * nly;
                let ny = sin * nlx + cos * nly;
                Some(ShapeHit {
                    t_in,
                    t_out,
                    nx,
                    ny,
                    u,
                })
            }
            Shape::Circle { cx, cy, r } => {
                let (px, py) = (ox - cx, oy - cy);
                let a = dx * dx + dy * dy;
                if a < 1e-12 {
                    return if px * px + py * py <= r * r {
                        Some(ShapeHit {
                            t_in: f32::NEG_INFINITY,
                            t_out: f32::INFINITY,
                            nx: 0.0,
                            ny: 0.0,
                            u: 0.0,
                        })
                    } else {
                        None
                    };
                }
                let b = px * dx + py * dy;
                let c = px * px + py * py - r * r;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let t_in = (-b - sq) / a;
                let t_out = (-b + sq) / a;
                if t_out < 0.0 {
                    return None;
                }
                let hx = px + dx * t_in;
                let hy = py + dy * t_in;
                let inv = 1.0 / r.max(1e-6);
                Some(ShapeHit {
                    t_in,
                    t_out,
                    nx: hx * inv,
                    ny: hy * inv,
                    // Along-surface coordinate: the local y of the hit (cheaper
                    // than the arc length and fine for texturing thin legs).
                    u: hy + if hx < 0.0 { 2.0 * r } else { 0.0 },
                })
            }
        }
    }
}

#[inline]
fn slab(o: f32, d: f32, h: f32) -> Option<(f32, f32)> {
    if d.abs() < 1e-9 {
        if o.abs() > h {
            None
        } else {
            Some((f32::NEG_INFINITY, f32::INFINITY))
        }
    } else {
        let inv = 1.0 / d;
        let a = (-h - o) * inv;
        let b = (h - o) * inv;
        Some(if a < b { (a, b) } else { (b, a) })
    }
}

/// Result of a 2D footprint intersection.
#[derive(Debug, Clone, Copy)]
pub struct ShapeHit {
    pub t_in: f32,
    pub t_out: f32,
    /// Outward normal of the entered side, world frame.
    pub nx: f32,
    pub ny: f32,
    /// Coordinate along the entered side, metres.
    pub u: f32,
}

/// A vertical prism: a footprint extruded from `z0` to `z1` metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prism {
    pub shape: Shape,
    pub z0: f32,
    pub z1: f32,
    /// Material of the vertical sides.
    pub side: Material,
    /// Material of the top and bottom caps.
    pub cap: Material,
}

/// A ray hit against the world.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Ray parameter; with a unit direction this is the distance in metres.
    pub t: f32,
    pub normal: [f32; 3],
    pub material: Material,
    /// Surface coordinates for texturing, metres.
    pub u: f32,
    pub v: f32,
}

/// Intersects a 3D ray with a prism. Rays starting inside a prism ignore it.
#[inline]
pub fn intersect_prism(p: &Prism, o: [f32; 3], d: [f32; 3]) -> Option<Hit> {
    intersect_prism_before(p, o, d, f32::INFINITY)
}

/// [`intersect_prism`] limited to hits with `t < t_max`; the cheap height
/// slab test runs first so that most prisms are rejected without the 2D test.
#[inline]
pub fn intersect_prism_before(p: &Prism, o: [f32; 3], d: [f32; 3], t_max: f32) -> Option<Hit> {
    let (tz_lo, tz_hi) = if d[2].abs() < 1e-9 {
        if o[2] < p.z0 || o[2] > p.z1 {
            return None;
        }
        (f32::NEG_INFINITY, f32::INFINITY)
    } else {
        let inv = 1.0 / d[2];
        let a = (p.z0 - o[2]) * inv;
        let b = (p.z1 - o[2]) * inv;
        if a < b {
            (a, b)
        } else {
            (b, a)
        }
    };
    if tz_hi < 0.0 || tz_lo >= t_max {
        return None;
    }
    let h = p.shape.intersect(o[0], o[1], d[0], d[1])?;
    let enter = h.t_in.max(tz_lo);
    let exit = h.t_out.min(tz_hi);
    if enter > exit || enter < 0.0 || enter >= t_max {
        return None;
    }
    if h.t_in >= tz_lo {
        let z = o[2] + d[2] * enter;
        Some(Hit {
            t: enter,
            normal: [h.nx, h.ny, 0.0],
            material: p.side,
            u: h.u,
            v: z - p.z0,
        })
    } else {
        // Entered through a cap: the top when going down, the bottom when going up.
        let nz = if d[2] < 0.0 { 1.0 } else { -1.0 };
        let x = o[0] + d[0] * enter;
        let y = o[1] + d[1] * enter;
        let (cu, cv) = match p.shape {
            Shape::Rect {
                cx, cy, cos, sin, ..
            } => {
                let (px, py) = (x - cx, y - cy);
                (cos * px + sin * py, -sin * px + cos * py)
            }
            Shape::Circle { cx, cy, .. } => (x - cx, y - cy),
        };
        Some(Hit {
            t: enter,
            normal: [0.0, 0.0, nz],
            material: p.cap,
            u: cu,
            v: cv,
        })
    }
}

/// A uniform 2D grid over the floor plan listing, per cell, the prisms whose
/// bounding boxes overlap it (compressed rows: `starts` into `items`).
#[derive(Debug, Clone)]
pub struct Grid {
    pub x0: f32,
    pub y0: f32,
    pub cell: f32,
    pub nx: usize,
    pub ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
    /// Height range `(zmin, zmax)` covered by each cell's prisms.
    zrange: Vec<[f32; 2]>,
}

impl Grid {
    /// Builds a grid over `bounds` (`xmin, ymin, xmax, ymax`) for the prisms
    /// selected by `keep`.
    pub fn build(
        prisms: &[Prism],
        bounds: [f32; 4],
        cell: f32,
        keep: impl Fn(&Prism) -> bool,
    ) -> Self {
        let x0 = bounds[0] - cell;
        let y0 = bounds[1] - cell;
        let nx = (((bounds[2] - x0) / cell).ceil() as usize + 2).max(1);
        let ny = (((bounds[3] - y0) / cell).ceil() as usize + 2).max(1);
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); nx * ny];
        for (i, p) in prisms.iter().enumerate() {
            if !keep(p) {
                continue;
            }
            let bb = p.shape.aabb();
            let ix0 = (((bb[0] - x0) / cell).floor().max(0.0) as usize).min(nx - 1);
            let iy0 = (((bb[1] - y0) / cell).floor().max(0.0) as usize).min(ny - 1);
            let ix1 = (((bb[2] - x0) / cell).floor().max(0.0) as usize).min(nx - 1);
            let iy1 = (((bb[3] - y0) / cell).floor().max(0.0) as usize).min(ny - 1);
            for iy in iy0..=iy1 {
                for ix in ix0..=ix1 {
                    lists[iy * nx + ix].push(i as u32);
                }
            }
        }
        let mut starts = Vec::with_capacity(nx * ny + 1);
        let mut items = Vec::new();
        let mut zrange = Vec::with_capacity(nx * ny);
        for l in &lists {
            starts.push(items.len() as u32);
            items.extend_from_slice(l);
            let mut zr = [f32::INFINITY, f32::NEG_INFINITY];
            for &i in l {
                zr[0] = zr[0].min(prisms[i as usize].z0);
                zr[1] = zr[1].max(prisms[i as usize].z1);
            }
            zrange.push(zr);
        }
        starts.push(items.len() as u32);
        Self {
            x0,
            y0,
            cell,
            nx,
            ny,
            starts,
            items,
            zrange,
        }
    }

    #[inline]
    fn cell_items(&self, ix: usize, iy: usize) -> &[u32] {
        let c = iy * self.nx + ix;
        &self.items[self.starts[c] as usize..self.starts[c + 1] as usize]
    }

    /// Walks the cells crossed by the 2D projection of the ray (Amanatides-Woo)
    /// and returns the nearest hit with `t < t_max` among the listed prisms.
    pub fn trace(&self, prisms: &[Prism], o: [f32; 3], d: [f32; 3], t_max: f32) -> Option<Hit> {
        let (dx, dy) = (d[0], d[1]);
        let gx1 = self.x0 + self.nx as f32 * self.cell;
        let gy1 = self.y0 + self.ny as f32 * self.cell;
        // Clip the ray to the grid box.
        let mut t0 = 0.0f32;
        let mut t1 = t_max;
        for (o, d, lo, hi) in [(o[0], dx, self.x0, gx1), (o[1], dy, self.y0, gy1)] {
            if d.abs() < 1e-12 {
                if o < lo || o > hi {
                    return None;
                }
            } else {
                let a = (lo - o) / d;
                let b = (hi - o) / d;
                let (a, b) = if a < b { (a, b) } else { (b, a) };
                t0 = t0.max(a);
                t1 = t1.min(b);
            }
        }
        if t0 > t1 {
            return None;
        }
        let sx = o[0] + dx * t0;
        let sy = o[1] + dy * t0;
        let mut ix = (((sx - self.x0) / self.cell).floor().max(0.0) as usize).min(self.nx - 1);
        let mut iy = (((sy - self.y0) / self.cell).floor().max(0.0) as usize).min(self.ny - 1);
        let (step_x, t_delta_x, mut t_next_x) = if dx > 1e-12 {
            let b = self.x0 + (ix + 1) as f32 * self.cell;
            (1i64, self.cell / dx, (b - o[0]) / dx)
        } else if dx < -1e-12 {
            let b = self.x0 + ix as f32 * self.cell;
            (-1i64, -self.cell / dx, (b - o[0]) / dx)
        } else {
            (0, f32::INFINITY, f32::INFINITY)
        };
        let (step_y, t_delta_y, mut t_next_y) = if dy > 1e-12 {
            let b = self.y0 + (iy + 1) as f32 * self.cell;
            (1i64, self.cell / dy, (b - o[1]) / dy)
        } else if dy < -1e-12 {
            let b = self.y0 + iy as f32 * self.cell;
            (-1i64, -self.cell / dy, (b - o[1]) / dy)
        } else {
            (0, f32::INFINITY, f32::INFINITY)
        };
        let mut best: Option<Hit> = None;
        let mut best_t = t_max;
        let mut t_enter = t0;
        loop {
            let t_exit = t_next_x.min(t_next_y);
            // Skip cells whose prisms lie entirely above or below the ray there.
            let za = o[2] + d[2] * t_enter;
            let zb = o[2] + d[2] * t_exit.min(t1);
            let zr = self.zrange[iy * self.nx + ix];
            let skip = za.min(zb) > zr[1] || za.max(zb) < zr[0];
            for &i in if skip {
                &[][..]
            } else {
                self.cell_items(ix, iy)
            } {
                let p = &prisms[i as usize];
                if let Some(h) = intersect_prism_before(p, o, d, best_t) {
                    if h.t < best_t {
                        best_t = h.t;
                        best = Some(h);
                    }
                }
            }
            if best_t <= t_exit || t_exit > t1 {
                break;
            }
            t_enter = t_exit;
            if t_next_x < t_next_y {
                let n = ix as i64 + step_x;
                if n < 0 || n >= self.nx as i64 {
                    break;
                }
                ix = n as usize;
                t_next_x += t_delta_x;
            } else {
                let n = iy as i64 + step_y;
                if n < 0 || n >= self.ny as i64 {
                    break;
                }
                iy = n as usize;
                t_next_y += t_delta_y;
            }
        }
        best
    }
}

/// The static world of a site: prisms, floor, ceiling and ceiling lights.
#[derive(Debug, Clone)]
pub struct World {
    pub prisms: Vec<Prism>,
    pub floor: Material,
    pub ceiling: Material,
    /// Ceiling height, metres.
    pub ceiling_height: f32,
    /// Ceiling light grid: spacing `(sx, sy)` and offset `(ox, oy)`, metres.
    pub light_spacing: [f32; 2],
    pub light_offset: [f32; 2],
    /// `xmin, ymin, xmax, ymax` of the floor plan.
    pub bounds: [f32; 4],
    camera_grid: Grid,
    lidar_grid: Grid,
    /// Height of the LiDAR plane the lidar grid was built for, metres.
    pub lidar_height: f32,
}

impl World {
    pub fn new(
        prisms: Vec<Prism>,
        floor: Material,
        ceiling: Material,
        ceiling_height: f32,
        light_spacing: [f32; 2],
        lidar_height: f32,
    ) -> Self {
        let mut bounds = [
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        ];
        for p in &prisms {
            let b = p.shape.aabb();
            bounds[0] = bounds[0].min(b[0]);
            bounds[1] = bounds[1].min(b[1]);
            bounds[2] = bounds[2].max(b[2]);
            bounds[3] = bounds[3].max(b[3]);
        }
        if !bounds[0].is_finite() {
            bounds = [0.0, 0.0, 1.0, 1.0];
        }
        let camera_grid = Grid::build(&prisms, bounds, 0.5, |_| true);
        let lidar_grid = Grid::build(&prisms, bounds, 0.5, |p| {
            p.z0 <= lidar_height && p.z1 >= lidar_height
        });
        let sx = light_spacing[0].max(0.5);
        let sy = light_spacing[1].max(0.5);
        let light_offset = [
            bounds[0] + ((bounds[2] - bounds[0]) % sx) / 2.0 + sx / 2.0,
            bounds[1] + ((bounds[3] - bounds[1]) % sy) / 2.0 + sy / 2.0,
        ];
        Self {
            prisms,
            floor,
            ceiling,
            ceiling_height,
            light_spacing: [sx, sy],
            light_offset,
            bounds,
            camera_grid,
            lidar_grid,
            lidar_height,
        }
    }

    /// Nearest hit of a 3D ray against the prisms, floor and ceiling.
    /// `d` need not be unit length; `t` is in units of `|d|`.
    pub fn trace(&self, o: [f32; 3], d: [f32; 3]) -> Hit {
        let mut t_max = 200.0f32;
        let mut plane: Option<Hit> = None;
        if d[2] < -1e-9 {
            let t = -o[2] / d[2];
            t_max = t;
            plane = Some(Hit {
                t,
                normal: [0.0, 0.0, 1.0],
                material: self.floor,
                u: o[0] + d[0] * t,
                v: o[1] + d[1] * t,
            });
        } else if d[2] > 1e-9 {
            let t = (self.ceiling_height - o[2]) / d[2];
            t_max = t;
            plane = Some(Hit {
                t,
                normal: [0.0, 0.0, -1.0],
                material: self.ceiling,
                u: o[0] + d[0] * t,
                v: o[1] + d[1] * t,
            });
        }
        match self.camera_grid.trace(&self.prisms, o, d, t_max) {
            Some(h) => h,
            None => plane.unwrap_or(Hit {
                t: t_max,
                normal: [0.0, 0.0, 1.0],
                material: Material::new(Texture::Plain, [0.0, 0.0, 0.0]),
                u: 0.0,
                v: 0.0,
            }),
        }
    }

    /// Distance along a horizontal unit direction `(dx, dy)` from `(x, y)` at
    /// the LiDAR height to the nearest prism, up to `max_range` metres.
    pub fn trace_2d(
        &self,
        x: f32,
        y: f32,
        dx: f32,
        dy: f32,
        max_range: f32,
    ) -> Option<(f32, [f32; 2])> {
        let o = [x, y, self.lidar_height];
        let d = [dx, dy, 0.0];
        self.lidar_grid
            .trace(&self.prisms, o, d, max_range)
            .map(|h| (h.t, [h.normal[0], h.normal[1]]))
    }

    /// Whether a disc of radius `r` at `(x, y)` overlaps any prism that reaches
    /// below `below` metres (obstacles for a robot or person that tall).
    pub fn occupied(&self, x: f32, y: f32, r: f32, below: f32) -> bool {
        self.prisms
            .iter()
            .any(|p| p.z0 < below && p.shape.contains(x, y, r))
    }
}
