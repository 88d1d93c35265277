//! Model files: corrupted and foreign files are rejected with clear errors;
//! torchvision-named backbones import unchanged.

use candle_core::{DType, Device, Tensor};
use fusionloc::model::{
    build_model, expected_tensors, import_torchvision, load_model_bytes, model_to_bytes, Backbone,
    ModelConfig, ModelError, Predictor, Variant,
};
use std::collections::HashMap;

fn tiny() -> ModelConfig {
    ModelConfig::tiny(Variant::FusionLoc, 32, 64)
}

fn model_bytes(cfg: &ModelConfig) -> Vec<u8> {
    let (vm, _, _) = build_model(cfg, 1, &Device::Cpu).unwrap();
    model_to_bytes(&vm, cfg).unwrap()
}

fn err_of(bytes: &[u8]) -> String {
    match Predictor::from_bytes(bytes, &Device::Cpu) {
        Ok(_) => panic!("accepted a bad file"),
        Err(e) => e.to_string(),
    }
}

/// Rebuilds a model file with edited tensors and/or metadata.
fn rewrite(
    bytes: &[u8],
    edit: impl FnOnce(&mut HashMap<String, Tensor>, &mut HashMap<String, String>),
) -> Vec<u8> {
    let mut tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let mut md = meta.metadata().clone().unwrap_or_default();
    edit(&mut tensors, &mut md);
    safetensors::serialize(
        tensors.iter().map(|(k, v)| (k.clone(), v.clone())),
        Some(md),
    )
    .unwrap()
}

#[test]
fn good_file_loads() {
    let cfg = tiny();
    let (c, t) = load_model_bytes(&model_bytes(&cfg), &Device::Cpu).unwrap();
    assert_eq!(c, cfg);
    assert_eq!(t.len(), expected_tensors(&cfg).unwrap().len());
}

#[test]
fn truncated_and_random_bytes_are_format_errors() {
    let bytes = model_bytes(&tiny());
    for cut in [0usize, 4, 8, 100, bytes.len() / 2, bytes.len() - 1] {
        let e = Predictor::from_bytes(&bytes[..cut], &Device::Cpu).unwrap_err();
        assert!(matches!(e, ModelError::Format(_)), "cut {cut}: {e}");
    }
    let mut state = 0x1234_5678u64;
    for len in [1usize, 16, 1000, 100_000] {
        let junk: Vec<u8> = (0..len)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (state >> 33) as u8
            })
            .collect();
        assert!(matches!(
            Predictor::from_bytes(&junk, &Device::Cpu),
            Err(ModelError::Format(_))
        ));
    }
    // a huge declared header length must not allocate or panic
    let mut evil = (u64::MAX / 2).to_le_bytes().to_vec();
    evil.extend_from_slice(b"{}");
    assert!(Predictor::from_bytes(&evil, &Device::Cpu).is_err());
}

#[test]
fn missing_or_foreign_metadata_is_rejected() {
    let bytes = model_bytes(&tiny());
    let no_meta = rewrite(&bytes, |_, md| md.clear());
    assert!(
        err_of(&no_meta).contains("not a FusionLoc model file"),
        "{}",
        err_of(&no_meta)
    );
    let no_cfg = rewrite(&bytes, |_, md| {
        md.remove("fusionloc.config");
    });
    assert!(err_of(&no_cfg).contains("fusionloc.config"));
    let bad_json = rewrite(&bytes, |_, md| {
        md.insert("fusionloc.config".into(), "{\"variant\":".into());
    });
    assert!(err_of(&bad_json).contains("JSON"));
    let future = rewrite(&bytes, |_, md| {
        md.insert("fusionloc.format".into(), "99".into());
    });
    assert!(err_of(&future).contains("version 99"));
    let mut bad_cfg = tiny();
    bad_cfg.heads = 3; // 64 is not a multiple of 24
    let invalid = rewrite(&bytes, |_, md| {
        md.insert(
            "fusionloc.config".into(),
            serde_json::to_string(&bad_cfg).unwrap(),
        );
    });
    assert!(
        err_of(&invalid).contains("multiple of 8 * heads"),
        "{}",
        err_of(&invalid)
    );
}

#[test]
fn wrong_shape_dtype_missing_and_extra_tensors_are_named() {
    let bytes = model_bytes(&tiny());
    let name = "fusion.1.attention.w.weight";
    let wrong_shape = rewrite(&bytes, |t, _| {
        t.insert(
            name.into(),
            Tensor::zeros((3, 3), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = Predictor::from_bytes(&wrong_shape, &Device::Cpu).unwrap_err();
    match &e {
        ModelError::Mismatch { name: n, found, .. } => {
            assert_eq!(n, name);
            assert!(found.contains("[3, 3]"));
        }
        other => panic!("{other}"),
    }
    let wrong_dtype = rewrite(&bytes, |t, _| {
        let v = t[name].to_dtype(DType::F16).unwrap();
        t.insert(name.into(), v);
    });
    assert!(err_of(&wrong_dtype).contains(name) && err_of(&wrong_dtype).contains("F16"));
    let missing = rewrite(&bytes, |t, _| {
        t.remove("scan.sa2.mlp.1.bn.running_var");
    });
    let m = err_of(&missing);
    assert!(
        m.contains("scan.sa2.mlp.1.bn.running_var") && m.contains("missing"),
        "{m}"
    );
    let extra = rewrite(&bytes, |t, _| {
        t.insert(
            "image.backbone.fc.weight".into(),
            Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
        );
    });
    assert!(err_of(&extra).contains("image.backbone.fc.weight"));
    // the same tensors under another variant's config do not load
    let as_atloc = rewrite(&bytes, |_, md| {
        let c = ModelConfig::tiny(Variant::AtLoc, 32, 64);
        md.insert(
            "fusionloc.config".into(),
            serde_json::to_string(&c).unwrap(),
        );
    });
    assert!(matches!(
        Predictor::from_bytes(&as_atloc, &Device::Cpu),
        Err(ModelError::Mismatch { .. })
    ));
}

/// A torchvision-style state_dict for the given backbone: torchvision names,
/// `num_batches_tracked` (i64) and `fc.*`, values derived from a counter.
fn torchvision_fixture(cfg: &ModelConfig) -> (Vec<u8>, HashMap<String, Tensor>) {
    let mut out = HashMap::new();
    for (i, (name, shape)) in expected_tensors(cfg).unwrap().iter().enumerate() {
        if let Some(tv) = name.strip_prefix("image.backbone.") {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|j| ((i * 7 + j) % 13) as f32 * 0.01 + 0.5)
                .collect();
            out.insert(
                tv.to_string(),
                Tensor::from_vec(v, shape.clone(), &Device::Cpu).unwrap(),
            );
            if let Some(bn) = tv.strip_suffix(".running_var") {
                out.insert(
                    format!("{bn}.num_batches_tracked"),
                    Tensor::new(&[1234i64], &Device::Cpu)
                        .unwrap()
                        .reshape(())
                        .unwrap(),
                );
            }
        }
    }
    let c = cfg.backbone.out_channels();
    out.insert(
        "fc.weight".into(),
        Tensor::zeros((1000, c), DType::F32, &Device::Cpu).unwrap(),
    );
    out.insert(
        "fc.bias".into(),
        Tensor::zeros(1000, DType::F32, &Device::Cpu).unwrap(),
    );
    let bytes =
        safetensors::serialize(out.iter().map(|(k, v)| (k.clone(), v.clone())), None).unwrap();
    (bytes, out)
}

#[test]
fn torchvision_names_import_unchanged() {
    let cfg = tiny();
    let (tv_bytes, tv) = torchvision_fixture(&cfg);
    assert!(tv.contains_key("layer2.0.downsample.0.weight"));
    assert!(tv.contains_key("layer2.0.downsample.1.running_mean"));
    assert!(tv.contains_key("bn1.num_batches_tracked"));
    let (new_bytes, report) = import_torchvision(&model_bytes(&cfg), &tv_bytes).unwrap();
    assert!(report.skipped.iter().any(|s| s == "fc.weight"));
    assert!(report
        .skipped
        .iter()
        .any(|s| s.ends_with("num_batches_tracked")));
    let (_, t) = load_model_bytes(&new_bytes, &Device::Cpu).unwrap();
    let mut n = 0;
    for (k, v) in &tv {
        if k.starts_with("fc.") || k.ends_with("num_batches_tracked") {
            continue;
        }
        let got = &t[&format!("image.backbone.{k}")];
        assert_eq!(
            got.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            v.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            "{k}"
        );
        n += 1;
    }
    assert_eq!(report.imported, n);
    // the imported model still predicts
    Predictor::from_bytes(&new_bytes, &Device::Cpu).unwrap();
}

#[test]
fn torchvision_mismatch_is_named() {
    let cfg = tiny();
    let (_, mut tv) = torchvision_fixture(&cfg);
    tv.insert(
        "layer3.0.conv2.weight".into(),
        Tensor::zeros((5, 5, 3, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    let bytes =
        safetensors::serialize(tv.iter().map(|(k, v)| (k.clone(), v.clone())), None).unwrap();
    let e = import_torchvision(&model_bytes(&cfg), &bytes)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("layer3.0.conv2.weight") && e.contains("[5, 5, 3, 3]"),
        "{e}"
    );
    let (_, mut tv) = torchvision_fixture(&cfg);
    tv.remove("layer4.0.bn2.weight");
    let bytes =
        safetensors::serialize(tv.iter().map(|(k, v)| (k.clone(), v.clone())), None).unwrap();
    let e = import_torchvision(&model_bytes(&cfg), &bytes)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("layer4.0.bn2.weight") && e.contains("missing"),
        "{e}"
    );
    // a ResNet-18 state_dict does not fit a small backbone
    let mut r18 = cfg.clone();
    r18.backbone = Backbone::Resnet18;
    r18.preprocess.image_size = 32;
    let (tv18, _) = torchvision_fixture(&r18);
    assert!(import_torchvision(&model_bytes(&cfg), &tv18).is_err());
    // pointloc has no backbone
    let pl = ModelConfig::tiny(Variant::PointLoc, 32, 64);
    assert!(import_torchvision(&model_bytes(&pl), &tv18).is_err());
}

#[test]
fn resnet34_tensor_names_follow_torchvision() {
    let cfg = ModelConfig::new(Variant::AtLoc);
    let names = expected_tensors(&cfg).unwrap();
    let bb: Vec<&str> = names
        .keys()
        .filter_map(|k| k.strip_prefix("image.backbone."))
        .collect();
    for want in [
        "conv1.weight",
        "bn1.running_mean",
        "layer1.0.conv1.weight",
        "layer1.2.bn2.bias",
        "layer2.0.downsample.0.weight",
        "layer2.0.downsample.1.running_var",
        "layer3.5.conv2.weight",
        "layer4.2.bn2.weight",
    ] {
        assert!(bb.contains(&want), "{want}");
    }
    assert!(!bb
        .iter()
        .any(|k| k.starts_with("layer1.3") || k.starts_with("layer4.3") || k.starts_with("fc")));
    assert!(!bb.contains(&"layer1.0.downsample.0.weight"));
    // torchvision resnet34 without fc: 21,284,672 parameters; with BN stats as tensors: 110 + 72 entries
    let params: usize = names
        .iter()
        .filter(|(k, _)| k.starts_with("image.backbone.") && !k.contains("running_"))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!(params, 21_284_672);
    assert_eq!(
        names["image.backbone.layer2.0.downsample.0.weight"],
        vec![128, 64, 1, 1]
    );
}

/// A small PointLoc file whose config asks for set abstractions far larger
/// than the weights (the SA sizes do not change any tensor's shape).
fn crafted(edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let cfg = ModelConfig::tiny(Variant::PointLoc, 32, 64);
    rewrite(&model_bytes(&cfg), |_, md| {
        let mut j: serde_json::Value = serde_json::from_str(&md["fusionloc.config"]).unwrap();
        edit(&mut j);
        md.insert("fusionloc.config".into(), j.to_string());
    })
}

#[test]
fn crafted_huge_set_abstraction_is_refused_before_any_forward_pass() {
    // The attack: 16,384 centroids x 1,024 neighbours over 65,536 points.
    let attack = crafted(|j| {
        j["preprocess"]["num_points"] = 65_536.into();
        j["sa"][0]["npoint"] = 16_384.into();
        j["sa"][0]["nsample"] = 1024.into();
    });
    let e = fusionloc::model::validate_model_bytes(&attack, &Device::Cpu)
        .expect_err("accepted")
        .to_string();
    assert!(e.contains("num_points"), "{e}");
    // Each value within its own bound, together about 1 GiB per sample.
    let within = crafted(|j| {
        j["preprocess"]["num_points"] = 8192.into();
        j["sa"][0]["npoint"] = 8192.into();
        j["sa"][0]["nsample"] = 256.into();
    });
    let e = fusionloc::model::validate_model_bytes(&within, &Device::Cpu)
        .expect_err("accepted")
        .to_string();
    assert!(e.contains("MiB"), "{e}");
}

#[test]
fn a_single_nan_weight_is_refused_and_named() {
    let cfg = tiny();
    let good = model_bytes(&cfg);
    fusionloc::model::validate_model_bytes(&good, &Device::Cpu).unwrap();
    // loss.beta never reaches a forward pass, so only a scan of every tensor sees it.
    let head = expected_tensors(&cfg)
        .unwrap()
        .into_keys()
        .find(|k| k.starts_with("heads.") && k.ends_with("weight"))
        .unwrap();
    for name in ["loss.beta", head.as_str()] {
        let bad = rewrite(&good, |t, _| {
            let v = &t[name];
            let mut data: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
            data[0] = f32::NAN;
            let nt = Tensor::from_vec(data, v.dims(), &Device::Cpu).unwrap();
            t.insert(name.to_string(), nt);
        });
        let e = fusionloc::model::validate_model_bytes(&bad, &Device::Cpu)
            .expect_err("accepted a NaN weight")
            .to_string();
        assert!(e.contains(name) && e.contains("non-finite"), "{e}");
    }
}
