//! Exponential moving average of the weights: `shadow ← decay·shadow + (1 − decay)·θ` after
//! every optimizer step; the averaged weights are what a run usually evaluates and ships.

use std::collections::HashMap;

use candle_core::{Device, Result, Tensor, Var};
use rayon::prelude::*;

#[derive(Debug, Clone)]
pub struct Ema {
    pub decay: f64,
    shadow: Vec<(String, Vec<f32>, candle_core::Shape)>,
}

impl Ema {
    /// Starts from `weights`.
    pub fn new(decay: f64, weights: &HashMap<String, Tensor>) -> Result<Self> {
        if !(0.0..1.0).contains(&decay) {
            candle_core::bail!("EMA decay must lie in [0, 1), got {decay}");
        }
        let mut names: Vec<&String> = weights.keys().collect();
        names.sort();
        let shadow = names
            .into_iter()
            .map(|n| {
                let t = &weights[n];
                Ok((n.clone(), t.flatten_all()?.to_vec1::<f32>()?, t.shape().clone()))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { decay, shadow })
    }

    /// One update from the current parameters (same names as at creation).
    pub fn update(&mut self, params: &[(String, Var)]) -> Result<()> {
        let (d, e) = (self.decay as f32, (1.0 - self.decay) as f32);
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
        self.shadow.iter().map(|(n, v, s)| Ok((n.clone(), Tensor::from_slice(v, s, device)?))).collect()
    }

    /// Restores the shadow from `ema.NAME` tensors.
    pub fn import(&mut self, state: &HashMap<String, Tensor>, file: &str) -> Result<()> {
        for (name, shadow, shape) in &mut self.shadow {
            *shadow = crate::adamw::state_values(state, &format!("ema.{name}"), shape, file)?;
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
