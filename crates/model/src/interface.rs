//! The deterministic interfaces of docs/model.md#deterministic-interface: policy inputs read from a safetensors file,
//! validated tensor by tensor, and the outputs of `forward` and `sample` as named tensors.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::config::GaussVlaConfig;
use crate::error::{ModelError, Result};
use crate::flow::target_from_interpolant;
use crate::policy::{GaussVla, PolicyInputs};

/// Reads every tensor of a safetensors file.
pub fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    if !path.is_file() {
        return Err(ModelError::Input(format!("{}: file not found", path.display())));
    }
    candle_core::safetensors::load(path, device)
        .map_err(|e| ModelError::Input(crate::error::unreadable_safetensors(path, e)))
}

/// Reads and checks named input tensors.
pub struct InputReader<'a> {
    file: String,
    tensors: &'a HashMap<String, Tensor>,
}

impl<'a> InputReader<'a> {
    pub fn new(file: &Path, tensors: &'a HashMap<String, Tensor>) -> Self {
        Self { file: file.display().to_string(), tensors }
    }

    fn fail(&self, msg: String) -> ModelError {
        ModelError::Input(format!("{}: {msg}", self.file))
    }

    /// The tensor `name` as f32, with exactly the shape `expected`, and finite.
    pub fn tensor(&self, name: &str, expected: &[usize]) -> Result<Tensor> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| self.fail(format!("missing tensor `{name}` (expected shape {expected:?})")))?;
        if t.dims() != expected {
            return Err(self.fail(format!("tensor `{name}` has shape {:?}, expected {expected:?}", t.dims())));
        }
        self.finite_f32(name, t)
    }

    fn finite_f32(&self, name: &str, t: &Tensor) -> Result<Tensor> {
        if !matches!(t.dtype(), DType::F32 | DType::F16 | DType::BF16 | DType::F64) {
            return Err(
                self.fail(format!("tensor `{name}` has dtype {:?}, expected a float type (f32)", t.dtype()))
            );
        }
        let t = t.to_dtype(DType::F32)?;
        let values = t.flatten_all()?.to_vec1::<f32>()?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(self.fail(format!(
                "tensor `{name}` (shape {:?}) holds a non-finite value ({}) at flat index {i}",
                t.dims(),
                values[i]
            )));
        }
        Ok(t)
    }

    /// The batch size, from the leading dimension of `semantic`.
    pub fn batch(&self, cfg: &GaussVlaConfig) -> Result<usize> {
        let expected = [cfg.t_obs, cfg.num_cameras, cfg.num_patches(), cfg.d_sem];
        let t = self.tensors.get("semantic").ok_or_else(|| {
            self.fail(format!("missing tensor `semantic` (expected shape [B, {}])", dims_list(&expected)))
        })?;
        match t.dims() {
            [b, rest @ ..] if rest == expected && *b >= 1 => Ok(*b),
            other => Err(self.fail(format!(
                "tensor `semantic` has shape {other:?}, expected [B, {}] with B ≥ 1",
                dims_list(&expected)
            ))),
        }
    }

    /// The policy inputs of docs/model.md#inputs. `intrinsics` may be (M, 3, 3) (shared by the batch)
    /// and `language` (d_l) when B = 1 or shared.
    pub fn policy_inputs(&self, cfg: &GaussVlaConfig) -> Result<(PolicyInputs, usize)> {
        let b = self.batch(cfg)?;
        let (t, m, p) = (cfg.t_obs, cfg.num_cameras, cfg.num_patches());
        let semantic = self.tensor("semantic", &[b, t, m, p, cfg.d_sem])?;
        let depth = self.tensor("depth", &[b, t, m, p])?;
        let intrinsics = self.shared_or_batched("intrinsics", b, &[m, 3, 3])?;
        let language = self.shared_or_batched("language", b, &[cfg.d_lang])?;
        let proprio = if cfg.has_proprio() {
            Some(self.tensor("proprio", &[b, cfg.proprio_dim])?)
        } else if self.tensors.contains_key("proprio") {
            return Err(self.fail(
                "tensor `proprio` given, but the model has proprio_dim = 0 (it reads no robot state)".into(),
            ));
        } else {
            None
        };
        let extrinsics = if cfg.needs_extrinsics() {
            let e = self.shared_or_batched("extrinsics", b, &[m, 4, 4])?;
            check_extrinsics(&e).map_err(|m| self.fail(format!("tensor `extrinsics`: {m}")))?;
            Some(e)
        } else if self.tensors.contains_key("extrinsics") {
            return Err(self.fail(
                "tensor `extrinsics` given, but the model does not read camera poses (gst_frame = world with \
                 visual_tokens = gst)"
                    .into(),
            ));
        } else {
            None
        };
        Ok((PolicyInputs { semantic, depth, intrinsics, language, proprio, extrinsics }, b))
    }

    fn shared_or_batched(&self, name: &str, b: usize, item: &[usize]) -> Result<Tensor> {
        let batched: Vec<usize> = std::iter::once(b).chain(item.iter().copied()).collect();
        match self.tensors.get(name) {
            Some(t) if t.dims() == item => {
                let t = self.finite_f32(name, t)?;
                Ok(t.unsqueeze(0)?.broadcast_as(batched)?.contiguous()?)
            }
            Some(t) if t.dims() != batched.as_slice() => Err(self.fail(format!(
                "tensor `{name}` has shape {:?}, expected {batched:?} (or {item:?} shared by the batch)",
                t.dims()
            ))),
            _ => self.tensor(name, &batched),
        }
    }
}

/// Camera-to-world poses (B, M, 4, 4), each checked by [`pose_problem`]. Errors name the batch
/// element and camera.
pub fn check_extrinsics(extrinsics: &Tensor) -> std::result::Result<(), String> {
    let (_, m, _, _) = extrinsics.dims4().map_err(|e| e.to_string())?;
    let values = extrinsics.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(|e| e.to_string())?;
    for (i, pose) in values.chunks(16).enumerate() {
        if let Some(p) = pose_problem(pose) {
            return Err(format!("the pose of batch {} camera {} {p}", i / m, i % m));
        }
    }
    Ok(())
}

/// What is wrong with a camera-to-world pose (16 values, the 4 × 4 matrix row-major, metres),
/// if anything: a non-finite value, a last row other than (0, 0, 0, 1), a rotation that is not
/// proper (RᵀR = I and det R = 1, within 1e-3), or a translation beyond [`MAX_POSE_TRANSLATION_M`]
/// (a pose in millimetres).
pub fn pose_problem(pose: &[f32]) -> Option<String> {
    if pose.len() != 16 {
        return Some(format!("has {} values, expected 16 (a 4 × 4 matrix)", pose.len()));
    }
    let at = |r: usize, c: usize| pose[4 * r + c] as f64;
    if pose.iter().any(|v| !v.is_finite()) {
        return Some("holds a non-finite value".to_string());
    }
    if (0..4).any(|c| (at(3, c) - if c == 3 { 1.0 } else { 0.0 }).abs() > 1e-6) {
        return Some("has a last row other than (0, 0, 0, 1)".to_string());
    }
    let mut worst: f64 = 0.0;
    for a in 0..3 {
        for b in 0..3 {
            let dot: f64 = (0..3).map(|r| at(r, a) * at(r, b)).sum();
            worst = worst.max((dot - if a == b { 1.0 } else { 0.0 }).abs());
        }
    }
    let det = crate::gst::det_3x3(&std::array::from_fn(|k| at(k / 3, k % 3)));
    if worst > 1e-3 || (det - 1.0).abs() > 1e-3 {
        return Some(format!(
            "has a rotation that is not proper (max |RᵀR − I| = {worst:.2e}, det R = {det:.4})"
        ));
    }
    let far = (0..3).map(|r| at(r, 3).abs()).fold(0.0, f64::max);
    (far > MAX_POSE_TRANSLATION_M).then(|| {
        format!("has a translation of {far} m, beyond {MAX_POSE_TRANSLATION_M} m (poses are in metres)")
    })
}

/// Largest camera translation accepted, in metres: a robot's cameras are within metres of its
/// world origin; beyond this a pose is in other units (millimetres) or corrupted.
pub const MAX_POSE_TRANSLATION_M: f64 = 100.0;

fn dims_list(d: &[usize]) -> String {
    d.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(", ")
}

/// `forward`: one velocity evaluation with its losses, as the named outputs of docs/model.md#deterministic-interface.
pub fn run_forward(model: &GaussVla, reader: &InputReader) -> Result<HashMap<String, Tensor>> {
    let cfg = model.config();
    let (inputs, b) = reader.policy_inputs(cfg)?;
    let action_shape = [b, cfg.horizon, cfg.action_dim];
    let tau = reader.tensor("tau", &[b])?;
    let bad_tau = tau.to_vec1::<f32>()?.into_iter().position(|t| !(t > 0.0 && t <= 1.0));
    if let Some(i) = bad_tau {
        return Err(reader.fail(format!("tensor `tau` must lie in (0, 1]; entry {i} does not")));
    }
    let z_tau = reader.tensor("z_tau", &action_shape)?;
    let actions = reader.tensor("actions", &action_shape)?;
    let obs = model.observe(&inputs)?;
    let out = model.velocity(&obs, &z_tau, &tau)?;
    let target = target_from_interpolant(&z_tau, &actions, &tau)?;
    let losses = model.losses(&obs, &out, &target, None)?;

    let mut named = HashMap::new();
    named.insert("velocity".to_string(), out.velocity);
    named.insert("gst.tokens".to_string(), obs.visual_tokens.clone());
    named.insert("loss.fm".to_string(), losses.fm);
    if let Some(g) = &obs.gst {
        named.insert("gst.mu".to_string(), g.mu.clone());
        named.insert("gst.alpha".to_string(), g.alpha.clone());
    }
    if let Some(l) = losses.gst {
        named.insert("loss.gst".to_string(), l);
    }
    if let Some(c) = out.cot_velocity {
        named.insert("cot_velocity".to_string(), c);
    }
    if let Some(r) = out.dacot_tokens {
        named.insert("dacot.tokens".to_string(), r);
    }
    if let Some(l) = losses.cot {
        named.insert("loss.cot".to_string(), l);
    }
    Ok(named)
}

/// `sample`: actions from the Euler sampler, starting at the given `noise`.
pub fn run_sample(model: &GaussVla, reader: &InputReader) -> Result<HashMap<String, Tensor>> {
    let cfg = model.config();
    let (inputs, b) = reader.policy_inputs(cfg)?;
    let noise = reader.tensor("noise", &[b, cfg.horizon, cfg.action_dim])?;
    let actions = model.sample(&inputs, &noise)?;
    Ok(HashMap::from([("actions".to_string(), actions)]))
}
