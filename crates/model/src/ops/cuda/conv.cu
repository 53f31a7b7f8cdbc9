// Causal depthwise conv1d with bias and SiLU on the (B, L, D) layout
// (crates/model/src/ops/conv.rs):
//
//   y[b,t,d] = SiLU(bias[d] + Σ_k w[d,k] · x[b, t−(K−1)+k, d])   (x = 0 before the start)
//
// x's rows are contiguous but may be spaced apart (a slice of in_proj's output): it is read
// through (offset, batch stride, row stride). wb is the packed (D, K + 1) [weight | bias].
#include "common.cuh"

#define MAX_K 8

// Pre-activation of output (b, t, c).
__device__ __forceinline__ float conv_pre(const float* x, size_t bs, size_t rs, const float* wb, int b, int t,
                                          int c, int k) {
    const float* w = wb + (size_t)c * (k + 1);
    float pre = w[k];
    for (int j = 0; j < k; ++j) {
        const int src = t + j - (k - 1);
        if (src >= 0) pre += w[j] * x[(size_t)b * bs + (size_t)src * rs + c];
    }
    return pre;
}

// One thread per output element.
extern "C" __global__ void causal_conv_fwd(const float* __restrict__ x, size_t bs, size_t rs,
                                           const float* __restrict__ wb, float* __restrict__ y, int batch,
                                           int len, int chans, int k) {
    const size_t total = (size_t)batch * len * chans;
    for (size_t i = blockIdx.x * (size_t)blockDim.x + threadIdx.x; i < total; i += (size_t)gridDim.x * blockDim.x) {
        const int c = i % chans;
        const size_t row = i / chans;
        const int t = row % len, b = row / len;
        const float pre = conv_pre(x, bs, rs, wb, b, t, c, k);
        y[i] = pre * sigmoid_f(pre);
    }
}

// Backward pass 1: g_pre = ∂y·SiLU'(pre) into g_pre (B·L·D), and ∂(weight|bias) summed over
// the rows of this block's chunk (blockIdx.y), added to d_wb (D, K + 1) by atomics. One thread
// per channel.
extern "C" __global__ void causal_conv_bwd_wb(const float* __restrict__ x, size_t bs, size_t rs,
                                              const float* __restrict__ wb, const float* __restrict__ g,
                                              float* __restrict__ g_pre, float* __restrict__ d_wb, int batch,
                                              int len, int chans, int k, int rows_per_chunk) {
    const int c = blockIdx.x * blockDim.x + threadIdx.x;
    if (c >= chans) return;
    const size_t rows = (size_t)batch * len;
    const size_t r0 = (size_t)blockIdx.y * rows_per_chunk;
    const size_t r1 = min(rows, r0 + rows_per_chunk);
    float acc[MAX_K + 1];
#pragma unroll
    for (int j = 0; j <= MAX_K; ++j) acc[j] = 0.f;
    for (size_t row = r0; row < r1; ++row) {
        const int t = row % len, b = row / len;
        const float pre = conv_pre(x, bs, rs, wb, b, t, c, k);
        const float s = sigmoid_f(pre);
        // SiLU'(p) = σ(p)·(1 + p·(1 − σ(p)))
        const float gp = g[row * chans + c] * s * (1.f + pre * (1.f - s));
        g_pre[row * chans + c] = gp;
#pragma unroll
        for (int j = 0; j < MAX_K; ++j) {
            if (j < k) {
                const int src = t + j - (k - 1);
                if (src >= 0) acc[j] += gp * x[(size_t)b * bs + (size_t)src * rs + c];
            }
        }
        acc[MAX_K] += gp;
    }
#pragma unroll
    for (int j = 0; j < MAX_K; ++j)
        if (j < k) atomicAdd(d_wb + (size_t)c * (k + 1) + j, acc[j]);
    atomicAdd(d_wb + (size_t)c * (k + 1) + k, acc[MAX_K]);
}

// Backward pass 2: dx[b, s, c] = Σ_j w[c, j] · g_pre[b, s + (K−1) − j, c]. One thread per element.
extern "C" __global__ void causal_conv_bwd_dx(const float* __restrict__ wb, const float* __restrict__ g_pre,
                                              float* __restrict__ dx, int batch, int len, int chans, int k) {
    const size_t total = (size_t)batch * len * chans;
    for (size_t i = blockIdx.x * (size_t)blockDim.x + threadIdx.x; i < total; i += (size_t)gridDim.x * blockDim.x) {
        const int c = i % chans;
        const size_t row = i / chans;
        const int s = row % len, b = row / len;
        const float* w = wb + (size_t)c * (k + 1);
        float acc = 0.f;
        for (int j = 0; j < k; ++j) {
            const int t = s + (k - 1) - j;
            if (t < len) acc += w[j] * g_pre[((size_t)b * len + t) * chans + c];
        }
        dx[i] = acc;
    }
}
