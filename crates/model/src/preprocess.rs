//! Preprocessing owned by the model config, so the trainer and the server can
//! never disagree about what the network sees.
//!
//! Image: short side resized to `image_size` (bilinear), an `image_size`^2
//! crop (centre at inference, random offset in training), RGB scaled to [0, 1]
//! and normalised with ImageNet mean/std, laid out CHW.
//!
//! Scan: the `LaserScan`'s valid returns (NaN, inf and out-of-range dropped)
//! as robot-frame points in metres, brought to exactly `num_points` points:
//! with `M` valid returns, point `i` is return `floor(i * M / num_points)`
//! (an even, deterministic subsample when `M >= num_points`, a repeat of
//! returns when `M < num_points`). The same scan always gives the same points.

use crate::sensor::{LaserScan, ScanError};
use image::RgbImage;
use serde::{Deserialize, Serialize};

mod resize;

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreprocessConfig {
    /// S: the short side is resized to S, then an S x S crop is taken.
    pub image_size: usize,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// Points per scan fed to the scan branch.
    pub num_points: usize,
    /// Fewest valid returns a scan must have to be accepted.
    pub min_valid_points: usize,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        Self {
            image_size: 256,
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
            num_points: 1024,
            min_valid_points: 16,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PreprocessError {
    #[error("invalid scan: {0}")]
    Scan(#[from] ScanError),
    #[error("invalid scan: only {found} valid returns, at least {needed} needed")]
    TooFewPoints { found: usize, needed: usize },
    #[error("invalid image: {width}x{height} is too small")]
    ImageTooSmall { width: u32, height: u32 },
}

/// Where the square crop is taken, after the short-side resize.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Crop {
    Center,
    /// Offsets as fractions in [0, 1] of the free room along x and y.
    At {
        fx: f32,
        fy: f32,
    },
}

/// One sample ready for the network.
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedSample {
    /// `3 * S * S` normalised floats, CHW.
    pub image: Vec<f32>,
    /// `num_points * 2` floats, `(x, y)` pairs in metres, robot frame.
    pub points: Vec<f32>,
}

/// The size an image of `w` x `h` gets when its short side is resized to
/// `s` pixels, keeping the aspect ratio (rounded to the nearest pixel).
fn short_side_dims(w: u32, h: u32, s: usize) -> (u32, u32) {
    let s = s as u32;
    if w <= h {
        (
            s,
            ((h as u64 * s as u64 + w as u64 / 2) / w as u64).max(s as u64) as u32,
        )
    } else {
        (
            ((w as u64 * s as u64 + h as u64 / 2) / h as u64).max(s as u64) as u32,
            s,
        )
    }
}

/// Resizes so that the short side is `s` pixels, keeping the aspect ratio
/// (`image`'s separable triangle filter). The reference for
/// [`resize_crop`], which gives the same bytes for the crop only.
pub fn resize_short_side(img: &RgbImage, s: usize) -> RgbImage {
    let (w, h) = img.dimensions();
    let (nw, nh) = short_side_dims(w, h, s);
    if (nw, nh) == (w, h) {
        return img.clone();
    }
    image::imageops::resize(img, nw, nh, image::imageops::FilterType::Triangle)
}

/// The top-left corner of an `s` x `s` crop of a `w` x `h` image.
fn crop_origin(w: u32, h: u32, s: u32, crop: Crop) -> (u32, u32) {
    let (rx, ry) = (w.saturating_sub(s), h.saturating_sub(s));
    match crop {
        Crop::Center => (rx / 2, ry / 2),
        Crop::At { fx, fy } => (
            (fx.clamp(0.0, 1.0) * rx as f32).round() as u32,
            (fy.clamp(0.0, 1.0) * ry as f32).round() as u32,
        ),
    }
}

/// Takes an `s` x `s` crop of an image whose sides are both at least `s`.
pub fn crop_square(img: &RgbImage, s: usize, crop: Crop) -> RgbImage {
    let (w, h) = img.dimensions();
    let s = s as u32;
    let (x, y) = crop_origin(w, h, s, crop);
    image::imageops::crop_imm(img, x, y, s.min(w), s.min(h)).to_image()
}

/// The taps of `image`'s triangle filter for output pixels `out` of an axis
/// resized from `src` to `dst` pixels: per output pixel, its first source
/// pixel and normalised weights. Computed exactly as `image::imageops::resize`
/// does (same f32 operations in the same order), so sums over these taps
/// reproduce its values bit for bit.
fn triangle_taps(src: u32, dst: u32, out: std::ops::Range<u32>) -> Vec<(usize, Vec<f32>)> {
    let ratio = src as f32 / dst as f32;
    let sratio = if ratio < 1.0 { 1.0 } else { ratio };
    let support = sratio; // the triangle's support, 1.0, times sratio
    out.map(|o| {
        let input = (o as f32 + 0.5) * ratio;
        let left = ((input - support).floor() as i64).clamp(0, src as i64 - 1);
        let right = ((input + support).ceil() as i64).clamp(left + 1, src as i64);
        let input = input - 0.5;
        let mut ws = Vec::with_capacity((right - left) as usize);
        let mut sum = 0.0f32;
        for i in left..right {
            let x = (i as f32 - input) / sratio;
            let w = if x.abs() < 1.0 { 1.0 - x.abs() } else { 0.0 };
            ws.push(w);
            sum += w;
        }
        for w in ws.iter_mut() {
            *w /= sum;
        }
        // Taps of weight 0 at either end add `p * 0 = +0` to a sum of
        // non-negative terms, which changes no value: drop them (the
        // triangle leaves one on most pixels when upscaling).
        let lead = ws.iter().take_while(|w| **w == 0.0).count();
        let trail = ws[lead..].iter().rev().take_while(|w| **w == 0.0).count();
        ws.truncate(ws.len() - trail);
        ws.drain(..lead);
        (left as usize + lead, ws)
    })
    .collect()
}

/// The kernel plan of `resize_crop(img, s, crop)`; `None` when the frame
/// needs no resize (its short side is `s` already) or is empty: a plain crop.
fn resize_plan(w: u32, h: u32, s: usize, crop: Crop) -> Option<resize::Plan> {
    let (nw, nh) = short_side_dims(w, h, s);
    if (nw, nh) == (w, h) || w == 0 || h == 0 {
        return None;
    }
    let su = s as u32;
    let (x0, y0) = crop_origin(nw, nh, su, crop);
    let (cw, ch) = (su.min(nw), su.min(nh));
    Some(resize::Plan::new(
        triangle_taps(w, nw, x0..x0 + cw),
        triangle_taps(h, nh, y0..y0 + ch),
    ))
}

/// `crop_square(&resize_short_side(img, s), s, crop)`, computing only the
/// crop: the same bytes (tested against that reference), at a fraction of
/// the work. `image`'s resize runs a vertical pass over every column into
/// an RGBA f32 image, then a horizontal pass over every output column with
/// per-pixel accessors; here each output row's vertical pass covers only the
/// source columns the crop reads, and the horizontal pass only the crop's
/// columns, 8 at a time with AVX2 (`resize.rs`). The arithmetic per value
/// is the reference's (f32 multiply then add, taps in the same order, clamp
/// to 0..=255, round half away from zero).
pub fn resize_crop(img: &RgbImage, s: usize, crop: Crop) -> RgbImage {
    let (w, h) = img.dimensions();
    let Some(plan) = resize_plan(w, h, s, crop) else {
        return crop_square(&resize_short_side(img, s), s, crop);
    };
    let (cw, ch) = plan.dims();
    let mut out = vec![0u8; cw * ch * 3];
    plan.run(img.as_raw(), w as usize * 3, resize::Output::Rgb8(&mut out));
    RgbImage::from_raw(cw as u32, ch as u32, out)
        .unwrap_or_else(|| crop_square(&resize_short_side(img, s), s, crop))
}

impl PreprocessConfig {
    /// Normalises an already cropped `S x S` RGB image into CHW floats.
    pub fn normalize(&self, img: &RgbImage) -> Vec<f32> {
        let (w, h) = img.dimensions();
        let plane = (w * h) as usize;
        // One value per (channel, byte): the same f32 expression as per
        // pixel, evaluated 768 times instead of 3 per pixel.
        let mut lut = [[0f32; 256]; 3];
        for (c, table) in lut.iter_mut().enumerate() {
            for (v, out) in table.iter_mut().enumerate() {
                *out = (v as f32 / 255.0 - self.mean[c]) / self.std[c];
            }
        }
        let mut out = vec![0f32; 3 * plane];
        let (r, rest) = out.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for (i, p) in img.as_raw().chunks_exact(3).enumerate() {
            r[i] = lut[0][p[0] as usize];
            g[i] = lut[1][p[1] as usize];
            b[i] = lut[2][p[2] as usize];
        }
        out
    }

    /// Resize, crop and normalise. Training passes a random `Crop::At`.
    /// One pass: each row of the crop goes from the resize's 8-bit values
    /// straight to normalised CHW floats (the same floats as
    /// `normalize(&resize_crop(img, s, crop))`, tested), without the 8-bit
    /// image in between.
    pub fn prepare_image_with(
        &self,
        img: &RgbImage,
        crop: Crop,
    ) -> Result<Vec<f32>, PreprocessError> {
        let (width, height) = img.dimensions();
        if width < 8 || height < 8 {
            return Err(PreprocessError::ImageTooSmall { width, height });
        }
        let Some(plan) = resize_plan(width, height, self.image_size, crop) else {
            return Ok(self.normalize(&resize_crop(img, self.image_size, crop)));
        };
        let (cw, ch) = plan.dims();
        let mut out = vec![0f32; 3 * cw * ch];
        let (mean, std) = (self.mean, self.std);
        let target = resize::Output::Chw {
            out: &mut out,
            mean,
            std,
        };
        plan.run(img.as_raw(), width as usize * 3, target);
        Ok(out)
    }

    /// Resize, crop, `augment` the 8-bit `S x S` crop in place (training's
    /// colour jitter), normalise: with the identity as `augment` the same
    /// floats as [`Self::prepare_image_with`], in two passes.
    pub fn prepare_image_augmented(
        &self,
        img: &RgbImage,
        crop: Crop,
        augment: impl FnOnce(&mut RgbImage),
    ) -> Result<Vec<f32>, PreprocessError> {
        let (width, height) = img.dimensions();
        if width < 8 || height < 8 {
            return Err(PreprocessError::ImageTooSmall { width, height });
        }
        let mut cropped = resize_crop(img, self.image_size, crop);
        augment(&mut cropped);
        Ok(self.normalize(&cropped))
    }

    /// The inference image path: resize, centre crop, normalise.
    pub fn prepare_image(&self, img: &RgbImage) -> Result<Vec<f32>, PreprocessError> {
        self.prepare_image_with(img, Crop::Center)
    }

    /// A scan as exactly `num_points` robot-frame points, `(x, y)` interleaved.
    pub fn prepare_scan(&self, scan: &LaserScan) -> Result<Vec<f32>, PreprocessError> {
        scan.validate()?;
        let pts = scan.points();
        let m = pts.len();
        if m == 0 {
            return Err(ScanError::NoValidReturns(scan.ranges.len()).into());
        }
        if m < self.min_valid_points {
            return Err(PreprocessError::TooFewPoints {
                found: m,
                needed: self.min_valid_points,
            });
        }
        let n = self.num_points;
        let mut out = Vec::with_capacity(2 * n);
        for i in 0..n {
            let p = pts[i * m / n];
            out.extend_from_slice(&p);
        }
        Ok(out)
    }

    /// Both inputs of one inference sample.
    pub fn prepare(
        &self,
        img: &RgbImage,
        scan: &LaserScan,
    ) -> Result<PreparedSample, PreprocessError> {
        Ok(PreparedSample {
            points: self.prepare_scan(scan)?,
            image: self.prepare_image(img)?,
        })
    }
}

/// One input of a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    Image,
    Scan,
}

impl std::fmt::Display for Input {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Input::Image => "image",
            Input::Scan => "scan",
        })
    }
}

/// Why a sample could not be prepared for a model.
#[derive(Debug, thiserror::Error)]
pub enum PrepareError {
    /// The model reads this input and the sample has none.
    #[error("the model needs a {0} and the sample has none")]
    Missing(Input),
    #[error(transparent)]
    Scan(PreprocessError),
    #[error(transparent)]
    Image(PreprocessError),
}

impl PrepareError {
    /// The input the error is about.
    pub fn input(&self) -> Input {
        match self {
            PrepareError::Missing(i) => *i,
            PrepareError::Scan(_) => Input::Scan,
            PrepareError::Image(_) => Input::Image,
        }
    }
}

/// Which inputs a model reads and how it prepares them: the one answer to
/// "does this model use the image / the scan", owned by the model config
/// ([`crate::ModelConfig::inputs`]) and used by the trainer, the
/// server and `fusionloc predict` alike. Inputs the model does not read are
/// left empty in the [`PreparedSample`] and never looked at.
#[derive(Debug, Clone, PartialEq)]
pub struct InputSpec {
    pub preprocess: PreprocessConfig,
    pub image: bool,
    pub scan: bool,
}

impl InputSpec {
    /// A model that reads both inputs with `preprocess`.
    pub fn both(preprocess: PreprocessConfig) -> Self {
        Self {
            preprocess,
            image: true,
            scan: true,
        }
    }

    /// Whether the model reads `input`.
    pub fn uses(&self, input: Input) -> bool {
        match input {
            Input::Image => self.image,
            Input::Scan => self.scan,
        }
    }

    /// Checks that every input the model reads is present, before any
    /// decoding work.
    pub fn check_present(&self, has_image: bool, has_scan: bool) -> Result<(), PrepareError> {
        if self.image && !has_image {
            return Err(PrepareError::Missing(Input::Image));
        }
        if self.scan && !has_scan {
            return Err(PrepareError::Missing(Input::Scan));
        }
        Ok(())
    }

    /// The scan's points (empty when the model reads no scan).
    pub fn scan_points(&self, scan: Option<&LaserScan>) -> Result<Vec<f32>, PrepareError> {
        if !self.scan {
            return Ok(Vec::new());
        }
        let scan = scan.ok_or(PrepareError::Missing(Input::Scan))?;
        self.preprocess
            .prepare_scan(scan)
            .map_err(PrepareError::Scan)
    }

    /// The image's normalised pixels (empty when the model reads no image).
    pub fn image_pixels(
        &self,
        image: Option<&RgbImage>,
        crop: Crop,
    ) -> Result<Vec<f32>, PrepareError> {
        if !self.image {
            return Ok(Vec::new());
        }
        let image = image.ok_or(PrepareError::Missing(Input::Image))?;
        // The one-pass form: the same floats as the augmented path with
        // the identity.
        self.preprocess
            .prepare_image_with(image, crop)
            .map_err(PrepareError::Image)
    }

    /// [`Self::image_pixels`] with `augment` applied to the 8-bit crop
    /// before normalisation (see [`PreprocessConfig::prepare_image_augmented`]).
    pub fn image_pixels_augmented(
        &self,
        image: Option<&RgbImage>,
        crop: Crop,
        augment: impl FnOnce(&mut RgbImage),
    ) -> Result<Vec<f32>, PrepareError> {
        if !self.image {
            return Ok(Vec::new());
        }
        let image = image.ok_or(PrepareError::Missing(Input::Image))?;
        self.preprocess
            .prepare_image_augmented(image, crop, augment)
            .map_err(PrepareError::Image)
    }

    /// One inference sample (centre crop): scan first, then image.
    pub fn prepare(
        &self,
        image: Option<&RgbImage>,
        scan: Option<&LaserScan>,
    ) -> Result<PreparedSample, PrepareError> {
        Ok(PreparedSample {
            points: self.scan_points(scan)?,
            image: self.image_pixels(image, Crop::Center)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_is_resized_cropped_and_normalised() {
        let cfg = PreprocessConfig {
            image_size: 32,
            ..Default::default()
        };
        let img = RgbImage::from_pixel(105, 60, image::Rgb([255, 0, 128]));
        let v = cfg.prepare_image(&img).unwrap();
        assert_eq!(v.len(), 3 * 32 * 32);
        let r = (1.0 - IMAGENET_MEAN[0]) / IMAGENET_STD[0];
        assert!((v[0] - r).abs() < 1e-4);
        let g = (0.0 - IMAGENET_MEAN[1]) / IMAGENET_STD[1];
        assert!((v[32 * 32] - g).abs() < 1e-4);
    }

    #[test]
    fn input_spec_prepares_only_what_the_model_reads() {
        let pre = PreprocessConfig {
            image_size: 16,
            num_points: 8,
            min_valid_points: 4,
            ..Default::default()
        };
        let scan = LaserScan {
            angle_min: 0.0,
            angle_increment: 1f32.to_radians(),
            range_min: 0.1,
            range_max: 12.0,
            ranges: vec![2.0; 90],
        };
        let img = RgbImage::from_pixel(20, 20, image::Rgb([10, 20, 30]));
        let both = InputSpec::both(pre.clone());
        let s = both.prepare(Some(&img), Some(&scan)).unwrap();
        assert_eq!((s.image.len(), s.points.len()), (3 * 16 * 16, 16));
        assert!(matches!(
            both.prepare(None, Some(&scan)),
            Err(PrepareError::Missing(Input::Image))
        ));
        assert!(matches!(
            both.check_present(true, false),
            Err(PrepareError::Missing(Input::Scan))
        ));
        let scan_only = InputSpec {
            image: false,
            ..both.clone()
        };
        scan_only.check_present(false, true).unwrap();
        let s = scan_only.prepare(None, Some(&scan)).unwrap();
        assert!(s.image.is_empty());
        let tiny = RgbImage::new(4, 4);
        let e = both.prepare(Some(&tiny), Some(&scan)).unwrap_err();
        assert_eq!(e.input(), Input::Image);
        // The service's one-pass image path and training's augmented path
        // with the identity give the same floats.
        let camera = noisy(420, 240, 7);
        let spec = InputSpec::both(PreprocessConfig {
            image_size: 64,
            ..Default::default()
        });
        for crop in [Crop::Center, Crop::At { fx: 0.2, fy: 0.9 }] {
            let one = spec.image_pixels(Some(&camera), crop).unwrap();
            let two = spec
                .image_pixels_augmented(Some(&camera), crop, |_| {})
                .unwrap();
            assert!(same_bits(&one, &two), "{crop:?}");
        }
    }

    #[test]
    fn resize_keeps_aspect() {
        let img = RgbImage::new(420, 240);
        assert_eq!(resize_short_side(&img, 256).dimensions(), (448, 256));
        let c = crop_square(
            &resize_short_side(&img, 256),
            256,
            Crop::At { fx: 1.0, fy: 0.0 },
        );
        assert_eq!(c.dimensions(), (256, 256));
    }

    /// Same length and the same f32 bit patterns.
    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    /// A deterministic noisy image (an LCG), so every tap weight matters.
    fn noisy(w: u32, h: u32, seed: u32) -> RgbImage {
        let mut x = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        RgbImage::from_fn(w, h, |_, _| {
            let mut px = [0u8; 3];
            for v in px.iter_mut() {
                x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                *v = (x >> 24) as u8;
            }
            image::Rgb(px)
        })
    }

    #[test]
    fn resize_crop_equals_resize_then_crop_bytewise() {
        // Up- and down-scaling, landscape and portrait, odd sizes, the
        // camera's 420x240 at the paper's 256 and the test models' sizes,
        // centre and corner crops, and an image already at size.
        let shapes = [
            (420, 240, 256),
            (420, 240, 64),
            (420, 240, 96),
            (240, 420, 128),
            (105, 60, 32),
            (37, 91, 50),
            (640, 480, 224),
            (300, 300, 64),
            (64, 200, 64),
            (9, 9, 8),
        ];
        let crops = [
            Crop::Center,
            Crop::At { fx: 0.0, fy: 0.0 },
            Crop::At { fx: 1.0, fy: 1.0 },
            Crop::At { fx: 0.37, fy: 0.81 },
        ];
        for (k, &(w, h, s)) in shapes.iter().enumerate() {
            let img = noisy(w, h, k as u32);
            for &crop in &crops {
                let want = crop_square(&resize_short_side(&img, s), s, crop);
                let got = resize_crop(&img, s, crop);
                assert_eq!(
                    got.dimensions(),
                    want.dimensions(),
                    "{w}x{h} -> {s} {crop:?}"
                );
                assert!(got == want, "{w}x{h} -> {s} {crop:?}: bytes differ");
                // The portable kernel (a CPU without AVX2) gives them too.
                if let Some(plan) = resize_plan(w, h, s, crop) {
                    let mut bytes = vec![0u8; want.as_raw().len()];
                    plan.run_portable(
                        img.as_raw(),
                        w as usize * 3,
                        resize::Output::Rgb8(&mut bytes),
                    );
                    assert!(
                        &bytes == want.as_raw(),
                        "{w}x{h} -> {s} {crop:?}: portable bytes differ"
                    );
                    let cfg = PreprocessConfig::default();
                    let mut floats = vec![0f32; bytes.len()];
                    let (mean, std) = (cfg.mean, cfg.std);
                    plan.run_portable(
                        img.as_raw(),
                        w as usize * 3,
                        resize::Output::Chw {
                            out: &mut floats,
                            mean,
                            std,
                        },
                    );
                    let two_step = cfg.normalize(&want);
                    assert!(
                        same_bits(&floats, &two_step),
                        "{w}x{h} -> {s} {crop:?}: portable normalisation differs"
                    );
                }
                // And the fused inference path the same floats as
                // normalising the 8-bit crop.
                let cfg = PreprocessConfig {
                    image_size: s,
                    ..Default::default()
                };
                let fused = cfg.prepare_image_with(&img, crop).unwrap();
                assert!(
                    same_bits(&fused, &cfg.normalize(&want)),
                    "{w}x{h} -> {s} {crop:?}: fused normalisation differs"
                );
            }
        }
    }

    #[test]
    fn round_to_byte_equals_clamp_and_round() {
        let mut probes = vec![-1.0f32, -0.0, 0.0, 255.0, 255.4, 255.5, 256.0, 1e9];
        for i in 0..=255u32 {
            for base in [i as f32, i as f32 + 0.5] {
                let mut v = base;
                let mut w = base;
                for _ in 0..4 {
                    v = f32::from_bits(v.to_bits() + 1);
                    w = if w > 0.0 {
                        f32::from_bits(w.to_bits() - 1)
                    } else {
                        w
                    };
                    probes.extend([v, w]);
                }
                probes.push(base);
            }
        }
        for v in probes {
            assert_eq!(resize::round_to_byte(v), v.clamp(0.0, 255.0).round(), "{v}");
        }
    }

    #[test]
    fn normalize_matches_the_per_pixel_formula() {
        let cfg = PreprocessConfig::default();
        let img = noisy(17, 17, 3);
        let v = cfg.normalize(&img);
        let plane = 17 * 17;
        for (i, p) in img.pixels().enumerate() {
            for c in 0..3 {
                let want = (p.0[c] as f32 / 255.0 - cfg.mean[c]) / cfg.std[c];
                assert_eq!(v[c * plane + i].to_bits(), want.to_bits());
            }
        }
    }

    #[test]
    fn scan_points_fixed_count_and_deterministic() {
        let cfg = PreprocessConfig {
            num_points: 100,
            min_valid_points: 4,
            ..Default::default()
        };
        let mut ranges = vec![2.0f32; 360];
        ranges[5] = f32::NAN;
        ranges[6] = 50.0;
        let scan = LaserScan {
            angle_min: 0.0,
            angle_increment: 1f32.to_radians(),
            range_min: 0.1,
            range_max: 12.0,
            ranges,
        };
        let a = cfg.prepare_scan(&scan).unwrap();
        assert_eq!(a.len(), 200);
        assert_eq!(a, cfg.prepare_scan(&scan).unwrap());
        for p in a.chunks(2) {
            assert!(((p[0] * p[0] + p[1] * p[1]).sqrt() - 2.0).abs() < 1e-4);
        }
        // Fewer returns than points: repeated, still exactly num_points.
        let few = LaserScan {
            ranges: vec![1.0; 10],
            ..scan.clone()
        };
        assert_eq!(cfg.prepare_scan(&few).unwrap().len(), 200);
        let none = LaserScan {
            ranges: vec![f32::NAN; 10],
            ..scan
        };
        assert!(matches!(
            cfg.prepare_scan(&none),
            Err(PreprocessError::Scan(ScanError::NoValidReturns(10)))
        ));
    }
}
