//! Model family: shapes, batching invariance, determinism, save/load, training step.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder};
use fusionloc::model::preprocess::PreparedSample;
use fusionloc::model::{
    build_model, expected_tensors, load_model_bytes, model_to_bytes, named_trainable_vars,
    ModelConfig, Norm, PoseNet, Predictor, Variant,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const S: usize = 32;
const N: usize = 64;

fn sample(rng: &mut ChaCha8Rng, cfg: &ModelConfig) -> PreparedSample {
    let s = cfg.preprocess.image_size;
    let n = cfg.preprocess.num_points;
    PreparedSample {
        image: (0..3 * s * s)
            .map(|_| rng.random_range(-2.0f32..2.0))
            .collect(),
        // a noisy ring of radius ~0.5 m: dense enough that the 0.2 m balls hold several points
        points: (0..n)
            .flat_map(|i| {
                let a = i as f32 / n as f32 * std::f32::consts::TAU;
                let r = 0.5 + rng.random_range(-0.1f32..0.1);
                [r * a.cos(), r * a.sin()]
            })
            .collect(),
    }
}

fn inputs(cfg: &ModelConfig, b: usize, seed: u64) -> (Tensor, Tensor) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<PreparedSample> = (0..b).map(|_| sample(&mut rng, cfg)).collect();
    let s = cfg.preprocess.image_size;
    let img: Vec<f32> = v.iter().flat_map(|x| x.image.clone()).collect();
    let pts: Vec<f32> = v.iter().flat_map(|x| x.points.clone()).collect();
    (
        Tensor::from_vec(img, (b, 3, s, s), &Device::Cpu).unwrap(),
        Tensor::from_vec(pts, (b, cfg.preprocess.num_points, 2), &Device::Cpu).unwrap(),
    )
}

fn all_variants() -> Vec<ModelConfig> {
    let mut v: Vec<ModelConfig> = [
        Variant::AtLoc,
        Variant::PointLoc,
        Variant::Concat,
        Variant::FusionLoc,
    ]
    .into_iter()
    .map(|x| ModelConfig::tiny(x, S, N))
    .collect();
    let mut ln = ModelConfig::tiny(Variant::FusionLoc, S, N);
    ln.norm = Norm::Ln;
    v.push(ln);
    v
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn every_variant_gives_b_by_2_in_eval_and_train() {
    for cfg in all_variants() {
        let (_vm, net, _loss) = build_model(&cfg, 1, &Device::Cpu).unwrap();
        let (img, pts) = inputs(&cfg, 3, 7);
        let img = cfg.inputs().image.then_some(&img);
        let pts = cfg.inputs().scan.then_some(&pts);
        for train in [false, true] {
            let out = net.forward(img, pts, train).unwrap();
            assert_eq!(
                out.position.dims(),
                &[3, 2],
                "{:?} train={train}",
                cfg.variant
            );
            assert_eq!(out.orientation.dims(), &[3, 2]);
            let v: Vec<f32> = out.position.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|x| x.is_finite()));
        }
        // missing a needed input is an error, not a panic
        if cfg.inputs().image && cfg.inputs().scan {
            assert!(net.forward(img, None, false).is_err());
            assert!(net.forward(None, pts, false).is_err());
        }
    }
}

#[test]
fn every_variant_at_d_256_and_2048() {
    for d in [256usize, 2048] {
        for mut cfg in all_variants() {
            cfg.d_img = d;
            cfg.d_scan = d;
            let (_vm, net, _l) = build_model(&cfg, 2, &Device::Cpu).unwrap();
            let (img, pts) = inputs(&cfg, 2, 3);
            let img = cfg.inputs().image.then_some(&img);
            let pts = cfg.inputs().scan.then_some(&pts);
            let f = net.features(img, pts, false).unwrap();
            assert_eq!(f.dims(), &[2, cfg.feature_dim()], "{:?} d={d}", cfg.variant);
            let out = net.forward(img, pts, false).unwrap();
            assert_eq!(out.position.dims(), &[2, 2]);
            assert_eq!(out.orientation.dims(), &[2, 2]);
        }
    }
}

#[test]
fn fusionloc_grid_d_heads_layers() {
    for d in [256usize, 2048] {
        for heads in [1usize, 8] {
            for layers in [1usize, 6] {
                let mut cfg = ModelConfig::tiny(Variant::FusionLoc, S, N);
                cfg.d_img = d;
                cfg.d_scan = d;
                cfg.heads = heads;
                cfg.layers = layers;
                cfg.validate().unwrap();
                let (_vm, net, _l) = build_model(&cfg, 2, &Device::Cpu).unwrap();
                let (img, pts) = inputs(&cfg, 2, 3);
                let f = net.features(Some(&img), Some(&pts), false).unwrap();
                assert_eq!(f.dims(), &[2, 2 * d]);
                let out = net.forward(Some(&img), Some(&pts), false).unwrap();
                assert_eq!(out.position.dims(), &[2, 2], "d={d} h={heads} l={layers}");
                assert_eq!(out.orientation.dims(), &[2, 2]);
                let names = expected_tensors(&cfg).unwrap();
                assert!(names.contains_key(&format!("fusion.{}.attention.w.weight", layers - 1)));
                assert!(!names.contains_key(&format!("fusion.{layers}.attention.w.weight")));
                assert_eq!(names["fusion.0.attention.g.weight"], vec![2 * d / 8, 2 * d]);
            }
        }
    }
}

fn predictor_for(cfg: &ModelConfig, seed: u64) -> (Predictor, Vec<u8>) {
    let (vm, _net, _loss) = build_model(cfg, seed, &Device::Cpu).unwrap();
    let bytes = model_to_bytes(&vm, cfg).unwrap();
    (Predictor::from_bytes(&bytes, &Device::Cpu).unwrap(), bytes)
}

#[test]
fn batch_equals_single_calls_and_is_deterministic() {
    let mut r18 = ModelConfig::tiny(Variant::FusionLoc, 96, N);
    r18.backbone = fusionloc::model::Backbone::Resnet18;
    let mut cfgs = all_variants();
    cfgs.push(r18);
    for cfg in cfgs {
        let (p, _) = predictor_for(&cfg, 5);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let batch: Vec<PreparedSample> = (0..5).map(|_| sample(&mut rng, &cfg)).collect();
        let together = p.predict(&batch).unwrap();
        assert_eq!(together.len(), 5);
        for (i, s) in batch.iter().enumerate() {
            let one = p.predict(std::slice::from_ref(s)).unwrap();
            let (a, b) = (&together[i], &one[0]);
            let d = (a.x - b.x)
                .abs()
                .max((a.y - b.y).abs())
                .max((a.theta - b.theta).abs());
            assert!(d < 1e-5, "{:?} sample {i}: {a:?} vs {b:?}", cfg.variant);
            // on the CPU the Predictor is even bit-identical
            assert_eq!(a, b, "{:?} sample {i}", cfg.variant);
        }
        assert_eq!(p.predict(&batch).unwrap(), together, "same input twice");
        // distinct inputs give distinct poses (the test can fail)
        assert_ne!(together[0], together[1]);
        assert!(p.predict(&[]).unwrap().is_empty());
    }
}

/// Issue 17: a bf16 predictor (where the CPU has AMX) answers batches
/// exactly like single calls, and close to the fp32 predictor of the same
/// weights; where AMX is missing, asking for bf16 serves fp32.
#[test]
fn bf16_predictor_batches_like_single_calls_and_stays_near_fp32() {
    use fusionloc::model::fast::{amx, Precision};
    let mut cfg = ModelConfig::tiny(Variant::FusionLoc, 64, N);
    cfg.backbone = fusionloc::model::Backbone::Resnet18;
    let (fp32, _) = predictor_for(&cfg, 5);
    let (p, _) = predictor_for(&cfg, 5);
    let p = p.with_precision(Precision::Bf16).unwrap();
    let bf16_here = amx::available() && std::env::var("FUSIONLOC_NO_AMX").is_err();
    let want = if bf16_here {
        Precision::Bf16
    } else {
        Precision::Fp32
    };
    assert_eq!(p.precision(), want);
    assert_eq!(fp32.precision(), Precision::Fp32);
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let batch: Vec<PreparedSample> = (0..5).map(|_| sample(&mut rng, &cfg)).collect();
    let together = p.predict(&batch).unwrap();
    let reference = fp32.predict(&batch).unwrap();
    for (i, s) in batch.iter().enumerate() {
        assert_eq!(
            together[i],
            p.predict(std::slice::from_ref(s)).unwrap()[0],
            "sample {i}"
        );
        let (a, b) = (&together[i], &reference[i]);
        // untrained weights and pose stats (0, 1): positions are O(1)
        let d = (a.x - b.x).hypot(a.y - b.y);
        let dq = fusionloc::sensor::angle_diff(a.theta, b.theta).abs();
        assert!(d < 0.05 && dq < 0.05, "sample {i}: {a:?} vs fp32 {b:?}");
    }
}

#[test]
fn predict_denormalises_and_rejects_bad_inputs() {
    let mut cfg = ModelConfig::tiny(Variant::FusionLoc, S, N);
    let (a, _) = predictor_for(&cfg, 9);
    cfg.pose_stats.mean = [10.0, -5.0];
    cfg.pose_stats.std = [2.0, 3.0];
    let (b, _) = predictor_for(&cfg, 9);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let s = sample(&mut rng, &cfg);
    let pa = a.predict(std::slice::from_ref(&s)).unwrap()[0];
    let pb = b.predict(std::slice::from_ref(&s)).unwrap()[0];
    assert!((pb.x - (pa.x * 2.0 + 10.0)).abs() < 1e-4);
    assert!((pb.y - (pa.y * 3.0 - 5.0)).abs() < 1e-4);
    assert!((pb.theta - pa.theta).abs() < 1e-6);
    assert!(pa.theta.abs() <= std::f64::consts::PI);
    let mut short = s.clone();
    short.points.pop();
    assert!(a
        .predict(&[short])
        .unwrap_err()
        .to_string()
        .contains("points"));
    let mut small = s.clone();
    small.image.truncate(10);
    assert!(a.predict(&[small]).is_err());
    let mut nan = s;
    nan.image[5] = f32::NAN;
    assert!(a
        .predict(&[nan])
        .unwrap_err()
        .to_string()
        .contains("non-finite"));
}

#[test]
fn save_then_load_gives_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    for cfg in all_variants() {
        let (vm, net, _loss) = build_model(&cfg, 3, &Device::Cpu).unwrap();
        // train-mode steps move the running stats away from (0, 1)
        let (img, pts) = inputs(&cfg, 4, 2);
        let img = cfg.inputs().image.then_some(&img);
        let pts = cfg.inputs().scan.then_some(&pts);
        net.forward(img, pts, true).unwrap();
        let before = net.forward(img, pts, false).unwrap();
        let path = dir
            .path()
            .join(format!("{}-{:?}.safetensors", cfg.variant, cfg.norm));
        fusionloc::model::save_model(&path, &vm, &cfg).unwrap();
        let (cfg2, tensors) = fusionloc::model::load_model_file(&path, &Device::Cpu).unwrap();
        assert_eq!(cfg2, cfg);
        let net2 = PoseNet::new(
            VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
            &cfg2,
        )
        .unwrap();
        let after = net2.forward(img, pts, false).unwrap();
        assert_eq!(max_abs_diff(&before.position, &after.position), 0.0);
        assert_eq!(max_abs_diff(&before.orientation, &after.orientation), 0.0);
        let p = Predictor::load(&path, &Device::Cpu).unwrap();
        assert_eq!(p.config(), &cfg);
    }
}

#[test]
fn seeded_init_is_reproducible() {
    let cfg = ModelConfig::tiny(Variant::FusionLoc, S, N);
    let values = |seed: u64| -> Vec<(String, Vec<f32>)> {
        let vm = build_model(&cfg, seed, &Device::Cpu).unwrap().0;
        let mut v: Vec<(String, Vec<f32>)> = vm
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, t)| {
                (
                    k.clone(),
                    t.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
                )
            })
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let (a, b, c) = (values(42), values(42), values(43));
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn one_adam_step_lowers_loss_and_moves_every_trainable_tensor() {
    for mut cfg in all_variants() {
        // Dropout off so the loss is comparable between the two forwards.
        cfg.dropout = 0.0;
        let norm = (cfg.variant, cfg.norm);
        let (vm, net, loss) = build_model(&cfg, 4, &Device::Cpu).unwrap();
        let (img, pts) = inputs(&cfg, 4, 8);
        let img = cfg.inputs().image.then_some(&img);
        let pts = cfg.inputs().scan.then_some(&pts);
        let tp = Tensor::new(
            &[[0.5f32, -0.2], [1.0, 0.3], [-0.7, 0.1], [0.0, 0.9]],
            &Device::Cpu,
        )
        .unwrap();
        let tq = Tensor::new(&[[1f32, 0.], [0., 1.], [-1., 0.], [0.6, 0.8]], &Device::Cpu).unwrap();
        let named = named_trainable_vars(&vm);
        assert!(named.iter().any(|(n, _)| n == "loss.beta"));
        assert!(named.iter().any(|(n, _)| n == "loss.gamma"));
        assert!(named
            .iter()
            .all(|(n, _)| !n.ends_with("running_mean") && !n.ends_with("running_var")));
        let all = vm.all_vars().len();
        let stats = expected_tensors(&cfg)
            .unwrap()
            .keys()
            .filter(|k| k.contains("running_"))
            .count();
        assert_eq!(named.len() + stats, all);
        let before: Vec<Vec<f32>> = named
            .iter()
            .map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
            .collect();
        let l0 = loss
            .forward(&net.forward(img, pts, true).unwrap(), &tp, &tq)
            .unwrap();
        let vars: Vec<_> = named.iter().map(|(_, v)| v.clone()).collect();
        let mut opt = candle_nn::AdamW::new(
            vars,
            candle_nn::ParamsAdamW {
                lr: 1e-3,
                weight_decay: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let grads = l0.total.backward().unwrap();
        let mut zero = Vec::new();
        for (name, v) in &named {
            let g = grads
                .get(v)
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            let m = g
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            if m == 0.0 {
                zero.push(name.clone());
            }
        }
        assert!(zero.is_empty(), "{norm:?}: zero gradient for {zero:?}");
        opt.step(&grads).unwrap();
        let l1 = loss
            .forward(&net.forward(img, pts, true).unwrap(), &tp, &tq)
            .unwrap();
        let (a, b) = (
            l0.total.to_scalar::<f32>().unwrap(),
            l1.total.to_scalar::<f32>().unwrap(),
        );
        assert!(b < a, "{norm:?}: loss {a} -> {b}");
        for ((name, v), old) in named.iter().zip(before.iter()) {
            let new: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
            assert!(
                new.iter().zip(old).any(|(x, y)| x != y),
                "{name} did not change"
            );
        }
        assert!(loss.beta() != 0.0 && loss.gamma() != -3.0);
    }
}

#[test]
fn bn_and_ln_are_chosen_by_config() {
    let mut cfg = ModelConfig::tiny(Variant::FusionLoc, S, N);
    let bn = expected_tensors(&cfg).unwrap();
    cfg.norm = Norm::Ln;
    let ln = expected_tensors(&cfg).unwrap();
    assert!(bn.contains_key("fusion.0.bn.running_var"));
    assert!(!bn.keys().any(|k| k.starts_with("fusion.0.ln.")));
    assert!(ln.contains_key("fusion.0.ln.weight"));
    assert!(!ln.keys().any(|k| k.starts_with("fusion.0.bn.")));
    // An LN file does not load as a BN model and vice versa.
    let (vm, _, _) = build_model(&cfg, 1, &Device::Cpu).unwrap();
    let bytes = model_to_bytes(&vm, &cfg).unwrap();
    let mut cfg_bn = cfg.clone();
    cfg_bn.norm = Norm::Bn;
    assert!(model_to_bytes(&vm, &cfg_bn).is_err());
    assert!(load_model_bytes(&bytes, &Device::Cpu).is_ok());
    // LN outputs are batch-independent even in train mode; BN's are not.
    let (vm_bn, net_bn, _) = build_model(&cfg_bn, 1, &Device::Cpu).unwrap();
    drop(vm_bn);
    let (img, pts) = inputs(&cfg_bn, 4, 1);
    let f4 = net_bn.features(Some(&img), Some(&pts), true).unwrap();
    let f2 = net_bn
        .features(
            Some(&img.narrow(0, 0, 2).unwrap()),
            Some(&pts.narrow(0, 0, 2).unwrap()),
            true,
        )
        .unwrap();
    assert!(max_abs_diff(&f4.narrow(0, 0, 2).unwrap(), &f2) > 1e-4);
}

#[test]
fn running_stats_are_saved_but_not_trained() {
    let cfg = ModelConfig::tiny(Variant::Concat, S, N);
    let (vm, net, _) = build_model(&cfg, 1, &Device::Cpu).unwrap();
    let (img, pts) = inputs(&cfg, 4, 1);
    let read = |vm: &candle_nn::VarMap, k: &str| -> Vec<f32> {
        vm.data().lock().unwrap()[k].as_tensor().to_vec1().unwrap()
    };
    let k = "image.backbone.bn1.running_mean";
    assert!(read(&vm, k).iter().all(|x| *x == 0.0));
    net.forward(Some(&img), Some(&pts), false).unwrap();
    assert!(
        read(&vm, k).iter().all(|x| *x == 0.0),
        "eval must not update running stats"
    );
    net.forward(Some(&img), Some(&pts), true).unwrap();
    assert!(
        read(&vm, k).iter().any(|x| *x != 0.0),
        "train must update running stats"
    );
    let k2 = "scan.sa1.mlp.0.bn.running_var";
    assert!(read(&vm, k2).iter().any(|x| *x != 1.0));
    let (_, t) = load_model_bytes(&model_to_bytes(&vm, &cfg).unwrap(), &Device::Cpu).unwrap();
    assert_eq!(t[k].to_vec1::<f32>().unwrap(), read(&vm, k));
}

#[test]
fn cpu_fast_path_matches_reference_backbone() {
    for backbone in [
        fusionloc::model::Backbone::Small,
        fusionloc::model::Backbone::Resnet18,
    ] {
        let mut cfg = ModelConfig::tiny(Variant::AtLoc, 64, N);
        cfg.backbone = backbone;
        let (_vm, mut net, _) = build_model(&cfg, 6, &Device::Cpu).unwrap();
        let (img, _) = inputs(&cfg, 3, 4);
        // non-trivial running statistics
        net.forward(Some(&img), None, true).unwrap();
        let reference = net.image_features(&img, false).unwrap();
        assert!(!net.is_frozen());
        net.freeze_for_inference(&Device::Cpu).unwrap();
        assert!(net.is_frozen());
        let fast = net.image_features(&img, false).unwrap();
        let scale = reference
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let d = max_abs_diff(&reference, &fast);
        assert!(
            d <= 1e-4 * scale.max(1.0),
            "{backbone:?}: {d} (scale {scale})"
        );
        // an inference-only network refuses to train
        assert!(net.image_features(&img, true).is_err());
    }
}

#[test]
fn predictor_is_shareable_between_threads() {
    fn check<T: Send + Sync + Clone>() {}
    check::<Predictor>();
    let cfg = ModelConfig::tiny(Variant::FusionLoc, S, N);
    let (p, _) = predictor_for(&cfg, 1);
    let p = std::sync::Arc::new(p);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let s = sample(&mut rng, &cfg);
    let want = p.predict(std::slice::from_ref(&s)).unwrap();
    let handles: Vec<_> = (0..3)
        .map(|_| {
            let (p, s) = (p.clone(), s.clone());
            std::thread::spawn(move || p.predict(&[s]).unwrap())
        })
        .collect();
    for h in handles {
        assert_eq!(h.join().unwrap(), want);
    }
}

#[test]
fn seeded_dropout_is_reproducible_and_active() {
    let cfg = ModelConfig::tiny(Variant::Concat, S, N); // dropout 0.5 applies
    assert_eq!(cfg.effective_dropout(), 0.5);
    let (_vm, net, _) = build_model(&cfg, 2, &Device::Cpu).unwrap();
    let (img, pts) = inputs(&cfg, 4, 3);
    let run = |seed: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        net.forward_train_with_rng(Some(&img), Some(&pts), &mut rng)
            .unwrap()
            .position
    };
    assert_eq!(max_abs_diff(&run(1), &run(1)), 0.0);
    assert!(max_abs_diff(&run(1), &run(2)) > 0.0);
    // FusionLoc-BN has no dropout: the rng does not matter
    let cfg = ModelConfig::tiny(Variant::FusionLoc, S, N);
    let (_vm, net, _) = build_model(&cfg, 2, &Device::Cpu).unwrap();
    let mut a = ChaCha8Rng::seed_from_u64(1);
    let mut b = ChaCha8Rng::seed_from_u64(2);
    let x = net
        .forward_train_with_rng(Some(&img), Some(&pts), &mut a)
        .unwrap()
        .position;
    let y = net
        .forward_train_with_rng(Some(&img), Some(&pts), &mut b)
        .unwrap()
        .position;
    assert_eq!(max_abs_diff(&x, &y), 0.0);
}

#[test]
fn snapshot_is_detached_from_training() {
    let cfg = ModelConfig::tiny(Variant::FusionLoc, S, N);
    let (vm, net, _) = build_model(&cfg, 3, &Device::Cpu).unwrap();
    let snap = Predictor::snapshot(&vm, &cfg, &Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let s = sample(&mut rng, &cfg);
    let before = snap.predict(std::slice::from_ref(&s)).unwrap();
    // the same as a model file round trip
    let (p, _) = predictor_for(&cfg, 3);
    assert_eq!(p.predict(std::slice::from_ref(&s)).unwrap(), before);
    // change every variable (as an optimiser would) and run train forwards
    for v in fusionloc::model::trainable_vars(&vm) {
        v.set(&(v.as_tensor() * 1.5).unwrap()).unwrap();
    }
    let (img, pts) = inputs(&cfg, 4, 1);
    net.forward(Some(&img), Some(&pts), true).unwrap();
    assert_eq!(snap.predict(std::slice::from_ref(&s)).unwrap(), before);
    let after = Predictor::snapshot(&vm, &cfg, &Device::Cpu).unwrap();
    assert_ne!(after.predict(std::slice::from_ref(&s)).unwrap(), before);
}

/// Issue 16: the loss and the gradient of every trainable tensor are the
/// same on the CPU training kernels (`fast::train`) and on candle's
/// tensor-op path, for every variant and a ResNet-18 backbone. Each kernel
/// is within 1e-4 of its reference (unit tests in `fast::train`); through a
/// whole model the differences compound (batch norm over 4 rows in the
/// fusion blocks and over 16 rows in ResNet-18's last stage at 64 x 64
/// amplifies them: up to 4.7e-4 measured), so the bound here is 1e-3 of each
/// tensor's gradient scale.
#[test]
fn training_kernels_give_the_gradients_of_the_tensor_op_path() {
    use fusionloc::model::fast::train::{available, with_kernels};
    use fusionloc::model::{Backbone, PoseLoss};
    if !available() {
        eprintln!("skipped: no packed GEMM on this CPU");
        return;
    }
    let mut cfgs = all_variants();
    let mut r18 = ModelConfig::tiny(Variant::FusionLoc, 64, N);
    r18.backbone = Backbone::Resnet18;
    cfgs.push(r18);
    for mut cfg in cfgs {
        cfg.dropout = 0.0;
        let what = format!("{:?}/{:?}/{:?}", cfg.variant, cfg.norm, cfg.backbone);
        let (vm, net, loss) = build_model(&cfg, 4, &Device::Cpu).unwrap();
        let (img, pts) = inputs(&cfg, 4, 9);
        let img = cfg.inputs().image.then_some(&img);
        let pts = cfg.inputs().scan.then_some(&pts);
        let tp = Tensor::new(
            &[[0.5f32, -0.2], [1.0, 0.3], [-0.7, 0.1], [0.0, 0.9]],
            &Device::Cpu,
        )
        .unwrap();
        let tq = Tensor::new(&[[1f32, 0.], [0., 1.], [-1., 0.], [0.6, 0.8]], &Device::Cpu).unwrap();
        let named = named_trainable_vars(&vm);
        let run = |on: bool, loss: &PoseLoss| {
            with_kernels(on, || {
                let l = loss
                    .forward(&net.forward(img, pts, true).unwrap(), &tp, &tq)
                    .unwrap()
                    .total;
                let g = l.backward().unwrap();
                (l.to_scalar::<f32>().unwrap(), g)
            })
        };
        let (l_new, g_new) = run(true, &loss);
        let (l_old, g_old) = run(false, &loss);
        let mut worst = 0f32;
        assert!(
            (l_new - l_old).abs() <= 1e-5 * l_old.abs().max(1.0),
            "{what}: loss {l_new} vs {l_old}"
        );
        for (name, v) in &named {
            let (a, b) = (g_new.get(v), g_old.get(v));
            let (Some(a), Some(b)) = (a, b) else {
                assert!(
                    a.is_none() && b.is_none(),
                    "{what}: {name} has one gradient"
                );
                continue;
            };
            let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let scale = b.iter().fold(1e-7f32, |m, x| m.max(x.abs()));
            let err = a
                .iter()
                .zip(&b)
                .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            worst = worst.max(err / scale);
            assert!(
                err <= 1e-3 * scale,
                "{what}: {name}: max diff {err}, scale {scale}"
            );
        }
        eprintln!("{what}: worst gradient difference {worst:.1e} of its tensor's scale");
    }
}
