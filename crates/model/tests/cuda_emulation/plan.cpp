// Carries out a launch plan of crates/model/src/ops/launch.rs on the CPU, through emu.h: the
// same kernels, grids, shared memory and arguments that crates/model/src/ops/cuda.rs gives the
// GPU, and cuBLAS's column-major sgemm by its definition. Built and run by
// crates/model/src/ops/emulation.rs:
//
//   plan DIR     reads DIR/plan.txt and DIR/in<i>.f32 (the inputs' storages, raw little-endian
//                f32), writes DIR/alloc<i>.f32 (the plan's buffers) and DIR/in<i>.out.f32
//                (the inputs after the plan: some ops update them in place)
//
// Each argument is checked against the kind of the kernel's C parameter (a pointer, int,
// size_t or float), each pointer against its buffer, each launch against the hardware's limits
// (block size and the kernel's __launch_bounds__, shared memory, grid). Buffers are allocated
// to their exact sizes, so that (built with -fsanitize=address) an access outside them stops
// the run. Exits 2 with a message on the first problem.
#include <math.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <functional>
#include <map>
#include <sstream>
#include <string>
#include <tuple>
#include <utility>
#include <vector>

#include "emu.h"

#include "../../src/ops/cuda/adamw.cu"
#include "../../src/ops/cuda/conv.cu"
#include "../../src/ops/cuda/gelu.cu"
#include "../../src/ops/cuda/linear.cu"
#include "../../src/ops/cuda/norm.cu"
#include "../../src/ops/cuda/scan.cu"
#include "../../src/ops/cuda/softmax.cu"

[[noreturn]] static void die(const std::string& msg) {
    fprintf(stderr, "plan: %s\n", msg.c_str());
    exit(2);
}

struct Buffers {
    std::vector<std::vector<float>> in, al;
};

// One argument of the plan: a pointer into a buffer ('p'), an int ('i'), a size_t ('z') or a
// float ('f').
struct PArg {
    char kind = 0;
    char buf = 0;  // 'I' (input) or 'A' (allocation)
    size_t idx = 0, off = 0, len = 0;
    long long i = 0;
    unsigned long long z = 0;
    float f = 0;
};

static const char* kind_name(char k) {
    switch (k) {
        case 'p': return "a pointer";
        case 'i': return "an int";
        case 'z': return "a size_t";
        case 'f': return "a float";
        default: return "an unknown kind";
    }
}

static float* region(const PArg& a, Buffers& b, const std::string& what) {
    auto& list = a.buf == 'I' ? b.in : b.al;
    if (a.idx >= list.size()) die(what + ": no buffer " + std::to_string(a.idx));
    auto& v = list[a.idx];
    if (a.off + a.len > v.size())
        die(what + ": " + std::to_string(a.len) + " values from " + std::to_string(a.off) + " overrun a buffer of " +
            std::to_string(v.size()));
    return v.data() + a.off;
}

template <class T>
static T take(const PArg& a, Buffers& b, const std::string& kernel, size_t pos) {
    const std::string what = kernel + " argument " + std::to_string(pos);
    auto expect = [&](char k, const char* c_type) {
        if (a.kind != k) die(what + " is " + c_type + " in the kernel, the plan passes " + kind_name(a.kind));
    };
    if constexpr (std::is_pointer_v<T>) {
        expect('p', "a pointer");
        return region(a, b, what);
    } else if constexpr (std::is_same_v<T, int>) {
        expect('i', "an int");
        return (int)a.i;
    } else if constexpr (std::is_same_v<T, size_t>) {
        expect('z', "a size_t");
        return (size_t)a.z;
    } else if constexpr (std::is_same_v<T, float>) {
        expect('f', "a float");
        return a.f;
    } else {
        static_assert(sizeof(T) == 0, "a kernel parameter type the plans cannot pass");
    }
}

struct Launch {
    std::string name;
    dim3 grid, block;
    size_t shared = 0;
    std::vector<PArg> args;
};

template <class... P, size_t... I>
static void call(void (*kernel)(P...), const Launch& l, Buffers& b, std::index_sequence<I...>) {
    if (l.args.size() != sizeof...(P))
        die(l.name + " takes " + std::to_string(sizeof...(P)) + " arguments, the plan passes " +
            std::to_string(l.args.size()));
    std::tuple<P...> values{take<P>(l.args[I], b, l.name, I)...};
    emu_launch(l.grid, l.block, l.shared, [&] { std::apply(kernel, values); });
}

struct Entry {
    std::function<void(const Launch&, Buffers&)> run;
    unsigned max_threads;  // the kernel's __launch_bounds__, or the hardware's 1024
};

template <class... P>
static Entry entry(void (*kernel)(P...), unsigned max_threads = 1024) {
    return {[kernel](const Launch& l, Buffers& b) { call(kernel, l, b, std::index_sequence_for<P...>{}); },
            max_threads};
}

static const std::map<std::string, Entry>& kernels() {
    static const std::map<std::string, Entry> table = {
        {"selective_scan_fwd_8", entry(selective_scan_fwd_8, BLOCK_THREADS)},
        {"selective_scan_fwd_16", entry(selective_scan_fwd_16, BLOCK_THREADS)},
        {"selective_scan_fwd_32", entry(selective_scan_fwd_32, BLOCK_THREADS)},
        {"selective_scan_fwd_64", entry(selective_scan_fwd_64, BLOCK_THREADS)},
        {"selective_scan_bwd_8", entry(selective_scan_bwd_8, BLOCK_THREADS)},
        {"selective_scan_bwd_16", entry(selective_scan_bwd_16, BLOCK_THREADS)},
        {"selective_scan_bwd_32", entry(selective_scan_bwd_32, BLOCK_THREADS)},
        {"selective_scan_bwd_64", entry(selective_scan_bwd_64, BLOCK_THREADS)},
        {"causal_conv_fwd", entry(causal_conv_fwd)},
        {"causal_conv_bwd_wb", entry(causal_conv_bwd_wb)},
        {"causal_conv_bwd_dx", entry(causal_conv_bwd_dx)},
        {"layer_norm_fwd", entry(layer_norm_fwd)},
        {"layer_norm_bwd_dx", entry(layer_norm_bwd_dx)},
        {"layer_norm_bwd_wb", entry(layer_norm_bwd_wb)},
        {"rms_norm_fwd", entry(rms_norm_fwd)},
        {"rms_norm_bwd_dx", entry(rms_norm_bwd_dx)},
        {"rms_norm_bwd_w", entry(rms_norm_bwd_w)},
        {"softmax_fwd", entry(softmax_fwd)},
        {"softmax_bwd", entry(softmax_bwd)},
        {"gelu_fwd", entry(gelu_fwd)},
        {"gelu_bwd", entry(gelu_bwd)},
        {"linear_bias_rows", entry(linear_bias_rows)},
        {"linear_bias_grad", entry(linear_bias_grad)},
        {"adamw_update", entry(adamw_update)},
    };
    return table;
}

// The limits of a launch on an sm_90 GPU (without opting in to more than 48 KiB of dynamic
// shared memory, which cuda.rs does not do).
static void check_launch(const Launch& l, unsigned max_threads) {
    const std::string& k = l.name;
    if (l.block.x == 0 || l.block.x > max_threads)
        die(k + ": " + std::to_string(l.block.x) + " threads per block, the kernel allows 1 to " +
            std::to_string(max_threads));
    if (l.block.x % 32 != 0) die(k + ": " + std::to_string(l.block.x) + " threads is not a whole number of warps");
    if (l.shared > 48 * 1024) die(k + ": " + std::to_string(l.shared) + " bytes of dynamic shared memory (at most 48 KiB)");
    if (l.grid.x == 0 || l.grid.x > 0x7fffffffu) die(k + ": grid.x = " + std::to_string(l.grid.x));
    if (l.grid.y == 0 || l.grid.y > 65535) die(k + ": grid.y = " + std::to_string(l.grid.y) + " (1 to 65535)");
}

static std::vector<float> read_f32(const std::string& path, size_t n) {
    std::ifstream f(path, std::ios::binary);
    if (!f) die("cannot read " + path);
    std::vector<float> v(n);
    f.read(reinterpret_cast<char*>(v.data()), (std::streamsize)(n * sizeof(float)));
    if ((size_t)f.gcount() != n * sizeof(float)) die(path + " holds fewer than " + std::to_string(n) + " values");
    return v;
}

static void write_f32(const std::string& path, const std::vector<float>& v) {
    std::ofstream f(path, std::ios::binary);
    f.write(reinterpret_cast<const char*>(v.data()), (std::streamsize)(v.size() * sizeof(float)));
    if (!f) die("cannot write " + path);
}

static PArg read_arg(std::istream& in, const std::string& what) {
    PArg a;
    std::string kind;
    if (!(in >> kind) || kind.size() != 1) die(what + ": expected an argument");
    a.kind = kind[0];
    switch (a.kind) {
        case 'p': {
            std::string buf;
            in >> buf >> a.idx >> a.off >> a.len;
            if (buf != "I" && buf != "A") die(what + ": a pointer names I or A, not " + buf);
            a.buf = buf[0];
            break;
        }
        case 'i': in >> a.i; break;
        case 'z': in >> a.z; break;
        case 'f': {
            uint32_t bits;
            in >> bits;
            memcpy(&a.f, &bits, 4);
            break;
        }
        default: die(what + ": unknown argument kind " + kind);
    }
    if (!in) die(what + ": malformed argument");
    return a;
}

// C (m×n, column-major, ldc) = op(A)·op(B) + beta·C, as cublasSgemm with alpha = 1.
static void sgemm(bool ta, bool tb, int m, int n, int k, const float* a, int lda, const float* b, int ldb, float beta,
                  float* c, int ldc) {
    for (int j = 0; j < n; ++j)
        for (int i = 0; i < m; ++i) {
            double acc = 0;
            for (int l = 0; l < k; ++l) {
                const float av = ta ? a[l + (size_t)i * lda] : a[i + (size_t)l * lda];
                const float bv = tb ? b[j + (size_t)l * ldb] : b[l + (size_t)j * ldb];
                acc += (double)av * bv;
            }
            float& cv = c[i + (size_t)j * ldc];
            cv = (float)acc + (beta == 0.f ? 0.f : beta * cv);
        }
}

int main(int argc, char** argv) {
    if (argc != 2) die("usage: plan DIR");
    const std::string dir = argv[1];
    std::ifstream in(dir + "/plan.txt");
    if (!in) die("cannot read " + dir + "/plan.txt");
    Buffers bufs;
    std::string word;
    size_t count = 0;
    in >> word >> count;
    if (word != "inputs") die("plan.txt: expected `inputs`");
    for (size_t i = 0; i < count; ++i) {
        size_t n;
        in >> n;
        bufs.in.push_back(read_f32(dir + "/in" + std::to_string(i) + ".f32", n));
    }
    in >> word >> count;
    if (word != "allocs") die("plan.txt: expected `allocs`");
    for (size_t i = 0; i < count; ++i) {
        size_t n;
        in >> n;
        bufs.al.emplace_back(n, 0.f);
    }
    int steps = 0;
    while (in >> word) {
        const std::string what = "step " + std::to_string(steps++);
        if (word == "kernel") {
            Launch l;
            size_t nargs;
            in >> l.name >> l.grid.x >> l.grid.y >> l.block.x >> l.shared >> nargs;
            if (!in) die(what + ": malformed kernel line");
            auto it = kernels().find(l.name);
            if (it == kernels().end()) die(what + ": no kernel named " + l.name);
            for (size_t i = 0; i < nargs; ++i) l.args.push_back(read_arg(in, what + " (" + l.name + ")"));
            check_launch(l, it->second.max_threads);
            it->second.run(l, bufs);
        } else if (word == "gemm") {
            int ta, tb, m, n, k, lda, ldb, ldc;
            uint32_t beta_bits;
            in >> ta >> tb >> m >> n >> k >> beta_bits;
            float beta;
            memcpy(&beta, &beta_bits, 4);
            PArg a = read_arg(in, what);
            in >> lda;
            PArg b = read_arg(in, what);
            in >> ldb;
            PArg c = read_arg(in, what);
            in >> ldc;
            if (!in || a.kind != 'p' || b.kind != 'p' || c.kind != 'p') die(what + ": malformed gemm");
            if (m < 0 || n < 0 || k < 0 || lda < std::max(1, ta ? k : m) || ldb < std::max(1, tb ? n : k) ||
                ldc < std::max(1, m))
                die(what + ": gemm dimensions or leading dimensions cublasSgemm refuses");
            sgemm(ta, tb, m, n, k, region(a, bufs, what + " A"), lda, region(b, bufs, what + " B"), ldb, beta,
                  region(c, bufs, what + " C"), ldc);
        } else {
            die(what + ": unknown step " + word);
        }
    }
    for (size_t i = 0; i < bufs.al.size(); ++i) write_f32(dir + "/alloc" + std::to_string(i) + ".f32", bufs.al[i]);
    for (size_t i = 0; i < bufs.in.size(); ++i) write_f32(dir + "/in" + std::to_string(i) + ".out.f32", bufs.in[i]);
    printf("plan: %d steps\n", steps);
    return 0;
}
