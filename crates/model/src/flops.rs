//! Analytic FLOP counts (multiply-add = 2 FLOPs) of the matrix products and the scan, per
//! component, for the observation encoding (once) and for one velocity evaluation (per step).

use crate::config::GaussVlaConfig;
use crate::profile::Component;

/// FLOPs per component.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Flops {
    pub per_component: [f64; 6],
}

impl Flops {
    fn add(&mut self, c: Component, v: f64) {
        self.per_component[c as usize] += v;
    }
    pub fn get(&self, c: Component) -> f64 {
        self.per_component[c as usize]
    }
    pub fn total(&self) -> f64 {
        self.per_component.iter().sum()
    }
}

/// Linear layer over `rows`: 2·rows·in·out.
fn lin(rows: usize, i: usize, o: usize) -> f64 {
    2.0 * rows as f64 * i as f64 * o as f64
}

/// Attention scores and mixing for `lq` queries over `lk` keys, width `d` summed over heads.
fn attn(lq: usize, lk: usize, d: usize) -> f64 {
    2.0 * 2.0 * lq as f64 * lk as f64 * d as f64
}

/// The τ-independent work done once per observation (what `GaussVla::observe` computes).
pub fn observation_flops(cfg: &GaussVlaConfig) -> Flops {
    let mut f = Flops::default();
    let (p, imgs, n_vis) = (cfg.num_patches(), cfg.num_images(), cfg.num_visual_tokens());
    let (dp, ng, mult) = (cfg.d_gst, cfg.gst_queries, cfg.ffn_mult);
    if cfg.has_gst() {
        let per_image = lin(p, cfg.d_sem, dp) + lin(p, dp, 7) + lin(p, cfg.d_geo(), dp)
            + 2.0 * lin(p, dp, dp) // keys, values
            + lin(ng, dp, dp) // queries
            + attn(ng, p, dp)
            + lin(ng, dp, dp) // out_proj
            + lin(ng, dp, mult * dp) + lin(ng, mult * dp, dp);
        f.add(Component::Gst, imgs as f64 * per_image);
    } else {
        let extra = usize::from(cfg.visual_tokens == crate::config::VisualTokens::Flat2dDepth);
        f.add(Component::Gst, lin(n_vis, cfg.d_sem + extra, cfg.d_visual()));
    }
    if cfg.dacot.is_on() {
        let (dc, nr) = (cfg.d_cot, cfg.cot_queries);
        f.add(
            Component::DaCot,
            lin(n_vis, cfg.d_visual(), dc) + lin(1, cfg.d_lang, dc)
                + 2.0 * lin(n_vis + 1, dc, dc)
                + 4.0 * lin(nr, dc, dc) + attn(nr, nr, dc) // self-attention of the queries
                + lin(nr, dc, dc), // cross-attention queries
        );
    }
    f.add(Component::Embed, lin(1, cfg.d_lang, cfg.d_model) + lin(n_vis, cfg.d_visual(), cfg.d_model));
    f.add(Component::Mamba, lin(1 + n_vis, cfg.d_model, 2 * cfg.d_inner));
    f
}

/// One velocity evaluation given the cached observation (what `GaussVla::velocity` computes).
pub fn velocity_flops(cfg: &GaussVlaConfig) -> Flops {
    let mut f = Flops::default();
    let (db, di, n, r, k) = (cfg.d_model, cfg.d_inner, cfg.d_state, cfg.dt_rank, cfg.d_conv);
    let (h, len, n_vis, nr) =
        (cfg.horizon, cfg.seq_len(), cfg.num_visual_tokens(), cfg.num_reasoning_tokens());
    let mult = cfg.ffn_mult;
    f.add(Component::Embed, 2.0 * lin(1, db, db) + lin(h, cfg.action_dim, db) + lin(nr, cfg.d_cot, db));
    if cfg.dacot.is_on() {
        let dc = cfg.d_cot;
        f.add(
            Component::DaCot,
            2.0 * lin(1, dc, dc)
                + 2.0 * lin(1, dc, dc)
                + attn(nr, n_vis + 2, dc)
                + lin(nr, dc, dc)
                + lin(nr, dc, mult * dc)
                + lin(nr, mult * dc, dc),
        );
    }
    let per_layer = |rows_in_proj: usize| {
        lin(rows_in_proj, db, 2 * di)
            + 2.0 * (len * di * k) as f64
            + lin(len, di, r + 2 * n)
            + lin(len, r, di)
            + 6.0 * (len * di * n) as f64 // scan: exp-multiply-add per state, readout
            + lin(len, di, db)
    };
    let mut mamba = per_layer(len - (1 + n_vis));
    mamba += (cfg.mamba_layers.saturating_sub(1)) as f64 * per_layer(len);
    f.add(Component::Mamba, mamba);
    // The decoder's cross-attention runs in its query-side form (`forward_absorbed`): q_proj,
    // q·W_k and (p·M)·W_vᵀ on the H queries, scores and mixing over the full memory width per
    // head, out_proj. (Projecting the memory's keys and values instead, as a standard
    // implementation does, costs more: see [`standard_decoder_flops`].)
    let mem = len - h + nr;
    let heads = cfg.decoder_heads;
    let dec_layer = 4.0 * lin(h, db, db)
        + heads as f64 * attn(h, mem, db)
        + lin(h, db, mult * db)
        + lin(h, mult * db, db);
    f.add(Component::Decoder, cfg.decoder_layers as f64 * dec_layer);
    let heads = if cfg.dacot.is_on() { 2.0 } else { 1.0 };
    f.add(Component::Heads, heads * lin(h, db, cfg.action_dim));
    f
}

/// Full sampling: the observation once and `euler_steps` velocity evaluations.
pub fn sampling_flops(cfg: &GaussVlaConfig) -> Flops {
    let (obs, vel) = (observation_flops(cfg), velocity_flops(cfg));
    let mut f = obs;
    for i in 0..6 {
        f.per_component[i] += cfg.euler_steps as f64 * vel.per_component[i];
    }
    f
}

/// The decoder's FLOPs per velocity evaluation as a standard implementation computes them
/// (keys and values projected from every memory row).
pub fn standard_decoder_flops(cfg: &GaussVlaConfig) -> f64 {
    let (db, h, mult) = (cfg.d_model, cfg.horizon, cfg.ffn_mult);
    let mem = cfg.seq_len() - h + cfg.num_reasoning_tokens();
    let layer = 2.0 * lin(h, db, db)
        + 2.0 * lin(mem, db, db)
        + attn(h, mem, db)
        + lin(h, db, mult * db)
        + lin(h, mult * db, db);
    cfg.decoder_layers as f64 * layer
}
