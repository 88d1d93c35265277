//! The `fusionloc model` and `fusionloc predict` commands end to end.

use std::path::Path;
use std::process::Command;

fn fusionloc(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_fusionloc"))
        .args(args)
        .env("FUSIONLOC_LOG", "warn")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn init_summary_predict_bench() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.safetensors");
    let (ok, out, err) = fusionloc(&[
        "model",
        "init",
        "--variant",
        "fusionloc",
        "--backbone",
        "small",
        "--d-img",
        "64",
        "--d-scan",
        "64",
        "--heads",
        "2",
        "--layers",
        "2",
        "--image-size",
        "32",
        "--points",
        "256",
        "--seed",
        "3",
        "--out",
        p(&m),
    ]);
    assert!(ok, "{out}{err}");
    let (ok, out, err) = fusionloc(&["model", "summary", "--json", p(&m)]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["config"]["variant"], "fusionloc");
    assert_eq!(v["config"]["preprocess"]["num_points"], 256);
    assert!(v["parameters"].as_u64().unwrap() > 10_000);
    assert!(v["gflops_per_sample"].as_f64().unwrap() > 0.0);
    let (ok, text, _) = fusionloc(&["model", "summary", p(&m)]);
    assert!(ok && text.contains("parameters") && text.contains("FLOPs/sample"));

    // inputs: a PNG frame and a CSV scan of a square room
    let img = dir.path().join("f.png");
    image::RgbImage::from_fn(80, 60, |x, y| {
        image::Rgb([(x * 3) as u8, (y * 4) as u8, 90])
    })
    .save(&img)
    .unwrap();
    let scan = fusionloc::sensor::LaserScan {
        angle_min: -3.1,
        angle_increment: 0.01,
        range_min: 0.1,
        range_max: 12.0,
        ranges: (0..620)
            .map(|i| 2.0 + ((i as f32) * 0.05).sin() * 0.5)
            .collect(),
    };
    let csv = dir.path().join("s.csv");
    std::fs::write(&csv, scan.to_csv()).unwrap();
    let (ok, out, err) = fusionloc(&[
        "predict",
        "--model",
        p(&m),
        "--image",
        p(&img),
        "--scan",
        p(&csv),
    ]);
    assert!(ok, "{err}");
    let pose: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    for k in ["x", "y", "theta"] {
        assert!(pose[k].as_f64().unwrap().is_finite(), "{out}");
    }
    // the same inputs give the same answer
    let (_, again, _) = fusionloc(&[
        "predict",
        "--model",
        p(&m),
        "--image",
        p(&img),
        "--scan",
        p(&csv),
    ]);
    assert_eq!(out, again);
    // a missing input is a clear error
    let (ok, _, err) = fusionloc(&["predict", "--model", p(&m), "--scan", p(&csv)]);
    assert!(!ok && err.contains("--image"), "{err}");

    let (ok, out, err) = fusionloc(&["model", "bench", p(&m), "--batch", "1,2", "--iters", "1"]);
    assert!(ok, "{err}");
    assert!(
        out.contains("ms/sample") && out.contains("\"batch\":2"),
        "{out}"
    );

    // a corrupt file is refused with a message, not a panic
    let bad = dir.path().join("bad.safetensors");
    std::fs::write(&bad, b"definitely not a model").unwrap();
    let (ok, _, err) = fusionloc(&["model", "summary", p(&bad)]);
    assert!(
        !ok && err.contains("invalid model file") && !err.contains("panicked"),
        "{err}"
    );
}

#[test]
fn invalid_init_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.safetensors");
    let (ok, _, err) = fusionloc(&[
        "model",
        "init",
        "--heads",
        "8",
        "--d-img",
        "96",
        "--out",
        p(&m),
    ]);
    assert!(!ok && err.contains("multiple of 8 * heads"), "{err}");
    assert!(!m.exists());
    let (ok, _, err) = fusionloc(&["model", "init", "--variant", "nope", "--out", p(&m)]);
    assert!(!ok && err.contains("unknown variant"), "{err}");
}

#[test]
fn import_backbone_command() {
    use candle_core::{Device, Tensor};
    use fusionloc::model::{expected_tensors, read_config};
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.safetensors");
    let (ok, _, err) = fusionloc(&[
        "model",
        "init",
        "--variant",
        "atloc",
        "--backbone",
        "small",
        "--d-img",
        "64",
        "--image-size",
        "32",
        "--out",
        p(&m),
    ]);
    assert!(ok, "{err}");
    let cfg = read_config(&std::fs::read(&m).unwrap()).unwrap();
    let mut tv: Vec<(String, Tensor)> = expected_tensors(&cfg)
        .unwrap()
        .into_iter()
        .filter_map(|(k, s)| {
            k.strip_prefix("image.backbone.")
                .map(|t| (t.to_string(), s))
        })
        .map(|(k, s)| (k, Tensor::full(0.25f32, s, &Device::Cpu).unwrap()))
        .collect();
    tv.push((
        "bn1.num_batches_tracked".into(),
        Tensor::new(7i64, &Device::Cpu).unwrap(),
    ));
    tv.push((
        "fc.weight".into(),
        Tensor::zeros((1000, 64), candle_core::DType::F32, &Device::Cpu).unwrap(),
    ));
    let tvp = dir.path().join("tv.safetensors");
    std::fs::write(&tvp, safetensors::serialize(tv, None).unwrap()).unwrap();
    let (ok, out, err) = fusionloc(&[
        "model",
        "import-backbone",
        "--torchvision",
        p(&tvp),
        "--into",
        p(&m),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("imported"), "{out}");
    let (_, t) = fusionloc::model::load_model_file(&m, &Device::Cpu).unwrap();
    let v: Vec<f32> = t["image.backbone.layer2.0.downsample.0.weight"]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(v.iter().all(|x| *x == 0.25));
    // a wrong file is refused and the model is left intact
    let before = std::fs::read(&m).unwrap();
    let (ok, _, err) = fusionloc(&[
        "model",
        "import-backbone",
        "--torchvision",
        p(&m),
        "--into",
        p(&m),
    ]);
    assert!(!ok && err.contains("no such tensor"), "{err}");
    assert_eq!(std::fs::read(&m).unwrap(), before);
}

#[test]
fn init_defaults_to_the_paper_forms_and_takes_the_old_ones_as_options() {
    let dir = tempfile::tempdir().unwrap();
    let config_of = |extra: &[&str], name: &str| -> serde_json::Value {
        let m = dir.path().join(name);
        let mut args = vec![
            "model",
            "init",
            "--variant",
            "pointloc",
            "--d-scan",
            "64",
            "--points",
            "128",
            "--out",
            p(&m),
        ];
        args.extend_from_slice(extra);
        let (ok, out, err) = fusionloc(&args);
        assert!(ok, "{out}{err}");
        let (ok, out, err) = fusionloc(&["model", "summary", "--json", p(&m)]);
        assert!(ok, "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        v["config"].clone()
    };
    let new = config_of(&[], "new.safetensors");
    assert_eq!(new["scan_attention"], "point");
    assert_eq!(new["loss_reduction"], "sum");
    let old = config_of(
        &["--scan-attention", "channel", "--loss-reduction", "mean"],
        "old.safetensors",
    );
    assert_eq!(old["scan_attention"], "channel");
    assert_eq!(old["loss_reduction"], "mean");
    let (ok, _, err) = fusionloc(&[
        "model",
        "init",
        "--scan-attention",
        "gate",
        "--out",
        p(&dir.path().join("x.safetensors")),
    ]);
    assert!(!ok && err.contains("point|channel"), "{err}");
}
