//! Occupancy grid and A* planning for the robot and the simulated people.

use super::world::World;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// A free-space grid over the floor plan: a cell is free when a disc of the
/// inflation radius centred on it touches no obstacle lower than `below`.
#[derive(Debug, Clone)]
pub struct NavGrid {
    pub x0: f32,
    pub y0: f32,
    /// Cell size, metres.
    pub res: f32,
    pub nx: usize,
    pub ny: usize,
    free: Vec<bool>,
}

impl NavGrid {
    pub fn build(world: &World, res: f32, inflate: f32, below: f32) -> Self {
        let b = world.bounds;
        let x0 = b[0];
        let y0 = b[1];
        let nx = (((b[2] - b[0]) / res).ceil() as usize).max(1);
        let ny = (((b[3] - b[1]) / res).ceil() as usize).max(1);
        let mut free = vec![true; nx * ny];
        for p in world.prisms.iter().filter(|p| p.z0 < below) {
            let bb = p.shape.aabb();
            let ix0 = (((bb[0] - inflate - x0) / res).floor().max(0.0) as usize).min(nx - 1);
            let iy0 = (((bb[1] - inflate - y0) / res).floor().max(0.0) as usize).min(ny - 1);
            let ix1 = (((bb[2] + inflate - x0) / res).ceil().max(0.0) as usize).min(nx - 1);
            let iy1 = (((bb[3] + inflate - y0) / res).ceil().max(0.0) as usize).min(ny - 1);
            for iy in iy0..=iy1 {
                for ix in ix0..=ix1 {
                    let (cx, cy) = (x0 + (ix as f32 + 0.5) * res, y0 + (iy as f32 + 0.5) * res);
                    if free[iy * nx + ix] && p.shape.contains(cx, cy, inflate) {
                        free[iy * nx + ix] = false;
                    }
                }
            }
        }
        Self {
            x0,
            y0,
            res,
            nx,
            ny,
            free,
        }
    }

    pub fn cell_of(&self, x: f32, y: f32) -> Option<(usize, usize)> {
        let ix = ((x - self.x0) / self.res).floor();
        let iy = ((y - self.y0) / self.res).floor();
        if ix < 0.0 || iy < 0.0 || ix >= self.nx as f32 || iy >= self.ny as f32 {
            return None;
        }
        Some((ix as usize, iy as usize))
    }

    pub fn center(&self, ix: usize, iy: usize) -> [f32; 2] {
        [
            self.x0 + (ix as f32 + 0.5) * self.res,
            self.y0 + (iy as f32 + 0.5) * self.res,
        ]
    }

    pub fn is_free_cell(&self, ix: usize, iy: usize) -> bool {
        ix < self.nx && iy < self.ny && self.free[iy * self.nx + ix]
    }

    pub fn is_free(&self, x: f32, y: f32) -> bool {
        self.cell_of(x, y)
            .is_some_and(|(ix, iy)| self.is_free_cell(ix, iy))
    }

    /// Cells reachable from `(x, y)` (4-connected flood fill), as centres.
    pub fn reachable_from(&self, x: f32, y: f32) -> Vec<[f32; 2]> {
        let Some((sx, sy)) = self.cell_of(x, y) else {
            return Vec::new();
        };
        if !self.is_free_cell(sx, sy) {
            return Vec::new();
        }
        let mut seen = vec![false; self.free.len()];
        let mut stack = vec![(sx, sy)];
        seen[sy * self.nx + sx] = true;
        let mut out = Vec::new();
        while let Some((x, y)) = stack.pop() {
            out.push(self.center(x, y));
            let mut push = |nx: i64, ny: i64| {
                if nx >= 0 && ny >= 0 && (nx as usize) < self.nx && (ny as usize) < self.ny {
                    let (ux, uy) = (nx as usize, ny as usize);
                    let k = uy * self.nx + ux;
                    if self.free[k] && !seen[k] {
                        seen[k] = true;
                        stack.push((ux, uy));
                    }
                }
            };
            push(x as i64 + 1, y as i64);
            push(x as i64 - 1, y as i64);
            push(x as i64, y as i64 + 1);
            push(x as i64, y as i64 - 1);
        }
        out.sort_by(|a, b| a[1].total_cmp(&b[1]).then(a[0].total_cmp(&b[0])));
        out
    }

    /// Whether the straight segment between two points stays in free cells.
    pub fn line_free(&self, a: [f32; 2], b: [f32; 2]) -> bool {
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        let n = (len / (self.res * 0.5)).ceil().max(1.0) as usize;
        (0..=n).all(|i| {
            let t = i as f32 / n as f32;
            self.is_free(a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t)
        })
    }

    /// The free cell nearest to `(x, y)` within `radius` metres.
    pub fn nearest_free(&self, x: f32, y: f32, radius: f32) -> Option<[f32; 2]> {
        if self.is_free(x, y) {
            return Some([x, y]);
        }
        let r = (radius / self.res).ceil() as i64;
        let (cx, cy) = (
            ((x - self.x0) / self.res) as i64,
            ((y - self.y0) / self.res) as i64,
        );
        let mut best: Option<([f32; 2], f32)> = None;
        for iy in cy - r..=cy + r {
            for ix in cx - r..=cx + r {
                if ix < 0 || iy < 0 || !self.is_free_cell(ix as usize, iy as usize) {
                    continue;
                }
                let c = self.center(ix as usize, iy as usize);
                let d = (c[0] - x).powi(2) + (c[1] - y).powi(2);
                if d <= radius * radius && best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((c, d));
                }
            }
        }
        best.map(|(c, _)| c)
    }

    /// A* (8-connected, no corner cutting) from `a` to `b`, simplified to
    /// line-of-sight waypoints ending exactly at `b`. `None` if unreachable.
    pub fn plan(&self, a: [f32; 2], b: [f32; 2]) -> Option<Vec<[f32; 2]>> {
        let (sx, sy) = self.cell_of(a[0], a[1])?;
        let (gx, gy) = self.cell_of(b[0], b[1])?;
        if !self.is_free_cell(gx, gy) {
            return None;
        }
        let n = self.free.len();
        let idx = |x: usize, y: usize| y * self.nx + x;
        let mut g = vec![u32::MAX; n];
        let mut parent = vec![u32::MAX; n];
        let mut heap = BinaryHeap::new();
        let h = |x: usize, y: usize| {
            let dx = (x as i64 - gx as i64).unsigned_abs() as u32;
            let dy = (y as i64 - gy as i64).unsigned_abs() as u32;
            let (lo, hi) = if dx < dy { (dx, dy) } else { (dy, dx) };
            10 * hi + 4 * lo
        };
        let s = idx(sx, sy);
        g[s] = 0;
        heap.push(Reverse((h(sx, sy), s as u32)));
        let goal = idx(gx, gy);
        let mut found = false;
        while let Some(Reverse((f, c))) = heap.pop() {
            let c = c as usize;
            if c == goal {
                found = true;
                break;
            }
            let (cx, cy) = (c % self.nx, c / self.nx);
            if f > g[c].saturating_add(h(cx, cy)) {
                continue;
            }
            for (ddx, ddy, cost) in [
                (1i64, 0i64, 10u32),
                (-1, 0, 10),
                (0, 1, 10),
                (0, -1, 10),
                (1, 1, 14),
                (1, -1, 14),
                (-1, 1, 14),
                (-1, -1, 14),
            ] {
                let (nx, ny) = (cx as i64 + ddx, cy as i64 + ddy);
                if nx < 0 || ny < 0 || nx as usize >= self.nx || ny as usize >= self.ny {
                    continue;
                }
                let (ux, uy) = (nx as usize, ny as usize);
                if !self.is_free_cell(ux, uy) {
                    continue;
                }
                if ddx != 0
                    && ddy != 0
                    && (!self.is_free_cell(ux, cy) || !self.is_free_cell(cx, uy))
                {
                    continue;
                }
                let k = idx(ux, uy);
                let ng = g[c] + cost;
                if ng < g[k] {
                    g[k] = ng;
                    parent[k] = c as u32;
                    heap.push(Reverse((ng + h(ux, uy), k as u32)));
                }
            }
        }
        if !found {
            return None;
        }
        let mut cells = vec![goal];
        let mut c = goal;
        while c != s {
            c = parent[c] as usize;
            cells.push(c);
        }
        cells.reverse();
        let pts: Vec<[f32; 2]> = cells
            .iter()
            .map(|&c| self.center(c % self.nx, c / self.nx))
            .collect();
        // String pulling: jump to the farthest visible path point.
        let mut out = Vec::new();
        let mut i = 0;
        let mut cur = a;
        while i < pts.len() - 1 {
            let mut j = pts.len() - 1;
            while j > i + 1 && !self.line_free(cur, pts[j]) {
                j -= 1;
            }
            out.push(pts[j]);
            cur = pts[j];
            i = j;
        }
        if let Some(last) = out.last_mut() {
            *last = b;
        } else {
            out.push(b);
        }
        Some(out)
    }
}
