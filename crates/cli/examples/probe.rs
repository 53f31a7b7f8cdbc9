use candle_core::{Device, Tensor, Var};
use std::time::Instant;
fn t(name: &str, n: usize, mut f: impl FnMut()) { f(); let s = Instant::now(); for _ in 0..n { f(); } println!("{name}: {:.3} ms", s.elapsed().as_secs_f64() * 1e3 / n as f64); }
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let b = 8;
    let r = |s: &[usize], seed| gaussvla_model::synthetic::random_normal(s, seed, &dev).unwrap();
    let u = r(&[b, 272, 1024], 1);
    let dt = (r(&[b, 272, 1024], 2) - 2.0)?;
    let a = r(&[1024, 16], 3).abs()?.neg()?;
    let bm = r(&[b, 272, 16], 4);
    let cm = r(&[b, 272, 16], 5);
    t("plain", 5, || { gaussvla_model::ops::selective_scan(&u, &dt, &a, &bm, &cm).unwrap(); });
    let vs: Vec<Var> = [&u, &dt, &a, &bm, &cm].iter().map(|x| Var::from_tensor(x).unwrap()).collect();
    t("vars", 5, || { gaussvla_model::ops::selective_scan(&vs[0], &vs[1], &vs[2], &vs[3], &vs[4]).unwrap(); });
    let u2 = Tensor::randn(0f32, 1., (b, 272, 1024), &dev)?;
    t("randn u", 5, || { gaussvla_model::ops::selective_scan(&u2, &dt, &a, &bm, &cm).unwrap(); });
    Ok(())
}
