//! Trivial baselines that say what a learned model adds: answers that need
//! no training beyond remembering the training split.
//!
//! - [`Baseline::MeanPose`]: always the mean training pose (mean x, y; the
//!   circular mean of θ). An error no better than this is no localization.
//! - [`Baseline::ScanNeighbour`]: the training pose whose scan is nearest by
//!   a rotation-invariant range histogram; its heading corrected by the
//!   circular shift that best aligns the two range profiles.
//! - [`Baseline::ImageNeighbour`]: the training pose whose image is nearest
//!   by downscaled grey pixels (zero mean, unit norm; cosine similarity).
//!
//! Poses are metres and radians in the site's map frame; the errors are
//! [`SampleError`]s, so the baselines go through the same [`EvalReport`]
//! as the models.
//!
//! [`EvalReport`]: super::metrics::EvalReport

use super::metrics::SampleError;
use super::TrainError;
use crate::data::{read_raw_sample, DataError, Dataset, Sample};
use crate::sensor::{wrap_angle, LaserScan, Pose2};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// A training-free pose estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Baseline {
    MeanPose,
    ScanNeighbour,
    ImageNeighbour,
}

impl Baseline {
    pub const ALL: [Baseline; 3] = [
        Baseline::MeanPose,
        Baseline::ScanNeighbour,
        Baseline::ImageNeighbour,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Baseline::MeanPose => "mean-pose",
            Baseline::ScanNeighbour => "scan-neighbour",
            Baseline::ImageNeighbour => "image-neighbour",
        }
    }
}

impl std::fmt::Display for Baseline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Angular bins of a scan's range profile (1° each).
const PROFILE_BINS: usize = 360;
/// Range histogram bins over `[0, range_max]`.
const HISTOGRAM_BINS: usize = 32;
/// Downscaled image size (width × height) for the image neighbour.
const THUMB: (u32, u32) = (28, 16);

/// A scan reduced to what the scan neighbour compares.
#[derive(Debug, Clone)]
struct ScanDescriptor {
    /// Mean valid range per 1° bin of the robot frame (counter-clockwise
    /// from x forward); NaN where the bin holds no valid return.
    profile: Vec<f32>,
    /// Share of valid returns per range bin; rotation invariant, sums to 1.
    histogram: Vec<f32>,
}

fn scan_descriptor(scan: &LaserScan) -> ScanDescriptor {
    let mut sum = vec![0f32; PROFILE_BINS];
    let mut count = vec![0u32; PROFILE_BINS];
    let mut histogram = vec![0f32; HISTOGRAM_BINS];
    let max = scan.range_max.max(f32::MIN_POSITIVE);
    let mut valid = 0u32;
    for (i, &r) in scan.ranges.iter().enumerate() {
        if !scan.is_valid_range(r) {
            continue;
        }
        valid += 1;
        let a = (scan.angle(i) as f64).rem_euclid(TAU);
        let b = ((a / TAU * PROFILE_BINS as f64) as usize).min(PROFILE_BINS - 1);
        sum[b] += r;
        count[b] += 1;
        let h = ((r / max * HISTOGRAM_BINS as f32) as usize).min(HISTOGRAM_BINS - 1);
        histogram[h] += 1.0;
    }
    if valid > 0 {
        histogram.iter_mut().for_each(|h| *h /= valid as f32);
    }
    let profile = sum
        .iter()
        .zip(&count)
        .map(|(&s, &c)| if c > 0 { s / c as f32 } else { f32::NAN })
        .collect();
    ScanDescriptor { profile, histogram }
}

/// L1 distance of two histograms (in [0, 2]).
fn histogram_distance(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum()
}

/// The rotation (radians) that carries `reference`'s robot frame onto
/// `query`'s: the circular shift `s` minimising the mean absolute range
/// difference `|query[b] - reference[b + s]|` over the bins both see. A
/// feature that the query sees at robot angle `a` the reference sees at
/// `a + s`, so the query's heading is the reference's plus `s`.
fn best_rotation(query: &[f32], reference: &[f32]) -> f64 {
    let n = query.len();
    let mut best = (f32::INFINITY, 0usize);
    for s in 0..n {
        let (mut cost, mut seen) = (0f32, 0u32);
        for (b, q) in query.iter().enumerate() {
            let r = reference[(b + s) % n];
            if q.is_finite() && r.is_finite() {
                cost += (q - r).abs();
                seen += 1;
            }
        }
        // Shifts that overlap on under a quarter of the bins say little.
        if seen as usize * 4 >= n {
            let mean = cost / seen as f32;
            if mean < best.0 {
                best = (mean, s);
            }
        }
    }
    best.1 as f64 * TAU / n as f64
}

/// Downscaled grey image, zero mean and unit norm (all zeros for a flat
/// image).
fn image_descriptor(sample: &Sample) -> Result<Vec<f32>, DataError> {
    let rgb = read_raw_sample(sample, true, false)?
        .image
        .ok_or_else(|| DataError::Sample {
            path: sample.image.clone(),
            message: "no image".into(),
        })?;
    let grey = image::imageops::grayscale(&rgb);
    let thumb = image::imageops::resize(
        &grey,
        THUMB.0,
        THUMB.1,
        image::imageops::FilterType::Triangle,
    );
    let mut v: Vec<f32> = thumb.pixels().map(|p| p.0[0] as f32).collect();
    let mean = v.iter().sum::<f32>() / v.len() as f32;
    v.iter_mut().for_each(|x| *x -= mean);
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
    Ok(v)
}

fn read_scan(sample: &Sample) -> Result<LaserScan, DataError> {
    read_raw_sample(sample, false, true)?
        .scan
        .ok_or_else(|| DataError::Sample {
            path: sample.scan.clone(),
            message: "no scan".into(),
        })
}

/// The mean pose of `poses`: arithmetic mean of x and y, circular mean of θ
/// (0 when the headings cancel out).
pub fn mean_pose(poses: &[Pose2]) -> Option<Pose2> {
    if poses.is_empty() {
        return None;
    }
    let n = poses.len() as f64;
    let (mut x, mut y, mut s, mut c) = (0.0, 0.0, 0.0, 0.0);
    for p in poses {
        x += p.x;
        y += p.y;
        s += p.theta.sin();
        c += p.theta.cos();
    }
    let theta = if s.abs() + c.abs() > 1e-12 {
        s.atan2(c)
    } else {
        0.0
    };
    Some(Pose2::new(x / n, y / n, theta))
}

/// Index of the nearest training descriptor by `dist` (smallest; ties to
/// the first).
fn nearest<T>(query: &T, train: &[T], dist: impl Fn(&T, &T) -> f32) -> usize {
    let mut best = (f32::INFINITY, 0);
    for (i, t) in train.iter().enumerate() {
        let d = dist(query, t);
        if d < best.0 {
            best = (d, i);
        }
    }
    best.1
}

/// Evaluates `baseline` on `eval_split`, remembering `train_split`. The
/// errors come in the order of `dataset.split(eval_split)`, as a model's do.
pub fn evaluate_baseline(
    baseline: Baseline,
    dataset: &Dataset,
    train_split: &str,
    eval_split: &str,
) -> Result<Vec<SampleError>, TrainError> {
    let train = dataset.split(train_split)?;
    let eval = dataset.split(eval_split)?;
    if train.is_empty() || eval.is_empty() {
        return Err(TrainError::Invalid(format!(
            "baseline {baseline} needs samples in both '{train_split}' and '{eval_split}'"
        )));
    }
    let answer = |s: &Sample, p: Pose2| {
        SampleError::new(
            &s.seq,
            &s.stamp_ns.to_string(),
            s.pose,
            Pose2::new(p.x, p.y, wrap_angle(p.theta)),
        )
    };
    let out = match baseline {
        Baseline::MeanPose => {
            let poses: Vec<Pose2> = train.iter().map(|s| s.pose).collect();
            let m = mean_pose(&poses).ok_or_else(|| TrainError::Invalid("no poses".into()))?;
            eval.iter().map(|s| answer(s, m)).collect()
        }
        Baseline::ScanNeighbour => {
            let describe = |s: &Sample| read_scan(s).map(|scan| scan_descriptor(&scan));
            let known: Vec<ScanDescriptor> =
                train.par_iter().map(describe).collect::<Result<_, _>>()?;
            eval.par_iter()
                .map(|s| {
                    let q = describe(s)?;
                    let i = nearest(&q, &known, |a, b| {
                        histogram_distance(&a.histogram, &b.histogram)
                    });
                    let rot = best_rotation(&q.profile, &known[i].profile);
                    let p = train[i].pose;
                    Ok(answer(s, Pose2::new(p.x, p.y, p.theta + rot)))
                })
                .collect::<Result<_, DataError>>()?
        }
        Baseline::ImageNeighbour => {
            let known: Vec<Vec<f32>> = train
                .par_iter()
                .map(image_descriptor)
                .collect::<Result<_, _>>()?;
            eval.par_iter()
                .map(|s| {
                    let q = image_descriptor(s)?;
                    // Cosine distance of unit vectors.
                    let i = nearest(&q, &known, |a, b| {
                        1.0 - a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>()
                    });
                    Ok(answer(s, train[i].pose))
                })
                .collect::<Result<_, DataError>>()?
        }
    };
    Ok(out)
}

/// Heading difference helper re-used by the tests: |wrap(a - b)| in degrees.
#[cfg(test)]
fn heading_error_deg(a: f64, b: f64) -> f64 {
    crate::sensor::angle_diff(a, b).abs().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan_of(ranges: impl Fn(f64) -> f32) -> LaserScan {
        let n = 720;
        LaserScan {
            angle_min: 0.0,
            angle_increment: (TAU / n as f64) as f32,
            range_min: 0.1,
            range_max: 12.0,
            ranges: (0..n).map(|i| ranges(i as f64 * TAU / n as f64)).collect(),
        }
    }

    /// A room seen from inside: range as a function of the world angle.
    fn room(world: f64) -> f32 {
        (3.0 + 2.0 * (world * 2.0).cos() + (world * 3.0).sin()) as f32
    }

    #[test]
    fn mean_pose_uses_the_circular_mean_of_headings() {
        let m = mean_pose(&[Pose2::new(0.0, 0.0, 3.0), Pose2::new(2.0, 4.0, -3.0)]).unwrap();
        assert!((m.x - 1.0).abs() < 1e-12 && (m.y - 2.0).abs() < 1e-12);
        // 3 and -3 rad straddle ±π: their mean is π, not 0.
        assert!(heading_error_deg(m.theta, std::f64::consts::PI) < 1e-6);
        assert!(mean_pose(&[]).is_none());
    }

    #[test]
    fn the_range_histogram_is_rotation_invariant_and_the_profile_finds_the_rotation() {
        let heading_ref = 0.3;
        let heading_query = 1.4;
        // A robot with heading h sees world angle h + a at robot angle a.
        let reference = scan_descriptor(&scan_of(|a| room(heading_ref + a)));
        let query = scan_descriptor(&scan_of(|a| room(heading_query + a)));
        let d = histogram_distance(&reference.histogram, &query.histogram);
        assert!(d < 0.05, "histogram distance {d}");
        let rot = best_rotation(&query.profile, &reference.profile);
        let got = heading_ref + rot;
        assert!(
            heading_error_deg(got, heading_query) <= 1.0,
            "recovered heading {got}, truth {heading_query}"
        );
        let other = scan_descriptor(&scan_of(|_| 11.0));
        assert!(histogram_distance(&reference.histogram, &other.histogram) > 1.0);
    }

    #[test]
    fn a_scan_with_no_returns_has_an_empty_histogram_and_no_rotation_crash() {
        let empty = scan_descriptor(&scan_of(|_| f32::NAN));
        assert!(empty.histogram.iter().all(|&h| h == 0.0));
        assert!(empty.profile.iter().all(|p| p.is_nan()));
        assert_eq!(best_rotation(&empty.profile, &empty.profile), 0.0);
    }
}
