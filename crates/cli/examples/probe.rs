use candle_core::{DType, Device, Module, Tensor};
use std::time::Instant;
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
fn main() -> candle_core::Result<()> {
    if std::env::var_os("INSTALL").is_some() {
        return rayon::ThreadPoolBuilder::new().build().unwrap().install(body);
    }
    body()
}
fn body() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let cfg = gaussvla_model::GaussVlaConfig::paper();
    let w = gaussvla_model::init::initial_weights(&cfg, 0, &dev)?;
    let p = "backbone.layers.0.mixer.";
    let lin = |n: &str, bias: bool| {
        gaussvla_model::nn::Linear::new(
            w[&format!("{p}{n}.weight")].clone(),
            if bias { Some(w[&format!("{p}{n}.bias")].clone()) } else { None },
        )
    };
    let (inp, xp, dtp, outp) =
        (lin("in_proj", false), lin("x_proj", false), lin("dt_proj", true), lin("out_proj", false));
    let normw = w["backbone.layers.0.norm.weight"].clone();
    let cw = w[&format!("{p}conv1d.weight")].squeeze(1)?;
    let cb = w[&format!("{p}conv1d.bias")].clone();
    let alog = w[&format!("{p}A_log")].clone();
    let dsk = w[&format!("{p}D")].clone();
    let x = gaussvla_model::synthetic::random_normal(&[1, 272, 512], 1, &dev)?;
    let mut times = vec![0f64; 12];
    let names = [
        "rms", "in_proj", "narrow", "conv", "x_proj", "dt_proj", "bc", "A", "scan", "out_proj", "resid",
        "total",
    ];
    let n = 50;
    for it in 0..n + 5 {
        let mut t = Instant::now();
        let t0 = t;
        let mut lap = |i: usize, t: &mut Instant| {
            let e = t.elapsed().as_secs_f64();
            if it >= 5 {
                times[i] += e;
            }
            *t = Instant::now();
        };
        let h = gaussvla_model::ops::rms_norm(&x, &normw, 1e-5)?;
        lap(0, &mut t);
        let xz = inp.forward(&h)?;
        lap(1, &mut t);
        let (xx, zz) = (xz.narrow(2, 0, 1024)?, xz.narrow(2, 1024, 1024)?);
        lap(2, &mut t);
        let u = gaussvla_model::ops::causal_depthwise_conv1d(&xx, &cw, &cb)?;
        lap(3, &mut t);
        let xd = xp.forward(&u)?;
        lap(4, &mut t);
        let dt = dtp.forward(&xd.narrow(2, 0, 32)?)?;
        lap(5, &mut t);
        let b = xd.narrow(2, 32, 16)?.contiguous()?;
        let c = xd.narrow(2, 48, 16)?.contiguous()?;
        lap(6, &mut t);
        let a = alog.exp()?.neg()?;
        lap(7, &mut t);
        let y = gaussvla_model::ops::selective_scan(&u, &dt, &zz, &a, &dsk, &b, &c)?;
        lap(8, &mut t);
        let o = outp.forward(&y)?;
        lap(9, &mut t);
        let _r = (&x + o)?;
        lap(10, &mut t);
        if it >= 5 {
            times[11] += t0.elapsed().as_secs_f64();
        }
    }
    for (nm, t) in names.iter().zip(&times) {
        println!("{nm:>10}: {:.3} ms", t * 1e3 / n as f64);
    }
    let y = gaussvla_model::synthetic::random_normal(&[1, 272, 512], 2, &dev)?;
    let s = Instant::now();
    for _ in 0..200 {
        let _ = (&x + &y)?;
    }
    println!("add alone: {:.3} ms", s.elapsed().as_secs_f64() * 1e3 / 200.0);
    let big = gaussvla_model::synthetic::random_normal(&[1, 272, 2048], 2, &dev)?;
    let s = Instant::now();
    for _ in 0..200 {
        let _ = big.narrow(2, 0, 1024)?.contiguous()?;
    }
    println!("narrow contiguous: {:.3} ms", s.elapsed().as_secs_f64() * 1e3 / 200.0);
    let _ = (DType::F32, Tensor::zeros(1, DType::F32, &dev)?);
    Ok(())
}
