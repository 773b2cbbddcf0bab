"""Compiled kernels of the online refinement's Newton step, and which kernel is in use.

The refinement (:mod:`online_wiener.online.refiner`) evaluates, several times per sample
after a block, the profile log-likelihood on the sufficient statistics and its gradient,
scoring metric and exact negative Hessian (:func:`online_wiener.likelihood.stats_loglik`,
:func:`online_wiener.likelihood.stats_newton`, the reference).  On the small matrices
involved (``D = (na+1)(r+1) + nb`` = 20, 17 parameters, about a thousand histogram points)
numpy's per-call overhead is most of their cost; :func:`compiled` gives the
same formulas as fixed-order loops compiled by numba (``nopython``, ``fastmath=False``:
no reassociation, no FMA contraction, no BLAS), cached on disk (``cache=True``) so a process
compiles them once per machine.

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
from typing import Any, Callable

import numpy as np

__all__ = ["name", "compiled", "compile_functions", "ENV"]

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


def _loglik(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray, na: int, nb: int,
            r: int) -> float:
    """:func:`~online_wiener.likelihood.stats_loglik`; NaN where the reference gives ``None``."""
    D = (na + 1) * (r + 1) + nb
    wv, gam, c = np.empty(D), np.empty(r + 1), np.empty(na + 1)
    _w(p, na, nb, r, wv, gam, c)
    Sw = np.empty(D)
    for a in range(D):
        Sw[a] = _dot2(S[a], wv)
    Q = _dot2(wv, Sw)
    dg = _gprime(gam, Yp, r)
    if not Q > 0.0:
        return math.nan
    lj = 0.0
    for i in range(dg.size):
        if not dg[i] > 0.0:
            return math.nan
        lj += n[i] * math.log(dg[i])
    return -0.5 * N * math.log(Q / N) + lj


def _newton(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray, na: int, nb: int,
            r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`~online_wiener.likelihood.stats_newton`: ``(grad, H, Hn)``."""
    D = (na + 1) * (r + 1) + nb
    P = na + nb + r
    k = na + nb + 1
    wv, gam, c = np.empty(D), np.empty(r + 1), np.empty(na + 1)
    _w(p, na, nb, r, wv, gam, c)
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
    Sw = np.empty(D)
    for a in range(D):
        Sw[a] = _dot2(S[a], wv)
    Q = _dot2(wv, Sw)
    dg = _gprime(gam, Yp, r)
    npts = dg.size
    kappa = np.empty((npts, r - 1))
    for i in range(npts):
        for jj in range(r - 1):
            kappa[i, jj] = Yp[i, jj + 1] * ((jj + 2) / dg[i])
    s = N / Q
    gq = np.empty(P)
    for col in range(P):
        acc = 0.0
        for a in range(D):
            acc += J[a, col] * Sw[a]
        gq[col] = -s * acc
    grad = gq.copy()
    for jj in range(r - 1):
        acc = 0.0
        for i in range(npts):
            acc += kappa[i, jj] * n[i]
        grad[k + jj] += acc
    SJ = np.empty((D, P))
    for a in range(D):
        for col in range(P):
            acc = 0.0
            for b in range(D):
                acc += S[a, b] * J[b, col]
            SJ[a, col] = acc
    H = np.empty((P, P))
    for c1 in range(P):
        for c2 in range(P):
            acc = 0.0
            for a in range(D):
                acc += J[a, c1] * SJ[a, c2]
            H[c1, c2] = s * acc
    for j1 in range(r - 1):
        for j2 in range(r - 1):
            acc = 0.0
            for i in range(npts):
                acc += (kappa[i, j1] * n[i]) * kappa[i, j2]
            H[k + j1, k + j2] += acc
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


def _line_search(phi: np.ndarray, step: np.ndarray, base: float, trust: bool, to_boundary: float,
                 S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray, na: int, nb: int,
                 r: int) -> tuple[np.ndarray, float]:
    """The end of the refinement's Newton step (``LikelihoodRefiner.newton``): the step cut to
    ``to_boundary`` of the way to ``g' = 0`` at a point, then halved (at most 30 times) until
    it is valid and, unless ``trust``, does not lower the likelihood ``base``.  Returns the
    accepted point and its log-likelihood, or NaN as the likelihood when none was accepted."""
    k = na + nb + 1
    t_max = math.inf
    for i in range(Yp.shape[0]):
        gp = 0.0
        dgp = 0.0
        for jj in range(r - 1):
            gp += Yp[i, jj + 1] * ((jj + 2) * phi[k + jj])
            dgp += Yp[i, jj + 1] * ((jj + 2) * step[k + jj])
        gp += 1.0
        if dgp < 0.0:
            t = gp / -dgp
            if t < t_max:
                t_max = t
    step = step.copy()
    if t_max < 1.0 / to_boundary:
        f = to_boundary * t_max
        for j in range(step.size):
            step[j] = f * step[j]
        trust = False
    cand = np.empty(phi.size)
    for _ in range(30):
        for j in range(phi.size):
            cand[j] = phi[j] + step[j]
        ll = _valid_loglik(cand, S, N, Yp, n, na, nb, r)
        if not math.isnan(ll) and (trust or ll >= base):
            return cand, ll
        for j in range(step.size):
            step[j] = 0.5 * step[j]
        trust = False
    return cand, math.nan


def compile_functions(fns: tuple[Callable[..., Any], ...]) -> dict[str, Any]:
    """The functions ``fns`` compiled by numba (``nopython``, ``fastmath=False``, cached on disk),
    by name; each calls the compiled versions of the others (their globals are rebound), so a
    kernel's helpers come first.  Raises ``ImportError`` without numba.

    The one place the project's kernels are compiled: this module's refinement kernels and
    those of the per-sample path (:mod:`online_wiener.online.rowkernels`).
    """
    import numba  # noqa: PLC0415 - optional; 0.3-0.7 s of imports only the compiled paths need

    # the GIL is kept: a daemon thread released in a compiled frame at interpreter exit would be
    # unwound through it (pthread_exit) and abort the process
    jit = numba.njit(cache=True, fastmath=False)
    glb: dict[str, Any] = {"np": np, "math": math}

    def compile_(fn: Callable[..., Any]) -> Any:
        # a compiled function calls the compiled helpers: rebind them in its globals
        clone = types.FunctionType(fn.__code__, {**fn.__globals__, **glb}, fn.__name__, fn.__defaults__, fn.__closure__)
        clone.__module__, clone.__qualname__ = fn.__module__, fn.__qualname__
        return jit(clone)

    for fn in fns:
        glb[fn.__name__] = compile_(fn)
    return {fn.__name__: glb[fn.__name__] for fn in fns}


@functools.lru_cache(maxsize=1)
def compiled() -> tuple[Callable[..., float], Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]],
                        Callable[..., tuple[np.ndarray, float]]]:
    """The numba-compiled ``(loglik, newton, line_search)`` (compiled on the first call, or
    read from the on-disk cache).  Raises ``ImportError`` without numba."""
    k = compile_functions((_w, _gprime, _dot2, _stable, _loglik, _valid_loglik, _newton, _line_search))
    return k["_loglik"], k["_newton"], k["_line_search"]
