//! A bag's TF tree: each child frame's parent and its transform (static, or
//! a stamped series looked up with interpolation), and the pose of one
//! frame in another at a stamp through their lowest common ancestor.
//! Frames are the bag's (`map`, `odom`, `base_link`, ...); poses are
//! metres and radians; stamps are nanoseconds.

use super::convert::iso_from_transform;
use super::msg;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use std::collections::{HashMap, HashSet};

/// A message's stamp in nanoseconds, or `log_time` (the bag's receive
/// time) when the header's stamp is zero.
pub fn stamp_of(h: &msg::Header, log_time: u64) -> i64 {
    if h.stamp.is_zero() {
        log_time.min(i64::MAX as u64) as i64
    } else {
        h.stamp.to_nanos()
    }
}

/// Interpolates between two poses: position linearly, rotation by slerp.
pub fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, t: f64) -> Isometry3<f64> {
    let tr = a.translation.vector.lerp(&b.translation.vector, t);
    let qa = a.rotation;
    let mut qb = b.rotation;
    if qa.coords.dot(&qb.coords) < 0.0 {
        qb = UnitQuaternion::new_unchecked(-qb.into_inner());
    }
    let q = qa
        .try_slerp(&qb, t, 1e-12)
        .unwrap_or(if t < 0.5 { qa } else { qb });
    Isometry3::from_parts(Translation3::from(tr), q)
}

/// A stamped series (sorted by stamp) looked up with interpolation.
#[derive(Debug, Default)]
pub struct Series {
    pub items: Vec<(i64, Isometry3<f64>)>,
}

impl Series {
    pub fn sort(&mut self) {
        self.items.sort_by_key(|(t, _)| *t);
    }

    /// The value at `t`: an exact stamp, or interpolated between the
    /// neighbours when they are at most `max_gap` ns apart.
    pub fn at(&self, t: i64, max_gap: i64) -> Option<Isometry3<f64>> {
        let i = self.items.partition_point(|(s, _)| *s < t);
        if let Some((s, v)) = self.items.get(i) {
            if *s == t {
                return Some(*v);
            }
        }
        let (ta, a) = self.items.get(i.checked_sub(1)?)?;
        let (tb, b) = self.items.get(i)?;
        if tb - ta > max_gap {
            return None;
        }
        Some(interpolate(a, b, (t - ta) as f64 / (tb - ta) as f64))
    }
}

/// The TF tree of a bag: each child frame's parent and its transform
/// (static, or a stamped series).
#[derive(Debug, Default)]
pub struct TfTree {
    parent: HashMap<String, String>,
    statics: HashMap<String, Isometry3<f64>>,
    dynamic: HashMap<String, Series>,
}

impl TfTree {
    /// Adds one transform (from `/tf_static` when `is_static`); false when
    /// it is not usable (no finite rotation, a frame missing or its own parent).
    pub fn add(&mut self, t: &msg::TransformStamped, is_static: bool, log_time: u64) -> bool {
        let Some(iso) = iso_from_transform(&t.transform) else {
            return false;
        };
        let child = t.child_frame_id.trim_start_matches('/').to_string();
        let parent = t.header.frame_id.trim_start_matches('/').to_string();
        if child.is_empty() || parent.is_empty() || child == parent {
            return false;
        }
        self.parent.insert(child.clone(), parent);
        if is_static {
            self.statics.insert(child, iso);
        } else {
            self.dynamic
                .entry(child)
                .or_default()
                .items
                .push((stamp_of(&t.header, log_time), iso));
        }
        true
    }

    /// Sorts the stamped series; call once every transform is added.
    pub fn finish(&mut self) {
        for s in self.dynamic.values_mut() {
            s.sort();
        }
    }

    /// Frames from `frame` up to its root, `frame` first.
    pub fn ancestors(&self, frame: &str) -> Vec<String> {
        let mut v = vec![frame.to_string()];
        let mut cur = frame;
        while let Some(p) = self.parent.get(cur) {
            if v.iter().any(|f| f == p) {
                break; // a cycle: stop rather than loop
            }
            v.push(p.clone());
            cur = p;
        }
        v
    }

    /// How many stamped (non-static) transforms it holds.
    pub fn stamped_transforms(&self) -> usize {
        self.dynamic.values().map(|s| s.items.len()).sum()
    }

    /// The frames it knows, for messages.
    pub fn frames(&self) -> String {
        let mut f: Vec<&str> = self
            .parent
            .iter()
            .flat_map(|(c, p)| [c.as_str(), p.as_str()])
            .collect::<HashSet<_>>()
            .into_iter()
            .collect();
        f.sort();
        if f.is_empty() {
            "no frames at all".into()
        } else {
            format!("frames {}", f.join(", "))
        }
    }

    /// The frames of the chain `parent` -> `child` through their lowest
    /// common ancestor, or why there is none.
    pub fn chain(&self, parent: &str, child: &str) -> Result<(Vec<String>, Vec<String>), String> {
        let known = |f: &str| self.parent.contains_key(f) || self.parent.values().any(|p| p == f);
        for f in [parent, child] {
            if !known(f) {
                return Err(format!(
                    "frame '{f}' is not in the TF tree ({})",
                    self.frames()
                ));
            }
        }
        let up_c = self.ancestors(child);
        let up_p = self.ancestors(parent);
        match up_c.iter().position(|f| up_p.contains(f)) {
            Some(i) => {
                let lca = &up_c[i];
                let j = up_p.iter().position(|f| f == lca).unwrap_or(0);
                Ok((up_p[..j].to_vec(), up_c[..i].to_vec()))
            }
            None => Err(format!(
                "'{parent}' is under root '{}' and '{child}' under root '{}', which are not connected ({})",
                up_p.last().map(String::as_str).unwrap_or(parent),
                up_c.last().map(String::as_str).unwrap_or(child),
                self.frames()
            )),
        }
    }

    /// A frame's transform from its parent at `t`.
    pub fn edge(&self, frame: &str, t: Option<i64>, max_gap: i64) -> Option<Isometry3<f64>> {
        if let Some(s) = self.statics.get(frame) {
            return Some(*s);
        }
        self.dynamic.get(frame)?.at(t?, max_gap)
    }

    /// The pose of `child` in `parent` at `t` (`None`: static transforms only).
    pub fn lookup(
        &self,
        chain: &(Vec<String>, Vec<String>),
        t: Option<i64>,
        max_gap: i64,
    ) -> Option<Isometry3<f64>> {
        // lca_T_child = product over the child's side, lca_T_parent likewise.
        let side = |frames: &[String]| -> Option<Isometry3<f64>> {
            let mut acc = Isometry3::identity();
            for f in frames {
                acc = self.edge(f, t, max_gap)? * acc;
            }
            Some(acc)
        };
        let lca_t_parent = side(&chain.0)?;
        let lca_t_child = side(&chain.1)?;
        Some(lca_t_parent.inverse() * lca_t_child)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn iso(x: f64, yaw: f64) -> Isometry3<f64> {
        Isometry3::new(
            nalgebra::Vector3::new(x, 0.0, 0.0),
            nalgebra::Vector3::new(0.0, 0.0, yaw),
        )
    }

    #[test]
    fn series_interpolates_within_the_gap_only() {
        let mut s = Series {
            items: vec![
                (100, iso(1.0, 0.0)),
                (0, iso(0.0, 0.0)),
                (300, iso(3.0, 1.0)),
            ],
        };
        s.sort();
        assert_eq!(s.at(0, 10).unwrap().translation.x, 0.0);
        let m = s.at(50, 100).unwrap();
        assert!((m.translation.x - 0.5).abs() < 1e-12);
        assert!(s.at(50, 99).is_none());
        assert!(s.at(200, 150).is_none());
        let m = s.at(200, 200).unwrap();
        assert!((m.rotation.angle() - 0.5).abs() < 1e-9);
        assert!(s.at(-1, 1000).is_none() && s.at(301, 1000).is_none());
    }

    #[test]
    fn tf_chain_composes_through_the_common_ancestor() {
        let mut tf = TfTree::default();
        let ts = |p: &str, c: &str, x: f64, stamp: i64| msg::TransformStamped {
            header: msg::Header::new(stamp, p),
            child_frame_id: c.into(),
            transform: super::super::convert::transform_from_iso(&iso(x, 0.0)),
        };
        assert!(tf.add(&ts("map", "odom", 1.0, 10), false, 0));
        assert!(tf.add(&ts("odom", "base_link", 2.0, 10), false, 0));
        assert!(tf.add(&ts("base_link", "laser", 0.25, 0), true, 0));
        tf.finish();
        let c = tf.chain("map", "base_link").unwrap();
        assert!((tf.lookup(&c, Some(10), 0).unwrap().translation.x - 3.0).abs() < 1e-12);
        assert!(tf.lookup(&c, Some(11), 0).is_none());
        let c = tf.chain("base_link", "laser").unwrap();
        assert!((tf.lookup(&c, None, 0).unwrap().translation.x - 0.25).abs() < 1e-12);
        // The chain may go up before it goes down.
        let c = tf.chain("laser", "odom").unwrap();
        assert!((tf.lookup(&c, Some(10), 0).unwrap().translation.x + 2.25).abs() < 1e-12);
        let e = tf.chain("map", "camera").unwrap_err();
        assert!(e.contains("'camera' is not in the TF tree"), "{e}");
        assert!(tf.add(&ts("world", "other", 1.0, 10), false, 0));
        let e = tf.chain("map", "other").unwrap_err();
        assert!(e.contains("not connected"), "{e}");
    }
}
