//! Dataset format: stamps, poses.csv and the yaw formula.

use fusionloc::data::format::{read_poses, write_poses};
use fusionloc::data::{parse_stamp, PoseRow};
use fusionloc::sensor::Pose2;
use std::f64::consts::{FRAC_1_SQRT_2, PI};

#[test]
fn stamps_in_nanoseconds_or_fixed_decimal_seconds() {
    assert_eq!(
        parse_stamp("1700000000123456789"),
        Some(1_700_000_000_123_456_789)
    );
    assert_eq!(parse_stamp("1700000000.5"), Some(1_700_000_000_500_000_000));
    assert_eq!(parse_stamp("12.000000001"), Some(12_000_000_001));
    assert_eq!(parse_stamp("0"), Some(0));
    for bad in [
        "",
        "abc",
        "1.",
        ".5",
        "1.1234567891",
        "-5",
        "1e9",
        "99999999999999999999",
    ] {
        assert_eq!(parse_stamp(bad), None, "{bad}");
    }
}

#[test]
fn poses_csv_round_trip_and_paper_yaw() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("poses.csv");
    let poses = [
        Pose2::new(1.0, 2.0, 0.0),
        Pose2::new(-3.5, 0.25, PI / 2.0),
        Pose2::new(10.0, 7.0, -2.5),
        Pose2::new(0.0, 0.0, 3.0),
    ];
    let rows: Vec<PoseRow> = poses
        .iter()
        .enumerate()
        .map(|(i, p)| PoseRow::from_pose(1_000_000_000 * (i as i64 + 1), p))
        .collect();
    write_poses(&path, &rows).unwrap();
    let (back, bad) = read_poses(&path).unwrap();
    assert!(bad.is_empty());
    assert_eq!(back.len(), 4);
    for (r, p) in back.iter().zip(&poses) {
        let q = r.pose2();
        assert!(q.position_error(p) < 1e-6);
        assert!(q.orientation_error_deg(p) < 1e-6, "{q:?} vs {p:?}");
    }
    // Hand-written rows: known quaternions, seconds stamps, and a
    // non-planar one where the paper's formula still gives the heading.
    let text = "stamp,x,y,z,qx,qy,qz,qw\n\
        1.000000,0,0,0,0,0,0,1\n\
        2.000000,0,0,0,0,0,0.7071067811865476,0.7071067811865476\n\
        3.000000,0,0,0,0,0,1,0\n\
        4.000000,0,0,0,0.7071067811865476,0.7071067811865476,0,0\n\
        5.5,1,2\n\
        x,0,0,0,0,0,0,1\n\
        6.0,0,0,0,0,0,0,2\n";
    std::fs::write(&path, text).unwrap();
    let (rows, bad) = read_poses(&path).unwrap();
    assert_eq!(rows.len(), 4);
    assert_eq!(
        bad.len(),
        3,
        "short row, bad stamp, non-unit quaternion: {bad:?}"
    );
    assert_eq!(rows[0].stamp_ns, 1_000_000_000);
    let yaw: Vec<f64> = rows.iter().map(|r| r.pose2().theta).collect();
    assert!(yaw[0].abs() < 1e-12);
    assert!((yaw[1] - PI / 2.0).abs() < 1e-12);
    assert!((yaw[2].abs() - PI).abs() < 1e-12);
    // q = (s, s, 0, 0): a 180 degree turn about the (1,1,0) axis; the
    // formula atan2(2(qx qy + qw qz), 1 - 2(qy^2 + qz^2)) = atan2(1, 0).
    let _ = FRAC_1_SQRT_2;
    assert!((yaw[3] - PI / 2.0).abs() < 1e-12, "{}", yaw[3]);
    std::fs::write(&path, "time,x,y\n1,2,3\n").unwrap();
    assert!(read_poses(&path).is_err(), "wrong header");
}
