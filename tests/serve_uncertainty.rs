//! Serving with the uncertainty head: replies carry a PSD covariance, the
//! score and its percentile; a site's `reject_above_percentile` answers
//! LOW_CONFIDENCE exactly when the score is above that percentile; stats and
//! metrics count OK vs LOW_CONFIDENCE; the policy is settable over the admin
//! API; a client built from the first released schema still decodes replies.

mod serve_common;

use candle_core::Device;
use fusionloc::model::preprocess::PreparedSample;
use fusionloc::model::with_calibration;
use fusionloc::model::{
    build_model, model_to_bytes, ModelConfig, Predictor, UncertaintyConfig, Variant,
};
use fusionloc::model::{Calibration, CalibrationCheck, Coverage};
use fusionloc::proto::{self, RelocalizeRequest, RelocalizeResponse, Status};
use fusionloc::sensor::{decode_image, ImageFormat, LaserScan};
use fusionloc::serve::admin::{self, AdminConfig, AdminState};
use fusionloc::serve::{
    ActiveModel, BatchConfig, Limits, ModelLoader, ModelManager, Models, PredictorLoader, Service,
    UploadOptions,
};
use prost::Message;
use serve_common::*;
use std::collections::BTreeMap;
use std::sync::Arc;

/// The generated code of the first released schema (frozen copy in
/// tests/fixtures, compiled by build.rs).
mod old_schema {
    #![allow(clippy::all, dead_code)]
    include!(concat!(env!("OUT_DIR"), "/compat/fusionloc.v1.rs"));
}

fn model_bytes(uncertainty: bool) -> Vec<u8> {
    let mut cfg = ModelConfig::tiny(Variant::FusionLoc, 32, 64);
    if uncertainty {
        cfg.uncertainty = Some(UncertaintyConfig::default());
    }
    let (vm, _, _) = build_model(&cfg, 21, &Device::Cpu).unwrap();
    model_to_bytes(&vm, &cfg).unwrap()
}

fn inputs(k: u32) -> (Vec<u8>, LaserScan) {
    (png(48, 40, (k * 37) as u8), scan(k))
}

fn prepared(p: &Predictor, image: &[u8], scan: &LaserScan) -> PreparedSample {
    let pp = &p.config().preprocess;
    let img = decode_image(image, None, &Default::default()).unwrap();
    PreparedSample {
        image: pp.prepare_image(&img).unwrap(),
        points: pp.prepare_scan(scan).unwrap(),
    }
}

fn request(k: u32) -> Vec<u8> {
    let (image, s) = inputs(k);
    RelocalizeRequest {
        request_id: 100 + k as u64,
        image: Some(proto::Image {
            format: proto::ImageFormat::from(ImageFormat::Png) as i32,
            data: image,
        }),
        scan: Some(proto::LaserScan::from_sensor(&s, Default::default())),
        ..Default::default()
    }
    .encode_to_vec()
}

/// A calibration whose score percentiles are those of `scores`.
fn calibration_of(scores: &[f64]) -> Calibration {
    let cov = Coverage {
        within_1sigma: [0.7; 3],
        within_2sigma: [0.95; 3],
    };
    Calibration {
        split: "eval".into(),
        site: "cafe".into(),
        samples: scores.len(),
        score_quantiles: Calibration::quantiles_of(scores),
        percentiles: BTreeMap::new(),
        sigma_scale: [1.5, 2.0, 0.5],
        check: CalibrationCheck {
            aleatoric_raw: cov,
            total_raw: cov,
            total_calibrated: cov,
        },
        // The scores below come from an uncalibrated predictor: the latest form.
        score_form: fusionloc::model::ScoreForm::LATEST,
    }
}

fn assert_psd(c: &[f64]) {
    assert_eq!(c.len(), 9);
    let m = nalgebra::Matrix3::from_row_slice(c);
    assert!((m - m.transpose()).abs().max() < 1e-12, "{m}");
    let eig = m.symmetric_eigen().eigenvalues;
    assert!(eig.iter().all(|v| *v >= -1e-12 * eig.max().abs()), "{eig}");
    assert!(m[(0, 0)] > 0.0 && m[(1, 1)] > 0.0 && m[(2, 2)] > 0.0);
}

async fn serve(bytes: &[u8]) -> Arc<Service> {
    let service = Service::new(BatchConfig::default(), Limits::default(), 1).unwrap();
    let backend = PredictorLoader::cpu().load(bytes).unwrap().backend;
    service
        .add_site("cafe", None)
        .unwrap()
        .activate(ActiveModel::new("1", backend));
    service
}

async fn ask(service: &Service, k: u32) -> RelocalizeResponse {
    let bytes = request(k);
    let reply = service
        .relocalize(fusionloc::serve::wire::ProtoRequest(&bytes), "cafe", "r1")
        .await;
    fusionloc::serve::wire::response(&reply.answer, "cafe", "r1")
}

const N: u32 = 12;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replies_carry_covariance_and_low_confidence_follows_the_percentile() {
    bounded(async {
        // Calibrate on the scores of the requests themselves, so the
        // percentile thresholds split them.
        let raw = model_bytes(true);
        let p = Predictor::from_bytes(&raw, &Device::Cpu).unwrap();
        let samples: Vec<_> = (0..N)
            .map(|k| {
                let (i, s) = inputs(k);
                prepared(&p, &i, &s)
            })
            .collect();
        let local = p.predict_with_uncertainty(&samples).unwrap();
        let scores: Vec<f64> = local
            .iter()
            .map(|x| x.uncertainty.as_ref().unwrap().score)
            .collect();
        assert!(scores.windows(2).any(|w| w[0] != w[1]), "scores differ");
        let cal = calibration_of(&scores);
        let bytes = with_calibration(&raw, Some(cal.clone())).unwrap();
        let served = Predictor::from_bytes(&bytes, &Device::Cpu).unwrap();
        let cal = served.config().calibration.clone().unwrap();
        let service = serve(&bytes).await;

        // Off by default: every reply OK, with the served model's uncertainty.
        for k in 0..N {
            let r = ask(&service, k).await;
            assert_eq!(r.status(), Status::Ok, "{}", r.message);
            let want = served
                .predict_with_uncertainty(&samples[k as usize..=k as usize])
                .unwrap();
            let u = want[0].uncertainty.as_ref().unwrap();
            assert_eq!(
                fusionloc::sensor::Pose2::from(r.pose.unwrap()),
                want[0].pose
            );
            assert_psd(&r.covariance);
            let flat: Vec<f64> = u.covariance.iter().flatten().copied().collect();
            assert_eq!(r.covariance, flat);
            assert_eq!(r.uncertainty_score, Some(u.score));
            assert_eq!(r.score_percentile, u.percentile);
            assert!(r.score_percentile.is_some());
        }

        // With a policy: LOW_CONFIDENCE exactly when score > threshold(p).
        let site = service.site("cafe").unwrap();
        for pct in [30.0, 50.0, 90.0] {
            site.set_reject_above_percentile(Some(pct)).unwrap();
            let before = site.stats();
            let t = cal.threshold(pct);
            let mut low = 0;
            for k in 0..N {
                let r = ask(&service, k).await;
                let score = r.uncertainty_score.unwrap();
                let expect_low = score > t;
                assert_eq!(
                    r.status() == Status::LowConfidence,
                    expect_low,
                    "p{pct}: score {score} threshold {t} status {:?}",
                    r.status()
                );
                if expect_low {
                    low += 1;
                    assert!(r.score_percentile.unwrap() >= pct);
                } else {
                    assert_eq!(r.status(), Status::Ok);
                }
                // Both carry the pose and the covariance.
                assert!(r.pose.is_some());
                assert_psd(&r.covariance);
            }
            assert!(low > 0 && low < N, "p{pct}: {low} of {N} low");
            let after = site.stats();
            assert_eq!(after.low_confidence - before.low_confidence, low as u64);
            assert_eq!(after.ok - before.ok, (N - low) as u64);
            assert!(after.errors.is_empty(), "{:?}", after.errors);
        }
        assert!(site.set_reject_above_percentile(Some(101.0)).is_err());
        site.set_reject_above_percentile(None).unwrap();
        assert_eq!(ask(&service, 0).await.status(), Status::Ok);
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn models_without_head_or_calibration_serve_as_before() {
    bounded(async {
        // No head: no uncertainty fields, the pose of `predict`.
        let bytes = model_bytes(false);
        let p = Predictor::from_bytes(&bytes, &Device::Cpu).unwrap();
        let service = serve(&bytes).await;
        service
            .site("cafe")
            .unwrap()
            .set_reject_above_percentile(Some(10.0))
            .unwrap();
        for k in 0..3 {
            let r = ask(&service, k).await;
            assert_eq!(r.status(), Status::Ok);
            assert!(r.covariance.is_empty());
            assert_eq!(r.uncertainty_score, None);
            assert_eq!(r.score_percentile, None);
            let (i, s) = inputs(k);
            let want = p.predict(&[prepared(&p, &i, &s)]).unwrap()[0];
            assert_eq!(fusionloc::sensor::Pose2::from(r.pose.unwrap()), want);
        }
        // Head without calibration: covariance and score, no percentile; a
        // policy cannot reject.
        let service = serve(&model_bytes(true)).await;
        service
            .site("cafe")
            .unwrap()
            .set_reject_above_percentile(Some(0.0))
            .unwrap();
        let r = ask(&service, 1).await;
        assert_eq!(r.status(), Status::Ok);
        assert_psd(&r.covariance);
        assert!(r.uncertainty_score.is_some() && r.score_percentile.is_none());
    })
    .await;
}

#[test]
fn an_old_schema_client_decodes_new_replies() {
    let new = RelocalizeResponse {
        request_id: 7,
        status: Status::LowConfidence as i32,
        message: "above".into(),
        pose: Some(proto::Pose2 {
            x: 1.5,
            y: -2.0,
            theta: 0.25,
        }),
        model_version: "3".into(),
        site_id: "cafe".into(),
        robot_id: "r1".into(),
        stamp_ns: 99,
        covariance: vec![0.1, 0.01, 0.0, 0.01, 0.2, 0.0, 0.0, 0.0, 0.05],
        uncertainty_score: Some(0.7),
        score_percentile: Some(93.0),
        ..Default::default()
    };
    let old = old_schema::RelocalizeResponse::decode(new.encode_to_vec().as_slice()).unwrap();
    assert_eq!(old.request_id, 7);
    assert_eq!(old.model_version, "3");
    assert_eq!(old.stamp_ns, 99);
    let pose = old.pose.unwrap();
    assert_eq!((pose.x, pose.y, pose.theta), (1.5, -2.0, 0.25));
    // The new status is an unknown value to it: not OK, no panic.
    assert_eq!(old.status, 20);
    assert_eq!(old.status(), old_schema::Status::Unspecified);
    // An OK reply with uncertainty reads as a plain OK reply.
    let ok = RelocalizeResponse {
        status: Status::Ok as i32,
        ..new.clone()
    };
    let old = old_schema::RelocalizeResponse::decode(ok.encode_to_vec().as_slice()).unwrap();
    assert_eq!(old.status(), old_schema::Status::Ok);
    // And the new code reads old replies (no uncertainty fields).
    let from_old = old_schema::RelocalizeResponse {
        request_id: 8,
        status: old_schema::Status::Ok as i32,
        ..Default::default()
    };
    let back = RelocalizeResponse::decode(from_old.encode_to_vec().as_slice()).unwrap();
    assert!(back.covariance.is_empty() && back.uncertainty_score.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn policy_is_settable_over_the_admin_api_and_counted() {
    bounded(async {
        let dir = tempfile::tempdir().unwrap();
        let raw = model_bytes(true);
        let bytes = with_calibration(&raw, Some(calibration_of(&[0.0, 0.1, 0.2, 0.3]))).unwrap();
        let service = Service::new(BatchConfig::default(), Limits::default(), 1).unwrap();
        let reg = fusionloc::registry::Registry::open(dir.path()).unwrap();
        let manager = Arc::new(ModelManager::new(
            reg,
            service.clone(),
            Arc::new(PredictorLoader::cpu()),
            Box::new(|_: &str| BatchConfig::default()),
        ));
        let opts = UploadOptions {
            activate: true,
            force: true,
        };
        manager
            .upload(
                "cafe",
                fusionloc::serve::ReceivedModel::from_bytes(bytes.clone()),
                "test",
                opts,
            )
            .unwrap();
        let state = AdminState::new(manager, AdminConfig::default());
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(async move {
            axum::serve(listener, admin::router(state)).await.unwrap();
        });
        let http = reqwest::Client::new();
        let url = format!("http://{addr}/v1/sites/cafe/policy");
        let v: serde_json::Value = http.get(&url).send().await.unwrap().json().await.unwrap();
        assert_eq!(v["reject_above_percentile"], serde_json::Value::Null);
        assert_eq!(v["model_has_uncertainty"], true);
        assert_eq!(v["model_calibrated"], true);
        let r = http
            .put(&url)
            .json(&serde_json::json!({"reject_above_percentile": 75.0}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        let v: serde_json::Value = r.json().await.unwrap();
        assert_eq!(v["reject_above_percentile"], 75.0);
        assert!((v["score_threshold"].as_f64().unwrap() - 0.225).abs() < 1e-9);
        assert_eq!(
            service.site("cafe").unwrap().reject_above_percentile(),
            Some(75.0)
        );
        let r = http
            .put(&url)
            .json(&serde_json::json!({"reject_above_percentile": 150}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 400);
        let r = http
            .put(format!("http://{addr}/v1/sites/nowhere/policy"))
            .json(&serde_json::json!({"reject_above_percentile": 5}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 404);
        // Every score of this untrained model is far above 0.225: LOW_CONFIDENCE,
        // counted in the site's stats and the metrics.
        let r = ask(&service, 2).await;
        assert_eq!(r.status(), Status::LowConfidence);
        let st = get_json(&http, format!("http://{addr}/v1/sites/cafe/stats")).await;
        assert_eq!(st["low_confidence"], 1);
        assert_eq!(st["ok"], 0);
        let m = get_text(&http, format!("http://{addr}/metrics")).await;
        assert!(
            m.contains("fusionloc_requests_total{site=\"cafe\",status=\"LOW_CONFIDENCE\"} 1"),
            "{m}"
        );
    })
    .await;
}
