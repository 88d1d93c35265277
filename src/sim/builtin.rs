//! The built-in sites, modelled on the paper's Table I: `set01` (a testbed
//! room with tables and chairs, one long run cut into ten sequences) and
//! `set02` (two dining halls joined by corridors longer than the LiDAR range,
//! three separate runs).

use super::site::*;
use super::world::{Material, Texture};
use super::SimError;

fn wall(from: [f64; 2], to: [f64; 2]) -> WallSpec {
    WallSpec {
        from,
        to,
        thickness: 0.15,
        height: None,
        material: None,
    }
}

fn wall_m(from: [f64; 2], to: [f64; 2], m: Material) -> WallSpec {
    WallSpec {
        material: Some(m),
        ..wall(from, to)
    }
}

fn rect_table(x: f64, y: f64, chairs: usize) -> TableSpec {
    TableSpec {
        at: [x, y],
        size: Some([1.2, 0.8]),
        radius: None,
        yaw_deg: 0.0,
        height: 0.75,
        chairs,
        material: None,
    }
}

fn round_table(x: f64, y: f64, chairs: usize) -> TableSpec {
    TableSpec {
        at: [x, y],
        size: None,
        radius: Some(0.45),
        yaw_deg: 0.0,
        height: 0.75,
        chairs,
        material: Some(Material::new(Texture::Wood, [0.72, 0.55, 0.36])),
    }
}

fn panel(x: f64, y: f64, yaw_deg: f64, seed: u32) -> PanelSpec {
    PanelSpec {
        at: [x, y],
        yaw_deg,
        size: None,
        z: None,
        seed: Some(seed),
    }
}

fn sign(x: f64, y: f64, yaw_deg: f64, z: f64, seed: u32) -> PanelSpec {
    PanelSpec {
        at: [x, y],
        yaw_deg,
        size: None,
        z: Some(z),
        seed: Some(seed),
    }
}

fn door(x: f64, y: f64, yaw_deg: f64) -> DoorSpec {
    DoorSpec {
        at: [x, y],
        yaw_deg,
        width: 0.9,
        height: 2.1,
        material: None,
    }
}

fn plant(x: f64, y: f64) -> PlantSpec {
    PlantSpec {
        at: [x, y],
        radius: 0.22,
        height: 1.3,
    }
}

fn seqs(lengths: &[usize], eval: &[usize]) -> Vec<SequenceSpec> {
    lengths
        .iter()
        .enumerate()
        .map(|(i, &n)| SequenceSpec {
            name: format!("seq-{:02}", i + 1),
            samples: n,
            split: if eval.contains(&(i + 1)) {
                "eval"
            } else {
                "train"
            }
            .into(),
        })
        .collect()
}

fn route(home: [f64; 2]) -> RouteSpec {
    RouteSpec {
        home,
        stops: Vec::new(),
        speed: [0.3, 0.8],
        dwell_s: [2.0, 8.0],
        tables_per_trip: [1, 3],
    }
}

const SAGE: Material = Material::new(Texture::Plaster, [0.62, 0.70, 0.58]);
const TERRACOTTA: Material = Material::new(Texture::Plaster, [0.76, 0.50, 0.38]);
const CREAM: Material = Material::new(Texture::Plaster, [0.90, 0.86, 0.76]);
const GREY_BLUE: Material = Material::new(Texture::Plaster, [0.58, 0.64, 0.72]);

/// The testbed room: 14 m x 10 m, twelve tables, a service counter, two
/// pillars, doors, posters and signs. Sequences as in the paper's Table I.
impl Site {
    /// A built-in site: `set01` or `set02`.
    pub fn builtin(name: &str) -> Result<Self, SimError> {
        let spec = match name {
            "set01" => set01(),
            "set02" => set02(),
            other => return Err(SimError::UnknownSite(other.to_string())),
        };
        Self::from_spec(spec)
    }
}

pub fn set01() -> SiteSpec {
    let (w, d) = (14.0, 10.0);
    let t = 0.075;
    let mut tables = Vec::new();
    for (j, y) in [2.0, 5.0, 8.0].into_iter().enumerate() {
        for (i, x) in [3.6, 6.6, 9.6, 12.4].into_iter().enumerate() {
            if (i + j) % 3 == 1 {
                tables.push(round_table(x, y, 3));
            } else {
                tables.push(rect_table(x, y, 4));
            }
        }
    }
    SiteSpec {
        name: "set01".into(),
        map_frame: "map".into(),
        ceiling_height: 2.8,
        light_spacing: [2.5, 2.5],
        floor: Some(Material::new(Texture::Tiles, [0.80, 0.76, 0.70])),
        ceiling: None,
        wall: Some(CREAM),
        continuous: true,
        walls: vec![
            wall([0.0, 0.0], [w, 0.0]),
            wall_m([w, 0.0], [w, d], TERRACOTTA),
            wall_m([w, d], [0.0, d], SAGE),
            wall([0.0, d], [0.0, 0.0]),
        ],
        tables,
        chairs: vec![],
        pillars: vec![
            PillarSpec {
                at: [5.1, 6.5],
                size: Some([0.45, 0.45]),
                radius: None,
                material: None,
            },
            PillarSpec {
                at: [11.0, 3.5],
                size: None,
                radius: Some(0.25),
                material: Some(Material::new(Texture::Plaster, [0.55, 0.52, 0.6])),
            },
        ],
        counters: vec![CounterSpec {
            at: [1.0, 5.0],
            size: [0.7, 4.0],
            yaw_deg: 0.0,
            height: 1.05,
            material: None,
        }],
        doors: vec![
            door(0.0 + t, 8.6, 0.0),
            door(11.0, t, 90.0),
            door(w - t, 8.2, 180.0),
        ],
        posters: vec![
            panel(3.0, d - t, -90.0, 1),
            panel(6.2, d - t, -90.0, 2),
            panel(9.0, d - t, -90.0, 3),
            panel(12.0, d - t, -90.0, 4),
            panel(3.5, t, 90.0, 5),
            panel(6.5, t, 90.0, 6),
            panel(8.8, t, 90.0, 7),
            panel(w - t, 2.5, 180.0, 8),
            panel(w - t, 5.5, 180.0, 9),
            panel(t, 1.5, 0.0, 10),
        ],
        signs: vec![
            sign(t, 5.0, 0.0, 1.9, 21),
            sign(11.0, t, 90.0, 2.3, 22),
            sign(5.1 - 0.225, 6.5, 180.0, 1.6, 23),
            sign(5.1 + 0.225, 6.5, 0.0, 1.6, 24),
        ],
        plants: vec![
            plant(13.5, 9.5),
            plant(13.5, 0.5),
            plant(0.5, 0.5),
            plant(0.5, 9.5),
        ],
        boxes: vec![BoxSpec {
            at: [0.25, 2.2],
            size: [0.4, 1.6],
            yaw_deg: 0.0,
            z: [0.0, 1.8],
            material: Material::new(Texture::Wood, [0.42, 0.3, 0.2]),
        }],
        extras: vec![],
        days: Some(super::day::DaySettings::set01()),
        glazing: vec![],
        route: route([2.0, 5.0]),
        sequences: seqs(
            &[394, 374, 389, 359, 429, 401, 390, 404, 408, 416],
            &[3, 6, 9],
        ),
    }
}

/// Two dining halls (16 m x 14 m and 14 m x 14 m) joined by a 14 m southern
/// corridor and a 44 m northern corridor, both longer than the LiDAR's 12 m.
pub fn set02() -> SiteSpec {
    let t = 0.075;
    let mut walls = vec![
        wall([0.0, 0.0], [44.0, 0.0]),
        wall_m([44.0, 0.0], [44.0, 17.0], TERRACOTTA),
        wall_m([44.0, 17.0], [0.0, 17.0], GREY_BLUE),
        wall([0.0, 17.0], [0.0, 0.0]),
        // Between the halls and the north corridor, with two openings.
        wall([0.0, 14.0], [6.0, 14.0]),
        wall_m([8.0, 14.0], [36.0, 14.0], GREY_BLUE),
        wall([38.0, 14.0], [44.0, 14.0]),
        // The closed block (kitchen, storage) between the halls.
        wall_m([16.0, 3.0], [16.0, 14.0], SAGE),
        wall_m([30.0, 3.0], [30.0, 14.0], SAGE),
        wall_m([16.0, 3.0], [30.0, 3.0], CREAM),
    ];
    walls[0].material = Some(CREAM);
    let mut tables = Vec::new();
    for (j, y) in [2.5, 6.5, 10.5].into_iter().enumerate() {
        for (i, x) in [3.5, 7.0, 10.5, 13.5].into_iter().enumerate() {
            if (i + j) % 2 == 1 {
                tables.push(round_table(x, y, 3));
            } else {
                tables.push(rect_table(x, y, 4));
            }
        }
    }
    for (j, y) in [3.0, 7.0, 11.0].into_iter().enumerate() {
        for (i, x) in [33.5, 37.0, 40.5].into_iter().enumerate() {
            if (i + j) % 3 == 0 {
                tables.push(round_table(x, y, 3));
            } else {
                tables.push(rect_table(x, y, 4));
            }
        }
    }
    let mut posters = Vec::new();
    let mut seed = 100;
    // North corridor: posters on both sides every 4.5 m.
    let mut x = 2.0;
    while x < 43.0 {
        posters.push(panel(x, 17.0 - t, -90.0, seed));
        if !(5.5..8.5).contains(&x) && !(35.5..38.5).contains(&x) {
            posters.push(panel(x + 2.2, 14.0 + t, 90.0, seed + 1));
        }
        seed += 2;
        x += 4.5;
    }
    // South corridor.
    for x in [18.0, 21.5, 25.0, 28.5] {
        posters.push(panel(x, t, 90.0, seed));
        posters.push(panel(x + 1.5, 3.0 - t, -90.0, seed + 1));
        seed += 2;
    }
    // Halls.
    for (x, y, yaw) in [
        (t, 2.5, 0.0),
        (t, 12.0, 0.0),
        (4.0, 14.0 - t, -90.0),
        (11.0, 14.0 - t, -90.0),
        (16.0 - t, 8.0, 180.0),
        (30.0 + t, 6.0, 0.0),
        (33.0, 14.0 - t, -90.0),
        (41.0, 14.0 - t, -90.0),
        (44.0 - t, 4.0, 180.0),
        (44.0 - t, 10.0, 180.0),
    ] {
        posters.push(panel(x, y, yaw, seed));
        seed += 1;
    }
    let mut boxes = Vec::new();
    // Benches along the north corridor.
    for x in [12.0, 24.0, 30.0] {
        boxes.push(BoxSpec {
            at: [x, 16.6],
            size: [1.6, 0.45],
            yaw_deg: 0.0,
            z: [0.0, 0.45],
            material: Material::new(Texture::Wood, [0.45, 0.3, 0.18]),
        });
    }
    SiteSpec {
        name: "set02".into(),
        map_frame: "map".into(),
        ceiling_height: 3.0,
        light_spacing: [3.0, 3.0],
        floor: Some(Material::new(Texture::Planks, [0.66, 0.5, 0.34])),
        ceiling: None,
        wall: Some(CREAM),
        continuous: false,
        walls,
        tables,
        chairs: vec![],
        pillars: vec![
            PillarSpec {
                at: [8.8, 8.5],
                size: Some([0.5, 0.5]),
                radius: None,
                material: None,
            },
            PillarSpec {
                at: [35.3, 9.0],
                size: None,
                radius: Some(0.3),
                material: None,
            },
            PillarSpec {
                at: [20.0, 15.5],
                size: None,
                radius: Some(0.2),
                material: Some(Material::new(Texture::Metal, [0.6, 0.6, 0.62])),
            },
        ],
        counters: vec![
            CounterSpec {
                at: [1.0, 7.0],
                size: [0.7, 5.0],
                yaw_deg: 0.0,
                height: 1.05,
                material: None,
            },
            CounterSpec {
                at: [43.0, 7.0],
                size: [0.7, 3.0],
                yaw_deg: 0.0,
                height: 1.05,
                material: Some(Material::new(Texture::Wood, [0.6, 0.45, 0.3])),
            },
        ],
        doors: vec![
            door(t, 15.5, 0.0),
            door(16.0 - t, 11.5, 180.0),
            door(30.0 + t, 11.5, 0.0),
            door(23.0, 3.0 + t, 90.0),
            door(44.0 - t, 15.5, 180.0),
        ],
        posters,
        signs: vec![
            sign(t, 7.0, 0.0, 1.9, 31),
            sign(44.0 - t, 7.0, 180.0, 1.9, 32),
            sign(16.0 + t, 1.5, 0.0, 2.2, 33),
            sign(30.0 - t, 1.5, 180.0, 2.2, 34),
            sign(7.0, 17.0 - t, -90.0, 2.3, 35),
            sign(37.0, 17.0 - t, -90.0, 2.3, 36),
        ],
        plants: vec![
            plant(0.5, 0.5),
            plant(15.5, 13.5),
            plant(43.5, 0.5),
            plant(30.5, 13.5),
            plant(18.0, 16.6),
            plant(43.5, 16.5),
        ],
        boxes,
        extras: vec![],
        days: Some(super::day::DaySettings::set02()),
        glazing: vec![],
        route: RouteSpec {
            tables_per_trip: [1, 4],
            ..route([2.0, 7.0])
        },
        sequences: seqs(&[4820, 7805, 6377], &[3]),
    }
}
