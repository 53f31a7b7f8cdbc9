//! AdamW with decoupled weight decay (Loshchilov & Hutter), fused into one pass over each
//! parameter, with global gradient-norm clipping.

use std::sync::Mutex;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, Layout, Result, Tensor, Var};
use rayon::prelude::*;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Clip the global gradient L2 norm to this value (`None`: no clipping).
    pub max_grad_norm: Option<f64>,
}

impl Default for AdamWConfig {
    /// The paper's optimiser: weight decay 1e-4; PyTorch's betas and eps; clipping at 1.0.
    fn default() -> Self {
        Self { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 1e-4, max_grad_norm: Some(1.0) }
    }
}

/// A parameter's name and its first and second moments.
pub type NamedMoments = (String, Vec<f32>, Vec<f32>);

/// Optimiser state: first and second moments per parameter, and the step count.
pub struct AdamW {
    pub config: AdamWConfig,
    params: Vec<(String, Var)>,
    moments: Vec<Moments>,
    step: u64,
}

/// The f32 moments (m, v) of one parameter, where the parameter lives.
enum Moments {
    Host(Vec<f32>, Vec<f32>),
    #[cfg(feature = "cuda")]
    Cuda(CudaSlice<f32>, CudaSlice<f32>, candle_core::CudaDevice),
}

#[cfg(feature = "cuda")]
use candle_core::cuda_backend::cudarc::driver::CudaSlice;

impl Moments {
    fn zeros(var: &Var) -> Result<Self> {
        Self::from_host(var, vec![0f32; var.elem_count()], vec![0f32; var.elem_count()])
    }

    fn from_host(var: &Var, m: Vec<f32>, v: Vec<f32>) -> Result<Self> {
        match var.device() {
            #[cfg(feature = "cuda")]
            candle_core::Device::Cuda(dev) => {
                use gaussvla_model::ops::cuda::upload;
                Ok(Self::Cuda(upload(dev, &m)?, upload(dev, &v)?, dev.clone()))
            }
            _ => Ok(Self::Host(m, v)),
        }
    }

    /// (m, v) on the host.
    fn to_host(&self, #[allow(unused)] n: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        match self {
            Self::Host(m, v) => Ok((m.clone(), v.clone())),
            #[cfg(feature = "cuda")]
            Self::Cuda(m, v, dev) => {
                use gaussvla_model::ops::cuda::download;
                Ok((download(dev, m, n)?, download(dev, v, n)?))
            }
        }
    }
}

/// What one optimiser step saw.
#[derive(Debug, Clone, Copy)]
pub struct StepReport {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// The factor the gradients were scaled by (1 when not clipped).
    pub clip_scale: f64,
}

impl AdamW {
    /// Zeroed moments beside each parameter (on its device).
    pub fn new(params: Vec<(String, Var)>, config: AdamWConfig) -> Result<Self> {
        let moments = params.iter().map(|(_, v)| Moments::zeros(v)).collect::<Result<Vec<_>>>()?;
        Ok(Self { config, params, moments, step: 0 })
    }

    pub fn params(&self) -> &[(String, Var)] {
        &self.params
    }

    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The moments (m, v) by parameter name, on the host (for saving optimiser state).
    pub fn moments(&self) -> Result<Vec<NamedMoments>> {
        self.params
            .iter()
            .zip(&self.moments)
            .map(|((name, var), mom)| {
                let (m, v) = mom.to_host(var.elem_count())?;
                Ok((name.clone(), m, v))
            })
            .collect()
    }

    /// The state as named tensors: `step`, and `m.NAME`, `v.NAME` per parameter.
    pub fn export_state(
        &self,
        device: &candle_core::Device,
    ) -> Result<std::collections::HashMap<String, Tensor>> {
        let mut out = std::collections::HashMap::new();
        out.insert("step".to_string(), Tensor::new(&[self.step as f64], device)?);
        for ((name, var), mom) in self.params.iter().zip(&self.moments) {
            let (m, v) = mom.to_host(var.elem_count())?;
            out.insert(format!("m.{name}"), Tensor::from_vec(m, var.shape(), device)?);
            out.insert(format!("v.{name}"), Tensor::from_vec(v, var.shape(), device)?);
        }
        Ok(out)
    }

    /// Restores [`Self::export_state`]; every missing or mis-shaped tensor is an error naming it.
    pub fn import_state(
        &mut self,
        state: &std::collections::HashMap<String, Tensor>,
        file: &str,
    ) -> Result<()> {
        let get = |key: &str, shape: &candle_core::Shape| state_values(state, key, shape, file);
        let step = get("step", &candle_core::Shape::from(1))?[0];
        if !(step >= 0.0 && step.fract() == 0.0) {
            candle_core::bail!("{file}: `step` must be a whole number, got {step}");
        }
        let mut moments = Vec::with_capacity(self.params.len());
        for (name, var) in &self.params {
            let (m, v) = (get(&format!("m.{name}"), var.shape())?, get(&format!("v.{name}"), var.shape())?);
            // A second moment is a running mean of squares: a negative one would make √v̂ NaN.
            if let Some(i) = v.iter().position(|x| *x < 0.0) {
                candle_core::bail!(
                    "{file}: tensor `v.{name}` holds a negative second moment ({}) at flat index {i}",
                    v[i]
                );
            }
            moments.push(Moments::from_host(var, m, v)?);
        }
        self.moments = moments;
        self.step = step as u64;
        Ok(())
    }

    /// Global L2 norm of the gradients present in `grads`.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        if self.params.first().is_some_and(|(_, v)| !v.device().is_cpu()) {
            // On a GPU: one sum on the device and one copy back, not one per parameter.
            let sums = self
                .params
                .iter()
                .filter_map(|(_, var)| grads.get(var.as_tensor()))
                .map(|g| g.to_dtype(candle_core::DType::F32)?.sqr()?.sum_all()?.reshape(1))
                .collect::<Result<Vec<_>>>()?;
            if sums.is_empty() {
                return Ok(0.0);
            }
            let total = Tensor::cat(&sums, 0)?.sum_all()?.to_scalar::<f32>()?;
            return Ok((total as f64).sqrt());
        }
        let mut total = 0f64;
        for (_, var) in &self.params {
            if let Some(g) = grads.get(var.as_tensor()) {
                total += g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            }
        }
        Ok(total.sqrt())
    }

    /// One update at learning rate `lr`. Parameters without a gradient are left unchanged.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<StepReport> {
        let grad_norm = self.grad_norm(grads)?;
        let clip_scale = match self.config.max_grad_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        self.step += 1;
        let c = self.config;
        let update = Update {
            lr: lr as f32,
            beta1: c.beta1 as f32,
            beta2: c.beta2 as f32,
            eps: c.eps as f32,
            decay: (1.0 - lr * c.weight_decay) as f32,
            bias1: (1.0 - c.beta1.powi(self.step as i32)) as f32,
            bias2: (1.0 - c.beta2.powi(self.step as i32)) as f32,
            grad_scale: clip_scale as f32,
        };
        for ((_, var), mom) in self.params.iter().zip(self.moments.iter_mut()) {
            let Some(grad) = grads.get(var.as_tensor()) else { continue };
            let grad = grad.to_dtype(candle_core::DType::F32)?.contiguous()?;
            match mom {
                Moments::Host(m, v) if var.device().is_cpu() => {
                    let op =
                        FusedUpdate { update, moments: Mutex::new((m.as_mut_slice(), v.as_mut_slice())) };
                    var.as_tensor().inplace_op2(&grad, &op)?;
                }
                Moments::Host(m, v) => {
                    // A device without a fused update: through the host.
                    let mut p = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
                    let g = grad.flatten_all()?.to_vec1::<f32>()?;
                    update.apply(&mut p, &g, m, v);
                    var.set(&Tensor::from_vec(p, var.shape(), var.device())?)?;
                }
                #[cfg(feature = "cuda")]
                Moments::Cuda(m, v, _) => {
                    let op = CudaUpdate { update, moments: Mutex::new((m, v)) };
                    var.as_tensor().inplace_op2(&grad, &op)?;
                }
            }
        }
        Ok(StepReport { grad_norm, clip_scale })
    }
}

/// One step's hyper-parameters, as the CPU update below and the CUDA kernel take them.
type Update = gaussvla_model::ops::launch::AdamWStep;

/// The CPU update (the CUDA one is `adamw.cu`'s kernel).
trait Apply {
    fn apply(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]);
}

impl Apply for Update {
    /// θ ← θ·(1 − lr·λ) − lr·m̂/(√v̂ + ε).
    fn apply(&self, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        const CHUNK: usize = 1 << 14;
        p.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK))
            .zip(m.par_chunks_mut(CHUNK))
            .zip(v.par_chunks_mut(CHUNK))
            .for_each(|(((p, g), m), v)| {
                for i in 0..p.len() {
                    let gi = g[i] * self.grad_scale;
                    m[i] = self.beta1 * m[i] + (1.0 - self.beta1) * gi;
                    v[i] = self.beta2 * v[i] + (1.0 - self.beta2) * gi * gi;
                    let m_hat = m[i] / self.bias1;
                    let v_hat = v[i] / self.bias2;
                    p[i] = p[i] * self.decay - self.lr * m_hat / (v_hat.sqrt() + self.eps);
                }
            });
    }
}

struct FusedUpdate<'a> {
    update: Update,
    moments: Mutex<(&'a mut [f32], &'a mut [f32])>,
}

impl InplaceOp2 for FusedUpdate<'_> {
    fn name(&self) -> &'static str {
        "adamw_update"
    }

    fn cpu_fwd(&self, ps: &mut CpuStorage, pl: &Layout, gs: &CpuStorage, gl: &Layout) -> Result<()> {
        let (Some((p0, p1)), Some((g0, g1))) = (pl.contiguous_offsets(), gl.contiguous_offsets()) else {
            candle_core::bail!("adamw: parameters and gradients must be contiguous")
        };
        let (CpuStorage::F32(p), CpuStorage::F32(g)) = (ps, gs) else {
            candle_core::bail!("adamw: parameters must be f32")
        };
        let mut guard = self.moments.lock().expect("moment lock");
        let (m, v) = &mut *guard;
        self.update.apply(&mut p[p0..p1], &g[g0..g1], m, v);
        Ok(())
    }
}

/// The fused update on CUDA (gaussvla_model::ops::cuda::adamw_update, adamw.cu).
#[cfg(feature = "cuda")]
struct CudaUpdate<'a> {
    update: Update,
    moments: Mutex<(&'a mut CudaSlice<f32>, &'a mut CudaSlice<f32>)>,
}

#[cfg(feature = "cuda")]
impl InplaceOp2 for CudaUpdate<'_> {
    fn name(&self) -> &'static str {
        "adamw_update"
    }

    fn cpu_fwd(&self, _: &mut CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<()> {
        candle_core::bail!("adamw: CUDA moments for a CPU parameter")
    }

    fn cuda_fwd(
        &self,
        ps: &mut candle_core::CudaStorage,
        pl: &Layout,
        gs: &candle_core::CudaStorage,
        gl: &Layout,
    ) -> Result<()> {
        let mut guard = self.moments.lock().expect("moment lock");
        let (m, v) = &mut *guard;
        gaussvla_model::ops::cuda::adamw_update((ps, pl), (gs, gl), m, v, self.update)
    }
}

/// The values of `state[key]`, which must exist with `shape` and be finite (as f32); errors
/// name the file and key.
pub(crate) fn state_values(
    state: &std::collections::HashMap<String, Tensor>,
    key: &str,
    shape: &candle_core::Shape,
    file: &str,
) -> Result<Vec<f32>> {
    let t =
        state.get(key).ok_or_else(|| candle_core::Error::Msg(format!("{file}: missing tensor `{key}`")))?;
    if t.shape() != shape {
        candle_core::bail!("{file}: tensor `{key}` has shape {:?}, expected {:?}", t.dims(), shape.dims());
    }
    let values = t.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        candle_core::bail!(
            "{file}: tensor `{key}` holds a non-finite value ({}) at flat index {i}",
            values[i]
        );
    }
    Ok(values)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The fused update matches the textbook formulas, step by step.
    #[test]
    fn matches_reference_adamw() -> Result<()> {
        let dev = Device::Cpu;
        let init = [0.5f32, -1.0, 2.0];
        let var = Var::new(&init, &dev)?;
        let config = AdamWConfig { weight_decay: 0.1, max_grad_norm: None, ..Default::default() };
        let mut opt = AdamW::new(vec![("w".into(), var.clone())], config)?;
        let (mut p, mut m, mut v) = (init.map(|x| x as f64), [0f64; 3], [0f64; 3]);
        for t in 1..=5 {
            let loss = (var.as_tensor().sqr()?.sum_all()? * 0.5)?; // grad = w
            let grads = loss.backward()?;
            opt.step(&grads, 0.01)?;
            for i in 0..3 {
                let g = p[i];
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.999 * v[i] + 0.001 * g * g;
                let mh = m[i] / (1.0 - 0.9f64.powi(t));
                let vh = v[i] / (1.0 - 0.999f64.powi(t));
                p[i] = p[i] * (1.0 - 0.01 * 0.1) - 0.01 * mh / (vh.sqrt() + 1e-8);
            }
        }
        let got = var.as_tensor().to_vec1::<f32>()?;
        for i in 0..3 {
            assert!((got[i] as f64 - p[i]).abs() < 1e-5, "{got:?} vs {p:?}");
        }
        Ok(())
    }

    /// What the GPU would launch for one update (gaussvla_model::ops::launch), in emulation,
    /// against the CPU update: a parameter that starts inside its storage (a view), moments
    /// longer than it (their tails untouched).
    #[test]
    fn cuda_launch_plan_matches_the_cpu_update_in_emulation() -> Result<()> {
        use gaussvla_model::ops::{emulation, launch};
        let n = 70_000;
        let values = |seed: u64, len: usize| -> Result<Vec<f32>> {
            let t = gaussvla_model::synthetic::random_normal(&[len], seed, &Device::Cpu)?;
            t.to_vec1::<f32>()
        };
        let (p, g) = (values(1, n + 9)?, values(2, n)?);
        let m = values(3, n + 4)?;
        let v: Vec<f32> = values(4, n + 4)?.iter().map(|x| x * x).collect();
        let update = Update {
            lr: 1e-2,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            decay: 0.999,
            bias1: 0.19,
            bias2: 0.002,
            grad_scale: 0.7,
        };
        let (mut want_p, mut want_m, mut want_v) = (p[5..5 + n].to_vec(), m.clone(), v.clone());
        update.apply(&mut want_p, &g, &mut want_m[..n], &mut want_v[..n]);
        let layouts = [
            Layout::contiguous_with_offset(n, 5),
            Layout::contiguous(n),
            Layout::contiguous(n + 4),
            Layout::contiguous(n + 4),
        ];
        let storages = [p.clone(), g, m, v];
        let inputs: [launch::Input; 4] =
            std::array::from_fn(|i| launch::Input { layout: &layouts[i], storage_len: storages[i].len() });
        let plan = launch::adamw_update(&inputs, update)?;
        let after = emulation::emulate(&plan, &storages)?.inputs;
        let close = |got: &[f32], want: &[f32], what: &str| {
            let worst = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(got.len() == want.len() && worst <= 1e-5, "{what}: max difference {worst}");
        };
        close(&after[0][5..5 + n], &want_p, "parameter");
        close(&after[0][..5], &p[..5], "the storage before the parameter");
        close(&after[0][5 + n..], &p[5 + n..], "the storage after the parameter");
        close(&after[2], &want_m, "first moment");
        close(&after[3], &want_v, "second moment");
        Ok(())
    }

    #[test]
    fn clips_the_global_norm() -> Result<()> {
        let dev = Device::Cpu;
        let a = Var::new(&[3f32], &dev)?;
        let b = Var::new(&[4f32], &dev)?;
        let config = AdamWConfig { max_grad_norm: Some(1.0), ..Default::default() };
        let mut opt = AdamW::new(vec![("a".into(), a.clone()), ("b".into(), b.clone())], config)?;
        let loss = ((a.as_tensor().sqr()? + b.as_tensor().sqr()?)?.sum_all()? * 0.5)?;
        let report = opt.step(&loss.backward()?, 1e-3)?;
        assert!((report.grad_norm - 5.0).abs() < 1e-6);
        assert!((report.clip_scale - 0.2).abs() < 1e-6);
        Ok(())
    }
}
