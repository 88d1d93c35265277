//! The optional uncertainty head: files with and without it round-trip, a
//! model without it is unchanged, predictions carry a PSD covariance, the
//! NLL trains the scale branch, and the eval report / calibration behave.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use fusionloc::model::synthetic_sample;
use fusionloc::model::{
    build_model, expected_tensors, model_to_bytes, LossReduction, ModelConfig, PoseNet, PoseOutput,
    Predictor, UncertaintyConfig, UncertaintyLoss, Variant,
};
use fusionloc::model::{read_config, with_calibration, ScoreForm};
use fusionloc::sensor::Pose2;
use fusionloc::train::metrics::SampleError;
use fusionloc::train::uncertainty::UncertaintyReport;

fn tiny(variant: Variant, uncertainty: bool) -> ModelConfig {
    let mut c = ModelConfig::tiny(variant, 32, 64);
    c.pose_stats.mean = [3.0, -1.0];
    c.pose_stats.std = [2.0, 4.0];
    if uncertainty {
        c.uncertainty = Some(UncertaintyConfig {
            samples: 8,
            dropout: 0.3,
            seed: 7,
            loss: UncertaintyLoss::Nll,
        });
    }
    c
}

fn bytes_of(cfg: &ModelConfig) -> Vec<u8> {
    let (vm, _, _) = build_model(cfg, 3, &Device::Cpu).unwrap();
    model_to_bytes(&vm, cfg).unwrap()
}

fn assert_psd(c: &[[f64; 3]; 3]) {
    for i in 0..3 {
        for j in 0..3 {
            assert!(c[i][j].is_finite());
            assert!(
                (c[i][j] - c[j][i]).abs() <= 1e-12 * (1.0 + c[i][j].abs()),
                "{c:?}"
            );
        }
    }
    let m = nalgebra::Matrix3::from_fn(|i, j| c[i][j]);
    let eig = m.symmetric_eigen().eigenvalues;
    let scale = eig.iter().fold(0f64, |a, v| a.max(v.abs()));
    assert!(
        eig.iter().all(|v| *v >= -1e-9 * scale.max(1e-30)),
        "{eig:?}"
    );
    assert!(c[0][0] > 0.0 && c[1][1] > 0.0 && c[2][2] > 0.0, "{c:?}");
}

#[test]
fn without_head_the_file_and_answers_are_unchanged() {
    for v in [Variant::AtLoc, Variant::PointLoc, Variant::FusionLoc] {
        let cfg = tiny(v, false);
        let bytes = bytes_of(&cfg);
        // No trace of the head in the config JSON or the tensors.
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let json = &meta.metadata().as_ref().unwrap()["fusionloc.config"];
        assert!(!json.contains("uncertainty") && !json.contains("calibration"));
        assert!(expected_tensors(&cfg)
            .unwrap()
            .keys()
            .all(|k| !k.starts_with("heads.scale")));
        let p = Predictor::from_bytes(&bytes, &Device::Cpu).unwrap();
        assert!(!p.has_uncertainty());
        let batch: Vec<_> = (0..3).map(|k| synthetic_sample(&cfg, k)).collect();
        let poses = p.predict(&batch).unwrap();
        let with = p.predict_with_uncertainty(&batch).unwrap();
        for (a, b) in poses.iter().zip(&with) {
            assert_eq!(*a, b.pose);
            assert!(b.uncertainty.is_none());
        }
        // Eval-mode forward equals the pose-only path exactly.
        let vb = VarBuilder::from_tensors(
            fusionloc::model::load_model_bytes(&bytes, &Device::Cpu)
                .unwrap()
                .1,
            DType::F32,
            &Device::Cpu,
        );
        let net = PoseNet::new(vb, &cfg).unwrap();
        let (img, pts) = p.batch_tensors(&batch[..1]).unwrap();
        let a = net.forward(img.as_ref(), pts.as_ref(), false).unwrap();
        let b = net.forward_pose(img.as_ref(), pts.as_ref()).unwrap();
        assert!(a.log_scale.is_none());
        assert_eq!(
            a.position.to_vec2::<f32>().unwrap(),
            b.position.to_vec2::<f32>().unwrap()
        );
    }
}

#[test]
fn with_head_round_trips_and_answers_with_psd_covariance() {
    for v in [Variant::AtLoc, Variant::Concat, Variant::FusionLoc] {
        let cfg = tiny(v, true);
        let bytes = bytes_of(&cfg);
        assert_eq!(read_config(&bytes).unwrap(), cfg);
        let names = expected_tensors(&cfg).unwrap();
        assert!(names.contains_key("heads.scale.1.weight"), "{v}");
        let p = Predictor::from_bytes(&bytes, &Device::Cpu).unwrap();
        assert!(p.has_uncertainty());
        let batch: Vec<_> = (0..4).map(|k| synthetic_sample(&cfg, k)).collect();
        let poses = p.predict(&batch).unwrap();
        let preds = p.predict_with_uncertainty(&batch).unwrap();
        for (i, (pose, pr)) in poses.iter().zip(&preds).enumerate() {
            assert_eq!(*pose, pr.pose, "{v} sample {i}: same pose as predict");
            let u = pr.uncertainty.as_ref().unwrap();
            assert_psd(&u.covariance);
            assert_psd(&u.raw_cov);
            assert!(u.score.is_finite() && u.score > 0.0);
            assert!(u.percentile.is_none(), "uncalibrated");
            // The epistemic part is a real spread over the T passes.
            assert!(u.epistemic_cov[0][0] > 0.0, "{v}");
            // A batch answers like single calls, bit for bit.
            let one = p.predict_with_uncertainty(&batch[i..=i]).unwrap();
            assert_eq!(one[0], *pr);
        }
        // A model without the head does not load these bytes as its own.
        let mut plain = cfg.clone();
        plain.uncertainty = None;
        let other = bytes_of(&plain);
        assert!(Predictor::from_bytes(&other, &Device::Cpu).is_ok());
        assert_ne!(read_config(&other).unwrap(), cfg);
    }
}

#[test]
fn nll_trains_the_scale_branch() {
    // k: the factor of the loss's L1 reduction (2 = the paper's sum over
    // the 2 coordinates, 1 = AtLoc's mean), docs/MODEL.md "Loss".
    for (red, k) in [(LossReduction::Sum, 2.0f64), (LossReduction::Mean, 1.0)] {
        nll_trains_the_scale_branch_with(red, k);
    }
}

/// A fresh model of `cfg`, its loss, and one training forward pass over 4
/// synthetic samples (seeded dropout).
fn train_forward(cfg: &ModelConfig) -> (candle_nn::VarMap, fusionloc::model::PoseLoss, PoseOutput) {
    let dev = Device::Cpu;
    let (vm, net, loss) = build_model(cfg, 1, &dev).unwrap();
    let p = Predictor::snapshot(&vm, cfg, &dev).unwrap();
    let batch: Vec<_> = (0..4).map(|k| synthetic_sample(cfg, k)).collect();
    let (img, pts) = p.batch_tensors(&batch).unwrap();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
    let out = net
        .forward_train_with_rng(img.as_ref(), pts.as_ref(), &mut rng)
        .unwrap();
    (vm, loss, out)
}

/// Targets for [`train_forward`]'s batch: zero positions, headings 0 and 90°.
fn targets() -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    let tp = Tensor::zeros((4, 2), DType::F32, &dev).unwrap();
    let tq = Tensor::from_vec(vec![1f32, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0], (4, 2), &dev).unwrap();
    (tp, tq)
}

fn nll_trains_the_scale_branch_with(red: LossReduction, k: f64) {
    let mut cfg = tiny(Variant::Concat, true);
    cfg.loss_reduction = red;
    let (vm, loss, out) = train_forward(&cfg);
    let s = out.log_scale.clone().unwrap();
    assert_eq!(s.dims(), &[4, 3]);
    let (tp, tq) = targets();
    let parts = loss.forward(&out, &tp, &tq).unwrap();
    let total = parts.total.to_scalar::<f32>().unwrap();
    assert!(total.is_finite());
    // The NLL by hand.
    let s = s.to_vec2::<f32>().unwrap();
    let pp = out.position.to_vec2::<f32>().unwrap();
    let qq = out.orientation.to_vec2::<f32>().unwrap();
    let tqv = tq.to_vec2::<f32>().unwrap();
    let mut want = 0f64;
    for i in 0..4 {
        let mut pos = 0f64;
        for a in 0..2 {
            pos += k * (pp[i][a].abs() as f64) * (-s[i][a] as f64).exp() + s[i][a] as f64;
        }
        let r = ((qq[i][0] - tqv[i][0]).abs() + (qq[i][1] - tqv[i][1]).abs()) as f64 / 2.0;
        want += pos / 2.0 + k * r * (-s[i][2] as f64).exp() + s[i][2] as f64;
    }
    want /= 4.0;
    assert!(
        (total as f64 - want).abs() < 1e-4 * want.abs().max(1.0),
        "{red}: {total} vs {want}"
    );
    let grads = parts.total.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let g = grads
        .get(data["heads.scale.0.weight"].as_tensor())
        .expect("scale branch gets a gradient");
    assert!(
        g.abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 0.0
    );
    assert!(grads.get(data["loss.beta"].as_tensor()).is_none());
}

#[test]
fn detached_loss_trains_the_pose_as_without_a_head() {
    // `detached`: total = the head-free loss + the NLL on detached
    // residuals. The pose branches' gradients are those of the head-free
    // loss alone; the scale branch still gets the NLL's.
    let mut cfg = tiny(Variant::Concat, true);
    if let Some(u) = cfg.uncertainty.as_mut() {
        u.loss = UncertaintyLoss::Detached;
    }
    let (vm, loss, out) = train_forward(&cfg);
    let (tp, tq) = targets();
    let with = loss.forward(&out, &tp, &tq).unwrap();
    let mut plain = out.clone();
    plain.log_scale = None;
    let without = loss.forward(&plain, &tp, &tq).unwrap();
    // The NLL part on its own, from the nll form of the same loss.
    let nll = loss
        .clone()
        .with_uncertainty_loss(UncertaintyLoss::Nll)
        .forward(&out, &tp, &tq)
        .unwrap();
    let scalar = |t: &Tensor| t.to_scalar::<f32>().unwrap() as f64;
    let want = scalar(&without.total) + scalar(&nll.total);
    assert!(
        (scalar(&with.total) - want).abs() < 1e-5 * want.abs().max(1.0),
        "{} vs {want}",
        scalar(&with.total)
    );
    let g_with = with.total.backward().unwrap();
    let g_without = without.total.backward().unwrap();
    let data = vm.data().lock().unwrap();
    let flat = |g: &candle_core::backprop::GradStore, name: &str| -> Vec<f32> {
        g.get(data[name].as_tensor())
            .unwrap_or_else(|| panic!("{name} has a gradient"))
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let mut pose_tensors = 0;
    for name in data.keys() {
        if name.starts_with("heads.position") || name.starts_with("heads.orientation") {
            pose_tensors += 1;
            let (a, b) = (flat(&g_with, name), flat(&g_without, name));
            let worst = a
                .iter()
                .zip(&b)
                .map(|(x, y)| (x - y).abs() / y.abs().max(1e-6))
                .fold(0f32, f32::max);
            assert!(worst < 1e-4, "{name}: relative gradient difference {worst}");
        }
    }
    assert!(pose_tensors >= 4, "{pose_tensors}");
    assert!(flat(&g_with, "heads.scale.0.weight")
        .iter()
        .any(|v| *v != 0.0));
    assert!(g_without
        .get(data["heads.scale.0.weight"].as_tensor())
        .is_none());
    // beta / gamma train again (the head-free loss uses them).
    assert!(g_with.get(data["loss.beta"].as_tensor()).is_some());
}

#[test]
fn uncertainty_loss_reads_old_configs_as_nll() {
    let cfg = tiny(Variant::Concat, true);
    let mut j = serde_json::to_value(&cfg).unwrap();
    assert_eq!(j["uncertainty"]["loss"], "nll");
    j["uncertainty"].as_object_mut().unwrap().remove("loss");
    let old: ModelConfig = serde_json::from_value(j).unwrap();
    assert_eq!(old.uncertainty.unwrap().loss, UncertaintyLoss::Nll);
    assert_eq!(UncertaintyConfig::default().loss, UncertaintyLoss::Nll);
    assert_eq!(
        "detached".parse::<UncertaintyLoss>().unwrap(),
        UncertaintyLoss::Detached
    );
    assert!("l2".parse::<UncertaintyLoss>().is_err());
}

fn sample(i: usize, err: f64, score: f64) -> SampleError {
    let truth = Pose2::new(i as f64 * 0.1, 1.0, 0.2);
    let pred = Pose2::new(truth.x + err, truth.y - 0.5 * err, truth.theta + 0.1 * err);
    let mut s = SampleError::new("seq-01", &i.to_string(), truth, pred);
    let sd = 0.5 * score;
    let cov = [
        [sd * sd, 0.0, 0.0],
        [0.0, sd * sd, 0.0],
        [0.0, 0.0, 0.01 * sd * sd],
    ];
    s.uncertainty = Some(fusionloc::model::PoseUncertainty {
        aleatoric_std: [sd, sd, 0.1 * sd],
        epistemic_cov: [[0.0; 3]; 3],
        raw_cov: cov,
        covariance: cov,
        score,
        heading_norm: 1.0,
        percentile: None,
    });
    s
}

#[test]
fn report_ranks_keeps_and_calibrates() {
    // Errors grow with the score: keeping the most certain lowers the error.
    let samples: Vec<SampleError> = (0..100)
        .map(|i| {
            let e = 0.05 + (i % 10) as f64 * 0.2;
            sample(i, e, e + 0.01 * (i % 3) as f64)
        })
        .collect();
    let stats = fusionloc::model::PoseStats::default();
    let r =
        UncertaintyReport::from_samples(&samples, &stats, "eval", "s", ScoreForm::LATEST).unwrap();
    assert_eq!(r.keep[0].keep_percent, 100);
    assert_eq!(r.keep[0].samples, 100);
    // Keeping all removes nothing, exactly (not -0.0 or 1e-14).
    for v in [
        r.keep[0].mean_position_reduction_pct,
        r.keep[0].mean_orientation_reduction_pct,
        r.keep[0].oracle_mean_position_reduction_pct,
        r.keep[0].oracle_mean_orientation_reduction_pct,
    ] {
        assert_eq!(v.to_bits(), 0f64.to_bits());
    }
    assert_eq!(r.keep[2].keep_percent, 80);
    assert_eq!(r.keep[2].samples, 80);
    assert!(
        r.keep[2].mean_position_reduction_pct > 10.0,
        "{:?}",
        r.keep[2]
    );
    assert!(r.keep[3].mean_position_m < r.keep[1].mean_position_m);
    assert!(r.position.ause < 0.05, "{}", r.position.ause);
    assert!((r.position.by_score[0] - 1.0).abs() < 1e-12);
    let c = &r.calibration;
    c.validate().unwrap();
    assert_eq!(c.percentiles.len(), 5);
    // σ = 0.5 * score ≈ 0.5 * |e_x|: the ML scale is about √2 * 2.
    assert!(
        (c.sigma_scale[0] - 2.0 * std::f64::consts::SQRT_2).abs() < 0.3,
        "{:?}",
        c.sigma_scale
    );
    for a in 0..3 {
        assert!(c.check.total_calibrated.within_2sigma[a] > 0.5);
    }
    assert!(r.table().contains("80 %"));
    // Without uncertainty: a clear error.
    let mut plain = samples.clone();
    plain[3].uncertainty = None;
    assert!(
        UncertaintyReport::from_samples(&plain, &stats, "eval", "s", ScoreForm::LATEST).is_err()
    );
}

#[test]
fn calibration_is_stored_and_served() {
    let cfg = tiny(Variant::FusionLoc, true);
    let bytes = bytes_of(&cfg);
    let p = Predictor::from_bytes(&bytes, &Device::Cpu).unwrap();
    let batch: Vec<_> = (0..6).map(|k| synthetic_sample(&cfg, k)).collect();
    let preds = p.predict_with_uncertainty(&batch).unwrap();
    let samples: Vec<SampleError> = preds
        .iter()
        .enumerate()
        .map(|(i, pr)| {
            let truth = Pose2::new(pr.pose.x + 0.3 * i as f64, pr.pose.y - 0.1, pr.pose.theta);
            let mut s = SampleError::new("seq", &i.to_string(), truth, pr.pose);
            s.uncertainty = pr.uncertainty.clone();
            s
        })
        .collect();
    let r = UncertaintyReport::from_samples(
        &samples,
        &cfg.pose_stats,
        "eval",
        "site",
        ScoreForm::LATEST,
    )
    .unwrap();
    let cal_bytes = with_calibration(&bytes, Some(r.calibration.clone())).unwrap();
    let cfg2 = read_config(&cal_bytes).unwrap();
    // JSON keeps the values to within float formatting.
    let c2 = cfg2.calibration.as_ref().unwrap();
    assert_eq!(c2.samples, r.calibration.samples);
    assert_eq!(c2.percentiles.len(), 5);
    for (a, b) in c2
        .score_quantiles
        .iter()
        .zip(&r.calibration.score_quantiles)
    {
        assert!((a - b).abs() <= 1e-12 * b.abs());
    }
    let p2 = Predictor::from_bytes(&cal_bytes, &Device::Cpu).unwrap();
    let k = c2.sigma_scale;
    for (a, b) in preds
        .iter()
        .zip(p2.predict_with_uncertainty(&batch).unwrap())
    {
        assert_eq!(a.pose, b.pose);
        let (ua, ub) = (a.uncertainty.as_ref().unwrap(), b.uncertainty.unwrap());
        assert_eq!(ua.score, ub.score);
        assert_eq!(ua.raw_cov, ub.raw_cov);
        let pct = ub.percentile.unwrap();
        assert!((0.0..=100.0).contains(&pct));
        for i in 0..3 {
            for j in 0..3 {
                let want = ua.raw_cov[i][j] * k[i] * k[j];
                assert!((ub.covariance[i][j] - want).abs() <= 1e-12 * want.abs().max(1e-30));
            }
        }
        assert_psd(&ub.covariance);
    }
    // A calibration written before the score form existed (no `score_form`:
    // `Sigma`) is served in that form, so its percentiles still apply; the
    // latest form adds the heading term, and its poses get no percentile from
    // a calibration of the other form.
    let mut old_cal = r.calibration.clone();
    old_cal.score_form = ScoreForm::Sigma;
    let old_bytes = with_calibration(&bytes, Some(old_cal)).unwrap();
    let p_old = Predictor::from_bytes(&old_bytes, &Device::Cpu).unwrap();
    assert_eq!(p_old.score_form(), ScoreForm::Sigma);
    assert_eq!(p.score_form(), ScoreForm::LATEST);
    let old_preds = p_old.predict_with_uncertainty(&batch).unwrap();
    let forced = p_old
        .with_score_form(ScoreForm::LATEST)
        .predict_with_uncertainty(&batch)
        .unwrap();
    for ((a, o), f) in preds.iter().zip(&old_preds).zip(&forced) {
        let (ua, uo, uf) = (
            a.uncertainty.as_ref().unwrap(),
            o.uncertainty.as_ref().unwrap(),
            f.uncertainty.as_ref().unwrap(),
        );
        assert!(ua.heading_norm > 0.0 && ua.heading_norm.is_finite());
        assert_eq!(
            uo.score,
            fusionloc::model::combined_score(&uo.raw_cov, cfg.pose_stats.std)
        );
        let want = uo.score + fusionloc::model::heading_ambiguity(ua.heading_norm);
        assert!((ua.score - want).abs() <= 1e-12 * want.max(1.0));
        assert!(uo.percentile.is_some());
        assert_eq!(uf.score, ua.score);
        assert!(uf.percentile.is_none());
    }
    // Removing it again gives the original file's config.
    let back = with_calibration(&cal_bytes, None).unwrap();
    assert_eq!(read_config(&back).unwrap(), cfg);
    // A calibration on a model without the head is refused.
    let mut plain = cfg.clone();
    plain.uncertainty = None;
    assert!(with_calibration(&bytes_of(&plain), Some(r.calibration)).is_err());
}

#[test]
fn host_mc_passes_equal_the_candle_passes() {
    let cfg = tiny(Variant::FusionLoc, true);
    let bytes = bytes_of(&cfg);
    let (_, tensors) = fusionloc::model::load_model_bytes(&bytes, &Device::Cpu).unwrap();
    let net = PoseNet::new(
        VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
        &cfg,
    )
    .unwrap();
    let p = Predictor::from_bytes(&bytes, &Device::Cpu).unwrap();
    let batch: Vec<_> = (0..2).map(|k| synthetic_sample(&cfg, k)).collect();
    let (img, pts) = p.batch_tensors(&batch).unwrap();
    let full = net.forward_uncertain(img.as_ref(), pts.as_ref()).unwrap();
    let (_, hp, hq) = net
        .forward_uncertain_hidden(img.as_ref(), pts.as_ref())
        .unwrap();
    let [mp, mq] = net.mc_host().unwrap().unwrap();
    for (host, h, t) in [
        (&mp, &hp, &full.mc_position),
        (&mq, &hq, &full.mc_orientation),
    ] {
        let h = h.to_vec2::<f32>().unwrap();
        let t = t.to_vec3::<f32>().unwrap();
        for (i, hi) in h.iter().enumerate() {
            let got = host.passes(hi);
            assert_eq!(got.len(), 8);
            for (k, g) in got.iter().enumerate() {
                for o in 0..2 {
                    assert!(
                        (g[o] - t[k][i][o]).abs() < 1e-5,
                        "{} vs {}",
                        g[o],
                        t[k][i][o]
                    );
                }
            }
        }
    }
}
