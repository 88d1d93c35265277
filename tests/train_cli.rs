//! `fusionloc train` as a user runs it: Ctrl-C, devices, a pretrained backbone.

use candle_core::{DType, Device, Tensor};
use fusionloc::model::BACKBONE_PREFIX;
use fusionloc::model::{expected_tensors, ModelConfig, Variant};
use fusionloc::sim::{self, CameraSpec, GenerateOptions, Site};
use fusionloc::train::log::{checkpoint_path, metrics_csv_path, read_records};
use std::collections::HashMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn site_dir() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let site = Site::builtin("set01").unwrap();
        let opts = GenerateOptions {
            seed: 3,
            scale: 0.03,
            camera: CameraSpec::default().scaled(64, 36),
            ..Default::default()
        };
        sim::generate(&site, &opts, dir.path(), &|_| {}).unwrap();
        dir
    })
    .path()
}

fn exe() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fusionloc"))
}

const TINY: [&str; 16] = [
    "--backbone",
    "small",
    "--image-size",
    "32",
    "--points",
    "64",
    "--d-img",
    "64",
    "--d-scan",
    "64",
    "--heads",
    "2",
    "--layers",
    "1",
    "--batch",
    "8",
];

#[test]
fn ctrl_c_saves_checkpoint_and_model_and_resume_finishes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    let child = exe()
        .args([
            "train",
            "--variant",
            "fusionloc",
            "--epochs",
            "500",
            "--quiet",
            "--data",
        ])
        .arg(site_dir())
        .args(TINY)
        .arg("--out")
        .arg(&out)
        .env("FUSIONLOC_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the first epoch's row, then interrupt.
    let csv = metrics_csv_path(&out);
    let t0 = Instant::now();
    while !csv.exists() || read_records(&csv).map(|r| r.is_empty()).unwrap_or(true) {
        assert!(t0.elapsed() < Duration::from_secs(300), "no epoch finished");
        std::thread::sleep(Duration::from_millis(100));
    }
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let o = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("stopped after"), "{stdout}");
    assert!(out.exists() && checkpoint_path(&out).exists());
    let (cfg, _) = fusionloc::model::load_model_file(&out, &Device::Cpu).unwrap();
    let t = cfg.training.unwrap();
    assert_eq!(t["stopped_early"], true);
    let done = t["epochs"].as_u64().unwrap();
    assert!(done < 500);
    // Resume to one epoch past where it stopped.
    let target = (done + 1).to_string();
    let o = exe()
        .args([
            "train",
            "--variant",
            "fusionloc",
            "--quiet",
            "--epochs",
            &target,
            "--data",
        ])
        .arg(site_dir())
        .args(TINY)
        .arg("--resume")
        .arg(checkpoint_path(&out))
        .arg("--out")
        .arg(&out)
        .env("FUSIONLOC_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recs = read_records(&csv).unwrap();
    assert_eq!(recs.last().unwrap().epoch as u64, done + 1);
    let epochs: Vec<usize> = recs.iter().map(|r| r.epoch).collect();
    assert_eq!(epochs, (1..=done as usize + 1).collect::<Vec<_>>());
}

#[test]
fn cuda_without_the_feature_is_a_clear_error() {
    if cfg!(feature = "cuda") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let o = exe()
        .args([
            "train",
            "--variant",
            "atloc",
            "--device",
            "cuda:0",
            "--data",
        ])
        .arg(site_dir())
        .arg("--out")
        .arg(dir.path().join("m.safetensors"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--features cuda"), "{err}");
    let o = exe()
        .args(["train", "--variant", "atloc", "--device", "tpu", "--data"])
        .arg(site_dir())
        .arg("--out")
        .arg(dir.path().join("m.safetensors"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("cpu or cuda:N"));
}

#[test]
fn pretrained_backbone_is_loaded_before_training() {
    let dir = tempfile::tempdir().unwrap();
    // A torchvision-style state_dict for the small backbone: every tensor 0.25,
    // plus fc.* and num_batches_tracked, which the import skips.
    let mut cfg = ModelConfig::tiny(Variant::AtLoc, 32, 64);
    cfg.d_img = 64;
    let mut tv: HashMap<String, Tensor> = HashMap::new();
    for (name, shape) in expected_tensors(&cfg).unwrap() {
        if let Some(n) = name.strip_prefix(BACKBONE_PREFIX) {
            tv.insert(
                n.to_string(),
                Tensor::full(0.25f32, shape, &Device::Cpu).unwrap(),
            );
            if n.ends_with("running_var") {
                let nbt = n.replace("running_var", "num_batches_tracked");
                tv.insert(nbt, Tensor::zeros((), DType::I64, &Device::Cpu).unwrap());
            }
        }
    }
    tv.insert(
        "fc.weight".into(),
        Tensor::zeros((1000, 64), DType::F32, &Device::Cpu).unwrap(),
    );
    tv.insert(
        "fc.bias".into(),
        Tensor::zeros(1000, DType::F32, &Device::Cpu).unwrap(),
    );
    let tv_path = dir.path().join("tv.safetensors");
    candle_core::safetensors::save(&tv, &tv_path).unwrap();
    let out = dir.path().join("m.safetensors");
    // lr 0: Adam leaves the weights as imported (the running stats still move).
    let o = exe()
        .args([
            "train",
            "--variant",
            "atloc",
            "--epochs",
            "1",
            "--lr",
            "0",
            "--quiet",
            "--data",
        ])
        .arg(site_dir())
        .args(TINY)
        .arg("--pretrained-backbone")
        .arg(&tv_path)
        .arg("--out")
        .arg(&out)
        .env("FUSIONLOC_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (cfg, t) = fusionloc::model::load_model_file(&out, &Device::Cpu).unwrap();
    let w = t[&format!("{BACKBONE_PREFIX}conv1.weight")]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(w.iter().all(|v| *v == 0.25));
    assert!(cfg.training.unwrap()["pretrained_backbone"].is_string());
    // A file that does not fit is refused with the tensor named.
    tv.insert(
        "conv1.weight".into(),
        Tensor::zeros((3, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&tv, &tv_path).unwrap();
    let o = exe()
        .args([
            "train",
            "--variant",
            "atloc",
            "--epochs",
            "1",
            "--quiet",
            "--data",
        ])
        .arg(site_dir())
        .args(TINY)
        .arg("--pretrained-backbone")
        .arg(&tv_path)
        .arg("--out")
        .arg(dir.path().join("x.safetensors"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("conv1.weight"));
}

#[test]
fn uncertainty_head_trains_evaluates_calibrates_and_benches() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("u.safetensors");
    let o = exe()
        .args([
            "train",
            "--variant",
            "fusionloc",
            "--uncertainty",
            "--uncertainty-samples",
            "4",
            "--epochs",
            "2",
            "--lr",
            "1e-3",
            "--quiet",
            "--data",
        ])
        .arg(site_dir())
        .args(TINY)
        .arg("--out")
        .arg(&out)
        .env("FUSIONLOC_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (cfg, t) = fusionloc::model::load_model_file(&out, &Device::Cpu).unwrap();
    assert_eq!(cfg.uncertainty.as_ref().unwrap().samples, 4);
    assert!(cfg.calibration.is_none());
    assert!(t.contains_key("heads.scale.0.weight"));
    // Resuming without --uncertainty is refused with the setting named.
    let o = exe()
        .args([
            "train",
            "--variant",
            "fusionloc",
            "--epochs",
            "3",
            "--quiet",
            "--data",
        ])
        .arg(site_dir())
        .args(TINY)
        .arg("--resume")
        .arg(checkpoint_path(&out))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("uncertainty"));

    let json = dir.path().join("eval.json");
    let plots = dir.path().join("plots");
    let o = exe()
        .args(["eval", "--model"])
        .arg(&out)
        .arg("--data")
        .arg(site_dir())
        .arg("--json-out")
        .arg(&json)
        .arg("--plots")
        .arg(&plots)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("AUSE") && text.contains(" 80 %"), "{text}");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let keep = v["uncertainty"]["keep"].as_array().unwrap();
    assert_eq!(keep.len(), 4);
    assert_eq!(keep[2]["keep_percent"], 80);
    assert!(v["uncertainty"]["position"]["ause"].is_number());
    assert!(plots.join("sparsification.png").exists());
    let (cfg, _) = fusionloc::model::load_model_file(&out, &Device::Cpu).unwrap();
    let cal = cfg.calibration.expect("eval stored the calibration");
    assert_eq!(cal.score_quantiles.len(), 101);
    assert_eq!(cal.split, "eval");
    let o = exe().args(["model", "summary"]).arg(&out).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("calibration  "));
    let o = exe()
        .args(["model", "bench", "--batch", "1", "--iters", "2"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("with uncertainty"));
}

/// `eval --baselines` without a model: the three training-free answers, as
/// a user runs them to see what a learned model adds.
#[test]
fn eval_baselines_need_no_model_and_the_scan_neighbour_beats_the_mean_pose() {
    let out = exe()
        .args(["eval", "--data"])
        .arg(site_dir())
        .args(["--baselines", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let b = &json["baselines"];
    for name in ["mean-pose", "scan-neighbour", "image-neighbour"] {
        assert!(
            b[name]["average"]["median_position_m"].as_f64().is_some(),
            "{name} missing in {b}"
        );
    }
    // The eval sequences drive through the rooms the training sequences
    // cover, so the nearest training scan lands near the truth while the
    // mean pose sits in the middle of the site.
    let scan = b["scan-neighbour"]["pooled"]["mean_position_m"]
        .as_f64()
        .unwrap();
    let mean = b["mean-pose"]["pooled"]["mean_position_m"]
        .as_f64()
        .unwrap();
    assert!(scan < mean, "scan neighbour {scan} m vs mean pose {mean} m");

    // Without --baselines a model is required; on the train split the
    // baselines would look up their own answers.
    let no_model = exe()
        .args(["eval", "--data"])
        .arg(site_dir())
        .output()
        .unwrap();
    assert!(!no_model.status.success());
    let on_train = exe()
        .args(["eval", "--data"])
        .arg(site_dir())
        .args(["--baselines", "--split", "train"])
        .output()
        .unwrap();
    assert!(!on_train.status.success());
    assert!(String::from_utf8_lossy(&on_train.stderr).contains("remember the train split"));
}

/// Issue 16: the CPU training kernels (packed convolutions, fused batch
/// norm, fused Adam) and candle's tensor-op path (`FUSIONLOC_NO_TRAIN_KERNELS`)
/// train the same model to nearly the same losses over a few epochs of every
/// layer kind. The gradients agree within 1e-4 per kernel and 1e-3 through a
/// whole model (tests/model_core.rs), but Adam moves every weight by about
/// lr whatever its gradient's size, so rounding-level differences in
/// near-zero gradients move the run: measured 0.1 %, 0.9 % and 1.8 % after
/// epochs 1-3 with the batch norm of 2026-12-16, 0.81 %, 0.08 % and 0.3 %
/// with its two-pass statistics of 2026-12-17 (closer to candle's per step:
/// tests/model_core.rs went from 1.5e-4 to 8.5e-5), so the difference is
/// not a measure of accuracy and does not grow steadily. The bounds are 2 %
/// after the first epoch and 5 % after the others: the gradients
/// themselves are pinned much tighter by tests/model_core.rs, this test
/// guards the training loop around them.
#[test]
fn training_kernels_and_candle_ops_train_alike() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, old_path: bool| {
        let out = dir.path().join(format!("{name}.safetensors"));
        let mut cmd = exe();
        cmd.args([
            "train",
            "--variant",
            "fusionloc",
            "--norm",
            "bn",
            "--epochs",
            "3",
            "--seed",
            "5",
            "--quiet",
            "--data",
        ])
        .arg(site_dir())
        .args(TINY)
        .arg("--out")
        .arg(&out)
        .env("FUSIONLOC_LOG", "warn");
        if old_path {
            cmd.env("FUSIONLOC_NO_TRAIN_KERNELS", "1");
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        read_records(&metrics_csv_path(&out)).unwrap()
    };
    let new = run("kernels", false);
    let old = run("candle", true);
    assert_eq!(new.len(), 3);
    assert_eq!(old.len(), 3);
    let mut differs = false;
    for (a, b) in new.iter().zip(&old) {
        differs |= a.loss != b.loss;
        let rel = (a.loss - b.loss).abs() / b.loss.abs().max(1e-3);
        eprintln!(
            "epoch {}: loss {} vs {} ({rel:.1e})",
            a.epoch, a.loss, b.loss
        );
        let bound = if a.epoch == 1 { 2e-2 } else { 5e-2 };
        assert!(
            rel < bound,
            "epoch {}: loss {} vs {}",
            a.epoch,
            a.loss,
            b.loss
        );
    }
    // else the environment variable did not switch paths
    assert!(differs, "both runs took the same path");
}

/// A checkpoint written before `scan_attention` / `loss_reduction` existed
/// (its model config lacks both keys) resumes with the same command line,
/// in the old forms; naming a different form is refused with the setting.
#[test]
fn an_old_checkpoint_resumes_in_the_old_forms() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.safetensors");
    let train = |epochs: &str, extra: &[&str]| {
        exe()
            .args([
                "train",
                "--variant",
                "pointloc",
                "--epochs",
                epochs,
                "--quiet",
                "--data",
            ])
            .arg(site_dir())
            .args(TINY)
            .args(extra)
            .arg("--out")
            .arg(&out)
            .env("FUSIONLOC_LOG", "warn")
            .output()
            .unwrap()
    };
    let o = train(
        "1",
        &["--scan-attention", "channel", "--loss-reduction", "mean"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Make it an old checkpoint: drop the two keys from its model config.
    let ck = checkpoint_path(&out);
    let bytes = std::fs::read(&ck).unwrap();
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut md = header.metadata().clone().unwrap();
    let mut meta: serde_json::Value = serde_json::from_str(&md["fusionloc.checkpoint"]).unwrap();
    let mc = meta["model_config"].as_object_mut().unwrap();
    assert_eq!(mc.remove("scan_attention").unwrap(), "channel");
    assert_eq!(mc.remove("loss_reduction").unwrap(), "mean");
    md.insert("fusionloc.checkpoint".into(), meta.to_string());
    std::fs::write(&ck, safetensors::serialize(tensors, Some(md)).unwrap()).unwrap();
    let ck_arg = ck.to_str().unwrap().to_string();
    // A different form than the checkpoint's is refused, naming it.
    let o = train("2", &["--resume", &ck_arg, "--loss-reduction", "sum"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("loss_reduction"), "{err}");
    // Without the options: the checkpoint's forms.
    let o = train("2", &["--resume", &ck_arg]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (cfg, t) = fusionloc::model::load_model_file(&out, &Device::Cpu).unwrap();
    assert_eq!(cfg.scan_attention, fusionloc::model::ScanAttention::Channel);
    assert_eq!(cfg.loss_reduction, fusionloc::model::LossReduction::Mean);
    assert_eq!(t["scan.attention.out.weight"].dims(), &[64, 64]);
    let recs = read_records(&metrics_csv_path(&out)).unwrap();
    assert_eq!(recs.last().unwrap().epoch, 2);
}
