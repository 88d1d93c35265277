//! The demo at its smallest setting, as CI runs it: every stage runs and the
//! report carries real, computed error figures.

use std::process::Command;

#[test]
fn quick_demo_reports_computed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let status = Command::new(env!("CARGO_BIN_EXE_fusionloc"))
        .args(["demo", "--quick", "--out"])
        .arg(&out)
        .env("FUSIONLOC_LOG", "warn")
        .status()
        .unwrap();
    assert!(status.success(), "demo failed: {status}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let avg = &report["eval"]["average"];
    for k in [
        "median_position_m",
        "mean_position_m",
        "median_orientation_deg",
        "mean_orientation_deg",
    ] {
        let v = avg[k].as_f64().unwrap_or(f64::NAN);
        assert!(v.is_finite() && v > 0.0, "eval {k} = {v}");
    }
    let fleet = &report["fleet"];
    let ok = fleet["ok"].as_u64().unwrap();
    assert!(ok > 0, "no robot got a pose: {fleet}");
    let pe = fleet["pose_error"]["mean_position_m"].as_f64().unwrap();
    assert!(pe.is_finite() && pe > 0.0);
    // The served poses are the model's: errors are in a plausible range for the site.
    assert!(pe < 30.0, "mean position error {pe} m is outside the site");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("Accuracy on the eval sequences"));
    assert!(out.join("model.safetensors").exists());
    assert!(std::fs::read_dir(out.join("plots")).unwrap().count() > 0);
}
