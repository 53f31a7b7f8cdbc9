// The CUDA kernels of crates/model/src/ops/cuda, run on the CPU through emu.h, against plain
// sequential references that follow the CPU ops of crates/model/src/ops line by line (whose own
// tests check them against autograd and finite differences). Built and run by
// crates/model/tests/cuda_emulation.rs (needs only g++ with C++20); prints one line per check
// and exits 1 on the first mismatch.
#include <math.h>

#include <cstdio>
#include <cstdlib>
#include <random>
#include <string>
#include <vector>

#include "emu.h"

#include "../../src/ops/cuda/adamw.cu"
#include "../../src/ops/cuda/conv.cu"
#include "../../src/ops/cuda/gelu.cu"
#include "../../src/ops/cuda/linear.cu"
#include "../../src/ops/cuda/norm.cu"
#include "../../src/ops/cuda/scan.cu"
#include "../../src/ops/cuda/softmax.cu"

using Vec = std::vector<float>;

static std::mt19937 rng(7);

static Vec randn(size_t n, float scale = 1.f, float shift = 0.f) {
    std::normal_distribution<float> d(0.f, 1.f);
    Vec v(n);
    for (auto& x : v) x = shift + scale * d(rng);
    return v;
}

static int failures = 0;

// max |got − want| / max(1, max |want|) ≤ tol.
static void check(const std::string& name, const Vec& got, const Vec& want, float tol = 1e-5f) {
    float diff = 0.f, scale = 1.f;
    bool same_size = got.size() == want.size();
    for (size_t i = 0; same_size && i < got.size(); ++i) {
        float d = fabsf(got[i] - want[i]);
        if (!(d <= diff)) diff = d;  // NaN propagates
        scale = fmaxf(scale, fabsf(want[i]));
    }
    const bool ok = same_size && diff / scale <= tol;
    printf("%s %s: %.2e\n", ok ? "ok  " : "FAIL", name.c_str(), same_size ? diff / scale : INFINITY);
    if (!ok) ++failures;
}

static float softplus_ref(float x) { return fmaxf(x, 0.f) + log1pf(expf(-fabsf(x))); }
static float sigmoid_ref(float x) { return 1.f / (1.f + expf(-x)); }

// ---- selective scan (ops/scan.rs) ----

struct ScanCase {
    int b, l, d, n;
    Vec in3, g, ad, bc;  // [u|dt|z] (B,L,3D), ∂y (B,L,D), [A|D] (D,N+1), [B|C] (B,L,2N)
};

static ScanCase scan_case(int b, int l, int d, int n) {
    ScanCase c{b, l, d, n, {}, randn((size_t)b * l * d), {}, randn((size_t)b * l * 2 * n)};
    c.in3.resize((size_t)b * l * 3 * d);
    for (size_t r = 0; r < (size_t)b * l; ++r)
        for (int k = 0; k < d; ++k) {
            c.in3[r * 3 * d + k] = randn(1)[0];
            c.in3[r * 3 * d + d + k] = randn(1, 1.f, -1.f)[0];
            c.in3[r * 3 * d + 2 * d + k] = randn(1, 1.5f)[0];
        }
    c.ad.resize((size_t)d * (n + 1));
    std::uniform_real_distribution<float> u(0.5f, 3.f);
    for (int k = 0; k < d; ++k) {
        for (int s = 0; s < n; ++s) c.ad[k * (n + 1) + s] = -u(rng);
        c.ad[k * (n + 1) + n] = randn(1, 0.5f, 1.f)[0];
    }
    return c;
}

// Forward and backward of one (batch, channel) at a time, as the CPU op's block loops.
static void scan_ref(const ScanCase& c, Vec& y, Vec& out) {
    const int B = c.b, L = c.l, D = c.d, N = c.n;
    y.assign((size_t)B * L * D, 0.f);
    out.assign((size_t)B * L * 3 * D + (size_t)D * (N + 1) + (size_t)B * L * 2 * N, 0.f);
    float* d_in = out.data();
    float* d_ad = d_in + (size_t)B * L * 3 * D;
    float* d_bc = d_ad + (size_t)D * (N + 1);
    for (int b = 0; b < B; ++b)
        for (int k = 0; k < D; ++k) {
            auto at = [&](int t, int part) { return c.in3[((size_t)b * L + t) * 3 * D + part * D + k]; };
            auto bct = [&](int t) { return &c.bc[((size_t)b * L + t) * 2 * N]; };
            const float* a = &c.ad[(size_t)k * (N + 1)];
            const float dskip = a[N];
            Vec hs_flat((size_t)(L + 1) * N, 0.f);  // hs(t)[s]: the state after step t − 1
            auto hs = [&](int t) { return &hs_flat[(size_t)t * N]; };
            for (int t = 0; t < L; ++t) {
                const float delta = softplus_ref(at(t, 1)), x = at(t, 0), z = at(t, 2);
                float acc = dskip * x;
                for (int s = 0; s < N; ++s) {
                    hs(t + 1)[s] = expf(delta * a[s]) * hs(t)[s] + delta * x * bct(t)[s];
                    acc += bct(t)[N + s] * hs(t + 1)[s];
                }
                y[((size_t)b * L + t) * D + k] = acc * z * sigmoid_ref(z);
            }
            Vec dh(N, 0.f);
            float dd = 0.f;
            Vec da(N, 0.f);
            for (int t = L - 1; t >= 0; --t) {
                const float delta = softplus_ref(at(t, 1)), x = at(t, 0), z = at(t, 2);
                const float g_out = c.g[((size_t)b * L + t) * D + k];
                float y_pre = dskip * x;
                for (int s = 0; s < N; ++s) y_pre += bct(t)[N + s] * hs(t + 1)[s];
                const float sz = sigmoid_ref(z);
                const float gy = g_out * z * sz, d_z = g_out * y_pre * sz * (1.f + z * (1.f - sz));
                dd += gy * x;
                float d_x = gy * dskip, d_delta = 0.f;
                for (int s = 0; s < N; ++s) {
                    const float decay = expf(delta * a[s]), bs = bct(t)[s], cs = bct(t)[N + s];
                    const float gc = dh[s] + gy * cs, g_decay = gc * hs(t)[s] * decay;
                    d_delta += g_decay * a[s] + gc * bs * x;
                    da[s] += g_decay * delta;
                    d_x += gc * delta * bs;
                    dh[s] = gc * decay;
                    d_bc[((size_t)b * L + t) * 2 * N + s] += gc * delta * x;
                    d_bc[((size_t)b * L + t) * 2 * N + N + s] += gy * hs(t + 1)[s];
                }
                float* o = d_in + ((size_t)b * L + t) * 3 * D;
                o[k] = d_x;
                o[D + k] = d_delta * sigmoid_ref(at(t, 1));
                o[2 * D + k] = d_z;
            }
            for (int s = 0; s < N; ++s) d_ad[(size_t)k * (N + 1) + s] += da[s];
            d_ad[(size_t)k * (N + 1) + N] += dd;
        }
}

static void test_scan(int B, int L, int D, int N) {
    ScanCase c = scan_case(B, L, D, N);
    Vec y_ref, out_ref;
    scan_ref(c, y_ref, out_ref);
    const int nmax = N <= 8 ? 8 : N <= 16 ? 16 : N <= 32 ? 32 : 64;
    dim3 grid{(unsigned)((D + 127) / 128), (unsigned)B, 1}, block{128, 1, 1};
    Vec y((size_t)B * L * D, 0.f);
    emu_launch(grid, block, 64 * 2 * N * sizeof(float), [&] {
        switch (nmax) {
            case 8: selective_scan_fwd_8(c.in3.data(), c.ad.data(), c.bc.data(), y.data(), L, D, N); break;
            case 16: selective_scan_fwd_16(c.in3.data(), c.ad.data(), c.bc.data(), y.data(), L, D, N); break;
            case 32: selective_scan_fwd_32(c.in3.data(), c.ad.data(), c.bc.data(), y.data(), L, D, N); break;
            default: selective_scan_fwd_64(c.in3.data(), c.ad.data(), c.bc.data(), y.data(), L, D, N);
        }
    });
    const std::string tag = "B=" + std::to_string(B) + " L=" + std::to_string(L) + " D=" + std::to_string(D) +
                            " N=" + std::to_string(N);
    check("selective_scan_fwd " + tag, y, y_ref);
    Vec in4((size_t)B * L * 4 * D);
    for (size_t r = 0; r < (size_t)B * L; ++r) {
        for (int k = 0; k < 3 * D; ++k) in4[r * 4 * D + k] = c.in3[r * 3 * D + k];
        for (int k = 0; k < D; ++k) in4[r * 4 * D + 3 * D + k] = c.g[r * D + k];
    }
    Vec out(out_ref.size(), 0.f);
    const int chunks = (L + 15) / 16;
    Vec ckpt((size_t)B * chunks * N * D + 1, 0.f);
    emu_launch(grid, block, 0, [&] {
        switch (nmax) {
            case 8: selective_scan_bwd_8(in4.data(), c.ad.data(), c.bc.data(), out.data(), ckpt.data(), B, L, D, N); break;
            case 16: selective_scan_bwd_16(in4.data(), c.ad.data(), c.bc.data(), out.data(), ckpt.data(), B, L, D, N); break;
            case 32: selective_scan_bwd_32(in4.data(), c.ad.data(), c.bc.data(), out.data(), ckpt.data(), B, L, D, N); break;
            default: selective_scan_bwd_64(in4.data(), c.ad.data(), c.bc.data(), out.data(), ckpt.data(), B, L, D, N);
        }
    });
    check("selective_scan_bwd " + tag, out, out_ref, 1e-4f);
}

// ---- causal conv (ops/conv.rs) ----

static void test_conv(int B, int L, int D, int K, int wide) {
    // x is channels [2, 2 + D) of a (B, L, wide) tensor: offset 2, row stride wide.
    Vec xw = randn((size_t)B * L * wide), wb = randn((size_t)D * (K + 1)), g = randn((size_t)B * L * D);
    const size_t bs = (size_t)L * wide, rs = wide;
    const float* x = xw.data() + 2;
    auto xat = [&](int b, int t, int c) { return x[b * bs + t * rs + c]; };
    Vec y_ref((size_t)B * L * D), pre((size_t)B * L * D), out_ref((size_t)B * L * D + (size_t)D * (K + 1), 0.f);
    for (int b = 0; b < B; ++b)
        for (int t = 0; t < L; ++t)
            for (int c = 0; c < D; ++c) {
                float p = wb[c * (K + 1) + K];
                for (int j = 0; j < K; ++j)
                    if (t + j - (K - 1) >= 0) p += wb[c * (K + 1) + j] * xat(b, t + j - (K - 1), c);
                const size_t i = ((size_t)b * L + t) * D + c;
                pre[i] = p;
                y_ref[i] = p * sigmoid_ref(p);
            }
    Vec gp((size_t)B * L * D);
    float* dwb = out_ref.data() + (size_t)B * L * D;
    for (size_t i = 0; i < gp.size(); ++i) {
        const float s = sigmoid_ref(pre[i]);
        gp[i] = g[i] * s * (1.f + pre[i] * (1.f - s));
    }
    for (int b = 0; b < B; ++b)
        for (int t = 0; t < L; ++t)
            for (int c = 0; c < D; ++c) {
                const float v = gp[((size_t)b * L + t) * D + c];
                dwb[c * (K + 1) + K] += v;
                for (int j = 0; j < K; ++j)
                    if (t + j - (K - 1) >= 0) dwb[c * (K + 1) + j] += v * xat(b, t + j - (K - 1), c);
                for (int j = 0; j < K; ++j)  // dx[b, s] += w_j · g_pre[b, s + K − 1 − j]
                    if (t - (K - 1) + j >= 0) out_ref[((size_t)b * L + t - (K - 1) + j) * D + c] += wb[c * (K + 1) + j] * v;
            }
    const size_t n = (size_t)B * L * D;
    Vec y(n, 0.f);
    auto blocks = [](size_t n) { return (unsigned)std::min<size_t>((n + 255) / 256, 1 << 16); };
    emu_launch({blocks(n), 1, 1}, {256, 1, 1}, 0, [&] { causal_conv_fwd(x, bs, rs, wb.data(), y.data(), B, L, D, K); });
    const std::string tag = "B=" + std::to_string(B) + " L=" + std::to_string(L) + " D=" + std::to_string(D);
    check("causal_conv_fwd " + tag, y, y_ref);
    Vec out(out_ref.size(), 0.f), g_pre(n, 0.f);
    emu_launch({(unsigned)((D + 255) / 256), (unsigned)((B * L + 255) / 256), 1}, {256, 1, 1}, 0, [&] {
        causal_conv_bwd_wb(x, bs, rs, wb.data(), g.data(), g_pre.data(), out.data() + n, B, L, D, K, 256);
    });
    emu_launch({blocks(n), 1, 1}, {256, 1, 1}, 0, [&] { causal_conv_bwd_dx(wb.data(), g_pre.data(), out.data(), B, L, D, K); });
    check("causal_conv_bwd " + tag, out, out_ref, 1e-4f);
}

// ---- LayerNorm, RMSNorm (ops/norm.rs) ----

static void test_norms(int rows, int dim) {
    const float eps = 1e-5f;
    Vec x = randn((size_t)rows * dim, 2.f, 0.7f), w = randn(dim, 0.3f, 1.f), b = randn(dim, 0.3f), g = randn((size_t)rows * dim);
    Vec ln_ref(x.size()), ln_bwd_ref(x.size() + 2 * dim, 0.f), rms_ref(x.size()), rms_bwd_ref(x.size() + dim, 0.f);
    for (int r = 0; r < rows; ++r) {
        const float* xr = &x[(size_t)r * dim];
        const float* gr = &g[(size_t)r * dim];
        float mean = 0.f, var = 0.f, ms = 0.f;
        for (int i = 0; i < dim; ++i) mean += xr[i];
        mean /= dim;
        for (int i = 0; i < dim; ++i) var += (xr[i] - mean) * (xr[i] - mean), ms += xr[i] * xr[i];
        const float rstd = 1.f / sqrtf(var / dim + eps), rr = 1.f / sqrtf(ms / dim + eps);
        float sgw = 0.f, sgwx = 0.f, sr = 0.f;
        for (int i = 0; i < dim; ++i) {
            const float xh = (xr[i] - mean) * rstd;
            ln_ref[(size_t)r * dim + i] = xh * w[i] + b[i];
            rms_ref[(size_t)r * dim + i] = xr[i] * rr * w[i];
            sgw += gr[i] * w[i];
            sgwx += gr[i] * w[i] * xh;
            sr += gr[i] * w[i] * xr[i] * rr;
            ln_bwd_ref[x.size() + i] += gr[i] * xh;
            ln_bwd_ref[x.size() + dim + i] += gr[i];
            rms_bwd_ref[x.size() + i] += gr[i] * xr[i] * rr;
        }
        for (int i = 0; i < dim; ++i) {
            const float xh = (xr[i] - mean) * rstd;
            ln_bwd_ref[(size_t)r * dim + i] = rstd * (gr[i] * w[i] - sgw / dim - xh * sgwx / dim);
            rms_bwd_ref[(size_t)r * dim + i] = rr * (gr[i] * w[i] - xr[i] * rr * sr / dim);
        }
    }
    const dim3 warps{(unsigned)((rows + 3) / 4), 1, 1}, block{128, 1, 1};
    const dim3 cols{(unsigned)((dim + 255) / 256), (unsigned)((rows + 255) / 256), 1};
    const std::string tag = std::to_string(rows) + "×" + std::to_string(dim);
    Vec y(x.size(), 0.f), out(ln_bwd_ref.size(), 0.f), stats(2 * rows, 0.f);
    emu_launch(warps, block, 0, [&] { layer_norm_fwd(x.data(), w.data(), b.data(), y.data(), rows, dim, eps); });
    check("layer_norm_fwd " + tag, y, ln_ref);
    emu_launch(warps, block, 0, [&] { layer_norm_bwd_dx(x.data(), w.data(), g.data(), out.data(), stats.data(), rows, dim, eps); });
    emu_launch(cols, {256, 1, 1}, 0, [&] { layer_norm_bwd_wb(x.data(), g.data(), stats.data(), out.data(), rows, dim, 256); });
    check("layer_norm_bwd " + tag, out, ln_bwd_ref, 1e-4f);
    Vec y2(x.size(), 0.f), out2(rms_bwd_ref.size(), 0.f);
    emu_launch(warps, block, 0, [&] { rms_norm_fwd(x.data(), w.data(), y2.data(), rows, dim, eps); });
    check("rms_norm_fwd " + tag, y2, rms_ref);
    emu_launch(warps, block, 0, [&] { rms_norm_bwd_dx(x.data(), w.data(), g.data(), out2.data(), stats.data(), rows, dim, eps); });
    emu_launch(cols, {256, 1, 1}, 0, [&] { rms_norm_bwd_w(x.data(), g.data(), stats.data(), out2.data(), rows, dim, 256); });
    check("rms_norm_bwd " + tag, out2, rms_bwd_ref, 1e-4f);
}

// ---- softmax (ops/softmax.rs) ----

static void test_softmax(int rows, int dim) {
    Vec x = randn((size_t)rows * dim, 3.f), g = randn((size_t)rows * dim), y_ref(x.size()), dx_ref(x.size());
    for (int r = 0; r < rows; ++r) {
        float m = -INFINITY, s = 0.f, dot = 0.f;
        for (int i = 0; i < dim; ++i) m = fmaxf(m, x[(size_t)r * dim + i]);
        for (int i = 0; i < dim; ++i) s += expf(x[(size_t)r * dim + i] - m);
        for (int i = 0; i < dim; ++i) y_ref[(size_t)r * dim + i] = expf(x[(size_t)r * dim + i] - m) / s;
        for (int i = 0; i < dim; ++i) dot += y_ref[(size_t)r * dim + i] * g[(size_t)r * dim + i];
        for (int i = 0; i < dim; ++i) dx_ref[(size_t)r * dim + i] = y_ref[(size_t)r * dim + i] * (g[(size_t)r * dim + i] - dot);
    }
    const dim3 warps{(unsigned)((rows + 3) / 4), 1, 1}, block{128, 1, 1};
    const std::string tag = std::to_string(rows) + "×" + std::to_string(dim);
    Vec y(x.size(), 0.f), dx(x.size(), 0.f);
    emu_launch(warps, block, 0, [&] { softmax_fwd(x.data(), y.data(), rows, dim); });
    check("softmax_fwd " + tag, y, y_ref);
    emu_launch(warps, block, 0, [&] { softmax_bwd(y_ref.data(), g.data(), dx.data(), rows, dim); });
    check("softmax_bwd " + tag, dx, dx_ref);
}

// ---- GELU (ops/gelu.rs), in double precision for the reference ----

static void test_gelu(size_t n) {
    Vec x = randn(n, 3.f), g = randn(n), y_ref(n), dx_ref(n);
    for (size_t i = 0; i < n; ++i) {
        const double v = x[i], cdf = 0.5 * (1.0 + erf(v / sqrt(2.0))), pdf = exp(-0.5 * v * v) / sqrt(2.0 * M_PI);
        y_ref[i] = (float)(v * cdf);
        dx_ref[i] = (float)(g[i] * (cdf + v * pdf));
    }
    // Fewer threads than elements: the grid-stride loop covers the rest.
    const dim3 grid{(unsigned)((n + 1023) / 1024), 1, 1}, block{256, 1, 1};
    Vec y(n, 0.f), dx(n, 0.f);
    emu_launch(grid, block, 0, [&] { gelu_fwd(x.data(), y.data(), n); });
    check("gelu_fwd " + std::to_string(n), y, y_ref);
    emu_launch(grid, block, 0, [&] { gelu_bwd(x.data(), g.data(), dx.data(), n); });
    check("gelu_bwd " + std::to_string(n), dx, dx_ref);
}

// ---- AdamW (train/src/adamw.rs) and the linear's bias helpers (ops/linear.rs) ----

static void test_adamw_and_linear() {
    const size_t n = 1000;
    Vec p = randn(n), g = randn(n), m = randn(n, 0.1f), v = randn(n, 0.1f);
    for (auto& x : v) x = fabsf(x);
    Vec p_ref = p, m_ref = m, v_ref = v;
    const float lr = 1e-2f, b1 = 0.9f, b2 = 0.999f, eps = 1e-8f, decay = 0.999f, bias1 = 0.19f, bias2 = 0.002f, scale = 0.5f;
    for (size_t i = 0; i < n; ++i) {
        const float gi = g[i] * scale;
        m_ref[i] = b1 * m_ref[i] + (1 - b1) * gi;
        v_ref[i] = b2 * v_ref[i] + (1 - b2) * gi * gi;
        p_ref[i] = p_ref[i] * decay - lr * (m_ref[i] / bias1) / (sqrtf(v_ref[i] / bias2) + eps);
    }
    emu_launch({4, 1, 1}, {256, 1, 1}, 0, [&] {
        adamw_update(p.data(), g.data(), m.data(), v.data(), n, lr, b1, b2, eps, decay, bias1, bias2, scale);
    });
    check("adamw_update parameters", p, p_ref);
    check("adamw_update moments", m, m_ref);
    const size_t rows = 300;
    const int out = 37;
    Vec bias = randn(out), yb(rows * out, 0.f), yb_ref(rows * out), gy = randn(rows * out), db(out, 0.f), db_ref(out, 0.f);
    for (size_t r = 0; r < rows; ++r)
        for (int j = 0; j < out; ++j) yb_ref[r * out + j] = bias[j], db_ref[j] += gy[r * out + j];
    emu_launch({8, 1, 1}, {256, 1, 1}, 0, [&] { linear_bias_rows(bias.data(), yb.data(), rows, out); });
    check("linear_bias_rows", yb, yb_ref);
    emu_launch({1, 2, 1}, {256, 1, 1}, 0, [&] { linear_bias_grad(gy.data(), db.data(), rows, out, 256); });
    check("linear_bias_grad", db, db_ref, 1e-5f);
}

int main() {
    // Channels past a block (150 = 128 + 22), sequences past a chunk (70 > 64 and 16·4), every
    // state bound, and a batch of several.
    test_scan(2, 70, 150, 5);
    test_scan(1, 33, 40, 16);
    test_scan(3, 17, 64, 20);
    test_scan(1, 9, 32, 40);
    test_conv(3, 21, 6, 4, 10);
    test_conv(2, 100, 300, 4, 300 + 4);
    test_norms(15, 17);
    test_norms(300, 1152);
    test_softmax(13, 33);
    test_softmax(9, 272);
    test_gelu(1);
    test_gelu(5000);
    test_adamw_and_linear();
    if (failures) {
        printf("%d checks failed\n", failures);
        return 1;
    }
    printf("all checks passed\n");
    return 0;
}
