// Backward of relu(max_pool3d(conv3d(x, w, b, k3, s1, p1), 2)) from the pooling positions.
//
// Only one conv output of every 2x2x2 window (its maximum) reaches the loss, and only where the
// pooled value is positive (ReLU): the conv output's gradient is at least 8x sparse. For each of
// those outputs (example b, channel o, conv position q, gradient g) the weight gradient gains
// g * the 3x3x3 x Cin input patch at q, and the input gradient gains g * w[o] over the same patch.
// Channels-last rows make both a run of 9 contiguous (kx, c) rows of 3 * Cin floats: padded to RP
// floats (a whole number of vectors), read from a zero-bordered copy of x and added into a
// zero-bordered input-gradient buffer. The pad lanes of the weight rows are zero, so the extra
// lanes add 0 to the next position's gradient; those of the weight-gradient rows are dropped.
// One call works through a range of examples in order (deterministic for a given split).
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__AVX512F__)
enum { VW = 16 };
#else
enum { VW = 8 };
#endif
typedef float vf __attribute__((vector_size(VW * 4)));
typedef float vfu __attribute__((vector_size(VW * 4), aligned(4)));

static inline vf ld(const float* p) { return *(const vfu*)p; }
static inline void st(float* p, vf v) { *(vfu*)p = v; }

extern "C" int pcb_vector_width(void) { return VW; }

/* One example: positions p (pooled, channels-last g/out/idx rows of Cout), the 9 rows of 3 x Cin
   taps of every active output. xp/dxp: (D+2, H+2, W+2, Cin) zero-bordered, slack of RP floats. */
template <int NV, bool DX>
static void one_example(const float* __restrict__ xp, float* __restrict__ dxp,
                        const float* __restrict__ wt, float* __restrict__ dwa,
                        const float* __restrict__ g, const float* __restrict__ out,
                        const int64_t* __restrict__ idx, long P, int Cout, int H, int W, int Cin,
                        double* __restrict__ db) {
    enum { RP = NV * VW };
    const long sy = (long)(W + 2) * Cin, sz = (long)(H + 2) * sy;
    for (long p = 0; p < P; p++) {
        for (int o = 0; o < Cout; o++) {
            const long k = p * Cout + o;
            const float gv = g[k];
            if (!(out[k] > 0.0f) || gv == 0.0f) continue;
            db[o] += gv;
            const long q = idx[k];
            const long qx = q % W, qy = (q / W) % H, qz = q / ((long)W * H);
            const long base = qz * sz + qy * sy + qx * Cin;
            const vf gg = (vf){} + gv;
            for (int r = 0; r < 9; r++) {
                const long off = base + (r / 3) * sz + (r % 3) * sy;
                const float* xr = xp + off;
                const float* wr = wt + ((long)o * 9 + r) * RP;
                float* dwr = dwa + ((long)o * 9 + r) * RP;
                vf xv[NV], wv[NV];
                for (int v = 0; v < NV; v++) xv[v] = ld(xr + v * VW);
                for (int v = 0; v < NV; v++) st(dwr + v * VW, ld(dwr + v * VW) + gg * xv[v]);
                if (DX) {
                    float* dxr = dxp + off;
                    for (int v = 0; v < NV; v++) wv[v] = ld(wr + v * VW);
                    for (int v = 0; v < NV; v++) st(dxr + v * VW, ld(dxr + v * VW) + gg * wv[v]);
                }
            }
        }
    }
}

template <int NV, bool DX>
static void run(const float* x, int nb, int D, int H, int W, int Cin, const float* wt, int Cout,
                const float* g, const float* out, const int64_t* idx, float* dx, double* dw,
                double* db) {
    enum { RP = NV * VW };
    const long P = (long)(D / 2) * (H / 2) * (W / 2);
    const long row = (long)W * Cin, sy = (long)(W + 2) * Cin, sz = (long)(H + 2) * sy;
    const long padn = (long)(D + 2) * sz + RP;
    const long nw = (long)Cout * 9 * RP;
    float* xp = (float*)calloc(padn, sizeof(float));
    float* dxp = DX ? (float*)malloc(padn * sizeof(float)) : nullptr;
    float* dwa = (float*)malloc(nw * sizeof(float));
    for (int b = 0; b < nb; b++) {
        const float* xb = x + (long)b * D * H * row;
        for (int z = 0; z < D; z++)
            for (int y = 0; y < H; y++)
                memcpy(xp + (z + 1) * sz + (y + 1) * sy + Cin, xb + ((long)z * H + y) * row,
                       row * sizeof(float));
        if (DX) memset(dxp, 0, padn * sizeof(float));
        memset(dwa, 0, nw * sizeof(float));
        const long k0 = (long)b * P * Cout;
        one_example<NV, DX>(xp, dxp, wt, dwa, g + k0, out + k0, idx + k0, P, Cout, H, W, Cin, db);
        for (long i = 0; i < nw; i++) dw[i] += dwa[i];
        if (DX) {
            float* dxb = dx + (long)b * D * H * row;
            for (int z = 0; z < D; z++)
                for (int y = 0; y < H; y++)
                    memcpy(dxb + ((long)z * H + y) * row, dxp + (z + 1) * sz + (y + 1) * sy + Cin,
                           row * sizeof(float));
        }
    }
    free(xp);
    free(dxp);
    free(dwa);
}

/* x (nb, D, H, W, Cin) float32; wt (Cout, 9, RP) the weights as (o, kz, ky, kx, c) rows padded
   with zeros to RP = nv * VW floats; g, out (nb, D/2, H/2, W/2, Cout) float32, idx the same
   int64 (max_pool3d's flat conv positions); dx (nb, D, H, W, Cin) or null (no input gradient);
   dw (Cout, 9, RP), db (Cout) float64, added to. Returns 0, or -1 for an unsupported nv. */
extern "C" int pcb_backward(const float* x, int nb, int D, int H, int W, int Cin, const float* wt,
                            int Cout, int nv, const float* g, const float* out,
                            const int64_t* idx, float* dx, double* dw, double* db) {
#define PCB_CASE(N)                                                                    \
    case N:                                                                            \
        if (dx) run<N, true>(x, nb, D, H, W, Cin, wt, Cout, g, out, idx, dx, dw, db);  \
        else run<N, false>(x, nb, D, H, W, Cin, wt, Cout, g, out, idx, dx, dw, db);    \
        return 0;
    switch (nv) {
        PCB_CASE(1)
        PCB_CASE(2)
        PCB_CASE(3)
        PCB_CASE(4)
        PCB_CASE(5)
        PCB_CASE(6)
        PCB_CASE(7)
        PCB_CASE(8)
        default:
            return -1;
    }
#undef PCB_CASE
}
