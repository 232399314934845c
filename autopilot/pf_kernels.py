"""Fused numba kernels for the particle filter's fast backend (``ParticleFilterParams(backend="fast")``).

The numpy code in :mod:`autopilot.localizer` is the reference; these kernels compute the same model
(paper eqs. 3 and 10-13, the same noise figures, floor, resampling and estimate) in fewer passes
over memory:

- **predict + update in one pass per tile** of :data:`TILE` particles: process noise, the Euler
  step, the bilinear map lookup and the Gaussian log-likelihood with its floor, written straight
  into the log-weights. Each stage is a separate small loop so that LLVM vectorises the
  arithmetic (the map gather stays scalar, vectorised gathers do not pay on x86).
- **Counter-based random numbers**: noise for particle ``i`` in a step comes from SplitMix64
  (Steele, Lea and Flood 2014) applied to ``key + (i * P + p + 1) * 0x9E3779B97F4A7C15``, where
  ``key`` is one 64-bit draw from the filter's ``numpy.random.Generator`` per step and ``P`` the
  number of normal pairs per particle, then Box-Muller in float32 (24-bit uniforms; tails are
  cut at 5.8 sigma, probability 7e-9). The stream therefore depends only on the seed, never on
  the number of threads, but it is not numpy's stream: the fast and the numpy backends are
  equal in distribution, not draw by draw (see tests/test_fast_pf.py).
- **Threads without a numba threading layer**: kernels are ``nogil`` and run on contiguous
  chunks from a small pool of Python threads (:func:`run_chunks`), so no OpenMP/TBB worker spins
  between kernels and steals the core from numpy (the issue with ``parallel=True`` on 2-vCPU
  machines unless ``OMP_WAIT_POLICY=passive``). Below :data:`MIN_CHUNK` particles per thread a
  kernel runs on the calling thread only.
- **Resampling by cumulative counts** (O(M), indices identical to
  :func:`autopilot.resampling.systematic` given the same weights and uniform) and an in-place
  expansion that keeps the particle array's identity (``ParticleFilter.particles`` stays a live
  view).

Trigonometry is a Cody-Waite reduction plus the Cephes polynomials, in float32 for float32
particles and float64 for float64 particles, so that it vectorises (numba has no vector libm
without Intel SVML); its error is within 2 ulp of numpy's.

Compilation: every kernel is ``cache=True``; the first use on a machine compiles them (a few
seconds, measured by ``benchmarks/run_all.py``), later processes load the cache. Importing this
module imports numba; :func:`available` tells whether that can work without importing it.
"""

from __future__ import annotations

import importlib.util
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic, overload

__all__ = [
    "MIN_CHUNK",
    "TILE",
    "available",
    "estimate_moments",
    "fused_step",
    "normals_for_step",
    "resample_inplace",
    "run_chunks",
    "systematic_upper",
    "thread_count",
    "weights",
]

TILE = 2048  # particles per inner tile: scratch arrays stay in L1/L2
MIN_CHUNK = 65_536  # fewest particles worth handing to another thread

# No 'nnan'/'ninf' (holes in the map are NaN and must be seen), no 'reassoc' (keeps the
# Cody-Waite reductions exact); contraction to FMA and reciprocal division are allowed.
_FM = {"nsz", "arcp", "contract", "afn"}

_FM_SUM = _FM | {"reassoc"}  # reductions only: reassociation lets LLVM vectorise a sum
_U64 = np.uint64
_GOLDEN = _U64(0x9E3779B97F4A7C15)
_MIX1 = _U64(0xBF58476D1CE4E5B9)
_MIX2 = _U64(0x94D049BB133111EB)


def available() -> bool:
    """True if numba can be imported (checked without importing this module)."""
    return importlib.util.find_spec("numba") is not None


# --- threads -----------------------------------------------------------------------------------
_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def thread_count() -> int:
    """Threads used for large kernels: ``LAUV_PF_THREADS`` if set, else the CPUs available."""
    env = os.environ.get("LAUV_PF_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _executor(workers: int) -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None or _pool._max_workers < workers:  # noqa: SLF001
            _pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="lauv-pf")
        return _pool


def chunk_bounds(n: int, min_chunk: int = MIN_CHUNK) -> list[tuple[int, int]]:
    """Split [0, n) into at most thread_count() contiguous, TILE-aligned chunks."""
    k = max(1, min(thread_count(), n // max(1, min_chunk)))
    if k == 1:
        return [(0, n)]
    step = -(-n // k)
    step = -(-step // TILE) * TILE
    return [(lo, min(lo + step, n)) for lo in range(0, n, step)]


def run_chunks(fn, n: int, *args, min_chunk: int = MIN_CHUNK) -> list:
    """fn(lo, hi, *args) over the chunks of [0, n); the last chunk runs on this thread."""
    bounds = chunk_bounds(n, min_chunk)
    if len(bounds) == 1:
        return [fn(0, n, *args)]
    pool = _executor(len(bounds) - 1)
    futures = [pool.submit(fn, lo, hi, *args) for lo, hi in bounds[:-1]]
    last = fn(*bounds[-1], *args)
    return [f.result() for f in futures] + [last]


# --- scalar building blocks --------------------------------------------------------------------
@intrinsic
def _f32_bits(typingctx, x):
    sig = types.uint32(types.float32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return sig, codegen


@intrinsic
def _bits_f32(typingctx, x):
    sig = types.float32(types.uint32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return sig, codegen


@intrinsic
def _bits_f64(typingctx, x):
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@njit(inline="always", fastmath=_FM, cache=True)
def _exp_nonpositive(x):
    """exp(x) for x <= 0 to ~1 ulp, flushing to 0 below -708 (weights under 1e-307 of the best).

    numpy's exp takes a slow path for results that underflow, which log-weights after a few
    floors routinely do; this one vectorises and never leaves the fast path.
    """
    k = np.floor(x * 1.4426950408889634 + 0.5)
    r = (x - k * 6.93147180369123816490e-1) - k * 1.90821492927058770002e-10
    p = 1.0 / 479001600.0
    p = p * r + 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    kk = np.int64(k) if x >= -708.0 else np.int64(0)
    scale = _bits_f64((kk + np.int64(1023)) << np.int64(52))
    return p * scale if x >= -708.0 else 0.0


@njit(inline="always", fastmath=_FM, cache=True)
def _mix64(z):
    """SplitMix64's output function (a bijection of uint64)."""
    z = (z ^ (z >> _U64(30))) * _MIX1
    z = (z ^ (z >> _U64(27))) * _MIX2
    return z ^ (z >> _U64(31))


@njit(inline="always", fastmath=_FM, cache=True)
def _logf(x):
    """Natural log of a positive, normal float32 (Cephes logf polynomial)."""
    f = np.float32
    b = _f32_bits(x)
    e = np.int32((b >> np.uint32(23)) & np.uint32(0xFF)) - np.int32(127)
    m = _bits_f32((b & np.uint32(0x7FFFFF)) | np.uint32(0x3F800000))  # [1, 2)
    big = m > f(1.4142135)
    m = m * f(0.5) if big else m
    e = e + np.int32(1) if big else e
    fe = f(e)
    r = m - f(1.0)
    z = r * r
    y = f(7.0376836292e-2) * r - f(1.1514610310e-1)
    y = y * r + f(1.1676998740e-1)
    y = y * r - f(1.2420140846e-1)
    y = y * r + f(1.4249322787e-1)
    y = y * r - f(1.6668057665e-1)
    y = y * r + f(2.0000714765e-1)
    y = y * r - f(2.4999993993e-1)
    y = y * r + f(3.3333331174e-1)
    y = y * r * z
    y = y + f(-2.12194440e-4) * fe
    y = y - f(0.5) * z
    return r + y + f(0.693359375) * fe


@njit(inline="always", fastmath=_FM, cache=True)
def _sincos32(x):
    """(sin x, cos x) in float32 for |x| < 8192 (Cephes sinf/cosf)."""
    f = np.float32
    ax = abs(x)
    j = np.int32(ax * f(1.2732395447351628))
    j = (j + np.int32(1)) & np.int32(-2)
    y = f(j)
    r = ((ax - y * f(0.78515625)) - y * f(2.4187564849853515625e-4)) - y * f(3.77489497744594108e-8)
    z = r * r
    sp = ((f(-1.9515295891e-4) * z + f(8.3321608736e-3)) * z - f(1.6666654611e-1)) * z * r + r
    cp = ((f(2.443315711809948e-5) * z - f(1.388731625493765e-3)) * z + f(4.166664568298827e-2)) * z * z
    cp = cp - f(0.5) * z + f(1.0)
    swap = (j & np.int32(2)) != 0
    s = cp if swap else sp
    c = sp if swap else cp
    s = -s if (j & np.int32(4)) != 0 else s
    c = -c if ((j + np.int32(2)) & np.int32(4)) != 0 else c
    s = -s if x < f(0.0) else s
    return s, c


@njit(inline="always", fastmath=_FM, cache=True)
def _sincos64(x):
    """(sin x, cos x) in float64 for |x| < 2**30 (Cephes sin/cos, 3-part reduction)."""
    ax = abs(x)
    j = np.int64(ax * 1.2732395447351628)
    j = (j + 1) & -2
    y = float(j)
    r = ((ax - y * 7.85398125648498535156e-1) - y * 3.77489470793079817668e-8) - y * 2.69515142907905952645e-15
    z = r * r
    sp = 1.58962301576546568060e-10
    sp = sp * z - 2.50507477628578072866e-8
    sp = sp * z + 2.75573136213857245213e-6
    sp = sp * z - 1.98412698295895385996e-4
    sp = sp * z + 8.33333333332211858878e-3
    sp = sp * z - 1.66666666666666307295e-1
    sp = r + r * z * sp
    cp = -1.13585365213876817300e-11
    cp = cp * z + 2.08757008419747316778e-9
    cp = cp * z - 2.75573141792967388112e-7
    cp = cp * z + 2.48015872888517045348e-5
    cp = cp * z - 1.38888888888730564116e-3
    cp = cp * z + 4.16666666666665929218e-2
    cp = 1.0 - 0.5 * z + z * z * cp
    swap = (j & 2) != 0
    s = cp if swap else sp
    c = sp if swap else cp
    s = -s if (j & 4) != 0 else s
    c = -c if ((j + 2) & 4) != 0 else c
    s = -s if x < 0.0 else s
    return s, c


def _sincos(x):  # pragma: no cover - replaced by the overload inside jitted code
    return math.sin(x), math.cos(x)


@overload(_sincos, jit_options={"cache": True, "fastmath": _FM, "forceinline": True})  # no IR inlining
def _ol_sincos(x):
    if x == types.float32:
        return lambda x: _sincos32(x)
    return lambda x: _sincos64(x)


@njit(inline="always", fastmath=_FM, cache=True)
def _box_muller(h):
    """Two standard normals (float32) from 48 bits of a 64-bit hash."""
    f = np.float32
    hi = np.uint32(h >> _U64(40))  # 24 bits -> u1 in (0, 1]
    lo = np.uint32((h >> _U64(8)) & _U64(0xFFFFFF))  # 24 bits -> u2 in [0, 1)
    u1 = (f(hi) + f(1.0)) * f(5.9604644775390625e-08)
    a = f(lo) * f(3.7450702e-07)  # 2 pi / 2**24
    r = np.sqrt(f(-2.0) * _logf(u1))
    s, c = _sincos32(a)
    return r * c, r * s


# --- noise tiles -------------------------------------------------------------------------------
@njit(nogil=True, fastmath=_FM, cache=True)
def _normals3(buf, key, i0, m):
    for j in range(m):
        c = _U64(i0 + j) * _U64(3)
        a0, a1 = _box_muller(_mix64(key + (c + _U64(1)) * _GOLDEN))
        a2, a3 = _box_muller(_mix64(key + (c + _U64(2)) * _GOLDEN))
        a4, a5 = _box_muller(_mix64(key + (c + _U64(3)) * _GOLDEN))
        buf[0, j] = a0
        buf[1, j] = a1
        buf[2, j] = a2
        buf[3, j] = a3
        buf[4, j] = a4
        buf[5, j] = a5


@njit(nogil=True, fastmath=_FM, cache=True)
def _normals4(buf, key, i0, m):
    for j in range(m):
        c = _U64(i0 + j) * _U64(4)
        a0, a1 = _box_muller(_mix64(key + (c + _U64(1)) * _GOLDEN))
        a2, a3 = _box_muller(_mix64(key + (c + _U64(2)) * _GOLDEN))
        a4, a5 = _box_muller(_mix64(key + (c + _U64(3)) * _GOLDEN))
        a6, a7 = _box_muller(_mix64(key + (c + _U64(4)) * _GOLDEN))
        buf[0, j] = a0
        buf[1, j] = a1
        buf[2, j] = a2
        buf[3, j] = a3
        buf[4, j] = a4
        buf[5, j] = a5
        buf[6, j] = a6
        buf[7, j] = a7


# Noise rows (of the 6 or 8 a particle gets per step): the same assignment in every kernel and
# in :func:`normals_for_step`, so that tests can replay a step through the numpy reference.
N_AU, N_AV, N_G, N_PE, N_PN, N_BAU, N_BAV, N_BG = range(8)


# --- motion (eqs. 10-12) -----------------------------------------------------------------------
@njit(nogil=True, fastmath=_FM, cache=True)
def _motion_nav(x, buf, i0, m, dt, inc_u, inc_v, inc_t, s_a, s_g, s_p, updated):
    """Rows EAST..V; inc_* = dt * reading; s_a = dt * accel sigma, s_g = dt * gyro sigma."""
    if updated:
        for j in range(m):
            i = _U64(i0 + j)  # unsigned: no negative-index wraparound, so LLVM vectorises
            u = (x[3, i] + inc_u) + s_a * buf[N_AU, j]
            v = (x[4, i] + inc_v) + s_a * buf[N_AV, j]
            th = (x[2, i] + inc_t) + s_g * buf[N_G, j]
            s, c = _sincos(th)
            x[0, i] = (x[0, i] + dt * (u * c - v * s)) + s_p * buf[N_PE, j]
            x[1, i] = (x[1, i] + dt * (u * s + v * c)) + s_p * buf[N_PN, j]
            x[2, i] = th
            x[3, i] = u
            x[4, i] = v
    else:
        for j in range(m):
            i = _U64(i0 + j)  # unsigned: no negative-index wraparound, so LLVM vectorises
            th = x[2, i]
            u = x[3, i]
            v = x[4, i]
            s, c = _sincos(th)
            x[0, i] = (x[0, i] + dt * (u * c - v * s)) + s_p * buf[N_PE, j]
            x[1, i] = (x[1, i] + dt * (u * s + v * c)) + s_p * buf[N_PN, j]
            x[3, i] = (u + inc_u) + s_a * buf[N_AU, j]
            x[4, i] = (v + inc_v) + s_a * buf[N_AV, j]
            x[2, i] = (th + inc_t) + s_g * buf[N_G, j]


@njit(nogil=True, fastmath=_FM, cache=True)
def _motion_bias(x, buf, i0, m, dt, a_u, a_v, g, s_a, s_g, s_p, w_a, w_g, updated):
    """Rows EAST..BIAS_G: each particle corrects the readings (a_u, a_v, g) by its own biases,
    which then random-walk (w_a, w_g per sample)."""
    if updated:
        for j in range(m):
            i = _U64(i0 + j)  # unsigned: no negative-index wraparound, so LLVM vectorises
            u = (x[3, i] + dt * (a_u - x[5, i])) + s_a * buf[N_AU, j]
            v = (x[4, i] + dt * (a_v - x[6, i])) + s_a * buf[N_AV, j]
            th = (x[2, i] + dt * (g - x[7, i])) + s_g * buf[N_G, j]
            x[5, i] = x[5, i] + w_a * buf[N_BAU, j]
            x[6, i] = x[6, i] + w_a * buf[N_BAV, j]
            x[7, i] = x[7, i] + w_g * buf[N_BG, j]
            s, c = _sincos(th)
            x[0, i] = (x[0, i] + dt * (u * c - v * s)) + s_p * buf[N_PE, j]
            x[1, i] = (x[1, i] + dt * (u * s + v * c)) + s_p * buf[N_PN, j]
            x[2, i] = th
            x[3, i] = u
            x[4, i] = v
    else:
        for j in range(m):
            i = _U64(i0 + j)  # unsigned: no negative-index wraparound, so LLVM vectorises
            th = x[2, i]
            u = x[3, i]
            v = x[4, i]
            s, c = _sincos(th)
            x[0, i] = (x[0, i] + dt * (u * c - v * s)) + s_p * buf[N_PE, j]
            x[1, i] = (x[1, i] + dt * (u * s + v * c)) + s_p * buf[N_PN, j]
            x[3, i] = (u + dt * (a_u - x[5, i])) + s_a * buf[N_AU, j]
            x[4, i] = (v + dt * (a_v - x[6, i])) + s_a * buf[N_AV, j]
            x[2, i] = (th + dt * (g - x[7, i])) + s_g * buf[N_G, j]
            x[5, i] = x[5, i] + w_a * buf[N_BAU, j]
            x[6, i] = x[6, i] + w_a * buf[N_BAV, j]
            x[7, i] = x[7, i] + w_g * buf[N_BG, j]


# --- update (eqs. 3 and 13) --------------------------------------------------------------------
@njit(nogil=True, fastmath=_FM, cache=True)
def _cells(x, i0, m, kk, wt, ok, rows, cols, east0, north0, cell):
    """Bilinear cell index and fractions of each particle, as mission.bathymetry.depth_at."""
    for j in range(m):
        i = _U64(i0 + j)
        fx = (np.float64(x[0, i]) - east0) / cell
        fy = (np.float64(x[1, i]) - north0) / cell
        inside = (fx >= 0.0) & (fx <= cols - 1) & (fy >= 0.0) & (fy <= rows - 1)
        fx = fx if inside else 0.0
        fy = fy if inside else 0.0
        ix = min(np.int64(fx), cols - 2)
        iy = min(np.int64(fy), rows - 2)
        kk[j] = iy * cols + ix
        wt[0, j] = fx - ix
        wt[1, j] = fy - iy
        ok[j] = inside


@njit(nogil=True, cache=True)
def _gather(kk, m, corners, depth, cols):
    for j in range(m):
        k = kk[j]
        corners[0, j] = depth[k]
        corners[1, j] = depth[k + 1]
        corners[2, j] = depth[k + cols]
        corners[3, j] = depth[k + cols + 1]


@njit(nogil=True, fastmath=_FM, cache=True)
def _loglik(wt, corners, ok, log_w, i0, m, shift, offset_m, sonar_m, half_inv_var, floor, x, mb_row, me):
    """log_w += max(-(m(x) + b - depth - range)^2 / (2 sigma^2), floor); NaN lookups get the floor.

    A corner without data (NaN) poisons the value only if it carries weight (depth_at's rule).
    ``shift`` is the previous step's maximum, subtracted here instead of in a separate pass.
    With ``mb_row >= 0`` rows ``mb_row`` and ``mb_row + 1`` of x are each particle's map-error
    estimate (b, db/ds): predicted by the transition me[0:4] (row-major 2x2), then corrected by
    the Kalman gain me[4:6] (ParticleFilter's map-error model).
    """
    for j in range(m):
        tx = wt[0, j]
        ty = wt[1, j]
        w00 = (1.0 - tx) * (1.0 - ty)
        w01 = tx * (1.0 - ty)
        w10 = (1.0 - tx) * ty
        w11 = tx * ty
        d = w00 * corners[0, j] if w00 > 0.0 else 0.0
        d += w01 * corners[1, j] if w01 > 0.0 else 0.0
        d += w10 * corners[2, j] if w10 > 0.0 else 0.0
        d += w11 * corners[3, j] if w11 > 0.0 else 0.0
        i = _U64(i0 + j)
        inn = (d - offset_m) - sonar_m
        if mb_row >= 0:
            b0 = x[mb_row, i]
            c0 = x[mb_row + 1, i]
            b = me[0] * b0 + me[1] * c0
            c = me[2] * b0 + me[3] * c0
            inn += b
            good = ok[j] and (inn == inn)
            x[mb_row, i] = b - me[4] * inn if good else b
            x[mb_row + 1, i] = c - me[5] * inn if good else c
        ll = -(inn * inn) * half_inv_var
        ll = ll if (ok[j] and ll >= floor) else floor  # NaN fails the comparison
        log_w[i] = (log_w[i] - shift) + ll


@njit(nogil=True, cache=True)
def _max(a, lo, hi):
    best = -np.inf
    for i in range(lo, hi):
        v = a[i]
        best = v if v > best else best
    return best


@njit(nogil=True, cache=True)
def _step_chunk(lo, hi, x, log_w, key, pairs, bias, predict, update, updated, dt, inc_u, inc_v, inc_t,
                a_u, a_v, g, s_a, s_g, s_p, w_a, w_g, depth, rows, cols, east0, north0, cell,
                shift, offset_m, sonar_m, half_inv_var, floor, mb_row, me):
    buf = np.empty((2 * pairs, TILE), np.float32)
    kk = np.empty(TILE, np.int64)
    wt = np.empty((2, TILE), np.float64)
    corners = np.empty((4, TILE), depth.dtype)
    ok = np.empty(TILE, np.bool_)
    for t0 in range(lo, hi, TILE):
        m = min(t0 + TILE, hi) - t0
        if predict:
            if pairs == 3:
                _normals3(buf, key, t0, m)
            else:
                _normals4(buf, key, t0, m)
            if bias:
                _motion_bias(x, buf, t0, m, dt, a_u, a_v, g, s_a, s_g, s_p, w_a, w_g, updated)
            else:
                _motion_nav(x, buf, t0, m, dt, inc_u, inc_v, inc_t, s_a, s_g, s_p, updated)
        if update:
            _cells(x, t0, m, kk, wt, ok, rows, cols, east0, north0, cell)
            _gather(kk, m, corners, depth, cols)
            _loglik(wt, corners, ok, log_w, t0, m, shift, offset_m, sonar_m, half_inv_var, floor, x, mb_row, me)
    return _max(log_w, lo, hi) if update else 0.0


def fused_step(x, log_w, key, *, bias, predict, update, updated, dt, readings, sigmas, depth,
               geometry, shift, offset_m, sonar_m, half_inv_var, floor, map_error=None):
    """One predict and/or update over all particles; returns the new maximum log-weight.

    ``map_error`` = (row, transition 2x2, gain 2) of the map-error state, or None.

    ``readings`` = (a_u, a_v, g) and ``sigmas`` = (accel, gyro, position, accel walk, gyro walk)
    as in ParticleFilterParams; ``geometry`` = (rows, cols, east0_m, north0_m, cell_m).
    Scalars are cast to the particles' dtype so that the arithmetic stays in it.
    """
    t = x.dtype.type
    a_u, a_v, g = readings
    s_acc, s_gyr, s_pos, w_a, w_g = sigmas
    rows, cols, east0, north0, cell = geometry
    m = x.shape[1]
    maxima = run_chunks(
        _step_chunk, m, x, log_w, np.uint64(key), 4 if bias else 3, bias, predict, update, updated,
        t(dt), t(dt * a_u), t(dt * a_v), t(dt * g), t(a_u), t(a_v), t(g),
        t(dt * s_acc), t(dt * s_gyr), t(s_pos), t(w_a), t(w_g),
        depth, rows, cols, float(east0), float(north0), float(cell),
        float(shift), float(offset_m), float(sonar_m), float(half_inv_var), float(floor),
        -1 if map_error is None else int(map_error[0]),
        # Same dtype either way: one compiled specialisation of the kernel per particle dtype.
        np.zeros(6, x.dtype) if map_error is None else np.concatenate(
            [np.ravel(map_error[1]), np.ravel(map_error[2])]).astype(x.dtype),
    )
    return max(maxima)


@njit(nogil=True, cache=True)
def _noise_chunk(lo, hi, out, key, pairs):
    buf = np.empty((2 * pairs, TILE), np.float32)
    for t0 in range(lo, hi, TILE):
        m = min(t0 + TILE, hi) - t0
        if pairs == 3:
            _normals3(buf, key, t0, m)
        else:
            _normals4(buf, key, t0, m)
        for r in range(2 * pairs):
            for j in range(m):
                out[r, t0 + j] = buf[r, j]
    return 0.0


def normals_for_step(key: int, n: int, pairs: int) -> np.ndarray:
    """The [2 * pairs, n] float32 normals a step with this key gives its particles (rows N_*)."""
    out = np.empty((2 * pairs, n), np.float32)
    run_chunks(_noise_chunk, n, out, np.uint64(key), pairs)
    return out


# --- weights ---------------------------------------------------------------------------------
@njit(nogil=True, fastmath=_FM, cache=True)
def _exp_tile(log_w, i0, m, shift, w):
    for j in range(m):
        i = _U64(i0 + j)
        w[i] = _exp_nonpositive(log_w[i] - shift)


@njit(nogil=True, fastmath=_FM_SUM, cache=True)
def _sum_tile(w, i0, m):
    s1 = 0.0
    s2 = 0.0
    for j in range(m):
        v = w[_U64(i0 + j)]
        s1 += v
        s2 += v * v
    return s1, s2


@njit(nogil=True, cache=True)
def _weights_chunk(lo, hi, log_w, shift, w):
    s1 = 0.0
    s2 = 0.0
    for t0 in range(lo, hi, TILE):
        m = min(t0 + TILE, hi) - t0
        _exp_tile(log_w, t0, m, shift, w)
        a, b = _sum_tile(w, t0, m)
        s1 += a
        s2 += b
    return np.array([s1, s2])


def weights(log_w, shift: float, out) -> tuple[float, float]:
    """out = exp(log_w - shift) (unnormalised, shift = the maximum); returns (sum, sum of squares)."""
    parts = run_chunks(_weights_chunk, log_w.shape[0], log_w, float(shift), out)
    return float(sum(p[0] for p in parts)), float(sum(p[1] for p in parts))


# --- resampling --------------------------------------------------------------------------------
@njit(nogil=True, cache=True)
def systematic_upper(weights, u, n):
    """upper[i] = ceil(n C_i - u) clipped to [0, n], upper[-1] = n, C the normalised cumsum.

    The same floating-point operations in the same order as resampling.systematic (sequential
    cumsum, division by its last element, no FMA), hence the same counts.
    """
    m = weights.shape[0]
    c = np.empty(m, np.float64)
    acc = 0.0
    for i in range(m):
        acc += weights[i]
        c[i] = acc
    total = c[m - 1]
    upper = np.empty(m, np.int64)
    for i in range(m):
        v = np.ceil(n * (c[i] / total) - u)
        v = 0.0 if v < 0.0 else (float(n) if v > n else v)
        upper[i] = np.int64(v)
    upper[m - 1] = n
    return upper


@njit(nogil=True, fastmath=_FM, cache=True)
def _trig_tile(x, i0, m, sin_out, cos_out):
    for j in range(m):
        s, c = _sincos(x[2, _U64(i0 + j)])
        sin_out[j] = s
        cos_out[j] = c


@njit(nogil=True, fastmath=_FM_SUM, cache=True)
def _count_weighted_sums(upper, i0, m, sin_t, cos_t):
    s_sum = 0.0
    c_sum = 0.0
    for j in range(m):
        i = _U64(i0 + j)
        cnt = upper[i] - (upper[i - _U64(1)] if i > 0 else 0)
        s_sum += cnt * np.float64(sin_t[j])
        c_sum += cnt * np.float64(cos_t[j])
    return s_sum, c_sum


@njit(nogil=True, cache=True)
def _theta_sums_chunk(lo, hi, x, upper):
    """(sum of count_i sin theta_i, sum of count_i cos theta_i) over [lo, hi)."""
    sin_t = np.empty(TILE, x.dtype)
    cos_t = np.empty(TILE, x.dtype)
    s_sum = 0.0
    c_sum = 0.0
    for t0 in range(lo, hi, TILE):
        m = min(t0 + TILE, hi) - t0
        _trig_tile(x, t0, m, sin_t, cos_t)
        a, b = _count_weighted_sums(upper, t0, m, sin_t, cos_t)
        s_sum += a
        c_sum += b
    return np.array([s_sum, c_sum])


@njit(nogil=True, fastmath=_FM, cache=True)
def _copy_wrap_chunk(lo, hi, src, dst, mean_theta):
    """dst = src with the heading re-centred on mean_theta: mean + wrap(theta - mean)."""
    t = src.dtype.type
    two_pi = t(2.0 * np.pi)
    pi = t(np.pi)
    mt = t(mean_theta)
    for r in range(src.shape[0]):
        if r == 2:
            for j in range(hi - lo):
                i = _U64(lo + j)
                a = (src[2, i] - mt) + pi
                dst[2, i] = mt + ((a - two_pi * np.floor(a / two_pi)) - pi)
        else:
            for j in range(hi - lo):
                i = _U64(lo + j)
                dst[r, i] = src[r, i]
    return 0.0


@njit(nogil=True, cache=True)
def _ancestors_chunk(lo, hi, upper, idx):
    """idx[k] = the source of output k, for the outputs of the sources in [lo, hi).

    Branch-free on the counts: every source adds 1 at its first output, and the running sum
    minus one is then the last source starting at or before k (dead sources share the start of
    the next live one, so they are counted before it).
    """
    first = upper[lo - 1] if lo > 0 else 0
    last = upper[hi - 1]
    for k in range(first, last):
        idx[k] = 0
    for i in range(lo, hi):
        start = upper[i - 1] if i > 0 else 0
        if start < last:
            idx[start] += 1
    acc = lo - 1
    for k in range(first, last):
        acc += idx[k]
        idx[k] = acc
    return 0.0


@njit(nogil=True, cache=True)
def _gather_rows_chunk(lo, hi, src, dst, idx):
    """dst[:, k] = src[:, idx[k]] for the outputs k in [lo, hi)."""
    for r in range(src.shape[0]):
        for j in range(hi - lo):
            k = _U64(lo + j)
            dst[r, k] = src[r, _U64(idx[k])]
    return 0.0


def resample_inplace(x, scratch, upper, idx) -> float:
    """x[:, k] = old x[:, index k] by the counts in ``upper``; returns the circular mean heading.

    The heading of every copy is re-centred on the circular mean of the resampled headings
    (ParticleFilter.resample's rule). ``scratch`` is an array like x and ``idx`` an int32 array
    of M (both overwritten); x keeps its identity, so views of it stay live.
    """
    m = x.shape[1]
    sums = run_chunks(_theta_sums_chunk, m, x, upper)
    s = sum(float(v[0]) for v in sums)
    c = sum(float(v[1]) for v in sums)
    mean_theta = math.atan2(s, c)
    run_chunks(_copy_wrap_chunk, m, x, scratch, mean_theta)
    run_chunks(_ancestors_chunk, m, upper, idx)
    run_chunks(_gather_rows_chunk, m, scratch, x, idx)
    return mean_theta


# --- estimate ----------------------------------------------------------------------------------
@njit(nogil=True, fastmath=_FM_SUM, cache=True)
def _weighted_sums(x, w, i0, m, sin_t, cos_t, out):
    d = x.shape[0]
    s0 = 0.0
    s1 = 0.0
    for j in range(m):
        wi = w[_U64(i0 + j)]
        s0 += wi
        s1 += wi * wi
    out[0] += s0
    out[1] += s1
    for r in range(d):
        acc = 0.0
        for j in range(m):
            i = _U64(i0 + j)
            acc += w[i] * np.float64(x[r, i])
        out[2 + r] += acc
    a = 0.0
    b = 0.0
    for j in range(m):
        wi = w[_U64(i0 + j)]
        a += wi * np.float64(sin_t[j])
        b += wi * np.float64(cos_t[j])
    out[2 + d] += a
    out[3 + d] += b


@njit(nogil=True, cache=True)
def _moments1_chunk(lo, hi, x, w):
    """Sums of w, w^2 and w * (each state row, sin theta, cos theta)."""
    out = np.zeros(x.shape[0] + 4)
    sin_t = np.empty(TILE, x.dtype)
    cos_t = np.empty(TILE, x.dtype)
    for t0 in range(lo, hi, TILE):
        m = min(t0 + TILE, hi) - t0
        _trig_tile(x, t0, m, sin_t, cos_t)
        _weighted_sums(x, w, t0, m, sin_t, cos_t, out)
    return out


@njit(nogil=True, fastmath=_FM, cache=True)
def _wrapped_dtheta(x, i0, m, theta, out):
    two_pi = 2.0 * np.pi
    for j in range(m):
        a = np.float64(x[2, _U64(i0 + j)]) - theta + np.pi
        out[j] = a - two_pi * np.floor(a / two_pi) - np.pi


@njit(nogil=True, fastmath=_FM_SUM, cache=True)
def _central_sums(x, w, i0, m, east, north, dth, out):
    a = 0.0
    b = 0.0
    c = 0.0
    d = 0.0
    for j in range(m):
        i = _U64(i0 + j)
        wi = w[i]
        de = np.float64(x[0, i]) - east
        dn = np.float64(x[1, i]) - north
        a += wi * de * de
        b += wi * de * dn
        c += wi * dn * dn
        d += wi * dth[j] * dth[j]
    out[0] += a
    out[1] += b
    out[2] += c
    out[3] += d


@njit(nogil=True, cache=True)
def _moments2_chunk(lo, hi, x, w, east, north, theta):
    """Weighted (de^2, de dn, dn^2, wrapped dtheta^2) about the given means."""
    out = np.zeros(4)
    dth = np.empty(TILE, np.float64)
    for t0 in range(lo, hi, TILE):
        m = min(t0 + TILE, hi) - t0
        _wrapped_dtheta(x, t0, m, theta, dth)
        _central_sums(x, w, t0, m, east, north, dth, out)
    return out


def estimate_moments(x, w):
    """(sums1, second-moment function) for ParticleFilter.estimate: see the two chunk kernels."""
    m = x.shape[1]
    parts = run_chunks(_moments1_chunk, m, x, w)
    sums = np.sum(parts, axis=0)

    def central(east: float, north: float, theta: float) -> np.ndarray:
        return np.sum(run_chunks(_moments2_chunk, m, x, w, east, north, theta), axis=0)

    return sums, central
