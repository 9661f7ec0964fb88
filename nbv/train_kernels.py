"""A small C kernel for NBV-Net's first layer on the CPU: Conv3d(1 -> C, k3, s1, p1) + bias ->
MaxPool3d(2) -> ReLU, forward and weight/bias backward, fused.

Why: the one-channel 3^3 convolution at 32^3 is the most expensive layer of NBV-Net on a CPU, and
with stock operators it materialises a B x C x 32^3 activation (262 MB for a batch of 200) that is
then written, pooled, zero-filled and read again in the backward. The kernel computes the 8 conv
outputs of every 2x2x2 pooling window in registers (AVX-512 over 16 pooled x positions), keeps only
the window maximum and its position (uint8), and the backward accumulates the 27 weight gradients
from the input rows and that position. Nothing of 32^3 x C is ever stored.

Exactly the reference maths: conv value = sum of the 27 products + bias, max over the window with
the first maximal sub-position winning (as ``max_pool3d`` picks it), ReLU; the weight gradient is the
sum of grad * input over the winning positions whose ReLU is active. Only the summation order of
floating-point additions differs from oneDNN's (the tests check ~1e-6 agreement).

Built on first use with the system C compiler (``cc -O3 -march=native``, ~1 s, cached under
``~/.cache/nbv``), called through ctypes (which releases the GIL: the batch is split over
``torch.get_num_threads()`` Python threads, each chunk's double-precision partial gradients summed in
a fixed order, so results are deterministic for a given thread count). When no compiler is there, or
``NBV_NO_C_KERNEL=1``, :func:`available` is False and the models fall back to the pure-PyTorch
space-to-depth path.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import subprocess
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

log = logging.getLogger("nbv.train_kernels")

SOURCE = r"""
// C++ with GCC/Clang vector extensions: one 16-float vector = the 16 pooled x positions of a row
// (AVX-512 register; two AVX2 registers elsewhere). Requires W == 32 (the grids' size).
#include <stdint.h>
#include <string.h>
#include <math.h>

typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));
typedef int32_t i16 __attribute__((vector_size(64)));
enum { W = 32, W2 = 16, L = 17 };

static inline v16 loadu(const float* p) { return *(const v16u*)p; }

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

static inline const float* tap_unused(const float* buf, int s, int t) {
    const int sz = s >> 2, sy = (s >> 1) & 1, sx = s & 1;
    const int tz = t / 9, ty = (t / 3) % 3, tx = t % 3;
    const int u = sx + tx;
    return buf + (((sz + tz) * 4 + (sy + ty)) * 2 + (u & 1)) * L + (u >> 1);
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

/* One pooled row (b, pz, py): the 8 sub-positions x 27 taps for CC channels in registers. */
template <int CC>
static void fwd_row(const float* buf, const float* w, const float* bias, int C, int c0,
                    float* out, uint8_t* idx, long base) {
    v16 best[CC], acc[CC];
    i16 bk[CC];
    for (int s = 0; s < 8; s++) {
        for (int c = 0; c < CC; c++) acc[c] = (v16){0};
        const int* off = OFF[s];
#pragma GCC unroll 27
        for (int t = 0; t < 27; t++) {
            const v16 v = loadu(buf + off[t]);
            for (int c = 0; c < CC; c++) acc[c] += w[(c0 + c) * 27 + t] * v;
        }
        for (int c = 0; c < CC; c++) {
            const v16 a = acc[c] + bias[c0 + c];
            if (s == 0) { best[c] = a; bk[c] = (i16){0}; continue; }
            const i16 gt = a > best[c];
            best[c] = gt ? a : best[c];
            bk[c] = gt ? (i16){0} + s : bk[c];
        }
    }
    for (int c = 0; c < CC; c++)
        for (int p = 0; p < W2; p++) {
            const float v = best[c][p];
            out[(base + p) * C + c0 + c] = v > 0.0f ? v : 0.0f;
            idx[(base + p) * C + c0 + c] = v > 0.0f ? (uint8_t)bk[c][p] : 8;
        }
}

/* Weight-gradient partial sums of one row: for each tap, CC register accumulators over s. */
template <int CC>
static void bwd_row(const float* buf, const v16* gs, v16* acc, int c0, unsigned present) {
    for (int t = 0; t < 27; t++) {
        v16 a[CC];
        for (int c = 0; c < CC; c++) a[c] = (v16){0};
        for (int s = 0; s < 8; s++) {
            if (!(present & (1u << s))) continue;
            const v16 v = loadu(buf + OFF[s][t]);
            const v16* g = gs + s * 64 + c0;
            for (int c = 0; c < CC; c++) a[c] += g[c] * v;
        }
        v16* dst = acc + t * 64 + c0;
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
            int c0 = 0;
            for (; c0 + 10 <= C; c0 += 10) fwd_row<10>(buf, w, bias, C, c0, out, idx, base);
            for (; c0 + 4 <= C; c0 += 4) fwd_row<4>(buf, w, bias, C, c0, out, idx, base);
            for (; c0 < C; c0 += 1) fwd_row<1>(buf, w, bias, C, c0, out, idx, base);
        }
    }
}

/* g (nb, D/2, H/2, 16, C) gradient of out; adds into dw (C, 27) and db (C), doubles. C <= 64 */
void fused1_backward(const float* x, int nb, int D, int H, const float* g, const uint8_t* idx,
                     int C, double* dw, double* db) {
    init_off();
    const int D2 = D / 2, H2 = H / 2;
    float buf[32 * L + 16];
    static thread_local v16 acc[27 * 64], dbacc[64], gs[8 * 64];
    static thread_local v16 gc[64];
    static thread_local i16 ic[64];
    for (int k = 0; k < 27 * 64; k++) acc[k] = (v16){0};
    for (int c = 0; c < C; c++) dbacc[c] = (v16){0};
    for (int b = 0; b < nb; b++) {
        const float* xb = x + (long)b * D * H * W;
        for (int pz = 0; pz < D2; pz++) {
            for (int py = 0; py < H2; py++) {
                const long base = (((long)b * D2 + pz) * H2 + py) * W2;
                unsigned present = 0;
                for (int p = 0; p < W2; p++)
                    for (int c = 0; c < C; c++) {
                        const int k = idx[(base + p) * C + c];
                        ic[c][p] = k;
                        gc[c][p] = g[(base + p) * C + c];
                        present |= 1u << k;
                    }
                present &= 0xFFu;
                if (!present) continue;
                build_buf(xb, D, H, pz, py, buf);
                for (int c = 0; c < C; c++) dbacc[c] += (ic[c] < 8) ? gc[c] : (v16){0};
                for (int s = 0; s < 8; s++)
                    for (int c = 0; c < C; c++) gs[s * 64 + c] = (ic[c] == s) ? gc[c] : (v16){0};
                int c0 = 0;
                for (; c0 + 10 <= C; c0 += 10) bwd_row<10>(buf, gs, acc, c0, present);
                for (; c0 + 4 <= C; c0 += 4) bwd_row<4>(buf, gs, acc, c0, present);
                for (; c0 < C; c0 += 1) bwd_row<1>(buf, gs, acc, c0, present);
            }
            /* flush the float partial sums to double once per z slab */
            for (int t = 0; t < 27; t++)
                for (int c = 0; c < C; c++) {
                    double st = 0.0;
                    for (int p = 0; p < W2; p++) st += acc[t * 64 + c][p];
                    dw[c * 27 + t] += st;
                    acc[t * 64 + c] = (v16){0};
                }
            for (int c = 0; c < C; c++) {
                double sb = 0.0;
                for (int p = 0; p < W2; p++) sb += dbacc[c][p];
                db[c] += sb;
                dbacc[c] = (v16){0};
            }
        }
    }
}

}  // extern "C"
"""

_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None


def _cpu_tag() -> str:
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = line
                break
    except OSError:
        pass
    return hashlib.sha256((platform.machine() + flags).encode()).hexdigest()[:12]


def enabled() -> bool:
    """False when ``NBV_NO_C_KERNEL`` asks for the pure-PyTorch paths."""
    return os.environ.get("NBV_NO_C_KERNEL", "").lower() not in ("1", "true", "on")


def compile_library(name: str, source: str, extra_flags: tuple[str, ...] = ()) -> ctypes.CDLL:
    """Build ``source`` (C++) into ``~/.cache/nbv/<name>-<hash>.so`` once and load it; the hash
    covers the source, the flags and this CPU's feature flags (``-march=native``)."""
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "nbv"
    cflags = ["-O3", "-march=native", "-shared", "-fPIC", "-std=gnu++17", "-ffp-contract=fast",
              "-pthread", *extra_flags]
    key = hashlib.sha256((source + " ".join(cflags) + _cpu_tag()).encode()).hexdigest()[:16]
    so = cache / f"{name}-{key}.so"
    if not so.exists():
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as td:
            src = Path(td) / f"{name}.cpp"
            src.write_text(source)
            tmp = Path(td) / so.name
            cc = os.environ.get("CXX", "c++")
            subprocess.run([cc, *cflags, str(src), "-o", str(tmp)], check=True,
                           capture_output=True, timeout=120)
            os.replace(tmp, so)
    return ctypes.CDLL(str(so))


class LazyLibrary:
    """A kernel library compiled and loaded on first use (:func:`compile_library`); ``get()`` is
    None, after one warning, when it cannot be built or ``NBV_NO_C_KERNEL`` is set."""

    def __init__(self, name: str, source: str, declare, what: str,
                 flags: tuple[str, ...] = ()):
        self.name, self.source, self.declare, self.what, self.flags = (name, source, declare,
                                                                      what, flags)
        self._lib: ctypes.CDLL | None = None
        self._failed = False

    def get(self) -> ctypes.CDLL | None:
        if not enabled():
            return None
        if self._lib is not None or self._failed:
            return self._lib
        with _lock:
            if self._lib is None and not self._failed:
                try:
                    lib = compile_library(self.name, self.source, self.flags)
                    self.declare(lib)
                    self._lib = lib
                except Exception as e:  # no compiler, read-only cache, ...
                    self._failed = True
                    log.warning("%s unavailable (%s)", self.what, e)
        return self._lib


def _declare_fused1(lib: ctypes.CDLL) -> None:
    P, I = ctypes.c_void_p, ctypes.c_int
    lib.fused1_forward.argtypes = [P, I, I, I, P, P, I, P, P, I, I]
    lib.fused1_backward.argtypes = [P, I, I, I, P, P, I, P, P]


_FUSED1 = LazyLibrary("fused1", SOURCE, _declare_fused1,
                      "NBV-Net fused C kernel (the PyTorch path is used)")


def available() -> bool:
    """Whether the C kernel is built (building it on the first call)."""
    return _FUSED1.get() is not None


def _chunks(nb: int) -> list[tuple[int, int]]:
    t = max(1, min(torch.get_num_threads(), nb))
    edges = [round(i * nb / t) for i in range(t + 1)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _run(fn, chunks):
    global _pool
    if len(chunks) == 1:
        return [fn(*chunks[0])]
    if _pool is None or _pool._max_workers < len(chunks):
        _pool = ThreadPoolExecutor(max_workers=len(chunks), thread_name_prefix="nbv-fused1")
    return list(_pool.map(lambda args: fn(*args), chunks))


def forward(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor):
    """x (B, D, H, W) float32 contiguous -> (out (B, D/2, H/2, W/2, C), idx uint8 same shape)."""
    nb, d, h, w = x.shape
    c = weight.shape[0]
    wt = weight.detach().reshape(c, 27).contiguous()
    bs = bias.detach().contiguous()
    out = torch.empty((nb, d // 2, h // 2, w // 2, c), dtype=torch.float32)
    idx = torch.empty((nb, d // 2, h // 2, w // 2, c), dtype=torch.uint8)
    per = (d // 2) * (h // 2) * (w // 2) * c

    def part(a: int, b: int, z0: int, z1: int):
        _FUSED1.get().fused1_forward(x.data_ptr() + a * d * h * w * 4, b - a, d, h, wt.data_ptr(),
                            bs.data_ptr(), c, out.data_ptr() + a * per * 4,
                            idx.data_ptr() + a * per, z0, z1)

    t = torch.get_num_threads()
    if nb >= t:
        _run(part, [(a, b, 0, d // 2) for a, b in _chunks(nb)])
    else:   # a single grid (inference): split its z slabs over the threads
        edges = [round(i * (d // 2) / t) for i in range(t + 1)]
        _run(part, [(a, a + 1, z0, z1) for a in range(nb)
                    for z0, z1 in zip(edges[:-1], edges[1:]) if z1 > z0])
    return out, idx


def backward(x: torch.Tensor, g: torch.Tensor, idx: torch.Tensor, c: int):
    """Weight (C, 27) and bias (C) gradients, float64, summed in a fixed order."""
    nb, d, h, w = x.shape
    per = (d // 2) * (h // 2) * (w // 2) * c
    chunks = _chunks(nb)
    parts = [(torch.zeros(c, 27, dtype=torch.float64), torch.zeros(c, dtype=torch.float64))
             for _ in chunks]

    def part(k: int, a: int, b: int):
        dw, db = parts[k]
        _FUSED1.get().fused1_backward(x.data_ptr() + a * d * h * w * 4, b - a, d, h,
                             g.data_ptr() + a * per * 4, idx.data_ptr() + a * per, c,
                             dw.data_ptr(), db.data_ptr())

    _run(part, [(k, a, b) for k, (a, b) in enumerate(chunks)])
    dw, db = parts[0][0], parts[0][1]
    for pw, pb in parts[1:]:
        dw += pw
        db += pb
    return dw, db


class Fused1(torch.autograd.Function):
    """relu(max_pool3d(conv3d(x, weight, bias, padding=1), 2)), x (B, 1, D, H, W) float32 CPU.
    Output: logical (B, C, D/2, H/2, W/2) in channels-last memory. Gradients for weight and bias
    (x is data)."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        nb, _, d, h, w = x.shape
        xc = x.reshape(nb, d, h, w).contiguous()
        out, idx = forward(xc, weight, bias)
        ctx.save_for_backward(xc, idx)
        ctx.c, ctx.wshape = weight.shape[0], weight.shape
        return out.permute(0, 4, 1, 2, 3)

    @staticmethod
    def backward(ctx, g):
        xc, idx = ctx.saved_tensors
        gc = g.permute(0, 2, 3, 4, 1).contiguous()
        dw, db = backward(xc, gc, idx, ctx.c)
        return None, dw.to(torch.float32).view(ctx.wshape), db.to(torch.float32)


# ------------------------------------------------------------------ fused leaky ReLU + dropout

DROPOUT_SOURCE = r"""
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
"""

def _declare_dropout(lib: ctypes.CDLL) -> None:
    P, L, F = ctypes.c_void_p, ctypes.c_long, ctypes.c_float
    lib.leaky_dropout_forward.argtypes = [P, L, L, ctypes.c_uint64, ctypes.c_uint32, F, F, P, P]
    lib.leaky_dropout_backward.argtypes = [P, P, L, L, F, F, P]
    lib.leaky_dropout_forward_bf16.argtypes = lib.leaky_dropout_forward.argtypes
    lib.leaky_dropout_backward_bf16.argtypes = lib.leaky_dropout_backward.argtypes


_DROPOUT = LazyLibrary("leaky_dropout", DROPOUT_SOURCE, _declare_dropout,
                       "fused dropout kernel (PyTorch's dropout is used)")


def dropout_available() -> bool:
    """Whether the fused leaky-ReLU + dropout kernel is built (building it on the first call)."""
    return _DROPOUT.get() is not None


def _element_chunks(n: int) -> list[tuple[int, int]]:
    t = max(1, torch.get_num_threads())
    edges = [min(n, (round(i * n / t) + 31) // 32 * 32) for i in range(t)] + [n]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


class LeakyDropout(torch.autograd.Function):
    """dropout(leaky_relu(x, slope), p) in training mode, one pass each way: the mask is drawn by
    a counter-based generator seeded from PyTorch's (so ``torch.manual_seed`` fixes it, whatever
    the thread count), each element kept with probability 1 - thr/65536 (thr = round(p * 65536)),
    kept values scaled by 1 / (1 - p) as ``F.dropout`` does. float32 or bfloat16 (autocast) CPU
    tensors; bfloat16 values are computed in float and rounded once."""

    @staticmethod
    def forward(ctx, x, p: float, slope: float):
        xc = x.contiguous() if not x.is_contiguous(memory_format=torch.channels_last_3d) else x
        y = torch.empty_like(xc)
        code = torch.empty_like(xc, dtype=torch.uint8)
        seed = int(torch.randint(0, 2 ** 62, (1,)).item())
        thr = min(65536, max(0, round(p * 65536)))
        scale = 1.0 / (1.0 - p)
        n = xc.numel()
        xp, yp, cp = xc.data_ptr(), y.data_ptr(), code.data_ptr()
        lib = _DROPOUT.get()
        fn = lib.leaky_dropout_forward_bf16 if xc.dtype == torch.bfloat16 \
            else lib.leaky_dropout_forward
        _run(lambda a, b: fn(xp, a, b, seed, thr, scale, slope, yp, cp), _element_chunks(n))
        ctx.save_for_backward(code)
        ctx.scale, ctx.slope = scale, slope
        return y

    @staticmethod
    def backward(ctx, g):
        (code,) = ctx.saved_tensors
        gc = g if g.stride() == code.stride() else g.contiguous(memory_format=_format_of(code))
        gin = torch.empty_like(gc)
        gp, cp, ip = gc.data_ptr(), code.data_ptr(), gin.data_ptr()
        lib = _DROPOUT.get()
        fn = lib.leaky_dropout_backward_bf16 if gc.dtype == torch.bfloat16 \
            else lib.leaky_dropout_backward
        _run(lambda a, b: fn(gp, cp, a, b, ctx.scale, ctx.slope, ip), _element_chunks(code.numel()))
        return gin, None, None


def _format_of(t: torch.Tensor):
    if t.dim() == 5 and t.is_contiguous(memory_format=torch.channels_last_3d) \
            and not t.is_contiguous():
        return torch.channels_last_3d
    return torch.contiguous_format


# ------------------------------------------------ Adam with a bfloat16 shadow of the weights

ADAM_SOURCE = r"""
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
"""

def _declare_adam(lib: ctypes.CDLL) -> None:
    P, L, F = ctypes.c_void_p, ctypes.c_long, ctypes.c_float
    lib.adam_bf16_shadow.argtypes = [P] * 5 + [L, L] + [F] * 6


# sqrtf without errno (IEEE sqrt of v >= 0 either way) so the loop vectorises
_ADAM = LazyLibrary("adam_bf16_shadow", ADAM_SOURCE, _declare_adam,
                    "Adam bf16-shadow kernel (bf16 uses plain autocast)", ("-fno-math-errno",))


def adam_shadow_available() -> bool:
    """Whether the Adam + bfloat16-shadow kernel is built (building it on the first call)."""
    return _ADAM.get() is not None


def adam_shadow_step(p, g, m, v, shadow, beta1, beta2, step_size, bc2_sqrt, eps, wd):
    """In place over contiguous CPU tensors: p, m, v float32; g, shadow bfloat16."""
    args = [t.data_ptr() for t in (p, g, m, v, shadow)]
    f = [float(x) for x in (beta1, beta2, step_size, bc2_sqrt, eps, wd)]
    lib = _ADAM.get()
    _run(lambda a, b: lib.adam_bf16_shadow(*args, a, b, *f), _element_chunks(p.numel()))
