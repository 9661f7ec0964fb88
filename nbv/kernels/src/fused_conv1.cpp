// C++ with GCC/Clang vector extensions. A row of 16 pooled x positions is NH vectors of VW
// floats: one AVX-512 register (VW 16), or two AVX2 registers (VW 8) each worked on alone, so
// that the live vectors of a block fit the 16 registers instead of spilling to the stack. Every
// lane sees the same operations in the same order whatever VW and the blocks: the same bits.
// Requires W == 32 (the grids' size).
#include <stdint.h>
#include <string.h>
#include <math.h>

#if defined(__AVX512F__)
enum { VW = 16 };
#else
enum { VW = 8 };
#endif
typedef float vf __attribute__((vector_size(VW * 4)));
typedef float vfu __attribute__((vector_size(VW * 4), aligned(4)));
typedef int32_t vi __attribute__((vector_size(VW * 4)));
enum { W = 32, W2 = 16, L = 17, NH = W2 / VW };

/* Channels per block of the forward: fwd_row<CC> keeps 3 x CC vectors live (sum, maximum, its
   position), 30 of AVX-512's 32 registers at 10; 12 of AVX2's 16 at 4. The backward keeps CC
   sums live and takes 10 (AVX2: 10 of 16). */
#ifndef NBV_CONV1_BLOCK
#if defined(__AVX512F__)
#define NBV_CONV1_BLOCK 10
#else
#define NBV_CONV1_BLOCK 4
#endif
#endif
enum { CB = NBV_CONV1_BLOCK };

static inline vf loadu(const float* p) { return *(const vfu*)p; }

/* buf[(dz*4+dy)*2+e][j]: padded input row (z = 2pz-1+dz, y = 2py-1+dy) at padded x = 2j+e */
static void build_buf(const float* xb, int D, int H, int pz, int py, float* buf) {
    for (int dz = 0; dz < 4; dz++) {
        const int z = 2 * pz - 1 + dz;
        for (int dy = 0; dy < 4; dy++) {
            const int y = 2 * py - 1 + dy;
            float* e0 = buf + ((dz * 4 + dy) * 2 + 0) * L;
            float* e1 = buf + ((dz * 4 + dy) * 2 + 1) * L;
            if (z < 0 || z >= D || y < 0 || y >= H) {
                memset(e0, 0, sizeof(float) * L);
                memset(e1, 0, sizeof(float) * L);
                continue;
            }
            const float* row = xb + ((long)z * H + y) * W;
            e0[0] = 0.0f;
            for (int j = 1; j < L; j++) e0[j] = row[2 * j - 1];
            for (int j = 0; j < W2; j++) e1[j] = row[2 * j];
            e1[W2] = 0.0f;
        }
    }
}

static int OFF[8][27];
static void init_off() {
    static int done = 0;
    if (done) return;
    for (int s = 0; s < 8; s++) {
        const int sz = s >> 2, sy = (s >> 1) & 1, sx = s & 1;
        for (int t = 0; t < 27; t++) {
            const int tz = t / 9, ty = (t / 3) % 3, tx = t % 3, u = sx + tx;
            OFF[s][t] = (((sz + tz) * 4 + (sy + ty)) * 2 + (u & 1)) * L + (u >> 1);
        }
    }
    done = 1;
}

/* One pooled row (b, pz, py), lanes h*VW.. of it: the 8 sub-positions x 27 taps for CC
   channels in registers. */
template <int CC>
static void fwd_row(const float* buf, const float* w, const float* bias, int C, int c0,
                    float* out, uint8_t* idx, long base, int h) {
    vf best[CC], acc[CC];
    vi bk[CC];
    const float* bh = buf + h * VW;
    for (int s = 0; s < 8; s++) {
        for (int c = 0; c < CC; c++) acc[c] = (vf){0};
        const int* off = OFF[s];
#pragma GCC unroll 27
        for (int t = 0; t < 27; t++) {
            const vf v = loadu(bh + off[t]);
            for (int c = 0; c < CC; c++) acc[c] += w[(c0 + c) * 27 + t] * v;
        }
        for (int c = 0; c < CC; c++) {
            const vf a = acc[c] + bias[c0 + c];
            if (s == 0) { best[c] = a; bk[c] = (vi){0}; continue; }
            const vi gt = a > best[c];
            best[c] = gt ? a : best[c];
            bk[c] = gt ? (vi){0} + s : bk[c];
        }
    }
    for (int c = 0; c < CC; c++)
        for (int l = 0; l < VW; l++) {
            const long p = base + h * VW + l;
            const float v = best[c][l];
            out[p * C + c0 + c] = v > 0.0f ? v : 0.0f;
            idx[p * C + c0 + c] = v > 0.0f ? (uint8_t)bk[c][l] : 8;
        }
}

/* The row's NH halves at once, for NH > 1 (AVX2): the 27 taps of one sub-position s for CC
   channels, each channel's weight broadcast once for all halves (AVX2, CC 5: 2 row loads and 5
   broadcasts per 10 FMAs instead of 1 and 4 per 4), into acc[c * NH + h]. A function of its own
   so that the window maxima and positions stay in memory and the 2 x CC sums in registers.
   Every lane sees the operations of fwd_row in the same order: the same bits. */
template <int CC>
__attribute__((noinline)) static void taps_all_halves(const float* buf, const int* off,
                                                     const float* w, vf* acc) {
    vf a[CC][NH];
    for (int c = 0; c < CC; c++)
        for (int h = 0; h < NH; h++) a[c][h] = (vf){0};
#pragma GCC unroll 27
    for (int t = 0; t < 27; t++) {
        vf v[NH];
        for (int h = 0; h < NH; h++) v[h] = loadu(buf + h * VW + off[t]);
        for (int c = 0; c < CC; c++) {
            const float wc = w[c * 27 + t];
            for (int h = 0; h < NH; h++) a[c][h] += wc * v[h];
        }
    }
    for (int c = 0; c < CC; c++)
        for (int h = 0; h < NH; h++) acc[c * NH + h] = a[c][h];
}

template <int CC>
static void fwd_row_halves(const float* buf, const float* w, const float* bias, int C, int c0,
                           float* out, uint8_t* idx, long base) {
    vf best[CC * NH], acc[CC * NH];
    vi bk[CC * NH];
    for (int s = 0; s < 8; s++) {
        taps_all_halves<CC>(buf, OFF[s], w + c0 * 27, acc);
        for (int c = 0; c < CC; c++)
            for (int h = 0; h < NH; h++) {
                const int k = c * NH + h;
                const vf a = acc[k] + bias[c0 + c];
                if (s == 0) { best[k] = a; bk[k] = (vi){0}; continue; }
                const vi gt = a > best[k];
                best[k] = gt ? a : best[k];
                bk[k] = gt ? (vi){0} + s : bk[k];
            }
    }
    for (int c = 0; c < CC; c++)
        for (int h = 0; h < NH; h++)
            for (int l = 0; l < VW; l++) {
                const long p = base + h * VW + l;
                const float v = best[c * NH + h][l];
                out[p * C + c0 + c] = v > 0.0f ? v : 0.0f;
                idx[p * C + c0 + c] = v > 0.0f ? (uint8_t)bk[c * NH + h][l] : 8;
            }
}

/* Weight-gradient partial sums of one row's lanes (buf already offset to them): for each tap,
   CC register accumulators over s. */
template <int CC>
static void bwd_row(const float* buf, const vf* gs, vf* acc, int c0, unsigned present) {
    for (int t = 0; t < 27; t++) {
        vf a[CC];
        for (int c = 0; c < CC; c++) a[c] = (vf){0};
        for (int s = 0; s < 8; s++) {
            if (!(present & (1u << s))) continue;
            const vf v = loadu(buf + OFF[s][t]);
            const vf* g = gs + s * 64 + c0;
            for (int c = 0; c < CC; c++) a[c] += g[c] * v;
        }
        vf* dst = acc + t * 64 + c0;
        for (int c = 0; c < CC; c++) dst[c] += a[c];
    }
}

extern "C" {

/* x (nb, D, H, 32); w (C, 27); bias (C); out (nb, D/2, H/2, 16, C); idx same, 8 = ReLU inactive.
   Only the pooled z slabs pz0 <= pz < pz1 are computed (to split one grid over threads). */
void fused1_forward(const float* x, int nb, int D, int H, const float* w, const float* bias,
                    int C, float* out, uint8_t* idx, int pz0, int pz1) {
    init_off();
    const int D2 = D / 2, H2 = H / 2;
    float buf[32 * L + 16];
    for (int b = 0; b < nb; b++) {
        const float* xb = x + (long)b * D * H * W;
        for (int pz = pz0; pz < pz1; pz++)
        for (int py = 0; py < H2; py++) {
            build_buf(xb, D, H, pz, py, buf);
            const long base = (((long)b * D2 + pz) * H2 + py) * W2;
            if (NH > 1) {
                int c0 = 0;
                for (; c0 + 5 <= C; c0 += 5) fwd_row_halves<5>(buf, w, bias, C, c0, out, idx, base);
                for (; c0 + 2 <= C; c0 += 2) fwd_row_halves<2>(buf, w, bias, C, c0, out, idx, base);
                for (; c0 < C; c0 += 1) fwd_row_halves<1>(buf, w, bias, C, c0, out, idx, base);
                continue;
            }
            for (int h = 0; h < NH; h++) {
                int c0 = 0;
                for (; c0 + CB <= C; c0 += CB) fwd_row<CB>(buf, w, bias, C, c0, out, idx, base, h);
                for (; c0 + 2 <= C; c0 += 2) fwd_row<2>(buf, w, bias, C, c0, out, idx, base, h);
                for (; c0 < C; c0 += 1) fwd_row<1>(buf, w, bias, C, c0, out, idx, base, h);
            }
        }
    }
}

/* g (nb, D/2, H/2, 16, C) gradient of out; adds into dw (C, 27) and db (C), doubles. C <= 64 */
void fused1_backward(const float* x, int nb, int D, int H, const float* g, const uint8_t* idx,
                     int C, double* dw, double* db) {
    init_off();
    const int D2 = D / 2, H2 = H / 2;
    float buf[32 * L + 16];
    static thread_local vf acc[NH][27 * 64], dbacc[NH][64], gs[NH][8 * 64];
    static thread_local vf gc[NH][64];
    static thread_local vi ic[NH][64];
    for (int h = 0; h < NH; h++) {
        for (int k = 0; k < 27 * 64; k++) acc[h][k] = (vf){0};
        for (int c = 0; c < C; c++) dbacc[h][c] = (vf){0};
    }
    for (int b = 0; b < nb; b++) {
        const float* xb = x + (long)b * D * H * W;
        for (int pz = 0; pz < D2; pz++) {
            for (int py = 0; py < H2; py++) {
                const long base = (((long)b * D2 + pz) * H2 + py) * W2;
                unsigned present = 0;
                for (int p = 0; p < W2; p++)
                    for (int c = 0; c < C; c++) {
                        const int k = idx[(base + p) * C + c];
                        ic[p / VW][c][p % VW] = k;
                        gc[p / VW][c][p % VW] = g[(base + p) * C + c];
                        present |= 1u << k;
                    }
                present &= 0xFFu;
                if (!present) continue;
                build_buf(xb, D, H, pz, py, buf);
                for (int h = 0; h < NH; h++) {
                    for (int c = 0; c < C; c++)
                        dbacc[h][c] += (ic[h][c] < 8) ? gc[h][c] : (vf){0};
                    for (int s = 0; s < 8; s++)
                        for (int c = 0; c < C; c++)
                            gs[h][s * 64 + c] = (ic[h][c] == s) ? gc[h][c] : (vf){0};
                    int c0 = 0;
                    for (; c0 + 10 <= C; c0 += 10)
                        bwd_row<10>(buf + h * VW, gs[h], acc[h], c0, present);
                    for (; c0 + 4 <= C; c0 += 4)
                        bwd_row<4>(buf + h * VW, gs[h], acc[h], c0, present);
                    for (; c0 < C; c0 += 1)
                        bwd_row<1>(buf + h * VW, gs[h], acc[h], c0, present);
                }
            }
            /* flush the float partial sums to double once per z slab, lanes in x order */
            for (int t = 0; t < 27; t++)
                for (int c = 0; c < C; c++) {
                    double st = 0.0;
                    for (int h = 0; h < NH; h++)
                        for (int l = 0; l < VW; l++) st += acc[h][t * 64 + c][l];
                    dw[c * 27 + t] += st;
                    for (int h = 0; h < NH; h++) acc[h][t * 64 + c] = (vf){0};
                }
            for (int c = 0; c < C; c++) {
                double sb = 0.0;
                for (int h = 0; h < NH; h++)
                    for (int l = 0; l < VW; l++) sb += dbacc[h][c][l];
                db[c] += sb;
                for (int h = 0; h < NH; h++) dbacc[h][c] = (vf){0};
            }
        }
    }
}

}  // extern "C"
