//! `fusionloc sim preview`: the floor plan with the planned trajectories
//! coloured by sequence (like the paper's Fig. 4) above a strip of sample
//! camera images with their scans (like Fig. 5). Drawn pixel by pixel with a
//! tiny built-in 3x5 bitmap font.

use super::generate::{plan, GenerateOptions};
use super::world::Texture;
use super::{mix_seed, SimError, Simulator, Site};
use image::{Rgb, RgbImage};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const SEQ_COLORS: [[u8; 3]; 10] = [
    [230, 25, 75],
    [60, 180, 75],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 200, 200],
    [240, 50, 230],
    [150, 150, 20],
    [0, 0, 128],
    [128, 0, 0],
];

/// Colour of sequence `i` in the preview.
pub fn sequence_color(i: usize) -> [u8; 3] {
    SEQ_COLORS[i % SEQ_COLORS.len()]
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, Rgb(c));
    }
}

fn fill_rect(img: &mut RgbImage, x0: i64, y0: i64, w: i64, h: i64, c: [u8; 3]) {
    for y in y0..y0 + h {
        for x in x0..x0 + w {
            put(img, x, y, c);
        }
    }
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: [u8; 3], thick: i64) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let x = (a.0 + (b.0 - a.0) * t).round() as i64;
        let y = (a.1 + (b.1 - a.1) * t).round() as i64;
        fill_rect(img, x - thick / 2, y - thick / 2, thick, thick, c);
    }
}

/// 3x5 glyphs, one row per entry, bit 2 = left column.
fn glyph(ch: char) -> [u8; 5] {
    match ch.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 3, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 2, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [7, 4, 4, 4, 7],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [7, 4, 5, 5, 7],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 7],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [7, 5, 5, 5, 7],
        'P' => [7, 5, 7, 4, 4],
        'Q' => [7, 5, 5, 7, 1],
        'R' => [7, 5, 6, 5, 5],
        'S' => [7, 4, 7, 1, 7],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '-' => [0, 0, 7, 0, 0],
        '.' => [0, 0, 0, 0, 2],
        ':' => [0, 2, 0, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        _ => [0, 0, 0, 0, 0],
    }
}

/// Draws text with the 3x5 font at `scale` pixels per font pixel.
pub fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: i64, c: [u8; 3]) {
    for (k, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        let ox = x + k as i64 * 4 * scale;
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    fill_rect(
                        img,
                        ox + col * scale,
                        y + row as i64 * scale,
                        scale,
                        scale,
                        c,
                    );
                }
            }
        }
    }
}

fn footprint_color(p: &super::world::Prism) -> [u8; 3] {
    let m = if p.z1 > 2.0 { &p.side } else { &p.cap };
    let c = m.color;
    let k = match m.texture {
        Texture::Poster | Texture::Sign => return [90, 90, 90],
        _ => 255.0,
    };
    let to = |v: f32| (v * k).clamp(0.0, 255.0) as u8;
    if p.z1 > 2.0 && p.z0 <= 0.0 {
        // Walls and pillars: darkened.
        return [to(c[0] * 0.45), to(c[1] * 0.45), to(c[2] * 0.45)];
    }
    [to(c[0]), to(c[1]), to(c[2])]
}

/// One frame of the strip under the map: where, who is around, in what light.
struct StripFrame {
    pose: crate::sensor::Pose2,
    people: Vec<super::people::Person>,
    light: super::light::Lighting,
    color: usize,
    noise_stream: u64,
}

/// Renders the preview image.
pub fn preview(
    site: &Site,
    opts: &GenerateOptions,
    samples_in_strip: usize,
) -> Result<RgbImage, SimError> {
    let planned = plan(site, opts)?;
    let n_strip = samples_in_strip.clamp(1, 8);
    let all: Vec<(usize, &super::generate::PlannedSample)> = planned
        .iter()
        .enumerate()
        .flat_map(|(si, s)| s.samples.iter().map(move |x| (si, x)))
        .collect();
    let strip: Vec<StripFrame> = (0..n_strip)
        .filter(|_| !all.is_empty())
        .map(|k| {
            let idx = ((k * 2 + 1) * all.len()) / (2 * n_strip);
            let (si, s) = all[idx.min(all.len() - 1)];
            StripFrame {
                pose: s.pose,
                people: s.people.clone(),
                light: s.light.clone(),
                color: si,
                noise_stream: idx as u64,
            }
        })
        .collect();
    let seqs: Vec<(usize, &super::generate::PlannedSequence)> =
        planned.iter().enumerate().collect();
    let title = format!(
        "SITE {}  SEED {}  PEOPLE {}",
        site.spec.name, opts.seed, opts.people
    );
    Ok(panel(site, opts, &seqs, &strip, &[], &title))
}

/// The same site on two days side by side (`sim preview --days A,B`): each
/// half is that day's map (its furniture, the trajectories of its
/// sequences, the people of one moment: seated orange, standing blue) over
/// camera frames and scans from the same poses on both days (taken from
/// day `a`'s samples), each in its own day's light and crowd.
pub fn preview_days(
    site: &Site,
    opts: &GenerateOptions,
    days: [u32; 2],
    samples_in_strip: usize,
) -> Result<RgbImage, SimError> {
    let last = days[0].max(days[1]) as usize;
    if days[0] == 0 || days[1] == 0 || days[0] == days[1] {
        return Err(SimError::Options(format!(
            "preview days {days:?} must be two different days from 1"
        )));
    }
    let o = GenerateOptions {
        days: opts.days.max(last),
        anywhere: 0,
        ..opts.clone()
    };
    let planned = plan(site, &o)?;
    let n_strip = samples_in_strip.clamp(1, 8);
    let of_day = |d: u32| -> Vec<(usize, &super::generate::PlannedSequence)> {
        planned
            .iter()
            .enumerate()
            .filter(|(_, p)| p.day == d && !p.samples.is_empty())
            .collect()
    };
    let (da, db) = (of_day(days[0]), of_day(days[1]));
    let samples = |v: &[(usize, &super::generate::PlannedSequence)]| -> Vec<(usize, super::generate::PlannedSample)> {
        v.iter()
            .flat_map(|(si, p)| p.samples.iter().map(move |s| (*si, s.clone())))
            .collect()
    };
    let (sa, sb) = (samples(&da), samples(&db));
    if sa.is_empty() || sb.is_empty() {
        return Err(SimError::Options(format!(
            "no samples on day {} or {} (train sequences run on days 1..N-1, eval ones on day N)",
            days[0], days[1]
        )));
    }
    let pick = |v: &[(usize, super::generate::PlannedSample)], k: usize| {
        let idx = ((k * 2 + 1) * v.len()) / (2 * n_strip);
        v[idx.min(v.len() - 1)].clone()
    };
    let mut strips: [Vec<StripFrame>; 2] = [Vec::new(), Vec::new()];
    for k in 0..n_strip {
        let (si, a) = pick(&sa, k);
        let (_, b) = pick(&sb, k);
        let near = |ps: &[super::people::Person]| {
            ps.iter()
                .filter(|p| (p.x as f64 - a.pose.x).hypot(p.y as f64 - a.pose.y) > 0.6)
                .cloned()
                .collect::<Vec<_>>()
        };
        strips[0].push(StripFrame {
            pose: a.pose,
            people: a.people.clone(),
            light: a.light.clone(),
            color: si,
            noise_stream: k as u64,
        });
        strips[1].push(StripFrame {
            pose: a.pose,
            people: near(&b.people),
            light: b.light.clone(),
            color: si,
            noise_stream: k as u64,
        });
    }
    let site_of = |v: &[(usize, &super::generate::PlannedSequence)]| -> Site {
        v.first()
            .and_then(|(_, p)| p.site.as_ref().map(|s| (**s).clone()))
            .unwrap_or_else(|| site.clone())
    };
    let moment = |v: &[(usize, super::generate::PlannedSample)]| v[v.len() / 2].1.people.clone();
    let pa = panel(
        &site_of(&da),
        &o,
        &da,
        &strips[0],
        &moment(&sa),
        &format!("{} DAY {}", site.spec.name, days[0]),
    );
    let pb = panel(
        &site_of(&db),
        &o,
        &db,
        &strips[1],
        &moment(&sb),
        &format!("{} DAY {}  SAME POSES", site.spec.name, days[1]),
    );
    let mut img = RgbImage::from_pixel(
        pa.width() + pb.width() + 4,
        pa.height().max(pb.height()),
        Rgb([120, 120, 120]),
    );
    image::imageops::overlay(&mut img, &pa, 0, 0);
    image::imageops::overlay(&mut img, &pb, pa.width() as i64 + 4, 0);
    Ok(img)
}

fn panel(
    site: &Site,
    opts: &GenerateOptions,
    planned: &[(usize, &super::generate::PlannedSequence)],
    strip: &[StripFrame],
    people: &[super::people::Person],
    title: &str,
) -> RgbImage {
    let b = site.world.bounds;
    let (mw, mh) = ((b[2] - b[0]) as f64, (b[3] - b[1]) as f64);
    let ppm = (1100.0 / mw).min(700.0 / mh).clamp(4.0, 80.0);
    let margin = 20i64;
    let map_w = (mw * ppm).ceil() as i64;
    let map_h = (mh * ppm).ceil() as i64;
    let thumb_w = 210i64;
    let thumb_h = 120i64;
    let n_strip = strip.len().max(1) as i64;
    let strip_w = n_strip * (thumb_w + 10);
    let legend_rows = {
        let mut rows = 1i64;
        let mut lx = margin;
        for (_, seq) in planned {
            let w = 16 + (seq.name.len() as i64 + 12) * 8 + 14;
            if lx + w > map_w.max(strip_w) + margin {
                rows += 1;
                lx = margin;
            }
            lx += w;
        }
        rows
    };
    let legend_h = 16 * legend_rows + 8;
    let width = (map_w.max(strip_w) + 2 * margin).max(300);
    let height = margin + 16 + map_h + 10 + legend_h + thumb_h * 2 + 40 + margin;
    let mut img = RgbImage::from_pixel(width as u32, height as u32, Rgb([250, 250, 248]));
    text(&mut img, margin, 6, title, 2, [20, 20, 20]);
    let top = margin + 16;
    // Map pixel of a world point (y up in the world, down in the image).
    let to_px = |x: f64, y: f64| -> (f64, f64) {
        (
            margin as f64 + (x - b[0] as f64) * ppm,
            (top + map_h) as f64 - (y - b[1] as f64) * ppm,
        )
    };
    fill_rect(&mut img, margin, top, map_w, map_h, [236, 233, 226]);
    // Footprints, lowest first so table tops cover their legs.
    let mut order: Vec<usize> = (0..site.world.prisms.len()).collect();
    order.sort_by(|&a, &c| site.world.prisms[a].z1.total_cmp(&site.world.prisms[c].z1));
    for i in order {
        let p = &site.world.prisms[i];
        let bb = p.shape.aabb();
        let (x0, y1) = to_px(bb[0] as f64, bb[1] as f64);
        let (x1, y0) = to_px(bb[2] as f64, bb[3] as f64);
        let col = footprint_color(p);
        for py in y0.floor() as i64..=y1.ceil() as i64 {
            for px in x0.floor() as i64..=x1.ceil() as i64 {
                let wx = b[0] as f64 + (px as f64 + 0.5 - margin as f64) / ppm;
                let wy = b[1] as f64 + ((top + map_h) as f64 - py as f64 - 0.5) / ppm;
                if p.shape.contains(wx as f32, wy as f32, 0.0) {
                    put(&mut img, px, py, col);
                }
            }
        }
    }
    // Trajectories.
    for (si, seq) in planned {
        let c = sequence_color(*si);
        for w in seq.samples.windows(2) {
            let a = to_px(w[0].pose.x, w[0].pose.y);
            let bpt = to_px(w[1].pose.x, w[1].pose.y);
            line(&mut img, a, bpt, c, 2);
        }
    }
    // People of one moment.
    for p in people {
        let c = match p.posture {
            super::people::Posture::Seated => [240, 140, 20],
            super::people::Posture::Standing => [30, 90, 220],
        };
        let m = to_px(p.x as f64, p.y as f64);
        let r = (0.2 * ppm).max(2.0) as i64;
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= r * r {
                    put(&mut img, m.0 as i64 + dx, m.1 as i64 + dy, c);
                }
            }
        }
    }
    // Home.
    let h = to_px(site.home[0] as f64, site.home[1] as f64);
    fill_rect(&mut img, h.0 as i64 - 4, h.1 as i64 - 4, 9, 9, [0, 0, 0]);
    // Legend.
    let ly = top + map_h + 8;
    let mut lx = margin;
    let mut row_y = ly;
    for (si, seq) in planned {
        let c = sequence_color(*si);
        let label = format!(
            "{} {} {}",
            seq.name,
            seq.split.to_uppercase(),
            seq.samples.len()
        );
        let w = 16 + (seq.name.len() as i64 + 12) * 8 + 14;
        if lx + w > map_w.max(strip_w) + margin {
            row_y += 16;
            lx = margin;
        }
        fill_rect(&mut img, lx, row_y, 12, 10, c);
        text(&mut img, lx + 16, row_y, &label, 2, [30, 30, 30]);
        lx += w;
    }
    let mut sim = Simulator::with_sensors(site.clone(), opts.camera.clone(), opts.lidar.clone());
    sim.camera_noise = opts.camera_noise.clone();
    sim.lidar_noise = opts.lidar_noise.clone();
    let sy = ly + legend_h;
    for (k, f) in strip.iter().enumerate() {
        let k = k as i64;
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(opts.seed, 7, f.noise_stream));
        let frame = sim.render_camera_lit(&f.pose, &f.people, &f.light, Some(&mut rng));
        let scan = sim.scan_with(&f.pose, &f.people, Some(&mut rng));
        let thumb = image::imageops::resize(
            &frame,
            thumb_w as u32,
            thumb_h as u32,
            image::imageops::FilterType::Triangle,
        );
        let x0 = margin + k * (thumb_w + 10);
        image::imageops::overlay(&mut img, &thumb, x0, sy);
        let c = sequence_color(f.color);
        fill_rect(&mut img, x0, sy + thumb_h, thumb_w, 3, c);
        // Scan, robot frame: forward up, 6 m across the half width.
        let sy2 = sy + thumb_h + 6;
        fill_rect(&mut img, x0, sy2, thumb_w, thumb_h, [20, 22, 28]);
        let (cx, cy) = (x0 + thumb_w / 2, sy2 + thumb_h / 2);
        let spp = (thumb_h as f64 / 2.0) / 6.0;
        for p in scan.points() {
            let px = cx as f64 - p[1] as f64 * spp;
            let py = cy as f64 - p[0] as f64 * spp;
            if px >= x0 as f64
                && px < (x0 + thumb_w) as f64
                && py >= sy2 as f64
                && py < (sy2 + thumb_h) as f64
            {
                put(&mut img, px as i64, py as i64, [120, 255, 140]);
            }
        }
        fill_rect(&mut img, cx - 2, cy - 2, 5, 5, [255, 80, 80]);
        text(
            &mut img,
            x0 + 3,
            sy2 + 3,
            &format!("{}", k + 1),
            2,
            [255, 255, 255],
        );
        text(
            &mut img,
            x0 + 3,
            sy + 3,
            &format!("{}", k + 1),
            2,
            [255, 255, 255],
        );
        // Mark the sample on the map.
        let m = to_px(f.pose.x, f.pose.y);
        let (dx, dy) = (
            f.pose.theta.cos() * 0.6 * ppm,
            -f.pose.theta.sin() * 0.6 * ppm,
        );
        line(&mut img, m, (m.0 + dx, m.1 + dy), [0, 0, 0], 2);
        fill_rect(&mut img, m.0 as i64 - 3, m.1 as i64 - 3, 7, 7, [0, 0, 0]);
        text(
            &mut img,
            m.0 as i64 + 5,
            m.1 as i64 - 12,
            &format!("{}", k + 1),
            2,
            [0, 0, 0],
        );
    }
    img
}
