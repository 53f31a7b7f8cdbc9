// A CPU emulation of the few CUDA features the kernels of crates/model/src/ops/cuda use, so
// that their indexing, chunking, shared memory, barriers, warp shuffles and atomics can be
// checked without a GPU: every thread of a block is a std::thread, blocks run one after the
// other, `__syncthreads` is a barrier of the block, `__shfl_xor_sync` exchanges through a
// per-warp slot array between two barriers of the warp, and `atomicAdd` is an atomic_ref.
// It checks the kernels' logic, not their speed, and not what only the hardware does (memory
// ordering beyond the barriers, register limits).
#pragma once

#include <algorithm>
#include <atomic>
#include <barrier>
#include <cmath>
#include <cstddef>
#include <functional>
#include <type_traits>
#include <memory>
#include <thread>
#include <vector>

struct dim3 {
    unsigned x = 1, y = 1, z = 1;
};

inline thread_local dim3 threadIdx, blockIdx;
inline dim3 blockDim, gridDim;

#define __global__
#define __device__
#define __forceinline__ inline
#define __launch_bounds__(...)
#define __restrict__ __restrict
// A function's `__shared__` array: static storage, shared by the block's threads (one block
// runs at a time).
#define __shared__ static

struct EmuWarp {
    float slot[32];
    std::barrier<> bar{32};
};

inline std::barrier<>* emu_block_barrier = nullptr;
inline std::vector<std::unique_ptr<EmuWarp>> emu_warps;
inline std::vector<float> emu_dynamic_shared;

#define DYNAMIC_SHARED(T, name) T* name = reinterpret_cast<T*>(emu_dynamic_shared.data())

inline void __syncthreads() { emu_block_barrier->arrive_and_wait(); }

inline float __shfl_xor_sync(unsigned, float v, int offset) {
    const unsigned lane = threadIdx.x & 31u;
    EmuWarp& w = *emu_warps[threadIdx.x / 32];
    w.slot[lane] = v;
    w.bar.arrive_and_wait();
    const float r = w.slot[lane ^ (unsigned)offset];
    w.bar.arrive_and_wait();
    return r;
}

inline float atomicAdd(float* p, float v) { return std::atomic_ref<float>(*p).fetch_add(v); }

inline float __expf(float x) { return expf(x); }
inline float rsqrtf(float x) { return 1.f / sqrtf(x); }

template <class A, class B>
inline std::common_type_t<A, B> min(A a, B b) {
    return a < b ? a : b;
}

// Runs `kernel` (a callable taking no arguments) over the grid with `shared_bytes` of dynamic
// shared memory: one std::thread per thread of a block, each walking the blocks in order, with a
// barrier between blocks (so a block's shared memory is its own). Blocks need a multiple of 32
// threads, and a kernel must call __syncthreads equally often in every thread of a block.
inline void emu_launch(dim3 grid, dim3 block, size_t shared_bytes, const std::function<void()>& kernel) {
    gridDim = grid;
    blockDim = block;
    // Exactly the bytes asked for, in a fresh allocation (an access past them is an overflow
    // that AddressSanitizer reports).
    emu_dynamic_shared = std::vector<float>((shared_bytes + sizeof(float) - 1) / sizeof(float));
    const unsigned threads = block.x;
    std::barrier<> bar(threads);
    emu_block_barrier = &bar;
    emu_warps.clear();
    for (unsigned w = 0; w < (threads + 31) / 32; ++w) emu_warps.push_back(std::make_unique<EmuWarp>());
    std::vector<std::thread> pool;
    pool.reserve(threads);
    for (unsigned t = 0; t < threads; ++t) {
        pool.emplace_back([=, &kernel, &bar] {
            threadIdx = dim3{t, 0, 0};
            for (unsigned by = 0; by < grid.y; ++by) {
                for (unsigned bx = 0; bx < grid.x; ++bx) {
                    blockIdx = dim3{bx, by, 0};
                    kernel();
                    bar.arrive_and_wait();
                }
            }
        });
    }
    for (auto& th : pool) th.join();
}
