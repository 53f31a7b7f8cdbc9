// LayerNorm and RMSNorm over the last dimension, forward and backward
// (crates/model/src/ops/norm.rs). One warp per row; the weight and bias gradients, sums over
// rows, are column sums over chunks of rows added by atomics.
//
//   LayerNorm: y = (x − μ)·r·w + b,  μ = mean(x), r = 1/√(var(x) + ε)
//   RMSNorm:   y = x·r·w,            r = 1/√(mean(x²) + ε)
#include "common.cuh"

// μ and r of one row (two passes, as the CPU op: var = mean((x − μ)²)). All lanes return both.
__device__ __forceinline__ void ln_moments(const float* xr, int dim, float eps, float& mean, float& rstd) {
    const unsigned lane = threadIdx.x & 31u;
    float s = 0.f;
    for (int i = lane; i < dim; i += 32) s += xr[i];
    mean = warp_sum(s) / dim;
    float v = 0.f;
    for (int i = lane; i < dim; i += 32) {
        const float d = xr[i] - mean;
        v += d * d;
    }
    rstd = rsqrtf(warp_sum(v) / dim + eps);
}

__device__ __forceinline__ float rms_rstd(const float* xr, int dim, float eps) {
    const unsigned lane = threadIdx.x & 31u;
    float s = 0.f;
    for (int i = lane; i < dim; i += 32) s += xr[i] * xr[i];
    return rsqrtf(warp_sum(s) / dim + eps);
}

// Rows per block: blockDim.x / 32 warps, one row each.
#define ROW_OF_WARP ((size_t)blockIdx.x * (blockDim.x / 32) + (threadIdx.x / 32))

extern "C" __global__ void layer_norm_fwd(const float* __restrict__ x, const float* __restrict__ w,
                                          const float* __restrict__ b, float* __restrict__ y, int rows, int dim,
                                          float eps) {
    const size_t row = ROW_OF_WARP;
    if (row >= (size_t)rows) return;
    const float* xr = x + row * dim;
    float mean, rstd;
    ln_moments(xr, dim, eps, mean, rstd);
    for (int i = threadIdx.x & 31; i < dim; i += 32) y[row * dim + i] = (xr[i] - mean) * rstd * w[i] + b[i];
}

// out = [dx (rows × dim) | dw (dim) | db (dim)], dw and db zeroed by the caller.
// dx = r·(g·w − mean(g·w) − x̂·mean(g·w·x̂)); stats keeps (μ, r) per row for the column pass.
extern "C" __global__ void layer_norm_bwd_dx(const float* __restrict__ x, const float* __restrict__ w,
                                             const float* __restrict__ g, float* __restrict__ out,
                                             float* __restrict__ stats, int rows, int dim, float eps) {
    const size_t row = ROW_OF_WARP;
    if (row >= (size_t)rows) return;
    const unsigned lane = threadIdx.x & 31u;
    const float *xr = x + row * dim, *gr = g + row * dim;
    float mean, rstd;
    ln_moments(xr, dim, eps, mean, rstd);
    float sum_gw = 0.f, sum_gw_xhat = 0.f;
    for (int i = lane; i < dim; i += 32) {
        const float gw = gr[i] * w[i];
        sum_gw += gw;
        sum_gw_xhat += gw * (xr[i] - mean) * rstd;
    }
    sum_gw = warp_sum(sum_gw) / dim;
    sum_gw_xhat = warp_sum(sum_gw_xhat) / dim;
    for (int i = lane; i < dim; i += 32) {
        const float xhat = (xr[i] - mean) * rstd;
        out[row * dim + i] = rstd * (gr[i] * w[i] - sum_gw - xhat * sum_gw_xhat);
    }
    if (lane == 0) {
        stats[2 * row] = mean;
        stats[2 * row + 1] = rstd;
    }
}

// dw[i] = Σ_rows g·x̂, db[i] = Σ_rows g: one thread per column, a chunk of rows per blockIdx.y.
extern "C" __global__ void layer_norm_bwd_wb(const float* __restrict__ x, const float* __restrict__ g,
                                             const float* __restrict__ stats, float* __restrict__ out, int rows,
                                             int dim, int rows_per_chunk) {
    const int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i >= dim) return;
    const size_t r0 = (size_t)blockIdx.y * rows_per_chunk, r1 = min((size_t)rows, r0 + rows_per_chunk);
    float dw = 0.f, db = 0.f;
    for (size_t r = r0; r < r1; ++r) {
        const float gv = g[r * dim + i];
        dw += gv * (x[r * dim + i] - stats[2 * r]) * stats[2 * r + 1];
        db += gv;
    }
    float* tail = out + (size_t)rows * dim;
    atomicAdd(tail + i, dw);
    atomicAdd(tail + dim + i, db);
}

extern "C" __global__ void rms_norm_fwd(const float* __restrict__ x, const float* __restrict__ w,
                                        float* __restrict__ y, int rows, int dim, float eps) {
    const size_t row = ROW_OF_WARP;
    if (row >= (size_t)rows) return;
    const float* xr = x + row * dim;
    const float rstd = rms_rstd(xr, dim, eps);
    for (int i = threadIdx.x & 31; i < dim; i += 32) y[row * dim + i] = xr[i] * rstd * w[i];
}

// out = [dx | dw]; dx = r·(g·w − x·r·mean(g·w·x̂)); stats keeps r per row.
extern "C" __global__ void rms_norm_bwd_dx(const float* __restrict__ x, const float* __restrict__ w,
                                           const float* __restrict__ g, float* __restrict__ out,
                                           float* __restrict__ stats, int rows, int dim, float eps) {
    const size_t row = ROW_OF_WARP;
    if (row >= (size_t)rows) return;
    const unsigned lane = threadIdx.x & 31u;
    const float *xr = x + row * dim, *gr = g + row * dim;
    const float rstd = rms_rstd(xr, dim, eps);
    float s = 0.f;
    for (int i = lane; i < dim; i += 32) s += gr[i] * w[i] * xr[i] * rstd;
    const float mean = warp_sum(s) / dim;
    for (int i = lane; i < dim; i += 32) out[row * dim + i] = rstd * (gr[i] * w[i] - xr[i] * rstd * mean);
    if (lane == 0) stats[row] = rstd;
}

// dw[i] = Σ_rows g·x·r.
extern "C" __global__ void rms_norm_bwd_w(const float* __restrict__ x, const float* __restrict__ g,
                                          const float* __restrict__ stats, float* __restrict__ out, int rows,
                                          int dim, int rows_per_chunk) {
    const int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i >= dim) return;
    const size_t r0 = (size_t)blockIdx.y * rows_per_chunk, r1 = min((size_t)rows, r0 + rows_per_chunk);
    float dw = 0.f;
    for (size_t r = r0; r < r1; ++r) dw += g[r * dim + i] * x[r * dim + i] * stats[r];
    atomicAdd(out + (size_t)rows * dim + i, dw);
}
