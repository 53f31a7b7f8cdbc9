//! `gaussvla info`: parameters per module, sequence length, FLOPs.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write;

use anyhow::Result;
use candle_core::Tensor;
use gaussvla_model::flops::{observation_flops, sampling_flops, standard_decoder_flops, velocity_flops};
use gaussvla_model::init::parameter_specs;
use gaussvla_model::profile::Component;
use gaussvla_model::GaussVlaConfig;

/// The module a parameter belongs to: its first path component (`backbone.layers.3` for layers).
fn module_of(name: &str) -> String {
    let parts: Vec<&str> = name.split('.').collect();
    match parts.as_slice() {
        [top @ ("backbone" | "decoder"), "layers", i, ..] => format!("{top}.layers.{i}"),
        [top, ..] => top.to_string(),
        [] => String::new(),
    }
}

pub fn report(cfg: &GaussVlaConfig, weights: Option<&HashMap<String, Tensor>>) -> Result<String> {
    let counts: Vec<(String, usize)> = match weights {
        Some(w) => w.iter().map(|(n, t)| (n.clone(), t.elem_count())).collect(),
        None => parameter_specs(cfg)?.into_iter().map(|s| (s.name, s.shape.elem_count())).collect(),
    };
    let mut per_module: BTreeMap<String, usize> = BTreeMap::new();
    for (name, n) in &counts {
        *per_module.entry(module_of(name)).or_default() += n;
    }
    let total: usize = counts.iter().map(|(_, n)| n).sum();
    let mut out = String::new();
    writeln!(
        out,
        "configuration: visual_tokens={} dacot={} cot_supervision={} confidence_bias={} proprio_dim={} gst_frame={}",
        cfg.visual_tokens.name(),
        on_off(cfg.dacot.is_on()),
        on_off(cfg.cot_supervision.is_on()),
        on_off(cfg.confidence_bias.is_on()),
        cfg.proprio_dim,
        cfg.gst_frame.name()
    )?;
    let state = if cfg.has_proprio() { " + 1 robot-state" } else { "" };
    writeln!(
        out,
        "sequence length: {} (2{state} + {} visual + {} reasoning + {} action tokens)",
        cfg.seq_len(),
        cfg.num_visual_tokens(),
        cfg.num_reasoning_tokens(),
        cfg.horizon
    )?;
    writeln!(out, "\nparameters per module:")?;
    for (module, n) in &per_module {
        writeln!(out, "  {module:<24} {n:>12}  ({:.2} M)", *n as f64 / 1e6)?;
    }
    writeln!(out, "  {:<24} {total:>12}  ({:.2} M)", "total", total as f64 / 1e6)?;
    let (obs, vel, full) = (observation_flops(cfg), velocity_flops(cfg), sampling_flops(cfg));
    writeln!(out, "\nFLOPs (matrix products and scan; multiply-add = 2):")?;
    writeln!(
        out,
        "  {:<24} {:>14} {:>14} {:>16}",
        "component", "observation", "per velocity", "full sampling"
    )?;
    for c in Component::ALL {
        writeln!(
            out,
            "  {:<24} {:>14} {:>14} {:>16}",
            c.name(),
            gflops(obs.get(c)),
            gflops(vel.get(c)),
            gflops(full.get(c))
        )?;
    }
    writeln!(
        out,
        "  {:<24} {:>14} {:>14} {:>16}",
        "total",
        gflops(obs.total()),
        gflops(vel.total()),
        gflops(full.total())
    )?;
    writeln!(
        out,
        "(the action decoder's cross-attention runs in its query-side form; projecting the memory's keys \
         and values, as a standard implementation does, would cost {} per velocity evaluation)",
        gflops(standard_decoder_flops(cfg))
    )?;
    writeln!(
        out,
        "\none velocity evaluation from scratch (observation + one step): {}",
        gflops(obs.total() + vel.total())
    )?;
    writeln!(
        out,
        "full sampling ({} Euler steps, observation once): {}",
        cfg.euler_steps,
        gflops(full.total())
    )?;
    Ok(out)
}

fn on_off(b: bool) -> &'static str {
    if b {
        "on"
    } else {
        "off"
    }
}

pub fn gflops(f: f64) -> String {
    format!("{:.3} GFLOP", f / 1e9)
}
