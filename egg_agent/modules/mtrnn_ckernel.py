"""Optional C kernel for the time loops of :mod:`egg_agent.modules.mtrnn_fast` (Eqs. 2-10 and their BPTT).

The MTRNN's matrices are tiny (68 x 98 at most) and every (episode, step) depends on the previous step,
so a Python loop is dominated by per-op overhead (~5 us per torch op here). This kernel runs the loops
in C: per episode row, the forward step of Eqs. 2-10 and the input-gradient recursion of BPTT, as
matrix-vector products laid out so the compiler vectorises the inner loops. It is plain C (no Python or
torch headers), compiled with the system C compiler on first use (< 1 s) into a per-user cache, and
called through ctypes on the tensors' memory. Without a compiler (or with
``EGG_AGENT_MTRNN_KERNEL=python``) :mod:`mtrnn_fast` falls back to its torch implementation.

exp/tanh/sigmoid use branch-free Cephes-style float approximations (~1-2 ulp; the same formulas as
Cephes expf/tanhf) so they vectorise; results agree with torch's to float32 rounding (tested).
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
from pathlib import Path

import torch

C_SOURCE = r"""
#include <stdint.h>
#include <string.h>

static inline float f_exp(float x) {
    /* Cephes expf, branch-free: e^x = 2^n * e^r, |r| <= ln2/2 */
    x = x > 88.0f ? 88.0f : x;
    x = x < -87.0f ? -87.0f : x;
    float v = x * 1.44269504088896341f + 0.5f;
    int32_t n = (int32_t)v;                 /* truncation; floor for negative v below */
    n -= (int32_t)(v < (float)n);
    float fx = (float)n;
    float r = x - fx * 0.693359375f;
    r = r + fx * 2.12194440e-4f;
    float z = r * r;
    float y = ((((1.9875691500E-4f * r + 1.3981999507E-3f) * r + 8.3334519073E-3f) * r
                + 4.1665795894E-2f) * r + 1.6666665459E-1f) * r + 5.0000001201E-1f;
    y = y * z + r + 1.0f;
    union { int32_t i; float f; } p;
    p.i = (n + 127) << 23;
    return y * p.f;
}

static inline float f_tanh(float x) {
    /* Cephes tanhf: odd polynomial for |x| < 0.625, 1 - 2 / (e^{2|x|} + 1) otherwise */
    float ax = x < 0.0f ? -x : x;
    float z = x * x;
    float small = ((((-5.70498872745E-3f * z + 2.06390887954E-2f) * z - 5.37397155531E-2f) * z
                    + 1.33314422036E-1f) * z - 3.33332819422E-1f) * z * x + x;
    float big = 1.0f - 2.0f / (f_exp(2.0f * ax) + 1.0f);
    big = x < 0.0f ? -big : big;
    return ax < 0.625f ? small : big;
}

static inline float f_sigmoid(float x) { return 1.0f / (1.0f + f_exp(-x)); }

static void vtanh(float *restrict y, const float *restrict x, int n) {
    for (int i = 0; i < n; i++) y[i] = f_tanh(x[i]);
}

/* y[0:n] += a * w[0:n] */
static inline void axpy(float *restrict y, float a, const float *restrict w, int n) {
    for (int j = 0; j < n; j++) y[j] += a * w[j];
}

/* y[0:m] += sum_k x[k] * WT[k][0:m]   (WT row-major [kn][ld], columns 0..m-1) */
static inline void matvec_t(float *restrict y, const float *restrict x, const float *restrict WT, int kn, int m, int ld) {
    for (int k = 0; k < kn; k++) axpy(y, x[k], WT + (long)k * ld, m);
}

/* Forward over all steps, one episode row at a time (rows are independent).
   Layouts (row-major): Tin/X/YL/S/A/Y [T][B][D], Hs [T][B][H], H = CF + CS, h = [tanh u_cf, tanh u_cs].
   Transposed weights: WaxT [D][D] (x part of W_A), WacT [CF][D] (Cf part of W_A), WcfioT [D][CF],
   WcfcfT [CF][CF], WcfcsT [CS][CF], WcscfT [CF][CS], WcscsT [CS][CS], WiocfT [CF][D]. */
void mtrnn_forward(int B, int T, int D, int CF, int CS, int att,
                   const float *Tin, const float *alpha, float dec_f, float rate_f, float dec_s, float rate_s,
                   const float *WaxT, const float *WacT, const float *bA,
                   const float *WcfioT, const float *WcfcfT, const float *WcfcsT, const float *bcf,
                   const float *WcscfT, const float *WcscsT, const float *bcs,
                   const float *WiocfT, const float *bio,
                   float *X, float *Hs, float *YL, float *S, float *A, float *Y) {
    const int H = CF + CS;
    float ucf[CF > 0 ? CF : 1], ucs[CS > 0 ? CS : 1], hprev[H], l[D], g[D], pcf[CF], pcs[CS > 0 ? CS : 1], yo[D];
    for (int b = 0; b < B; b++) {
        memset(ucf, 0, sizeof(float) * CF);
        memset(ucs, 0, sizeof(float) * CS);
        memset(hprev, 0, sizeof(float) * H);
        const float *yprev = 0;
        for (int t = 0; t < T; t++) {
            const long o = ((long)t * B + b);
            const float *tin = Tin + o * D;
            float *x = X + o * D;
            if (t == 0) {
                for (int j = 0; j < D; j++) x[j] = tin[j];
            } else {
                for (int j = 0; j < D; j++) x[j] = alpha[j] * yprev[j] + (1.0f - alpha[j]) * tin[j];
            }
            const float *hcf = hprev, *hcs = hprev + CF;
            if (att) {
                float *yl = YL + o * D, *s = S + o * D, *a = A + o * D;
                for (int j = 0; j < D; j++) l[j] = bA[j];
                matvec_t(l, x, WaxT, D, D, D);
                matvec_t(l, hcf, WacT, CF, D, D);
                vtanh(yl, l, D);
                float mx = yl[0];
                for (int j = 1; j < D; j++) mx = yl[j] > mx ? yl[j] : mx;
                float sum = 0.0f;
                for (int j = 0; j < D; j++) { s[j] = f_exp(yl[j] - mx); }
                for (int j = 0; j < D; j++) sum += s[j];
                float inv = 1.0f / sum;
                for (int j = 0; j < D; j++) s[j] *= inv;
                for (int j = 0; j < D; j++) a[j] = f_sigmoid(s[j]);
                for (int j = 0; j < D; j++) g[j] = a[j] * x[j];
            } else {
                for (int j = 0; j < D; j++) g[j] = x[j];
            }
            for (int j = 0; j < CF; j++) pcf[j] = bcf[j];
            matvec_t(pcf, g, WcfioT, D, CF, CF);
            matvec_t(pcf, hcf, WcfcfT, CF, CF, CF);
            matvec_t(pcf, hcs, WcfcsT, CS, CF, CF);
            for (int j = 0; j < CS; j++) pcs[j] = bcs[j];
            matvec_t(pcs, hcf, WcscfT, CF, CS, CS);
            matvec_t(pcs, hcs, WcscsT, CS, CS, CS);
            float *h = Hs + o * H;
            for (int j = 0; j < CF; j++) ucf[j] = dec_f * ucf[j] + rate_f * pcf[j];
            for (int j = 0; j < CS; j++) ucs[j] = dec_s * ucs[j] + rate_s * pcs[j];
            vtanh(h, ucf, CF);
            vtanh(h + CF, ucs, CS);
            for (int j = 0; j < D; j++) yo[j] = bio[j];
            matvec_t(yo, h, WiocfT, CF, D, D);
            float *y = Y + o * D;
            vtanh(y, yo, D);
            memcpy(hprev, h, sizeof(float) * H);
            yprev = y;
        }
    }
}

/* BPTT input-gradient recursion (weight gradients are accumulated by the caller from these).
   Outputs: GO [T][B][D] (grad of the IO pre-activation), GL [T][B][D] (grad of the attention
   pre-activation u_A), GP [T][B][H] (grad of p, the bracket of Eqs. 7-8), GX [T][B][D] (grad of x_IO).
   Weights in their natural [out][in] layout: Wa [D][D+CF], Wcfio [CF][D], Wcfcf [CF][CF], Wcfcs [CF][CS],
   Wcscf [CS][CF], Wcscs [CS][CS], Wiocf [D][CF]. */
void mtrnn_backward(int B, int T, int D, int CF, int CS, int att,
                    const float *GY, const float *alpha, float dec_f, float rate_f, float dec_s, float rate_s,
                    const float *Wa, const float *Wcfio, const float *Wcfcf, const float *Wcfcs,
                    const float *Wcscf, const float *Wcscs, const float *Wiocf,
                    const float *X, const float *Hs, const float *YL, const float *S, const float *A, const float *Y,
                    float *GO, float *GL, float *GP, float *GX) {
    const int H = CF + CS, LDA = D + CF;
    float gh[H], gucf[CF], gucs[CS > 0 ? CS : 1], gg[D], gs[D];
    for (int b = 0; b < B; b++) {
        memset(gucf, 0, sizeof(float) * CF);
        memset(gucs, 0, sizeof(float) * CS);
        for (int t = T - 1; t >= 0; t--) {
            const long o = ((long)t * B + b);
            const float *y = Y + o * D, *gyd = GY + o * D, *h = Hs + o * H, *x = X + o * D;
            float *go = GO + o * D, *gp = GP + o * H, *gx = GX + o * D, *gl = GL + o * D;
            if (t < T - 1) {
                const float *gxn = GX + (o + B) * D;
                for (int j = 0; j < D; j++) go[j] = (gyd[j] + alpha[j] * gxn[j]) * (1.0f - y[j] * y[j]);
            } else {
                for (int j = 0; j < D; j++) go[j] = gyd[j] * (1.0f - y[j] * y[j]);
            }
            memset(gh, 0, sizeof(float) * H);
            for (int j = 0; j < D; j++) axpy(gh, go[j], Wiocf + (long)j * CF, CF);
            if (t < T - 1) {
                const float *gpn = GP + (o + B) * H;
                if (att) {
                    const float *gln = GL + (o + B) * D;
                    for (int j = 0; j < D; j++) axpy(gh, gln[j], Wa + (long)j * LDA + D, CF);
                }
                for (int j = 0; j < CF; j++) { axpy(gh, gpn[j], Wcfcf + (long)j * CF, CF); axpy(gh + CF, gpn[j], Wcfcs + (long)j * CS, CS); }
                for (int j = 0; j < CS; j++) { axpy(gh, gpn[CF + j], Wcscf + (long)j * CF, CF); axpy(gh + CF, gpn[CF + j], Wcscs + (long)j * CS, CS); }
            }
            for (int j = 0; j < CF; j++) gucf[j] = dec_f * gucf[j] + gh[j] * (1.0f - h[j] * h[j]);
            for (int j = 0; j < CS; j++) gucs[j] = dec_s * gucs[j] + gh[CF + j] * (1.0f - h[CF + j] * h[CF + j]);
            for (int j = 0; j < CF; j++) gp[j] = rate_f * gucf[j];
            for (int j = 0; j < CS; j++) gp[CF + j] = rate_s * gucs[j];
            memset(gg, 0, sizeof(float) * D);
            for (int j = 0; j < CF; j++) axpy(gg, gp[j], Wcfio + (long)j * D, D);
            if (att) {
                const float *s = S + o * D, *a = A + o * D, *yl = YL + o * D;
                float dot = 0.0f;
                for (int j = 0; j < D; j++) gs[j] = gg[j] * x[j] * (a[j] * (1.0f - a[j]));
                for (int j = 0; j < D; j++) dot += gs[j] * s[j];
                for (int j = 0; j < D; j++) gl[j] = s[j] * (gs[j] - dot) * (1.0f - yl[j] * yl[j]);
                for (int j = 0; j < D; j++) gx[j] = gg[j] * a[j];
                for (int j = 0; j < D; j++) axpy(gx, gl[j], Wa + (long)j * LDA, D);
            } else {
                for (int j = 0; j < D; j++) gx[j] = gg[j];
            }
        }
    }
}
"""

_BASE_FLAGS = ["-O3", "-fPIC", "-shared", "-fno-math-errno", "-std=c99"]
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


def _cache_dir() -> Path:
    base = os.environ.get("EGG_AGENT_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "egg_agent")
    return Path(base) / "kernels"


def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cc and shutil.which(cc):
            return cc
    return None


def _compile(cc: str, flags: list[str]) -> Path:
    key = hashlib.sha256("\n".join([C_SOURCE, " ".join(flags), cc, _cpu_key(), sys.platform]).encode()).hexdigest()[:16]
    out = _cache_dir() / f"mtrnn_{key}.so"
    if out.exists():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=".build_") as tmp:
        src = Path(tmp) / "mtrnn.c"
        src.write_text(C_SOURCE)
        so = Path(tmp) / "mtrnn.so"
        proc = subprocess.run([cc, *flags, str(src), "-o", str(so), "-lm"], capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            raise RuntimeError(f"compiling the MTRNN kernel failed: {proc.stderr.strip()[:300]}")
        os.replace(so, out)  # atomic; concurrent builders write identical files
    return out


def _build() -> ctypes.CDLL:
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc/gcc/clang) on PATH")
    errors = []
    for flags in _FLAG_SETS:
        try:
            lib = ctypes.CDLL(str(_compile(cc, flags)))
            break
        except (RuntimeError, OSError, subprocess.SubprocessError) as err:
            errors.append(str(err))
    else:
        raise RuntimeError("; ".join(errors))
    i, f, p = ctypes.c_int, ctypes.c_float, ctypes.c_void_p
    lib.mtrnn_forward.argtypes = [i] * 6 + [p, p, f, f, f, f] + [p] * 3 + [p] * 4 + [p] * 3 + [p] * 2 + [p] * 6
    lib.mtrnn_forward.restype = None
    lib.mtrnn_backward.argtypes = [i] * 6 + [p, p, f, f, f, f] + [p] * 7 + [p] * 6 + [p] * 4
    lib.mtrnn_backward.restype = None
    return lib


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
                _lib = _build()
            except Exception as err:  # noqa: BLE001 - any failure means: use the torch fallback
                _error = f"{type(err).__name__}: {err}"
    return _lib


def error() -> str | None:
    return _error


def _ptr(t: torch.Tensor) -> int:
    assert t.dtype == torch.float32 and t.is_contiguous() and t.device.type == "cpu"
    return t.data_ptr()


def forward(lib, t_tm, alpha, dec_f, rate_f, dec_s, rate_s, w: dict, attention: bool):
    """Run the forward loop on time-major T [T, B, D]; returns the stored activations (time-major)."""
    steps, bsz, d = t_tm.shape
    cf, cs = w["cfcf"].shape[0], w["cscs"].shape[0]
    e = lambda *s: torch.empty(*s, dtype=torch.float32)  # noqa: E731
    x, hs, y = e(steps, bsz, d), e(steps, bsz, cf + cs), e(steps, bsz, d)
    yl, s, a = (e(steps, bsz, d) for _ in range(3)) if attention else (e(1), e(1), e(1))
    T = lambda m: m.t().contiguous()  # noqa: E731
    dummy = e(1)
    wa = w["a"]
    keep = [T(wa[:, :d]) if attention else dummy, T(wa[:, d:]) if attention else dummy, w["b_a"] if attention else dummy,
            T(w["cfio"]), T(w["cfcf"]), T(w["cfcs"]), w["b_cf"], T(w["cscf"]), T(w["cscs"]), w["b_cs"], T(w["iocf"]), w["b_io"]]
    tin, alpha = t_tm.contiguous(), alpha.contiguous()
    lib.mtrnn_forward(bsz, steps, d, cf, cs, int(attention), _ptr(tin), _ptr(alpha), dec_f, rate_f, dec_s, rate_s,
                      *[_ptr(k) for k in keep], *[_ptr(k) for k in (x, hs, yl, s, a, y)])
    return {"x": x, "h": hs, "yl": yl, "s": s, "a": a, "y": y}


def backward(lib, g_y_tm, alpha, dec_f, rate_f, dec_s, rate_s, w: dict, acts: dict, attention: bool):
    """BPTT input-gradient recursion; returns go, gl, gp, gx (time-major)."""
    steps, bsz, d = g_y_tm.shape
    cf, cs = w["cfcf"].shape[0], w["cscs"].shape[0]
    e = lambda *s: torch.empty(*s, dtype=torch.float32)  # noqa: E731
    go, gp, gx = e(steps, bsz, d), e(steps, bsz, cf + cs), e(steps, bsz, d)
    gl = e(steps, bsz, d) if attention else e(1)
    wa = w["a"].contiguous() if attention else e(1)
    mats = [wa, *(w[k].contiguous() for k in ("cfio", "cfcf", "cfcs", "cscf", "cscs", "iocf"))]
    gy = g_y_tm.contiguous()
    lib.mtrnn_backward(bsz, steps, d, cf, cs, int(attention), _ptr(gy), _ptr(alpha.contiguous()), dec_f, rate_f, dec_s, rate_s,
                       *[_ptr(m) for m in mats], *[_ptr(acts[k]) for k in ("x", "h", "yl", "s", "a", "y")],
                       _ptr(go), _ptr(gl), _ptr(gp), _ptr(gx))
    return {"go": go, "gl": gl if attention else None, "gp": gp, "gx": gx}
