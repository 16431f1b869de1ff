"""Compiled kernel behind :func:`touchreg.core.entropy.kde_entropy`: the ``O(K^2)`` inner sums of eq. 9.

``inner[b, j] = sum_i w_rel[b, i] k(s_bj - s_bi)`` with ``k(x) = exp(-1/2 ||x||^n / sigma^n)`` (eq. 10),
for a batch of ``B`` sets of ``K`` points. Fused: each pair's distance, kernel value and both products
(``k_ij = k_ji``, so every pair is visited once) stay in registers or in row-sized buffers that live in
L1 -- the numpy form built the ``K x K`` matrix in memory and went over it six times.

Why a hand-written exp: numba has no vectorized ``exp`` here (no SVML), and a scalar libm call per pair
cost ~6 ns, more than the whole numpy path. :func:`_exp_parts` splits ``exp(e) = 2^m p(f)``,
``m = round(e / ln 2)``, ``|f| <= ln2 / 2``, with ``p`` the degree-11 Taylor polynomial (truncation
``< f^12 / 12! < 7e-15`` relative); ``2^m`` is written as the IEEE-754 bit pattern ``(m + 1023) << 52``
into an int64 buffer that is read back as float64. Every step is plain arithmetic, so LLVM vectorizes the
row loop (AVX-512 / AVX2), and the result is float64 to ~1e-14 relative -- more exact than the float32
matrix path it replaced, at a third of its time.

Exponents are floored at ``E_FLOOR = -300`` (kernel ``>= 5e-131``, a change below ``K * 1e-130`` relative to
the diagonal term, which is 1) and relative weights below ``W_FLOOR = 1e-150`` are dropped by the caller, so
no product is subnormal (subnormal arithmetic is ~100x slower on x86).

Comes as a ``parallel=True`` driver over sets and a ``*_serial`` twin (see :mod:`touchreg.core._kernels`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

E_FLOOR = -300.0
W_FLOOR = 1e-150
_LOG2E = 1.4426950408889634
# ln 2 split Cody-Waite style: m * _LN2_HI is exact for |m| < 2^11, so f keeps full precision at |e| ~ 300
_LN2_HI = 0.693147180369123816490
_LN2_LO = 1.90821492927058770002e-10

# fastmath: the row reductions must be reassociated to vectorize (round-off level change only; every
# input is finite).
_JIT = dict(cache=True, error_model="numpy", fastmath=True)


@njit(**_JIT, inline="always")
def _exp_parts(e):
    """``exp(e) = 2^m * p`` for ``E_FLOOR <= e <= 0``: returns ``(m, p)``, ``m`` an integer-valued float."""
    m = math.floor(e * _LOG2E + 0.5)
    f = (e - m * _LN2_HI) - m * _LN2_LO
    p = 1.0 + f * (1.0 + f * (1.0 / 2 + f * (1.0 / 6 + f * (1.0 / 24 + f * (1.0 / 120 + f * (
        1.0 / 720 + f * (1.0 / 5040 + f * (1.0 / 40320 + f * (1.0 / 362880 + f * (
            1.0 / 3628800 + f * (1.0 / 39916800)))))))))))
    return m, p


@njit(**_JIT, inline="always")
def _exp_split(e, poly, bits):
    """``exp(max(e, E_FLOOR)) = poly * bits.view(float64)`` elementwise for ``e <= 0`` (1-D float64): the
    polynomial part into ``poly``, ``2^m`` as IEEE-754 bits into the int64 ``bits``. One plain loop, so it
    vectorizes; the caller multiplies the two where it uses the value (in the kde sums, inside the row sum)."""
    for i in range(e.shape[0]):
        m, p = _exp_parts(max(e[i], E_FLOOR))
        bits[i] = (np.int64(m) + 1023) << 52
        poly[i] = p


@njit(**_JIT)
def exp_nonpositive(e, out):
    """``out = exp(max(e, E_FLOOR))`` by :func:`_exp_split`: the kernel's exp, for tests."""
    bits = np.empty(e.shape[0], np.int64)
    _exp_split(e, out, bits)
    scale = bits.view(np.float64)
    for i in range(e.shape[0]):
        out[i] *= scale[i]


@njit(**_JIT)
def _kde_set(X, w, n, scale, out, d2, bits, pw):
    """Inner sums of one set: ``X`` (d, K) coordinates, ``w`` (K,) relative weights; ``out`` (K,)
    zeroed on entry; ``d2``, ``pw`` (K,) float64 and ``bits`` (K,) int64 scratch. ``scale = -1/(2 sigma^n)``.

    Row ``j`` visits the pairs ``i > j`` only and adds each kernel value to both sums. Every row loop runs
    over slices starting at 0 (views of the scratch and of ``i > j``): in that form LLVM vectorizes them
    (with a ``range(j + 1, K)`` loop it did not, and the pass was 3x slower)."""
    d, K = X.shape
    kval = bits.view(np.float64)
    for j in range(K):
        out[j] += w[j]  # i = j: k(0) = 1
        lo = j + 1
        L = K - lo
        if L == 0:
            break
        r2, pv, kv = d2[:L], pw[:L], kval[:L]
        for i in range(L):
            r2[i] = 0.0
        for c in range(d):
            xv = X[c, lo:]
            xj = X[c, j]
            for i in range(L):
                t = xv[i] - xj
                r2[i] += t * t
        # e = -1/2 (|x| / sigma)^n from |x|^2 with the cheapest exact operation
        if n == 2.0:
            for i in range(L):
                r2[i] = r2[i] * scale
        elif n == 1.0:
            for i in range(L):
                r2[i] = math.sqrt(r2[i]) * scale
        elif n == 0.5:
            for i in range(L):
                r2[i] = math.sqrt(math.sqrt(r2[i])) * scale
        else:
            half = 0.5 * n
            for i in range(L):
                r2[i] = r2[i] ** half * scale
        _exp_split(r2, pv, bits[:L])  # the kernel values of the pairs (j, i > j) are pv * kv
        wv, ov = w[lo:], out[lo:]
        wj = w[j]
        tot = 0.0
        for i in range(L):
            k = pv[i] * kv[i]
            tot += wv[i] * k
            ov[i] += wj * k
        out[j] += tot


@njit(**_JIT)
def _transpose_set(s, X):
    """``X[c, i] = s[i, c]``: one set's coordinates, contiguous over the particles."""
    K, d = s.shape
    for i in range(K):
        for c in range(d):
            X[c, i] = s[i, c]


@njit(**_JIT, parallel=True)
def kde_inner(s, w, n, scale, out):
    """``out[b, j] = sum_i w[b, i] k(s[b, j] - s[b, i])`` for positions ``s`` (B, K, d), ``w`` (B, K); ``out``
    zeroed. Only differences of positions enter, so no centring is needed for precision."""
    B, K, d = s.shape
    for b in prange(B):
        X = np.empty((d, K))
        _transpose_set(s[b], X)
        d2 = np.empty(K)
        pw = np.empty(K)
        bits = np.empty(K, np.int64)
        _kde_set(X, w[b], n, scale, out[b], d2, bits, pw)


@njit(**_JIT)
def kde_inner_serial(s, w, n, scale, out):
    """Single-threaded twin of :func:`kde_inner`."""
    B, K, d = s.shape
    X = np.empty((d, K))
    d2 = np.empty(K)
    pw = np.empty(K)
    bits = np.empty(K, np.int64)
    for b in range(B):
        _transpose_set(s[b], X)
        _kde_set(X, w[b], n, scale, out[b], d2, bits, pw)


# fastmath off: the determinant's sign test must see exact IEEE comparisons
@njit(cache=True, error_model="numpy")
def weighted_logdet3(Sigma, w, out):
    """``out[b] = sum_j w[b, j] log|Sigma[b, j]|`` for 3x3 ``Sigma`` (B, J, 3, 3), skipping zero weights.
    Returns the number of weighted matrices whose determinant is not positive (the caller raises)."""
    B, J = w.shape
    bad = 0
    for b in range(B):
        acc = 0.0
        for j in range(J):
            if w[b, j] > 0.0:
                S = Sigma[b, j]
                det = (S[0, 0] * (S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1])
                       - S[0, 1] * (S[1, 0] * S[2, 2] - S[1, 2] * S[2, 0])
                       + S[0, 2] * (S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]))
                if not det > 0.0:
                    bad += 1
                    continue
                acc += w[b, j] * math.log(det)
        out[b] = acc
    return bad
