//! `fusionloc data check`: validates a dataset folder and reports problems
//! with counts. Never panics and never stops at the first problem.

use super::dataset::{index_sequence, list_sequences, MatchIssue};
use super::format::{SiteMeta, Splits};
use crate::sensor::{decode_image, ImageLimits, LaserScan};
use rayon::prelude::*;
use serde::Serialize;
use std::fmt;
use std::path::Path;

#[derive(Debug, Clone)]
pub struct CheckOptions {
    /// Decode every image (slower, catches corrupt JPEGs).
    pub decode_images: bool,
    /// Examples listed per problem kind and sequence in the report.
    pub examples: usize,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self {
            decode_images: true,
            examples: 3,
        }
    }
}

/// Problem counts; every field but `pose_rows`, `samples` and `sequences` is a problem.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Counts {
    pub sequences: usize,
    pub pose_rows: usize,
    /// Samples with a synchronised, readable image and scan.
    pub samples: usize,
    pub missing_images: usize,
    pub missing_scans: usize,
    pub unsynced_images: usize,
    pub unsynced_scans: usize,
    pub orphan_images: usize,
    pub orphan_scans: usize,
    pub bad_file_names: usize,
    pub bad_pose_rows: usize,
    pub duplicate_stamps: usize,
    /// Scans that are truncated, malformed or fail validation.
    pub bad_scans: usize,
    /// Scans that parse but have no valid return.
    pub empty_scans: usize,
    pub undecodable_images: usize,
}

impl Counts {
    pub fn problems(&self) -> usize {
        self.missing_images
            + self.missing_scans
            + self.unsynced_images
            + self.unsynced_scans
            + self.orphan_images
            + self.orphan_scans
            + self.bad_file_names
            + self.bad_pose_rows
            + self.duplicate_stamps
            + self.bad_scans
            + self.empty_scans
            + self.undecodable_images
    }

    fn add(&mut self, o: &Counts) {
        self.sequences += o.sequences;
        self.pose_rows += o.pose_rows;
        self.samples += o.samples;
        self.missing_images += o.missing_images;
        self.missing_scans += o.missing_scans;
        self.unsynced_images += o.unsynced_images;
        self.unsynced_scans += o.unsynced_scans;
        self.orphan_images += o.orphan_images;
        self.orphan_scans += o.orphan_scans;
        self.bad_file_names += o.bad_file_names;
        self.bad_pose_rows += o.bad_pose_rows;
        self.duplicate_stamps += o.duplicate_stamps;
        self.bad_scans += o.bad_scans;
        self.empty_scans += o.empty_scans;
        self.undecodable_images += o.undecodable_images;
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SequenceReport {
    pub name: String,
    pub counts: Counts,
    /// A sequence-level failure (e.g. unreadable poses.csv).
    pub error: Option<String>,
    /// A few example problems, human readable.
    pub examples: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    pub root: String,
    pub site: Option<String>,
    /// Dataset-level errors: site.toml, splits.toml, sequences folder.
    pub errors: Vec<String>,
    pub sequences: Vec<SequenceReport>,
    pub totals: Counts,
    /// Each split in `splits.toml`: its sequences and good samples and, for
    /// a simulated multi-day dataset, its conditions (changed furniture,
    /// people, light).
    pub splits: Vec<SplitSummary>,
}

/// One split of a dataset as `data check` reports it.
#[derive(Debug, Clone, Serialize)]
pub struct SplitSummary {
    /// `train`, `same-day` (the `eval` key), `next-day` or `anywhere`.
    pub name: String,
    pub sequences: usize,
    pub samples: usize,
    pub conditions: Option<super::format::SplitConditions>,
}

impl CheckReport {
    /// No dataset-level error and no problem in any sequence.
    pub fn is_ok(&self) -> bool {
        self.errors.is_empty()
            && self.totals.problems() == 0
            && self.sequences.iter().all(|s| s.error.is_none())
    }
}

fn describe(i: &MatchIssue) -> String {
    match i {
        MatchIssue::MissingImage { stamp_ns } => format!("missing image for stamp {stamp_ns}"),
        MatchIssue::MissingScan { stamp_ns } => format!("missing scan for stamp {stamp_ns}"),
        MatchIssue::UnsyncedImage {
            stamp_ns,
            offset_ms,
        } => {
            format!("image for stamp {stamp_ns} is {offset_ms:+.1} ms off")
        }
        MatchIssue::UnsyncedScan {
            stamp_ns,
            offset_ms,
        } => {
            format!("scan for stamp {stamp_ns} is {offset_ms:+.1} ms off")
        }
        MatchIssue::OrphanImage { file } => format!("image {file} has no pose"),
        MatchIssue::OrphanScan { file } => format!("scan {file} has no pose"),
        MatchIssue::BadFileName { file } => format!("file name '{file}' is not <stamp>.<ext>"),
        MatchIssue::BadPoseRow { line, message } => format!("poses.csv line {line}: {message}"),
        MatchIssue::DuplicateStamp { stamp_ns } => format!("duplicate pose stamp {stamp_ns}"),
    }
}

/// Validates the dataset at `root`.
pub fn check(root: &Path, opts: &CheckOptions) -> CheckReport {
    let mut errors = Vec::new();
    let meta = match SiteMeta::read(root) {
        Ok(m) => Some(m),
        Err(e) => {
            errors.push(format!("site.toml: {e}"));
            None
        }
    };
    let tol = meta
        .as_ref()
        .map(|m| m.tolerance_ns())
        .unwrap_or(50_000_000);
    let names = match list_sequences(root) {
        Ok(n) => n,
        Err(e) => {
            errors.push(format!("sequences: {e}"));
            Vec::new()
        }
    };
    if names.is_empty() && errors.is_empty() {
        errors.push("sequences/ holds no sequence".into());
    }
    let mut split_names: Vec<(String, Vec<String>)> = Vec::new();
    let mut conditions = std::collections::BTreeMap::new();
    match Splits::read(root) {
        Ok(s) => {
            for (name, list) in [
                ("train", &s.train),
                ("same-day", &s.eval),
                ("next-day", &s.next_day),
                ("anywhere", &s.anywhere),
            ] {
                if !list.is_empty() {
                    split_names.push((name.to_string(), list.clone()));
                }
            }
            conditions = s.conditions.clone();
            for n in s.all() {
                if !names.contains(n) {
                    errors.push(format!("splits.toml: sequence '{n}' does not exist"));
                }
            }
            for n in s.overlap() {
                let other = if s.eval.iter().any(|e| e == n) {
                    "eval"
                } else if s.next_day.iter().any(|e| e == n) {
                    "next-day"
                } else {
                    "anywhere"
                };
                errors.push(format!(
                    "splits.toml: sequence '{n}' is in both train and {other}"
                ));
            }
        }
        Err(e) => errors.push(format!("splits.toml: {e}")),
    }
    let mut sequences = Vec::new();
    let mut totals = Counts::default();
    for name in &names {
        let rep = check_sequence(root, name, tol, opts);
        totals.add(&rep.counts);
        sequences.push(rep);
    }
    let splits = split_names
        .into_iter()
        .map(|(name, list)| SplitSummary {
            sequences: list.len(),
            samples: sequences
                .iter()
                .filter(|r| list.contains(&r.name))
                .map(|r| r.counts.samples)
                .sum(),
            conditions: conditions.get(&name).cloned(),
            name,
        })
        .collect();
    CheckReport {
        root: root.display().to_string(),
        site: meta.map(|m| m.name),
        errors,
        sequences,
        totals,
        splits,
    }
}

fn check_sequence(root: &Path, name: &str, tol: i64, opts: &CheckOptions) -> SequenceReport {
    let mut counts = Counts {
        sequences: 1,
        ..Default::default()
    };
    let idx = match index_sequence(root, name, tol) {
        Ok(i) => i,
        Err(e) => {
            return SequenceReport {
                name: name.into(),
                counts,
                error: Some(e.to_string()),
                examples: Vec::new(),
            }
        }
    };
    counts.pose_rows = idx.pose_rows;
    let mut examples: Vec<(usize, String)> = Vec::new();
    let mut per_kind = std::collections::BTreeMap::<usize, usize>::new();
    let mut note = |kind: usize, text: String, ex: &mut Vec<(usize, String)>| {
        let n = per_kind.entry(kind).or_insert(0);
        *n += 1;
        if *n <= opts.examples {
            ex.push((kind, text));
        }
    };
    for i in &idx.issues {
        let kind = match i {
            MatchIssue::MissingImage { .. } => {
                counts.missing_images += 1;
                0
            }
            MatchIssue::MissingScan { .. } => {
                counts.missing_scans += 1;
                1
            }
            MatchIssue::UnsyncedImage { .. } => {
                counts.unsynced_images += 1;
                2
            }
            MatchIssue::UnsyncedScan { .. } => {
                counts.unsynced_scans += 1;
                3
            }
            MatchIssue::OrphanImage { .. } => {
                counts.orphan_images += 1;
                4
            }
            MatchIssue::OrphanScan { .. } => {
                counts.orphan_scans += 1;
                5
            }
            MatchIssue::BadFileName { .. } => {
                counts.bad_file_names += 1;
                6
            }
            MatchIssue::BadPoseRow { .. } => {
                counts.bad_pose_rows += 1;
                7
            }
            MatchIssue::DuplicateStamp { .. } => {
                counts.duplicate_stamps += 1;
                8
            }
        };
        note(kind, describe(i), &mut examples);
    }
    // Read every matched scan and (optionally) decode every image.
    let limits = ImageLimits::default();
    let results: Vec<(Option<String>, Option<String>, bool)> = idx
        .samples
        .par_iter()
        .map(|s| {
            let (scan_err, empty) = match LaserScan::read_file(&s.scan) {
                Ok(scan) => (None, scan.valid_count() == 0),
                Err(e) => (Some(format!("{}: {e}", s.scan.display())), false),
            };
            let img_err = if opts.decode_images {
                match std::fs::read(&s.image) {
                    Ok(b) => decode_image(&b, None, &limits)
                        .err()
                        .map(|e| format!("{}: {e}", s.image.display())),
                    Err(e) => Some(format!("{}: {e}", s.image.display())),
                }
            } else {
                None
            };
            (scan_err, img_err, empty)
        })
        .collect();
    let mut good = 0;
    for (s, (scan_err, img_err, empty)) in idx.samples.iter().zip(results) {
        let ok = scan_err.is_none() && img_err.is_none() && !empty;
        if let Some(e) = scan_err {
            counts.bad_scans += 1;
            note(9, format!("bad scan: {e}"), &mut examples);
        }
        if empty {
            counts.empty_scans += 1;
            note(
                10,
                format!("scan {} has no valid return", s.scan.display()),
                &mut examples,
            );
        }
        if let Some(e) = img_err {
            counts.undecodable_images += 1;
            note(11, format!("undecodable image: {e}"), &mut examples);
        }
        if ok {
            good += 1;
        }
    }
    counts.samples = good;
    examples.sort_by_key(|e| e.0);
    SequenceReport {
        name: name.into(),
        counts,
        error: None,
        examples: examples.into_iter().map(|e| e.1).collect(),
    }
}

impl fmt::Display for CheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "dataset {} (site {})",
            self.root,
            self.site.as_deref().unwrap_or("?")
        )?;
        for e in &self.errors {
            writeln!(f, "  ERROR {e}")?;
        }
        for s in &self.sequences {
            let c = &s.counts;
            if let Some(e) = &s.error {
                writeln!(f, "  {:<12} ERROR {e}", s.name)?;
                continue;
            }
            writeln!(
                f,
                "  {:<12} {:>6} poses {:>6} good samples {:>5} problems",
                s.name,
                c.pose_rows,
                c.samples,
                c.problems()
            )?;
            for ex in &s.examples {
                writeln!(f, "      - {ex}")?;
            }
        }
        let t = &self.totals;
        writeln!(
            f,
            "totals: {} sequences, {} pose rows, {} good samples",
            t.sequences, t.pose_rows, t.samples
        )?;
        let items = [
            ("missing images", t.missing_images),
            ("missing scans", t.missing_scans),
            ("unsynchronised images", t.unsynced_images),
            ("unsynchronised scans", t.unsynced_scans),
            ("images without pose", t.orphan_images),
            ("scans without pose", t.orphan_scans),
            ("bad file names", t.bad_file_names),
            ("bad pose rows", t.bad_pose_rows),
            ("duplicate stamps", t.duplicate_stamps),
            ("bad scans", t.bad_scans),
            ("scans without returns", t.empty_scans),
            ("undecodable images", t.undecodable_images),
        ];
        for (label, n) in items {
            if n > 0 {
                writeln!(f, "  {label}: {n}")?;
            }
        }
        for sp in &self.splits {
            write!(
                f,
                "split {:<9} {:>3} sequences {:>6} good samples",
                sp.name, sp.sequences, sp.samples
            )?;
            if let Some(c) = &sp.conditions {
                let days: Vec<String> = c.days.iter().map(|d| d.to_string()).collect();
                write!(
                    f,
                    "  day {}: furniture changed {:.1} %, people {:.1} per sample ({:.0} % with people), light changed {:.0} %",
                    days.join(","),
                    100.0 * c.changed_furniture,
                    c.people,
                    100.0 * c.with_people,
                    100.0 * c.changed_light
                )?;
            }
            writeln!(f)?;
        }
        if self.is_ok() {
            writeln!(f, "OK")
        } else {
            writeln!(f, "PROBLEMS FOUND")
        }
    }
}
