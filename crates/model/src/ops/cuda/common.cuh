// Helpers shared by the CUDA kernels of crates/model/src/ops (compiled to PTX by build.rs).
// Every kernel is f32 in and out with f32 accumulation; its CPU twin in the .rs file of the
// same name is the reference the device check compares it to.
#pragma once

// The block's dynamic shared memory as `T name[]` (crates/model/tests/cuda_emulation runs these
// kernels on the CPU, where it is a buffer of the emulated launch).
#ifndef DYNAMIC_SHARED
#define DYNAMIC_SHARED(T, name) extern __shared__ T name[]
#endif

// softplus(x) = ln(1 + e^x) = max(x, 0) + ln(1 + e^{−|x|}), stable for large |x|.
__device__ __forceinline__ float softplus_f(float x) { return fmaxf(x, 0.f) + log1pf(expf(-fabsf(x))); }

// sigmoid(x) = 1 / (1 + e^{−x}).
__device__ __forceinline__ float sigmoid_f(float x) { return 1.f / (1.f + expf(-x)); }

// Σ over the 32 lanes of a warp; every lane gets the sum. All 32 lanes must call it.
__device__ __forceinline__ float warp_sum(float v) {
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffffu, v, o);
    return v;
}

// max over the 32 lanes of a warp.
__device__ __forceinline__ float warp_max(float v) {
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) v = fmaxf(v, __shfl_xor_sync(0xffffffffu, v, o));
    return v;
}
