//! Reading a dataset: matching pose rows, images and scans by stamp.

use super::format::*;
use super::DataError;
use crate::sensor::Pose2;
use serde::Serialize;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// One synchronised sample: a pose with its image and scan files.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Sequence name.
    pub seq: String,
    /// Stamp of the pose row, nanoseconds.
    pub stamp_ns: i64,
    pub image: PathBuf,
    pub scan: PathBuf,
    /// Ground truth in the site's map frame (metres, radians).
    pub pose: Pose2,
}

/// A problem found while matching a sequence's files to its poses.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MatchIssue {
    MissingImage {
        stamp_ns: i64,
    },
    MissingScan {
        stamp_ns: i64,
    },
    /// A file exists for this pose but its stamp is off by more than the tolerance.
    UnsyncedImage {
        stamp_ns: i64,
        offset_ms: f64,
    },
    UnsyncedScan {
        stamp_ns: i64,
        offset_ms: f64,
    },
    /// A file that belongs to no pose row.
    OrphanImage {
        file: String,
    },
    OrphanScan {
        file: String,
    },
    /// A file whose name is not `<stamp>.<ext>`.
    BadFileName {
        file: String,
    },
    BadPoseRow {
        line: usize,
        message: String,
    },
    DuplicateStamp {
        stamp_ns: i64,
    },
}

/// The matched samples of one sequence and what did not match.
#[derive(Debug, Clone)]
pub struct SequenceIndex {
    pub name: String,
    pub dir: PathBuf,
    /// Pose rows read (good ones).
    pub pose_rows: usize,
    pub samples: Vec<Sample>,
    pub issues: Vec<MatchIssue>,
}

fn list_stamped(
    dir: &Path,
    exts: &[&str],
    issues: &mut Vec<MatchIssue>,
) -> Result<Vec<(i64, PathBuf)>, DataError> {
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| DataError::Io {
            path: dir.to_path_buf(),
            source: e,
        })?;
        let path = entry.path();
        if !path.is_file() {
            continue;
        }
        let name = entry.file_name().to_string_lossy().to_string();
        let ext_ok = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| exts.contains(&e.to_ascii_lowercase().as_str()));
        let stamp = path
            .file_stem()
            .and_then(|s| s.to_str())
            .and_then(parse_stamp);
        match (ext_ok, stamp) {
            (true, Some(s)) => out.push((s, path)),
            _ => issues.push(MatchIssue::BadFileName { file: name }),
        }
    }
    out.sort();
    Ok(out)
}

/// Per pose the matched file index; `(pose, file)` pairs out of sync; per file whether used.
type Matching = (Vec<Option<usize>>, Vec<(usize, usize)>, Vec<bool>);

/// Matches the files of one stamp-sorted list to pose stamps. Returns per pose
/// the matched file (within `tol`), and the indices of unsynchronised files.
fn match_files(poses: &[i64], files: &[(i64, PathBuf)], tol: i64) -> Matching {
    let mut used = vec![false; files.len()];
    let mut matched = vec![None; poses.len()];
    for (i, &p) in poses.iter().enumerate() {
        let k = files.partition_point(|(s, _)| *s < p);
        let mut best: Option<(i64, usize)> = None;
        for j in [k.wrapping_sub(1), k] {
            if let Some((s, _)) = files.get(j) {
                let d = (s - p).abs();
                if d <= tol && !used[j] && best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, j));
                }
            }
        }
        if let Some((_, j)) = best {
            used[j] = true;
            matched[i] = Some(j);
        }
    }
    // Second pass: a leftover file closer to an unmatched pose than to its
    // neighbours is that pose's file, out of sync.
    let mut unsynced = Vec::new();
    for (i, &p) in poses.iter().enumerate() {
        if matched[i].is_some() {
            continue;
        }
        let lo = if i > 0 {
            (poses[i - 1] + p) / 2
        } else {
            i64::MIN
        };
        let hi = if i + 1 < poses.len() {
            (p + poses[i + 1]) / 2
        } else {
            i64::MAX
        };
        let k = files.partition_point(|(s, _)| *s < lo);
        let mut best: Option<(i64, usize)> = None;
        for (j, (s, _)) in files.iter().enumerate().skip(k) {
            if *s > hi {
                break;
            }
            if !used[j] {
                let d = (s - p).abs();
                if best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, j));
                }
            }
        }
        if let Some((_, j)) = best {
            used[j] = true;
            unsynced.push((i, j));
        }
    }
    (matched, unsynced, used)
}

/// Indexes one sequence folder. Fails only if `poses.csv` is unreadable or
/// has a bad header, or a folder cannot be listed.
pub fn index_sequence(root: &Path, name: &str, tol_ns: i64) -> Result<SequenceIndex, DataError> {
    let sp = SequencePaths::new(root, name);
    let mut issues = Vec::new();
    let (mut rows, bad) = read_poses(&sp.poses())?;
    for b in bad {
        issues.push(MatchIssue::BadPoseRow {
            line: b.line,
            message: b.message,
        });
    }
    rows.sort_by_key(|r| r.stamp_ns);
    let mut seen = BTreeSet::new();
    rows.retain(|r| {
        if seen.insert(r.stamp_ns) {
            true
        } else {
            issues.push(MatchIssue::DuplicateStamp {
                stamp_ns: r.stamp_ns,
            });
            false
        }
    });
    let images = if sp.images().is_dir() {
        list_stamped(&sp.images(), &IMAGE_EXTS, &mut issues)?
    } else {
        Vec::new()
    };
    let scans = if sp.scans().is_dir() {
        list_stamped(&sp.scans(), &SCAN_EXTS, &mut issues)?
    } else {
        Vec::new()
    };
    let stamps: Vec<i64> = rows.iter().map(|r| r.stamp_ns).collect();
    let (img_m, img_u, img_used) = match_files(&stamps, &images, tol_ns);
    let (scan_m, scan_u, scan_used) = match_files(&stamps, &scans, tol_ns);
    let ms = |a: i64, b: i64| (a - b) as f64 / 1.0e6;
    for &(i, j) in &img_u {
        issues.push(MatchIssue::UnsyncedImage {
            stamp_ns: stamps[i],
            offset_ms: ms(images[j].0, stamps[i]),
        });
    }
    for &(i, j) in &scan_u {
        issues.push(MatchIssue::UnsyncedScan {
            stamp_ns: stamps[i],
            offset_ms: ms(scans[j].0, stamps[i]),
        });
    }
    let unsynced_img: BTreeSet<usize> = img_u.iter().map(|p| p.0).collect();
    let unsynced_scan: BTreeSet<usize> = scan_u.iter().map(|p| p.0).collect();
    let mut samples = Vec::new();
    for (i, r) in rows.iter().enumerate() {
        match (img_m[i], scan_m[i]) {
            (Some(a), Some(b)) => samples.push(Sample {
                seq: name.to_string(),
                stamp_ns: r.stamp_ns,
                image: images[a].1.clone(),
                scan: scans[b].1.clone(),
                pose: r.pose2(),
            }),
            (ia, sb) => {
                if ia.is_none() && !unsynced_img.contains(&i) {
                    issues.push(MatchIssue::MissingImage {
                        stamp_ns: r.stamp_ns,
                    });
                }
                if sb.is_none() && !unsynced_scan.contains(&i) {
                    issues.push(MatchIssue::MissingScan {
                        stamp_ns: r.stamp_ns,
                    });
                }
            }
        }
    }
    let fname = |p: &Path| {
        p.file_name()
            .map(|f| f.to_string_lossy().to_string())
            .unwrap_or_default()
    };
    for (j, (_, p)) in images.iter().enumerate() {
        if !img_used[j] {
            issues.push(MatchIssue::OrphanImage { file: fname(p) });
        }
    }
    for (j, (_, p)) in scans.iter().enumerate() {
        if !scan_used[j] {
            issues.push(MatchIssue::OrphanScan { file: fname(p) });
        }
    }
    Ok(SequenceIndex {
        name: name.to_string(),
        dir: sp.dir,
        pose_rows: rows.len(),
        samples,
        issues,
    })
}

/// Sequence folder names under `sequences/` (hidden ones skipped), sorted.
pub fn list_sequences(root: &Path) -> Result<Vec<String>, DataError> {
    let dir = root.join(SEQUENCES_DIR);
    let rd = std::fs::read_dir(&dir).map_err(|e| DataError::Io {
        path: dir.clone(),
        source: e,
    })?;
    let mut names = Vec::new();
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        // Hidden folders (.git, editors' caches) are not sequences.
        if e.path().is_dir() && !name.starts_with('.') {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// One sequence of an opened dataset.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub name: String,
    pub samples: Vec<Sample>,
    /// Pose rows that had no synchronised image and scan (skipped).
    pub skipped: usize,
}

/// An opened dataset: site description, splits and matched samples.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub meta: SiteMeta,
    pub splits: Splits,
    pub sequences: Vec<Sequence>,
}

impl Dataset {
    /// Opens a dataset folder. Samples without a synchronised image and scan
    /// are skipped (with a warning); use [`super::check`] for a full report.
    /// Files are not decoded here.
    pub fn open(root: impl AsRef<Path>) -> Result<Self, DataError> {
        let root = root.as_ref().to_path_buf();
        let meta = SiteMeta::read(&root)?;
        let splits = Splits::read(&root)?;
        let names = list_sequences(&root)?;
        for s in splits.all() {
            if !names.contains(s) {
                return Err(DataError::UnknownSequence(s.clone()));
            }
        }
        let overlap = splits.overlap();
        if !overlap.is_empty() {
            return Err(DataError::OverlappingSplits(
                overlap
                    .iter()
                    .map(|n| format!("'{n}'"))
                    .collect::<Vec<_>>()
                    .join(", "),
            ));
        }
        let mut sequences = Vec::new();
        for n in names {
            let idx = index_sequence(&root, &n, meta.tolerance_ns())?;
            let skipped = idx.pose_rows - idx.samples.len();
            if skipped > 0 || !idx.issues.is_empty() {
                tracing::warn!(
                    sequence = %n,
                    skipped,
                    issues = idx.issues.len(),
                    "dataset sequence has problems; run `fusionloc data check`"
                );
            }
            sequences.push(Sequence {
                name: n,
                samples: idx.samples,
                skipped,
            });
        }
        Ok(Self {
            root,
            meta,
            splits,
            sequences,
        })
    }

    pub fn sequence(&self, name: &str) -> Option<&Sequence> {
        self.sequences.iter().find(|s| s.name == name)
    }

    /// All samples of a split (`train` or `eval`), in sequence then stamp order.
    pub fn split(&self, split: &str) -> Result<Vec<Sample>, DataError> {
        let mut out = Vec::new();
        for name in self.splits.get(split)? {
            let s = self
                .sequence(name)
                .ok_or_else(|| DataError::UnknownSequence(name.clone()))?;
            out.extend(s.samples.iter().cloned());
        }
        Ok(out)
    }

    /// Number of matched samples over all sequences.
    pub fn len(&self) -> usize {
        self.sequences.iter().map(|s| s.samples.len()).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}
