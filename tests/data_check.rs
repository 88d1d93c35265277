//! `data check`: the validator catches broken datasets and never panics.

use fusionloc::data::{check, CheckOptions, Dataset};
use fusionloc::sim::{self, CameraSpec, GenerateOptions, Site, SiteSpec};
use std::path::{Path, PathBuf};
use std::process::Command;

fn make(dir: &Path) {
    let site = Site::from_spec(SiteSpec::rect_room("chk", 8.0, 6.0, 4)).unwrap();
    let o = GenerateOptions {
        seed: 1,
        camera: CameraSpec::default().scaled(105, 60),
        ..Default::default()
    };
    sim::generate(&site, &o, dir, &|_| {}).unwrap();
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    v.sort();
    v
}

fn cli(dir: &Path, json: bool) -> (i32, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fusionloc"));
    c.args(["--log", "error", "data", "check"]).arg(dir);
    if json {
        c.arg("--json");
    }
    let out = c.output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).to_string(),
    )
}

#[test]
fn clean_dataset_passes() {
    let d = tempfile::tempdir().unwrap();
    make(d.path());
    let r = check(d.path(), &CheckOptions::default());
    assert!(r.is_ok(), "{r}");
    assert_eq!(r.totals.samples, 8);
    assert_eq!(r.totals.sequences, 2);
    let (code, out) = cli(d.path(), false);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("OK"));
}

#[test]
fn catches_missing_image_truncated_scan_and_bad_jpeg() {
    let d = tempfile::tempdir().unwrap();
    make(d.path());
    let seq = d.path().join("sequences/seq-01");
    let imgs = files(&seq.join("images"));
    let scans = files(&seq.join("scans"));
    std::fs::remove_file(&imgs[0]).unwrap();
    let bytes = std::fs::read(&scans[1]).unwrap();
    std::fs::write(&scans[1], &bytes[..bytes.len() - 7]).unwrap();
    std::fs::write(&imgs[2], b"\xFF\xD8\xFFnot really a jpeg").unwrap();
    let r = check(d.path(), &CheckOptions::default());
    assert!(!r.is_ok());
    assert_eq!(r.totals.missing_images, 1, "{r}");
    assert_eq!(r.totals.bad_scans, 1, "{r}");
    assert_eq!(r.totals.undecodable_images, 1, "{r}");
    assert_eq!(r.totals.samples, 5);
    let (code, out) = cli(d.path(), true);
    assert_ne!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["totals"]["missing_images"], 1);
    // The loader's view skips the sample without an image.
    let ds = Dataset::open(d.path()).unwrap();
    assert_eq!(ds.sequence("seq-01").unwrap().samples.len(), 3);
}

#[test]
fn catches_unsynchronised_and_orphan_files() {
    let d = tempfile::tempdir().unwrap();
    make(d.path());
    let seq = d.path().join("sequences/seq-02");
    let imgs = files(&seq.join("images"));
    // Move one image 200 ms away from its pose: unsynchronised, not missing.
    let stem: i64 = imgs[1]
        .file_stem()
        .unwrap()
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    std::fs::rename(
        &imgs[1],
        seq.join(format!("images/{}.jpg", stem + 200_000_000)),
    )
    .unwrap();
    std::fs::write(seq.join("scans/notes.txt"), "hello").unwrap();
    std::fs::copy(&files(&seq.join("scans"))[0], seq.join("scans/1.scan")).unwrap();
    let r = check(d.path(), &CheckOptions::default());
    assert_eq!(r.totals.unsynced_images, 1, "{r}");
    assert_eq!(r.totals.missing_images, 0, "{r}");
    assert_eq!(r.totals.bad_file_names, 1, "{r}");
    assert_eq!(r.totals.orphan_scans, 1, "{r}");
    assert!(!r.is_ok());
}

#[test]
fn broken_datasets_are_reported_not_panicked_on() {
    let empty = tempfile::tempdir().unwrap();
    let r = check(empty.path(), &CheckOptions::default());
    assert!(!r.is_ok());
    assert!(r.errors.len() >= 2, "{r}");
    assert!(Dataset::open(empty.path()).is_err());
    let (code, _) = cli(&empty.path().join("does-not-exist"), false);
    assert_ne!(code, 0);

    let d = tempfile::tempdir().unwrap();
    make(d.path());
    std::fs::write(
        d.path().join("sequences/seq-01/poses.csv"),
        b"\x00\x01garbage",
    )
    .unwrap();
    std::fs::write(
        d.path().join("splits.toml"),
        "train = [\"seq-01\", \"seq-77\"]\n",
    )
    .unwrap();
    std::fs::remove_dir_all(d.path().join("sequences/seq-02/scans")).unwrap();
    let r = check(d.path(), &CheckOptions::default());
    assert!(!r.is_ok());
    assert!(r.sequences[0].error.is_some(), "{r}");
    assert_eq!(r.sequences[1].counts.missing_scans, 4, "{r}");
    assert!(r.errors.iter().any(|e| e.contains("seq-77")), "{r}");
}

#[test]
fn csv_scans_and_decimal_second_stamps_are_accepted() {
    let d = tempfile::tempdir().unwrap();
    make(d.path());
    let seq = d.path().join("sequences/seq-01");
    // Rewrite the sequence with seconds stamps and CSV scans, as a recording might come in.
    let (rows, _) = fusionloc::data::format::read_poses(&seq.join("poses.csv")).unwrap();
    let mut csv = String::from("stamp,x,y,z,qx,qy,qz,qw\n");
    for r in &rows {
        let ns = r.stamp_ns;
        let secs = format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000);
        csv.push_str(&format!(
            "{secs},{},{},{},{},{},{},{}\n",
            r.x, r.y, r.z, r.q[0], r.q[1], r.q[2], r.q[3]
        ));
        let bin = seq.join(format!("scans/{ns}.scan"));
        let scan = fusionloc::sensor::LaserScan::read_file(&bin).unwrap();
        std::fs::remove_file(&bin).unwrap();
        // Scan stamped 20 ms late: inside the 50 ms tolerance.
        std::fs::write(
            seq.join(format!("scans/{}.csv", ns + 20_000_000)),
            scan.to_csv(),
        )
        .unwrap();
    }
    std::fs::write(seq.join("poses.csv"), csv).unwrap();
    let r = check(d.path(), &CheckOptions::default());
    assert!(r.is_ok(), "{r}");
    let ds = Dataset::open(d.path()).unwrap();
    let s = ds.sequence("seq-01").unwrap();
    assert_eq!(s.samples.len(), 4);
    assert!(s.samples[0].scan.extension().unwrap() == "csv");
    assert_eq!(s.samples[0].stamp_ns, rows[0].stamp_ns);
}

#[test]
fn a_sequence_in_both_splits_is_refused_by_check_and_open() {
    let d = tempfile::tempdir().unwrap();
    make(d.path());
    assert!(Dataset::open(d.path()).is_ok());
    std::fs::write(
        d.path().join("splits.toml"),
        "train = [\"seq-01\", \"seq-02\"]\neval = [\"seq-02\"]\n",
    )
    .unwrap();
    let r = check(d.path(), &CheckOptions::default());
    assert!(
        r.errors
            .iter()
            .any(|e| e.contains("'seq-02' is in both train and eval")),
        "{r}"
    );
    let err = Dataset::open(d.path()).unwrap_err();
    assert!(
        matches!(err, fusionloc::data::DataError::OverlappingSplits(ref s) if s == "'seq-02'"),
        "{err}"
    );
}
