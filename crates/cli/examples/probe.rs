use candle_core::{Device, DType, Module, Tensor};
use candle_nn::VarBuilder;
use std::time::Instant;
fn t(name: &str, n: usize, mut f: impl FnMut()) { f(); let s = Instant::now(); for _ in 0..n { f(); } println!("{name}: {:.3} ms", s.elapsed().as_secs_f64() * 1e3 / n as f64); }
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let mut cfg = gaussvla_model::GaussVlaConfig::paper();
    cfg.mamba_layers = 1;
    let w = gaussvla_model::init::initial_weights(&cfg, 0, &dev)?;
    let vb = VarBuilder::from_tensors(w.clone(), DType::F32, &dev);
    let bb = gaussvla_model::mamba::MambaBackbone::new(&cfg, vb.pp("backbone"))?;
    let x = gaussvla_model::synthetic::random_normal(&[1, 272, 512], 1, &dev)?;
    t("1 mamba layer", 20, || { bb.forward(&x, None).unwrap(); });
    let lin = gaussvla_model::nn::Linear::new(w["backbone.layers.0.mixer.in_proj.weight"].clone(), None);
    t("in_proj", 20, || { lin.forward(&x).unwrap(); });
    let lo = gaussvla_model::nn::Linear::new(w["backbone.layers.0.mixer.out_proj.weight"].clone(), None);
    let u = gaussvla_model::synthetic::random_normal(&[1, 272, 1024], 1, &dev)?;
    t("out_proj", 20, || { lo.forward(&u).unwrap(); });
    let lx = gaussvla_model::nn::Linear::new(w["backbone.layers.0.mixer.x_proj.weight"].clone(), None);
    t("x_proj", 20, || { lx.forward(&u).unwrap(); });
    let ld = gaussvla_model::nn::Linear::new(w["backbone.layers.0.mixer.dt_proj.weight"].clone(), Some(w["backbone.layers.0.mixer.dt_proj.bias"].clone()));
    let r = gaussvla_model::synthetic::random_normal(&[1, 272, 32], 1, &dev)?;
    t("dt_proj", 20, || { ld.forward(&r).unwrap(); });
    t("silu", 20, || { u.silu().unwrap(); });
    let z = gaussvla_model::synthetic::random_normal(&[1, 272, 2048], 1, &dev)?;
    t("narrow silu", 20, || { z.narrow(2, 1024, 1024).unwrap().silu().unwrap(); });
    t("u*D bcast add", 20, || { (&u + u.broadcast_mul(&w["backbone.layers.0.mixer.D"]).unwrap()).unwrap(); });
    let xz = lin.forward(&x)?;
    let xs = xz.narrow(2, 0, 1024)?;
    let cw = w["backbone.layers.0.mixer.conv1d.weight"].squeeze(1)?;
    t("conv(narrow)", 20, || { gaussvla_model::ops::causal_depthwise_conv1d(&xs, &cw).unwrap(); });
    let uu = gaussvla_model::ops::causal_depthwise_conv1d(&xs, &cw)?.broadcast_add(&w["backbone.layers.0.mixer.conv1d.bias"])?.silu()?;
    let xd = lx.forward(&uu)?;
    t("narrow dt + dt_proj", 20, || { ld.forward(&xd.narrow(2, 0, 32).unwrap()).unwrap(); });
    t("b,c contiguous", 20, || { xd.narrow(2, 32, 16).unwrap().contiguous().unwrap(); xd.narrow(2, 48, 16).unwrap().contiguous().unwrap(); });
    let dt = ld.forward(&xd.narrow(2, 0, 32)?)?;
    let b = xd.narrow(2, 32, 16)?.contiguous()?; let c = xd.narrow(2, 48, 16)?.contiguous()?;
    let a = w["backbone.layers.0.mixer.A_log"].exp()?.neg()?;
    t("scan", 20, || { gaussvla_model::ops::selective_scan(&uu, &dt, &a, &b, &c).unwrap(); });
    let y = gaussvla_model::ops::selective_scan(&uu, &dt, &a, &b, &c)?;
    t("gate", 20, || { (&y * xz.narrow(2, 1024, 1024).unwrap().silu().unwrap()).unwrap(); });
    let g = (&y * xz.narrow(2, 1024, 1024)?.silu()?)?;
    t("out_proj(g)", 20, || { lo.forward(&g).unwrap(); });
    Ok(())
}
#[allow(dead_code)]
fn unused() {}
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
