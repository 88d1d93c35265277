//! Walking people: obstacles seen by both the camera (legs, torso, head) and
//! the LiDAR (legs), wandering between random free points of the site.

use super::nav::NavGrid;
use super::world::{Material, Prism, Shape, Texture};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::sync::Arc;

/// One person at one instant, map frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Person {
    pub x: f32,
    pub y: f32,
    /// Walking direction, radians.
    pub heading: f32,
    /// Gait phase, radians; legs swing with `sin(phase)`.
    pub phase: f32,
    pub shirt: [f32; 3],
    pub trousers: [f32; 3],
    pub skin: [f32; 3],
    /// Body height scale (1.0 = 1.75 m).
    pub size: f32,
    pub posture: Posture,
}

/// Standing (walking, queueing) or seated on a chair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Posture {
    #[default]
    Standing,
    /// Sitting on a chair whose seat centre is `(x, y)`, facing `heading`:
    /// the lower legs stand on the floor 0.3 m ahead of the seat centre, the
    /// thighs and body are above the seat (0.46 m), so a 0.2 m scan plane
    /// sees only the two lower legs.
    Seated,
}

impl Person {
    /// The person as prisms: standing, two legs, torso and a head; seated,
    /// two lower legs, the thighs, torso and head (see [`Posture`]).
    pub fn prisms(&self) -> Vec<Prism> {
        match self.posture {
            Posture::Standing => self.standing_prisms().to_vec(),
            Posture::Seated => self.seated_prisms().to_vec(),
        }
    }

    fn seated_prisms(&self) -> [Prism; 5] {
        let (s, c) = self.heading.sin_cos();
        let k = self.size;
        let at = |fwd: f32, side: f32| (self.x + c * fwd - s * side, self.y + s * fwd + c * side);
        let circle = |fwd: f32, side: f32, r: f32| {
            let (cx, cy) = at(fwd, side);
            Shape::Circle { cx, cy, r }
        };
        let trousers = Material::new(Texture::Fabric, self.trousers);
        let shirt = Material::new(Texture::Fabric, self.shirt);
        let shin = |side: f32| Prism {
            shape: circle(0.3, side, 0.055),
            z0: 0.0,
            z1: 0.46,
            side: trousers,
            cap: Material::new(Texture::Plain, [0.1, 0.1, 0.1]),
        };
        let (tx, ty) = at(0.13, 0.0);
        let torso_top = 0.6 + 0.58 * k;
        [
            shin(0.1),
            shin(-0.1),
            Prism {
                shape: Shape::Rect {
                    cx: tx,
                    cy: ty,
                    hx: 0.18,
                    hy: 0.16,
                    cos: c,
                    sin: s,
                },
                z0: 0.46,
                z1: 0.6,
                side: trousers,
                cap: trousers,
            },
            Prism {
                shape: circle(-0.04, 0.0, 0.19),
                z0: 0.6,
                z1: torso_top,
                side: shirt,
                cap: shirt,
            },
            Prism {
                shape: circle(-0.02, 0.0, 0.1),
                z0: torso_top + 0.02,
                z1: torso_top + 0.02 + 0.25 * k,
                side: Material::new(Texture::Plain, self.skin),
                cap: Material::new(Texture::Plain, [0.15, 0.1, 0.07]),
            },
        ]
    }

    fn standing_prisms(&self) -> [Prism; 4] {
        let (s, c) = self.heading.sin_cos();
        let swing = 0.14 * self.phase.sin();
        let k = self.size;
        let leg = |side: f32, fwd: f32| {
            let lx = self.x + c * fwd - s * side;
            let ly = self.y + s * fwd + c * side;
            Prism {
                shape: Shape::Circle {
                    cx: lx,
                    cy: ly,
                    r: 0.065,
                },
                z0: 0.0,
                z1: 0.85 * k,
                side: Material::new(Texture::Fabric, self.trousers),
                cap: Material::new(Texture::Plain, [0.1, 0.1, 0.1]),
            }
        };
        [
            leg(0.1, swing),
            leg(-0.1, -swing),
            Prism {
                shape: Shape::Circle {
                    cx: self.x,
                    cy: self.y,
                    r: 0.2,
                },
                z0: 0.85 * k,
                z1: 1.45 * k,
                side: Material::new(Texture::Fabric, self.shirt),
                cap: Material::new(Texture::Fabric, self.shirt),
            },
            Prism {
                shape: Shape::Circle {
                    cx: self.x,
                    cy: self.y,
                    r: 0.1,
                },
                z0: 1.47 * k,
                z1: 1.72 * k,
                side: Material::new(Texture::Plain, self.skin),
                cap: Material::new(Texture::Plain, [0.15, 0.1, 0.07]),
            },
        ]
    }
}

pub(crate) const SHIRTS: [[f32; 3]; 8] = [
    [0.8, 0.15, 0.15],
    [0.15, 0.3, 0.7],
    [0.9, 0.9, 0.88],
    [0.1, 0.1, 0.1],
    [0.2, 0.55, 0.3],
    [0.95, 0.7, 0.2],
    [0.5, 0.3, 0.6],
    [0.4, 0.4, 0.45],
];
pub(crate) const TROUSERS: [[f32; 3]; 4] = [
    [0.12, 0.15, 0.3],
    [0.1, 0.1, 0.1],
    [0.45, 0.38, 0.3],
    [0.3, 0.3, 0.32],
];
pub(crate) const SKIN: [[f32; 3]; 4] = [
    [0.93, 0.78, 0.65],
    [0.78, 0.6, 0.45],
    [0.55, 0.38, 0.26],
    [0.36, 0.24, 0.16],
];

#[derive(Debug, Clone)]
struct Walker {
    person: Person,
    speed: f32,
    path: VecDeque<[f32; 2]>,
    wait: f32,
}

/// A crowd of walkers on a navigation grid, stepped in fixed time steps.
#[derive(Debug, Clone)]
pub struct Crowd {
    nav: Arc<NavGrid>,
    spots: Arc<Vec<[f32; 2]>>,
    walkers: Vec<Walker>,
}

impl Crowd {
    /// `n` people placed at random free spots (`spots`: reachable cells).
    pub fn new(
        nav: Arc<NavGrid>,
        spots: Arc<Vec<[f32; 2]>>,
        n: usize,
        avoid: [f32; 2],
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let mut walkers = Vec::with_capacity(n);
        if !spots.is_empty() {
            for _ in 0..n {
                let mut p = spots[rng.random_range(0..spots.len())];
                for _ in 0..20 {
                    if (p[0] - avoid[0]).hypot(p[1] - avoid[1]) > 1.5 {
                        break;
                    }
                    p = spots[rng.random_range(0..spots.len())];
                }
                walkers.push(Walker {
                    person: Person {
                        x: p[0],
                        y: p[1],
                        heading: rng.random_range(-std::f32::consts::PI..std::f32::consts::PI),
                        phase: rng.random_range(0.0..std::f32::consts::TAU),
                        shirt: SHIRTS[rng.random_range(0..SHIRTS.len())],
                        trousers: TROUSERS[rng.random_range(0..TROUSERS.len())],
                        skin: SKIN[rng.random_range(0..SKIN.len())],
                        size: rng.random_range(0.9..1.08),
                        posture: Posture::Standing,
                    },
                    speed: rng.random_range(0.6..1.3),
                    path: VecDeque::new(),
                    wait: rng.random_range(0.0..4.0),
                });
            }
        }
        Self {
            nav,
            spots,
            walkers,
        }
    }

    pub fn people(&self) -> Vec<Person> {
        self.walkers.iter().map(|w| w.person.clone()).collect()
    }

    /// Advances everyone by `dt` seconds; people wait rather than walk into
    /// the robot at `robot`.
    pub fn step(&mut self, dt: f32, robot: [f32; 2], rng: &mut ChaCha8Rng) {
        for w in &mut self.walkers {
            if w.wait > 0.0 {
                w.wait -= dt;
                continue;
            }
            if w.path.is_empty() {
                if self.spots.is_empty() {
                    continue;
                }
                let goal = self.spots[rng.random_range(0..self.spots.len())];
                match self.nav.plan([w.person.x, w.person.y], goal) {
                    Some(p) => w.path = p.into(),
                    None => w.wait = 1.0,
                }
                continue;
            }
            let Some(&t) = w.path.front() else { continue };
            let (dx, dy) = (t[0] - w.person.x, t[1] - w.person.y);
            let dist = dx.hypot(dy);
            if dist < 0.05 {
                w.path.pop_front();
                if w.path.is_empty() {
                    w.wait = rng.random_range(0.5..6.0);
                }
                continue;
            }
            let step = (w.speed * dt).min(dist);
            let (ux, uy) = (dx / dist, dy / dist);
            let (nx, ny) = (w.person.x + ux * step, w.person.y + uy * step);
            let rd_now = (w.person.x - robot[0]).hypot(w.person.y - robot[1]);
            let rd_next = (nx - robot[0]).hypot(ny - robot[1]);
            if rd_next < 0.8 && rd_next < rd_now {
                // Let the robot pass.
                continue;
            }
            w.person.x = nx;
            w.person.y = ny;
            w.person.heading = uy.atan2(ux);
            w.person.phase += step * 7.0;
        }
    }
}
