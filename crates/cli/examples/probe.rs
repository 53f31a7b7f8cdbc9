use candle_core::{DType, Device, Module};
use candle_nn::VarBuilder;
use std::time::Instant;
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
fn t(name: &str, n: usize, mut f: impl FnMut()) {
    f();
    let s = Instant::now();
    for _ in 0..n {
        f();
    }
    println!("{name}: {:.3} ms", s.elapsed().as_secs_f64() * 1e3 / n as f64);
}
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let mut cfg = gaussvla_model::GaussVlaConfig::paper();
    cfg.mamba_layers = 1;
    let w = gaussvla_model::init::initial_weights(&cfg, 0, &dev)?;
    let vb = VarBuilder::from_tensors(w.clone(), DType::F32, &dev);
    let bb = gaussvla_model::mamba::MambaBackbone::new(&cfg, vb.pp("backbone"))?;
    let x = gaussvla_model::synthetic::random_normal(&[1, 272, 512], 1, &dev)?;
    let lin = gaussvla_model::nn::Linear::new(w["backbone.layers.0.mixer.in_proj.weight"].clone(), None);
    let lo = gaussvla_model::nn::Linear::new(w["backbone.layers.0.mixer.out_proj.weight"].clone(), None);
    let u = gaussvla_model::synthetic::random_normal(&[1, 272, 1024], 1, &dev)?;
    for _ in 0..2 {
        t("1 mamba layer", 20, || {
            bb.forward(&x, None).unwrap();
        });
        t("in_proj", 20, || {
            lin.forward(&x).unwrap();
        });
        t("out_proj", 20, || {
            lo.forward(&u).unwrap();
        });
    }
    Ok(())
}
