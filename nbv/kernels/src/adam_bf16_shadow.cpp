// One Adam step (torch.optim.Adam's formulas, amsgrad off) of a float32 parameter whose gradient
// arrives in bfloat16, writing the updated parameter's bfloat16 copy (round to nearest even) in
// the same pass: the next forward reads it instead of casting the parameter again.
#include <stdint.h>
#include <string.h>
#include <math.h>

static inline float bf2f(uint16_t h) {
    uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}
static inline uint16_t f2bf(float f) {     /* round to nearest even; NaN stays NaN */
    uint32_t u;
    memcpy(&u, &f, 4);
    const uint32_t rounded = (u + 0x7FFFu + ((u >> 16) & 1u)) >> 16;
    const uint32_t quiet = (u >> 16) | 0x40u;
    return (uint16_t)(((u & 0x7FFFFFFFu) > 0x7F800000u) ? quiet : rounded);
}

extern "C" void adam_bf16_shadow(float* __restrict p, const uint16_t* __restrict g,
                                 float* __restrict m, float* __restrict v,
                                 uint16_t* __restrict shadow, long i0, long i1, float beta1,
                                 float beta2, float step_size, float bc2_sqrt, float eps,
                                 float wd) {
    const float w1 = 1.0f - beta1, w2 = 1.0f - beta2;
#pragma GCC ivdep
    for (long i = i0; i < i1; i++) {
        const float gi = bf2f(g[i]) + wd * p[i];          /* wd = 0: + 0 changes nothing */
        const float mi = m[i] + w1 * (gi - m[i]);          /* exp_avg.lerp_(grad, 1 - beta1) */
        const float vi = v[i] * beta2 + w2 * (gi * gi);    /* mul_(beta2).addcmul_(g, g, 1-b2) */
        const float denom = sqrtf(vi) / bc2_sqrt + eps;
        const float pi = p[i] - step_size * (mi / denom);
        m[i] = mi;
        v[i] = vi;
        p[i] = pi;
        shadow[i] = f2bf(pi);
    }
}
