//! Training end to end on a tiny generated site: learning, exact resume,
//! determinism, the metrics CSV, the model file's metadata and `eval` plots.

use fusionloc::data::Dataset;
use fusionloc::model::{build_model, ModelConfig, Predictor, Variant};
use fusionloc::sim::{self, CameraSpec, GenerateOptions, Site};
use fusionloc::train::log::{checkpoint_path, metrics_csv_path, read_records};
use fusionloc::train::metrics::EvalReport;
use fusionloc::train::optim::AdamConfig;
use fusionloc::train::{evaluate_split, pose_stats, train, TrainConfig, TrainRun};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// One tiny site for every test of this binary: the built-in set01 at 4 % of
/// its length (7 train sequences, 111 samples; 3 eval sequences, 48 samples),
/// 64 x 36 images.
fn site_dir() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let site = Site::builtin("set01").unwrap();
        let opts = GenerateOptions {
            seed: 11,
            scale: 0.04,
            camera: CameraSpec::default().scaled(64, 36),
            ..Default::default()
        };
        sim::generate(&site, &opts, dir.path(), &|_| {}).unwrap();
        dir
    })
    .path()
}

fn tiny_config(variant: Variant) -> ModelConfig {
    ModelConfig::tiny(variant, 32, 64)
}

fn run(out: &Path, variant: Variant, epochs: usize, resume: Option<PathBuf>) -> TrainRun {
    TrainRun {
        data: site_dir().to_path_buf(),
        out: out.to_path_buf(),
        model: tiny_config(variant),
        train: TrainConfig {
            epochs,
            batch: 8,
            adam: AdamConfig {
                lr: 3e-3,
                ..AdamConfig::default()
            },
            seed: 5,
            eval_every: 0,
            eval_split: "eval".into(),
            workers: 2,
            max_batches: None,
            jitter: true,
            ..TrainConfig::default()
        },
        pretrained_backbone: None,
        resume,
        device: candle_core::Device::Cpu,
        progress: false,
        command: "test".into(),
    }
}

fn never(_: usize, _: usize) -> bool {
    false
}

fn weights(path: &Path) -> HashMap<String, Vec<f32>> {
    let (_, t) = fusionloc::model::load_model_file(path, &candle_core::Device::Cpu).unwrap();
    t.into_iter()
        .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

/// The untrained model of `r` (same seed, the train split's pose stats).
fn untrained(r: &TrainRun, ds: &Dataset) -> Predictor {
    let mut cfg0 = r.model.clone();
    cfg0.pose_stats = pose_stats(
        &ds.split("train")
            .unwrap()
            .iter()
            .map(|s| s.pose)
            .collect::<Vec<_>>(),
    );
    let dev = candle_core::Device::Cpu;
    let (vm, _, _) = build_model(&cfg0, r.train.seed, &dev).unwrap();
    let bytes = fusionloc::model::model_to_bytes(&vm, &cfg0).unwrap();
    Predictor::from_bytes(&bytes, &dev).unwrap()
}

fn report(p: &Predictor, ds: &Dataset, split: &str) -> EvalReport {
    EvalReport::from_samples(&evaluate_split(p, ds, split, 16).unwrap()).unwrap()
}

#[test]
fn tiny_model_lowers_its_eval_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m.safetensors");
    let mut r = run(&out, Variant::FusionLoc, 8, None);
    r.train.jitter = false;
    let ds = Dataset::open(site_dir()).unwrap();
    let p0 = untrained(&r, &ds);
    let (train0, eval0) = (report(&p0, &ds, "train"), report(&p0, &ds, "eval"));

    let outcome = train(&r, &never).unwrap();
    assert_eq!(outcome.epochs_done, 8);
    assert!(!outcome.stopped);
    assert!(
        (0.0..=1.0).contains(&outcome.loader_wait_fraction),
        "{}",
        outcome.loader_wait_fraction
    );
    let eval1 = outcome.final_eval.clone().expect("final evaluation");
    let dev = candle_core::Device::Cpu;
    let p = Predictor::load(&out, &dev).unwrap();
    let train1 = report(&p, &ds, "train");
    eprintln!(
        "train: {}\n{}\neval: {}\n{}",
        train0.table(),
        train1.table(),
        eval0.table(),
        eval1.table()
    );
    // At this scale (111 training samples, 32 x 32 images, 64 points, 8 epochs)
    // the model fits its training trajectory (position and heading) and the
    // held-out sequences' heading error drops; position on held-out sequences
    // needs more data and epochs than a unit test can afford.
    assert!(
        train1.average.mean_orientation_deg < 0.5 * train0.average.mean_orientation_deg,
        "train mean orientation error {} -> {}",
        train0.average.mean_orientation_deg,
        train1.average.mean_orientation_deg
    );
    assert!(
        eval1.average.mean_orientation_deg < 0.8 * eval0.average.mean_orientation_deg,
        "eval mean orientation error {} -> {}",
        eval0.average.mean_orientation_deg,
        eval1.average.mean_orientation_deg
    );
    assert!(
        train1.average.mean_position_m < 0.8 * train0.average.mean_position_m,
        "train mean position error {} -> {}",
        train0.average.mean_position_m,
        train1.average.mean_position_m
    );

    // The final evaluation went through the serving path: the written file agrees.
    let again = EvalReport::from_samples(&evaluate_split(&p, &ds, "eval", 7).unwrap()).unwrap();
    assert!((again.average.mean_position_m - eval1.average.mean_position_m).abs() < 1e-4);

    // Site id and training summary in the model file's config.
    let cfg = p.config();
    assert_eq!(cfg.site_id.as_deref(), Some("set01"));
    let t = cfg.training.as_ref().expect("training summary");
    assert_eq!(t["epochs"], 8);
    assert_eq!(t["seed"], 5);
    assert_eq!(t["variant"], "fusionloc");
    assert!(t["final_eval"]["average"]["mean_position_m"]
        .as_f64()
        .is_some());
    assert!(t["date"].as_str().unwrap().ends_with('Z'));
    assert_ne!(cfg.pose_stats.std, [1.0, 1.0]);

    // The CSV: one row per epoch, eval columns on the last.
    let recs = read_records(&metrics_csv_path(&out)).unwrap();
    assert_eq!(
        recs.iter().map(|r| r.epoch).collect::<Vec<_>>(),
        (1..=8).collect::<Vec<_>>()
    );
    assert!(recs[..7].iter().all(|r| r.eval.is_none()));
    assert!(recs[7].eval.is_some());
    assert!(recs
        .iter()
        .all(|r| r.loss.is_finite() && r.samples_per_s > 0.0));
    assert!(
        recs[7].loss < recs[0].loss,
        "{} -> {}",
        recs[0].loss,
        recs[7].loss
    );
    assert!(checkpoint_path(&out).exists());
}

#[test]
fn resume_equals_training_straight_through() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.safetensors");
    let b = dir.path().join("b.safetensors");
    let c = dir.path().join("c.safetensors");
    // Straight through: 3 epochs.
    train(&run(&a, Variant::FusionLoc, 3, None), &never).unwrap();
    // Interrupted inside epoch 2 after 3 batches, then resumed to epoch 3.
    let o = train(&run(&b, Variant::FusionLoc, 3, None), &|e, k| {
        e == 2 && k == 3
    })
    .unwrap();
    assert!(o.stopped);
    assert_eq!(o.epochs_done, 1);
    let wb_stopped = weights(&b);
    let o2 = train(
        &run(&b, Variant::FusionLoc, 3, Some(checkpoint_path(&b))),
        &never,
    )
    .unwrap();
    assert!(!o2.stopped);
    assert_eq!(o2.epochs_done, 3);
    let (wa, wb) = (weights(&a), weights(&b));
    assert_eq!(wa.len(), wb.len());
    for (k, va) in &wa {
        assert_eq!(va, &wb[k], "tensor {k} differs after resume");
    }
    // The stopped model really was behind (so the comparison can fail).
    assert!(wa.iter().any(|(k, v)| v != &wb_stopped[k]));
    // The CSV of the resumed run has each epoch once.
    let recs = read_records(&metrics_csv_path(&b)).unwrap();
    assert_eq!(
        recs.iter().map(|r| r.epoch).collect::<Vec<_>>(),
        vec![1, 2, 3]
    );
    let ra = read_records(&metrics_csv_path(&a)).unwrap();
    assert_eq!(ra[2].loss, recs[2].loss);
    // Resume at an epoch boundary too: 2 epochs, then on to 3.
    train(&run(&c, Variant::FusionLoc, 2, None), &never).unwrap();
    train(
        &run(&c, Variant::FusionLoc, 3, Some(checkpoint_path(&c))),
        &never,
    )
    .unwrap();
    let wc = weights(&c);
    for (k, va) in &wa {
        assert_eq!(
            va, &wc[k],
            "tensor {k} differs after resume at an epoch boundary"
        );
    }
    // A checkpoint made with other settings is refused.
    let mut other = run(&c, Variant::FusionLoc, 4, Some(checkpoint_path(&c)));
    other.train.batch = 4;
    assert!(train(&other, &never).is_err());
}

#[test]
fn every_variant_trains_and_eval_cli_writes_plots() {
    let dir = tempfile::tempdir().unwrap();
    for v in [Variant::AtLoc, Variant::PointLoc, Variant::Concat] {
        let out = dir.path().join(format!("{v}.safetensors"));
        let o = train(&run(&out, v, 1, None), &never).unwrap();
        assert!(o.final_eval.unwrap().average.mean_position_m.is_finite());
    }
    let model = dir.path().join("atloc.safetensors");
    let plots = dir.path().join("plots");
    let exe = env!("CARGO_BIN_EXE_fusionloc");
    let o = std::process::Command::new(exe)
        .args(["eval", "--data"])
        .arg(site_dir())
        .arg("--model")
        .arg(&model)
        .arg("--plots")
        .arg(&plots)
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["report"]["sequences"][0]["sequence"], "seq-03");
    assert!(
        v["report"]["average"]["median_position_m"]
            .as_f64()
            .unwrap()
            >= 0.0
    );
    let map = image::open(plots.join("errors-seq-03.png")).unwrap();
    assert_eq!((map.width(), map.height()), (1400, 700));
    let curves = image::open(plots.join("curves.png")).unwrap();
    assert_eq!((curves.width(), curves.height()), (1500, 520));
    // The table form.
    let o = std::process::Command::new(exe)
        .args(["eval", "--data"])
        .arg(site_dir())
        .arg("--model")
        .arg(&model)
        .output()
        .unwrap();
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("seq-06") && text.contains(" m, ") && text.contains("average"),
        "{text}"
    );
}

#[test]
fn dropout_variants_are_reproducible_and_resume_exactly() {
    // Concat uses dropout 0.5 before the heads (no batch norm in its fusion).
    assert!(tiny_config(Variant::Concat).effective_dropout() > 0.0);
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.safetensors");
    let b = dir.path().join("b.safetensors");
    let c = dir.path().join("c.safetensors");
    train(&run(&a, Variant::Concat, 2, None), &never).unwrap();
    train(&run(&c, Variant::Concat, 2, None), &never).unwrap();
    let o = train(&run(&b, Variant::Concat, 2, None), &|e, k| e == 2 && k == 2).unwrap();
    assert!(o.stopped);
    train(
        &run(&b, Variant::Concat, 2, Some(checkpoint_path(&b))),
        &never,
    )
    .unwrap();
    let (wa, wb, wc) = (weights(&a), weights(&b), weights(&c));
    for (k, va) in &wa {
        assert_eq!(va, &wc[k], "same seed, tensor {k} differs");
        assert_eq!(va, &wb[k], "resumed, tensor {k} differs");
    }
}
