#!/usr/bin/env python3
"""An independent PyTorch eager implementation ("peer") of the GaussVLA policy.

It computes the same function as the Rust implementation from the same checkpoint (a directory
holding `config.json` and `model.safetensors`; tensor names are the checkpoint's, so
`load_state_dict(strict=True)` applies), and is used to check it (`check_peer.py`) and to
benchmark it against plain PyTorch on the CPU (`peer.py bench`). docs/model-notes.md lists the
conventions both follow where the paper leaves a choice open.

    peer.py sample   --checkpoint DIR --inputs FILE --out FILE [--threads N]
    peer.py forward  --checkpoint DIR --inputs FILE --out FILE [--threads N]
    peer.py bench    [--preset paper|tiny] [--threads N] [--iters 7] [--sample-batch 1,2] [--train-batch 8]
    peer.py selftest [--threads N]

Common options: --chunk N (the selective scan's chunk length, default 8) and
--scan chunked|sequential (sequential: the per-step reference loop, for comparison).
"""

from __future__ import annotations

import time

START = time.perf_counter()  # before importing torch: `sample` reports the import time

import argparse
import json
import math
import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

SWITCHES = ("dacot", "cot_supervision", "confidence_bias")
CHOICES = {"visual_tokens": ("gst", "flat2d", "flat2d_depth"), "gst_frame": ("camera", "world")}


@dataclass
class Config:
    """The model configuration; field names are those of `config.json`, defaults the paper's."""

    t_obs: int = 1
    num_cameras: int = 2
    image_size: int = 224
    patch_size: int = 14
    d_sem: int = 1152
    d_lang: int = 512
    fourier_bands: int = 10
    workspace_radius: float = 0.8
    d_gst: int = 512
    gst_queries: int = 128
    gst_heads: int = 8
    d_cot: int = 512
    cot_queries: int = 4
    cot_heads: int = 8
    d_model: int = 512
    mamba_layers: int = 5
    d_inner: int = 1024
    d_state: int = 16
    d_conv: int = 4
    dt_rank: int = 32
    decoder_layers: int = 2
    decoder_heads: int = 4
    horizon: int = 10
    action_dim: int = 7
    euler_steps: int = 10
    ffn_mult: int = 4
    visual_tokens: str = "gst"
    dacot: str = "on"
    cot_supervision: str = "on"
    confidence_bias: str = "on"
    proprio_dim: int = 0
    gst_frame: str = "camera"

    @classmethod
    def from_dict(cls, raw: dict) -> "Config":
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(raw) - set(known))
        if unknown:
            raise ValueError(f"config: unknown field(s) {', '.join(unknown)}")
        values = {}
        for name, value in raw.items():
            kind = known[name].type
            if name in SWITCHES:
                if isinstance(value, bool):
                    value = "on" if value else "off"
                if value not in ("on", "off"):
                    raise ValueError(f"config: {name} must be \"on\" or \"off\" (or a bool), got {value!r}")
            elif name in CHOICES:
                if value not in CHOICES[name]:
                    raise ValueError(f"config: {name} must be one of {CHOICES[name]}, got {value!r}")
            elif kind == "int":
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise ValueError(f"config: {name} must be a non-negative integer, got {value!r}")
            elif kind == "float":
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError(f"config: {name} must be a number, got {value!r}")
                value = float(value)
            values[name] = value
        cfg = cls(**values)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError("config: image_size must be a multiple of patch_size")
        for dim, heads in (("d_gst", "gst_heads"), ("d_cot", "cot_heads"), ("d_model", "decoder_heads")):
            if getattr(self, dim) % getattr(self, heads):
                raise ValueError(f"config: {dim} must be a multiple of {heads}")
        for name in ("d_cot", "d_model"):
            if getattr(self, name) % 2:
                raise ValueError(f"config: {name} must be even (its sin/cos time embedding has that width)")
        for name in ("t_obs", "num_cameras", "patch_size", "d_sem", "d_gst", "gst_queries", "d_model",
                     "mamba_layers", "d_inner", "d_state", "d_conv", "dt_rank", "horizon", "action_dim",
                     "euler_steps", "ffn_mult"):
            if getattr(self, name) < 1:
                raise ValueError(f"config: {name} must be at least 1")

    def on(self, switch: str) -> bool:
        return getattr(self, switch) == "on"

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    @property
    def patches(self) -> int:
        return self.grid * self.grid

    @property
    def visual_count(self) -> int:
        """Visual tokens in the backbone sequence (T_o·M·N_g for the GST, T_o·M·P for flat2d)."""
        per_image = self.gst_queries if self.visual_tokens == "gst" else self.patches
        return self.t_obs * self.num_cameras * per_image

    @property
    def context_count(self) -> int:
        """The τ-independent tokens after e_τ: language, proprioception, visual tokens."""
        return 1 + (1 if self.proprio_dim > 0 else 0) + self.visual_count

    @property
    def sequence_length(self) -> int:
        return 1 + self.context_count + (self.cot_queries if self.on("dacot") else 0) + self.horizon

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


PRESETS = {
    "paper": {},
    "tiny": dict(image_size=56, d_sem=32, d_lang=16, fourier_bands=4, d_gst=32, gst_queries=8, gst_heads=4,
                 d_cot=32, cot_queries=2, cot_heads=4, d_model=32, mamba_layers=2, d_inner=64, d_state=8,
                 dt_rank=2, horizon=4, action_dim=3),
}

# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------


class FeedForward(nn.Module):
    """`fc2(GELU(fc1(x)))` with the exact (erf) GELU."""

    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__()
        self.fc1 = nn.Linear(d_in, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_out)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class TimeMLP(nn.Module):
    """`fc2(SiLU(fc1(sincos(τ))))`, both layers w → w."""

    def __init__(self, width: int):
        super().__init__()
        self.width = width
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, tau):
        return self.fc2(F.silu(self.fc1(sincos_embedding(tau, self.width))))


def sincos_embedding(tau, width: int):
    """(B) → (B, width): [sin(1000·τ·f_k) ⊕ cos(1000·τ·f_k)], f_k = exp(−ln(10⁴)·k/(w/2)), k < w/2."""
    half = width // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half).to(tau.dtype)
    arg = (1000.0 * tau)[:, None] * freqs[None, :]
    return torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1)


class Attention(nn.Module):
    """Multi-head scaled dot-product attention (logits scaled by 1/√d_head) with separate, biased
    q/k/v/out projections. `project_*`/`attend` are exposed so callers can cache projections
    of inputs that do not change."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def _heads(self, x):  # (..., L, dim) → (..., heads, L, d_head)
        return x.unflatten(-1, (self.heads, -1)).transpose(-3, -2)

    def project_q(self, x):
        return self._heads(self.q_proj(x))

    def project_k(self, x):
        return self._heads(self.k_proj(x))

    def project_v(self, x):
        return self._heads(self.v_proj(x))

    def attend(self, q, k, v, bias=None):
        """Projected (..., heads, L, d_head) inputs; `bias` is added to the scaled logits."""
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        return self.out_proj(out.transpose(-3, -2).flatten(-2))

    def forward(self, query, key, value, bias=None):
        return self.attend(self.project_q(query), self.project_k(key), self.project_v(value), bias)


# ---------------------------------------------------------------------------------------------
# Gaussian Spatial Tokenizer and the flat 2D ablation
# ---------------------------------------------------------------------------------------------


def patch_rays(intrinsics, grid: int, patch_size: int):
    """K⁻¹·u_r for the patch centres u_r = [(j+½)·s, (i+½)·s, 1] (row-major): (B, M, P, 3)."""
    k64 = intrinsics.double()
    det = torch.linalg.det(k64)
    bad = (~torch.isfinite(det)) | (det.abs() < 1e-12)
    if bad.any():
        b, m = bad.nonzero()[0].tolist()
        raise ValueError(f"intrinsics of batch element {b}, camera {m} are singular")
    centres = (torch.arange(grid, dtype=torch.float64) + 0.5) * patch_size
    i, j = torch.meshgrid(centres, centres, indexing="ij")
    u = torch.stack([j.flatten(), i.flatten(), torch.ones(grid * grid, dtype=torch.float64)], dim=-1)
    return (torch.linalg.inv(k64) @ u.T).transpose(-1, -2).to(intrinsics.dtype)


def fourier_features(mu, bands: int):
    """γ(μ): (..., 3) → (..., 6L), band-major, sin before cos, each block 3 wide."""
    freqs = torch.tensor([math.pi * 2.0**k for k in range(bands)], dtype=mu.dtype)
    arg = mu.unsqueeze(-2) * freqs[:, None]  # (..., L, 3)
    return torch.stack([torch.sin(arg), torch.cos(arg)], dim=-2).flatten(-3)


class GaussianSpatialTokenizer(nn.Module):
    """Lifts patch features and depth to 3D Gaussians (μ, η, α), pools each image's P Gaussians
    into N_g tokens with confidence-biased attention, and returns the tokens with μ, α and L_GST."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        d_s, d_p, bands = cfg.d_sem, cfg.d_gst, cfg.fourier_bands
        self.depth_scale = nn.Parameter(torch.ones(1))
        self.depth_shift = nn.Parameter(torch.zeros(1))
        self.param_head = FeedForward(d_s, d_p, 7)
        self.in_proj = nn.Linear(d_s + 6 * bands + 3, d_p)
        self.queries = nn.Parameter(torch.empty(cfg.gst_queries, d_p))
        self.query_norm = nn.LayerNorm(d_p, eps=1e-5)
        self.attn = Attention(d_p, cfg.gst_heads)
        self.norm2 = nn.LayerNorm(d_p, eps=1e-5)
        self.ffn = FeedForward(d_p, cfg.ffn_mult * d_p, d_p)
        self.norm3 = nn.LayerNorm(d_p, eps=1e-5)

    def forward(self, semantic, depth, intrinsics, extrinsics=None):
        """semantic (B, T, M, P, d_s), depth (B, T, M, P), intrinsics (B, M, 3, 3),
        extrinsics (B, M, 4, 4) camera-to-world (only with gst_frame = world)."""
        cfg = self.cfg
        b, t, m, p, _ = semantic.shape
        d = self.depth_scale * depth + self.depth_shift  # d̃
        rays = patch_rays(intrinsics, cfg.grid, cfg.patch_size)  # (B, M, P, 3)
        centre = d.unsqueeze(-1) * rays.unsqueeze(1)  # c_r, (B, T, M, P, 3)
        offset, eta, logit = self.param_head(semantic).split([3, 3, 1], dim=-1)
        logit = logit.squeeze(-1)
        alpha = torch.sigmoid(logit)
        mu = centre + cfg.workspace_radius * torch.tanh(offset)
        mu_features = mu
        if cfg.gst_frame == "world":
            rot, trans = extrinsics[..., :3, :3], extrinsics[..., :3, 3]  # camera m to world
            mu_features = torch.einsum("bmij,btmpj->btmpi", rot, mu) + trans[:, None, :, None, :]
        gaussians = torch.cat([semantic, fourier_features(mu_features, cfg.fourier_bands), eta], dim=-1)
        keys = self.in_proj(gaussians).flatten(0, 2)  # (B·T·M, P, d_p): G̃ of every image
        images = keys.shape[0]
        q = self.attn.project_q(self.query_norm(self.queries))  # shared by all images
        q = q.unsqueeze(0).expand(images, *q.shape)
        bias = None
        if cfg.on("confidence_bias"):
            bias = F.logsigmoid(logit).reshape(images, 1, 1, p)  # log α_r, on every head's logits
        pooled = self.attn.attend(q, self.attn.project_k(keys), self.attn.project_v(keys), bias)
        x = self.norm2(self.queries + pooled)
        z = self.norm3(x + self.ffn(x))
        tokens = z.reshape(b, t * m * cfg.gst_queries, -1)
        loss = (alpha * (mu[..., 2] - d).abs()).sum() / alpha.sum()
        return tokens, mu, alpha, loss


class FlatPatchTokenizer(nn.Module):
    """The 2D ablation: every patch as a token, `proj(f)` (or `proj([f ⊕ d])`) plus a learned
    position per patch shared by all images."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.with_depth = cfg.visual_tokens == "flat2d_depth"
        self.proj = nn.Linear(cfg.d_sem + (1 if self.with_depth else 0), cfg.d_gst)
        self.pos = nn.Parameter(torch.empty(cfg.patches, cfg.d_gst))

    def forward(self, semantic, depth):
        b = semantic.shape[0]
        if self.with_depth:
            semantic = torch.cat([semantic, depth.unsqueeze(-1)], dim=-1)
        return (self.proj(semantic) + self.pos).reshape(b, -1, self.pos.shape[-1])


# ---------------------------------------------------------------------------------------------
# DA-CoT
# ---------------------------------------------------------------------------------------------


@dataclass
class CotContext:
    """The τ-independent part of DA-CoT for one observation."""

    y1: torch.Tensor  # (N_r, d_c): queries after their self-attention block
    q: torch.Tensor  # (heads, N_r, d_head): cross-attention queries of y1
    k: torch.Tensor  # (B, heads, N+1, d_head): keys of [gst_proj(Z) ; lang_proj(l)]
    v: torch.Tensor


class DepthAwareCoT(nn.Module):
    """N_r learned reasoning queries: self-attention, then cross-attention to
    C_τ = [gst_proj(Z) ; lang_proj(l) ; time_mlp(sincos(τ))], then a residual FFN."""

    def __init__(self, cfg: Config):
        super().__init__()
        d_c = cfg.d_cot
        self.gst_proj = nn.Linear(cfg.d_gst, d_c)
        self.lang_proj = nn.Linear(cfg.d_lang, d_c)
        self.time_mlp = TimeMLP(d_c)
        self.queries = nn.Parameter(torch.empty(cfg.cot_queries, d_c))
        self.self_attn = Attention(d_c, cfg.cot_heads)
        self.norm1 = nn.LayerNorm(d_c, eps=1e-5)
        self.cross_attn = Attention(d_c, cfg.cot_heads)
        self.norm2 = nn.LayerNorm(d_c, eps=1e-5)
        self.ffn = FeedForward(d_c, cfg.ffn_mult * d_c, d_c)
        self.norm3 = nn.LayerNorm(d_c, eps=1e-5)

    def prepare(self, visual, language) -> CotContext:
        y0 = self.queries
        y1 = self.norm1(y0 + self.self_attn(y0, y0, y0))
        context = torch.cat([self.gst_proj(visual), self.lang_proj(language).unsqueeze(1)], dim=1)
        attn = self.cross_attn
        return CotContext(y1, attn.project_q(y1), attn.project_k(context), attn.project_v(context))

    def step(self, ctx: CotContext, tau):
        """R_τ (B, N_r, d_c) from the cached context and the flow time τ (B)."""
        attn = self.cross_attn
        time_token = self.time_mlp(tau).unsqueeze(1)  # (B, 1, d_c)
        k = torch.cat([ctx.k, attn.project_k(time_token)], dim=-2)
        v = torch.cat([ctx.v, attn.project_v(time_token)], dim=-2)
        q = ctx.q.unsqueeze(0).expand(tau.shape[0], *ctx.q.shape)
        y2 = self.norm2(ctx.y1 + attn.attend(q, k, v))
        return self.norm3(y2 + self.ffn(y2))

    def forward(self, visual, language, tau):
        return self.step(self.prepare(visual, language), tau)


# ---------------------------------------------------------------------------------------------
# Selective scan (Mamba-1): h_t = exp(dt_t·A)⊙h_{t−1} + dt_t·B_t·x_t, y_t = C_t·h_t
# ---------------------------------------------------------------------------------------------
#
# The chunked scan splits the sequence into chunks of `chunk` steps. Inside a chunk the
# recurrence is solved in parallel over time by log-depth doubling on pairs (log decay, state):
# after round k every position holds the segment sum of dt·A over the last 2^k steps (a
# cumulative sum in log space, formed by adding neighbouring segments, never by differencing
# large prefix sums) and the state those steps contribute; ⌈log₂ chunk⌉ rounds give the prefix
# within the chunk. Only exponentials of non-positive numbers are taken, so nothing overflows
# whatever dt·A is. The state entering a chunk is carried from the previous one sequentially.
# A Mamba-1 decay differs per (channel, state), so the (chunk × chunk) segment-sum matrix of
# Mamba-2's SSD would be d_inner·d_state times larger than the states; the doubling needs only
# chunk-sized tensors. Training differentiates through `ChunkedScan`, whose backward runs the
# same chunked scan in reverse (recomputing each chunk's states from the saved chunk-entry
# states) instead of keeping every intermediate for autograd.

SCAN = {"kind": "chunked", "chunk": 8}


def _doubling(log_decay, h, spare, scratch, reverse=False):
    """The within-chunk prefix (suffix when `reverse`) of the linear recurrence with per-step log
    decay `log_decay`, over dim 1 of (b, l, d, n) tensors, in place on `h`:

    forward: h_t ← Σ_{s≤t} exp(Σ_{s<r≤t} log_decay_r)·h_s;  reverse: h_t ← Σ_{s≥t} exp(Σ_{t≤r<s} log_decay_r)·h_s.

    `spare` and `scratch` are work buffers of the same shape. Returns h and the cumulative sums of
    log_decay (Σ_{r≤t}, or Σ_{r≥t} when reverse), which end up in `log_decay` or in `spare`."""
    n, k = h.shape[1], 1
    while k < n:
        # Round k: log_decay_t is the segment sum over the k steps ending (starting) at t, and h_t
        # the state those steps contribute; adding the neighbouring segment doubles both.
        dst, src = (slice(None, n - k), slice(k, None)) if reverse else (slice(k, None), slice(None, n - k))
        done = slice(n - k, None) if reverse else slice(None, k)
        contribution = torch.exp(log_decay[:, dst], out=scratch[:, dst]).mul_(h[:, src])
        h[:, dst] += contribution
        torch.add(log_decay[:, dst], log_decay[:, src], out=spare[:, dst])
        spare[:, done] = log_decay[:, done]
        log_decay, spare = spare, log_decay
        k *= 2
    return h, log_decay


class _ChunkBuffers:
    """Four (b, chunk, d, n) work buffers, reused for every chunk (views for a shorter last one)."""

    def __init__(self, like, b, chunk, d, n):
        self.buffers = [like.new_empty(b, chunk, d, n) for _ in range(4)]

    def take(self, steps):
        return [t[:, :steps] for t in self.buffers]


def _chunk_states(buffers, dt, x, B, A, entry):
    """The states h_t (b, l, d, n) of one chunk from the state `entry` (b, d, n) entering it; a view
    into `buffers`, valid until they are used again."""
    log_decay, h, spare, scratch = buffers.take(dt.shape[1])
    torch.mul(dt.unsqueeze(-1), A, out=log_decay)  # dt·A
    torch.mul((dt * x).unsqueeze(-1), B.unsqueeze(2), out=h)  # dt·B·x
    h, cumulative = _doubling(log_decay, h, spare, scratch)  # cumulative = Σ dt·A from the chunk start
    return h.add_(torch.exp(cumulative, out=scratch).mul_(entry.unsqueeze(1)))


def chunked_scan(x, dt, A, B, C, chunk, keep_entry_states=False):
    """y_t = C_t·h_t for x, dt (b, L, d), A (d, n), B, C (b, L, n); no autograd inside.
    Returns y and, when asked, the state entering every chunk (for the backward pass)."""
    b, length, d = x.shape
    n = A.shape[1]
    buffers = _ChunkBuffers(x, b, min(chunk, length), d, n)
    state = x.new_zeros(b, d, n)
    y = x.new_empty(b, length, d)
    entries = []
    for start in range(0, length, chunk):
        span = slice(start, start + chunk)
        h = _chunk_states(buffers, dt[:, span], x[:, span], B[:, span], A, state)
        if keep_entry_states:
            entries.append(state)
        state = h[:, -1].clone()
        y[:, span] = (h @ C[:, span].unsqueeze(-1)).squeeze(-1)
    return (y, entries) if keep_entry_states else y


class ChunkedScan(torch.autograd.Function):
    """`chunked_scan` with a backward pass that is itself a chunked scan, run from the end."""

    @staticmethod
    def forward(ctx, x, dt, A, B, C, chunk):
        y, entries = chunked_scan(x, dt, A, B, C, chunk, keep_entry_states=True)
        ctx.chunk = chunk
        ctx.save_for_backward(x, dt, A, B, C, torch.stack(entries, 1))
        return y

    @staticmethod
    def backward(ctx, dy):
        x, dt, A, B, C, entries = ctx.saved_tensors
        chunk, (b, length, d), n = ctx.chunk, x.shape, A.shape[1]
        dx, ddt = torch.empty_like(x), torch.empty_like(dt)
        dB, dC, dA = torch.empty_like(B), torch.empty_like(C), torch.zeros_like(A)
        forward_buffers = _ChunkBuffers(x, b, min(chunk, length), d, n)
        reverse_buffers = _ChunkBuffers(x, b, min(chunk, length), d, n)
        carry = None  # exp(dt_{t+1}·A)⊙g_{t+1} for the first step t+1 of the following chunk
        starts = list(range(0, length, chunk))
        for index in reversed(range(len(starts))):
            span = slice(starts[index], starts[index] + chunk)
            dt_c, x_c, B_c, C_c, dy_c = dt[:, span], x[:, span], B[:, span], C[:, span], dy[:, span]
            entry = entries[:, index]
            h = _chunk_states(forward_buffers, dt_c, x_c, B_c, A, entry)  # recomputed
            # g_t = ∂L/∂h_t = dy_t·C_t + exp(dt_{t+1}·A)⊙g_{t+1}: the same recurrence, reversed.
            next_log_decay, g, spare, scratch = reverse_buffers.take(dt_c.shape[1])
            torch.mul(dy_c.unsqueeze(-1), C_c.unsqueeze(2), out=g)
            torch.mul(dt_c[:, 1:].unsqueeze(-1), A, out=next_log_decay[:, :-1])
            next_log_decay[:, -1] = 0
            g, to_end = _doubling(next_log_decay, g, spare, scratch, reverse=True)
            if carry is not None:
                g += torch.exp(to_end).mul_(carry.unsqueeze(1))
            decay = torch.exp(dt_c.unsqueeze(-1) * A)  # exp(dt_t·A)
            carry = decay[:, 0] * g[:, 0]
            dC[:, span] = (dy_c.unsqueeze(-2) @ h).squeeze(-2)  # Σ_d dy·h
            g_b = (g @ B_c.unsqueeze(-1)).squeeze(-1)  # Σ_n g·B
            dtx = dt_c * x_c
            dB[:, span] = (dtx.unsqueeze(-2) @ g).squeeze(-2)  # Σ_d g·dt·x
            dx[:, span] = dt_c * g_b
            # ∂L/∂(dt·A)_t = g_t ⊙ exp(dt_t·A) ⊙ h_{t−1}
            q = decay.mul_(g)
            q[:, 1:] *= h[:, :-1]
            q[:, 0] *= entry
            ddt[:, span] = x_c * g_b + (q * A).sum(-1)
            dA += torch.einsum("bldn,bld->dn", q, dt_c)
        return dx, ddt, dA, dB, dC, None


def sequential_scan(x, dt, A, B, C):
    """The per-step reference loop (differentiable by autograd)."""
    h = x.new_zeros(x.shape[0], x.shape[2], A.shape[1])
    ys = []
    for t in range(x.shape[1]):
        h = torch.exp(dt[:, t].unsqueeze(-1) * A) * h + (dt[:, t] * x[:, t]).unsqueeze(-1) * B[:, t].unsqueeze(1)
        ys.append((h @ C[:, t].unsqueeze(-1)).squeeze(-1))
    return torch.stack(ys, dim=1)


def selective_scan(x, dt, A, B, C):
    if SCAN["kind"] == "sequential":
        return sequential_scan(x, dt, A, B, C)
    if torch.is_grad_enabled() and any(t.requires_grad for t in (x, dt, A, B, C)):
        return ChunkedScan.apply(x, dt, A, B, C, SCAN["chunk"])
    return chunked_scan(x, dt, A, B, C, SCAN["chunk"])


# ---------------------------------------------------------------------------------------------
# Mamba backbone
# ---------------------------------------------------------------------------------------------


class MambaMixer(nn.Module):
    """The Mamba-1 block of `mamba_ssm`: in_proj → (x, z); causal depthwise conv, SiLU →
    x_proj → (dt, B, C); dt = softplus(dt_proj(dt)); selective scan with A = −exp(A_log);
    + D⊙x; ·SiLU(z); out_proj."""

    def __init__(self, cfg: Config):
        super().__init__()
        d_inner, self.dt_rank, self.d_state = cfg.d_inner, cfg.dt_rank, cfg.d_state
        self.in_proj = nn.Linear(cfg.d_model, 2 * d_inner, bias=False)
        self.conv1d = nn.Conv1d(d_inner, d_inner, cfg.d_conv, groups=d_inner, padding=cfg.d_conv - 1)
        self.x_proj = nn.Linear(d_inner, cfg.dt_rank + 2 * cfg.d_state, bias=False)
        self.dt_proj = nn.Linear(cfg.dt_rank, d_inner)
        self.A_log = nn.Parameter(torch.empty(d_inner, cfg.d_state))
        self.D = nn.Parameter(torch.empty(d_inner))
        self.out_proj = nn.Linear(d_inner, cfg.d_model, bias=False)

    def forward_projected(self, xz):
        """From `in_proj`'s output (b, L, 2·d_inner)."""
        length = xz.shape[1]
        x, z = xz.chunk(2, dim=-1)
        x = F.silu(self.conv1d(x.transpose(1, 2))[..., :length]).transpose(1, 2)
        dt, B, C = self.x_proj(x).split([self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = F.softplus(self.dt_proj(dt))
        y = selective_scan(x, dt, -torch.exp(self.A_log), B, C) + self.D * x
        return self.out_proj(y * F.silu(z))

    def forward(self, hidden):
        return self.forward_projected(self.in_proj(hidden))


class MambaLayer(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.norm = nn.RMSNorm(cfg.d_model, eps=1e-5)
        self.mixer = MambaMixer(cfg)

    def project(self, x):
        return self.mixer.in_proj(self.norm(x))

    def forward(self, x, projected=None):
        return x + self.mixer.forward_projected(self.project(x) if projected is None else projected)


class MambaBackbone(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.layers = nn.ModuleList(MambaLayer(cfg) for _ in range(cfg.mamba_layers))
        self.norm_f = nn.RMSNorm(cfg.d_model, eps=1e-5)

    def forward(self, x, first_layer_rows=None):
        """`first_layer_rows` = (start, in_proj(RMSNorm(rows))) of τ-independent rows of `x`, computed
        once per observation; the first layer then projects only the other rows."""
        for i, layer in enumerate(self.layers):
            projected = None
            if i == 0 and first_layer_rows is not None:
                start, rows = first_layer_rows
                end = start + rows.shape[1]
                projected = torch.cat([layer.project(x[:, :start]), rows, layer.project(x[:, end:])], dim=1)
            x = layer(x, projected)
        return self.norm_f(x)


# ---------------------------------------------------------------------------------------------
# Token embedding, decoder, policy
# ---------------------------------------------------------------------------------------------


class TokenEmbedding(nn.Module):
    """Maps every input to d_b: S = [e_τ ; e_lang ; (e_prop) ; Z_obs ; R̄ ; Z_act] + pos."""

    def __init__(self, cfg: Config):
        super().__init__()
        d_b = cfg.d_model
        self.time_mlp = TimeMLP(d_b)
        self.lang_proj = nn.Linear(cfg.d_lang, d_b)
        if cfg.proprio_dim > 0:
            self.proprio_proj = nn.Linear(cfg.proprio_dim, d_b)
        self.obs_proj = nn.Linear(cfg.d_gst, d_b)
        if cfg.on("dacot"):
            self.cot_proj = nn.Linear(cfg.d_cot, d_b)
        self.action_proj = nn.Linear(cfg.action_dim, d_b)
        self.pos = nn.Parameter(torch.empty(cfg.sequence_length, d_b))

    def context_tokens(self, language, visual, proprio=None):
        """[e_lang ; (e_prop) ; Z_obs] with their positions: the τ-independent rows 1.. of S."""
        parts = [self.lang_proj(language).unsqueeze(1)]
        if proprio is not None:
            parts.append(self.proprio_proj(proprio).unsqueeze(1))
        parts.append(self.obs_proj(visual))
        tokens = torch.cat(parts, dim=1)
        return tokens + self.pos[1 : 1 + tokens.shape[1]]

    def sequence(self, e_tau, context, reasoning, z_tau):
        n = 1 + context.shape[1]
        tail = [reasoning] if reasoning is not None else []
        tail = torch.cat(tail + [self.action_proj(z_tau)], dim=1) + self.pos[n:]
        return torch.cat([(e_tau + self.pos[0]).unsqueeze(1), context, tail], dim=1)


class DecoderLayer(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        d_b = cfg.d_model
        self.cross_attn = Attention(d_b, cfg.decoder_heads)
        self.norm1 = nn.LayerNorm(d_b, eps=1e-5)
        self.ffn = FeedForward(d_b, cfg.ffn_mult * d_b, d_b)
        self.norm2 = nn.LayerNorm(d_b, eps=1e-5)

    def forward(self, x, memory):
        x = self.norm1(x + self.cross_attn(x, memory, memory))
        return self.norm2(x + self.ffn(x))


class ActionDecoder(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.decoder_layers))

    def forward(self, x, memory):
        for layer in self.layers:
            x = layer(x, memory)
        return x


@dataclass
class Observation:
    """Everything that depends only on the observation, computed once per observation."""

    visual: torch.Tensor  # (B, N, d_z)
    mu: torch.Tensor | None
    alpha: torch.Tensor | None
    gst_loss: torch.Tensor | None
    cot: CotContext | None
    context: torch.Tensor  # embedded rows 1.. of the sequence, with positions
    first_layer_rows: tuple  # (1, in_proj(RMSNorm(context))) of the first Mamba layer


class GaussVLA(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        if cfg.visual_tokens == "gst":
            self.gst = GaussianSpatialTokenizer(cfg)
        else:
            self.flat = FlatPatchTokenizer(cfg)
        if cfg.on("dacot"):
            self.dacot = DepthAwareCoT(cfg)
        self.embed = TokenEmbedding(cfg)
        self.backbone = MambaBackbone(cfg)
        self.decoder = ActionDecoder(cfg)
        self.velocity_head = nn.Linear(cfg.d_model, cfg.action_dim)
        if cfg.on("dacot"):
            self.cot_head = nn.Linear(cfg.d_model, cfg.action_dim)

    def observe(self, inputs: dict) -> Observation:
        cfg = self.cfg
        mu = alpha = gst_loss = cot = None
        if cfg.visual_tokens == "gst":
            visual, mu, alpha, gst_loss = self.gst(
                inputs["semantic"], inputs["depth"], inputs["intrinsics"], inputs.get("extrinsics"))
        else:
            visual = self.flat(inputs["semantic"], inputs["depth"])
        if cfg.on("dacot"):
            cot = self.dacot.prepare(visual, inputs["language"])
        context = self.embed.context_tokens(inputs["language"], visual, inputs.get("proprio"))
        rows = (1, self.backbone.layers[0].project(context))
        return Observation(visual, mu, alpha, gst_loss, cot, context, rows)

    def velocity(self, obs: Observation, z_tau, tau):
        """v(Z_τ, τ) (B, H, d_a), Û_CoT (or None) and R_τ (or None)."""
        horizon = self.cfg.horizon
        e_tau = self.embed.time_mlp(tau)  # (B, d_b)
        cot_tokens = reasoning = None
        if obs.cot is not None:
            cot_tokens = self.dacot.step(obs.cot, tau)
            reasoning = self.embed.cot_proj(cot_tokens)  # R̄
        states = self.backbone(self.embed.sequence(e_tau, obs.context, reasoning, z_tau), obs.first_layer_rows)
        y_act, y_ctx = states[:, -horizon:], states[:, :-horizon]
        memory = y_ctx if reasoning is None else torch.cat([y_ctx, reasoning], dim=1)
        decoded = self.decoder(y_act + e_tau.unsqueeze(1), memory)
        velocity = self.velocity_head(decoded)
        cot_velocity = None
        if reasoning is not None:
            cot_velocity = self.cot_head(decoded + reasoning.mean(dim=1, keepdim=True))
        return velocity, cot_velocity, cot_tokens

    def forward(self, inputs: dict, z_tau, tau):
        obs = self.observe(inputs)
        return (obs, *self.velocity(obs, z_tau, tau))

    def sample(self, inputs: dict, noise):
        """Euler steps from Z = ε at τ = 1 to τ = 0; the observation is processed once."""
        obs = self.observe(inputs)
        steps = self.cfg.euler_steps
        z = noise
        for i in range(steps):
            tau = torch.full((z.shape[0],), 1.0 - i / steps, dtype=z.dtype)
            v, _, _ = self.velocity(obs, z, tau)
            z = z - v * (1.0 / steps)
        return z


def training_loss(model: GaussVLA, inputs, actions, noise, tau, lambda_gst=0.05, lambda_cot=0.10):
    """L = L_FM + λ_GST·L_GST + λ_CoT·L_CoT with Z_τ = (1−τ)A + τε and target U = ε − A."""
    t = tau[:, None, None]
    z_tau = (1 - t) * actions + t * noise
    target = noise - actions
    obs, v, cot_v, _ = model(inputs, z_tau, tau)
    loss = F.mse_loss(v, target)
    if obs.gst_loss is not None:
        loss = loss + lambda_gst * obs.gst_loss
    if cot_v is not None and model.cfg.on("cot_supervision"):
        loss = loss + lambda_cot * F.mse_loss(cot_v, target)
    return loss


def sample_tau(batch, generator=None):
    """τ = 0.001 + 0.999·Beta(1.5, 1), by inverting Beta(a, 1)'s CDF x^a."""
    return 0.001 + 0.999 * torch.rand(batch, generator=generator) ** (1 / 1.5)


@torch.no_grad()
def init_weights(model: GaussVLA, generator=None):
    """Random weights with the conventions of `gaussvla init` (PyTorch defaults for Linear and
    Conv1d, N(0, 0.02²) learned embeddings, the Mamba initialisation of `mamba_ssm`)."""
    cfg = model.cfg
    for module in model.modules():
        if isinstance(module, (nn.Linear, nn.Conv1d)):
            fan_in = module.weight[0].numel()
            bound = 1 / math.sqrt(fan_in)
            module.weight.uniform_(-bound, bound, generator=generator)
            if module.bias is not None:
                module.bias.uniform_(-bound, bound, generator=generator)
        elif isinstance(module, (nn.LayerNorm, nn.RMSNorm)):
            module.weight.fill_(1)
            if getattr(module, "bias", None) is not None:
                module.bias.zero_()
    for name, p in model.named_parameters():
        if name.endswith(("queries", "embed.pos", "flat.pos")):
            p.normal_(0, 0.02, generator=generator)
    if cfg.visual_tokens == "gst":
        model.gst.depth_scale.fill_(1)
        model.gst.depth_shift.zero_()
    for layer in model.backbone.layers:
        m = layer.mixer
        m.A_log.copy_(torch.log(torch.arange(1, cfg.d_state + 1, dtype=torch.float32)).expand_as(m.A_log))
        m.D.fill_(1)
        m.dt_proj.weight.uniform_(-cfg.dt_rank**-0.5, cfg.dt_rank**-0.5, generator=generator)
        lo, hi = math.log(1e-3), math.log(1e-1)
        dt = torch.exp(lo + torch.rand(cfg.d_inner, generator=generator) * (hi - lo)).clamp(min=1e-4)
        m.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # softplus⁻¹(dt)
        bound = 1 / math.sqrt(cfg.d_inner) / math.sqrt(cfg.mamba_layers)
        m.out_proj.weight.uniform_(-bound, bound, generator=generator)
    return model


# ---------------------------------------------------------------------------------------------
# Checkpoints and input files
# ---------------------------------------------------------------------------------------------


def load_checkpoint(directory: str) -> GaussVLA:
    from safetensors.torch import load_file

    with open(os.path.join(directory, "config.json")) as f:
        cfg = Config.from_dict(json.load(f))
    state = {k: v.float() for k, v in load_file(os.path.join(directory, "model.safetensors")).items()}
    with _skip_init():  # no time spent initialising weights that are replaced anyway
        model = GaussVLA(cfg)
    model.load_state_dict(state, strict=True, assign=True)
    return model.eval()


@contextmanager
def _skip_init():
    """Makes the `torch.nn.init` functions that module constructors call no-ops (as Hugging Face's
    `no_init_weights` does); the parameters are left uninitialised until loaded."""
    names = ("kaiming_uniform_", "uniform_", "normal_", "ones_", "zeros_")
    saved = {name: getattr(nn.init, name) for name in names}
    try:
        for name in names:
            setattr(nn.init, name, lambda tensor, *args, **kwargs: tensor)
        yield
    finally:
        for name, fn in saved.items():
            setattr(nn.init, name, fn)


def read_inputs(path: str, cfg: Config, need: tuple) -> dict:
    from safetensors.torch import load_file

    raw = load_file(path)
    inputs = {}
    for name, value in raw.items():
        if not value.is_floating_point():
            raise ValueError(f"inputs: {name} must be a float tensor, got {value.dtype}")
        value = value.float()
        if not torch.isfinite(value).all():
            raise ValueError(f"inputs: {name} has non-finite values")
        inputs[name] = value
    required = ["semantic", "depth", "intrinsics", "language", *need]
    if cfg.proprio_dim > 0:
        required.append("proprio")
    if cfg.visual_tokens == "gst" and cfg.gst_frame == "world":
        required.append("extrinsics")
    missing = [n for n in required if n not in inputs]
    if missing:
        raise ValueError(f"inputs: missing {', '.join(missing)}")
    unread = [n for n in ("proprio", "extrinsics") if n in inputs and n not in required]
    if unread:
        raise ValueError(f"inputs: {', '.join(unread)} given, but this configuration does not read them")
    b = inputs["semantic"].shape[0]
    t, m, p = cfg.t_obs, cfg.num_cameras, cfg.patches
    if inputs["intrinsics"].dim() == 3:
        inputs["intrinsics"] = inputs["intrinsics"].expand(b, -1, -1, -1)
    if inputs["language"].dim() == 1:
        inputs["language"] = inputs["language"].expand(b, -1)
    if "extrinsics" in inputs and inputs["extrinsics"].dim() == 3:
        inputs["extrinsics"] = inputs["extrinsics"].expand(b, -1, -1, -1)
    shapes = {"semantic": (b, t, m, p, cfg.d_sem), "depth": (b, t, m, p), "intrinsics": (b, m, 3, 3),
              "language": (b, cfg.d_lang), "proprio": (b, cfg.proprio_dim), "extrinsics": (b, m, 4, 4),
              "tau": (b,), "z_tau": (b, cfg.horizon, cfg.action_dim), "actions": (b, cfg.horizon, cfg.action_dim),
              "noise": (b, cfg.horizon, cfg.action_dim)}
    for name in required:
        if tuple(inputs[name].shape) != shapes[name]:
            raise ValueError(f"inputs: {name} has shape {tuple(inputs[name].shape)}, expected {shapes[name]}")
    if "tau" in need and not ((inputs["tau"] > 0) & (inputs["tau"] <= 1)).all():
        raise ValueError("inputs: tau must lie in (0, 1]")
    return inputs


def write_outputs(path: str, tensors: dict) -> None:
    from safetensors.torch import save_file

    tmp = path + ".tmp"
    save_file({k: v.detach().contiguous() for k, v in tensors.items()}, tmp)
    os.replace(tmp, path)


def random_inputs(cfg: Config, batch: int, generator=None) -> dict:
    t, m, p, half = cfg.t_obs, cfg.num_cameras, cfg.patches, cfg.image_size / 2
    k = torch.tensor([[half, 0, half], [0, half, half], [0, 0, 1]], dtype=torch.float32)
    inputs = {
        "semantic": torch.randn(batch, t, m, p, cfg.d_sem, generator=generator),
        "depth": 0.3 + 1.7 * torch.rand(batch, t, m, p, generator=generator),
        "intrinsics": k.expand(batch, m, 3, 3).clone(),
        "language": torch.randn(batch, cfg.d_lang, generator=generator),
    }
    if cfg.proprio_dim > 0:
        inputs["proprio"] = torch.randn(batch, cfg.proprio_dim, generator=generator)
    if cfg.gst_frame == "world":
        inputs["extrinsics"] = torch.eye(4).expand(batch, m, 4, 4).clone()
    return inputs


# ---------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def cmd_sample(args) -> None:
    t0 = time.perf_counter()
    model = load_checkpoint(args.checkpoint)
    inputs = read_inputs(args.inputs, model.cfg, ("noise",))
    t1 = time.perf_counter()
    with torch.inference_mode():
        actions = model.sample(inputs, inputs["noise"])
    t2 = time.perf_counter()
    write_outputs(args.out, {"actions": actions})
    log(f"peer: import {1e3 * (t0 - START):.0f} ms, load {1e3 * (t1 - t0):.0f} ms, "
        f"sample {1e3 * (t2 - t1):.1f} ms (batch {actions.shape[0]}, {model.cfg.euler_steps} Euler steps, "
        f"{torch.get_num_threads()} threads)")


def cmd_forward(args) -> None:
    model = load_checkpoint(args.checkpoint)
    cfg = model.cfg
    inputs = read_inputs(args.inputs, cfg, ("tau", "z_tau", "actions"))
    tau, z_tau = inputs["tau"], inputs["z_tau"]
    target = (z_tau - inputs["actions"]) / tau[:, None, None]
    with torch.inference_mode():
        obs, v, cot_v, cot_tokens = model(inputs, z_tau, tau)
        out = {"velocity": v, "gst.tokens": obs.visual, "loss.fm": F.mse_loss(v, target)}
        if obs.mu is not None:
            out.update({"gst.mu": obs.mu, "gst.alpha": obs.alpha, "loss.gst": obs.gst_loss})
        if cot_v is not None:
            out.update({"cot_velocity": cot_v, "dacot.tokens": cot_tokens, "loss.cot": F.mse_loss(cot_v, target)})
    write_outputs(args.out, out)
    log(f"peer: wrote {args.out}: " + ", ".join(f"{k} {list(v.shape)}" for k, v in sorted(out.items())))


def blas_info() -> list:
    """The BLAS/threading lines of `torch.__config__.show()` and the BLAS keys of its build settings."""
    out = []
    for line in torch.__config__.show().splitlines():
        line = line.strip(" -")
        if line.startswith("Build settings:"):
            keys = ("BLAS_INFO", "LAPACK_INFO", "USE_MKL", "USE_MKLDNN", "USE_OPENMP")
            out.append(", ".join(kv for kv in (s.strip() for s in line.split(":", 1)[1].split(","))
                                 if kv.split("=")[0] in keys))
        elif any(k in line for k in ("Math Kernel", "MKL-DNN", "oneDNN", "OpenMP", "CPU capability")):
            out.append(line)
    return out


def median_ms(fn, iters: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t))
    return sorted(times)[len(times) // 2]


def cmd_bench(args) -> None:
    cfg = Config.from_dict(PRESETS[args.preset])
    gen = torch.Generator().manual_seed(0)
    model = init_weights(GaussVLA(cfg), gen)
    params = sum(p.numel() for p in model.parameters())
    rows = []
    model.eval()
    for batch in [int(b) for b in args.sample_batch.split(",") if b]:
        inputs = random_inputs(cfg, batch, gen)
        noise = torch.randn(batch, cfg.horizon, cfg.action_dim, generator=gen)

        def run():
            with torch.inference_mode():
                model.sample(inputs, noise)

        rows.append((f"sample ({cfg.euler_steps} Euler steps)", batch, median_ms(run, args.iters)))
    if args.train_batch > 0:
        model.train()
        batch = args.train_batch
        inputs = random_inputs(cfg, batch, gen)
        actions = torch.randn(batch, cfg.horizon, cfg.action_dim, generator=gen)
        optim = torch.optim.AdamW(model.parameters(), lr=2.5e-5, weight_decay=1e-4)

        def step():
            noise = torch.randn(batch, cfg.horizon, cfg.action_dim, generator=gen)
            loss = training_loss(model, inputs, actions, noise, sample_tau(batch, gen))
            optim.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optim.step()

        rows.append(("train step (fwd + bwd + AdamW, clip 1.0)", batch, median_ms(step, args.iters)))
    scan = SCAN["kind"] + (f", chunk {SCAN['chunk']}" if SCAN["kind"] == "chunked" else "")
    print(f"PyTorch eager peer, preset {args.preset} ({params / 1e6:.2f} M parameters, sequence "
          f"{cfg.sequence_length}), scan {scan}\n")
    print("| what | batch | median ms |")
    print("|---|---:|---:|")
    for what, batch, ms in rows:
        print(f"| {what} | {batch} | {ms:.1f} |")
    import resource

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"\ntorch {torch.__version__}, {torch.get_num_threads()} threads, {args.iters} iterations after a warm-up, "
          f"peak RSS {peak:.1f} GiB")
    for line in blas_info():
        print(f"  {line}")


def cmd_selftest(args) -> None:
    """The chunked scan against the per-step loop (values and gradients, several chunk lengths),
    and the observation cache of sampling against recomputing everything at every step."""
    gen = torch.Generator().manual_seed(0)
    failures = []

    def check(name, err, tol):
        status = "ok" if err <= tol else "FAIL"
        print(f"  {name}: {err:.2e} (tolerance {tol:.0e}) {status}")
        if err > tol:
            failures.append(name)

    def scan_inputs(b, length, d, n, dtype, big_dt=False):
        x = torch.randn(b, length, d, generator=gen, dtype=dtype)
        dt = F.softplus(torch.randn(b, length, d, generator=gen, dtype=dtype) + (2.0 if big_dt else -2.0))
        A = -torch.exp(torch.randn(d, n, generator=gen, dtype=dtype))
        B = torch.randn(b, length, n, generator=gen, dtype=dtype)
        C = torch.randn(b, length, n, generator=gen, dtype=dtype)
        return x, dt, A, B, C

    print("chunked scan vs the per-step loop (f64, relative to the output's max):")
    for length, chunk, big in ((37, 1, False), (37, 8, False), (37, 32, False), (37, 64, True), (100, 16, True)):
        x, dt, A, B, C = scan_inputs(2, length, 6, 4, torch.float64, big)
        ref = sequential_scan(x, dt, A, B, C)
        got = chunked_scan(x, dt, A, B, C, chunk)
        check(f"L={length} chunk={chunk}{' large dt' if big else ''}", ((got - ref).abs().max() / ref.abs().max()).item(), 1e-12)
    print("chunked scan vs the per-step loop, paper shapes (f32, relative):")
    x, dt, A, B, C = scan_inputs(1, 272, 1024, 16, torch.float32)
    ref = sequential_scan(x, dt, A, B, C)
    for chunk in (16, 32, 64):
        got = chunked_scan(x, dt, A, B, C, chunk)
        check(f"L=272 chunk={chunk}", ((got - ref).abs().max() / ref.abs().max()).item(), 1e-5)
    print("gradients of the chunked scan (f64):")
    x, dt, A, B, C = scan_inputs(2, 11, 3, 2, torch.float64)
    ok = torch.autograd.gradcheck(lambda *a: ChunkedScan.apply(*a, 4), [t.requires_grad_() for t in (x, dt, A, B, C)])
    check("gradcheck, L=11 chunk=4", 0.0 if ok else 1.0, 0)
    x, dt, A, B, C = [t.detach().requires_grad_() for t in scan_inputs(2, 45, 5, 3, torch.float64, True)]
    w = torch.randn(2, 45, 5, generator=gen, dtype=torch.float64)
    g_ref = torch.autograd.grad((sequential_scan(x, dt, A, B, C) * w).sum(), (x, dt, A, B, C))
    g_got = torch.autograd.grad((ChunkedScan.apply(x, dt, A, B, C, 16) * w).sum(), (x, dt, A, B, C))
    for name, a, b in zip(("x", "dt", "A", "B", "C"), g_got, g_ref):
        check(f"d{name} vs autograd of the loop, L=45 chunk=16", ((a - b).abs().max() / b.abs().max()).item(), 1e-12)
    print("attention bias gradient (SDPA vs explicit softmax):")
    q, k, v = (torch.randn(3, 2, 5, 4, generator=gen, dtype=torch.float64) for _ in range(3))
    bias = torch.randn(3, 1, 1, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    g1 = torch.autograd.grad(F.scaled_dot_product_attention(q, k, v, attn_mask=bias).square().sum(), bias)[0]
    explicit = torch.softmax(q @ k.transpose(-1, -2) / 2.0 + bias, dim=-1) @ v
    g2 = torch.autograd.grad(explicit.square().sum(), bias)[0]
    check("d bias", (g1 - g2).abs().max().item(), 1e-10)
    print("sampling with the observation cache vs recomputing everything per step (tiny, f64):")
    for variant in ({}, {"visual_tokens": "flat2d_depth", "dacot": "off"}, {"proprio_dim": 3, "gst_frame": "world"}):
        cfg = Config.from_dict({**PRESETS["tiny"], **variant})
        model = init_weights(GaussVLA(cfg), gen).double().eval()
        inputs = {k: v.double() for k, v in random_inputs(cfg, 2, gen).items()}
        if "extrinsics" in inputs:
            inputs["extrinsics"][:, :, :3, 3] = torch.randn(2, cfg.num_cameras, 3, generator=gen, dtype=torch.float64)
        noise = torch.randn(2, cfg.horizon, cfg.action_dim, generator=gen, dtype=torch.float64)
        with torch.inference_mode():
            cached = model.sample(inputs, noise)
            z = noise
            for i in range(cfg.euler_steps):
                tau = torch.full((2,), 1.0 - i / cfg.euler_steps, dtype=torch.float64)
                obs = model.observe(inputs)
                obs.first_layer_rows = None
                if obs.cot is not None:  # DA-CoT from scratch, not from the prepared context
                    tokens = model.dacot(obs.visual, inputs["language"], tau)
                    assert torch.allclose(tokens, model.dacot.step(obs.cot, tau), atol=1e-12)
                z = z - model.velocity(obs, z, tau)[0] / cfg.euler_steps
        check(f"variant {variant or 'paper defaults'}", (cached - z).abs().max().item(), 1e-10)
    print("a training step runs and gives finite gradients (tiny):")
    cfg = Config.from_dict(PRESETS["tiny"])
    model = init_weights(GaussVLA(cfg), gen).train()
    inputs = random_inputs(cfg, 3, gen)
    actions = torch.randn(3, cfg.horizon, cfg.action_dim, generator=gen)
    noise = torch.randn(3, cfg.horizon, cfg.action_dim, generator=gen)
    training_loss(model, inputs, actions, noise, sample_tau(3, gen)).backward()
    bad = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    check("parameters without a finite gradient", float(len(bad)), 0)
    if failures:
        print(f"selftest: {len(failures)} failed: {', '.join(failures)}")
        sys.exit(1)
    print("selftest: all passed")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (default: all CPUs)")
    common.add_argument("--chunk", type=int, default=SCAN["chunk"], help="selective-scan chunk length")
    common.add_argument("--scan", choices=("chunked", "sequential"), default=SCAN["kind"])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("sample", "forward"):
        p = sub.add_parser(name, parents=[common])
        p.add_argument("--checkpoint", required=True)
        p.add_argument("--inputs", required=True)
        p.add_argument("--out", required=True)
    p = sub.add_parser("bench", parents=[common])
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    p.add_argument("--iters", type=int, default=7)
    p.add_argument("--sample-batch", default="1,2")
    p.add_argument("--train-batch", type=int, default=8)
    sub.add_parser("selftest", parents=[common])
    args = parser.parse_args(argv)
    if args.chunk < 1:
        parser.error("--chunk must be at least 1")
    torch.set_num_threads(max(1, args.threads))
    SCAN.update(kind=args.scan, chunk=args.chunk)
    try:
        {"sample": cmd_sample, "forward": cmd_forward, "bench": cmd_bench, "selftest": cmd_selftest}[args.command](args)
    except (ValueError, OSError) as e:
        log(f"peer: error: {e}")
        sys.exit(1)


if __name__ == "__main__":
    main()
