// GELU, the exact (erf) form, forward and backward (crates/model/src/ops/gelu.rs). One thread
// per element, grid-stride.
//
//   y = x·Φ(x),  Φ(x) = ½(1 + erf(x/√2));   ∂x = g·(Φ(x) + x·φ(x)),  φ(x) = exp(−x²/2)/√(2π)

// Φ(x), the standard normal's CDF.
__device__ __forceinline__ float normal_cdf(float v) { return 0.5f * (1.f + erff(v * 0.70710678118654752f)); }

extern "C" __global__ void gelu_fwd(const float* __restrict__ x, float* __restrict__ y, size_t n) {
    for (size_t i = blockIdx.x * (size_t)blockDim.x + threadIdx.x; i < n; i += (size_t)gridDim.x * blockDim.x) {
        const float v = x[i];
        y[i] = v * normal_cdf(v);
    }
}

extern "C" __global__ void gelu_bwd(const float* __restrict__ x, const float* __restrict__ g,
                                    float* __restrict__ dx, size_t n) {
    for (size_t i = blockIdx.x * (size_t)blockDim.x + threadIdx.x; i < n; i += (size_t)gridDim.x * blockDim.x) {
        const float v = x[i];
        const float pdf = 0.39894228040143268f * expf(-0.5f * v * v);
        dx[i] = g[i] * (normal_cdf(v) + v * pdf);
    }
}
