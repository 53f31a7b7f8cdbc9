//! Flow matching (paper §3.1 and §3.6, Eqs. 19–25, docs/model.md#flow-matching): τ sampling, interpolation, target
//! velocity, auxiliary-loss warm-up, and the Euler sampler.

use candle_core::{Device, Result, Tensor};
use rand::Rng;

/// Target weights of the auxiliary losses (paper Table 7).
pub const LAMBDA_GST: f64 = 0.05;
pub const LAMBDA_COT: f64 = 0.10;
/// Epochs over which both auxiliary weights ramp linearly from 0.
pub const AUX_WARMUP_EPOCHS: f64 = 5.0;

/// τ = 0.001 + 0.999·Beta(1.5, 1). Beta(a, 1) has CDF x^a, so x = U^{1/a} samples it exactly.
pub fn sample_tau<R: Rng>(batch: usize, rng: &mut R, device: &Device) -> Result<Tensor> {
    let taus: Vec<f32> = (0..batch)
        .map(|_| {
            let u: f64 = rng.random();
            (0.001 + 0.999 * u.powf(1.0 / 1.5)) as f32
        })
        .collect();
    Tensor::from_vec(taus, batch, device)
}

/// Z_τ = (1 − τ)·A + τ·ε, for `actions` and `noise` (B, H, d_a) and `tau` (B).
pub fn interpolate(actions: &Tensor, noise: &Tensor, tau: &Tensor) -> Result<Tensor> {
    let t = tau.reshape((tau.dim(0)?, 1, 1))?;
    actions.broadcast_mul(&(1.0 - &t)?)? + noise.broadcast_mul(&t)?
}

/// U = ε − A.
pub fn target_velocity(actions: &Tensor, noise: &Tensor) -> Result<Tensor> {
    noise - actions
}

/// U recovered from Z_τ and A: ε − A = (Z_τ − A)/τ (the deterministic `forward` interface).
pub fn target_from_interpolant(z_tau: &Tensor, actions: &Tensor, tau: &Tensor) -> Result<Tensor> {
    (z_tau - actions)?.broadcast_div(&tau.reshape((tau.dim(0)?, 1, 1))?)
}

/// (λ_GST, λ_CoT) at a (fractional) epoch: each ramps linearly from 0 to its target over the
/// first [`AUX_WARMUP_EPOCHS`] epochs.
pub fn aux_loss_weights(epoch: f64) -> (f64, f64) {
    let ramp = (epoch / AUX_WARMUP_EPOCHS).clamp(0.0, 1.0);
    (LAMBDA_GST * ramp, LAMBDA_COT * ramp)
}

/// The flow times of the Euler sampler: τ = 1, 1 − 1/n, …, 1/n.
pub fn euler_times(steps: usize) -> Vec<f64> {
    (0..steps).map(|i| 1.0 - i as f64 / steps as f64).collect()
}

/// Integrates dZ/dτ = v from τ = 1 (Z = ε) to τ = 0: `Z ← Z − (1/n)·v(Z, τ)`.
pub fn euler_sample<F>(noise: &Tensor, steps: usize, mut velocity: F) -> Result<Tensor>
where
    F: FnMut(&Tensor, f64) -> Result<Tensor>,
{
    let dt = 1.0 / steps as f64;
    let mut z = noise.clone();
    for tau in euler_times(steps) {
        z = (&z - (velocity(&z, tau)? * dt)?)?;
    }
    Ok(z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn tau_follows_shifted_beta() -> Result<()> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        let taus = sample_tau(200_000, &mut rng, &Device::Cpu)?.to_vec1::<f32>()?;
        assert!(taus.iter().all(|&t| (0.001..=1.0).contains(&t)));
        // Beta(1.5, 1) has mean 0.6 and P(x ≤ 0.5) = 0.5^1.5 ≈ 0.3536.
        let mean = taus.iter().map(|&t| t as f64).sum::<f64>() / taus.len() as f64;
        assert!((mean - (0.001 + 0.999 * 0.6)).abs() < 3e-3, "mean {mean}");
        let below = taus.iter().filter(|&&t| t <= 0.001 + 0.999 * 0.5).count() as f64;
        assert!((below / taus.len() as f64 - 0.5f64.powf(1.5)).abs() < 3e-3);
        Ok(())
    }

    #[test]
    fn interpolation_and_target_agree() -> Result<()> {
        let dev = Device::Cpu;
        let a = Tensor::randn(0f32, 1., (3, 4, 2), &dev)?;
        let e = Tensor::randn(0f32, 1., (3, 4, 2), &dev)?;
        let tau = Tensor::new(&[0.2f32, 0.5, 0.9], &dev)?;
        let z = interpolate(&a, &e, &tau)?;
        let u1 = target_velocity(&a, &e)?;
        let u2 = target_from_interpolant(&z, &a, &tau)?;
        let diff = (u1 - u2)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(diff < 1e-5);
        Ok(())
    }

    #[test]
    fn aux_weights_ramp_over_five_epochs() {
        assert_eq!(aux_loss_weights(0.0), (0.0, 0.0));
        let (g, c) = aux_loss_weights(2.5);
        assert!((g - 0.025).abs() < 1e-12 && (c - 0.05).abs() < 1e-12);
        assert_eq!(aux_loss_weights(5.0), (LAMBDA_GST, LAMBDA_COT));
        assert_eq!(aux_loss_weights(50.0), (LAMBDA_GST, LAMBDA_COT));
    }

    #[test]
    fn euler_integrates_a_constant_velocity_exactly() -> Result<()> {
        // With the exact velocity U = ε − A of a straight path, n steps land on A.
        let dev = Device::Cpu;
        let a = Tensor::randn(0f32, 1., (2, 3, 2), &dev)?;
        let e = Tensor::randn(0f32, 1., (2, 3, 2), &dev)?;
        let u = (&e - &a)?;
        let mut seen = Vec::new();
        let out = euler_sample(&e, 10, |_, tau| {
            seen.push(tau);
            Ok(u.clone())
        })?;
        let diff = (out - a)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(diff < 1e-5);
        assert_eq!(seen.len(), 10);
        assert!((seen[0] - 1.0).abs() < 1e-12 && (seen[9] - 0.1).abs() < 1e-12);
        Ok(())
    }
}
