// y = leaky_relu(x) * keep / (1 - p), and a byte per element for the backward:
// 0 dropped, 1 kept with x > 0, 2 kept with x <= 0. keep = (16 random bits >= thr), the bits from
// a counter-based generator (splitmix64 of the seed and the index of each group of 4 elements),
// so the mask depends only on the seed and the element's position, not on the thread split.
#include <stdint.h>
#include <string.h>

typedef float v16 __attribute__((vector_size(64)));
typedef uint64_t u64x8 __attribute__((vector_size(64)));
typedef uint16_t u16x32 __attribute__((vector_size(64)));
typedef int32_t i32x16 __attribute__((vector_size(64)));
typedef uint8_t u8x16 __attribute__((vector_size(16)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));
typedef u8x16 u8x16u __attribute__((aligned(1)));

static inline uint64_t mix(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
}
static inline u64x8 mixv(u64x8 z) {
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
}
static const uint64_t GOLD = 0x9e3779b97f4a7c15ULL;

static inline void half(v16 x, i32x16 keep, float scale, float slope, float* y, uint8_t* code) {
    const i32x16 pos = x > 0.0f;
    const v16 lk = pos ? x : x * slope;
    const v16 out = keep ? lk * scale + 0.0f : (v16){0};   /* + 0: -0 -> +0 (slope 0: ReLU) */
    *(v16u*)y = out;
    const i32x16 c = keep ? (pos ? (i32x16){0} + 1 : (i32x16){0} + 2) : (i32x16){0};
    *(u8x16u*)code = __builtin_convertvector(c, u8x16);
}

/* n elements at xl, yl, cl whose absolute index starts at gi (a multiple of 32) */
static void fwd_impl(const float* xl, long gi, long n, uint64_t seed, uint32_t thr, float scale,
                     float slope, float* yl, uint8_t* cl) {
    long k = 0;
    const u64x8 lane = {0, 1, 2, 3, 4, 5, 6, 7};
    for (; k + 32 <= n; k += 32) {
        const u64x8 g = (u64x8){0} + (uint64_t)((gi + k) >> 2);
        const u16x32 r = (u16x32)mixv(seed + (g + lane) * GOLD);
        const u16x32 k16 = r >= (u16x32){0} + (uint16_t)thr;   /* all-ones lanes: keep */
        const i32x16 k0 = __builtin_convertvector(
            __builtin_shufflevector(k16, k16, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
            i32x16);
        const i32x16 k1 = __builtin_convertvector(
            __builtin_shufflevector(k16, k16, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28,
                                    29, 30, 31), i32x16);
        half(*(const v16u*)(xl + k), k0, scale, slope, yl + k, cl + k);
        half(*(const v16u*)(xl + k + 16), k1, scale, slope, yl + k + 16, cl + k + 16);
    }
    for (; k < n; k++) {
        const long i = gi + k;
        const uint64_t h = mix(seed + (uint64_t)(i >> 2) * GOLD);
        const uint32_t r = (uint32_t)(h >> (16 * (i & 3))) & 0xFFFFu;
        const float v = xl[k];
        const int keep = r >= thr, pos = v > 0.0f;
        yl[k] = keep ? (pos ? v : v * slope) * scale + 0.0f : 0.0f;
        cl[k] = keep ? (pos ? 1 : 2) : 0;
    }
}

extern "C" {

/* elements [i0, i1) of x; i0 a multiple of 32 */
void leaky_dropout_forward(const float* x, long i0, long i1, uint64_t seed, uint32_t thr,
                           float scale, float slope, float* y, uint8_t* code) {
    fwd_impl(x + i0, i0, i1 - i0, seed, thr, scale, slope, y + i0, code + i0);
}

void leaky_dropout_backward(const float* g, const uint8_t* code, long i0, long i1, float scale,
                            float slope, float* gin) {
    const float lut[4] = {0.0f, scale, scale * slope, 0.0f};
    for (long i = i0; i < i1; i++) gin[i] = g[i] * lut[code[i] & 3];
}

/* bfloat16 tensors (autocast): computed in float, rounded to nearest even once */
static inline float bf2f(uint16_t h) {
    uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}
static inline uint16_t f2bf(float f) {
    uint32_t u;
    memcpy(&u, &f, 4);
    if ((u & 0x7F800000u) == 0x7F800000u) return (uint16_t)((u >> 16) | ((u & 0xFFFFu) ? 0x40u : 0u));
    return (uint16_t)((u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
}

void leaky_dropout_forward_bf16(const uint16_t* x, long i0, long i1, uint64_t seed, uint32_t thr,
                                float scale, float slope, uint16_t* y, uint8_t* code) {
    float xf[32], yf[32];
    for (long i = i0; i < i1; i += 32) {
        const long n = i1 - i < 32 ? i1 - i : 32;
        for (long k = 0; k < n; k++) xf[k] = bf2f(x[i + k]);
        for (long k = n; k < 32; k++) xf[k] = 0.0f;
        fwd_impl(xf, i, n, seed, thr, scale, slope, yf, code + i);
        for (long k = 0; k < n; k++) y[i + k] = f2bf(yf[k]);
    }
}

void leaky_dropout_backward_bf16(const uint16_t* g, const uint8_t* code, long i0, long i1,
                                 float scale, float slope, uint16_t* gin) {
    const float lut[4] = {0.0f, scale, scale * slope, 0.0f};
    for (long i = i0; i < i1; i++) gin[i] = f2bf(bf2f(g[i]) * lut[code[i] & 3]);
}

}
