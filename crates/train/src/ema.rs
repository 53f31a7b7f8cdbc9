//! Exponential moving average of the weights: `shadow ← decay·shadow + (1 − decay)·θ` after
//! every optimizer step; the averaged weights are what a run usually evaluates and ships.

use std::collections::HashMap;

use candle_core::{Device, Result, Tensor, Var};
use rayon::prelude::*;

#[derive(Debug, Clone)]
pub struct Ema {
    pub decay: f64,
    shadow: Vec<(String, Vec<f32>, candle_core::Shape)>,
    /// On a GPU the shadow stays there (f32 tensors updated in place of `shadow`, which is then
    /// empty): no copy of the weights to the host per step.
    on_device: Option<Vec<Tensor>>,
}

impl Ema {
    /// Starts from `weights`.
    pub fn new(decay: f64, weights: &HashMap<String, Tensor>) -> Result<Self> {
        if !(0.0..1.0).contains(&decay) {
            candle_core::bail!("EMA decay must lie in [0, 1), got {decay}");
        }
        let mut names: Vec<&String> = weights.keys().collect();
        names.sort();
        if let Some(first) = names.first().map(|n| &weights[*n]) {
            if !first.device().is_cpu() {
                let shadow = names
                    .iter()
                    .map(|n| Ok((n.to_string(), Vec::new(), weights[*n].shape().clone())))
                    .collect::<Result<Vec<_>>>()?;
                let tensors = names
                    .iter()
                    .map(|n| weights[*n].to_dtype(candle_core::DType::F32)?.copy())
                    .collect::<Result<Vec<_>>>()?;
                return Ok(Self { decay, shadow, on_device: Some(tensors) });
            }
        }
        let shadow = names
            .into_iter()
            .map(|n| {
                let t = &weights[n];
                Ok((n.clone(), t.flatten_all()?.to_vec1::<f32>()?, t.shape().clone()))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { decay, shadow, on_device: None })
    }

    /// One update from the current parameters (same names as at creation).
    pub fn update(&mut self, params: &[(String, Var)]) -> Result<()> {
        let (d, e) = (self.decay as f32, (1.0 - self.decay) as f32);
        if let Some(tensors) = &mut self.on_device {
            for (((name, _, _), shadow), (pname, var)) in
                self.shadow.iter().zip(tensors.iter_mut()).zip(params)
            {
                if name != pname {
                    candle_core::bail!("EMA: parameter `{pname}` where `{name}` was expected");
                }
                // shadow ← d·shadow + (1 − d)·θ, on the device
                *shadow = ((&*shadow * d as f64)? + (var.as_tensor() * e as f64)?)?;
            }
            return Ok(());
        }
        for ((name, shadow, _), (pname, var)) in self.shadow.iter_mut().zip(params) {
            if name != pname {
                candle_core::bail!("EMA: parameter `{pname}` where `{name}` was expected");
            }
            let current = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            shadow.par_iter_mut().zip(current.par_iter()).for_each(|(s, c)| *s = d * *s + e * c);
        }
        Ok(())
    }

    /// The averaged weights.
    pub fn weights(&self, device: &Device) -> Result<HashMap<String, Tensor>> {
        if let Some(tensors) = &self.on_device {
            return self
                .shadow
                .iter()
                .zip(tensors)
                .map(|((n, _, _), t)| Ok((n.clone(), t.to_device(device)?)))
                .collect();
        }
        self.shadow.iter().map(|(n, v, s)| Ok((n.clone(), Tensor::from_slice(v, s, device)?))).collect()
    }

    /// Restores the shadow from `ema.NAME` tensors.
    pub fn import(&mut self, state: &HashMap<String, Tensor>, file: &str) -> Result<()> {
        for (i, (name, shadow, shape)) in self.shadow.iter_mut().enumerate() {
            let values = crate::adamw::state_values(state, &format!("ema.{name}"), shape, file)?;
            match &mut self.on_device {
                Some(tensors) => {
                    let device = tensors[i].device().clone();
                    tensors[i] = Tensor::from_vec(values, shape.clone(), &device)?;
                }
                None => *shadow = values,
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_average_follows_its_recurrence() -> Result<()> {
        let dev = Device::Cpu;
        let w = Var::new(&[1f32, 2.0], &dev)?;
        let mut ema = Ema::new(0.9, &HashMap::from([("w".to_string(), w.as_tensor().clone())]))?;
        w.set(&Tensor::new(&[11f32, -8.0], &dev)?)?;
        ema.update(&[("w".to_string(), w.clone())])?;
        let got = ema.weights(&dev)?["w"].to_vec1::<f32>()?;
        assert!((got[0] - 2.0).abs() < 1e-6 && (got[1] - 1.0).abs() < 1e-6, "{got:?}");
        assert!(Ema::new(1.0, &HashMap::new()).is_err());
        Ok(())
    }
}
