/* One-grid NBV-Net inference (stride 1, eval mode) in one call; see nbv/kernels/infer.py.

   Vector width: NBV_LN float lanes, 16 where the compiler targets AVX-512 (-march=native on such
   a machine), else 8 (AVX2, and what GCC's generic vectors lower to elsewhere); -DNBV_LN=16 or 8
   forces it (the tests build both on one machine and compare the bytes).

   Convolutions: every output row is a register tile of OCB output channels x NX vectors of
   output positions (along x, or two neighbouring rows), accumulated over input channels and the
   27 taps with the weight broadcast and the input loaded straight from a zero-padded planar
   buffer; the tile sizes are chosen so that accumulators + inputs + one weight fit the 16 (AVX2)
   or 32 (AVX-512) vector registers. The 4 conv rows of a pooling window go to a small buffer,
   are max-pooled (z, y, then x pairs), get their bias and ReLU, and are written into the next
   layer's padded buffer. Fully connected layers read their input as a list of its nonzero
   entries (after ReLU most are exactly 0, whose products add exactly nothing) and weights packed
   column by column in chunks of CH = 8 vectors of outputs.

   Every output is computed by one thread in one fixed order: 1 or 2 threads give the same bytes. */
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <atomic>
#include <thread>
#if defined(__AVX2__)
#include <immintrin.h>
#endif

#ifndef NBV_LN
#if defined(__AVX512F__)
#define NBV_LN 16
#else
#define NBV_LN 8
#endif
#endif

typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));
typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));
typedef int v8i __attribute__((vector_size(32)));

template <typename V> struct Lanes;
template <> struct Lanes<v8> { typedef v8u U; enum { n = 8 }; };
template <> struct Lanes<v16> { typedef v16u U; enum { n = 16 }; };

template <typename V> static inline V ld(const float* p) {
    return *(const typename Lanes<V>::U*)p;
}
template <typename V> static inline void st(float* p, V v) { *(typename Lanes<V>::U*)p = v; }
template <typename V> static inline V vmax(V a, V b) { return a > b ? a : b; }

#if NBV_LN == 16
typedef v16 VW;   /* the wide vector of the FC layers */
#else
typedef v8 VW;
#endif
enum { LN = NBV_LN, CH = 8 * NBV_LN };

struct Barrier {
    std::atomic<int> count{0}, gen{0};
    int n;
    explicit Barrier(int n_) : n(n_) {}
    void wait() {
        if (n == 1) return;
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

/* The value in a vector register from here: GCC otherwise folds the input loads of an AVX2
   tile into every FMA that uses them (memory operands), which makes it load-bound (measured on
   a Zen 3: NBV-Net's second layer 290 us with, 560 us without). Not for 512-bit vectors, where
   the pinned copies cost register moves on the FMA ports (llvm-mca, Skylake-X: 1.8 -> 1.4 FMA
   per cycle for the second layer's tile) and embedded broadcasts keep the weights out of the
   registers. */
template <typename V> static inline void PIN(V& v) {
#if defined(__GNUC__) && defined(__AVX__)
    if constexpr (sizeof(V) == 32) __asm__("" : "+x"(v));
#endif
    (void)v;
}

/* out[o * ostride + j * jout + lane] = sum over ic, taps of w * in, for the OCB channels of w
   (w: [ic][27][OC], already offset to the block) and the NX vectors of output positions whose
   first input is in + j * jstride (P: padded side, plane = P^3). */
template <typename V, int OCB, int NX, int IC, int P, int OC>
static inline void conv_tile(const float* in, long jstride, const float* w, float* out,
                             long ostride, long jout) {
    constexpr long plane = (long)P * P * P;
    V acc[OCB][NX];
#pragma GCC unroll 32
    for (int o = 0; o < OCB; o++)
#pragma GCC unroll 4
        for (int j = 0; j < NX; j++) acc[o][j] = (V){0};
    for (int ic = 0; ic < IC; ic++) {
        const float* base = in + ic * plane;
        const float* wi = w + ic * 27 * OC;
        for (int kz = 0; kz < 3; kz++)
            for (int ky = 0; ky < 3; ky++) {
                const float* row = base + (kz * P + ky) * P;
                const float* wk = wi + (kz * 9 + ky * 3) * OC;
#pragma GCC unroll 3
                for (int kx = 0; kx < 3; kx++) {
                    V v[NX];
#pragma GCC unroll 4
                    for (int j = 0; j < NX; j++) {
                        v[j] = ld<V>(row + kx + j * jstride);
                        PIN(v[j]);
                    }
#pragma GCC unroll 32
                    for (int o = 0; o < OCB; o++) {
                        const float wv = wk[kx * OC + o];
#pragma GCC unroll 4
                        for (int j = 0; j < NX; j++) acc[o][j] += wv * v[j];
                    }
                }
            }
    }
#pragma GCC unroll 32
    for (int o = 0; o < OCB; o++)
#pragma GCC unroll 4
        for (int j = 0; j < NX; j++) st<V>(out + o * ostride + j * jout, acc[o][j]);
}

static inline v8 max4(const float* r, int D, int x) {
    return vmax(vmax(ld<v8>(r + x), ld<v8>(r + D + x)), vmax(ld<v8>(r + 2 * D + x), ld<v8>(r + 3 * D + x)));
}

static inline v8 pairmax(v8 a, v8 c) {
#if defined(__clang__)
    v8 e = __builtin_shufflevector(a, c, 0, 2, 4, 6, 8, 10, 12, 14);
    v8 o = __builtin_shufflevector(a, c, 1, 3, 5, 7, 9, 11, 13, 15);
#else
    v8 e = __builtin_shuffle(a, c, (v8i){0, 2, 4, 6, 8, 10, 12, 14});
    v8 o = __builtin_shuffle(a, c, (v8i){1, 3, 5, 7, 9, 11, 13, 15});
#endif
    return vmax(e, o);
}

/* r: the 4 conv rows (D floats each) of one pooled row of one channel -> D/2 outputs
   relu(max + bias) at dst. max and bias commute exactly (rounding is monotone). */
static inline void pool_row(const float* r, int D, float bias, float* dst) {
    const v8 zero = {0};
    if (D >= 16) {
        for (int x = 0; x < D; x += 16) {
            v8 m = pairmax(max4(r, D, x), max4(r, D, x + 8)) + bias;
            st<v8>(dst + x / 2, m > zero ? m : zero);
        }
    } else {                                  /* D == 8 */
        v8 m = pairmax(max4(r, D, 0), max4(r, D, 0)) + bias;
        m = m > zero ? m : zero;
        for (int l = 0; l < 4; l++) dst[l] = m[l];
    }
}

/* relu(maxpool2(conv3d(in, k3, s1, p1) + b)) for pooled rows r0 <= r < r1 (r = pz * D/2 + py).
   in: IC planes of P^3 (D = P - 2), zero border; w: [ic][27][OC]; out: OC planes of
   (D/2 + 2*op)^3 with op = 1 (padded for the next layer, interior written) or 0 (flat).
   XROWS: the NX vectors of a tile lie along x (D = k * NX * lanes); else they are the rows y and
   y + 1 (D = k * lanes, NX = 2). */
template <typename V, int IC, int OC, int OCB, int NX, bool XROWS, int D, int op>
__attribute__((noinline)) static void conv_pool_relu(const float* in, const float* w,
                                                     const float* b, float* out, int r0, int r1) {
    constexpr int L = Lanes<V>::n, P = D + 2, H = D / 2;
    static_assert(OC % OCB == 0, "channel blocks");
    static_assert(XROWS ? D % (NX * L) == 0 : (D % L == 0 && NX == 2), "tile shape");
    constexpr int Q = H + 2 * op;
    constexpr long oplane = (long)Q * Q * Q;
    alignas(64) float buf[OC * 4 * D];
    for (int r = r0; r < r1; r++) {
        const int pz = r / H, py = r % H;
        for (int s = 0; s < 4; s += XROWS ? 1 : 2) {
            const int z = 2 * pz + (s >> 1), y = 2 * py + (s & 1);
            const float* rowp = in + ((long)z * P + y) * P;
            for (int xv = 0; xv < D; xv += XROWS ? NX * L : L)
                for (int ob = 0; ob < OC; ob += OCB)
                    conv_tile<V, OCB, NX, IC, P, OC>(rowp + xv, XROWS ? L : P, w + ob,
                                                     buf + ob * 4 * D + s * D + xv, 4 * D,
                                                     XROWS ? L : D);
        }
        for (int o = 0; o < OC; o++)
            pool_row(buf + o * 4 * D, D, b[o],
                     out + o * oplane + ((long)(pz + op) * Q + (py + op)) * Q + op);
    }
}

/* y[c*CH ..] = act(b + sum_t val[t] * W[:, idx[t]]) for chunks c0 <= c < c1 of CH outputs;
   Wp: [chunk][K][CH] (outputs padded with zero rows), b padded likewise. */
static void fc_sparse(const float* Wp, const float* b, int K, const int* idx, const float* val,
                      int nnz, float* y, int c0, int c1, int relu) {
    constexpr int NW = CH / Lanes<VW>::n;
    const VW zero = {0};
    for (int c = c0; c < c1; c++) {
        VW acc[NW];
#pragma GCC unroll 8
        for (int i = 0; i < NW; i++) acc[i] = ld<VW>(b + c * CH + i * Lanes<VW>::n);
        const float* Wc = Wp + (long)c * K * CH;
        for (int t = 0; t < nnz; t++) {
            const float* wr = Wc + (long)idx[t] * CH;
            if (t + 8 < nnz) {        /* the column 8 inputs on: the gaps defeat the prefetcher */
                const char* q = (const char*)(Wc + (long)idx[t + 8] * CH);
                for (int i = 0; i < CH * 4; i += 64) __builtin_prefetch(q + i);
            }
            const float xv = val[t];
#pragma GCC unroll 8
            for (int i = 0; i < NW; i++) acc[i] += xv * ld<VW>(wr + i * Lanes<VW>::n);
        }
#pragma GCC unroll 8
        for (int i = 0; i < NW; i++) {
            if (relu) acc[i] = acc[i] > zero ? acc[i] : zero;
            st<VW>(y + c * CH + i * Lanes<VW>::n, acc[i]);
        }
    }
}

static inline int nonzeros(const float* x, int n, int* idx, float* val) {
    int k = 0;
    for (int j = 0; j < n; j++)
        if (x[j] != 0.0f) { idx[k] = j; val[k] = x[j]; k++; }
    return k;
}

struct Net {
    const float *w1, *b1, *w2, *b2, *w3, *b3;
    const float* fw[5];       /* [chunk][in][CH] */
    const float* fb[5];       /* padded to whole chunks */
    int fin[5], fout[5];      /* in features, out features (unpadded) */
    float *p1, *p2, *p3, *feat, *h[4];   /* workspaces; borders and padded tails stay zero */
};

static void split(int n, int t, int T, int* a, int* b) {
    *a = (int)((long)n * t / T);
    *b = (int)((long)n * (t + 1) / T);
}

static void run(const Net* net, int t, int T, Barrier* bar, float* logits) {
    int a, b;
    split(16 * 16, t, T, &a, &b);
#if NBV_LN == 16
    conv_pool_relu<v16, 1, 10, 10, 2, true, 32, 1>(net->p1, net->w1, net->b1, net->p2, a, b);
    bar->wait();
    split(8 * 8, t, T, &a, &b);
    conv_pool_relu<v16, 10, 12, 12, 2, false, 16, 1>(net->p2, net->w2, net->b2, net->p3, a, b);
    bar->wait();
    split(4 * 4, t, T, &a, &b);
    conv_pool_relu<v8, 12, 8, 8, 2, false, 8, 0>(net->p3, net->w3, net->b3, net->feat, a, b);
#else
    conv_pool_relu<v8, 1, 10, 5, 2, true, 32, 1>(net->p1, net->w1, net->b1, net->p2, a, b);
    bar->wait();
    split(8 * 8, t, T, &a, &b);
    conv_pool_relu<v8, 10, 12, 4, 2, true, 16, 1>(net->p2, net->w2, net->b2, net->p3, a, b);
    bar->wait();
    split(4 * 4, t, T, &a, &b);
    conv_pool_relu<v8, 12, 8, 4, 2, false, 8, 0>(net->p3, net->w3, net->b3, net->feat, a, b);
#endif
    bar->wait();
    int idx[2048];
    float val[2048];
    float last[CH];
    const float* x = net->feat;
    for (int l = 0; l < 5; l++) {
        float* y = l < 4 ? net->h[l] : last;
        const int K = net->fin[l], chunks = (net->fout[l] + CH - 1) / CH;
        const int nnz = nonzeros(x, K, idx, val);
        if (l == 4) {
            if (t == 0) fc_sparse(net->fw[l], net->fb[l], K, idx, val, nnz, y, 0, chunks, 0);
        } else {
            split(chunks, t, T, &a, &b);
            fc_sparse(net->fw[l], net->fb[l], K, idx, val, nnz, y, a, b, 1);
            bar->wait();
        }
        x = y;
    }
    if (t == 0) memcpy(logits, last, net->fout[4] * sizeof(float));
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

/* 32 probabilities -> their quantised values: code = rint(clip(p, 0, 1) * 254) (a NaN, which
   clip keeps and uint8 cannot hold, gives 0), value = (float)code / 254. */
#if defined(__AVX2__)
static inline void quantise_row(const double* src, float* dst) {
    const __m256d zero = _mm256_setzero_pd(), one = _mm256_set1_pd(1.0), k = _mm256_set1_pd(254.0);
    const __m128 kf = _mm_set1_ps(254.0f);
    for (int x = 0; x < 32; x += 4) {
        __m256d v = _mm256_max_pd(_mm256_loadu_pd(src + x), zero);   /* NaN -> 0 */
        v = _mm256_round_pd(_mm256_mul_pd(_mm256_min_pd(v, one), k),
                            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
        _mm_storeu_ps(dst + x, _mm_div_ps(_mm_cvtepi32_ps(_mm256_cvtpd_epi32(v)), kf));
    }
}
#else
static inline void quantise_row(const double* src, float* dst) {
    for (int x = 0; x < 32; x++) {
        const double v = src[x] > 0.0 ? (src[x] < 1.0 ? src[x] : 1.0) : 0.0;
        dst[x] = (float)(int)__builtin_rint(v * 254.0) / 254.0f;
    }
}
#endif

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
   value = (float)code / 254 (a NaN, which clip keeps and uint8 cannot hold, gives 0). */
void nbvnet_forward_prob(const Net* net, const double* prob, float* logits, int threads) {
    for (int z = 0; z < 32; z++)
        for (int y = 0; y < 32; y++)
            quantise_row(prob + (z * 32 + y) * 32, net->p1 + ((long)(z + 1) * 34 + (y + 1)) * 34 + 1);
    launch(net, logits, threads);
}

int nbvnet_net_size() { return (int)sizeof(Net); }

/* float lanes of the vectors this build uses (16: AVX-512, 8: AVX2 / generic); the FC weights
   are packed in chunks of 8 * lanes outputs. */
int nbvnet_lanes() { return NBV_LN; }

}
