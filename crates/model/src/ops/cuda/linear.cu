// The helpers of the trainable linear y = x·Wᵀ + b (crates/model/src/ops/linear.rs), whose
// products run on cuBLAS: the bias broadcast into y before the GEMM accumulates into it, and
// the bias gradient db = Σ_rows ∂y.
extern "C" __global__ void linear_bias_rows(const float* __restrict__ bias, float* __restrict__ y, size_t rows,
                                            int out_dim) {
    const size_t total = rows * out_dim;
    for (size_t i = blockIdx.x * (size_t)blockDim.x + threadIdx.x; i < total; i += (size_t)gridDim.x * blockDim.x)
        y[i] = bias[i % out_dim];
}

// db[j] += Σ over this block's chunk of rows (blockIdx.y) of g[row, j]; db zeroed by the caller.
extern "C" __global__ void linear_bias_grad(const float* __restrict__ g, float* __restrict__ db, size_t rows,
                                            int out_dim, int rows_per_chunk) {
    const int j = blockIdx.x * blockDim.x + threadIdx.x;
    if (j >= out_dim) return;
    const size_t r0 = (size_t)blockIdx.y * rows_per_chunk, r1 = min(rows, r0 + rows_per_chunk);
    float s = 0.f;
    for (size_t r = r0; r < r1; ++r) s += g[r * out_dim + j];
    atomicAdd(db + j, s);
}
