// The gated selective scan of Mamba-1 (crates/model/src/ops/scan.rs), forward and backward:
//
//   δ_t = softplus(dt_t),  h_t = exp(δ_t·A) ⊙ h_{t−1} + δ_t·B_t·x_t,
//   y_t = (C_t·h_t + D ⊙ x_t) ⊙ SiLU(z_t)
//
// per batch element and channel. Following mamba_ssm's selective_scan kernels: one thread
// block per (batch element, group of 128 channels), one thread per channel whose N states stay
// in registers for the whole sequence; the sequence is walked in chunks whose B_t, C_t (shared
// by every channel) are staged in shared memory; the backward recomputes the states instead of
// reading them from the forward. Launched with BLOCK_THREADS threads per block.
//
// Layouts (as the CPU op packs them):
//   in  (B, L, P·D): [u | dt | z] (P = 3) or, for the backward, [u | dt | z | ∂y] (P = 4)
//   ad  (D, N + 1):  [A | D_skip] per channel
//   bc  (B, L, 2N):  [B | C] per time step
//   forward out y (B, L, D); backward out, flat and zeroed by the caller:
//   [∂(u|dt|z) (B, L, 3D) | ∂(A|D) (D, N + 1) | ∂(B|C) (B, L, 2N)].
#include "common.cuh"

// Time steps per chunk of B_t, C_t in shared memory (forward).
#define FWD_CHUNK 64
// Time steps per recomputed chunk of states (backward): a thread keeps the chunk's states in
// local memory, and a checkpoint of its state at the start of every chunk in global memory.
#define BWD_CHUNK 16
// Threads per block (a channel each; the launch's block size) and their warps.
#define BLOCK_THREADS 128
#define BLOCK_WARPS (BLOCK_THREADS / 32)

template <int NMAX>
__device__ void scan_fwd(const float* __restrict__ in, const float* __restrict__ ad,
                         const float* __restrict__ bc, float* __restrict__ y, int len, int chans, int n) {
    DYNAMIC_SHARED(float, bc_chunk);  // FWD_CHUNK × 2n
    const int b = blockIdx.y;
    const int c = blockIdx.x * blockDim.x + threadIdx.x;
    const bool live = c < chans;
    float a[NMAX], h[NMAX];
#pragma unroll
    for (int s = 0; s < NMAX; ++s) {
        a[s] = (live && s < n) ? ad[(size_t)c * (n + 1) + s] : 0.f;
        h[s] = 0.f;
    }
    const float d_skip = live ? ad[(size_t)c * (n + 1) + n] : 0.f;
    const size_t width = 3 * (size_t)chans;
    for (int t0 = 0; t0 < len; t0 += FWD_CHUNK) {
        const int steps = min(FWD_CHUNK, len - t0);
        __syncthreads();
        const float* src = bc + ((size_t)b * len + t0) * 2 * n;
        for (int i = threadIdx.x; i < steps * 2 * n; i += blockDim.x) bc_chunk[i] = src[i];
        __syncthreads();
        if (!live) continue;
        for (int k = 0; k < steps; ++k) {
            const size_t row = (size_t)b * len + t0 + k;
            const float* r = in + row * width;
            const float x = r[c], delta = softplus_f(r[chans + c]), z = r[2 * chans + c];
            const float dx = delta * x;
            const float* b_t = bc_chunk + k * 2 * n;
            const float* c_t = b_t + n;
            float acc = d_skip * x;
#pragma unroll
            for (int s = 0; s < NMAX; ++s) {
                if (s < n) {
                    // h_t = exp(δ_t·A)·h_{t−1} + δ_t·B_t·x_t ;  y_t += C_t·h_t
                    h[s] = __expf(delta * a[s]) * h[s] + dx * b_t[s];
                    acc += c_t[s] * h[s];
                }
            }
            y[row * chans + c] = acc * (z * sigmoid_f(z));
        }
    }
}

// ckpt: scratch of B × ceil(L / BWD_CHUNK) × n × D floats (the state at each chunk's start).
template <int NMAX>
__device__ void scan_bwd(const float* __restrict__ in, const float* __restrict__ ad,
                         const float* __restrict__ bc, float* __restrict__ out, float* __restrict__ ckpt,
                         int batch, int len, int chans, int n) {
    __shared__ float bc_chunk[BWD_CHUNK * 2 * NMAX];
    // Each warp's sums of ∂B_t, ∂C_t over its channels, summed over the block before one atomic.
    __shared__ float warp_part[BLOCK_WARPS][2 * NMAX];
    const int b = blockIdx.y;
    const int c = blockIdx.x * blockDim.x + threadIdx.x;
    const bool live = c < chans;
    const int chunks = (len + BWD_CHUNK - 1) / BWD_CHUNK;
    const size_t width = 4 * (size_t)chans;
    float* d_in = out;
    float* d_ad = out + (size_t)batch * len * 3 * chans;
    float* d_bc = d_ad + (size_t)chans * (n + 1);
    float a[NMAX], h[NMAX], dh[NMAX], da[NMAX];
#pragma unroll
    for (int s = 0; s < NMAX; ++s) {
        a[s] = (live && s < n) ? ad[(size_t)c * (n + 1) + s] : 0.f;
        h[s] = 0.f;
        dh[s] = 0.f;
        da[s] = 0.f;
    }
    const float d_skip = live ? ad[(size_t)c * (n + 1) + n] : 0.f;
    float dd = 0.f;
    // Lanes past the last channel run with x = δ = ∂y = 0: every contribution they make is 0,
    // and they take part in the warp reductions.
    auto load = [&](int t, float& x, float& dt_raw, float& z, float& gy_out) {
        if (live) {
            const float* r = in + ((size_t)b * len + t) * width;
            x = r[c];
            dt_raw = r[chans + c];
            z = r[2 * chans + c];
            gy_out = r[3 * chans + c];
        } else {
            x = 0.f; dt_raw = 0.f; z = 0.f; gy_out = 0.f;
        }
    };
    auto load_chunk = [&](int t0, int steps) {
        __syncthreads();
        const float* src = bc + ((size_t)b * len + t0) * 2 * n;
        for (int i = threadIdx.x; i < steps * 2 * n; i += blockDim.x) bc_chunk[i] = src[i];
        __syncthreads();
    };
    // Pass 1, forward: the state at the start of every chunk.
    for (int k = 0; k < chunks; ++k) {
        const int t0 = k * BWD_CHUNK, steps = min(BWD_CHUNK, len - t0);
        if (live) {
#pragma unroll
            for (int s = 0; s < NMAX; ++s)
                if (s < n) ckpt[(((size_t)b * chunks + k) * n + s) * chans + c] = h[s];
        }
        if (k == chunks - 1) break;
        load_chunk(t0, steps);
        for (int i = 0; i < steps; ++i) {
            float x, dt_raw, z, g;
            load(t0 + i, x, dt_raw, z, g);
            const float delta = live ? softplus_f(dt_raw) : 0.f, dx = delta * x;
            const float* b_t = bc_chunk + i * 2 * n;
#pragma unroll
            for (int s = 0; s < NMAX; ++s)
                if (s < n) h[s] = __expf(delta * a[s]) * h[s] + dx * b_t[s];
        }
    }
    // Pass 2, chunks from the last: recompute the chunk's states from its checkpoint, then walk
    // it backwards carrying ∂L/∂h.
    float hs[BWD_CHUNK + 1][NMAX];
    const unsigned lane = threadIdx.x & 31u, warp = threadIdx.x / 32;
    for (int k = chunks - 1; k >= 0; --k) {
        const int t0 = k * BWD_CHUNK, steps = min(BWD_CHUNK, len - t0);
        load_chunk(t0, steps);
#pragma unroll
        for (int s = 0; s < NMAX; ++s)
            hs[0][s] = (live && s < n) ? ckpt[(((size_t)b * chunks + k) * n + s) * chans + c] : 0.f;
        for (int i = 0; i < steps; ++i) {
            float x, dt_raw, z, g;
            load(t0 + i, x, dt_raw, z, g);
            const float delta = live ? softplus_f(dt_raw) : 0.f, dx = delta * x;
            const float* b_t = bc_chunk + i * 2 * n;
#pragma unroll
            for (int s = 0; s < NMAX; ++s)
                hs[i + 1][s] = (s < n) ? __expf(delta * a[s]) * hs[i][s] + dx * b_t[s] : 0.f;
        }
        for (int i = steps - 1; i >= 0; --i) {
            const int t = t0 + i;
            float x, dt_raw, z, g_out;
            load(t, x, dt_raw, z, g_out);
            const float delta = live ? softplus_f(dt_raw) : 0.f, dx = delta * x;
            const float* b_t = bc_chunk + i * 2 * n;
            const float* c_t = b_t + n;
            // The gate: y = y_pre·SiLU(z), y_pre = C·h + D·x.
            float y_pre = d_skip * x;
#pragma unroll
            for (int s = 0; s < NMAX; ++s)
                if (s < n) y_pre += c_t[s] * hs[i + 1][s];
            const float sz = sigmoid_f(z);
            const float gy = g_out * z * sz;
            const float d_z = g_out * y_pre * sz * (1.f + z * (1.f - sz));
            dd += gy * x;
            float d_x = gy * d_skip, d_delta = 0.f;
            float* d_b_t = d_bc + ((size_t)b * len + t) * 2 * n;
#pragma unroll
            for (int s = 0; s < NMAX; ++s) {
                if (s < n) {
                    const float decay = __expf(delta * a[s]);
                    // ∂L/∂h_t: carried from t + 1, plus ∂y_t·C_t
                    const float gc = dh[s] + gy * c_t[s];
                    const float g_decay = gc * hs[i][s] * decay;
                    d_delta += g_decay * a[s] + gc * b_t[s] * x;
                    da[s] += g_decay * delta;
                    d_x += gc * delta * b_t[s];
                    dh[s] = gc * decay;
                    // ∂B_t[s] = Σ_c ∂h_t·δx, ∂C_t[s] = Σ_c ∂y·h_t: summed over the warp's
                    // channels here, over the block's warps below, across blocks by atomics.
                    const float sb = warp_sum(gc * dx), sc = warp_sum(gy * hs[i + 1][s]);
                    if (lane == 0) {
                        warp_part[warp][s] = sb;
                        warp_part[warp][n + s] = sc;
                    }
                }
            }
            __syncthreads();
            for (int j = threadIdx.x; j < 2 * n; j += blockDim.x) {
                float v = 0.f;
#pragma unroll
                for (int w = 0; w < BLOCK_WARPS; ++w) v += warp_part[w][j];
                atomicAdd(d_b_t + j, v);
            }
            __syncthreads();
            if (live) {
                float* o = d_in + ((size_t)b * len + t) * 3 * chans;
                o[c] = d_x;
                o[chans + c] = d_delta * sigmoid_f(dt_raw);  // softplus' = sigmoid
                o[2 * chans + c] = d_z;
            }
        }
    }
    if (live) {
#pragma unroll
        for (int s = 0; s < NMAX; ++s)
            if (s < n) atomicAdd(d_ad + (size_t)c * (n + 1) + s, da[s]);
        atomicAdd(d_ad + (size_t)c * (n + 1) + n, dd);
    }
}

#define SCAN_KERNELS(NMAX)                                                                          \
    extern "C" __global__ void __launch_bounds__(BLOCK_THREADS) selective_scan_fwd_##NMAX(          \
        const float* in, const float* ad, const float* bc, float* y, int len, int chans, int n) {   \
        scan_fwd<NMAX>(in, ad, bc, y, len, chans, n);                                               \
    }                                                                                               \
    extern "C" __global__ void __launch_bounds__(BLOCK_THREADS) selective_scan_bwd_##NMAX(          \
        const float* in, const float* ad, const float* bc, float* out, float* ckpt, int batch,      \
        int len, int chans, int n) {                                                                \
        scan_bwd<NMAX>(in, ad, bc, out, ckpt, batch, len, chans, n);                                \
    }

SCAN_KERNELS(8)
SCAN_KERNELS(16)
SCAN_KERNELS(32)
SCAN_KERNELS(64)
