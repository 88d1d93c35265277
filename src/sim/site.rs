//! Site descriptions (TOML schema, see docs/SIMULATOR.md) and the built-in
//! sites `set01` and `set02`, turned into a [`World`] plus navigation data.

use super::nav::NavGrid;
use super::world::{Material, Prism, Shape, Texture, World};
use super::SimError;
use nalgebra::{Isometry2, Point2, Vector2};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;

fn default_map_frame() -> String {
    "map".into()
}
fn default_ceiling() -> f64 {
    2.8
}
fn default_lights() -> [f64; 2] {
    [2.5, 2.5]
}
fn default_wall_thickness() -> f64 {
    0.15
}
fn default_table_height() -> f64 {
    0.75
}
fn default_counter_height() -> f64 {
    1.05
}
fn default_door_width() -> f64 {
    0.9
}
fn default_door_height() -> f64 {
    2.1
}
fn default_speed() -> [f64; 2] {
    [0.3, 0.8]
}
fn default_dwell() -> [f64; 2] {
    [2.0, 8.0]
}
fn default_tables_per_trip() -> [usize; 2] {
    [1, 3]
}
fn default_poster_size() -> [f64; 2] {
    [0.7, 0.9]
}
fn default_sign_size() -> [f64; 2] {
    [0.8, 0.3]
}
fn default_poster_z() -> f64 {
    1.2
}
fn default_plant_radius() -> f64 {
    0.25
}
fn default_plant_height() -> f64 {
    1.3
}

/// A wall segment from `from` to `to` (map metres), full height by default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WallSpec {
    pub from: [f64; 2],
    pub to: [f64; 2],
    #[serde(default = "default_wall_thickness")]
    pub thickness: f64,
    #[serde(default)]
    pub height: Option<f64>,
    #[serde(default)]
    pub material: Option<Material>,
}

/// A table: rectangular (`size`, metres) or round (`radius`), with `chairs`
/// placed around it automatically.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableSpec {
    pub at: [f64; 2],
    #[serde(default)]
    pub size: Option<[f64; 2]>,
    #[serde(default)]
    pub radius: Option<f64>,
    #[serde(default)]
    pub yaw_deg: f64,
    #[serde(default = "default_table_height")]
    pub height: f64,
    #[serde(default)]
    pub chairs: usize,
    #[serde(default)]
    pub material: Option<Material>,
}

/// A single chair; `yaw_deg` is the direction the sitter faces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChairSpec {
    pub at: [f64; 2],
    #[serde(default)]
    pub yaw_deg: f64,
    #[serde(default)]
    pub material: Option<Material>,
}

/// A full-height pillar: square/rectangular (`size`) or round (`radius`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PillarSpec {
    pub at: [f64; 2],
    #[serde(default)]
    pub size: Option<[f64; 2]>,
    #[serde(default)]
    pub radius: Option<f64>,
    #[serde(default)]
    pub material: Option<Material>,
}

/// A counter (bar, service counter): a box from the floor to `height`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CounterSpec {
    pub at: [f64; 2],
    pub size: [f64; 2],
    #[serde(default)]
    pub yaw_deg: f64,
    #[serde(default = "default_counter_height")]
    pub height: f64,
    #[serde(default)]
    pub material: Option<Material>,
}

/// A (closed) door slab against a wall; `at` is on the wall's face and
/// `yaw_deg` the direction the door faces (into the room).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DoorSpec {
    pub at: [f64; 2],
    pub yaw_deg: f64,
    #[serde(default = "default_door_width")]
    pub width: f64,
    #[serde(default = "default_door_height")]
    pub height: f64,
    #[serde(default)]
    pub material: Option<Material>,
}

/// A flat panel (poster or sign) on a wall: `at` on the wall face, facing
/// `yaw_deg`, `size = [width, height]`, bottom edge at `z` metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PanelSpec {
    pub at: [f64; 2],
    pub yaw_deg: f64,
    #[serde(default)]
    pub size: Option<[f64; 2]>,
    #[serde(default)]
    pub z: Option<f64>,
    /// Pattern seed; defaults to the panel's index.
    #[serde(default)]
    pub seed: Option<u32>,
}

/// A potted plant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    pub at: [f64; 2],
    #[serde(default = "default_plant_radius")]
    pub radius: f64,
    #[serde(default = "default_plant_height")]
    pub height: f64,
}

/// Any other box (bench, shelf, cabinet), from `z[0]` to `z[1]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoxSpec {
    pub at: [f64; 2],
    pub size: [f64; 2],
    #[serde(default)]
    pub yaw_deg: f64,
    pub z: [f64; 2],
    pub material: Material,
}

/// A movable object the day model adds (or a TOML site places): a high
/// chair, a service cart, a sign stand or a stack of chairs. `at` metres,
/// `yaw_deg` the object's facing in the map frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtraSpec {
    pub kind: ExtraKind,
    pub at: [f64; 2],
    #[serde(default)]
    pub yaw_deg: f64,
    /// Chairs in a stack (`chair_stack` only).
    #[serde(default)]
    pub count: usize,
}

/// The kinds of [`ExtraSpec`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExtraKind {
    /// A child's high chair: 0.5 x 0.5 m, seat at 0.75 m, four splayed legs.
    HighChair,
    /// A service cart: 0.9 x 0.5 m, two shelves, four corner posts on castors.
    Cart,
    /// A free-standing A-frame sign (menu, wet floor): 0.55 x 0.45 m, 0.95 m high.
    SignStand,
    /// Chairs stacked on each other against a wall.
    ChairStack,
}

/// A window on a wall: `at` on the wall face, `yaw_deg` facing into the
/// room, `width` metres, glass from `z[0]` to `z[1]` metres above the floor.
/// Only the day model builds windows (days after the first, see
/// docs/SIMULATOR.md): the reference day is the site as described.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WindowSpec {
    pub at: [f64; 2],
    pub yaw_deg: f64,
    pub width: f64,
    pub z: [f64; 2],
}

/// Where the robot drives: it waits at `home`, then serves 1-3 tables
/// (`tables_per_trip`), dwelling at each, and returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouteSpec {
    pub home: [f64; 2],
    /// Serving stops; empty = one stop beside every table.
    #[serde(default)]
    pub stops: Vec<[f64; 2]>,
    /// Cruise speed per leg drawn from this range, m/s.
    #[serde(default = "default_speed")]
    pub speed: [f64; 2],
    /// Dwell time at a stop drawn from this range, seconds.
    #[serde(default = "default_dwell")]
    pub dwell_s: [f64; 2],
    #[serde(default = "default_tables_per_trip")]
    pub tables_per_trip: [usize; 2],
}

/// One recorded sequence and its split (`train` or `eval`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceSpec {
    pub name: String,
    /// Number of samples at scale 1.
    pub samples: usize,
    pub split: String,
}

/// The whole site description; the TOML schema of `--site FILE.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteSpec {
    pub name: String,
    #[serde(default = "default_map_frame")]
    pub map_frame: String,
    #[serde(default = "default_ceiling")]
    pub ceiling_height: f64,
    /// Ceiling light grid spacing `[x, y]`, metres.
    #[serde(default = "default_lights")]
    pub light_spacing: [f64; 2],
    #[serde(default)]
    pub floor: Option<Material>,
    #[serde(default)]
    pub ceiling: Option<Material>,
    /// Default wall material.
    #[serde(default)]
    pub wall: Option<Material>,
    /// `true`: one long run cut into the sequences (set01); `false`: every
    /// sequence is its own run over the same site (set02).
    #[serde(default)]
    pub continuous: bool,
    #[serde(default)]
    pub walls: Vec<WallSpec>,
    #[serde(default)]
    pub tables: Vec<TableSpec>,
    #[serde(default)]
    pub chairs: Vec<ChairSpec>,
    #[serde(default)]
    pub pillars: Vec<PillarSpec>,
    #[serde(default)]
    pub counters: Vec<CounterSpec>,
    #[serde(default)]
    pub doors: Vec<DoorSpec>,
    #[serde(default)]
    pub posters: Vec<PanelSpec>,
    #[serde(default)]
    pub signs: Vec<PanelSpec>,
    #[serde(default)]
    pub plants: Vec<PlantSpec>,
    #[serde(default)]
    pub boxes: Vec<BoxSpec>,
    /// High chairs, carts, sign stands, chair stacks.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extras: Vec<ExtraSpec>,
    pub route: RouteSpec,
    pub sequences: Vec<SequenceSpec>,
    /// How the site changes from day to day (`[days]`; built-in defaults
    /// when left out, see [`super::day::DaySettings`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub days: Option<super::day::DaySettings>,
    /// Windows built into this world (set by the day model for days after
    /// the first; never read from TOML).
    #[serde(skip)]
    pub glazing: Vec<WindowSpec>,
}

/// A serving stop: where the robot halts and the point it turns to face.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stop {
    pub at: [f32; 2],
    pub face: Option<[f32; 2]>,
}

/// Robot footprint radius plus margin used for planning, metres.
pub const ROBOT_INFLATE: f32 = 0.38;
/// Person footprint radius used for people's planning, metres.
pub const PERSON_INFLATE: f32 = 0.3;

/// A site ready to simulate.
#[derive(Debug, Clone)]
pub struct Site {
    pub spec: SiteSpec,
    pub world: Arc<World>,
    pub nav: Arc<NavGrid>,
    pub people_nav: Arc<NavGrid>,
    /// Cells the robot's body (0.2 m radius) can occupy without touching anything.
    pub collision: Arc<NavGrid>,
    /// Free cells where people may go (reachable from home).
    pub people_spots: Arc<Vec<[f32; 2]>>,
    pub home: [f32; 2],
    pub stops: Vec<Stop>,
}

const WALL: Material = Material::new(Texture::Plaster, [0.86, 0.82, 0.74]);
const FLOOR: Material = Material::new(Texture::Tiles, [0.80, 0.76, 0.70]);
const CEILING: Material = Material::new(Texture::Ceiling, [0.93, 0.93, 0.91]);
const TABLE_WOOD: Material = Material::new(Texture::Wood, [0.58, 0.38, 0.22]);
const LEG: Material = Material::new(Texture::Metal, [0.25, 0.25, 0.27]);
const CHAIR: Material = Material::new(Texture::Fabric, [0.55, 0.18, 0.14]);
const PILLAR: Material = Material::new(Texture::Plaster, [0.72, 0.70, 0.67]);
const COUNTER: Material = Material::new(Texture::Wood, [0.35, 0.22, 0.13]);
const COUNTER_TOP: Material = Material::new(Texture::Plain, [0.2, 0.2, 0.22]);
const DOOR: Material = Material::new(Texture::Door, [0.50, 0.32, 0.18]);
const POT: Material = Material::new(Texture::Plain, [0.66, 0.33, 0.2]);
const LEAVES: Material = Material::new(Texture::Foliage, [0.2, 0.5, 0.22]);

impl Site {
    /// Reads a site description from a TOML file.
    pub fn from_toml(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let spec: SiteSpec = toml::from_str(&text).map_err(|e| SimError::SiteToml {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_spec(spec)
    }

    /// `set01`/`set02`, or a path to a TOML site file.
    pub fn load(site: &str) -> Result<Self, SimError> {
        match site {
            "set01" | "set02" => Self::builtin(site),
            path => Self::from_toml(Path::new(path)),
        }
    }

    /// Builds the world and navigation grids of a description, checking it.
    pub fn from_spec(spec: SiteSpec) -> Result<Self, SimError> {
        validate(&spec)?;
        let lidar_height = super::lidar::LidarSpec::default().height;
        let world = Arc::new(build_world(&spec, lidar_height));
        let nav = Arc::new(NavGrid::build(&world, 0.1, ROBOT_INFLATE, 1.3));
        let people_nav = Arc::new(NavGrid::build(&world, 0.1, PERSON_INFLATE, 1.8));
        let collision = Arc::new(NavGrid::build(&world, 0.05, 0.2, 1.3));
        let h = spec.route.home;
        let home = nav
            .nearest_free(h[0] as f32, h[1] as f32, 1.5)
            .ok_or_else(|| {
                SimError::InvalidSite(format!("route.home {h:?} is not in free space"))
            })?;
        let reach = nav.reachable_from(home[0], home[1]);
        let reachable = |p: [f32; 2]| {
            nav.cell_of(p[0], p[1]).is_some_and(|(ix, iy)| {
                let c = nav.center(ix, iy);
                reach
                    .binary_search_by(|q| q[1].total_cmp(&c[1]).then(q[0].total_cmp(&c[0])))
                    .is_ok()
            })
        };
        let mut stops = Vec::new();
        if spec.route.stops.is_empty() {
            for t in &spec.tables {
                if let Some(s) = table_stop(&nav, t, &reachable) {
                    stops.push(s);
                }
            }
        } else {
            for s in &spec.route.stops {
                if let Some(p) = nav.nearest_free(s[0] as f32, s[1] as f32, 0.8) {
                    if reachable(p) {
                        stops.push(Stop { at: p, face: None });
                    }
                }
            }
        }
        if stops.is_empty() {
            return Err(SimError::InvalidSite(
                "no serving stop is reachable from route.home".into(),
            ));
        }
        let people_spots: Vec<[f32; 2]> = people_nav
            .reachable_from(home[0], home[1])
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % 3 == 0)
            .map(|(_, p)| p)
            .collect();
        Ok(Self {
            spec,
            world,
            nav,
            people_nav,
            collision,
            people_spots: Arc::new(people_spots),
            home,
            stops,
        })
    }

    pub fn name(&self) -> &str {
        &self.spec.name
    }
}

fn validate(spec: &SiteSpec) -> Result<(), SimError> {
    let bad = |m: String| Err(SimError::InvalidSite(m));
    if spec.name.trim().is_empty() {
        return bad("name is empty".into());
    }
    if !(1.0..=20.0).contains(&spec.ceiling_height) {
        return bad(format!(
            "ceiling_height {} is outside 1..20 m",
            spec.ceiling_height
        ));
    }
    if spec.walls.is_empty() {
        return bad("a site needs walls".into());
    }
    if spec.sequences.is_empty() {
        return bad("a site needs at least one [[sequences]] entry".into());
    }
    for s in &spec.sequences {
        if s.name.is_empty() || s.name.contains(['/', '\\']) || s.name.starts_with('.') {
            return bad(format!(
                "sequence name '{}' is not a plain folder name",
                s.name
            ));
        }
        if s.split != "train" && s.split != "eval" {
            return bad(format!(
                "sequence {}: split must be 'train' or 'eval'",
                s.name
            ));
        }
    }
    let r = &spec.route;
    if !(r.speed[0] > 0.0 && r.speed[0] <= r.speed[1] && r.speed[1] <= 3.0) {
        return bad(format!(
            "route.speed {:?} must be 0 < lo <= hi <= 3 m/s",
            r.speed
        ));
    }
    if !(r.dwell_s[0] >= 0.0 && r.dwell_s[0] <= r.dwell_s[1]) {
        return bad(format!(
            "route.dwell_s {:?} must be 0 <= lo <= hi",
            r.dwell_s
        ));
    }
    if r.tables_per_trip[0] == 0 || r.tables_per_trip[0] > r.tables_per_trip[1] {
        return bad(format!(
            "route.tables_per_trip {:?} must be 1 <= lo <= hi",
            r.tables_per_trip
        ));
    }
    let mut coords: Vec<f64> = vec![r.home[0], r.home[1]];
    for w in &spec.walls {
        coords.extend_from_slice(&[w.from[0], w.from[1], w.to[0], w.to[1], w.thickness]);
    }
    for t in &spec.tables {
        coords.extend_from_slice(&[t.at[0], t.at[1], t.yaw_deg, t.height]);
        if t.size.is_none() && t.radius.is_none() {
            return bad(format!("table at {:?} needs size or radius", t.at));
        }
        if t.chairs > 32 {
            return bad(format!(
                "table at {:?}: {} chairs, at most 32",
                t.at, t.chairs
            ));
        }
        coords.extend(t.size.iter().flatten().chain(t.radius.iter()));
    }
    let ats = spec
        .chairs
        .iter()
        .map(|c| c.at)
        .chain(spec.pillars.iter().map(|p| p.at))
        .chain(spec.counters.iter().map(|c| c.at))
        .chain(spec.doors.iter().map(|d| d.at))
        .chain(spec.posters.iter().chain(&spec.signs).map(|p| p.at))
        .chain(spec.plants.iter().map(|p| p.at))
        .chain(spec.boxes.iter().map(|b| b.at))
        .chain(spec.route.stops.iter().copied())
        .chain(spec.tables.iter().map(|t| t.at))
        .chain(std::iter::once(spec.route.home))
        .collect::<Vec<_>>();
    for a in &ats {
        coords.extend_from_slice(a);
    }
    for c in &spec.counters {
        coords.extend_from_slice(&[c.size[0], c.size[1], c.yaw_deg, c.height]);
    }
    for b in &spec.boxes {
        coords.extend_from_slice(&[b.size[0], b.size[1], b.yaw_deg, b.z[0], b.z[1]]);
    }
    if coords.iter().any(|c| !c.is_finite()) {
        return bad("coordinates and sizes must be finite numbers".into());
    }
    // Keep the grids (0.1 m navigation cells) to a sane size.
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for w in &spec.walls {
        for p in [w.from, w.to] {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
    }
    if hi[0] - lo[0] > 400.0 || hi[1] - lo[1] > 400.0 {
        return bad("the walls span more than 400 m".into());
    }
    if let Some(a) = ats
        .iter()
        .find(|a| (0..2).any(|k| a[k] < lo[k] - 10.0 || a[k] > hi[k] + 10.0))
    {
        return bad(format!("object at {a:?} is far outside the walls"));
    }
    let sizes = spec
        .tables
        .iter()
        .flat_map(|t| t.size.iter().flatten().copied().chain(t.radius))
        .chain(spec.counters.iter().flat_map(|c| c.size))
        .chain(spec.boxes.iter().flat_map(|b| b.size))
        .chain(
            spec.pillars
                .iter()
                .flat_map(|p| p.size.iter().flatten().copied().chain(p.radius)),
        )
        .chain(spec.plants.iter().map(|p| p.radius))
        .chain(spec.walls.iter().map(|w| w.thickness))
        .chain(
            spec.posters
                .iter()
                .chain(&spec.signs)
                .flat_map(|p| p.size.into_iter().flatten()),
        )
        .chain(spec.doors.iter().flat_map(|d| [d.width, d.height]));
    for s in sizes {
        if !(s > 0.0 && s <= 50.0) {
            return bad(format!("size {s} m must be in (0, 50]"));
        }
    }
    if let Some(s) = spec.sequences.iter().find(|s| s.samples > 1_000_000) {
        return bad(format!(
            "sequence {}: {} samples, at most 1,000,000",
            s.name, s.samples
        ));
    }
    Ok(())
}

fn iso(at: [f64; 2], yaw_deg: f64) -> Isometry2<f64> {
    Isometry2::new(Vector2::new(at[0], at[1]), yaw_deg.to_radians())
}

fn rect_at(iso: &Isometry2<f64>, local: [f64; 2], w: f64, d: f64, yaw_off: f64) -> Shape {
    let p = iso * Point2::new(local[0], local[1]);
    Shape::rect(p.x, p.y, w, d, iso.rotation.angle() + yaw_off)
}

fn circle_at(iso: &Isometry2<f64>, local: [f64; 2], r: f64) -> Shape {
    let p = iso * Point2::new(local[0], local[1]);
    Shape::circle(p.x, p.y, r)
}

fn prism(shape: Shape, z0: f64, z1: f64, side: Material, cap: Material) -> Prism {
    Prism {
        shape,
        z0: z0 as f32,
        z1: z1 as f32,
        side,
        cap,
    }
}

/// Chair facing the local +x direction of `iso` (seat, backrest, four legs).
fn push_chair(out: &mut Vec<Prism>, iso: &Isometry2<f64>, mat: Material) {
    let seat = 0.44;
    out.push(prism(
        rect_at(iso, [0.0, 0.0], seat, seat, 0.0),
        0.42,
        0.47,
        mat,
        mat,
    ));
    let back = Material::new(Texture::Wood, [0.4, 0.26, 0.15]);
    out.push(prism(
        rect_at(iso, [-0.2, 0.0], 0.04, 0.42, 0.0),
        0.47,
        0.92,
        back,
        back,
    ));
    for (lx, ly) in [(0.19, 0.19), (0.19, -0.19), (-0.19, 0.19), (-0.19, -0.19)] {
        out.push(prism(circle_at(iso, [lx, ly], 0.018), 0.0, 0.42, LEG, LEG));
    }
}

/// The world of a description at the default LiDAR height (no checks).
pub(crate) fn build_world_for(spec: &SiteSpec) -> World {
    build_world(spec, super::lidar::LidarSpec::default().height)
}

/// Where a table's automatic chairs stand: one isometry per chair (origin
/// at the seat centre, local +x the direction the sitter faces), map frame.
/// Rectangular tables get them along the long sides, round ones evenly around.
pub fn table_chairs(t: &TableSpec) -> Vec<Isometry2<f64>> {
    let is = iso(t.at, t.yaw_deg);
    let mut out = Vec::with_capacity(t.chairs);
    if let Some([w, d]) = t.size {
        let (long, short, swap) = if w >= d { (w, d, false) } else { (d, w, true) };
        let per_side = t.chairs.div_ceil(2);
        for k in 0..t.chairs {
            let side = if k % 2 == 0 { 1.0 } else { -1.0 };
            let slot = k / 2;
            let along = if per_side <= 1 {
                0.0
            } else {
                -long / 2.0 + long * (slot as f64 + 0.5) / per_side as f64
            };
            let off = short / 2.0 + 0.28;
            let (lx, ly, yaw) = if swap {
                (side * off, along, if side > 0.0 { 180.0 } else { 0.0 })
            } else {
                (along, side * off, if side > 0.0 { -90.0 } else { 90.0 })
            };
            let p = is * Point2::new(lx, ly);
            out.push(Isometry2::new(
                Vector2::new(p.x, p.y),
                is.rotation.angle() + f64::to_radians(yaw),
            ));
        }
    } else if let Some(r) = t.radius {
        for k in 0..t.chairs {
            let a = is.rotation.angle() + std::f64::consts::TAU * k as f64 / t.chairs as f64;
            let dist = r + 0.3;
            let p = Vector2::new(t.at[0] + dist * a.cos(), t.at[1] + dist * a.sin());
            out.push(Isometry2::new(p, a + std::f64::consts::PI));
        }
    }
    out
}

/// A movable extra ([`ExtraSpec`]) as prisms.
fn push_extra(out: &mut Vec<Prism>, e: &ExtraSpec) {
    let is = iso(e.at, e.yaw_deg);
    match e.kind {
        ExtraKind::HighChair => {
            let m = Material::new(Texture::Wood, [0.78, 0.62, 0.42]);
            out.push(prism(
                rect_at(&is, [0.0, 0.0], 0.36, 0.36, 0.0),
                0.72,
                0.77,
                m,
                m,
            ));
            out.push(prism(
                rect_at(&is, [-0.17, 0.0], 0.04, 0.34, 0.0),
                0.77,
                1.12,
                m,
                m,
            ));
            out.push(prism(
                rect_at(&is, [0.2, 0.0], 0.12, 0.4, 0.0),
                0.95,
                0.98,
                m,
                m,
            ));
            for (lx, ly) in [(0.22, 0.22), (0.22, -0.22), (-0.22, 0.22), (-0.22, -0.22)] {
                out.push(prism(circle_at(&is, [lx, ly], 0.02), 0.0, 0.72, m, m));
            }
        }
        ExtraKind::Cart => {
            let m = Material::new(Texture::Metal, [0.7, 0.7, 0.72]);
            let shelf = Material::new(Texture::Plain, [0.2, 0.22, 0.25]);
            for z in [0.28, 0.82] {
                out.push(prism(
                    rect_at(&is, [0.0, 0.0], 0.9, 0.5, 0.0),
                    z,
                    z + 0.04,
                    shelf,
                    shelf,
                ));
            }
            for (lx, ly) in [(0.42, 0.22), (0.42, -0.22), (-0.42, 0.22), (-0.42, -0.22)] {
                out.push(prism(circle_at(&is, [lx, ly], 0.015), 0.1, 0.9, m, m));
                out.push(prism(circle_at(&is, [lx, ly], 0.04), 0.0, 0.1, LEG, LEG));
            }
            out.push(prism(
                rect_at(&is, [-0.47, 0.0], 0.03, 0.5, 0.0),
                0.9,
                0.95,
                m,
                m,
            ));
        }
        ExtraKind::SignStand => {
            let board = Material::seeded(Texture::Sign, [1.0; 3], 77);
            let frame = Material::new(Texture::Plain, [0.15, 0.15, 0.16]);
            // Two boards leaning together: modelled as two thin slabs.
            for side in [0.1, -0.1] {
                out.push(prism(
                    rect_at(&is, [side, 0.0], 0.04, 0.55, 0.0),
                    0.05,
                    0.95,
                    board,
                    frame,
                ));
            }
            out.push(prism(
                rect_at(&is, [0.0, 0.0], 0.25, 0.55, 0.0),
                0.0,
                0.05,
                frame,
                frame,
            ));
        }
        ExtraKind::ChairStack => {
            let n = e.count.clamp(1, 12);
            push_chair(out, &is, CHAIR);
            for k in 1..n {
                let z = 0.05 * k as f64;
                out.push(prism(
                    rect_at(&is, [0.0, 0.0], 0.44, 0.44, 0.0),
                    0.42 + z,
                    0.47 + z,
                    CHAIR,
                    CHAIR,
                ));
                out.push(prism(
                    rect_at(&is, [-0.2 - 0.012 * k as f64, 0.0], 0.04, 0.42, 0.0),
                    0.47 + z,
                    0.92 + z,
                    CHAIR,
                    CHAIR,
                ));
            }
        }
    }
}

fn build_world(spec: &SiteSpec, lidar_height: f32) -> World {
    let mut out: Vec<Prism> = Vec::new();
    let ceiling = spec.ceiling_height;
    let wall_mat = spec.wall.unwrap_or(WALL);
    for w in &spec.walls {
        let (dx, dy) = (w.to[0] - w.from[0], w.to[1] - w.from[1]);
        let len = dx.hypot(dy);
        let c = [(w.from[0] + w.to[0]) / 2.0, (w.from[1] + w.to[1]) / 2.0];
        let m = w.material.unwrap_or(wall_mat);
        out.push(prism(
            Shape::rect(c[0], c[1], len + w.thickness, w.thickness, dy.atan2(dx)),
            0.0,
            w.height.unwrap_or(ceiling).min(ceiling),
            m,
            m,
        ));
    }
    for t in &spec.tables {
        let is = iso(t.at, t.yaw_deg);
        let top = t.material.unwrap_or(TABLE_WOOD);
        let h = t.height;
        if let Some([w, d]) = t.size {
            out.push(prism(
                rect_at(&is, [0.0, 0.0], w, d, 0.0),
                h - 0.04,
                h,
                top,
                top,
            ));
            for (sx, sy) in [(1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)] {
                let l = [sx * (w / 2.0 - 0.07), sy * (d / 2.0 - 0.07)];
                out.push(prism(circle_at(&is, l, 0.028), 0.0, h - 0.04, LEG, LEG));
            }
            for ci in table_chairs(t) {
                push_chair(&mut out, &ci, CHAIR);
            }
        } else if let Some(r) = t.radius {
            out.push(prism(circle_at(&is, [0.0, 0.0], r), h - 0.04, h, top, top));
            out.push(prism(
                circle_at(&is, [0.0, 0.0], 0.05),
                0.03,
                h - 0.04,
                LEG,
                LEG,
            ));
            out.push(prism(circle_at(&is, [0.0, 0.0], 0.24), 0.0, 0.03, LEG, LEG));
            for ci in table_chairs(t) {
                push_chair(&mut out, &ci, CHAIR);
            }
        }
    }
    for c in &spec.chairs {
        push_chair(&mut out, &iso(c.at, c.yaw_deg), c.material.unwrap_or(CHAIR));
    }
    for p in &spec.pillars {
        let m = p.material.unwrap_or(PILLAR);
        let shape = match (p.size, p.radius) {
            (Some([w, d]), _) => Shape::rect(p.at[0], p.at[1], w, d, 0.0),
            (None, Some(r)) => Shape::circle(p.at[0], p.at[1], r),
            (None, None) => Shape::rect(p.at[0], p.at[1], 0.45, 0.45, 0.0),
        };
        out.push(prism(shape, 0.0, ceiling, m, m));
    }
    for c in &spec.counters {
        let is = iso(c.at, c.yaw_deg);
        let m = c.material.unwrap_or(COUNTER);
        out.push(prism(
            rect_at(&is, [0.0, 0.0], c.size[0], c.size[1], 0.0),
            0.0,
            c.height - 0.05,
            m,
            m,
        ));
        out.push(prism(
            rect_at(&is, [0.0, 0.0], c.size[0] + 0.06, c.size[1] + 0.06, 0.0),
            c.height - 0.05,
            c.height,
            COUNTER_TOP,
            COUNTER_TOP,
        ));
    }
    for (i, d) in spec.doors.iter().enumerate() {
        let is = iso(d.at, d.yaw_deg);
        let mut m = d.material.unwrap_or(DOOR);
        m.seed = i as u32;
        let frame = Material::new(Texture::Plain, [0.25, 0.2, 0.17]);
        out.push(prism(
            rect_at(&is, [0.0, 0.0], 0.06, d.width + 0.12, 0.0),
            0.0,
            d.height + 0.08,
            frame,
            frame,
        ));
        out.push(prism(
            rect_at(&is, [0.02, 0.0], 0.06, d.width, 0.0),
            0.0,
            d.height,
            m,
            m,
        ));
    }
    for (i, p) in spec.posters.iter().enumerate() {
        let [w, h] = p.size.unwrap_or_else(default_poster_size);
        let z = p.z.unwrap_or_else(default_poster_z);
        let m = Material::seeded(
            Texture::Poster,
            [1.0; 3],
            p.seed.unwrap_or(i as u32 * 7 + 1),
        );
        let is = iso(p.at, p.yaw_deg);
        out.push(prism(
            rect_at(&is, [0.0, 0.0], 0.03, w, 0.0),
            z,
            z + h,
            m,
            m,
        ));
    }
    for (i, p) in spec.signs.iter().enumerate() {
        let [w, h] = p.size.unwrap_or_else(default_sign_size);
        let z = p.z.unwrap_or(1.9);
        let m = Material::seeded(Texture::Sign, [1.0; 3], p.seed.unwrap_or(i as u32 * 13 + 5));
        let is = iso(p.at, p.yaw_deg);
        out.push(prism(
            rect_at(&is, [0.0, 0.0], 0.04, w, 0.0),
            z,
            z + h,
            m,
            m,
        ));
    }
    for (i, p) in spec.plants.iter().enumerate() {
        let pot = Shape::circle(p.at[0], p.at[1], p.radius);
        out.push(prism(
            pot,
            0.0,
            0.4,
            POT,
            Material::new(Texture::Plain, [0.25, 0.18, 0.1]),
        ));
        let mut leaves = LEAVES;
        leaves.seed = i as u32;
        let crown = Shape::circle(p.at[0], p.at[1], p.radius * 1.7);
        out.push(prism(crown, 0.45, p.height, leaves, leaves));
    }
    for b in &spec.boxes {
        let shape = Shape::rect(
            b.at[0],
            b.at[1],
            b.size[0],
            b.size[1],
            b.yaw_deg.to_radians(),
        );
        out.push(prism(shape, b.z[0], b.z[1], b.material, b.material));
    }
    for e in &spec.extras {
        push_extra(&mut out, e);
    }
    for (i, w) in spec.glazing.iter().enumerate() {
        let is = iso(w.at, w.yaw_deg);
        let frame = Material::new(Texture::Plain, [0.85, 0.85, 0.83]);
        out.push(prism(
            rect_at(&is, [0.0, 0.0], 0.03, w.width + 0.1, 0.0),
            w.z[0] - 0.05,
            w.z[1] + 0.05,
            frame,
            frame,
        ));
        // The glass (or the blind) in front of the frame; what it shows is
        // decided per frame by the day's light (`camera::shade`).
        let glass = Material::seeded(Texture::Window, [0.82, 0.78, 0.68], i as u32);
        out.push(prism(
            rect_at(&is, [0.02, 0.0], 0.02, w.width, 0.0),
            w.z[0],
            w.z[1],
            glass,
            glass,
        ));
    }
    World::new(
        out,
        spec.floor.unwrap_or(FLOOR),
        spec.ceiling.unwrap_or(CEILING),
        ceiling as f32,
        [spec.light_spacing[0] as f32, spec.light_spacing[1] as f32],
        lidar_height,
    )
}

/// A free, reachable stop beside a table, facing it.
fn table_stop(nav: &NavGrid, t: &TableSpec, reachable: &impl Fn([f32; 2]) -> bool) -> Option<Stop> {
    let reach = match (t.size, t.radius) {
        (Some([w, d]), _) => w.max(d) / 2.0,
        (None, Some(r)) => r,
        _ => 0.5,
    };
    let is = iso(t.at, t.yaw_deg);
    for dist in [reach + 0.55, reach + 0.8, reach + 1.1] {
        for k in 0..8 {
            // Prefer the table's short ends (local +-x), then the diagonals.
            let a = [0.0f64, 180.0, 45.0, 135.0, -45.0, -135.0, 90.0, -90.0][k];
            let local = Point2::new(dist * a.to_radians().cos(), dist * a.to_radians().sin());
            let p = is * local;
            let p = [p.x as f32, p.y as f32];
            if nav.is_free(p[0], p[1]) && reachable(p) {
                return Some(Stop {
                    at: p,
                    face: Some([t.at[0] as f32, t.at[1] as f32]),
                });
            }
        }
    }
    None
}

impl SiteSpec {
    /// An empty rectangular room `[0, width] x [0, depth]` metres (walls
    /// 0.1 m thick centred on the boundary, so inner faces at 0.05 m), with
    /// one train and one eval sequence of `samples` each: a minimal site for
    /// tests and examples.
    pub fn rect_room(name: &str, width: f64, depth: f64, samples: usize) -> Self {
        let wall = |from: [f64; 2], to: [f64; 2]| WallSpec {
            from,
            to,
            thickness: 0.1,
            height: None,
            material: None,
        };
        SiteSpec {
            name: name.into(),
            map_frame: default_map_frame(),
            ceiling_height: default_ceiling(),
            light_spacing: default_lights(),
            floor: None,
            ceiling: None,
            wall: None,
            continuous: false,
            walls: vec![
                wall([0.0, 0.0], [width, 0.0]),
                wall([width, 0.0], [width, depth]),
                wall([width, depth], [0.0, depth]),
                wall([0.0, depth], [0.0, 0.0]),
            ],
            tables: vec![],
            chairs: vec![],
            pillars: vec![],
            counters: vec![],
            doors: vec![],
            posters: vec![],
            signs: vec![],
            plants: vec![],
            boxes: vec![],
            extras: vec![],
            days: None,
            glazing: vec![],
            route: RouteSpec {
                home: [width * 0.25, depth * 0.5],
                stops: vec![[width * 0.75, depth * 0.5], [width * 0.5, depth * 0.25]],
                speed: default_speed(),
                dwell_s: [0.5, 1.0],
                tables_per_trip: [1, 2],
            },
            sequences: vec![
                SequenceSpec {
                    name: "seq-01".into(),
                    samples,
                    split: "train".into(),
                },
                SequenceSpec {
                    name: "seq-02".into(),
                    samples,
                    split: "eval".into(),
                },
            ],
        }
    }
}
