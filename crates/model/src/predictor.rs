//! Eval-mode inference on prepared samples: what the server and `predict` use.

use super::config::ModelConfig;
use super::error::ModelError;
use super::fast::Precision;
use super::io::load_model_bytes;
use super::net::{HostLastLayer, PoseNet, UncertainOutput};
use super::preprocess::PreparedSample;
use super::uncertainty::{scale_cov, PoseUncertainty, ScoreForm};
use crate::sensor::{wrap_angle, Pose2};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use std::collections::HashMap;
use std::path::Path;

/// A loaded model ready to answer. Cheap to share behind an `Arc`.
#[derive(Debug, Clone)]
pub struct Predictor {
    cfg: ModelConfig,
    net: PoseNet,
    device: Device,
    /// The uncertainty head's T passes, run on the host on the CPU.
    mc_host: Option<[HostLastLayer; 2]>,
    /// How scores are formed: the calibration's form, else the latest.
    score_form: ScoreForm,
}

impl Predictor {
    pub fn load(path: &Path, device: &Device) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path)?;
        Self::from_bytes(&bytes, device)
    }

    /// Parses and fully checks a model file's bytes (used to validate uploads).
    pub fn from_bytes(bytes: &[u8], device: &Device) -> Result<Self, ModelError> {
        let (cfg, tensors) = load_model_bytes(bytes, device)?;
        Self::from_tensors(cfg, tensors, device)
    }

    /// A frozen copy of a model being trained (e.g. for evaluation between
    /// epochs): the tensors are deep-copied, so later optimiser steps on
    /// `varmap` do not change this predictor. Checked like a model file.
    pub fn snapshot(
        varmap: &candle_nn::VarMap,
        cfg: &ModelConfig,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let expected = super::spec::expected_tensors(cfg)?;
        let mut tensors = HashMap::with_capacity(expected.len());
        for (name, t) in super::io::varmap_tensors(varmap) {
            let shape = expected.get(&name).ok_or_else(|| ModelError::Mismatch {
                name: name.clone(),
                expected: format!("no such tensor in a {} model", cfg.variant),
                found: "present".into(),
            })?;
            if t.dims() != shape.as_slice() {
                return Err(ModelError::Mismatch {
                    name,
                    expected: format!("f32 {shape:?}"),
                    found: format!("{:?}", t.dims()),
                });
            }
            tensors.insert(name, t.to_device(device)?.copy()?);
        }
        if let Some(missing) = expected
            .keys()
            .find(|k| !k.starts_with("loss.") && !tensors.contains_key(*k))
        {
            return Err(ModelError::Mismatch {
                name: missing.clone(),
                expected: format!("f32 {:?}", expected[missing]),
                found: "missing".into(),
            });
        }
        Self::from_tensors(cfg.clone(), tensors, device)
    }

    /// From already checked tensors (see [`load_model_bytes`]).
    pub fn from_tensors(
        cfg: ModelConfig,
        tensors: HashMap<String, Tensor>,
        device: &Device,
    ) -> Result<Self, ModelError> {
        let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
        let mut net = PoseNet::new(vb, &cfg)?;
        net.freeze_for_inference(device)?;
        let mc_host = if device.is_cpu() {
            net.mc_host()?
        } else {
            None
        };
        let score_form = cfg
            .calibration
            .as_ref()
            .map_or(ScoreForm::LATEST, |c| c.score_form);
        Ok(Self {
            cfg,
            net,
            device: device.clone(),
            mc_host,
            score_form,
        })
    }

    /// This predictor scoring with `form` (`fusionloc eval` recalibrates
    /// with [`ScoreForm::LATEST`]). A pose's percentile is given only while
    /// the form is the stored calibration's.
    pub fn with_score_form(mut self, form: ScoreForm) -> Self {
        self.score_form = form;
        self
    }

    pub fn score_form(&self) -> ScoreForm {
        self.score_form
    }

    /// This predictor with its CPU backbone at `requested` precision, as
    /// far as the machine allows ([`Precision::resolve`]: bf16 needs AMX,
    /// else fp32 with a warning logged once). No-op on other devices or
    /// without an image branch; see [`Predictor::precision`] for the result.
    /// Call it on a freshly loaded (fp32) predictor: going back from bf16
    /// is an error.
    pub fn with_precision(mut self, requested: Precision) -> Result<Self, ModelError> {
        if self.device.is_cpu() && self.net.conv_engine().is_some() {
            self.net.set_backbone_precision(requested.resolve())?;
        }
        Ok(self)
    }

    /// The precision the backbone's convolutions run at.
    pub fn precision(&self) -> Precision {
        self.net
            .conv_engine()
            .map_or(Precision::Fp32, |e| e.precision())
    }

    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    pub fn net(&self) -> &PoseNet {
        &self.net
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Stacks samples into the network's inputs: images `(B, 3, S, S)` and
    /// points `(B, N, 2)`, each only when the variant uses it.
    pub fn batch_tensors(
        &self,
        batch: &[PreparedSample],
    ) -> Result<(Option<Tensor>, Option<Tensor>), ModelError> {
        let b = batch.len();
        let s = self.cfg.preprocess.image_size;
        let n = self.cfg.preprocess.num_points;
        let inputs = self.cfg.inputs();
        let images = if inputs.image {
            let mut v = Vec::with_capacity(b * 3 * s * s);
            for (i, x) in batch.iter().enumerate() {
                if x.image.len() != 3 * s * s {
                    return Err(ModelError::Input(format!(
                        "sample {i}: image has {} values, the model needs 3*{s}*{s}",
                        x.image.len()
                    )));
                }
                if x.image.iter().any(|p| !p.is_finite()) {
                    return Err(ModelError::Input(format!(
                        "sample {i}: non-finite image value"
                    )));
                }
                v.extend_from_slice(&x.image);
            }
            Some(Tensor::from_vec(v, (b, 3, s, s), &self.device)?)
        } else {
            None
        };
        let points = if inputs.scan {
            let mut v = Vec::with_capacity(b * n * 2);
            for (i, x) in batch.iter().enumerate() {
                if x.points.len() != 2 * n {
                    return Err(ModelError::Input(format!(
                        "sample {i}: scan has {} values, the model needs {n} points (x, y)",
                        x.points.len()
                    )));
                }
                if x.points.iter().any(|p| !p.is_finite()) {
                    return Err(ModelError::Input(format!(
                        "sample {i}: non-finite scan point"
                    )));
                }
                v.extend_from_slice(&x.points);
            }
            Some(Tensor::from_vec(v, (b, n, 2), &self.device)?)
        } else {
            None
        };
        Ok((images, points))
    }

    /// Eval mode, any batch size; result `i` is for sample `i` and, on the
    /// CPU, bit-identical to predicting sample `i` alone. Position
    /// de-normalised with `pose_stats` (metres, map frame), theta =
    /// atan2(sin, cos) (radians).
    pub fn predict(&self, batch: &[PreparedSample]) -> Result<Vec<Pose2>, ModelError> {
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        let (images, points) = self.batch_tensors(batch)?;
        let (mut p, mut q) = (
            Vec::with_capacity(batch.len()),
            Vec::with_capacity(batch.len()),
        );
        if self.device.is_cpu() {
            // The bf16 backbone runs the batch in one pass (its sums do
            // not depend on the row's place), the rest one sample at a time:
            // every candle GEMM has the same shape whatever the batch size,
            // so a batch is bit-identical to single calls (with batched
            // GEMMs the rounding depends on the row count and the FusionLoc
            // blocks amplify it to ~1e-5).
            for out in self
                .net
                .forward_eval_rows(images.as_ref(), points.as_ref())?
            {
                p.extend(out.position.to_dtype(DType::F32)?.to_vec2::<f32>()?);
                q.extend(out.orientation.to_dtype(DType::F32)?.to_vec2::<f32>()?);
            }
        } else {
            let out = self.net.forward_pose(images.as_ref(), points.as_ref())?;
            p = out.position.to_dtype(DType::F32)?.to_vec2::<f32>()?;
            q = out.orientation.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        }
        p.iter()
            .zip(q.iter())
            .enumerate()
            .map(|(i, (p, q))| {
                if p.iter().chain(q.iter()).any(|v| !v.is_finite()) {
                    return Err(non_finite(i));
                }
                Ok(self.pose_of(p, q))
            })
            .collect()
    }

    fn pose_of(&self, p: &[f32], q: &[f32]) -> Pose2 {
        let st = &self.cfg.pose_stats;
        let x = p[0] as f64 * st.std[0] as f64 + st.mean[0] as f64;
        let y = p[1] as f64 * st.std[1] as f64 + st.mean[1] as f64;
        let theta = wrap_angle((q[1] as f64).atan2(q[0] as f64));
        Pose2::new(x, y, theta)
    }

    /// Whether the model has the uncertainty head.
    pub fn has_uncertainty(&self) -> bool {
        self.net.has_uncertainty()
    }

    /// Like [`Predictor::predict`], plus each pose's uncertainty when the
    /// model has the head (`None` otherwise, at the cost of `predict`). The
    /// poses equal `predict`'s bit for bit; batches are again bit-identical
    /// to single calls on the CPU.
    pub fn predict_with_uncertainty(
        &self,
        batch: &[PreparedSample],
    ) -> Result<Vec<Prediction>, ModelError> {
        if !self.net.has_uncertainty() {
            return Ok(self
                .predict(batch)?
                .into_iter()
                .map(|pose| Prediction {
                    pose,
                    uncertainty: None,
                })
                .collect());
        }
        if batch.is_empty() {
            return Ok(Vec::new());
        }
        let (images, points) = self.batch_tensors(batch)?;
        let mut raw: Vec<RawUncertain> = Vec::with_capacity(batch.len());
        let host = |o: &UncertainOutput| -> Result<Vec<RawUncertain>, ModelError> {
            let p = o.output.position.to_dtype(DType::F32)?.to_vec2::<f32>()?;
            let q = o
                .output
                .orientation
                .to_dtype(DType::F32)?
                .to_vec2::<f32>()?;
            let s = match &o.output.log_scale {
                Some(s) => s.to_dtype(DType::F32)?.to_vec2::<f32>()?,
                None => return Err(ModelError::Input("no log-scales".into())),
            };
            let mp = o.mc_position.to_dtype(DType::F32)?.to_vec3::<f32>()?;
            let mq = o.mc_orientation.to_dtype(DType::F32)?.to_vec3::<f32>()?;
            Ok((0..p.len())
                .map(|i| RawUncertain {
                    p: [p[i][0], p[i][1]],
                    q: [q[i][0], q[i][1]],
                    s: [s[i][0], s[i][1], s[i][2]],
                    mc_p: mp.iter().map(|t| [t[i][0], t[i][1]]).collect(),
                    mc_q: mq.iter().map(|t| [t[i][0], t[i][1]]).collect(),
                })
                .collect())
        };
        if let (true, Some([mp, mq])) = (self.device.is_cpu(), &self.mc_host) {
            // One sample at a time, as `predict` (bit-identical batches); the
            // T passes of the last layers run here on the host: a few
            // thousand multiply-adds, cheaper than the candle ops they replace.
            for i in 0..batch.len() {
                let img = images.as_ref().map(|t| t.narrow(0, i, 1)).transpose()?;
                let pts = points.as_ref().map(|t| t.narrow(0, i, 1)).transpose()?;
                let (out, hp, hq) = self
                    .net
                    .forward_uncertain_hidden(img.as_ref(), pts.as_ref())?;
                let row = |t: &Tensor| -> Result<Vec<f32>, ModelError> {
                    Ok(t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?)
                };
                let (p, q) = (row(&out.position)?, row(&out.orientation)?);
                let s = match &out.log_scale {
                    Some(s) => row(s)?,
                    None => return Err(ModelError::Input("no log-scales".into())),
                };
                let (hp, hq) = (row(&hp)?, row(&hq)?);
                raw.push(RawUncertain {
                    p: [p[0], p[1]],
                    q: [q[0], q[1]],
                    s: [s[0], s[1], s[2]],
                    mc_p: mp.passes(&hp),
                    mc_q: mq.passes(&hq),
                });
            }
        } else if self.device.is_cpu() {
            for i in 0..batch.len() {
                let img = images.as_ref().map(|t| t.narrow(0, i, 1)).transpose()?;
                let pts = points.as_ref().map(|t| t.narrow(0, i, 1)).transpose()?;
                raw.extend(host(
                    &self.net.forward_uncertain(img.as_ref(), pts.as_ref())?,
                )?);
            }
        } else {
            raw = host(
                &self
                    .net
                    .forward_uncertain(images.as_ref(), points.as_ref())?,
            )?;
        }
        raw.iter()
            .enumerate()
            .map(|(i, r)| self.uncertain_of(i, r))
            .collect()
    }

    fn uncertain_of(&self, i: usize, r: &RawUncertain) -> Result<Prediction, ModelError> {
        let finite =
            r.p.iter()
                .chain(&r.q)
                .chain(&r.s)
                .chain(r.mc_p.iter().flatten())
                .chain(r.mc_q.iter().flatten())
                .all(|v| v.is_finite());
        if !finite {
            return Err(non_finite(i));
        }
        let pose = self.pose_of(&r.p, &r.q);
        let st = &self.cfg.pose_stats;
        // Laplace scales b; sigma = sqrt(2) b. The loss's optimum is
        // e^s = k E|d| (k = 2 for the sum reduction, 1 for the mean; see
        // `loss`), so b = e^s / k. Positions: normalised units times the pose
        // std. Heading: b scales r = (|dcos| + |dsin|) / 2, which is
        // |dtheta| (|cos| + |sin|) / 2 to first order.
        let k_red = self.cfg.loss_reduction.per_sample_factor();
        let b = |k: usize| (r.s[k] as f64).clamp(-30.0, 30.0).exp() / k_red;
        let kappa = pose.theta.cos().abs() + pose.theta.sin().abs();
        let sqrt2 = std::f64::consts::SQRT_2;
        let aleatoric_std = [
            sqrt2 * b(0) * st.std[0] as f64,
            sqrt2 * b(1) * st.std[1] as f64,
            sqrt2 * 2.0 * b(2) / kappa,
        ];
        // MC passes in the map frame, headings unwrapped around the pose.
        let t = r.mc_p.len();
        let vals: Vec<[f64; 3]> = (0..t)
            .map(|k| {
                let pk = self.pose_of(&r.mc_p[k], &r.mc_q[k]);
                [pk.x, pk.y, wrap_angle(pk.theta - pose.theta)]
            })
            .collect();
        let mut mean = [0.0; 3];
        for v in &vals {
            for a in 0..3 {
                mean[a] += v[a] / t as f64;
            }
        }
        let mut epistemic_cov = [[0.0; 3]; 3];
        let denom = (t.max(2) - 1) as f64;
        for v in &vals {
            for a in 0..3 {
                for c in 0..3 {
                    epistemic_cov[a][c] += (v[a] - mean[a]) * (v[c] - mean[c]) / denom;
                }
            }
        }
        let mut raw_cov = epistemic_cov;
        for a in 0..3 {
            raw_cov[a][a] += aleatoric_std[a] * aleatoric_std[a];
        }
        let heading_norm = (r.q[0] as f64).hypot(r.q[1] as f64);
        let score = self.score_form.score(&raw_cov, st.std, heading_norm);
        let (covariance, percentile) = match &self.cfg.calibration {
            Some(c) => (
                scale_cov(&raw_cov, c.sigma_scale),
                (c.score_form == self.score_form).then(|| c.percentile_of(score)),
            ),
            None => (raw_cov, None),
        };
        Ok(Prediction {
            pose,
            uncertainty: Some(PoseUncertainty {
                aleatoric_std,
                epistemic_cov,
                raw_cov,
                covariance,
                score,
                heading_norm,
                percentile,
            }),
        })
    }
}

/// A pose and, for a model with the uncertainty head, its uncertainty.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    pub pose: Pose2,
    pub uncertainty: Option<PoseUncertainty>,
}

/// Host copies of one sample's uncertain forward.
struct RawUncertain {
    p: [f32; 2],
    q: [f32; 2],
    s: [f32; 3],
    mc_p: Vec<[f32; 2]>,
    mc_q: Vec<[f32; 2]>,
}

fn non_finite(i: usize) -> ModelError {
    ModelError::Input(format!(
        "sample {i}: the network produced a non-finite pose (non-finite input or weights?)"
    ))
}

/// A deterministic synthetic input for benchmarks and smoke tests: a fixed
/// image pattern and the scan of an 8 m x 5 m room (`k` varies both slightly).
/// Inputs the variant does not use are left empty.
pub fn synthetic_sample(cfg: &ModelConfig, k: usize) -> PreparedSample {
    let s = cfg.preprocess.image_size;
    let inputs = cfg.inputs();
    let image = if inputs.image {
        (0..3 * s * s)
            .map(|i| ((i * 31 + k * 17) % 97) as f32 / 48.0 - 1.0)
            .collect()
    } else {
        Vec::new()
    };
    let n = cfg.preprocess.num_points;
    let points = if inputs.scan {
        (0..n)
            .flat_map(|i| {
                let a = i as f32 / n as f32 * std::f32::consts::TAU + k as f32 * 0.01;
                let (c, si) = (a.cos(), a.sin());
                // distance to the walls of a 8 m x 5 m room, robot off-centre
                let tx = if c > 0.0 { 5.0 / c } else { -3.0 / c };
                let ty = if si > 0.0 { 2.0 / si } else { -3.0 / si };
                let r = tx.abs().min(ty.abs()).min(12.0);
                [r * c, r * si]
            })
            .collect()
    } else {
        Vec::new()
    };
    PreparedSample { image, points }
}
