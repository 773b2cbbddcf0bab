"""Compiled kernels of the online refinement, and which kernel is in use.

The refinement (:mod:`online_wiener.online.refiner`) evaluates, on the samples after a block,
the profile log-likelihood on the sufficient statistics and its gradient, scoring metric and
exact negative Hessian (:func:`online_wiener.likelihood.stats_loglik`,
:func:`online_wiener.likelihood.stats_newton`, the reference).  On the small matrices involved
(``D = (na+1)(r+1) + nb`` = 20, 9 parameters and about a thousand histogram points for the
paper's system) numpy's per-call overhead is most of their cost; :func:`compiled` gives the
same formulas, and the rest of the refinement's per-sample work (the statistics fold of a
block, the histogram points, the Newton direction by an equilibrated Cholesky solve, the line
search points, the published standard errors), as fixed-order loops compiled by numba
(``nopython``, ``fastmath=False``: no reassociation, no FMA contraction, no BLAS), cached on
disk (``cache=True``) so a process compiles them once per machine.  The loops over the points
keep several sums' accumulators advancing together (each sum still in its own order), and
the per-point quotients, which need no sum, in loops of their own that the compiler vectorises:
their cost is arithmetic, about 8 us for the Newton direction and 5 us for the likelihood of
the paper's system (about 500 points) on an AMD EPYC (Zen 4) core.

numba is optional (``pip install -e '.[fast]'``).  Without it, or with the environment
variable ``ONLINE_WIENER_KERNEL=numpy``, the refinement uses the numpy reference.  The two agree within
rounding, not to the bit (the reference's matrix products go through BLAS, whose summation
order is its own), so the kernel in use is part of the numeric platform
(:func:`name`, recorded by :mod:`online_wiener.numeric_platform`): a recording replays bit for
bit only on the same kernel.

Examples
--------
>>> name() in ("numpy", "numba " + (_numba_version() or ""))
True
"""

from __future__ import annotations

import functools
import importlib.metadata
import importlib.util
import math
import os
import types
from typing import Any, Callable, NamedTuple

import numpy as np

__all__ = ["name", "compiled", "compile_functions", "direct", "Refinement", "ENV"]

#: environment variable that forces the numpy reference (value ``numpy``)
ENV = "ONLINE_WIENER_KERNEL"


def _numba_version() -> str | None:
    if importlib.util.find_spec("numba") is None:
        return None
    try:
        return importlib.metadata.version("numba")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover - a numba without metadata
        return "unknown"


@functools.lru_cache(maxsize=1)
def name() -> str:
    """The kernel in use: ``"numba <version>"`` when numba is installed (and not disabled by
    ``ONLINE_WIENER_KERNEL=numpy``), else ``"numpy"`` (the reference)."""
    version = _numba_version()
    if version is None or os.environ.get(ENV, "").strip().lower() == "numpy":
        return "numpy"
    return f"numba {version}"


def _w(p: np.ndarray, na: int, nb: int, r: int, wv: np.ndarray, gam: np.ndarray, c: np.ndarray) -> None:
    """``w(p)``, ``gamma`` and ``c = [1, a]`` in place (:func:`~online_wiener.parametrisation.w_of`)."""
    k = na + nb
    gam[0] = p[k]
    gam[1] = 1.0
    for j in range(2, r + 1):
        gam[j] = p[k + j - 1]
    c[0] = 1.0
    for m in range(na):
        c[m + 1] = p[m]
    for m in range(na + 1):
        for j in range(r + 1):
            wv[m * (r + 1) + j] = c[m] * gam[j]
    for mm in range(nb):
        wv[(na + 1) * (r + 1) + mm] = -p[na + mm]


def _dot2(x: np.ndarray, y: np.ndarray) -> float:
    """``x . y`` in twice the working precision (Ogita, Rump and Oishi's Dot2: error-free
    products by Dekker's splitting and sums by Knuth's TwoSum, no FMA), rounded once.

    ``w^T S w`` is a sum of squared residuals computed from moments many orders of magnitude
    larger (the cancellation grows as the noise falls): at working precision its rounding
    error is what stops the Newton iterations on nearly noise-free data.
    """
    s = 0.0
    c = 0.0
    for i in range(x.size):
        a = x[i]
        b = y[i]
        p = a * b
        t = 134217729.0 * a  # 2^27 + 1
        ah = t - (t - a)
        al = a - ah
        t = 134217729.0 * b
        bh = t - (t - b)
        bl = b - bh
        ep = al * bl - (((p - ah * bh) - al * bh) - ah * bl)
        s2 = s + p
        bb = s2 - s
        es = (s - (s2 - bb)) + (p - bb)
        s = s2
        c += es + ep
    return s + c


def _gprime(gam: np.ndarray, Yp: np.ndarray, r: int) -> np.ndarray:
    """``g'`` at the points: ``sum_j j gamma_j ybar^(j-1)`` (j = 1..r, in that order)."""
    npts = Yp.shape[0]
    dg = np.empty(npts)
    for i in range(npts):
        acc = 0.0
        for j in range(1, r + 1):
            acc += Yp[i, j - 1] * (j * gam[j])
        dg[i] = acc
    return dg


def _quadratic(p: np.ndarray, S: np.ndarray, na: int, nb: int,
               r: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(Q, w, gamma, c, S w)`` with ``Q = w^T S w`` (:func:`_w`; both products by :func:`_dot2`)."""
    D = (na + 1) * (r + 1) + nb
    wv, gam, c = np.empty(D), np.empty(r + 1), np.empty(na + 1)
    _w(p, na, nb, r, wv, gam, c)
    Sw = np.empty(D)
    for a in range(D):
        Sw[a] = _dot2(S[a], wv)
    return _dot2(wv, Sw), wv, gam, c, Sw


def _loglik(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray, na: int, nb: int,
            r: int) -> float:
    """:func:`~online_wiener.likelihood.stats_loglik`; NaN where the reference gives ``None``."""
    Q, _, gam, _, _ = _quadratic(p, S, na, nb, r)
    if not Q > 0.0:
        return math.nan
    lj = _log_jacobian(gam, Yp, n, r)
    if math.isnan(lj):
        return math.nan
    return -0.5 * N * math.log(Q / N) + lj


def _jg(gam: np.ndarray, r: int) -> np.ndarray:
    """``[j gamma_j]`` (j = 1..r, r <= 5), zeros after: the coefficients of ``g'``."""
    jg = np.zeros(5)
    for j in range(1, r + 1):
        jg[j - 1] = j * gam[j]
    return jg


def _gprime_at(Yp: np.ndarray, i: int, r: int, jg0: float, jg1: float, jg2: float, jg3: float,
               jg4: float) -> float:
    """``g'`` at point ``i`` (``r <= 5``) from :func:`_jg`, summed in :func:`_gprime`'s order
    (:func:`_gprime_of` of the point's powers)."""
    return _gprime_of(Yp[i, 0], Yp[i, 1] if r > 1 else 0.0, Yp[i, 2] if r > 2 else 0.0, Yp[i, 3] if r > 3 else 0.0,
                      Yp[i, 4] if r > 4 else 0.0, r, jg0, jg1, jg2, jg3, jg4)


def _gprime_of(y1: float, y2: float, y3: float, y4: float, y5: float, r: int, jg0: float, jg1: float, jg2: float,
               jg3: float, jg4: float) -> float:
    """``g'`` at a point from its powers ``y^0..y^(r-1)`` (:func:`_gprime_at`): scalars only, so
    that a call per point is inlined (an array argument would count a reference per call)."""
    dgi = 0.0 + y1 * jg0
    if r > 1:
        dgi = dgi + y2 * jg1
    if r > 2:
        dgi = dgi + y3 * jg2
    if r > 3:
        dgi = dgi + y4 * jg3
    if r > 4:
        dgi = dgi + y5 * jg4
    return dgi


def _log_jacobian(gam: np.ndarray, Yp: np.ndarray, n: np.ndarray, r: int) -> float:
    """``sum_i n_i log g'(ybar_i)`` over the points in order, ``g'`` as :func:`_gprime` sums it;
    NaN when ``g' <= 0`` at a point.  For ``r <= 5`` with the coefficients in registers (the
    missing powers as exact zeros), the same bits."""
    if r > 5:
        dg = _gprime(gam, Yp, r)
        lj = 0.0
        for i in range(dg.size):
            if not dg[i] > 0.0:
                return math.nan
            lj += n[i] * math.log(dg[i])
        return lj
    jg = _jg(gam, r)
    jg0, jg1, jg2, jg3, jg4 = jg[0], jg[1], jg[2], jg[3], jg[4]
    lj = 0.0
    for i in range(Yp.shape[0]):
        dgi = _gprime_at(Yp, i, r, jg0, jg1, jg2, jg3, jg4)
        if not dgi > 0.0:
            return math.nan
        lj += n[i] * math.log(dgi)
    return lj


def _kappa_n(gam: np.ndarray, Yp: np.ndarray, n: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """``kappa_ji = j ybar_i^(j-1) / g'(ybar_i)`` (``j = 2..r``, rows; points in columns) and
    ``kappa_ji n_i`` (:func:`~online_wiener.likelihood._kappa`), with ``g'`` as :func:`_gprime`
    sums it and ``j / g'`` as ``j (1 / g')``: one division per point, within an ulp of the
    reference's quotient."""
    npts = Yp.shape[0]
    jg = np.empty(r)
    for j in range(1, r + 1):
        jg[j - 1] = j * gam[j]
    dg = np.empty(npts)  # 1 / g'
    for i in range(npts):
        dgi = 0.0
        for j in range(r):
            dgi += Yp[i, j] * jg[j]
        dg[i] = 1.0 / dgi
    kappa = np.empty((r - 1, npts))
    kn = np.empty((r - 1, npts))
    for jj in range(r - 1):
        kap, knj, jf = kappa[jj], kn[jj], float(jj + 2)
        for i in range(npts):
            kij = Yp[i, jj + 1] * (jf * dg[i])
            kap[i] = kij
            knj[i] = kij * n[i]
    return kappa, kn


def _row_sums(x: np.ndarray) -> np.ndarray:
    """``sum_i x_ji`` per row, each over the columns in order; four rows per pass, in
    independent accumulators (the latency of one addition per term is hidden, no sum is
    reassociated)."""
    q, npts = x.shape
    out = np.empty(q)
    for c0 in range(0, q, 4):
        x0, x1, x2, x3 = x[c0], x[min(c0 + 1, q - 1)], x[min(c0 + 2, q - 1)], x[min(c0 + 3, q - 1)]
        a0 = a1 = a2 = a3 = 0.0
        for i in range(npts):
            a0 += x0[i]
            a1 += x1[i]
            a2 += x2[i]
            a3 += x3[i]
        out[c0] = a0
        for t, a in ((1, a1), (2, a2), (3, a3)):
            if c0 + t < q:
                out[c0 + t] = a
    return out


def _cross_sums(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``sum_i x_ji y_ki`` for ``j <= k``, each over the columns in order (four entries per pass,
    as :func:`_row_sums`), mirrored to ``k < j``: the symmetric ``x^T y`` of ``x = kappa n``,
    ``y = kappa`` (the reference's lower triangle sums ``(kappa_k n) kappa_j`` instead: the same
    to rounding)."""
    q, npts = x.shape
    nq = q * (q + 1) // 2
    rows = np.empty(nq, dtype=np.int64)
    cols = np.empty(nq, dtype=np.int64)
    e = 0
    for j in range(q):
        for kk in range(j, q):
            rows[e] = j
            cols[e] = kk
            e += 1
    out = np.empty((q, q))
    for e0 in range(0, nq, 4):
        e1, e2, e3 = min(e0 + 1, nq - 1), min(e0 + 2, nq - 1), min(e0 + 3, nq - 1)
        x0, y0 = x[rows[e0]], y[cols[e0]]
        x1, y1 = x[rows[e1]], y[cols[e1]]
        x2, y2 = x[rows[e2]], y[cols[e2]]
        x3, y3 = x[rows[e3]], y[cols[e3]]
        a0 = a1 = a2 = a3 = 0.0
        for i in range(npts):
            a0 += x0[i] * y0[i]
            a1 += x1[i] * y1[i]
            a2 += x2[i] * y2[i]
            a3 += x3[i] * y3[i]
        for ee, a in ((e0, a0), (e1, a1), (e2, a2), (e3, a3)):
            out[rows[ee], cols[ee]] = a
            out[cols[ee], rows[ee]] = a
    return out


def _kappa_sums(gam: np.ndarray, Yp: np.ndarray, n: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``log g'`` parts of the gradient and the information: ``sum_i kappa_ji n_i`` and the
    symmetric ``sum_i (kappa_ji n_i) kappa_ki`` (:func:`_kappa_n`, :func:`_cross_sums`), each
    over the points in order.

    For ``2 <= r <= 5`` in two passes, ``1 / g'`` at the points (a loop without sums, which
    the compiler vectorises) then the sums with every accumulator in a register (the missing
    powers as zeros: they add exact zeros), else by :func:`_kappa_n`, :func:`_row_sums` and
    :func:`_cross_sums`; the two give the same bits."""
    if r < 2 or r > 5:
        kappa, kn = _kappa_n(gam, Yp, n, r)
        return _row_sums(kn), _cross_sums(kn, kappa)
    jg = _jg(gam, r)
    jg0, jg1, jg2, jg3, jg4 = jg[0], jg[1], jg[2], jg[3], jg[4]
    npts = Yp.shape[0]
    invs = np.empty(npts)  # 1 / g' first, a loop without sums (vectorised: its divisions cost most)
    for i in range(npts):
        y2 = Yp[i, 2] if r > 2 else 0.0
        y3 = Yp[i, 3] if r > 3 else 0.0
        dgi = (((0.0 + Yp[i, 0] * jg0) + Yp[i, 1] * jg1) + y2 * jg2) + y3 * jg3
        if r > 4:
            dgi = dgi + Yp[i, 4] * jg4
        invs[i] = 1.0 / dgi
    h00 = h01 = h02 = h03 = h11 = h12 = h13 = h22 = h23 = h33 = 0.0
    g0 = g1 = g2 = g3 = 0.0
    for i in range(npts):
        y1 = Yp[i, 1]
        y2 = Yp[i, 2] if r > 2 else 0.0
        y3 = Yp[i, 3] if r > 3 else 0.0
        y4 = Yp[i, 4] if r > 4 else 0.0
        inv = invs[i]
        k0 = y1 * (2.0 * inv)
        k1 = y2 * (3.0 * inv)
        k2 = y3 * (4.0 * inv)
        k3 = y4 * (5.0 * inv)
        ni = n[i]
        a0 = k0 * ni
        a1 = k1 * ni
        a2 = k2 * ni
        a3 = k3 * ni
        g0 += a0
        g1 += a1
        g2 += a2
        g3 += a3
        h00 += a0 * k0
        h01 += a0 * k1
        h02 += a0 * k2
        h03 += a0 * k3
        h11 += a1 * k1
        h12 += a1 * k2
        h13 += a1 * k3
        h22 += a2 * k2
        h23 += a2 * k3
        h33 += a3 * k3
    g4 = np.array((g0, g1, g2, g3))
    H4 = np.array(((h00, h01, h02, h03), (h01, h11, h12, h13), (h02, h12, h22, h23), (h03, h13, h23, h33)))
    return g4[: r - 1].copy(), H4[: r - 1, : r - 1].copy()


def _newton(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray, na: int, nb: int,
            r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`~online_wiener.likelihood.stats_newton`: ``(grad, H, Hn)``.

    Every sum runs over its terms in the reference's order (points, rows of ``S``), one
    accumulator per entry; the loops are nested so that the accumulators of several entries
    advance together, which hides the latency of the additions without reassociating a sum.
    """
    D = (na + 1) * (r + 1) + nb
    P = na + nb + r
    k = na + nb + 1
    Q, wv, gam, c, Sw = _quadratic(p, S, na, nb, r)
    J = np.zeros((D, P))  # d w / d p (parametrisation.w_jacobian)
    for mm in range(1, na + 1):
        for j in range(r + 1):
            J[mm * (r + 1) + j, mm - 1] = gam[j]
    for mm in range(nb):
        J[(na + 1) * (r + 1) + mm, na + mm] = -1.0
    for col in range(r):
        j = 0 if col == 0 else col + 1
        for m in range(na + 1):
            J[m * (r + 1) + j, na + nb + col] = c[m]
    # the log g' part: kappa_ij = j ybar_i^(j-1) / g'(ybar_i) (j = 2..r), its sum weighted by n
    # (gradient) and kappa^T diag(n) kappa (information)
    gk, HK = _kappa_sums(gam, Yp, n, r)
    s = N / Q
    gq = np.empty(P)
    for col in range(P):
        acc = 0.0
        for a in range(D):
            acc += J[a, col] * Sw[a]
        gq[col] = -s * acc
    grad = gq.copy()
    for jj in range(r - 1):
        grad[k + jj] += gk[jj]
    # S J and J^T (S J) over the nonzero entries of J only (a term 0 * x adds an exact zero)
    SJ = np.zeros((D, P))
    for b in range(D):
        for col in range(P):
            jbc = J[b, col]
            if jbc != 0.0:
                for a in range(D):
                    SJ[a, col] += S[a, b] * jbc
    JSJ = np.zeros((P, P))
    for c1 in range(P):
        for a in range(D):
            jac = J[a, c1]
            if jac != 0.0:
                for c2 in range(P):
                    JSJ[c1, c2] += jac * SJ[a, c2]
    H = np.empty((P, P))
    for c1 in range(P):
        for c2 in range(P):
            H[c1, c2] = s * JSJ[c1, c2]
    for j1 in range(r - 1):
        for j2 in range(r - 1):
            H[k + j1, k + j2] += HK[j1, j2]
    M = np.zeros((P, P))
    for mm in range(1, na + 1):
        for col in range(r):
            j = 0 if col == 0 else col + 1
            M[mm - 1, na + nb + col] = Sw[mm * (r + 1) + j]
    Hn = np.empty((P, P))
    for c1 in range(P):
        for c2 in range(P):
            Hn[c1, c2] = (H[c1, c2] + s * (M[c1, c2] + M[c2, c1])) - (2.0 / N) * (gq[c1] * gq[c2])
    return grad, H, Hn


def _stable(a: np.ndarray, na: int, rho: float = 1.0) -> bool:
    """:func:`~online_wiener.model.is_stable` of ``a[:na]`` (radius ``rho``): the Schur-Cohn
    step-down test on ``a_m / rho^m``."""
    k = np.empty(na + 1)
    k[0] = 1.0
    for m in range(na):
        if not math.isfinite(a[m]):
            return False
        k[m + 1] = a[m] / rho ** (m + 1)
    n = na
    while n > 0:
        kn = k[n]
        if not abs(kn) < 1.0:
            return False
        d = 1.0 - kn * kn
        nxt = np.empty(n)
        for j in range(n):
            nxt[j] = (k[j] - kn * k[n - j]) / d
        k = nxt
        n -= 1
    return True


def _valid_loglik(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray, na: int, nb: int,
                  r: int) -> float:
    """The refinement's ``loglik``: NaN unless ``p`` is finite with a stable ``A``, else :func:`_loglik`."""
    for i in range(p.size):
        if not math.isfinite(p[i]):
            return math.nan
    if not _stable(p, na):
        return math.nan
    return _loglik(p, S, N, Yp, n, na, nb, r)


def _monotone(gam: np.ndarray, Yp: np.ndarray, r: int) -> bool:
    """``g' > 0`` at every point, ``g'`` summed as :func:`_log_jacobian` sums it (the same
    decision as its NaN)."""
    if r > 5:
        dg = _gprime(gam, Yp, r)
        for i in range(dg.size):
            if not dg[i] > 0.0:
                return False
        return True
    jg = _jg(gam, r)
    jg0, jg1, jg2, jg3, jg4 = jg[0], jg[1], jg[2], jg[3], jg[4]
    for i in range(Yp.shape[0]):
        if not _gprime_at(Yp, i, r, jg0, jg1, jg2, jg3, jg4) > 0.0:
            return False
    return True


def _valid(p: np.ndarray, S: np.ndarray, Yp: np.ndarray, na: int, nb: int, r: int) -> bool:
    """Whether :func:`_valid_loglik` is a number at ``p`` (finite, ``A`` stable, ``w^T S w > 0``,
    ``g' > 0`` at the points), without its logarithms."""
    for i in range(p.size):
        if not math.isfinite(p[i]):
            return False
    if not _stable(p, na):
        return False
    Q, _, gam, _, _ = _quadratic(p, S, na, nb, r)
    if not Q > 0.0:
        return False
    return _monotone(gam, Yp, r)


def _bisect_identity(phi: np.ndarray, lo: float, hi: float, count: int, S: np.ndarray, Yp: np.ndarray, na: int,
                     nb: int, r: int) -> tuple[float, float]:
    """``count`` steps of the refinement's bisection for the scale of ``gamma_2..r`` towards
    ``g(y) = y`` that makes ``phi`` valid again (``LikelihoodRefiner``): the midpoint of
    ``[lo, hi]`` becomes ``lo`` where the scaled point is valid (:func:`_valid`), else ``hi``."""
    k = na + nb + 1
    cand = np.empty(phi.size)
    for _ in range(count):
        mid = 0.5 * (lo + hi)
        for j in range(phi.size):
            cand[j] = phi[j] * mid if j >= k else phi[j]
        if _valid(cand, S, Yp, na, nb, r):
            lo = mid
        else:
            hi = mid
    return lo, hi


def _cut(phi: np.ndarray, step: np.ndarray, trust: bool, to_boundary: float, Yp: np.ndarray, na: int, nb: int,
         r: int) -> tuple[np.ndarray, bool]:
    """The refinement's step cut to ``to_boundary`` of the way to ``g' = 0`` at a point (``g'``
    is linear in ``gamma``); a cut step is not trusted (``LikelihoodRefiner`` notes)."""
    k = na + nb + 1
    q = max(r - 1, 4)
    cg = np.zeros(q)  # (j + 2) gamma_(j+2) and the same of the step
    cs = np.zeros(q)
    for jj in range(r - 1):
        cg[jj] = (jj + 2) * phi[k + jj]
        cs[jj] = (jj + 2) * step[k + jj]
    c0, c1, c2, c3 = cg[0], cg[1], cg[2], cg[3]
    s0, s1, s2, s3 = cs[0], cs[1], cs[2], cs[3]
    t_max = math.inf
    for i in range(Yp.shape[0]):
        if r > 5:
            gp = 0.0
            dgp = 0.0
            for jj in range(r - 1):
                yj = Yp[i, jj + 1]
                gp += yj * cg[jj]
                dgp += yj * cs[jj]
        else:  # r <= 5: the coefficients in registers, the missing powers as exact zeros (the same bits)
            y1 = Yp[i, 1] if r > 1 else 0.0
            y2 = Yp[i, 2] if r > 2 else 0.0
            y3 = Yp[i, 3] if r > 3 else 0.0
            y4 = Yp[i, 4] if r > 4 else 0.0
            gp = (((0.0 + y1 * c0) + y2 * c1) + y3 * c2) + y4 * c3
            dgp = (((0.0 + y1 * s0) + y2 * s1) + y3 * s2) + y4 * s3
        if dgp < 0.0:
            t = (gp + 1.0) / -dgp
            if t < t_max:
                t_max = t
    step = step.copy()
    if t_max < 1.0 / to_boundary:
        f = to_boundary * t_max
        for j in range(step.size):
            step[j] = f * step[j]
        trust = False
    return step, trust


def _halvings(phi: np.ndarray, step: np.ndarray, base: float, trust: bool, tries: int, S: np.ndarray, N: float,
              Yp: np.ndarray, n: np.ndarray, na: int, nb: int,
              r: int) -> tuple[bool, np.ndarray, float, np.ndarray, bool]:
    """At most ``tries`` points of the refinement's line search: ``phi + step``, accepted when
    valid and, unless ``trust``, not below the likelihood ``base``, else the step halved (and no
    longer trusted).  Returns ``(accepted, point, its log-likelihood, step, trust)``: the step
    and trust to go on with when nothing was accepted."""
    cand = np.empty(phi.size)
    step = step.copy()
    for _ in range(tries):
        for j in range(phi.size):
            cand[j] = phi[j] + step[j]
        ll = _valid_loglik(cand, S, N, Yp, n, na, nb, r)
        if not math.isnan(ll) and (trust or ll >= base):
            return True, cand, ll, step, trust
        for j in range(step.size):
            step[j] = 0.5 * step[j]
        trust = False
    return False, cand, math.nan, step, trust


def _cholesky(A: np.ndarray, tol: float) -> tuple[bool, np.ndarray, np.ndarray]:
    """Cholesky factor ``L`` of the equilibrated ``C = A / (d d^T)``, ``d = sqrt(|diag A|)``
    (its lower triangle is read, as LAPACK's ``eigh`` reads it), and ``d``; ``False`` when an
    entry of ``d`` is zero or a pivot (``L_jj^2``) is not above ``tol``.

    ``C`` has a unit diagonal when ``A``'s is positive, so ``1 <= lambda_max(C) <= P``; every
    pivot lies between ``lambda_min(C)`` and 1 (the ``j``-th is ``1 / (C_(1..j)^-1)_jj``).  The
    pivot test is therefore implied by ``lambda_min(C) > tol`` and implies that ``C`` is
    positive definite with no pivot below ``tol`` of its diagonal."""
    P = A.shape[0]
    d = np.empty(P)
    L = np.zeros((P, P))
    for i in range(P):
        d[i] = math.sqrt(abs(A[i, i]))
        if not d[i] > 0.0:  # also NaN
            return False, L, d
    for j in range(P):
        for i in range(j, P):
            acc = A[i, j] / (d[i] * d[j])
            for m in range(j):
                acc -= L[i, m] * L[j, m]
            if i == j:
                if not acc > tol:
                    return False, L, d
                L[j, j] = math.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    return True, L, d


def _cholesky_solve(L: np.ndarray, d: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A^-1 b`` from :func:`_cholesky`'s factors: ``x = (L L^T)^-1 (b / d) / d``."""
    P = b.size
    z = np.empty(P)
    for i in range(P):
        acc = b[i] / d[i]
        for m in range(i):
            acc -= L[i, m] * z[m]
        z[i] = acc / L[i, i]
    x = np.empty(P)
    for i in range(P - 1, -1, -1):
        acc = z[i]
        for m in range(i + 1, P):
            acc -= L[m, i] * x[m]
        x[i] = acc / L[i, i]
    for i in range(P):
        x[i] = x[i] / d[i]
    return x


def _psd_solve(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`~online_wiener.linalg.solve_psd`: the minimum-norm ``M^-1 b`` of a positive
    semi-definite ``M`` by the equilibrated eigen-solve (eigenvalues above ``1e-13`` of the
    largest kept), the eigenvectors by cyclic Jacobi rotations of its lower triangle (as
    LAPACK's ``eigh`` reads it; Rutishauser's formulas, sweeps until no rotation changes the
    matrix, at most 60)."""
    P = b.size
    d = np.empty(P)
    for i in range(P):
        d[i] = math.sqrt(abs(M[i, i]))
        if d[i] == 0.0:
            d[i] = 1.0
    A = np.empty((P, P))
    for i in range(P):
        for j in range(i + 1):
            A[i, j] = M[i, j] / (d[i] * d[j])
            A[j, i] = A[i, j]
    V = np.zeros((P, P))
    for i in range(P):
        V[i, i] = 1.0
    for _ in range(60):
        rotated = False
        for p in range(P - 1):
            for q in range(p + 1, P):
                apq = A[p, q]
                if apq == 0.0 or abs(apq) <= 1e-300:
                    continue
                app, aqq = A[p, p], A[q, q]
                if abs(apq) <= 1e-18 * math.sqrt(abs(app * aqq)):
                    A[p, q] = A[q, p] = 0.0
                    continue
                theta = (aqq - app) / (2.0 * apq)
                t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                rotated = True
                for k in range(P):
                    akp, akq = A[k, p], A[k, q]
                    A[k, p] = c * akp - sn * akq
                    A[k, q] = sn * akp + c * akq
                for k in range(P):
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - sn * aqk
                    A[q, k] = sn * apk + c * aqk
                A[p, q] = A[q, p] = 0.0
                for k in range(P):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - sn * vkq
                    V[k, q] = sn * vkp + c * vkq
        if not rotated:
            break
    wmax = -math.inf
    for i in range(P):
        wmax = max(wmax, A[i, i])
    x = np.zeros(P)
    for j in range(P):
        w = A[j, j]
        if not w > 1e-13 * wmax:
            continue
        acc = 0.0
        for i in range(P):
            acc += V[i, j] * (b[i] / d[i])
        coef = acc / w
        for i in range(P):
            x[i] += V[i, j] * coef
    for i in range(P):
        x[i] = x[i] / d[i]
    return x


def _direction(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray, na: int, nb: int, r: int,
               pd_tol: float, dec_trust: float, to_boundary: float
               ) -> tuple[int, np.ndarray, float, bool]:
    """The direction of the refinement's Newton step from ``p`` (``LikelihoodRefiner``'s solve
    phase): ``Hn^-1 grad`` when the negative Hessian passes :func:`_cholesky`'s pivot test at
    ``pd_tol``, else ``H^-1 grad`` (the scoring metric): by Cholesky when it passes the test,
    else by the minimum-norm eigen-solve (:func:`_psd_solve`); its decrement
    ``dec = grad^T step``, ``trust = dec < dec_trust``, and the step cut by :func:`_cut`.

    Returns ``(code, step, dec, trust)``: code 0 with the step; 1 when the Newton quantities
    or the decrement are not finite (no valid step)."""
    grad, H, Hn = _newton(p, S, N, Yp, n, na, nb, r)
    P = grad.size
    for i in range(P):
        if not math.isfinite(grad[i]):
            return 1, grad, math.nan, False
        for j in range(P):
            if not math.isfinite(Hn[i, j]):
                return 1, grad, math.nan, False
    ok, L, d = _cholesky(Hn, pd_tol)
    if not ok:
        ok, L, d = _cholesky(H, pd_tol)
    step = _cholesky_solve(L, d, grad) if ok else _psd_solve(H, grad)
    dec = 0.0
    for i in range(P):
        dec += grad[i] * step[i]
    if not math.isfinite(dec):
        return 1, step, dec, False
    step, trust = _cut(p, step, dec < dec_trust, to_boundary, Yp, na, nb, r)
    return 0, step, dec, trust


def _bin_points(hn: np.ndarray, hs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Means and counts of the occupied bins (``OutputHistogram.means``)."""
    m = 0
    for b in range(hn.size):
        if hn[b] > 0.0:
            m += 1
    ybar = np.empty(m)
    cnt = np.empty(m)
    m = 0
    for b in range(hn.size):
        if hn[b] > 0.0:
            ybar[m] = hs[b] / hn[b]
            cnt[m] = hn[b]
            m += 1
    return ybar, cnt


def _powers(y: np.ndarray, r: int) -> np.ndarray:
    """:func:`~online_wiener.likelihood.point_powers`: ``[y^0 .. y^(r-1)]`` by repeated products."""
    Yp = np.empty((y.size, r))
    for i in range(y.size):
        Yp[i, 0] = 1.0
        if r > 1:
            Yp[i, 1] = y[i]
        for j in range(2, r):
            Yp[i, j] = Yp[i, j - 1] * y[i]
    return Yp


def _points(hn: np.ndarray, hs: np.ndarray, r: int, grid: int, barrier: float) -> tuple[np.ndarray, np.ndarray]:
    """``OutputHistogram.points``: the powers of the bin means and of ``grid`` points spaced as
    ``numpy.linspace`` spaces them over their range, and their weights (counts, ``barrier``)."""
    ybar, cnt = _bin_points(hn, hs)
    m = ybar.size
    y = np.empty(m + grid)
    w = np.empty(m + grid)
    for i in range(m):
        y[i] = ybar[i]
        w[i] = cnt[i]
    lo, hi = ybar[0], ybar[m - 1]
    delta = hi - lo
    step = delta / (grid - 1)
    for i in range(grid):
        if step == 0.0:
            y[m + i] = (i / (grid - 1)) * delta + lo
        else:
            y[m + i] = i * step + lo
        w[m + i] = barrier
    if grid > 1:
        y[m + grid - 1] = hi
    return _powers(y, r), w


def _information_se(p: np.ndarray, S: np.ndarray, N: float, hn: np.ndarray, hs: np.ndarray, na: int, nb: int,
                    r: int) -> tuple[bool, np.ndarray]:
    """Standard errors ``sqrt(diag(R^-1))`` of the refinement's published estimate (``R``: the
    information of :func:`_newton` on the bin means, ``RefinedView.of``), through the Cholesky
    factor of the equilibrated ``R``: ``diag(R^-1)_i = sum_k (L^-1)_ki^2 / d_i^2``.  ``False``
    when ``R`` is not numerically positive definite (the caller inverts it as the reference does)."""
    ybar, cnt = _bin_points(hn, hs)
    R = _newton(p, S, N, _powers(ybar, r), cnt, na, nb, r)[1]
    P = p.size
    ok, L, d = _cholesky(R, 0.0)
    se = np.empty(P)
    if not ok:
        return False, se
    Li = np.zeros((P, P))  # L^-1, lower triangular
    for j in range(P):
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, P):
            acc = 0.0
            for m in range(j, i):
                acc += L[i, m] * Li[m, j]
            Li[i, j] = -acc / L[i, i]
    for i in range(P):
        acc = 0.0
        for kk in range(i, P):
            acc += Li[kk, i] * Li[kk, i]
        se[i] = math.sqrt(acc) / d[i]
    return True, se


def _fold(X: np.ndarray, Y: np.ndarray, wt: np.ndarray, decay: float, S: np.ndarray, Nw: float, hn: np.ndarray,
          hs: np.ndarray, origin: float, delta: float, na: int, nb: int,
          r: int) -> tuple[np.ndarray, float, bool, np.ndarray, np.ndarray]:
    """A block into the refinement's statistics (``LikelihoodRefiner.add_block``): the rows
    ``v_i`` of the Stage I rows ``X`` (22) and outputs ``Y``, ``S <- decay S + sum_i wt_i v_i v_i^T``
    (each entry summed over the rows in order), ``Nw <- decay Nw + sum wt`` and, when every
    output falls in the histogram's bins, its counts and sums (``OutputHistogram.add``, the
    same sums as ``numpy.bincount``'s).  Returns ``(S, Nw, in_range, counts, sums)``."""
    m = Y.size
    D = (na + 1) * (r + 1) + nb
    k0 = na + nb + 1
    V = np.empty((m, D))
    for i in range(m):
        for mm in range(na + 1):
            base = mm * (r + 1)
            V[i, base] = 1.0
            V[i, base + 1] = Y[i] if mm == 0 else -X[i, mm - 1]
            for j in range(2, r + 1):
                V[i, base + j] = -X[i, k0 + (j - 2) * (na + 1) + mm]
        for mm in range(nb):
            V[i, (na + 1) * (r + 1) + mm] = X[i, na + mm]
    acc = np.zeros((D, D))
    for i in range(m):
        for a in range(D):
            va = V[i, a] * wt[i]
            for b in range(D):
                acc[a, b] += va * V[i, b]
    S2 = np.empty((D, D))
    for a in range(D):
        for b in range(D):
            S2[a, b] = decay * S[a, b] + acc[a, b]
    wsum = 0.0
    for i in range(m):
        wsum += wt[i]
    N2 = decay * Nw + wsum
    inside, n2, s2 = _histogram_fold(Y, wt, m, decay, hn, hs, origin, delta)
    return S2, N2, inside, n2, s2


def _fold_sums(acc: np.ndarray, oxy: int, oyy: int, p: int, Y: np.ndarray, wt: np.ndarray, decay: float,
               S: np.ndarray, Nw: float, hn: np.ndarray, hs: np.ndarray, origin: float, delta: float, na: int, nb: int,
               r: int) -> tuple[np.ndarray, float, bool, np.ndarray, np.ndarray]:
    """:func:`_fold` from the block's weighted sums of its Stage I rows (``acc``: ``X^T X`` at 0,
    ``X^T Y`` at ``oxy``, ``Y^T Y`` at ``oyy``; ``online_wiener.online.rowkernels.sum_offsets``)
    instead of its rows: each entry of ``v_i`` is an entry of ``x_i`` (22) or ``y_i`` with a sign
    (``1 = -x_c`` at the constant's column ``c``), so ``sum_i w_i v_i v_i^T`` is a signed
    gather of those sums, O(D^2) instead of O(m D^2); without forgetting the same bits as
    :func:`_fold` (the same products summed over the rows in order), ``Nw`` gaining the sum of
    ``x_c^2 = 1``.  The histogram as :func:`_fold` makes it, from ``Y``."""
    D = (na + 1) * (r + 1) + nb
    k0 = na + nb + 1
    idx = np.empty(D, dtype=np.int64)  # the entry of [x, y] (p: y) and its sign
    neg = np.empty(D, dtype=np.bool_)
    for mm in range(na + 1):
        base = mm * (r + 1)
        idx[base] = na + nb
        neg[base] = True
        idx[base + 1] = p if mm == 0 else mm - 1
        neg[base + 1] = mm != 0
        for j in range(2, r + 1):
            idx[base + j] = k0 + (j - 2) * (na + 1) + mm
            neg[base + j] = True
    for mm in range(nb):
        idx[(na + 1) * (r + 1) + mm] = na + mm
        neg[(na + 1) * (r + 1) + mm] = False
    S2 = np.empty((D, D))
    for a in range(D):
        ia = idx[a]
        for b in range(D):
            ib = idx[b]
            if ia < p and ib < p:
                v = acc[ia * p + ib]
            elif ia < p:
                v = acc[oxy + ia]
            elif ib < p:
                v = acc[oxy + ib]
            else:
                v = acc[oyy]
            if neg[a] != neg[b]:
                v = -v
            S2[a, b] = decay * S[a, b] + v
    c = na + nb
    N2 = decay * Nw + acc[c * p + c]
    inside, n2, s2 = _histogram_fold(Y, wt, Y.size, decay, hn, hs, origin, delta)
    return S2, N2, inside, n2, s2


def _histogram_fold(Y: np.ndarray, wt: np.ndarray, m: int, decay: float, hn: np.ndarray, hs: np.ndarray,
                    origin: float, delta: float) -> tuple[bool, np.ndarray, np.ndarray]:
    """The outputs ``Y[:m]`` (weights ``wt``) into the histogram's counts ``hn`` and sums ``hs``
    decayed by ``decay`` (``OutputHistogram.add``: the same sums as ``numpy.bincount``'s), when
    every one falls in its bins: ``(True, counts, sums)``, new arrays; else ``(False, hn, hs)``."""
    B = hn.size
    idx = np.empty(m, dtype=np.int64)
    lo, hi = B, -1
    for i in range(m):
        t = np.floor((Y[i] - origin) / delta) if delta > 0.0 else -1.0
        if not (t >= 0.0 and t < B):
            return False, hn, hs
        idx[i] = int(t)
        lo = min(lo, idx[i])
        hi = max(hi, idx[i])
    span = hi - lo + 1
    cn = np.zeros(span)  # the block's sums per bin over the bins it touches (elsewhere zero)
    cs = np.zeros(span)
    for i in range(m):
        cn[idx[i] - lo] += wt[i]
        cs[idx[i] - lo] += wt[i] * Y[i]
    n2 = np.empty(B)
    s2 = np.empty(B)
    for b in range(B):
        n2[b] = decay * hn[b]
        s2[b] = decay * hs[b]
    for b in range(span):
        n2[lo + b] = n2[lo + b] + cn[b]
        s2[lo + b] = s2[lo + b] + cs[b]
    return True, n2, s2


class Refinement(NamedTuple):
    """The compiled kernels of the refinement (:func:`compiled`)."""

    loglik: Callable[..., float]
    newton: Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]]
    valid_loglik: Callable[..., float]
    halvings: Callable[..., tuple[bool, np.ndarray, float, np.ndarray, bool]]
    direction: Callable[..., tuple[int, np.ndarray, float, bool]]
    points: Callable[..., tuple[np.ndarray, np.ndarray]]
    information_se: Callable[..., tuple[bool, np.ndarray]]
    fold: Callable[..., tuple[np.ndarray, float, bool, np.ndarray, np.ndarray]]
    fold_sums: Callable[..., tuple[np.ndarray, float, bool, np.ndarray, np.ndarray]]
    bisect_identity: Callable[..., tuple[float, float]]


def compile_functions(fns: tuple[Callable[..., Any], ...], inline: frozenset[str] = frozenset()) -> dict[str, Any]:
    """The functions ``fns`` compiled by numba (``nopython``, ``fastmath=False``, cached on disk),
    by name; each calls the compiled versions of the others (their globals are rebound), so a
    kernel's helpers come first.  The helpers named in ``inline`` are inlined where they are
    called (numba's ``inline="always"``): a call of a compiled function counts a reference, an
    atomic operation, for every array it takes or returns, about 15 ns each, which inlining
    saves (the same arithmetic).  Raises ``ImportError`` without numba.

    The one place the project's kernels are compiled: this module's refinement kernels and
    those of the per-sample path (:mod:`online_wiener.online.rowkernels`).
    """
    import numba  # noqa: PLC0415 - optional; 0.3-0.7 s of imports only the compiled paths need

    # the GIL is kept: a daemon thread released in a compiled frame at interpreter exit would be
    # unwound through it (pthread_exit) and abort the process
    def jit(fn: Callable[..., Any], name: str) -> Any:
        return numba.njit(cache=True, fastmath=False, inline="always" if name in inline else "never")(fn)

    glb: dict[str, Any] = {"np": np, "math": math}

    def compile_(fn: Callable[..., Any]) -> Any:
        # a compiled function calls the compiled helpers: rebind them in its globals
        clone = types.FunctionType(fn.__code__, {**fn.__globals__, **glb}, fn.__name__, fn.__defaults__, fn.__closure__)
        clone.__module__, clone.__qualname__ = fn.__module__, fn.__qualname__
        return jit(clone, fn.__name__)

    for fn in fns:
        glb[fn.__name__] = compile_(fn)
    return {fn.__name__: glb[fn.__name__] for fn in fns}


def direct(fn: Any, *example: Any) -> Callable[..., Any]:
    """The compiled entry point of the numba function ``fn`` for the types of the arguments
    ``example`` (compiled, or read from the cache, if not yet): a call of it unboxes its
    arguments as those types without the dispatcher's resolution of their types, about 0.1 us of
    a call with nine arguments.  Only for a call site that always passes arguments of exactly
    these types (arrays of the same dtype, dimensions and layout: the entry point does not check
    them).

    Examples
    --------
    >>> import numba
    >>> add = numba.njit(lambda x, a: x + a[0])
    >>> direct(add, 1.0, np.zeros(1))(2.0, np.ones(1))
    3.0
    """
    import numba  # noqa: PLC0415 - only the compiled paths call this

    return fn.compile(tuple(numba.typeof(a) for a in example))


def once_per_process(run: Callable[[], None]) -> Callable[[], None]:
    """``run`` (a warm-up of compiled kernels) on the first call in a process, never again once
    it returned; a call made while it runs (its simulated run makes the objects that call it)
    returns at once."""
    state = {"done": False, "running": False}

    @functools.wraps(run)
    def call() -> None:
        if state["done"] or state["running"]:
            return
        state["running"] = True
        try:
            run()
            state["done"] = True
        finally:
            state["running"] = False

    return call


@functools.lru_cache(maxsize=1)
def compiled() -> Refinement:
    """The numba-compiled kernels of the refinement (compiled on the first call, or read from
    the on-disk cache).  Raises ``ImportError`` without numba."""
    k = compile_functions((_w, _gprime, _dot2, _stable, _quadratic, _jg, _gprime_of, _gprime_at, _log_jacobian, _loglik,
                           _valid_loglik, _kappa_n, _row_sums, _cross_sums, _kappa_sums, _newton, _cut, _halvings,
                           _cholesky, _cholesky_solve, _psd_solve, _direction, _bin_points, _powers, _points, _information_se,
                           _histogram_fold, _fold, _fold_sums, _monotone, _valid,
                           _bisect_identity))
    return Refinement(k["_loglik"], k["_newton"], k["_valid_loglik"], k["_halvings"], k["_direction"],
                      k["_points"], k["_information_se"], k["_fold"], k["_fold_sums"],
                      k["_bisect_identity"])
