#include <math.h>
#include <stdint.h>
#include <string.h>
#include <atomic>
#include <thread>

typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));
typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));

static inline v16 ld(const float* p, v16*) { return *(const v16u*)p; }
static inline v8 ld(const float* p, v8*) { return *(const v8u*)p; }
static inline v16 vmax(v16 a, v16 b) { return a > b ? a : b; }
static inline v8 vmax(v8 a, v8 b) { return a > b ? a : b; }

struct Barrier {
    std::atomic<int> count{0}, gen{0};
    int n;
    explicit Barrier(int n_) : n(n_) {}
    void wait() {
        const int g = gen.load(std::memory_order_acquire);
        if (count.fetch_add(1, std::memory_order_acq_rel) + 1 == n) {
            count.store(0, std::memory_order_relaxed);
            gen.fetch_add(1, std::memory_order_release);
        } else {
            /* spin briefly (layers take tens of microseconds), then yield the core: a
               descheduled partner (a loaded machine) must not be waited for by spinning */
            for (int i = 0; gen.load(std::memory_order_acquire) == g; i++) {
#if defined(__x86_64__) || defined(__i386__)
                if (i < 4000) __builtin_ia32_pause();
                else std::this_thread::yield();
#else
                std::this_thread::yield();
#endif
            }
        }
    }
};

/* relu(maxpool2(conv3d(in, k3, s1, p1) + b)) for pooled rows r0 <= r < r1 (r = pz * D/2 + py).
   in: IC planes of (D+2)^3, zero border; w: [ic][27][OC]; out: OC planes of (D/2 + 2*op)^3 with
   op = 1 (padded for the next layer, interior written) or 0 (flat). D = NV * lanes of V. */
template <typename V, int NV, int OC>
static void conv_pool_relu(const float* in, int IC, const float* w, const float* b, float* out,
                           int op, int r0, int r1) {
    constexpr int LN = sizeof(V) / sizeof(float), D = NV * LN, P = D + 2, H = D / 2;
    const int Q = H + 2 * op;
    const long plane = (long)P * P * P, oplane = (long)Q * Q * Q;
    for (int r = r0; r < r1; r++) {
        const int pz = r / H, py = r % H;
        V m[OC][NV];
        for (int s = 0; s < 4; s++) {
            const int z = 2 * pz + (s >> 1), y = 2 * py + (s & 1);
            V acc[OC][NV];
            for (int o = 0; o < OC; o++)
                for (int j = 0; j < NV; j++) acc[o][j] = (V){0};
            for (int ic = 0; ic < IC; ic++) {
                const float* base = in + ic * plane + ((long)z * P + y) * P;
                const float* wi = w + ic * 27 * OC;
                for (int kz = 0; kz < 3; kz++)
                    for (int ky = 0; ky < 3; ky++) {
                        const float* row = base + (kz * P + ky) * P;
                        const float* wk = wi + (kz * 9 + ky * 3) * OC;
#pragma GCC unroll 3
                        for (int kx = 0; kx < 3; kx++) {
                            V v[NV];
                            for (int j = 0; j < NV; j++) v[j] = ld(row + kx + j * LN, (V*)0);
                            for (int o = 0; o < OC; o++) {
                                const float wv = wk[kx * OC + o];
                                for (int j = 0; j < NV; j++) acc[o][j] += wv * v[j];
                            }
                        }
                    }
            }
            for (int o = 0; o < OC; o++)
                for (int j = 0; j < NV; j++) m[o][j] = s ? vmax(m[o][j], acc[o][j]) : acc[o][j];
        }
        for (int o = 0; o < OC; o++) {
            float* dst = out + o * oplane + ((long)(pz + op) * Q + (py + op)) * Q + op;
            float t[D];
            for (int j = 0; j < NV; j++)
                for (int l = 0; l < LN; l++) t[j * LN + l] = m[o][j][l];
            for (int px = 0; px < H; px++) {
                const float a = t[2 * px], c = t[2 * px + 1];
                const float v = (a > c ? a : c) + b[o];
                dst[px] = v > 0.0f ? v : 0.0f;
            }
        }
    }
}

/* y[o] = act(b[o] + W[o, :] . x) for o0 <= o < o1; W rows padded to K (a multiple of 16). */
static void gemv(const float* W, const float* b, const float* x, int K, float* y, int o0, int o1,
                 int relu) {
    int o = o0;
    for (; o + 4 <= o1; o += 4) {
        v16 a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0}, c0 = {0}, c1 = {0}, c2 = {0}, c3 = {0};
        const float *w0 = W + (long)o * K, *w1 = w0 + K, *w2 = w1 + K, *w3 = w2 + K;
        int k = 0;
        for (; k + 32 <= K; k += 32) {
            const v16 xa = ld(x + k, (v16*)0), xb = ld(x + k + 16, (v16*)0);
            a0 += ld(w0 + k, (v16*)0) * xa; c0 += ld(w0 + k + 16, (v16*)0) * xb;
            a1 += ld(w1 + k, (v16*)0) * xa; c1 += ld(w1 + k + 16, (v16*)0) * xb;
            a2 += ld(w2 + k, (v16*)0) * xa; c2 += ld(w2 + k + 16, (v16*)0) * xb;
            a3 += ld(w3 + k, (v16*)0) * xa; c3 += ld(w3 + k + 16, (v16*)0) * xb;
        }
        for (; k < K; k += 16) {
            const v16 xa = ld(x + k, (v16*)0);
            a0 += ld(w0 + k, (v16*)0) * xa; a1 += ld(w1 + k, (v16*)0) * xa;
            a2 += ld(w2 + k, (v16*)0) * xa; a3 += ld(w3 + k, (v16*)0) * xa;
        }
        v16 s[4] = {a0 + c0, a1 + c1, a2 + c2, a3 + c3};
        for (int i = 0; i < 4; i++) {
            float t = b[o + i];
            for (int l = 0; l < 16; l++) t += s[i][l];
            y[o + i] = (relu && t < 0.0f) ? 0.0f : t;
        }
    }
    for (; o < o1; o++) {
        v16 a = {0};
        const float* wr = W + (long)o * K;
        for (int k = 0; k < K; k += 16) a += ld(wr + k, (v16*)0) * ld(x + k, (v16*)0);
        float t = b[o];
        for (int l = 0; l < 16; l++) t += a[l];
        y[o] = (relu && t < 0.0f) ? 0.0f : t;
    }
}

struct Net {
    const float *w1, *b1, *w2, *b2, *w3, *b3;
    const float* fw[5];
    const float* fb[5];
    int fin[5], fout[5];      /* fin padded to a multiple of 16 */
    float *p1, *p2, *p3, *feat, *h[4];   /* workspaces; borders and tails stay zero */
};

static void split(int n, int t, int T, int* a, int* b) {
    *a = (int)((long)n * t / T);
    *b = (int)((long)n * (t + 1) / T);
}

static void run(const Net* net, int t, int T, Barrier* bar, float* logits) {
    int a, b;
    split(16 * 16, t, T, &a, &b);
    conv_pool_relu<v16, 2, 10>(net->p1, 1, net->w1, net->b1, net->p2, 1, a, b);
    bar->wait();
    split(8 * 8, t, T, &a, &b);
    conv_pool_relu<v16, 1, 12>(net->p2, 10, net->w2, net->b2, net->p3, 1, a, b);
    bar->wait();
    split(4 * 4, t, T, &a, &b);
    conv_pool_relu<v8, 1, 8>(net->p3, 12, net->w3, net->b3, net->feat, 0, a, b);
    bar->wait();
    const float* x = net->feat;
    for (int l = 0; l < 5; l++) {
        float* y = l < 4 ? net->h[l] : logits;
        const int n = net->fout[l];
        if (n >= 64) {
            split(n / 4, t, T, &a, &b);
            gemv(net->fw[l], net->fb[l], x, net->fin[l], y, 4 * a, b == n / 4 ? n : 4 * b, l < 4);
            bar->wait();
        } else {
            if (t == 0) gemv(net->fw[l], net->fb[l], x, net->fin[l], y, 0, n, l < 4);
            bar->wait();
        }
        x = y;
    }
}

/* Runs the net on 1 or 2 threads (this one and one std::thread) once p1 holds the input. */
static void launch(const Net* net, float* logits, int threads) {
    const int T = threads < 1 ? 1 : (threads > 2 ? 2 : threads);
    Barrier bar(T);
    if (T == 1) { run(net, 0, 1, &bar, logits); return; }
    std::thread th(run, net, 1, T, &bar, logits);
    run(net, 0, T, &bar, logits);
    th.join();
}

extern "C" {

/* grid: 32^3 floats (z, y, x); fills the padded input buffer, runs the net on `threads`. */
void nbvnet_forward(const Net* net, const float* grid, float* logits, int threads) {
    for (int z = 0; z < 32; z++)
        for (int y = 0; y < 32; y++)
            memcpy(net->p1 + ((long)(z + 1) * 34 + (y + 1)) * 34 + 1, grid + (z * 32 + y) * 32,
                   32 * sizeof(float));
    launch(net, logits, threads);
}

/* The same from occupancy probabilities (float64), quantised on the way in exactly as the
   training data are (nbv.shards.quantise then dequantise): code = rint(clip(p, 0, 1) * 254),
   value = (float)code / 254. */
void nbvnet_forward_prob(const Net* net, const double* prob, float* logits, int threads) {
    for (int z = 0; z < 32; z++)
        for (int y = 0; y < 32; y++) {
            float* dst = net->p1 + ((long)(z + 1) * 34 + (y + 1)) * 34 + 1;
            const double* src = prob + (z * 32 + y) * 32;
            for (int x = 0; x < 32; x++) {
                const double v = src[x] < 0.0 ? 0.0 : (src[x] > 1.0 ? 1.0 : src[x]);
                dst[x] = (float)(uint8_t)nearbyint(v * 254.0) / 254.0f;
            }
        }
    launch(net, logits, threads);
}

int nbvnet_net_size() { return (int)sizeof(Net); }

}
