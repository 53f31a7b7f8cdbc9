//! Synthetic policy inputs of the right shapes (benchmarks, tests, smoke runs): Gaussian patch
//! features, depths in [0.3, 2.0] m, a pinhole camera with a 90° field of view, Gaussian text
//! and (with `proprio_dim` > 0) a Gaussian robot state.

use candle_core::{Device, Result, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use crate::config::GaussVlaConfig;
use crate::policy::PolicyInputs;

/// The pinhole K of a square image of side `size` with focal length `size / 2` (90° fov).
pub fn default_intrinsics(size: usize) -> [[f32; 3]; 3] {
    let s = size as f32;
    [[s / 2.0, 0.0, s / 2.0], [0.0, s / 2.0, s / 2.0], [0.0, 0.0, 1.0]]
}

fn normal(n: usize, rng: &mut StdRng) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

/// Most values the largest synthetic input (`semantic`) may hold: 2^31 f32, 8 GiB.
pub const MAX_SYNTHETIC_VALUES: usize = 1 << 31;

/// Random inputs for `batch` samples, reproducible from `seed`.
pub fn random_inputs(cfg: &GaussVlaConfig, batch: usize, seed: u64, device: &Device) -> Result<PolicyInputs> {
    let mut rng = StdRng::seed_from_u64(seed);
    let (t, m, p) = (cfg.t_obs, cfg.num_cameras, cfg.num_patches());
    let semantic_values = [batch, t, m, p, cfg.d_sem].iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    if semantic_values.is_none_or(|n| n > MAX_SYNTHETIC_VALUES) {
        candle_core::bail!(
            "synthetic inputs of batch {batch}: `semantic` ({batch}, {t}, {m}, {p}, {}) would hold more than \
             2^31 values",
            cfg.d_sem
        );
    }
    let semantic = Tensor::from_vec(
        normal(batch * t * m * p * cfg.d_sem, &mut rng),
        (batch, t, m, p, cfg.d_sem),
        device,
    )?;
    let depth: Vec<f32> = (0..batch * t * m * p).map(|_| rng.random_range(0.3..2.0)).collect();
    let depth = Tensor::from_vec(depth, (batch, t, m, p), device)?;
    let k = default_intrinsics(cfg.image_size);
    let k_flat: Vec<f32> = (0..batch * m).flat_map(|_| k.iter().flatten().copied()).collect();
    let intrinsics = Tensor::from_vec(k_flat, (batch, m, 3, 3), device)?;
    let language = Tensor::from_vec(normal(batch * cfg.d_lang, &mut rng), (batch, cfg.d_lang), device)?;
    let proprio = cfg
        .has_proprio()
        .then(|| {
            Tensor::from_vec(normal(batch * cfg.proprio_dim, &mut rng), (batch, cfg.proprio_dim), device)
        })
        .transpose()?;
    // Camera-to-world poses: a rotation about z by a random angle, then one about x, and a
    // translation within a metre (proper rotations, as a calibrated rig gives).
    let extrinsics = if cfg.needs_extrinsics() {
        let mut poses = Vec::with_capacity(batch * m * 16);
        for _ in 0..batch * m {
            let (a, b): (f32, f32) = (rng.random_range(-3.1..3.1), rng.random_range(-1.5..1.5));
            let (ca, sa, cb, sb) = (a.cos(), a.sin(), b.cos(), b.sin());
            let t: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
            // R = Rz(a)·Rx(b)
            poses.extend([ca, -sa * cb, sa * sb, t[0], sa, ca * cb, -ca * sb, t[1], 0.0, sb, cb, t[2]]);
            poses.extend([0.0, 0.0, 0.0, 1.0]);
        }
        Some(Tensor::from_vec(poses, (batch, m, 4, 4), device)?)
    } else {
        None
    };
    Ok(PolicyInputs { semantic, depth, intrinsics, language, proprio, extrinsics })
}

/// Random N(0, 1) tensor of a shape, reproducible from `seed`.
pub fn random_normal(shape: &[usize], seed: u64, device: &Device) -> Result<Tensor> {
    let mut rng = StdRng::seed_from_u64(seed);
    Tensor::from_vec(normal(shape.iter().product(), &mut rng), shape, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inputs_too_large_to_hold_are_refused_not_allocated() {
        let cfg = GaussVlaConfig::tiny();
        assert!(random_inputs(&cfg, 2, 0, &Device::Cpu).is_ok());
        for batch in [100_000_000, usize::MAX] {
            let e = random_inputs(&cfg, batch, 0, &Device::Cpu).err().unwrap().to_string();
            assert!(
                e.contains(&format!("synthetic inputs of batch {batch}")) && e.contains("more than 2^31"),
                "{e}"
            );
        }
    }
}
