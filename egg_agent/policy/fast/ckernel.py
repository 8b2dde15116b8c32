"""Optional C kernel for the time loops of :mod:`egg_agent.policy.fast.bptt` (Eqs. 2-10 and their BPTT).

The MTRNN's matrices are tiny (68 x 98 at most) and every step depends on the previous one, so a Python
loop is dominated by per-op overhead (~5 us per torch op here). This kernel runs the loops in C:

- batch in lanes: as many episodes as the widest native vector holds (16 with AVX-512, 8 with AVX2,
  4 with SSE/NEON) are processed together, one per vector lane (GCC/Clang vector extensions), so
  matrix-vector products are broadcast-FMAs into register accumulators and the softmax over the IO
  dims needs no horizontal reductions. (A 16-lane vector on an AVX2 machine is split into two
  registers per value and the tiles spill: 4.7x slower, the cause of a 2x "speed-up" there);
- blocks of lanes are independent: they are split between threads (:func:`default_threads`: the
  process's cores or ``$EGG_AGENT_MTRNN_THREADS``; the call releases the GIL), each block with its own weight-gradient accumulators summed in a fixed order,
  so results do not depend on the thread count;
- forward: Eqs. 2-10 per step, storing the activations BPTT needs;
- backward: the input-gradient recursion, with every weight gradient (a sum over steps of outer
  products) folded into lane-wise accumulators once per 16-step chunk; no per-step tensors leave C.

exp/tanh/sigmoid use branch-free Cephes expf/tanhf formulas (~1-2 ulp) so they vectorise; denormals are
flushed inside the kernel. It is plain C (no Python or torch headers), compiled with the system C
compiler on first use (< 1 s) into ``$EGG_AGENT_CACHE_DIR`` or ``~/.cache/egg_agent/kernels`` (temp dir
if unwritable; the file name hashes source, flags and CPU flags; written atomically) and called through
ctypes on the tensors' memory. ``$EGG_AGENT_MTRNN_CFLAGS`` appends flags (``-march=x86-64-v3``: the AVX2
build on an AVX-512 machine); :func:`build_info` says what built the kernel in use (``bench`` records it). Without a compiler, on a failed build, or with
``EGG_AGENT_MTRNN_KERNEL=python``, :mod:`egg_agent.policy.fast.bptt` uses its torch implementation (same results).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import torch

C_SOURCE = r"""
#include <stdint.h>
#include <string.h>
#if defined(__SSE__)
#include <xmmintrin.h>
/* flush denormals to zero inside the kernels (decaying BPTT gradients otherwise hit the slow path) */
#define FTZ_BEGIN unsigned int csr_saved = _mm_getcsr(); _mm_setcsr(csr_saved | 0x8040);
#define FTZ_END _mm_setcsr(csr_saved);
#else
#define FTZ_BEGIN
#define FTZ_END
#endif

/* Batch-in-lanes layout: LB episode rows are processed together in one vector of the machine's
   native width (GCC/Clang vector extensions): 16 floats with AVX-512, 8 with AVX/AVX2, 4 with SSE/NEON.
   A wider vector than the registers is split by the compiler into several registers, which multiplies
   the register pressure of the tiles below and spills them to the stack (16 lanes on an AVX2 machine
   ran 4.7x slower than 8). A quantity of N dims is stored as vf[N] (dim-major, lane = episode row), so
   matrix-vector products are broadcast-FMAs into register accumulators and the softmax over the IO dims
   needs no horizontal reductions. */
#ifndef LB
#if defined(__AVX512F__)
#define LB 16
#elif defined(__AVX__)
#define LB 8
#else
#define LB 4
#endif
#endif
int mtrnn_lanes(void) { return LB; }
typedef float vf __attribute__((vector_size(4 * LB)));
typedef int32_t vi __attribute__((vector_size(4 * LB)));

static inline vf sel(vi m, vf a, vf b) { return (vf)(((vi)a & m) | ((vi)b & ~m)); }  /* m ? a : b */

static inline vf v_exp(vf x) {
    /* Cephes expf: e^x = 2^n * e^r, |r| <= ln2/2, degree-6 polynomial */
    const vf hi = x - x + 88.0f, lo = x - x - 87.0f;
    x = sel(x > hi, hi, x);
    x = sel(x < lo, lo, x);
    vf v = x * 1.44269504088896341f + 0.5f;
    vi n = __builtin_convertvector(v, vi);           /* truncation ... */
    n = n + (vi)(v < __builtin_convertvector(n, vf)); /* ... -> floor (mask is -1) */
    vf fx = __builtin_convertvector(n, vf);
    vf r = x - fx * 0.693359375f;
    r = r + fx * 2.12194440e-4f;
    vf z = r * r;
    vf y = ((((1.9875691500E-4f * r + 1.3981999507E-3f) * r + 8.3334519073E-3f) * r
             + 4.1665795894E-2f) * r + 1.6666665459E-1f) * r + 5.0000001201E-1f;
    y = y * z + r + 1.0f;
    return y * (vf)((n + 127) << 23);
}

static inline vf v_tanh(vf x) {
    /* Cephes tanhf: odd polynomial for |x| < 0.625, else 1 - 2 / (e^{2|x|} + 1) with the sign of x */
    const vi absmask = (vi){0} + 0x7fffffff;
    vf ax = (vf)((vi)x & absmask);
    vf z = x * x;
    vf small = ((((-5.70498872745E-3f * z + 2.06390887954E-2f) * z - 5.37397155531E-2f) * z
                 + 1.33314422036E-1f) * z - 3.33332819422E-1f) * z * x + x;
    vf big = 1.0f - 2.0f / (v_exp(ax + ax) + 1.0f);
    big = (vf)((vi)big | ((vi)x & ~absmask));
    return sel(ax < 0.625f, small, big);
}

static inline vf v_sigmoid(vf x) { return 1.0f / (1.0f + v_exp(-x)); }

/* y[j] (+)= bias[j] + sum_k W[j][k] x[k]   for j < N; W row-major with row stride ldw.
   Eight outputs at a time: eight independent FMA chains hide the FMA latency (4 cycles, 2 pipes) and
   each x[k] load feeds eight FMAs; then blocks of four and single rows for the remainder. */
#define MV_ROWS(R)                                                                                    \
    for (; j + R <= N; j += R) {                                                                      \
        const float *w = W + (long)j * ldw;                                                           \
        vf a[R];                                                                                      \
        for (int r = 0; r < R; r++) a[r] = (add ? y[j + r] : (vf){0}) + (bias ? bias[j + r] : 0.0f); \
        for (int k = 0; k < K; k++) {                                                                 \
            const vf xk = x[k];                                                                       \
            for (int r = 0; r < R; r++) a[r] += w[(long)r * ldw + k] * xk;                            \
        }                                                                                             \
        for (int r = 0; r < R; r++) y[j + r] = a[r];                                                  \
    }
static void mv(vf *restrict y, const float *restrict W, int ldw, const float *restrict bias,
               const vf *restrict x, int N, int K, int add) {
    int j = 0;
    MV_ROWS(8)
    MV_ROWS(4)
    MV_ROWS(1)
}

/* rows (b, t) of a [B][T][N] tensor <-> vf[N] for the rows b = nb*LB .. nb*LB + LB - 1 (missing: zeros) */
static void load_rows(vf *dst, const float *src, int N, int nb, int B, long stride) {
    float *d = (float *)dst;  /* scalar stores into a float view (no vector-lane inserts) */
    const int nq = B - nb * LB < LB ? B - nb * LB : LB;
    if (nq < LB) memset(d, 0, sizeof(float) * N * LB);
    for (int q = 0; q < nq; q++) {
        const float *row = src + (long)(nb * LB + q) * stride;
        for (int j = 0; j < N; j++) d[j * LB + q] = row[j];
    }
}

static void store_rows(float *dst, const vf *src, int N, int nb, int B, long stride) {
    const float *s = (const float *)src;
    const int nq = B - nb * LB < LB ? B - nb * LB : LB;
    for (int q = 0; q < nq; q++) {
        float *row = dst + (long)(nb * LB + q) * stride;
        for (int j = 0; j < N; j++) row[j] = s[j * LB + q];
    }
}

/* acc[j][k] += sum_c G[c][j] * V[c][k] over nc stored steps (lane-wise; the caller sums the lanes).
   G, V: nc vectors with strides gs, vs (in vf). 2 x 4 register tiles: 6 loads feed 8 independent FMA
   chains (14 of AVX2's 16 vector registers); remainders in 2 x 1 and 1 x 1. */
static void chunk_acc(vf *restrict acc, const vf *restrict G, int gs, const vf *restrict V, int vs,
                      int N, int K, int nc) {
    int j = 0;
    for (; j + 2 <= N; j += 2) {
        vf *r0 = acc + (long)j * K, *r1 = r0 + K;
        int k = 0;
        for (; k + 4 <= K; k += 4) {
            vf a00 = r0[k], a01 = r0[k + 1], a02 = r0[k + 2], a03 = r0[k + 3];
            vf a10 = r1[k], a11 = r1[k + 1], a12 = r1[k + 2], a13 = r1[k + 3];
            for (int c = 0; c < nc; c++) {
                const vf *g = G + (long)c * gs, *v = V + (long)c * vs + k;
                const vf g0 = g[j], g1 = g[j + 1], v0 = v[0], v1 = v[1], v2 = v[2], v3 = v[3];
                a00 += g0 * v0; a01 += g0 * v1; a02 += g0 * v2; a03 += g0 * v3;
                a10 += g1 * v0; a11 += g1 * v1; a12 += g1 * v2; a13 += g1 * v3;
            }
            r0[k] = a00; r0[k + 1] = a01; r0[k + 2] = a02; r0[k + 3] = a03;
            r1[k] = a10; r1[k + 1] = a11; r1[k + 2] = a12; r1[k + 3] = a13;
        }
        for (; k < K; k++) {
            vf a0 = r0[k], a1 = r1[k];
            for (int c = 0; c < nc; c++) {
                const vf v0 = V[(long)c * vs + k];
                a0 += G[(long)c * gs + j] * v0; a1 += G[(long)c * gs + j + 1] * v0;
            }
            r0[k] = a0; r1[k] = a1;
        }
    }
    for (; j < N; j++) {
        vf *r0 = acc + (long)j * K;
        for (int k = 0; k < K; k++) {
            vf a0 = r0[k];
            for (int c = 0; c < nc; c++) a0 += G[(long)c * gs + j] * V[(long)c * vs + k];
            r0[k] = a0;
        }
    }
}

/* Forward over all steps, one block of LB episode rows at a time: blocks nb0 .. nb1 - 1 of the NB
   (blocks are independent, so the caller may run disjoint block ranges in parallel threads).
   Tin, YU: [B][T][D] (row-major, as the caller holds them). Stored activations for the backward pass,
   blocked [T][NB][N] vf: X, YL, S, A, Y (N = D) and Hs (N = H = CF + CS, h = [y_Cf, y_Cs]).
   Packed weights ([out][in]): Wa [D][D+CF] = W_A over [x_IO, x_Cf]; Wcf [CF][D+H] = [W_CfIO, W_CfCf, W_CfCs];
   Wcs [CS][H] = [W_CsCf, W_CsCs]; Wio [D][CF] = W_IOCf. bcf, bcs: the summed biases of those rows. */
void mtrnn_forward(int B, int T, int D, int CF, int CS, int att, int nb0, int nb1,
                   const float *Tin, const float *alpha, float dec_f, float rate_f, float dec_s, float rate_s,
                   const float *Wa, const float *bA, const float *Wcf, const float *bcf,
                   const float *Wcs, const float *bcs, const float *Wio, const float *bio,
                   vf *X, vf *Hs, vf *YL, vf *S, vf *A, vf *Y, float *YU) {
    FTZ_BEGIN
    const int H = CF + CS, NB = (B + LB - 1) / LB;
    const long rs = (long)T * D;
    vf xin[D + CF], gin[D + H], u[H], p[H], l[D], yo[D], tin[D];
    for (int nb = nb0; nb < nb1; nb++) {
        for (int i = 0; i < H; i++) u[i] = (vf){0};
        for (int i = 0; i < D + H; i++) gin[i] = (vf){0};   /* gin = [g; h_prev] */
        for (int i = 0; i < D + CF; i++) xin[i] = (vf){0};  /* xin = [x; h_prev_cf] */
        const vf *yprev = 0;
        for (int t = 0; t < T; t++) {
            const long o = ((long)t * NB + nb);
            load_rows(tin, Tin + (long)t * D, D, nb, B, rs);
            vf *x = X + o * D;
            if (t == 0) {
                for (int j = 0; j < D; j++) x[j] = tin[j];
            } else {
                for (int j = 0; j < D; j++) x[j] = alpha[j] * yprev[j] + (1.0f - alpha[j]) * tin[j];  /* Eq. 10 */
            }
            if (att) {
                vf *yl = YL + o * D, *s = S + o * D, *a = A + o * D;
                for (int j = 0; j < D; j++) xin[j] = x[j];
                mv(l, Wa, D + CF, bA, xin, D, D + CF, 0);        /* Eq. 2 */
                vf mx = yl[0] = v_tanh(l[0]);                     /* Eq. 3 */
                for (int j = 1; j < D; j++) { yl[j] = v_tanh(l[j]); mx = sel(yl[j] > mx, yl[j], mx); }
                vf sum = (vf){0};
                for (int j = 0; j < D; j++) { s[j] = v_exp(yl[j] - mx); sum += s[j]; }
                const vf inv = 1.0f / sum;
                for (int j = 0; j < D; j++) {
                    s[j] *= inv;
                    a[j] = v_sigmoid(s[j]);                       /* Eq. 4 */
                    gin[j] = a[j] * x[j];
                }
            } else {
                for (int j = 0; j < D; j++) gin[j] = x[j];
            }
            mv(p, Wcf, D + H, bcf, gin, CF, D + H, 0);          /* Eq. 7 bracket */
            mv(p + CF, Wcs, H, bcs, gin + D, CS, H, 0);         /* Eq. 8 bracket */
            vf *h = Hs + o * H;
            for (int i = 0; i < CF; i++) { u[i] = dec_f * u[i] + rate_f * p[i]; h[i] = v_tanh(u[i]); }  /* Eqs. 7, 9 */
            for (int i = CF; i < H; i++) { u[i] = dec_s * u[i] + rate_s * p[i]; h[i] = v_tanh(u[i]); }  /* Eqs. 8, 9 */
            mv(yo, Wio, CF, bio, h, D, CF, 0);                  /* Eq. 6 */
            vf *y = Y + o * D;
            for (int j = 0; j < D; j++) y[j] = v_tanh(yo[j]);
            store_rows(YU + (long)t * D, y, D, nb, B, rs);
            for (int i = 0; i < H; i++) gin[D + i] = h[i];
            for (int i = 0; i < CF; i++) xin[D + i] = h[i];
            yprev = y;
        }
    }
    FTZ_END
}

/* BPTT: the input-gradient recursion over t. The weight gradients are sums over steps of outer
   products (gradient x layer input); the vectors of CH consecutive steps are kept in a small ring and
   folded into lane-wise accumulators once per chunk, one set per block so that the result does not
   depend on how blocks are split between threads (the caller sums blocks and lanes): dWa [NB][D][D+CF],
   dbA [NB][D], dWcf [NB][CF][D+H], dbcf [NB][CF], dWcs [NB][CS][H], dbcs [NB][CS], dWio [NB][D][CF],
   dbio [NB][D] (vf, zero-initialised). Blocks nb0 .. nb1 - 1 are processed.
   GYU: dE/dy_IO [B][T][D]; GXU (optional, may be 0): dE/dx_IO [B][T][D].
   Transposed packed weights: WaT [D+CF][D], WcfT [D+H][CF], WcsT [H][CS], WioT [CF][D]. */
#define CH 16
void mtrnn_backward(int B, int T, int D, int CF, int CS, int att, int nb0, int nb1,
                    const float *GYU, const float *alpha, float dec_f, float rate_f, float dec_s, float rate_s,
                    const float *WaT, const float *WcfT, const float *WcsT, const float *WioT,
                    const vf *X, const vf *Hs, const vf *YL, const vf *S, const vf *A, const vf *Y,
                    vf *dWa0, vf *dbA0, vf *dWcf0, vf *dbcf0, vf *dWcs0, vf *dbcs0, vf *dWio0, vf *dbio0, float *GXU) {
    FTZ_BEGIN
    const int H = CF + CS, NB = (B + LB - 1) / LB, DX = D + CF, DG = D + H;
    const long rs = (long)T * D;
    vf gh[H], gu[H], gg[D], gs[D], gyd[D], gx_a[D], gx_b[D];
    /* ring of the last CH steps: gradients (go, gl, gp) and layer inputs (xin = [x; h_prev_cf],
       gin = [A*x; h_prev], h) */
    vf r_go[CH * D], r_gl[CH * D], r_gp[CH * H], r_xin[CH * DX], r_gin[CH * DG], r_h[CH * CF];
    for (int nb = nb0; nb < nb1; nb++) {
        vf *dWa = dWa0 + (long)nb * D * DX, *dbA = dbA0 + (long)nb * D, *dWcf = dWcf0 + (long)nb * CF * DG;
        vf *dbcf = dbcf0 + (long)nb * CF, *dWcs = dWcs0 + (long)nb * CS * H, *dbcs = dbcs0 + (long)nb * CS;
        vf *dWio = dWio0 + (long)nb * D * CF, *dbio = dbio0 + (long)nb * D;
        vf *gx = gx_a, *gxn = gx_b;
        const vf *gln = 0, *gpn = 0;
        int c = 0;
        for (int i = 0; i < H; i++) gu[i] = (vf){0};
        for (int t = T - 1; t >= 0; t--) {
            const long o = ((long)t * NB + nb);
            const vf *y = Y + o * D, *h = Hs + o * H, *x = X + o * D;
            const vf *hp = t > 0 ? Hs + (o - NB) * H : 0;  /* h[t-1] (zero at t = 0) */
            vf *go = r_go + c * D, *gl = r_gl + c * D, *gp = r_gp + c * H;
            vf *xin = r_xin + c * DX, *gin = r_gin + c * DG, *hc = r_h + c * CF;
            load_rows(gyd, GYU + (long)t * D, D, nb, B, rs);
            if (t < T - 1) {
                for (int j = 0; j < D; j++) go[j] = (gyd[j] + alpha[j] * gxn[j]) * (1.0f - y[j] * y[j]);
            } else {
                for (int j = 0; j < D; j++) go[j] = gyd[j] * (1.0f - y[j] * y[j]);
            }
            mv(gh, WioT, D, 0, go, CF, D, 0);
            for (int i = CF; i < H; i++) gh[i] = (vf){0};
            if (t < T - 1) {
                if (att) mv(gh, WaT + (long)D * D, D, 0, gln, CF, D, 1);
                mv(gh, WcfT + (long)D * CF, CF, 0, gpn, H, CF, 1);
                mv(gh, WcsT, CS, 0, gpn + CF, H, CS, 1);
            }
            for (int i = 0; i < CF; i++) { gu[i] = dec_f * gu[i] + gh[i] * (1.0f - h[i] * h[i]); gp[i] = rate_f * gu[i]; }
            for (int i = CF; i < H; i++) { gu[i] = dec_s * gu[i] + gh[i] * (1.0f - h[i] * h[i]); gp[i] = rate_s * gu[i]; }
            mv(gg, WcfT, CF, 0, gp, D, CF, 0);
            for (int i = 0; i < H; i++) gin[D + i] = hp ? hp[i] : (vf){0};
            for (int i = 0; i < CF; i++) hc[i] = h[i];
            if (att) {
                const vf *s = S + o * D, *a = A + o * D, *yl = YL + o * D;
                vf dot = (vf){0};
                for (int j = 0; j < D; j++) { gs[j] = gg[j] * x[j] * (a[j] * (1.0f - a[j])); dot += gs[j] * s[j]; }
                for (int j = 0; j < D; j++) { gl[j] = s[j] * (gs[j] - dot) * (1.0f - yl[j] * yl[j]); gx[j] = gg[j] * a[j]; }
                mv(gx, WaT, D, 0, gl, D, D, 1);
                for (int j = 0; j < D; j++) { xin[j] = x[j]; gin[j] = a[j] * x[j]; }
                for (int i = 0; i < CF; i++) xin[D + i] = gin[D + i];
                for (int j = 0; j < D; j++) dbA[j] += gl[j];
            } else {
                for (int j = 0; j < D; j++) { gx[j] = gg[j]; gin[j] = x[j]; }
            }
            for (int j = 0; j < CF; j++) dbcf[j] += gp[j];
            for (int j = 0; j < CS; j++) dbcs[j] += gp[CF + j];
            for (int j = 0; j < D; j++) dbio[j] += go[j];
            if (GXU) store_rows(GXU + (long)t * D, gx, D, nb, B, rs);
            gln = gl; gpn = gp;
            vf *tmp = gx; gx = gxn; gxn = tmp;
            if (++c == CH || t == 0) {  /* fold the chunk into the weight-gradient accumulators */
                if (att) chunk_acc(dWa, r_gl, D, r_xin, DX, D, DX, c);
                chunk_acc(dWcf, r_gp, H, r_gin, DG, CF, DG, c);
                chunk_acc(dWcs, r_gp + CF, H, r_gin + D, DG, CS, H, c);
                chunk_acc(dWio, r_go, D, r_h, CF, D, CF, c);
                c = 0;
            }
        }
    }
    FTZ_END
}
"""

# -ffinite-math-only / -fno-signed-zeros turn the clamps into min/max so the exp/tanh loops vectorise
# (inputs are finite: the data loader rejects non-finite values).
_BASE_FLAGS = ["-O3", "-fPIC", "-shared", "-std=c99", "-ffp-contract=fast", "-fno-math-errno", "-ffinite-math-only",
               "-fno-signed-zeros"]
_FLAG_SETS = [[*_BASE_FLAGS, "-march=native"], _BASE_FLAGS]  # the second if the compiler rejects -march=native
_lock = threading.Lock()
_lib = None
_error: str | None = None


def _cpu_key() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    import platform

    return platform.machine() + platform.processor()


def _cache_dirs() -> list[Path]:
    """Where compiled kernels are kept: $EGG_AGENT_CACHE_DIR, else ~/.cache/egg_agent; the temp dir if
    that is not writable."""
    base = os.environ.get("EGG_AGENT_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "egg_agent")
    uid = os.getuid() if hasattr(os, "getuid") else 0
    return [Path(base) / "kernels", Path(tempfile.gettempdir()) / f"egg_agent-kernels-{uid}"]


def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def _compile(cc: str, flags: list[str]) -> Path:
    key = hashlib.sha256("\n".join([C_SOURCE, " ".join(flags), cc, _cpu_key(), sys.platform]).encode()).hexdigest()[:16]
    errors = []
    for folder in _cache_dirs():
        out = folder / f"mtrnn_{key}.so"
        if out.exists():
            return out
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=out.parent, prefix=".build_") as tmp:
                src = Path(tmp) / "mtrnn.c"
                src.write_text(C_SOURCE)
                so = Path(tmp) / "mtrnn.so"
                proc = subprocess.run([cc, *flags, str(src), "-o", str(so), "-lm"], capture_output=True, text=True,
                                      timeout=120)
                if proc.returncode != 0:
                    raise RuntimeError(f"compiling the MTRNN kernel failed: {proc.stderr.strip()[:300]}")
                os.replace(so, out)  # atomic; concurrent builders write identical files
            return out
        except OSError as err:  # unwritable cache dir: try the next one
            errors.append(f"{folder}: {err}")
    raise RuntimeError("; ".join(errors))


def extra_flags() -> list[str]:
    """Compiler flags appended from ``$EGG_AGENT_MTRNN_CFLAGS`` (e.g. ``-march=x86-64-v3`` builds the AVX2
    kernel on an AVX-512 machine, ``-DLB=8`` forces the lane count)."""
    return os.environ.get("EGG_AGENT_MTRNN_CFLAGS", "").split()


def build(extra: list[str] | None = None) -> ctypes.CDLL:
    """Compile (or reuse from the cache) and load the kernel with ``extra`` flags after the defaults; raises
    RuntimeError when it cannot. ``lib.lanes`` is its vector width in episodes, ``lib.build`` what built it."""
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc/gcc/clang) on PATH")
    extra = extra_flags() if extra is None else list(extra)
    errors = []
    for flags in _FLAG_SETS:
        flags = [*flags, *extra]
        try:
            lib = ctypes.CDLL(str(_compile(cc, flags)))
            break
        except (RuntimeError, OSError, subprocess.SubprocessError) as err:
            errors.append(str(err))
    else:
        raise RuntimeError("; ".join(errors))
    i, f, p = ctypes.c_int, ctypes.c_float, ctypes.c_void_p
    lib.mtrnn_forward.argtypes = [i] * 8 + [p, p, f, f, f, f] + [p] * 8 + [p] * 7
    lib.mtrnn_forward.restype = None
    lib.mtrnn_backward.argtypes = [i] * 8 + [p, p, f, f, f, f] + [p] * 4 + [p] * 6 + [p] * 8 + [p]
    lib.mtrnn_backward.restype = None
    lib.mtrnn_lanes.argtypes, lib.mtrnn_lanes.restype = [], i
    lib.lanes = int(lib.mtrnn_lanes())
    lib.build = {"compiler": _compiler_version(cc), "flags": [f_ for f_ in flags if f_ not in ("-fPIC", "-shared")],
                 "lanes": lib.lanes}
    return lib


def _compiler_version(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
        return out.splitlines()[0].strip() if out else cc
    except (OSError, subprocess.SubprocessError):
        return cc


def get_lib() -> ctypes.CDLL | None:
    """The compiled kernel, or None (see :func:`error`) when it cannot be built or is disabled."""
    global _lib, _error
    if os.environ.get("EGG_AGENT_MTRNN_KERNEL", "").lower() == "python":
        return None
    if _lib is not None or _error is not None:
        return _lib
    with _lock:
        if _lib is None and _error is None:
            try:
                _lib = build()
            except Exception as err:  # noqa: BLE001 - any failure means: use the torch fallback
                _error = f"{type(err).__name__}: {err}"
    return _lib


@contextmanager
def using(lib: ctypes.CDLL):
    """Run the fused BPTT on ``lib`` (a kernel from :func:`build`) inside the block (``bench``'s extra builds)."""
    global _lib, _error
    with _lock:
        saved = _lib, _error
        _lib, _error = lib, None
    try:
        yield lib
    finally:
        with _lock:
            _lib, _error = saved


def build_info() -> dict | None:
    """What built the kernel in use: compiler, flags, lanes (None without a kernel)."""
    lib = get_lib()
    return None if lib is None else dict(lib.build)


def error() -> str | None:
    return _error


_pool: tuple[int, ThreadPoolExecutor] | None = None  # (pid, pool)


_threads_override: int | None = None


def default_threads() -> int:
    """The kernel's worker threads: ``$EGG_AGENT_MTRNN_THREADS``, else the cores this process may run on.
    Independent of torch's intra-op setting (the trainer runs the MTRNN stage at ``train.threads`` = 1,
    where torch's own thread pool only slows the small surrounding tensor ops, and its spinning workers
    would compete with the kernel's)."""
    if _threads_override is not None:
        return _threads_override
    env = os.environ.get("EGG_AGENT_MTRNN_THREADS", "")
    if env.strip():
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@contextmanager
def threads(n: int | None):
    """The kernel's thread count inside the block (None: :func:`default_threads`'s)."""
    global _threads_override
    saved, _threads_override = _threads_override, (None if n is None else max(1, int(n)))
    try:
        yield
    finally:
        _threads_override = saved


def _threads(nb: int, threads: int | None) -> int:
    """Worker threads for ``nb`` blocks: ``threads`` (None: :func:`default_threads`), at most one per block."""
    n = default_threads() if threads is None else int(threads)
    return max(1, min(n, nb))


def _run_blocks(fn, nb: int, threads: int | None) -> None:
    """``fn(nb0, nb1)`` over the blocks 0 .. nb - 1, split into contiguous ranges, one per thread (ctypes
    releases the GIL during the call, so the ranges run in parallel)."""
    global _pool
    n = _threads(nb, threads)
    if n == 1:
        fn(0, nb)
        return
    with _lock:  # a new pool after a fork: the parent's threads do not exist in the child
        if _pool is None or _pool[0] != os.getpid() or _pool[1]._max_workers < n:
            _pool = (os.getpid(), ThreadPoolExecutor(max_workers=max(n, os.cpu_count() or 1),
                                                     thread_name_prefix="mtrnn-kernel"))
    cuts = [round(i * nb / n) for i in range(n + 1)]
    for fut in [_pool[1].submit(fn, a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]:
        fut.result()


def _ptr(t: torch.Tensor) -> int:
    if not (t.dtype == torch.float32 and t.is_contiguous() and t.device.type == "cpu" and t.data_ptr() % 64 == 0):
        raise ValueError("MTRNN kernel: expected a contiguous, 64-byte aligned float32 CPU tensor")
    return t.data_ptr()


def pack_weights(w: dict, attention: bool) -> dict:
    """The kernel's packed matrices (see the C source) and their transposes."""
    d = w["iocf"].shape[0]
    e = torch.zeros(1)
    wa = w["a"].contiguous() if attention else e
    wcf = torch.cat([w["cfio"], w["cfcf"], w["cfcs"]], 1).contiguous()
    wcs = torch.cat([w["cscf"], w["cscs"]], 1).contiguous()
    wio = w["iocf"].contiguous()
    return {"wa": wa, "ba": w["b_a"].contiguous() if attention else e, "wcf": wcf, "bcf": w["b_cf"].contiguous(),
            "wcs": wcs, "bcs": w["b_cs"].contiguous(), "wio": wio, "bio": w["b_io"].contiguous(),
            "waT": wa.t().contiguous() if attention else e, "wcfT": wcf.t().contiguous(), "wcsT": wcs.t().contiguous(),
            "wioT": wio.t().contiguous(), "d": d}


def forward(lib, t_seq, alpha, dec_f, rate_f, dec_s, rate_s, pw: dict, cf: int, cs: int, attention: bool,
            threads: int | None = None):
    """Forward loop on T [B, T, D]. Returns ``(y_IO [B, T, D], blocked activations for backward)``.
    The blocks of ``lib.lanes`` episodes are split between ``threads`` threads (None: :func:`default_threads`)."""
    b, steps, d = t_seq.shape
    lanes = lib.lanes
    nb = -(-b // lanes)
    e = lambda *s: torch.empty(*s, dtype=torch.float32)  # noqa: E731
    x, hs, y = e(steps, nb, d, lanes), e(steps, nb, cf + cs, lanes), e(steps, nb, d, lanes)
    yl, s, a = (e(steps, nb, d, lanes) for _ in range(3)) if attention else (e(16), e(16), e(16))
    y_out = e(b, steps, d)
    # contiguous copies bound to names: a temporary would be freed before the kernel reads it
    t_seq, alpha = t_seq.contiguous(), alpha.contiguous()
    ptrs = [_ptr(t_seq), _ptr(alpha), dec_f, rate_f, dec_s, rate_s,
            *[_ptr(pw[k]) for k in ("wa", "ba", "wcf", "bcf", "wcs", "bcs", "wio", "bio")],
            *[_ptr(k) for k in (x, hs, yl, s, a, y, y_out)]]
    _run_blocks(lambda nb0, nb1: lib.mtrnn_forward(b, steps, d, cf, cs, int(attention), nb0, nb1, *ptrs), nb, threads)
    return y_out, {"x": x, "h": hs, "yl": yl, "s": s, "a": a, "y": y}


def backward(lib, g_y, alpha, dec_f, rate_f, dec_s, rate_s, pw: dict, blk: dict, cf: int, cs: int, attention: bool,
             want_gx: bool = False, threads: int | None = None):
    """BPTT for dE/dy_IO [B, T, D]. Returns the packed weight gradients {"wa", "ba", "wcf", "bcf", "wcs",
    "bcs", "wio", "bio"} and, with ``want_gx``, dE/dx_IO [B, T, D] as "gx". Each block accumulates its
    own weight gradients (summed here in a fixed order), so the result does not depend on ``threads``."""
    b, steps, d = g_y.shape
    h, lanes = cf + cs, lib.lanes
    nb = -(-b // lanes)
    z = lambda *s: torch.zeros(nb, *s, lanes, dtype=torch.float32)  # noqa: E731
    acc = {"wa": z(d, d + cf) if attention else z(1), "ba": z(d) if attention else z(1), "wcf": z(cf, d + h), "bcf": z(cf),
           "wcs": z(cs, h), "bcs": z(cs), "wio": z(d, cf), "bio": z(d)}
    gx = torch.empty(b, steps, d, dtype=torch.float32) if want_gx else None
    g_y, alpha = g_y.contiguous(), alpha.contiguous()  # (bound to names: see forward)
    ptrs = [_ptr(g_y), _ptr(alpha), dec_f, rate_f, dec_s, rate_s, *[_ptr(pw[k]) for k in ("waT", "wcfT", "wcsT", "wioT")],
            *[_ptr(blk[k]) for k in ("x", "h", "yl", "s", "a", "y")],
            *[_ptr(acc[k]) for k in ("wa", "ba", "wcf", "bcf", "wcs", "bcs", "wio", "bio")],
            _ptr(gx) if gx is not None else None]
    _run_blocks(lambda nb0, nb1: lib.mtrnn_backward(b, steps, d, cf, cs, int(attention), nb0, nb1, *ptrs), nb, threads)
    out = {k: v.sum(-1).sum(0) for k, v in acc.items()}
    out["gx"] = gx
    return out
