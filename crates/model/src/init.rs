//! Parameter inventory and seeded random initialisation.
//!
//! The constructors are the single source of truth for names, shapes and initialisation hints:
//! both functions here build the policy through a custom `VarBuilder` backend and record what
//! it asks for.

use std::collections::HashMap;
use std::sync::Mutex;

use candle_core::{DType, Device, Result, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

use crate::config::GaussVlaConfig;
use crate::mamba;
use crate::policy::GaussVla;

/// One parameter of the policy: its checkpoint name and shape.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamSpec {
    pub name: String,
    pub shape: Shape,
}

/// Records names and shapes; hands out zero-stride zeros (no allocation).
struct SpecRecorder {
    specs: Mutex<Vec<ParamSpec>>,
}

impl SimpleBackend for SpecRecorder {
    fn get(&self, s: Shape, name: &str, _h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.specs.lock().expect("spec lock").push(ParamSpec { name: name.to_string(), shape: s.clone() });
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> Result<Tensor> {
        candle_core::bail!("spec recorder: unexpected unchecked lookup of `{name}`")
    }
    fn contains_tensor(&self, _name: &str) -> bool {
        false
    }
}

/// Every parameter of a configuration, in construction order.
pub fn parameter_specs(cfg: &GaussVlaConfig) -> Result<Vec<ParamSpec>> {
    let shared = std::sync::Arc::new(SpecRecorder { specs: Mutex::new(Vec::new()) });
    let vb = VarBuilder::from_backend(Box::new(ArcBackend(shared.clone())), DType::F32, Device::Cpu);
    GaussVla::new(cfg, vb)?;
    let specs = shared.specs.lock().expect("spec lock").clone();
    Ok(specs)
}

/// Seeded initial values following each constructor's hint, with the Mamba conventions.
struct SeededInit {
    cfg: GaussVlaConfig,
    rng: Mutex<StdRng>,
    tensors: Mutex<Vec<(String, Tensor)>>,
}

impl SimpleBackend for SeededInit {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut rng = self.rng.lock().expect("rng lock");
        let n = s.elem_count();
        let values = match mamba::special_init(name, n, &self.cfg, &mut *rng) {
            Some(v) => v,
            None => sample_hint(h, n, &mut rng)?,
        };
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        self.tensors.lock().expect("init lock").push((name.to_string(), t.clone()));
        Ok(t)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> Result<Tensor> {
        candle_core::bail!("init: unexpected unchecked lookup of `{name}`")
    }
    fn contains_tensor(&self, _name: &str) -> bool {
        false
    }
}

fn sample_hint(h: Init, n: usize, rng: &mut StdRng) -> Result<Vec<f32>> {
    Ok(match h {
        Init::Const(v) => vec![v as f32; n],
        Init::Uniform { lo, up } => (0..n).map(|_| rng.random_range(lo..up) as f32).collect(),
        Init::Randn { mean, stdev } => {
            let normal = Normal::new(mean, stdev).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            (0..n).map(|_| normal.sample(rng) as f32).collect()
        }
        other => candle_core::bail!("init: unsupported hint {other:?}"),
    })
}

/// Random initial weights of a configuration, reproducible from `seed`.
pub fn initial_weights(cfg: &GaussVlaConfig, seed: u64, device: &Device) -> Result<HashMap<String, Tensor>> {
    let count = parameter_count(cfg)?;
    if count > MAX_PARAMETERS {
        candle_core::bail!(
            "the configuration has {:.2} G parameters; at most {:.2} G are initialised (check its dimensions)",
            count as f64 / 1e9,
            MAX_PARAMETERS as f64 / 1e9
        );
    }
    seeded_weights(cfg, seed, device, |vb| GaussVla::new(cfg, vb).map(|_| ()))
}

/// The most parameters [`initial_weights`] draws (8 GiB of f32): a guard against a
/// dimension mistyped by orders of magnitude, far above any configuration of the paper.
pub const MAX_PARAMETERS: u64 = 2 << 30;

/// Parameters of a configuration, counted from its shapes without allocating them.
pub fn parameter_count(cfg: &GaussVlaConfig) -> Result<u64> {
    parameter_specs(cfg)?.iter().try_fold(0u64, |total, spec| {
        let n = spec.shape.dims().iter().try_fold(1u64, |acc, &d| acc.checked_mul(d as u64));
        n.and_then(|n| total.checked_add(n)).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "the configuration's parameter `{}` of shape {:?} has more elements than can be counted",
                spec.name,
                spec.shape.dims()
            ))
        })
    })
}

/// Random initial weights of whatever `build` constructs from a `VarBuilder` (modules beside
/// the policy, such as the patch encoder), reproducible from `seed`.
pub fn initial_module_weights(
    seed: u64,
    device: &Device,
    build: impl FnOnce(VarBuilder) -> Result<()>,
) -> Result<HashMap<String, Tensor>> {
    seeded_weights(&GaussVlaConfig::tiny(), seed, device, build)
}

fn seeded_weights(
    cfg: &GaussVlaConfig,
    seed: u64,
    device: &Device,
    build: impl FnOnce(VarBuilder) -> Result<()>,
) -> Result<HashMap<String, Tensor>> {
    let init = std::sync::Arc::new(SeededInit {
        cfg: cfg.clone(),
        rng: Mutex::new(StdRng::seed_from_u64(seed)),
        tensors: Mutex::new(Vec::new()),
    });
    let vb = VarBuilder::from_backend(Box::new(ArcBackend(init.clone())), DType::F32, device.clone());
    build(vb)?;
    let tensors = std::mem::take(&mut *init.tensors.lock().expect("init lock"));
    Ok(tensors.into_iter().collect())
}

/// Lets a backend be shared with the caller, who reads what it recorded.
struct ArcBackend<B: SimpleBackend>(std::sync::Arc<B>);

impl<B: SimpleBackend> SimpleBackend for ArcBackend<B> {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.0.get(s, name, h, dtype, dev)
    }
    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.0.get_unchecked(name, dtype, dev)
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.0.contains_tensor(name)
    }
}

/// A `VarBuilder` over seeded initial weights on the CPU (module tests).
#[cfg(test)]
pub(crate) fn seeded_var_builder(cfg: &GaussVlaConfig, seed: u64) -> Result<VarBuilder<'static>> {
    let weights = initial_weights(cfg, seed, &Device::Cpu)?;
    Ok(VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu))
}
