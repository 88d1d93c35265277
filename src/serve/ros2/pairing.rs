//! The latest synchronised image/scan pair of one robot.
//!
//! Tolerance compares the two messages' header stamps (the robot's clock);
//! age is measured on the server's clock from when the older of the two
//! arrived, so a robot whose clock is off still gets its pairs (and a robot
//! that stopped publishing does not get relocalized on old data).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// Messages kept per kind (a camera at 30 Hz and a LiDAR at 10 Hz: 8 images
/// span 260 ms, more than the default 100 ms tolerance needs).
pub const KEEP: usize = 8;

/// A received message (`P`: its payload, decoded only when it is used)
/// with its stamp and arrival.
#[derive(Debug, Clone)]
pub struct Stamped<P> {
    /// `header.stamp`, nanoseconds since the epoch (robot clock).
    pub stamp_ns: i64,
    pub received: Instant,
    pub msg: P,
    /// Size of the CDR payload it came in.
    pub wire_bytes: usize,
}

/// Why there is no pair to relocalize with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PairError {
    #[error("no image received yet on {0}")]
    NoImage(String),
    #[error("no scan received yet on {0}")]
    NoScan(String),
    #[error(
        "no image/scan pair within {tolerance_ms} ms: the closest stamps are {gap_ms:.0} ms apart"
    )]
    TooFarApart { gap_ms: f64, tolerance_ms: u64 },
    #[error(
        "the latest image/scan pair arrived {age_ms} ms ago, more than the {max_age_ms} ms allowed"
    )]
    Stale { age_ms: u64, max_age_ms: u64 },
}

impl PairError {
    /// Counter / log name of the outcome.
    pub fn code(&self) -> &'static str {
        match self {
            Self::NoImage(_) | Self::NoScan(_) => "no_pair",
            Self::TooFarApart { .. } => "pair_too_far_apart",
            Self::Stale { .. } => "stale_pair",
        }
    }
}

/// The latest images and scans of one robot (payload type `P`).
#[derive(Debug)]
pub struct PairBuffer<P> {
    images: VecDeque<Stamped<P>>,
    scans: VecDeque<Stamped<P>>,
}

impl<P> Default for PairBuffer<P> {
    fn default() -> Self {
        Self {
            images: VecDeque::new(),
            scans: VecDeque::new(),
        }
    }
}

fn push<T>(q: &mut VecDeque<Stamped<T>>, m: Stamped<T>) {
    if q.len() == KEEP {
        q.pop_front();
    }
    q.push_back(m);
}

impl<P: Clone> PairBuffer<P> {
    pub fn push_image(&mut self, m: Stamped<P>) {
        push(&mut self.images, m);
    }

    pub fn push_scan(&mut self, m: Stamped<P>) {
        push(&mut self.scans, m);
    }

    /// The pair with the newest image whose closest scan is within
    /// `tolerance`, if it is not older than `max_age` at `now`.
    /// `topics` names the image and scan topics for the error messages.
    pub fn latest_pair(
        &self,
        tolerance: Duration,
        max_age: Duration,
        now: Instant,
        topics: (&str, &str),
    ) -> Result<(Stamped<P>, Stamped<P>), PairError> {
        if self.images.is_empty() {
            return Err(PairError::NoImage(topics.0.to_string()));
        }
        if self.scans.is_empty() {
            return Err(PairError::NoScan(topics.1.to_string()));
        }
        let tol = tolerance.as_nanos() as i64;
        let mut closest = i64::MAX;
        for img in self.images.iter().rev() {
            let Some(scan) = self
                .scans
                .iter()
                .min_by_key(|s| (s.stamp_ns - img.stamp_ns).unsigned_abs())
            else {
                break;
            };
            let gap = (scan.stamp_ns - img.stamp_ns).saturating_abs();
            closest = closest.min(gap);
            if gap <= tol {
                let arrived = img.received.min(scan.received);
                let age = now.saturating_duration_since(arrived);
                if age > max_age {
                    return Err(PairError::Stale {
                        age_ms: age.as_millis() as u64,
                        max_age_ms: max_age.as_millis() as u64,
                    });
                }
                return Ok((img.clone(), scan.clone()));
            }
        }
        Err(PairError::TooFarApart {
            gap_ms: closest as f64 / 1e6,
            tolerance_ms: tolerance.as_millis() as u64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn st(stamp_ms: i64, received: Instant) -> Stamped<()> {
        Stamped {
            stamp_ns: stamp_ms * 1_000_000,
            received,
            msg: (),
            wire_bytes: 0,
        }
    }

    #[test]
    fn picks_the_newest_image_with_a_close_scan() {
        let t0 = Instant::now();
        let (tol, age) = (Duration::from_millis(100), Duration::from_secs(2));
        let topics = ("img", "scan");
        let mut b = PairBuffer::default();
        assert!(matches!(
            b.latest_pair(tol, age, t0, topics),
            Err(PairError::NoImage(_))
        ));
        b.push_image(st(1000, t0));
        assert_eq!(
            b.latest_pair(tol, age, t0, topics).unwrap_err().code(),
            "no_pair"
        );
        b.push_scan(st(1500, t0));
        assert_eq!(
            b.latest_pair(tol, age, t0, topics).unwrap_err(),
            (PairError::TooFarApart {
                gap_ms: 500.0,
                tolerance_ms: 100
            })
        );
        b.push_image(st(1450, t0));
        b.push_image(st(1700, t0)); // newest, but 200 ms from any scan
        let (i, s) = b.latest_pair(tol, age, t0, topics).unwrap();
        assert_eq!((i.stamp_ns, s.stamp_ns), (1_450_000_000, 1_500_000_000));
        // Stale: two seconds after it arrived.
        let later = t0 + Duration::from_millis(2001);
        assert_eq!(
            b.latest_pair(tol, age, later, topics).unwrap_err().code(),
            "stale_pair"
        );
        for k in 0..20 {
            b.push_scan(st(k, t0));
        }
        assert_eq!(b.scans.len(), KEEP);
    }
}
