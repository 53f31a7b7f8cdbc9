// Softmax over the last dimension, forward and backward (crates/model/src/ops/softmax.rs).
// One warp per row.
//
//   y = exp(x − max x) / Σ exp(x − max x);   ∂x = y ⊙ (g − Σ g⊙y)
#include "common.cuh"

#define ROW_OF_WARP ((size_t)blockIdx.x * (blockDim.x / 32) + (threadIdx.x / 32))

extern "C" __global__ void softmax_fwd(const float* __restrict__ x, float* __restrict__ y, int rows, int dim) {
    const size_t row = ROW_OF_WARP;
    if (row >= (size_t)rows) return;
    const unsigned lane = threadIdx.x & 31u;
    const float* xr = x + row * dim;
    float* yr = y + row * dim;
    float m = -INFINITY;
    for (int i = lane; i < dim; i += 32) m = fmaxf(m, xr[i]);
    m = warp_max(m);
    float s = 0.f;
    for (int i = lane; i < dim; i += 32) {
        const float e = expf(xr[i] - m);
        yr[i] = e;
        s += e;
    }
    const float inv = 1.f / warp_sum(s);
    for (int i = lane; i < dim; i += 32) yr[i] *= inv;
}

extern "C" __global__ void softmax_bwd(const float* __restrict__ y, const float* __restrict__ g,
                                       float* __restrict__ dx, int rows, int dim) {
    const size_t row = ROW_OF_WARP;
    if (row >= (size_t)rows) return;
    const unsigned lane = threadIdx.x & 31u;
    const float *yr = y + row * dim, *gr = g + row * dim;
    float dot = 0.f;
    for (int i = lane; i < dim; i += 32) dot += yr[i] * gr[i];
    dot = warp_sum(dot);
    for (int i = lane; i < dim; i += 32) dx[row * dim + i] = yr[i] * (gr[i] - dot);
}
