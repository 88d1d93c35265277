//! PNG plots drawn with the `image` crate and a built-in 5x7 bitmap font.
//!
//! - [`error_map`]: like the paper's Fig. 6/8, two panels side by side: the
//!   ground-truth positions (map frame, metres, x right, y up, equal aspect)
//!   coloured by position error and by orientation error; errors over
//!   2 m / 45 degrees (the outliers) in yellow, the colour scale spanning
//!   0..2 m and 0..45 degrees.
//! - [`error_curves`]: like Fig. 7, training loss and the eval split's average
//!   median / mean position and orientation errors against the epoch, from
//!   the metrics CSV.

use super::log::EpochRecord;
use super::metrics::SampleError;
use super::TrainError;
use image::{Rgb, RgbImage};
use std::path::Path;

/// Position error above which a sample is an outlier (yellow), metres.
pub const POSITION_OUTLIER_M: f64 = 2.0;
/// Orientation error above which a sample is an outlier (yellow), degrees.
pub const ORIENTATION_OUTLIER_DEG: f64 = 45.0;

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const GREY: Rgb<u8> = Rgb([200, 200, 200]);
const DARK_GREY: Rgb<u8> = Rgb([90, 90, 90]);
const YELLOW: Rgb<u8> = Rgb([255, 215, 0]);
const BLUE: Rgb<u8> = Rgb([31, 90, 200]);
const RED: Rgb<u8> = Rgb([210, 40, 40]);

/// Colour for `t` in [0, 1]: dark blue -> light blue -> magenta -> red (no
/// yellow, which marks outliers).
pub fn colormap(t: f64) -> Rgb<u8> {
    const STOPS: [(f64, [f64; 3]); 4] = [
        (0.0, [10.0, 20.0, 150.0]),
        (0.33, [0.0, 150.0, 255.0]),
        (0.66, [190.0, 40.0, 200.0]),
        (1.0, [215.0, 0.0, 0.0]),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        1.0
    };
    for w in STOPS.windows(2) {
        let ((t0, c0), (t1, c1)) = (w[0], w[1]);
        if t <= t1 {
            let f = (t - t0) / (t1 - t0);
            let c = |i: usize| (c0[i] + f * (c1[i] - c0[i])).round() as u8;
            return Rgb([c(0), c(1), c(2)]);
        }
    }
    Rgb([215, 0, 0])
}

/// 5x7 glyphs, one `u8` per row, bit 4 = leftmost column. Lower case is drawn as upper case.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '/' => [0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '°' => [0x0C, 0x12, 0x12, 0x0C, 0x00, 0x00, 0x00],
        ' ' => [0; 7],
        _ => [0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F],
    }
}

/// A drawing surface with clipping.
struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn new(w: u32, h: u32) -> Self {
        Self {
            img: RgbImage::from_pixel(w, h, WHITE),
        }
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    fn rect(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: Rgb<u8>) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.put(x, y, c);
            }
        }
    }

    fn frame(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: Rgb<u8>) {
        self.rect(x0, y0, w, 1, c);
        self.rect(x0, y0 + h - 1, w, 1, c);
        self.rect(x0, y0, 1, h, c);
        self.rect(x0 + w - 1, y0, 1, h, c);
    }

    fn disc(&mut self, cx: f64, cy: f64, r: f64, c: Rgb<u8>) {
        let (x0, x1) = ((cx - r).floor() as i64, (cx + r).ceil() as i64);
        let (y0, y1) = ((cy - r).floor() as i64, (cy + r).ceil() as i64);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                if dx * dx + dy * dy <= r * r {
                    self.put(x, y, c);
                }
            }
        }
    }

    /// A line `width` pixels thick (square brush).
    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), width: i64, c: Rgb<u8>) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as i64).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
            let (xi, yi) = (x.round() as i64 - width / 2, y.round() as i64 - width / 2);
            self.rect(xi, yi, width, width, c);
        }
    }

    /// Draws text with its top-left corner at (x, y); `scale` pixels per font dot.
    fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb<u8>) {
        for (i, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            let ox = x + i as i64 * 6 * scale;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.rect(ox + col * scale, y + row as i64 * scale, scale, scale, c);
                    }
                }
            }
        }
    }

    fn text_width(s: &str, scale: i64) -> i64 {
        let n = s.chars().count() as i64;
        if n == 0 {
            0
        } else {
            (n * 6 - 1) * scale
        }
    }

    fn text_centered(&mut self, cx: i64, y: i64, s: &str, scale: i64, c: Rgb<u8>) {
        self.text(cx - Self::text_width(s, scale) / 2, y, s, scale, c);
    }

    fn save(&self, path: &Path) -> Result<(), TrainError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
        }
        self.img.save(path)?;
        Ok(())
    }
}

/// Tick positions covering [lo, hi] with a 1-2-5 step, about `n` of them.
fn ticks(lo: f64, hi: f64, n: usize) -> (Vec<f64>, f64) {
    let span = (hi - lo).abs().max(1e-9);
    let raw = span / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() * step;
    let mut v = Vec::new();
    let mut t = first;
    while t <= hi + step * 1e-9 {
        v.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    (v, step)
}

fn tick_label(v: f64, step: f64) -> String {
    if step >= 1.0 {
        format!("{v:.0}")
    } else if step >= 0.1 {
        format!("{v:.1}")
    } else if step >= 0.01 {
        format!("{v:.2}")
    } else {
        format!("{v:.1e}")
    }
}

/// Draws one error-map panel at `(px, py)` of size `(pw, ph)`.
#[allow(clippy::too_many_arguments)]
fn map_panel(
    cv: &mut Canvas,
    (px, py, pw, ph): (i64, i64, i64, i64),
    samples: &[SampleError],
    value: fn(&SampleError) -> f64,
    limit: f64,
    title: &str,
    unit: &str,
    bounds: (f64, f64, f64, f64),
) {
    let (left, top, right, bottom) = (70i64, 46i64, 110i64, 52i64);
    let (ax, ay) = (px + left, py + top);
    let (aw, ah) = (pw - left - right, ph - top - bottom);
    cv.text_centered(px + pw / 2 - 20, py + 12, title, 2, BLACK);
    let (xmin, xmax, ymin, ymax) = bounds;
    let scale = (aw as f64 / (xmax - xmin)).min(ah as f64 / (ymax - ymin));
    let ox = ax as f64 + (aw as f64 - scale * (xmax - xmin)) / 2.0;
    let oy = ay as f64 + (ah as f64 + scale * (ymax - ymin)) / 2.0;
    let to_px = |x: f64, y: f64| (ox + (x - xmin) * scale, oy - (y - ymin) * scale);
    // Axes in the data box actually used.
    let (bx0, by1) = to_px(xmin, ymin);
    let (bx1, by0) = to_px(xmax, ymax);
    let (bx0, by0, bx1, by1) = (
        bx0.round() as i64,
        by0.round() as i64,
        bx1.round() as i64,
        by1.round() as i64,
    );
    let (xt, xs) = ticks(xmin, xmax, 6);
    for t in xt {
        let (x, _) = to_px(t, ymin);
        let x = x.round() as i64;
        cv.rect(x, by0, 1, by1 - by0, Rgb([235, 235, 235]));
        cv.rect(x, by1, 1, 6, BLACK);
        cv.text_centered(x, by1 + 10, &tick_label(t, xs), 1, BLACK);
    }
    let (yt, ys) = ticks(ymin, ymax, 6);
    for t in yt {
        let (_, y) = to_px(xmin, t);
        let y = y.round() as i64;
        cv.rect(bx0, y, bx1 - bx0, 1, Rgb([235, 235, 235]));
        cv.rect(bx0 - 6, y, 6, 1, BLACK);
        let l = tick_label(t, ys);
        cv.text(bx0 - 10 - Canvas::text_width(&l, 1), y - 3, &l, 1, BLACK);
    }
    cv.frame(bx0, by0, bx1 - bx0 + 1, by1 - by0 + 1, DARK_GREY);
    cv.text_centered((bx0 + bx1) / 2, by1 + 24, "X (M)", 1, BLACK);
    cv.text(bx0 - 60, by0 - 14, "Y (M)", 1, BLACK);
    // Points: in-range ones first, outliers (yellow) on top so they stay visible.
    let r = if samples.len() > 3000 { 2.0 } else { 3.0 };
    let mut order: Vec<&SampleError> = samples.iter().collect();
    order.sort_by(|a, b| value(a).total_cmp(&value(b)));
    for s in order {
        let v = value(s);
        let c = if v > limit {
            YELLOW
        } else {
            colormap(v / limit)
        };
        let (x, y) = to_px(s.truth.x, s.truth.y);
        cv.disc(x, y, r, c);
    }
    // Colour bar 0..limit with the outlier swatch above it.
    let (cx, cw) = (px + pw - right + 26, 16i64);
    let (cy0, cy1) = (ay + 30, ay + ah);
    for y in cy0..cy1 {
        let t = (cy1 - 1 - y) as f64 / (cy1 - cy0 - 1).max(1) as f64;
        cv.rect(cx, y, cw, 1, colormap(t));
    }
    cv.frame(cx - 1, cy0 - 1, cw + 2, cy1 - cy0 + 2, DARK_GREY);
    cv.rect(cx, ay, cw, 16, YELLOW);
    cv.frame(cx - 1, ay - 1, cw + 2, 18, DARK_GREY);
    cv.text(cx + cw + 5, ay + 5, &format!(">{limit:.0}"), 1, BLACK);
    let (bt, bs) = ticks(0.0, limit, 5);
    for t in bt {
        let y = cy1 - 1 - ((t / limit) * (cy1 - cy0 - 1) as f64).round() as i64;
        cv.rect(cx + cw, y, 4, 1, BLACK);
        cv.text(cx + cw + 7, y - 3, &tick_label(t, bs), 1, BLACK);
    }
    cv.text_centered(cx + cw / 2, cy1 + 12, unit, 1, BLACK);
}

/// Writes the two-panel error map of `samples` (one sequence, usually) to `path`.
/// `title` goes above (e.g. the model variant and sequence name).
pub fn error_map(samples: &[SampleError], title: &str, path: &Path) -> Result<(), TrainError> {
    if samples.is_empty() {
        return Err(TrainError::Invalid("no samples to plot".into()));
    }
    let finite = samples
        .iter()
        .filter(|s| s.truth.x.is_finite() && s.truth.y.is_finite());
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for s in finite {
        xmin = xmin.min(s.truth.x);
        xmax = xmax.max(s.truth.x);
        ymin = ymin.min(s.truth.y);
        ymax = ymax.max(s.truth.y);
    }
    if xmin > xmax {
        return Err(TrainError::Invalid(
            "no finite ground-truth positions".into(),
        ));
    }
    // At least 2 m across, so a robot standing still is not blown up into noise.
    let grow = |lo: f64, hi: f64| {
        let (c, half) = ((lo + hi) / 2.0, ((hi - lo) / 2.0).max(1.0));
        (c - half, c + half)
    };
    let ((xmin, xmax), (ymin, ymax)) = (grow(xmin, xmax), grow(ymin, ymax));
    let pad = 0.05 * (xmax - xmin).max(ymax - ymin);
    let bounds = (xmin - pad, xmax + pad, ymin - pad, ymax + pad);
    let (w, h) = (1400i64, 700i64);
    let mut cv = Canvas::new(w as u32, h as u32);
    cv.text_centered(w / 2, 10, title, 2, BLACK);
    let n = samples.len();
    let pos_out = samples
        .iter()
        .filter(|s| s.position_m > POSITION_OUTLIER_M)
        .count();
    let ori_out = samples
        .iter()
        .filter(|s| s.orientation_deg > ORIENTATION_OUTLIER_DEG)
        .count();
    map_panel(
        &mut cv,
        (0, 30, w / 2, h - 30),
        samples,
        |s| s.position_m,
        POSITION_OUTLIER_M,
        &format!("POSITION ERROR ({pos_out}/{n} > 2 M)"),
        "M",
        bounds,
    );
    map_panel(
        &mut cv,
        (w / 2, 30, w / 2, h - 30),
        samples,
        |s| s.orientation_deg,
        ORIENTATION_OUTLIER_DEG,
        &format!("ORIENTATION ERROR ({ori_out}/{n} > 45°)"),
        "DEG",
        bounds,
    );
    cv.rect(w / 2, 40, 1, h - 60, GREY);
    cv.save(path)
}

/// Writes the sparsification plot of `fusionloc eval` on a model with the
/// uncertainty head: for position and orientation, the mean error of the
/// kept predictions (normalised by the mean over all) against the percentage
/// removed, least certain first (blue) and largest error first (the oracle,
/// red); AUSE is the area between them.
pub fn sparsification(
    report: &super::uncertainty::UncertaintyReport,
    title: &str,
    path: &Path,
) -> Result<(), TrainError> {
    let (w, h) = (1200i64, 520i64);
    let mut cv = Canvas::new(w as u32, h as u32);
    cv.text_centered(w / 2, 10, title, 2, BLACK);
    let pw = w / 2;
    for (i, (name, c)) in [
        ("POSITION", &report.position),
        ("ORIENTATION", &report.orientation),
    ]
    .iter()
    .enumerate()
    {
        let pts = |v: &[f64]| -> Vec<(f64, f64)> {
            c.removed
                .iter()
                .zip(v)
                .map(|(r, e)| (100.0 * r, *e))
                .collect()
        };
        curve_panel(
            &mut cv,
            (i as i64 * pw, 36, pw, h - 36),
            &format!("{name} (AUSE {:.3})", c.ause),
            &[
                ("BY SCORE", BLUE, pts(&c.by_score)),
                ("ORACLE", RED, pts(&c.oracle)),
            ],
            (0.0, 100.0 * c.removed.last().copied().unwrap_or(0.0)),
            "PERCENT REMOVED",
        );
    }
    cv.save(path)
}

/// A named, coloured series of (epoch, value) points.
type Series<'a> = (&'a str, Rgb<u8>, Vec<(f64, f64)>);

/// One curve panel: several named series of (epoch, value).
fn curve_panel(
    cv: &mut Canvas,
    (px, py, pw, ph): (i64, i64, i64, i64),
    title: &str,
    series: &[Series<'_>],
    x_range: (f64, f64),
    x_label: &str,
) {
    let (left, top, right, bottom) = (64i64, 40i64, 20i64, 56i64);
    let (ax, ay, aw, ah) = (px + left, py + top, pw - left - right, ph - top - bottom);
    cv.text_centered(px + pw / 2, py + 10, title, 2, BLACK);
    let vals: Vec<f64> = series
        .iter()
        .flat_map(|(_, _, s)| s.iter().map(|p| p.1))
        .filter(|v| v.is_finite())
        .collect();
    cv.frame(ax, ay, aw, ah, DARK_GREY);
    if vals.is_empty() {
        cv.text_centered(ax + aw / 2, ay + ah / 2, "NO DATA", 2, DARK_GREY);
        return;
    }
    let lo = vals.iter().cloned().fold(f64::MAX, f64::min).min(0.0);
    let hi = vals.iter().cloned().fold(f64::MIN, f64::max);
    let hi = if hi - lo < 1e-9 {
        lo + 1.0
    } else {
        hi + 0.05 * (hi - lo)
    };
    let (x0, x1) = x_range;
    let x1 = if x1 - x0 < 1e-9 { x0 + 1.0 } else { x1 };
    let to_px = |x: f64, y: f64| {
        (
            ax as f64 + (x - x0) / (x1 - x0) * (aw - 1) as f64,
            (ay + ah - 1) as f64 - (y - lo) / (hi - lo) * (ah - 1) as f64,
        )
    };
    let (yt, ys) = ticks(lo, hi, 5);
    for t in yt {
        let (_, y) = to_px(x0, t);
        let y = y.round() as i64;
        cv.rect(ax + 1, y, aw - 2, 1, Rgb([235, 235, 235]));
        cv.rect(ax - 6, y, 6, 1, BLACK);
        let l = tick_label(t, ys);
        cv.text(ax - 10 - Canvas::text_width(&l, 1), y - 3, &l, 1, BLACK);
    }
    // Epochs are integers: never a tick step below 1.
    let (xt, xs) = match ticks(x0, x1, 6) {
        (_, s) if s < 1.0 => (
            (x0.ceil() as i64..=x1.floor() as i64)
                .map(|e| e as f64)
                .collect(),
            1.0,
        ),
        t => t,
    };
    for t in xt {
        let (x, _) = to_px(t, lo);
        let x = x.round() as i64;
        cv.rect(x, ay + ah, 1, 6, BLACK);
        cv.text_centered(x, ay + ah + 10, &tick_label(t, xs.max(1.0)), 1, BLACK);
    }
    cv.text_centered(ax + aw / 2, ay + ah + 26, x_label, 1, BLACK);
    for (i, (name, c, pts)) in series.iter().enumerate() {
        let pts: Vec<(f64, f64)> = pts.iter().filter(|p| p.1.is_finite()).copied().collect();
        for w in pts.windows(2) {
            cv.line(to_px(w[0].0, w[0].1), to_px(w[1].0, w[1].1), 2, *c);
        }
        for p in &pts {
            let (x, y) = to_px(p.0, p.1);
            cv.disc(x, y, 3.0, *c);
        }
        // Legend below the axis.
        let lx = ax + i as i64 * 120;
        let ly = ay + ah + 40;
        cv.rect(lx, ly + 2, 18, 3, *c);
        cv.text(lx + 24, ly, name, 1, BLACK);
    }
}

/// Writes the training curves (loss; eval position and orientation error) from
/// the metrics CSV records to `path`.
pub fn error_curves(records: &[EpochRecord], title: &str, path: &Path) -> Result<(), TrainError> {
    if records.is_empty() {
        return Err(TrainError::Invalid("no epochs to plot".into()));
    }
    let (w, h) = (1500i64, 520i64);
    let mut cv = Canvas::new(w as u32, h as u32);
    cv.text_centered(w / 2, 10, title, 2, BLACK);
    let x0 = records.iter().map(|r| r.epoch).min().unwrap_or(0) as f64;
    let x1 = records.iter().map(|r| r.epoch).max().unwrap_or(1) as f64;
    let x_range = (x0.clamp(0.0, 1.0), x1);
    let loss: Vec<(f64, f64)> = records.iter().map(|r| (r.epoch as f64, r.loss)).collect();
    let ev = |f: fn(&EpochRecord) -> Option<f64>| -> Vec<(f64, f64)> {
        records
            .iter()
            .filter_map(|r| f(r).map(|v| (r.epoch as f64, v)))
            .collect()
    };
    let pw = w / 3;
    curve_panel(
        &mut cv,
        (0, 36, pw, h - 36),
        "TRAINING LOSS",
        &[("LOSS", BLACK, loss)],
        x_range,
        "EPOCH",
    );
    curve_panel(
        &mut cv,
        (pw, 36, pw, h - 36),
        "POSITION ERROR (M)",
        &[
            ("MEDIAN", BLUE, ev(|r| r.eval.map(|e| e.median_position_m))),
            ("MEAN", RED, ev(|r| r.eval.map(|e| e.mean_position_m))),
        ],
        x_range,
        "EPOCH",
    );
    curve_panel(
        &mut cv,
        (2 * pw, 36, pw, h - 36),
        "ORIENTATION ERROR (DEG)",
        &[
            (
                "MEDIAN",
                BLUE,
                ev(|r| r.eval.map(|e| e.median_orientation_deg)),
            ),
            ("MEAN", RED, ev(|r| r.eval.map(|e| e.mean_orientation_deg))),
        ],
        x_range,
        "EPOCH",
    );
    cv.save(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::Pose2;
    use crate::train::metrics::ErrorStats;

    #[test]
    fn colormap_ends_and_no_yellow() {
        assert_eq!(colormap(0.0), Rgb([10, 20, 150]));
        assert_eq!(colormap(1.0), Rgb([215, 0, 0]));
        for i in 0..=100 {
            let c = colormap(i as f64 / 100.0);
            // Yellow = high red and high green, low blue: never produced.
            assert!(!(c.0[0] > 150 && c.0[1] > 150 && c.0[2] < 100), "{c:?}");
        }
    }

    #[test]
    fn ticks_are_nice() {
        let (t, s) = ticks(0.0, 10.0, 5);
        assert_eq!(s, 2.0);
        assert_eq!(t, vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let (t, _) = ticks(-0.3, 0.35, 6);
        assert!(t.contains(&0.0));
    }

    #[test]
    fn error_map_colours_outliers_yellow() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("map.png");
        let mut samples = Vec::new();
        for i in 0..50 {
            let t = Pose2::new(i as f64 * 0.2, (i as f64 * 0.3).sin() * 3.0, 0.1 * i as f64);
            let pred = Pose2::new(t.x + 0.05 * i as f64, t.y, t.theta + 0.02 * i as f64);
            samples.push(SampleError::new("seq-03", &i.to_string(), t, pred));
        }
        error_map(&samples, "TEST SEQ-03", &p).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1400, 700));
        let yellow = img.pixels().filter(|px| **px == YELLOW).count();
        // Two swatches (2 x 16 x 16) plus the outlier discs of both panels.
        assert!(yellow > 2 * 16 * 16 + 50, "{yellow}");
        let coloured = img
            .pixels()
            .filter(|px| px.0[2] > 140 && px.0[0] < 60)
            .count();
        assert!(coloured > 100);
        assert!(error_map(&[], "x", &p).is_err());
    }

    #[test]
    fn curves_written() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/curves.png");
        let recs: Vec<EpochRecord> = (1..=20)
            .map(|e| EpochRecord {
                epoch: e,
                loss: 3.0 / e as f64,
                loss_position: 1.0,
                loss_orientation: 1.0,
                beta: 0.0,
                gamma: -3.0,
                lr: 1e-4,
                samples_per_s: 10.0,
                eval: (e % 5 == 0).then_some(ErrorStats {
                    median_position_m: 2.0 / e as f64,
                    mean_position_m: 3.0 / e as f64,
                    median_orientation_deg: 40.0 / e as f64,
                    mean_orientation_deg: 60.0 / e as f64,
                }),
            })
            .collect();
        error_curves(&recs, "CURVES", &p).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (1500, 520));
        assert!(img.pixels().filter(|px| **px == RED).count() > 100);
        assert!(img.pixels().filter(|px| **px == BLUE).count() > 100);
        assert!(error_curves(&[], "x", &p).is_err());
    }
}
