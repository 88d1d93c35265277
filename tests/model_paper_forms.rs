//! The paper's forms of the loss (L1 summed over the coordinates) and of
//! PointLoc's attention (one weight per point) against the earlier forms
//! (L1 mean, per-channel gate): new models get the paper's, a model file
//! written before the settings existed loads, predicts and trains as it did.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use fusionloc::model::{
    build_model, expected_tensors, load_model_bytes, model_to_bytes, named_trainable_vars,
    synthetic_sample, LossReduction, ModelConfig, PoseLoss, PoseOutput, Predictor, ScanAttention,
    UncertaintyConfig, Variant,
};

fn tiny(variant: Variant, att: ScanAttention, red: LossReduction) -> ModelConfig {
    let mut c = ModelConfig::tiny(variant, 32, 64);
    c.scan_attention = att;
    c.loss_reduction = red;
    c
}

fn bytes_of(cfg: &ModelConfig) -> Vec<u8> {
    let (vm, _, _) = build_model(cfg, 5, &Device::Cpu).unwrap();
    model_to_bytes(&vm, cfg).unwrap()
}

/// A model file's bytes with its config JSON edited (tensors kept).
fn with_config_json(bytes: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let mut md = meta.metadata().clone().unwrap();
    let mut j: serde_json::Value = serde_json::from_str(&md["fusionloc.config"]).unwrap();
    edit(&mut j);
    md.insert("fusionloc.config".into(), j.to_string());
    safetensors::serialize(tensors, Some(md)).unwrap()
}

fn strip_new_fields(j: &mut serde_json::Value) {
    let o = j.as_object_mut().unwrap();
    assert!(o.remove("scan_attention").is_some());
    assert!(o.remove("loss_reduction").is_some());
}

#[test]
fn a_file_without_the_settings_loads_with_the_old_forms_and_answers_as_before() {
    for v in [Variant::PointLoc, Variant::FusionLoc] {
        let cfg = tiny(v, ScanAttention::Channel, LossReduction::Mean);
        let bytes = bytes_of(&cfg);
        // What a file of the earlier format looks like: no such keys.
        let old = with_config_json(&bytes, strip_new_fields);
        let (ocfg, tensors) = load_model_bytes(&old, &Device::Cpu).unwrap();
        assert_eq!(ocfg.scan_attention, ScanAttention::Channel);
        assert_eq!(ocfg.loss_reduction, LossReduction::Mean);
        assert_eq!(ocfg, cfg);
        // Its per-channel gate: (C, C) with C = 64, the last SA width.
        assert_eq!(tensors["scan.attention.out.weight"].dims(), &[64, 64]);
        assert_eq!(tensors["scan.attention.out.bias"].dims(), &[64]);
        let batch: Vec<_> = (0..3).map(|k| synthetic_sample(&cfg, k)).collect();
        let a = Predictor::from_bytes(&old, &Device::Cpu)
            .unwrap()
            .predict(&batch)
            .unwrap();
        let b = Predictor::from_bytes(&bytes, &Device::Cpu)
            .unwrap()
            .predict(&batch)
            .unwrap();
        assert_eq!(a, b, "{v}");
    }
}

#[test]
fn new_configs_have_the_paper_forms_and_their_tensor_shapes() {
    let c = ModelConfig::new(Variant::PointLoc);
    assert_eq!(c.scan_attention, ScanAttention::Point);
    assert_eq!(c.loss_reduction, LossReduction::Sum);
    let names = expected_tensors(&c).unwrap();
    // One weight per point: a C -> 1 conv (C = 64 in Table II's last SA layer).
    assert_eq!(names["scan.attention.out.weight"], vec![1, 64]);
    assert_eq!(names["scan.attention.out.bias"], vec![1]);
    assert_eq!(names["scan.attention.mlp.0.weight"], vec![64, 64]);
    let mut ch = c.clone();
    ch.scan_attention = ScanAttention::Channel;
    let names_ch = expected_tensors(&ch).unwrap();
    assert_eq!(names_ch["scan.attention.out.weight"], vec![64, 64]);
    // The same tensor names in both forms.
    assert!(names.keys().eq(names_ch.keys()));
    // Parameters: (64 + 1) vs (64 * 64 + 64) in the out conv.
    let pc = fusionloc::model::parameter_count(&c).unwrap();
    let pch = fusionloc::model::parameter_count(&ch).unwrap();
    assert_eq!(pch - pc, 64 * 64 + 64 - (64 + 1));
}

#[test]
fn a_config_and_tensors_of_different_forms_are_refused_by_name() {
    // Per-channel tensors under a config that says `point`: the loader's
    // shape check names the tensor and the setting that decides its shape.
    let ch = tiny(
        Variant::PointLoc,
        ScanAttention::Channel,
        LossReduction::Mean,
    );
    let bytes = with_config_json(&bytes_of(&ch), |j| {
        j["scan_attention"] = "point".into();
    });
    let e = match Predictor::from_bytes(&bytes, &Device::Cpu) {
        Ok(_) => panic!("loaded per-channel tensors as the per-point form"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("scan.attention.out"), "{e}");
    assert!(e.contains("scan_attention") && e.contains("point"), "{e}");
    // (The loader checks in name order: `out.bias` comes first.)
    assert!(
        e.contains("expected f32 [1") && e.contains("found F32 [64"),
        "{e}"
    );
    // And the other way round.
    let pt = tiny(Variant::PointLoc, ScanAttention::Point, LossReduction::Sum);
    let bytes = with_config_json(&bytes_of(&pt), strip_new_fields);
    let e = load_model_bytes(&bytes, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("scan.attention.out") && e.contains("channel"),
        "{e}"
    );
}

#[test]
fn gradients_reach_the_attention_weights_in_both_forms() {
    for att in [ScanAttention::Point, ScanAttention::Channel] {
        for red in [LossReduction::Sum, LossReduction::Mean] {
            let mut cfg = tiny(Variant::PointLoc, att, red);
            cfg.dropout = 0.0;
            let (vm, net, loss) = build_model(&cfg, 2, &Device::Cpu).unwrap();
            let batch: Vec<_> = (0..4).map(|k| synthetic_sample(&cfg, k)).collect();
            let pts: Vec<f32> = batch.iter().flat_map(|s| s.points.clone()).collect();
            let pts = Tensor::from_vec(pts, (4, 64, 2), &Device::Cpu).unwrap();
            let out = net.forward(None, Some(&pts), true).unwrap();
            let tp = Tensor::new(
                &[[0.5f32, -0.2], [1.0, 0.3], [-0.7, 0.1], [0.0, 0.9]],
                &Device::Cpu,
            )
            .unwrap();
            let tq =
                Tensor::new(&[[1f32, 0.], [0., 1.], [-1., 0.], [0.6, 0.8]], &Device::Cpu).unwrap();
            let grads = loss
                .forward(&out, &tp, &tq)
                .unwrap()
                .total
                .backward()
                .unwrap();
            for (name, v) in named_trainable_vars(&vm) {
                if !name.starts_with("scan.attention.") {
                    continue;
                }
                let g = grads
                    .get(&v)
                    .unwrap_or_else(|| panic!("{att}/{red}: no gradient for {name}"));
                let m = g
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(m > 0.0 && m.is_finite(), "{att}/{red}: {name} gradient {m}");
            }
        }
    }
}

/// A `PoseLoss` with beta = 0, gamma = -3 (the paper's initial values).
fn loss_of(red: LossReduction) -> PoseLoss {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    // The loss creates its own variables with the paper's initial values.
    let l = PoseLoss::new(vb.clone(), red).unwrap();
    let vbl = vb.pp("loss");
    let b = vbl.get_with_hints(1, "beta", Init::Const(9.0)).unwrap();
    assert_eq!(b.to_vec1::<f32>().unwrap(), vec![0.0]);
    l
}

fn t2(v: &[[f32; 2]; 2]) -> Tensor {
    Tensor::new(v, &Device::Cpu).unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

#[test]
fn loss_values_of_both_forms_match_a_hand_computation() {
    // Two samples. |dp| = [1, 2], [0.5, 0.5]; |dq| = [1, 1], [0, 0].
    let out = PoseOutput {
        position: t2(&[[1.0, 2.0], [0.0, 0.0]]),
        orientation: t2(&[[1.0, 0.0], [0.0, 1.0]]),
        log_scale: None,
    };
    let tp = t2(&[[0.0, 0.0], [0.5, -0.5]]);
    let tq = t2(&[[0.0, 1.0], [0.0, 1.0]]);
    let e3 = 3f64.exp();
    // Paper (sum): ||dp||_1 per sample = 3, 1 -> batch mean 2; ||dq||_1 = 2, 0 -> 1.
    // L = 2 e^0 + 0 + 1 e^3 - 3.
    let sum = loss_of(LossReduction::Sum).forward(&out, &tp, &tq).unwrap();
    assert!((scalar(&sum.total) - (2.0 + e3 - 3.0)).abs() < 1e-5);
    // AtLoc's L1Loss (mean over the 4 numbers): 4 / 4 = 1, 2 / 4 = 0.5.
    let mean = loss_of(LossReduction::Mean)
        .forward(&out, &tp, &tq)
        .unwrap();
    assert!((scalar(&mean.total) - (1.0 + 0.5 * e3 - 3.0)).abs() < 1e-5);
    // The logged parts are the means in both forms.
    for p in [&sum, &mean] {
        assert!((scalar(&p.position) - 1.0).abs() < 1e-6);
        assert!((scalar(&p.orientation) - 0.5).abs() < 1e-6);
    }
}

#[test]
fn uncertainty_nll_of_both_forms_matches_a_hand_computation_and_reduces_to_the_loss() {
    let tp = t2(&[[0.0, 0.0], [0.5, -0.5]]);
    let tq = t2(&[[0.0, 1.0], [0.0, 1.0]]);
    let pos = t2(&[[1.0, 2.0], [0.0, 0.0]]);
    let ori = t2(&[[1.0, 0.0], [0.0, 1.0]]);
    // Per-sample log-scales (s_x, s_y, s_q).
    let s = [[0.5f64, -1.0, -2.0], [0.0, 0.25, 1.0]];
    let st = Tensor::new(&[[0.5f32, -1.0, -2.0], [0.0, 0.25, 1.0]], &Device::Cpu).unwrap();
    let out = PoseOutput {
        position: pos.clone(),
        orientation: ori.clone(),
        log_scale: Some(st),
    };
    let dp = [[1.0f64, 2.0], [0.5, 0.5]];
    let dq = [[1.0f64, 1.0], [0.0, 0.0]];
    for (red, k) in [(LossReduction::Sum, 2.0f64), (LossReduction::Mean, 1.0)] {
        // Per sample: the form's position term with s_x, s_y for beta
        // (half of each coordinate's log-scale) and its orientation term
        // with s_q for gamma; mean over the batch.
        let want: f64 = (0..2)
            .map(|i| {
                let p: f64 = (0..2)
                    .map(|a| k * dp[i][a] * (-s[i][a]).exp() / 2.0 + s[i][a] / 2.0)
                    .sum();
                let r = k * (dq[i][0] + dq[i][1]) / 2.0;
                p + r * (-s[i][2]).exp() + s[i][2]
            })
            .sum::<f64>()
            / 2.0;
        let got = scalar(&loss_of(red).forward(&out, &tp, &tq).unwrap().total);
        assert!((got - want).abs() < 1e-5, "{red}: {got} vs {want}");
        // With s = (beta, beta, gamma) = (0, 0, -3) for every sample it is
        // the form's loss without the head.
        let flat = PoseOutput {
            position: pos.clone(),
            orientation: ori.clone(),
            log_scale: Some(
                Tensor::new(&[[0f32, 0.0, -3.0], [0.0, 0.0, -3.0]], &Device::Cpu).unwrap(),
            ),
        };
        let plain = PoseOutput {
            position: pos.clone(),
            orientation: ori.clone(),
            log_scale: None,
        };
        let l = loss_of(red);
        let a = scalar(&l.forward(&flat, &tp, &tq).unwrap().total);
        let b = scalar(&l.forward(&plain, &tp, &tq).unwrap().total);
        assert!((a - b).abs() < 1e-5, "{red}: {a} vs {b}");
    }
}

#[test]
fn the_sum_form_halves_the_served_laplace_scales() {
    // The NLL's optimum is e^s = k E|d| (k = 2 for sum), so the same head
    // output means half the scale under the sum form.
    let mut cfg = tiny(Variant::Concat, ScanAttention::Point, LossReduction::Mean);
    cfg.uncertainty = Some(UncertaintyConfig {
        samples: 4,
        dropout: 0.2,
        seed: 1,
        loss: fusionloc::model::UncertaintyLoss::Nll,
    });
    let mean_bytes = bytes_of(&cfg);
    let sum_bytes = with_config_json(&mean_bytes, |j| j["loss_reduction"] = "sum".into());
    let batch: Vec<_> = (0..2).map(|k| synthetic_sample(&cfg, k)).collect();
    let un = |b: &[u8]| {
        Predictor::from_bytes(b, &Device::Cpu)
            .unwrap()
            .predict_with_uncertainty(&batch)
            .unwrap()
    };
    for (m, s) in un(&mean_bytes).iter().zip(&un(&sum_bytes)) {
        assert_eq!(m.pose, s.pose);
        let (um, us) = (
            m.uncertainty.as_ref().unwrap(),
            s.uncertainty.as_ref().unwrap(),
        );
        for a in 0..3 {
            let r = us.aleatoric_std[a] / um.aleatoric_std[a];
            assert!((r - 0.5).abs() < 1e-12, "axis {a}: ratio {r}");
        }
    }
}

#[test]
fn the_loss_form_changes_no_tensor() {
    let a = expected_tensors(&tiny(
        Variant::FusionLoc,
        ScanAttention::Point,
        LossReduction::Sum,
    ))
    .unwrap();
    let b = expected_tensors(&tiny(
        Variant::FusionLoc,
        ScanAttention::Point,
        LossReduction::Mean,
    ))
    .unwrap();
    assert_eq!(a, b);
}
