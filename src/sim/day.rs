//! Days and what changes between them (docs/SIMULATOR.md, "Days"): the
//! furniture moved, how busy the room is and the light.
//!
//! Day 1 is the reference day: the site exactly as described, lit as it
//! always was, with only the `--people` walkers. Every later day draws its
//! furniture from [`FurnitureSettings`], its guests and staff over the day
//! from [`BusySettings`] and its light from [`LightSettings`], each scaled
//! by a level (`--changes`, `--busy`, `--light`; 0 turns a kind of change
//! off, 1 is the site's default). All draws come from generators derived
//! from the seed and the day, so a day is the same whatever renders it.
//!
//! Map frame throughout: metres, radians counter-clockwise from the map's x
//! axis (degrees in the TOML settings); times of day are local hours.

use super::light::{Lighting, WindowLight};
use super::people::{Person, Posture, SHIRTS, SKIN, TROUSERS};
use super::site::{
    table_chairs, ChairSpec, ExtraKind, ExtraSpec, Site, SiteSpec, TableSpec, WindowSpec,
};
use super::world::World;
use super::{mix_seed, SimError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// How a site changes from day to day: `[days]` in a site description.
/// Every field has a default; the built-in sites set their windows and
/// crowd sizes ([`DaySettings::set01`], [`DaySettings::set02`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaySettings {
    /// Opening hours `[open, close]`, local time in hours: the runs of a day
    /// and its kidnapped poses fall inside them.
    pub hours: [f64; 2],
    /// Latitude of the site, degrees (sun elevation; an equinox day).
    pub latitude_deg: f64,
    /// Direction of geographic north in the map frame, degrees
    /// counter-clockwise from the map's x axis.
    pub north_deg: f64,
    /// The windows daylight comes through.
    pub windows: Vec<WindowSpec>,
    pub furniture: FurnitureSettings,
    pub busy: BusySettings,
    pub light: LightSettings,
}

impl Default for DaySettings {
    fn default() -> Self {
        Self {
            hours: [10.0, 22.0],
            latitude_deg: 45.0,
            north_deg: 90.0,
            windows: Vec::new(),
            furniture: FurnitureSettings::default(),
            busy: BusySettings::default(),
            light: LightSettings::default(),
        }
    }
}

/// Furniture moves per day at `--changes 1` (probabilities are per piece
/// and day unless said otherwise; a level multiplies every probability).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FurnitureSettings {
    /// A chair pulled out from its table by `chair_pull_m` metres and turned
    /// by a normal angle of sd `chair_pull_turn_deg`.
    pub chair_pull: f64,
    pub chair_pull_m: [f64; 2],
    pub chair_pull_turn_deg: f64,
    /// A chair turned in place by up to 90 degrees either way.
    pub chair_turn: f64,
    /// A chair carried to the end of another table.
    pub chair_move: f64,
    /// A chair taken away and stacked (all of a day's stacked chairs make
    /// one stack against a wall).
    pub chair_stack: f64,
    /// A table shifted by a normal offset of sd `table_shift_m` per axis.
    pub table_shift: f64,
    pub table_shift_m: f64,
    /// A table rotated by up to `table_rotate_deg` either way.
    pub table_rotate: f64,
    pub table_rotate_deg: f64,
    /// Per day: two neighbouring rectangular tables pushed together end to end.
    pub table_join: f64,
    /// Per day: a high chair at a table end, a service cart by a wall, a
    /// sign stand by a door, one plant taken away.
    pub high_chair: f64,
    pub cart: f64,
    pub sign_stand: f64,
    pub plant_removed: f64,
}

impl Default for FurnitureSettings {
    fn default() -> Self {
        Self {
            chair_pull: 0.35,
            chair_pull_m: [0.15, 0.45],
            chair_pull_turn_deg: 20.0,
            chair_turn: 0.10,
            chair_move: 0.05,
            chair_stack: 0.03,
            table_shift: 0.25,
            table_shift_m: 0.12,
            table_rotate: 0.10,
            table_rotate_deg: 15.0,
            table_join: 0.5,
            high_chair: 0.4,
            cart: 0.5,
            sign_stand: 0.3,
            plant_removed: 0.15,
        }
    }
}

/// How busy the room is at `--busy 1`: guests over the day (a lunch and a
/// dinner peak), seated at tables, queueing at the counter or walking, and
/// the staff walking the serving routes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BusySettings {
    /// Mean number of guests at the lunch peak.
    pub guests_peak: f64,
    /// Lunch peak `[hour, sd hours]` and dinner peak; the dinner peak's
    /// height relative to lunch; the level between and around them.
    pub lunch: [f64; 2],
    pub dinner: [f64; 2],
    pub dinner_height: f64,
    pub base: f64,
    /// Day-to-day variation: every day's crowd is multiplied by a lognormal
    /// factor with this sd (of the log).
    pub day_sd: f64,
    /// Shares of the guests seated at tables and standing in the counter
    /// queue; the rest walk between random points.
    pub seated: f64,
    pub queue: f64,
    /// Staff walking the serving stops during opening hours.
    pub staff: f64,
}

impl Default for BusySettings {
    fn default() -> Self {
        Self {
            guests_peak: 20.0,
            lunch: [12.75, 1.0],
            dinner: [19.5, 1.2],
            dinner_height: 0.8,
            base: 0.12,
            day_sd: 0.25,
            seated: 0.65,
            queue: 0.15,
            staff: 2.0,
        }
    }
}

impl BusySettings {
    /// Mean guests at `hour` (before the day factor), `level` = `--busy`.
    pub fn mean_guests(&self, hour: f64, level: f64) -> f64 {
        let bump = |c: [f64; 2]| (-0.5 * ((hour - c[0]) / c[1].max(0.1)).powi(2)).exp();
        let profile = self.base + bump(self.lunch) + self.dinner_height * bump(self.dinner);
        (self.guests_peak * profile.min(1.0) * level).max(0.0)
    }
}

/// The light at `--light 1` (a level multiplies the probabilities).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LightSettings {
    /// Per sequence: the ceiling lights dimmed to a gain drawn from `dim`.
    pub dim_prob: f64,
    pub dim: [f64; 2],
    /// Per sequence: the lights of one part of the room (a side of a line
    /// across it at 30-70 %) switched off.
    pub zone_off_prob: f64,
    /// Per lamp and day: the lamp is out.
    pub lamp_out: f64,
    /// Per window and sequence: the blinds are down in daytime / after sunset.
    pub blinds_day: f64,
    pub blinds_night: f64,
}

impl Default for LightSettings {
    fn default() -> Self {
        Self {
            dim_prob: 0.3,
            dim: [0.55, 0.85],
            zone_off_prob: 0.15,
            lamp_out: 0.04,
            blinds_day: 0.25,
            blinds_night: 0.6,
        }
    }
}

fn window(at: [f64; 2], yaw_deg: f64, width: f64) -> WindowSpec {
    WindowSpec {
        at,
        yaw_deg,
        width,
        z: [2.15, 2.65],
    }
}

impl DaySettings {
    /// set01: high windows above the posters on the south and north walls
    /// (the room's long sides), 46 seats, a 20-guest lunch peak.
    pub fn set01() -> Self {
        let t = 0.075;
        Self {
            windows: vec![
                window([2.5, t], 90.0, 2.0),
                window([5.5, t], 90.0, 2.0),
                window([8.5, t], 90.0, 2.0),
                window([3.0, 10.0 - t], -90.0, 2.0),
                window([7.0, 10.0 - t], -90.0, 2.0),
                window([11.5, 10.0 - t], -90.0, 2.0),
            ],
            ..Self::default()
        }
    }

    /// set02: windows along both halls' outer walls, 87 seats, a 36-guest
    /// lunch peak, three staff.
    pub fn set02() -> Self {
        let t = 0.075;
        let mut windows = Vec::new();
        for x in [3.0, 7.0, 11.0, 19.0, 23.0, 27.0, 34.0, 39.0] {
            windows.push(window([x, t], 90.0, 2.2));
        }
        for y in [3.5, 10.5] {
            windows.push(window([t, y], 0.0, 2.2));
            windows.push(window([44.0 - t, y], 180.0, 2.2));
        }
        Self {
            windows,
            busy: BusySettings {
                guests_peak: 36.0,
                staff: 3.0,
                ..BusySettings::default()
            },
            ..Self::default()
        }
    }
}

/// How strongly each kind of change applies (`--changes`, `--busy`,
/// `--light`): 0 = none, 1 = the site's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Levels {
    pub changes: f64,
    pub busy: f64,
    pub light: f64,
}

impl Default for Levels {
    fn default() -> Self {
        Self {
            changes: 1.0,
            busy: 1.0,
            light: 1.0,
        }
    }
}

/// One day of a site: its world and what it draws from.
#[derive(Debug, Clone)]
pub struct Day {
    /// 1 = the reference day.
    pub day: u32,
    /// This day's site (furniture, navigation); day 1: the site itself.
    pub site: Arc<Site>,
    /// Share of the movable pieces (tables, chairs, plants, extras) that are
    /// not where the reference day has them (moved, turned, added, removed).
    pub changed_furniture: f64,
    pub settings: DaySettings,
    pub levels: Levels,
    /// The day's crowd factor (lognormal around 1).
    busy_factor: f64,
    lamp_seed: u32,
    seed: u64,
}

/// A share of a probability, kept in [0, 1].
fn p(prob: f64, level: f64) -> f64 {
    (prob * level).clamp(0.0, 1.0)
}

/// A movable piece for overlap checks: discs (x, y, r) in the map frame.
#[derive(Debug, Clone)]
struct Piece {
    discs: Vec<[f64; 3]>,
    /// Pieces of the same group (a table and its chairs) may touch.
    group: usize,
}

fn table_discs(t: &TableSpec) -> Vec<[f64; 3]> {
    match (t.size, t.radius) {
        (Some([w, d]), _) => {
            let (s, c) = t.yaw_deg.to_radians().sin_cos();
            let r = w.min(d) / 2.0;
            let n = ((w.max(d) / r).ceil() as usize).max(1);
            let long_x = w >= d;
            let len = w.max(d);
            (0..=n)
                .map(|k| {
                    let a = -len / 2.0 + r + (len - 2.0 * r) * k as f64 / n as f64;
                    let (lx, ly) = if long_x { (a, 0.0) } else { (0.0, a) };
                    [
                        t.at[0] + c * lx - s * ly,
                        t.at[1] + s * lx + c * ly,
                        r * 1.45,
                    ]
                })
                .collect()
        }
        (None, Some(r)) => vec![[t.at[0], t.at[1], r]],
        _ => vec![[t.at[0], t.at[1], 0.5]],
    }
}

fn chair_disc(c: &ChairSpec) -> Vec<[f64; 3]> {
    vec![[c.at[0], c.at[1], 0.3]]
}

struct Layout<'a> {
    static_world: &'a World,
    home: [f64; 2],
    pieces: Vec<Piece>,
}

impl Layout<'_> {
    /// Whether discs are clear of the static world, of home (1.2 m) and of
    /// every piece but `skip` and those of group `group`.
    fn clear(&self, discs: &[[f64; 3]], skip: &[usize], group: Option<usize>) -> bool {
        discs.iter().all(|&[x, y, r]| {
            !self
                .static_world
                .occupied(x as f32, y as f32, (r * 0.8) as f32, 1.3)
                && (x - self.home[0]).hypot(y - self.home[1]) > 1.2 + r
                && self.pieces.iter().enumerate().all(|(i, pc)| {
                    skip.contains(&i)
                        || group.is_some_and(|g| g == pc.group)
                        || pc
                            .discs
                            .iter()
                            .all(|q| (q[0] - x).hypot(q[1] - y) > q[2] + r - 0.05)
                })
        })
    }
}

/// Where a chair stands at a table's free end (rectangular tables), facing it.
fn table_end(t: &TableSpec, end: f64) -> Option<ChairSpec> {
    let [w, d] = t.size?;
    let (s, c) = t.yaw_deg.to_radians().sin_cos();
    let (lx, ly, yaw) = if w >= d {
        (
            end * (w / 2.0 + 0.3),
            0.0,
            if end > 0.0 { 180.0 } else { 0.0 },
        )
    } else {
        (
            0.0,
            end * (d / 2.0 + 0.3),
            if end > 0.0 { -90.0 } else { 90.0 },
        )
    };
    Some(ChairSpec {
        at: [t.at[0] + c * lx - s * ly, t.at[1] + s * lx + c * ly],
        yaw_deg: t.yaw_deg + yaw,
        material: None,
    })
}

/// Draws a day's furniture from `spec` (the reference layout). Returns the
/// changed description and the share of changed pieces.
fn draw_furniture(
    spec: &SiteSpec,
    reference: &Site,
    set: &FurnitureSettings,
    level: f64,
    rng: &mut ChaCha8Rng,
) -> (SiteSpec, f64) {
    let mut out = spec.clone();
    // The static part of the world: everything but the tables and chairs
    // (plants and a site's own extras stay: nothing may land on them).
    let mut bare = spec.clone();
    bare.tables.clear();
    bare.chairs.clear();
    let static_world = super::site::build_world_for(&bare);
    let home = [reference.home[0] as f64, reference.home[1] as f64];
    // Chairs become explicit, tagged with their table.
    let mut chairs: Vec<(ChairSpec, Option<usize>)> =
        spec.chairs.iter().cloned().map(|c| (c, None)).collect();
    for (ti, t) in spec.tables.iter().enumerate() {
        for ci in table_chairs(t) {
            chairs.push((
                ChairSpec {
                    at: [ci.translation.x, ci.translation.y],
                    yaw_deg: ci.rotation.angle().to_degrees(),
                    material: None,
                },
                Some(ti),
            ));
        }
    }
    for t in &mut out.tables {
        t.chairs = 0;
    }
    let n_tables = out.tables.len();
    let mut layout = Layout {
        static_world: &static_world,
        home,
        pieces: Vec::new(),
    };
    for (ti, t) in out.tables.iter().enumerate() {
        layout.pieces.push(Piece {
            discs: table_discs(t),
            group: ti,
        });
    }
    for (ci, (c, t)) in chairs.iter().enumerate() {
        layout.pieces.push(Piece {
            discs: chair_disc(c),
            group: t.unwrap_or(n_tables + ci),
        });
    }
    let mut table_changed = vec![false; n_tables];
    let mut chair_changed = vec![false; chairs.len()];
    // Moves a table (and its chairs rigidly) if the new place is clear.
    let move_table = |layout: &mut Layout,
                      tables: &mut Vec<TableSpec>,
                      chairs: &mut Vec<(ChairSpec, Option<usize>)>,
                      ti: usize,
                      at: [f64; 2],
                      yaw_deg: f64,
                      allow_group: Option<usize>|
     -> bool {
        let old = tables[ti].clone();
        let mut t = old.clone();
        t.at = at;
        t.yaw_deg = yaw_deg;
        let dyaw = (yaw_deg - old.yaw_deg).to_radians();
        let (s, c) = dyaw.sin_cos();
        let mut moved: Vec<(usize, ChairSpec)> = Vec::new();
        for (ci, (ch, owner)) in chairs.iter().enumerate() {
            if *owner == Some(ti) {
                let (rx, ry) = (ch.at[0] - old.at[0], ch.at[1] - old.at[1]);
                let mut nc = ch.clone();
                nc.at = [at[0] + c * rx - s * ry, at[1] + s * rx + c * ry];
                nc.yaw_deg = ch.yaw_deg + dyaw.to_degrees();
                moved.push((ci, nc));
            }
        }
        let mut skip = vec![ti];
        skip.extend(moved.iter().map(|(ci, _)| n_tables + ci));
        if let Some(g) = allow_group {
            skip.push(g);
        }
        let mut discs = table_discs(&t);
        for (_, nc) in &moved {
            discs.extend(chair_disc(nc));
        }
        if !layout.clear(&discs, &skip, None) {
            return false;
        }
        layout.pieces[ti].discs = table_discs(&t);
        for (ci, nc) in moved {
            layout.pieces[n_tables + ci].discs = chair_disc(&nc);
            chairs[ci].0 = nc;
        }
        tables[ti] = t;
        true
    };
    // Two neighbouring rectangular tables joined end to end.
    if rng.random::<f64>() < p(set.table_join, level) {
        let mut pairs = Vec::new();
        for a in 0..n_tables {
            for b in 0..n_tables {
                let (ta, tb) = (&out.tables[a], &out.tables[b]);
                if a != b
                    && ta.size.is_some()
                    && tb.size.is_some()
                    && ta.yaw_deg == tb.yaw_deg
                    && (ta.at[1] - tb.at[1]).abs() < 0.3
                    && (ta.at[0] - tb.at[0]).abs() < 3.5
                {
                    pairs.push((a, b));
                }
            }
        }
        if !pairs.is_empty() {
            let (a, b) = pairs[rng.random_range(0..pairs.len())];
            let (ta, tb) = (out.tables[a].clone(), out.tables[b].clone());
            let (wa, wb) = (ta.size.map_or(1.0, |s| s[0]), tb.size.map_or(1.0, |s| s[0]));
            let dir = (tb.at[0] - ta.at[0]).signum();
            let at = [ta.at[0] + dir * (wa + wb) / 2.0, ta.at[1]];
            if move_table(
                &mut layout,
                &mut out.tables,
                &mut chairs,
                b,
                at,
                ta.yaw_deg,
                Some(a),
            ) {
                table_changed[b] = true;
                table_changed[a] = true; // the pair now reads as one long table
            }
        }
    }
    // Tables shifted and rotated.
    let shift = Normal::new(0.0, set.table_shift_m.max(1e-6)).ok();
    #[allow(clippy::needless_range_loop)] // move_table needs the tables and flags by index
    for ti in 0..n_tables {
        if table_changed[ti] {
            continue;
        }
        let t = out.tables[ti].clone();
        let mut at = t.at;
        let mut yaw = t.yaw_deg;
        let mut any = false;
        if rng.random::<f64>() < p(set.table_shift, level) {
            if let Some(n) = shift {
                let lim = 2.5 * set.table_shift_m;
                at[0] += n.sample(rng).clamp(-lim, lim);
                at[1] += n.sample(rng).clamp(-lim, lim);
                any = true;
            }
        }
        if rng.random::<f64>() < p(set.table_rotate, level) {
            yaw += rng.random_range(-1.0..1.0) * set.table_rotate_deg;
            any = true;
        }
        if any && move_table(&mut layout, &mut out.tables, &mut chairs, ti, at, yaw, None) {
            table_changed[ti] = true;
        }
    }
    // Chairs pulled out, turned, carried to another table or stacked.
    let mut stacked = 0usize;
    let mut removed = vec![false; chairs.len()];
    let turn = Normal::new(0.0, set.chair_pull_turn_deg.max(1e-6)).ok();
    for ci in 0..chairs.len() {
        let (c, owner) = chairs[ci].clone();
        let u: f64 = rng.random();
        let (ps, pm, pp, pt) = (
            p(set.chair_stack, level),
            p(set.chair_move, level),
            p(set.chair_pull, level),
            p(set.chair_turn, level),
        );
        let me = n_tables + ci;
        let group = owner;
        let candidate = if u < ps {
            removed[ci] = true;
            layout.pieces[me].discs.clear();
            stacked += 1;
            chair_changed[ci] = true;
            continue;
        } else if u < ps + pm {
            let ti = rng.random_range(0..n_tables.max(1));
            let end = if rng.random::<bool>() { 1.0 } else { -1.0 };
            out.tables
                .get(ti)
                .and_then(|t| table_end(t, end))
                .map(|nc| (nc, Some(ti)))
        } else if u < ps + pm + pp {
            let back = rng
                .random_range(set.chair_pull_m[0]..=set.chair_pull_m[1].max(set.chair_pull_m[0]));
            let yaw = c.yaw_deg.to_radians();
            let mut nc = c.clone();
            nc.at = [c.at[0] - back * yaw.cos(), c.at[1] - back * yaw.sin()];
            nc.yaw_deg += turn.map_or(0.0, |n| n.sample(rng));
            Some((nc, group))
        } else if u < ps + pm + pp + pt {
            let mut nc = c.clone();
            nc.yaw_deg += rng.random_range(-90.0..90.0);
            let yaw = c.yaw_deg.to_radians();
            nc.at = [c.at[0] - 0.08 * yaw.cos(), c.at[1] - 0.08 * yaw.sin()];
            Some((nc, group))
        } else {
            None
        };
        if let Some((nc, g)) = candidate {
            let discs = chair_disc(&nc);
            if layout.clear(&discs, &[me], g) {
                layout.pieces[me].discs = discs;
                layout.pieces[me].group = g.unwrap_or(me);
                chairs[ci] = (nc, g);
                chair_changed[ci] = true;
            }
        }
    }
    // Extras: a spot clear of everything, near a wall (cart, stack) or not.
    let spots = reference.people_spots.clone();
    let find_spot = |layout: &Layout, rng: &mut ChaCha8Rng, r: f64, by_wall: bool| {
        for _ in 0..200 {
            if spots.is_empty() {
                return None;
            }
            let s = spots[rng.random_range(0..spots.len())];
            let (x, y) = (s[0] as f64, s[1] as f64);
            if by_wall && !static_world.occupied(x as f32, y as f32, (r + 0.45) as f32, 1.3) {
                continue;
            }
            if layout.clear(&[[x, y, r]], &[], None) {
                return Some([x, y]);
            }
        }
        None
    };
    let mut added = 0usize;
    let mut push_extra =
        |layout: &mut Layout, kind: ExtraKind, at: [f64; 2], yaw: f64, count: usize, r: f64| {
            layout.pieces.push(Piece {
                discs: vec![[at[0], at[1], r]],
                group: usize::MAX - layout.pieces.len(),
            });
            out.extras.push(ExtraSpec {
                kind,
                at,
                yaw_deg: yaw,
                count,
            });
        };
    if stacked > 0 {
        if let Some(at) = find_spot(&layout, rng, 0.35, true) {
            push_extra(
                &mut layout,
                ExtraKind::ChairStack,
                at,
                rng.random_range(-180.0..180.0),
                stacked,
                0.35,
            );
            added += 1;
        }
    }
    if rng.random::<f64>() < p(set.high_chair, level) && n_tables > 0 {
        for _ in 0..10 {
            let ti = rng.random_range(0..n_tables);
            let end = if rng.random::<bool>() { 1.0 } else { -1.0 };
            if let Some(c) = table_end(&out.tables[ti], end) {
                if layout.clear(&chair_disc(&c), &[], Some(ti)) {
                    push_extra(&mut layout, ExtraKind::HighChair, c.at, c.yaw_deg, 0, 0.3);
                    added += 1;
                    break;
                }
            }
        }
    }
    if rng.random::<f64>() < p(set.cart, level) {
        if let Some(at) = find_spot(&layout, rng, 0.5, true) {
            push_extra(
                &mut layout,
                ExtraKind::Cart,
                at,
                rng.random_range(-180.0..180.0),
                0,
                0.5,
            );
            added += 1;
        }
    }
    if rng.random::<f64>() < p(set.sign_stand, level) {
        let near_door: Vec<[f64; 2]> = spec
            .doors
            .iter()
            .map(|d| {
                let (s, c) = d.yaw_deg.to_radians().sin_cos();
                let side = if rng.random::<bool>() { 0.9 } else { -0.9 };
                [d.at[0] + 0.8 * c - side * s, d.at[1] + 0.8 * s + side * c]
            })
            .collect();
        let spot = near_door
            .iter()
            .copied()
            .find(|&a| layout.clear(&[[a[0], a[1], 0.35]], &[], None))
            .or_else(|| find_spot(&layout, rng, 0.35, false));
        if let Some(at) = spot {
            push_extra(
                &mut layout,
                ExtraKind::SignStand,
                at,
                rng.random_range(-180.0..180.0),
                0,
                0.35,
            );
            added += 1;
        }
    }
    let mut plants_removed = 0usize;
    if !out.plants.is_empty() && rng.random::<f64>() < p(set.plant_removed, level) {
        let k = rng.random_range(0..out.plants.len());
        out.plants.remove(k);
        plants_removed = 1;
    }
    out.chairs = chairs
        .into_iter()
        .zip(&removed)
        .filter(|(_, r)| !**r)
        .map(|((c, _), _)| c)
        .collect();
    let pieces = n_tables + chair_changed.len() + spec.plants.len() + added;
    let changed = table_changed.iter().filter(|c| **c).count()
        + chair_changed.iter().filter(|c| **c).count()
        + added
        + plants_removed;
    (out, changed as f64 / pieces.max(1) as f64)
}

impl Day {
    /// The reference day (day 1): the site as it is.
    pub fn reference(site: &Site, seed: u64, levels: Levels) -> Self {
        Self {
            day: 1,
            site: Arc::new(site.clone()),
            changed_furniture: 0.0,
            settings: site.spec.days.clone().unwrap_or_default(),
            levels,
            busy_factor: 0.0,
            lamp_seed: 0,
            seed,
        }
    }

    /// Day `day` (>= 2) of `site`: furniture drawn, the site rebuilt.
    pub fn draw(site: &Site, seed: u64, day: u32, levels: Levels) -> Result<Self, SimError> {
        if day <= 1 {
            return Ok(Self::reference(site, seed, levels));
        }
        let settings = site.spec.days.clone().unwrap_or_default();
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(seed, 300, day as u64));
        let busy_factor = Normal::new(0.0, settings.busy.day_sd.max(1e-6))
            .map(|n| n.sample(&mut rng).exp())
            .unwrap_or(1.0);
        let lamp_seed: u32 = rng.random();
        let mut built = None;
        for attempt in 0..5 {
            let (mut spec, share) = if levels.changes > 0.0 {
                draw_furniture(
                    &site.spec,
                    site,
                    &settings.furniture,
                    levels.changes,
                    &mut rng,
                )
            } else {
                (site.spec.clone(), 0.0)
            };
            if levels.light > 0.0 {
                spec.glazing = settings.windows.clone();
            }
            match Site::from_spec(spec) {
                Ok(s) => {
                    built = Some((s, share));
                    break;
                }
                Err(e) => {
                    tracing::debug!(day, attempt, error = %e, "day's furniture refused; drawing again")
                }
            }
        }
        let (s, share) = match built {
            Some(b) => b,
            None => {
                tracing::warn!(
                    day,
                    "no valid furniture layout in 5 draws; keeping the reference layout"
                );
                let mut spec = site.spec.clone();
                if levels.light > 0.0 {
                    spec.glazing = settings.windows.clone();
                }
                (Site::from_spec(spec)?, 0.0)
            }
        };
        Ok(Self {
            day,
            site: Arc::new(s),
            changed_furniture: share,
            settings,
            levels,
            busy_factor,
            lamp_seed,
            seed,
        })
    }

    pub fn is_reference(&self) -> bool {
        self.day <= 1
    }

    /// Mean guests in the room at `hour` on this day.
    pub fn mean_guests(&self, hour: f64) -> f64 {
        if self.is_reference() || self.levels.busy <= 0.0 {
            return 0.0;
        }
        let [open, close] = self.settings.hours;
        if hour < open || hour > close {
            return 0.0;
        }
        self.settings.busy.mean_guests(hour, self.levels.busy) * self.busy_factor
    }

    /// Staff walking the serving stops.
    pub fn staff(&self) -> usize {
        if self.is_reference() {
            return 0;
        }
        (self.settings.busy.staff * self.levels.busy)
            .round()
            .max(0.0) as usize
    }

    /// Guests at a moment: `(seated, queueing, walking)` counts.
    pub fn guest_counts(&self, hour: f64, rng: &mut ChaCha8Rng) -> (usize, usize, usize) {
        let mean = self.mean_guests(hour);
        if mean <= 0.0 {
            return (0, 0, 0);
        }
        let n = Poisson::new(mean)
            .map(|d| d.sample(rng) as usize)
            .unwrap_or(0);
        let b = &self.settings.busy;
        let seated = ((n as f64) * b.seated.clamp(0.0, 1.0)).round() as usize;
        let queue =
            (((n as f64) * b.queue.clamp(0.0, 1.0)).round() as usize).min(n - seated.min(n));
        (seated.min(n), queue, n - seated.min(n) - queue)
    }

    /// People who stay put for a while: `seated` guests on this day's chairs
    /// (parties filling tables) and up to `queue` guests queueing at the
    /// counter. Nobody closer than 0.7 m to `avoid` (the robot).
    pub fn static_people(
        &self,
        seated: usize,
        queue: usize,
        avoid: Option<[f32; 2]>,
        rng: &mut ChaCha8Rng,
    ) -> Vec<Person> {
        let mut out = Vec::new();
        let far = |x: f32, y: f32| avoid.is_none_or(|a| (x - a[0]).hypot(y - a[1]) > 0.7);
        let spec = &self.site.spec;
        // Seats: explicit chairs (a changed day has all of them explicit).
        let mut seats: Vec<[f64; 3]> = spec
            .chairs
            .iter()
            .map(|c| [c.at[0], c.at[1], c.yaw_deg.to_radians()])
            .collect();
        for t in &spec.tables {
            for ci in table_chairs(t) {
                seats.push([ci.translation.x, ci.translation.y, ci.rotation.angle()]);
            }
        }
        // Parties: pick a seat, fill the seats near it (same table).
        let mut taken = vec![false; seats.len()];
        let mut left = seated.min(seats.len());
        let mut tries = 0;
        while left > 0 && tries < 4 * seats.len() + 10 {
            tries += 1;
            let first = rng.random_range(0..seats.len());
            if taken[first] {
                continue;
            }
            let party = rng.random_range(1..=4usize).min(left);
            let mut near: Vec<usize> = (0..seats.len())
                .filter(|&k| !taken[k])
                .filter(|&k| {
                    (seats[k][0] - seats[first][0]).hypot(seats[k][1] - seats[first][1]) < 1.6
                })
                .collect();
            near.sort_by(|&a, &b| {
                let da = (seats[a][0] - seats[first][0]).hypot(seats[a][1] - seats[first][1]);
                let db = (seats[b][0] - seats[first][0]).hypot(seats[b][1] - seats[first][1]);
                da.total_cmp(&db)
            });
            for &k in near.iter().take(party) {
                taken[k] = true;
                left -= 1;
                let [x, y, yaw] = seats[k];
                if far(x as f32, y as f32) {
                    out.push(person(x as f32, y as f32, yaw as f32, Posture::Seated, rng));
                }
            }
        }
        // The queue: along the front of the first counter, 0.55 m apart.
        if queue > 0 {
            if let Some(c) = spec.counters.first() {
                let (s, co) = c.yaw_deg.to_radians().sin_cos();
                let nav = &self.site.people_nav;
                let home = self.site.home;
                let mut best: Vec<[f32; 2]> = Vec::new();
                for side in [1.0, -1.0] {
                    let mut line = Vec::new();
                    let off = c.size[0] / 2.0 + 0.45;
                    let n = (c.size[1] / 0.55).floor() as i64;
                    for k in 0..n {
                        let along = c.size[1] / 2.0 - 0.3 - 0.55 * k as f64;
                        let (lx, ly) = (side * off, along);
                        let x = (c.at[0] + co * lx - s * ly) as f32;
                        let y = (c.at[1] + s * lx + co * ly) as f32;
                        if nav.is_free(x, y) && (x - home[0]).hypot(y - home[1]) > 1.0 {
                            line.push([x, y]);
                        }
                    }
                    if line.len() > best.len() {
                        best = line;
                    }
                }
                let face = [c.at[0] as f32, c.at[1] as f32];
                for q in best.into_iter().take(queue) {
                    if far(q[0], q[1]) {
                        let h = (face[1] - q[1]).atan2(face[0] - q[0]);
                        out.push(person(q[0], q[1], h, Posture::Standing, rng));
                    }
                }
            }
        }
        out
    }

    /// The light at `hour`, with the per-sequence draws (dimming, a zone
    /// off, blinds) from `rng`. The reference day, and `--light 0`, give
    /// [`Lighting::reference`].
    pub fn lighting(&self, hour: f64, draws: &LightDraws) -> Lighting {
        if self.is_reference() || self.levels.light <= 0.0 {
            return Lighting::reference();
        }
        let set = &self.settings;
        let (sun_dir, el) = sun_direction(hour, set.latitude_deg, set.north_deg);
        let se = el.sin() as f32;
        let sun_rgb = if se > 0.0 {
            let warm = (se / 0.5).clamp(0.0, 1.0);
            let i = 1.4 * se.powf(0.6);
            [i, i * (0.62 + 0.35 * warm), i * (0.38 + 0.54 * warm)]
        } else {
            [0.0; 3]
        };
        let sky_rgb = if se > -0.1 {
            let day = (se.max(0.0)).powf(0.5);
            let dusk = (1.0 - (se.abs() / 0.15)).clamp(0.0, 1.0);
            let k = 0.35 + 1.0 * day;
            [
                (0.55 * k + 0.5 * dusk).min(1.6),
                (0.72 * k + 0.15 * dusk).min(1.6),
                (0.95 * k - 0.2 * dusk).max(0.05),
            ]
        } else {
            [0.04, 0.05, 0.09]
        };
        let windows: Vec<WindowLight> = self
            .site
            .spec
            .glazing
            .iter()
            .enumerate()
            .map(|(i, w)| {
                let (s, c) = w.yaw_deg.to_radians().sin_cos();
                let closed = if se > 0.0 {
                    draws.blinds[i % draws.blinds.len().max(1)]
                        < p(set.light.blinds_day, self.levels.light)
                } else {
                    draws.blinds[i % draws.blinds.len().max(1)]
                        < p(set.light.blinds_night, self.levels.light)
                };
                WindowLight {
                    centre: [
                        (w.at[0] + 0.03 * c) as f32,
                        (w.at[1] + 0.03 * s) as f32,
                        ((w.z[0] + w.z[1]) / 2.0) as f32,
                    ],
                    normal: [c as f32, s as f32],
                    half_width: (w.width / 2.0) as f32,
                    z: [w.z[0] as f32, w.z[1] as f32],
                    open: !closed,
                }
            })
            .collect();
        Lighting::new(
            draws.gain,
            p(set.light.lamp_out, self.levels.light) as f32,
            self.lamp_seed,
            draws.zone_off,
            sun_dir,
            sun_rgb,
            sky_rgb,
            Arc::from(windows),
        )
    }

    /// Draws a sequence's light choices (dimming, a zone off, blinds).
    pub fn light_draws(&self, rng: &mut ChaCha8Rng) -> LightDraws {
        let set = &self.settings.light;
        let lv = self.levels.light;
        let gain = if rng.random::<f64>() < p(set.dim_prob, lv) {
            rng.random_range(set.dim[0]..=set.dim[1].max(set.dim[0])) as f32
        } else {
            1.0
        };
        let zone_off = if rng.random::<f64>() < p(set.zone_off_prob, lv) {
            let b = self.site.world.bounds;
            let along_x = rng.random::<bool>();
            let f = rng.random_range(0.3..0.7f32);
            let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
            Some(if along_x {
                let c = b[0] + f * (b[2] - b[0]);
                [sign, 0.0, sign * c]
            } else {
                let c = b[1] + f * (b[3] - b[1]);
                [0.0, sign, sign * c]
            })
        } else {
            None
        };
        let blinds = (0..self.site.spec.glazing.len().max(1))
            .map(|_| rng.random::<f64>())
            .collect();
        LightDraws {
            gain,
            zone_off,
            blinds,
        }
    }

    /// A generator for one of this day's sequences.
    pub fn rng(&self, stream: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(mix_seed(self.seed, 400 + self.day as u64, stream))
    }
}

/// The per-sequence light choices of [`Day::lighting`].
#[derive(Debug, Clone, PartialEq)]
pub struct LightDraws {
    pub gain: f32,
    pub zone_off: Option<[f32; 3]>,
    /// One uniform draw per window: its blinds are down below the day's
    /// (or night's) probability.
    pub blinds: Vec<f64>,
}

/// Unit vector towards the sun (map frame) and its elevation (radians) at
/// local solar `hour` on an equinox day at `latitude_deg`, with north at
/// `north_deg` in the map frame.
pub fn sun_direction(hour: f64, latitude_deg: f64, north_deg: f64) -> ([f32; 3], f64) {
    let h = (15.0 * (hour - 12.0)).to_radians();
    let phi = latitude_deg.to_radians();
    let el = (phi.cos() * h.cos()).clamp(-1.0, 1.0).asin();
    // Compass azimuth, clockwise from north (declination 0).
    let az = h.sin().atan2(h.cos() * phi.sin()) + std::f64::consts::PI;
    let a = north_deg.to_radians() - az;
    let ce = el.cos();
    (
        [
            (ce * a.cos()) as f32,
            (ce * a.sin()) as f32,
            el.sin() as f32,
        ],
        el,
    )
}

fn person(x: f32, y: f32, heading: f32, posture: Posture, rng: &mut ChaCha8Rng) -> Person {
    Person {
        x,
        y,
        heading,
        phase: rng.random_range(-0.3..0.3),
        shirt: SHIRTS[rng.random_range(0..SHIRTS.len())],
        trousers: TROUSERS[rng.random_range(0..TROUSERS.len())],
        skin: SKIN[rng.random_range(0..SKIN.len())],
        size: rng.random_range(0.9..1.08),
        posture,
    }
}
