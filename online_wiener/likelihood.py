"""Exact likelihood of the polynomial Wiener model and the batch ML estimator.

The disturbance enters *before* the invertible nonlinearity (25)/(52),

.. math::

    A(q^{-1})\\, g(y_i) = B(q^{-1})\\, u_i + \\epsilon_i, \\qquad
    \\epsilon_i \\sim N(0, \\sigma^2) \\text{ white},

so the density of ``y_i`` given the past follows from the change of variables
``epsilon_i -> y_i`` (``docs/paper-notes.md``, "The likelihood")::

    log p(y_i | past) = -e_i^2 / (2 sigma^2) - log sigma - log(2 pi) / 2 + log g'(y_i),
    e_i = A(q) g(y_i) - B(q) u_i                  (the equation error, i >= n0 = max(na, nb)).

Least squares (24) maximises the first term only; dropping ``log g'(y_i)`` is
exactly what makes it biased.

Parameters
----------
The free parameters, in this order, are::

    p = (a_1..a_na, b_1..b_nb, gamma_0, gamma_2..gamma_r)          (gamma_1 = 1, (A4))

(:func:`parameter_names`).  ``e`` is affine in ``(b, gamma)`` for fixed ``a`` and
bilinear overall, with

* ``de_i/da_m = g(y_{i-m})``, ``de_i/db_m = -u_{i-m}``,
* ``de_i/dgamma_j = y_i^j + sum_m a_m y_{i-m}^j`` (``j = 0``: ``1 + sum a``),
* ``d log g'(y_i)/dgamma_j = j y_i^{j-1} / g'(y_i)`` (``j >= 2``; 0 for ``gamma_0``).

The noise variance is profiled out: ``sigma^2 = mean(e^2)`` and the profile
log-likelihood is ``-n/2 (log(2 pi sigma^2) + 1) + sum_i log g'(y_i)`` over the
``n = N - n0`` samples with a complete past.

Information
-----------
Everything here (the scoring steps of :func:`ml`, its standard errors and the
Cramér-Rao bound of :func:`online_wiener.bounds.crb`) uses one matrix,
:func:`information`: the observed information with its term of zero
conditional mean dropped,

.. math::

    I_{pp} = \\frac{1}{\\sigma^2} \\sum_i \\psi_i \\psi_i^T + \\sum_i h_i h_i^T,
    \\qquad \\psi_i = \\partial e_i / \\partial p,\\; h_i = \\partial \\log g'(y_i) / \\partial p.

The exact negative Hessian of ``sum log p(y_i | past)`` is this plus
``sum_i e_i C_i / sigma^2`` with ``C_i = d^2 e_i / dp^2``; ``C_i`` (the ``a``-``gamma``
cross terms ``y_{i-m}^j``) depends on the past only, so at the true parameters
that sum has zero conditional mean and adds nothing but noise.  ``I_pp`` is
positive semi-definite everywhere (a valid Gauss-Newton/scoring metric far from
the optimum) and, at the truth, its mean is the expected information.  It was
preferred to the outer product of the scores, which involves ``e_i^2`` and so
fourth moments (noisier), and to the plain expected information, which does not
exist for the paper's system: its ``g'(y) = (y - 1)^4`` vanishes at ``y = 1``,
``h_i ~ |v_i|^{-4/5}`` there, and ``E[h h^T]`` diverges.  The model is not
regular in the direction that moves ``g'(1)``; the information, and so the
bound, is then the one the observed sample carries and depends on how close the
samples came to ``y = 1`` (dominated by a few samples).  On the paper's data
(N = 1e5, seed 0, sigma 0.01 / 0.025 / 0.05) the outer-product, full observed
and this information give CRBs of the MSE index (53) equal within 1 %
(3.7e-7, 1.64e-6, 7.6e-6).

The noise level is a nuisance parameter: with ``E[e_i psi_i] = sigma^2 E[h_i]``
(the score has zero mean) the ``(p, sigma)`` information has
``I_{p sigma} = -2/sigma sum h_i`` and ``I_{sigma sigma} = 2 n / sigma^2``, and the
information on ``p`` with ``sigma`` unknown is the Schur complement
``I_pp - (2/n) (sum h_i)(sum h_i)^T``, the curvature of the profile likelihood.

Monotonicity
------------
The change of variables is valid only if ``g`` is a bijection of the output
range, so :func:`ml` keeps ``g`` increasing on the whole data interval
``[min y, max y]``, not just on the samples.  The difference matters for the
paper's system: ``f`` has an infinite slope at ``v = 0``, so the outputs avoid a
neighbourhood of ``y = 1`` (where ``g' = (y - 1)^4`` vanishes) and the samples
leave a gap there.  Checked on the samples only, the maximiser bends ``g``
below zero slope inside the gap (14 of 16 data sets at N = 1e5,
sigma = 0.01), which is not an invertible model and costs accuracy (mean MSE
index 1.2 to 2.9 times the Cramér-Rao bound, depending on sigma and seeds).
With the constraint on the interval the estimate touches ``g' = 0`` in the
gap in most data sets, like the truth, and its mean index falls *below* the
bound, which ignores the constraint (``benchmarks/efficiency.py``, 20 data sets
at N = 1e5: 0.5, 0.7 and 0.8 times the bound at sigma 0.01, 0.025, 0.05).

Examples
--------
>>> from online_wiener.systems import paper_system, generate
>>> d = generate(paper_system(), 3000, 0.02, seed=1)
>>> res = ml(d.u, d.y, 2, 2, 5)
>>> res.method, res.extra["converged"]
('ml', True)
>>> bool(abs(res.model.gamma - paper_system().gamma).max() < 0.1)
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.polynomial import polynomial as P

from . import regressors as R
from .delay import accepts_delay, shift
from .errors import DataError, EstimationError, ModelError, OnlineWienerError
from .instrumental import (
    DEFAULT_STAGE2_INSTRUMENTS,
    BatchResult,
    _check_data,
    as_series,
    ls,
    two_stage_iv,
)
from .linalg import covariance as _covariance
from .linalg import equilibrate as _equilibrate
from .linalg import solve_psd as _solve_psd
from .model import WienerModel, is_stable
from .parametrisation import gamma_of, pack, parameter_names, unpack, w_jacobian, w_of

__all__ = [
    "parameter_names",
    "pack",
    "unpack",
    "loglik",
    "gradient",
    "scores",
    "information",
    "point_powers",
    "stats_loglik",
    "stats_scoring",
    "stats_newton",
    "stats_information",
    "ScoringRun",
    "ml",
]

_EPS = float(np.finfo(float).eps)
#: Relative size of an equation error treated as rounding (noise-free data).
ROUNDING = 1e3 * _EPS
#: Fraction-to-the-boundary rule: a step never goes more than this fraction of the
#: way to the nearest sample where ``g'`` would vanish (so ``g'`` on any sample
#: shrinks by at most a factor ``1 / (1 - _TO_BOUNDARY)`` per iteration).
_TO_BOUNDARY = 0.9
#: Most changes of the active face of the monotonicity constraint in one fit.
_MAX_FACE_CHANGES = 50


def _poly_min(c: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """Exact minimum on ``[lo, hi]`` of the polynomial ``c`` (lowest power first) and where.

    The minimum is at an end point or at a real root of ``c'``; the real parts of
    all roots are tried (a superset), so a root found slightly complex by
    rounding is not missed.
    """
    cand = [lo, hi]
    if c.size >= 3:
        d = P.polyder(c)
        if np.all(np.isfinite(d)) and np.any(d[1:] != 0):
            z = P.polyroots(d).real
            cand.extend(z[(z > lo) & (z < hi)].tolist())
    x = np.asarray(cand)
    with np.errstate(over="ignore", invalid="ignore"):
        v = P.polyval(x, c)
    if not np.all(np.isfinite(v)):
        return -math.inf, lo
    k = int(np.argmin(v))
    return float(v[k]), float(x[k])


class _Manifold:
    """Coordinates on the face of the monotonicity constraint with touching points ``s_1..s_k``.

    With ``k`` touching points ``g'(y) = prod_i (y - s_i)^2 q(y) + margin`` and
    the feasible set is ``q > 0`` on the data interval: ``g'`` reaches its
    minimum ``margin`` exactly at the ``s_i``.  The normalisation
    ``g'(0) = gamma_1 = 1`` fixes ``q(0) = (1 - margin) / prod s_i^2``, so the
    coordinates are ``phi = (a, b, gamma_0, s_1..s_k, q_1..q_m)``,
    ``m = r - 1 - 2k``: ``k`` fewer than ``p`` (needs ``r - 1 >= 2k``).  ``k = 0``
    is the interior, with ``phi = p`` and ``q = g' - margin``.
    """

    def __init__(self, r: int, kg: int, margin: float, k: int) -> None:
        self.r, self.kg, self.margin, self.k = r, kg, margin, k
        self.jj = np.arange(2, r + 1, dtype=float)

    @staticmethod
    def _square_roots(ss: np.ndarray) -> np.ndarray:
        base = np.array([1.0])
        for si in ss:
            base = np.convolve(base, [si * si, -2.0 * si, 1.0])
        return base

    def split(self, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        kg, k = self.kg, self.k
        return phi[kg : kg + k], phi[kg + k :]

    def q(self, phi: np.ndarray) -> np.ndarray:
        """Coefficients of ``q`` (lowest power first)."""
        if self.k == 0:
            c = self.jpow_gamma(phi)
            c[0] -= self.margin
            return c
        ss, qf = self.split(phi)
        return np.concatenate(([(1.0 - self.margin) / float(np.prod(ss * ss))], qf))

    def jpow_gamma(self, p: np.ndarray) -> np.ndarray:
        return np.concatenate(([1.0], p[self.kg :] * self.jj))

    def feasible(self, phi: np.ndarray, lo: float, hi: float) -> tuple[bool, float, float]:
        """``q > 0`` on ``[lo, hi]`` and every ``s_i`` inside; also ``min q`` and where."""
        ss, _ = self.split(phi)
        if self.k and not np.all((ss > lo) & (ss < hi)):
            return False, -math.inf, lo
        qmin, where = _poly_min(self.q(phi), lo, hi)
        return qmin > 0, qmin, where

    def to_p(self, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``p`` and the Jacobian ``dp / dphi``."""
        kg, k = self.kg, self.k
        if k == 0:
            return phi.copy(), np.eye(phi.size)
        ss, _ = self.split(phi)
        q = self.q(phi)
        base = self._square_roots(ss)
        c = np.convolve(base, q)  # g' - margin, length r
        p = np.concatenate((phi[:kg], c[1:] / self.jj))
        T = np.zeros((kg + self.r - 1, phi.size))
        T[:kg, :kg] = np.eye(kg)
        for i in range(k):
            others = self._square_roots(np.delete(ss, i))
            dbase = np.convolve(others, [2.0 * ss[i], -2.0])
            dq = np.zeros(q.size)
            dq[0] = -2.0 * q[0] / ss[i]
            dc = np.convolve(base, dq)
            dc[: dbase.size + q.size - 1] += np.convolve(dbase, q)
            T[kg:, kg + i] = dc[1:] / self.jj
        for j in range(1, q.size):
            e = np.zeros(q.size)
            e[j] = 1.0
            T[kg:, kg + k + j - 1] = np.convolve(base, e)[1:] / self.jj
        return p, T

    def curvature(self, phi: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """``sum_k grad_k d^2 p_k / dphi^2``: the bending of the face (central differences of the Jacobian).

        At a constrained optimum ``grad`` does not vanish (it is balanced by the
        constraint), so this term belongs to the Newton matrix on the face.
        """
        C = np.zeros((phi.size, phi.size))
        if self.k == 0:
            return C
        for j in range(self.kg, phi.size):  # p is linear in a, b, gamma_0
            h = 1e-5 * max(1.0, abs(float(phi[j])))
            e = np.zeros(phi.size)
            e[j] = h
            Tp = self.to_p(phi + e)[1]
            Tm = self.to_p(phi - e)[1]
            C[:, j] = (grad @ (Tp - Tm)) / (2.0 * h)
        return 0.5 * (C + C.T)

    def from_p(self, p: np.ndarray, ss: np.ndarray) -> np.ndarray:
        """``phi`` of a ``p`` whose ``g'`` touches ``margin`` at ``ss`` (division, remainder dropped)."""
        if self.k == 0:
            return p.copy()
        c = self.jpow_gamma(p)
        c[0] -= self.margin
        quo, _ = P.polydiv(c, self._square_roots(ss))
        qf = np.zeros(self.r - 1 - 2 * self.k)
        qf[: max(quo.size - 1, 0)] = quo[1 : 1 + qf.size]
        return np.concatenate((p[: self.kg], ss, qf))


class _Problem:
    """Data-dependent constants of the likelihood for fixed orders (built once per fit).

    Signals are stored one per row (``T`` suffix: parameter x sample), so every
    product below runs over contiguous memory.
    """

    def __init__(self, u: np.ndarray, y: np.ndarray, na: int, nb: int, r: int) -> None:
        self.na, self.nb, self.r = na, nb, r
        self.N = y.size
        self.n0 = n0 = R.start_index(na, nb)
        self.n = n = self.N - n0
        self.P = na + nb + r
        self.kg = na + nb + 1  # index of gamma_2 in p
        YpT = np.empty((r + 1, self.N))
        YpT[0] = 1.0
        YpT[1:] = R.powers(y, r).T
        self.YpT = YpT
        # rows of the free gammas (j = 0, 2..r)
        self.YpfT = np.ascontiguousarray(np.delete(YpT, 1, axis=0))
        self.jpow = np.arange(1, r + 1, dtype=float)
        jj = np.arange(2, r + 1, dtype=float)[:, None]
        # y^(j-1), j = 1..r, on the samples whose density enters the likelihood
        self.YdT = np.ascontiguousarray(YpT[:r, n0:])
        # j y^(j-1), j = 2..r: numerators of h
        self.DhT = np.ascontiguousarray(YpT[1:r, n0:] * jj)
        self.UlagT = np.stack([u[n0 - m : n0 - m + n] for m in range(1, nb + 1)])
        self.u_rms = float(np.sqrt(np.mean(u * u)))
        # the data interval on which g must be increasing
        self.lo, self.hi = float(np.min(y)), float(np.max(y))

    def split(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        na, nb = self.na, self.nb
        return p[:na], p[na : na + nb], gamma_of(p, na, nb)

    def gprime_coef(self, p: np.ndarray) -> np.ndarray:
        """Coefficients of ``g'`` (lowest power first)."""
        return self.jpow * self.split(p)[2][1:]

    def interval_min(self, p: np.ndarray) -> tuple[float, float]:
        """Exact ``min g'`` on ``[lo, hi]`` and where it is attained."""
        return _poly_min(self.gprime_coef(p), self.lo, self.hi)

    def evaluate(self, p: np.ndarray, sigma: float | None = None) -> "_Eval":
        """Equation error, ``g'(y_i)`` (``i >= n0``) and the (profile) log-likelihood."""
        a, b, gamma = self.split(p)
        n0, n = self.n0, self.n
        dcoef = self.jpow * gamma[1:]
        with np.errstate(over="ignore", invalid="ignore"):
            G = gamma @ self.YpT
            gp = dcoef @ self.YdT
            e = G[n0:] - b @ self.UlagT
            for m in range(1, self.na + 1):
                e += a[m - 1] * G[n0 - m : n0 - m + n]
            gp_min = float(np.min(gp))
            S = float(e @ e)
            scale = math.sqrt(float(G @ G) / G.size) * (1.0 + float(np.sum(np.abs(a)))) \
                + self.u_rms * float(np.sum(np.abs(b)))
        floor = (ROUNDING * scale) ** 2
        feasible = bool(math.isfinite(S) and math.isfinite(gp_min) and gp_min > 0.0)
        s2 = max(S / n, floor) if sigma is None else float(sigma) ** 2
        L = -math.inf
        if feasible and s2 > 0:
            logdet = float(np.sum(np.log(gp)))
            if sigma is None:
                L = -0.5 * n * (math.log(2.0 * math.pi * s2) + 1.0) + logdet
            else:
                L = -0.5 * S / s2 - n * (math.log(float(sigma)) + 0.5 * math.log(2.0 * math.pi)) + logdet
        return _Eval(p=p, G=G, e=e, gp=gp, S=S, s2=s2, L=L, gp_min=gp_min, feasible=feasible,
                     at_floor=bool(S / n <= floor), scale=scale)

    def max_feasible_step(self, ev: "_Eval", delta: np.ndarray) -> float:
        """Largest ``t`` keeping ``g'(y_i) > 0`` (``i >= n0``) along ``p + t delta`` (a ratio test: ``g'`` is linear in ``gamma``)."""
        dcoef = self.jpow * np.concatenate(([0.0], delta[self.kg :]))  # d gamma_1 = 0
        rate = float(np.min((dcoef @ self.YdT) / ev.gp))
        return -1.0 / rate if rate < 0 else math.inf

    def derivatives(self, ev: "_Eval") -> tuple[np.ndarray, np.ndarray]:
        """``J^T`` (``de/dp``, P x n) and ``H^T`` (``d log g'(y_i)/dp`` for gamma_2..r, (r-1) x n)."""
        a = ev.p[: self.na]
        na, nb, n0, n = self.na, self.nb, self.n0, self.n
        JT = np.empty((self.P, n))
        for m in range(1, na + 1):
            JT[m - 1] = ev.G[n0 - m : n0 - m + n]
        np.negative(self.UlagT, out=JT[na : na + nb])
        Jg = JT[na + nb :]
        Jg[...] = self.YpfT[:, n0:]
        for m in range(1, na + 1):
            Jg += a[m - 1] * self.YpfT[:, n0 - m : n0 - m + n]
        return JT, self.DhT / ev.gp

    def gradient(self, ev: "_Eval", d: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Gradient of the log-likelihood (profile one when ``sigma`` was not given)."""
        JT, HT = d
        g = -(JT @ ev.e) / ev.s2
        g[self.kg :] += HT.sum(axis=1)
        return g

    def info(self, ev: "_Eval", d: tuple[np.ndarray, np.ndarray], nuisance: bool,
             jtj: np.ndarray | None = None) -> np.ndarray:
        """:func:`information` from precomputed derivatives (and ``J^T J`` if at hand)."""
        JT, HT = d
        M = (JT @ JT.T if jtj is None else jtj) / ev.s2
        k = self.kg
        M[k:, k:] += HT @ HT.T
        if nuisance:
            hs = HT.sum(axis=1)
            M[k:, k:] -= (2.0 / self.n) * np.outer(hs, hs)
        return M


@dataclass
class _Eval:
    p: np.ndarray
    G: np.ndarray
    e: np.ndarray
    gp: np.ndarray
    S: float
    s2: float
    L: float
    gp_min: float
    feasible: bool
    at_floor: bool
    scale: float  # size of the terms of e (for rounding estimates)


def _problem(model: WienerModel, u: Any, y: Any) -> tuple[_Problem, np.ndarray]:
    """The likelihood of ``model`` on ``(u, y)``: of the paper's ``nk = 1`` model on the data shifted by its delay."""
    na, nb, r = model.orders
    u, y = shift(*as_series(u, y), model.delay)
    if u.size < R.start_index(na, nb) + na + nb + r + 1:
        raise DataError(f"orders ({na}, {nb}, {r}) need at least {R.start_index(na, nb) + na + nb + r + 1} "
                        f"samples, got {u.size}")
    return _Problem(u, y, na, nb, r), pack(model)


def _check_sigma(sigma: float | None) -> float | None:
    if sigma is None:
        return None
    sigma = float(sigma)
    if not (math.isfinite(sigma) and sigma > 0):
        raise DataError(f"sigma must be a finite number > 0, got {sigma!r}")
    return sigma


def _require_monotone(ev: _Eval) -> None:
    if not ev.feasible:
        raise ModelError(f"g is not increasing on the data (min g'(y_i) = {ev.gp_min:.3g}); "
                         "the likelihood is not defined")


# ------------------------------------------------------------- public API
def loglik(model: WienerModel, u: Any, y: Any, sigma: float | None = None) -> float:
    """Exact conditional log-likelihood ``sum_{i >= n0} log p(y_i | past)``.

    Parameters
    ----------
    model : WienerModel
        Model whose ``g`` must be increasing on every sample (``g'(y_i) > 0``).
    u, y : array_like
        Input and output samples.
    sigma : float, optional
        Noise standard deviation.  When omitted it is profiled out
        (``sigma^2 = mean(e^2)``), which is the function :func:`ml` maximises.

    Raises
    ------
    ModelError
        ``g'(y_i) <= 0`` on some sample: the change of variables is not valid.

    Examples
    --------
    >>> from online_wiener.systems import paper_system, generate
    >>> d = generate(paper_system(), 2000, 0.02, seed=0)
    >>> bool(loglik(paper_system(), d.u, d.y) > loglik(paper_system(), d.u, d.y + 0.01))
    True
    """
    sigma = _check_sigma(sigma)
    prob, p = _problem(model, u, y)
    ev = prob.evaluate(p, sigma)
    _require_monotone(ev)
    return ev.L


def gradient(model: WienerModel, u: Any, y: Any, sigma: float | None = None) -> np.ndarray:
    """Analytic gradient of :func:`loglik` with respect to ``p`` (:func:`parameter_names`).

    Examples
    --------
    >>> from online_wiener.systems import paper_system, generate
    >>> d = generate(paper_system(), 2000, 0.02, seed=0)
    >>> gradient(paper_system(), d.u, d.y).shape
    (9,)
    """
    sigma = _check_sigma(sigma)
    prob, p = _problem(model, u, y)
    ev = prob.evaluate(p, sigma)
    _require_monotone(ev)
    return prob.gradient(ev, prob.derivatives(ev))


def scores(model: WienerModel, u: Any, y: Any, sigma: float, *, with_sigma: bool = False) -> np.ndarray:
    """Per-sample scores ``d log p(y_i | past) / dp`` for ``i >= n0``.

    Row ``k`` belongs to sample ``i = n0 + k`` (of the data shifted by the model's
    delay, :mod:`online_wiener.delay`; the data themselves for the paper's delay 1):
    ``s_i = -e_i psi_i / sigma^2 + h_i``.  With ``with_sigma`` a last column
    ``d/dsigma = e_i^2 / sigma^3 - 1 / sigma`` is appended.  The rows sum to
    :func:`gradient` with the same ``sigma``.

    Examples
    --------
    >>> from online_wiener.systems import paper_system, generate
    >>> d = generate(paper_system(), 2000, 0.02, seed=0)
    >>> s = scores(paper_system(), d.u, d.y, 0.02)
    >>> s.shape, bool(np.allclose(s.sum(axis=0), gradient(paper_system(), d.u, d.y, 0.02)))
    ((1998, 9), True)
    """
    sig = _check_sigma(sigma)
    assert sig is not None
    prob, p = _problem(model, u, y)
    ev = prob.evaluate(p, sig)
    _require_monotone(ev)
    JT, HT = prob.derivatives(ev)
    s = -(JT * ev.e).T / ev.s2
    s[:, prob.kg :] += HT.T
    if with_sigma:
        s = np.column_stack((s, ev.e**2 / sig**3 - 1.0 / sig))
    return s


def information(model: WienerModel, u: Any, y: Any, sigma: float, *, sigma_known: bool = False) -> np.ndarray:
    """Fisher information on ``p`` carried by the data (see the module notes).

    ``I = sum psi_i psi_i^T / sigma^2 + sum h_i h_i^T``, minus
    ``(2/n) (sum h_i)(sum h_i)^T`` unless ``sigma_known`` (``sigma`` is then a
    nuisance parameter, as in :func:`ml`).

    Examples
    --------
    >>> from online_wiener.systems import paper_system, generate
    >>> d = generate(paper_system(), 2000, 0.02, seed=0)
    >>> I = information(paper_system(), d.u, d.y, 0.02)
    >>> I.shape, bool(np.all(np.linalg.eigvalsh(I) > 0))
    ((9, 9), True)
    """
    sig = _check_sigma(sigma)
    prob, p = _problem(model, u, y)
    ev = prob.evaluate(p, sig)
    _require_monotone(ev)
    return prob.info(ev, prob.derivatives(ev), nuisance=not sigma_known)


# ------------------------------------------------- sufficient statistics
# The same likelihood on fixed-size statistics, for the online refinement
# (:mod:`online_wiener.online.refiner`): ``sum e_i^2 = w(p)^T S w(p)`` with
# ``S = sum v_i v_i^T`` (:mod:`online_wiener.parametrisation`) is exact for every ``p``;
# ``sum log g'(y_i)`` is a weighted sum over points ``ybar`` with weights ``n`` (the
# bins of an output histogram), given by their powers ``Yp = [ybar^0 .. ybar^(r-1)]``
# (:func:`point_powers`, made once per set of points).  ``N`` is the (weighted) number of
# samples.

def point_powers(ybar: np.ndarray, r: int) -> np.ndarray:
    """``[ybar^0, .., ybar^(r-1)]`` as columns, by repeated multiplication.

    Examples
    --------
    >>> point_powers(np.array([2.0, -1.0]), 3).tolist()
    [[1.0, 2.0, 4.0], [1.0, -1.0, 1.0]]
    """
    Yp = np.empty((ybar.size, r))
    Yp[:, 0] = 1.0
    Yp[:, 1:] = ybar[:, None]
    np.multiply.accumulate(Yp[:, 1:], axis=1, out=Yp[:, 1:])
    return Yp


def _gprime(gam: np.ndarray, Yp: np.ndarray) -> np.ndarray:
    """``g'`` at the points: ``sum_j j gamma_j ybar^(j-1)``."""
    return Yp @ (np.arange(1, gam.size) * gam[1:])


def _kappa(Yp: np.ndarray, dg: np.ndarray) -> np.ndarray:
    """``d log g'(ybar) / d gamma_j = j ybar^(j-1) / g'(ybar)`` per point (rows) for
    ``j = 2..r``; zero for every other parameter."""
    return Yp[:, 1:] * (np.arange(2, Yp.shape[1] + 1) / dg[:, None])


def stats_loglik(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray,
                 na: int, nb: int, r: int) -> float | None:
    """Profile log-likelihood ``-N/2 log(w^T S w / N) + sum n log g'(ybar)`` (up to a constant);
    ``None`` when ``w^T S w <= 0`` or ``g' <= 0`` at a point (``Yp``: :func:`point_powers`)."""
    wv, gam = w_of(p, na, nb, r)
    Q = float(wv @ S @ wv)
    dg = _gprime(gam, Yp)
    if not (Q > 0 and float(dg.min()) > 0):
        return None
    return -0.5 * N * math.log(Q / N) + float(n @ np.log(dg))


def stats_scoring(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray,
                  na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Gradient of :func:`stats_loglik` and its scoring metric (the information, module notes)."""
    wv, J, gam = w_jacobian(p, na, nb, r)
    Sw = S @ wv
    Q = float(wv @ Sw)
    dg = _gprime(gam, Yp)
    kappa = _kappa(Yp, dg)
    k = na + nb + 1
    grad = -(N / Q) * (J.T @ Sw)
    grad[k:] += kappa.T @ n
    H = (N / Q) * (J.T @ S @ J)
    H[k:, k:] += (kappa * n[:, None]).T @ kappa
    return grad, H


def stats_newton(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray,
                 na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gradient of :func:`stats_loglik`, its scoring metric and its exact negative Hessian.

    With ``f = -N/2 log Q``, ``Q = w^T S w``: ``-f'' = (N/Q) (J^T S J + M) - (2/N) f' f'^T``,
    where ``M`` holds ``(S w)_(m, j)`` at ``(a_m, gamma_j)`` (``w`` is bilinear:
    ``w_(m, j) = a_m gamma_j``); the ``log g'`` part, linear in ``gamma``, has the exact
    negative Hessian ``kappa^T diag(n) kappa`` in both.
    """
    wv, J, gam = w_jacobian(p, na, nb, r)
    Sw = S @ wv
    Q = float(wv @ Sw)
    dg = _gprime(gam, Yp)
    kappa = _kappa(Yp, dg)
    k = na + nb + 1
    gq = -(N / Q) * (J.T @ Sw)
    grad = gq.copy()
    grad[k:] += kappa.T @ n
    H = (N / Q) * (J.T @ S @ J)
    H[k:, k:] += (kappa * n[:, None]).T @ kappa
    M = np.zeros_like(H)
    cols = [na + nb] + list(range(k, na + nb + r))  # gamma_0, gamma_2..r
    js = [0] + list(range(2, r + 1))
    for mm in range(1, na + 1):
        for col, j in zip(cols, js):
            M[mm - 1, col] = Sw[mm * (r + 1) + j]
    M = M + M.T
    Hn = H + (N / Q) * M - (2.0 / N) * np.outer(gq, gq)
    return grad, H, Hn


def stats_information(p: np.ndarray, S: np.ndarray, N: float, Yp: np.ndarray, n: np.ndarray,
                      na: int, nb: int, r: int) -> np.ndarray:
    """The information on ``p`` carried by the statistics (standard errors of the refinement)."""
    return stats_scoring(p, S, N, Yp, n, na, nb, r)[1]


class ScoringRun:
    """Constrained Fisher scoring from one start (the iterations of :func:`ml`).

    ``step()`` takes one accepted step and returns ``None``, or the reason the iterations
    stop (then ``converged`` says whether that is convergence); ``run(max_iter)`` steps until
    then.  The state after each step: ``p`` and ``ev`` (the iterate and its evaluation),
    ``touches`` (the touching points of the active face of the monotonicity constraint),
    ``iterations``, ``halvings``, ``face_changes``, ``cond``, ``dec`` and ``min_gprime``.

    Examples
    --------
    >>> from online_wiener.systems import paper_system, generate
    >>> d = generate(paper_system(), 2000, 0.02, seed=1)
    >>> prob = _Problem(d.u, d.y, 2, 2, 5)
    >>> run = ScoringRun(prob, _start(d.u, d.y, prob, "ls", 3, 0.999, "simulated", 1e-12)[0], 1e-12, 1e-10, 40)
    >>> while (stop := run.step()) is None:
    ...     pass
    >>> run.converged, run.iterations > 0
    (True, True)
    """

    def __init__(self, prob: "_Problem", p: np.ndarray, margin: float, tol: float, max_halvings: int) -> None:
        self.prob, self.margin, self.tol, self.max_halvings = prob, margin, tol, max_halvings
        self.ev = prob.evaluate(p)
        if not self.ev.feasible:  # cannot happen: every start is increasing on the data interval
            raise EstimationError(f"ml: start is not valid (min g' = {self.ev.gp_min:.3g})")
        self.p = p
        self.touches = np.empty(0)
        self.man = _Manifold(prob.r, prob.kg, margin, 0)
        self.phi = p.copy()
        self.min_gprime = [prob.interval_min(p)[0]]
        self.iterations = self.halvings = self.face_changes = 0
        self.converged = False
        self.stop = "max_iter reached"
        self.cond = float("nan")
        self.dec = float("nan")

    def run(self, max_iter: int) -> "ScoringRun":
        """Step until a stop or ``max_iter`` accepted steps (``stop`` is then "max_iter reached")."""
        while self.step(max_iter) is None:
            pass
        return self

    def _lagrange(self, grad: np.ndarray, M: np.ndarray) -> np.ndarray:
        """Multipliers of the active touching points (negative: the free step leaves that face)."""
        prob, r = self.prob, self.prob.r
        W = np.zeros((self.touches.size, prob.P))
        for i, si in enumerate(self.touches):
            W[i, prob.kg :] = np.arange(2, r + 1) * si ** np.arange(1, r)  # d g'(s_i) / d gamma_j
        Mi_g = _solve_psd(M, grad)
        Mi_W = np.column_stack([_solve_psd(M, w) for w in W])
        return -np.linalg.lstsq(W @ Mi_W, W @ Mi_g, rcond=None)[0]

    def _finish(self, stop: str, converged: bool) -> str:
        self.stop, self.converged = stop, converged
        return stop

    def _direction(self, grad: np.ndarray, M: np.ndarray) -> np.ndarray:
        """The scoring step in the face coordinates (a touching point released first if its
        multiplier says the free step leaves the face)."""
        _prob, r, kg = self.prob, self.prob.r, self.prob.kg
        if self.touches.size and self.face_changes < _MAX_FACE_CHANGES:
            lam = self._lagrange(grad, M)
            i = int(np.argmin(lam))
            if lam[i] < 0:
                self.touches = np.delete(self.touches, i)
                self.man = _Manifold(r, kg, self.margin, self.touches.size)
                self.phi = self.man.from_p(self.p, self.touches)
                self.face_changes += 1
        man, phi = self.man, self.phi
        _, T = man.to_p(phi)
        gphi = T.T @ grad
        MB = T.T @ M @ T
        if man.k:
            # Newton matrix on the curved face; the plain metric if that is not definite
            MC = MB - man.curvature(phi, grad)
            d = np.sqrt(np.abs(np.diag(MB)))
            d[d == 0] = 1.0
            if float(np.linalg.eigvalsh(MC / np.outer(d, d)).min()) > 1e-10:
                MB = MC
        dphi = _solve_psd(MB, gphi)
        self.dec = float(gphi @ dphi)
        return dphi

    def _onto_face(self, dphi: np.ndarray, t: float) -> tuple["_Eval", tuple[np.ndarray, np.ndarray]] | None:
        """The step crosses the monotonicity boundary: stop where ``g'`` touches the margin and
        take that point as a new touching point, if it improves the likelihood."""
        prob, phi, man, kg = self.prob, self.phi, self.man, self.prob.kg
        t_in, t_out = 0.0, t
        for _ in range(60):
            tm = 0.5 * (t_in + t_out)
            if man.feasible(phi + tm * dphi, prob.lo, prob.hi)[0]:
                t_in = tm
            else:
                t_out = tm
        phi_b = phi + t_in * dphi
        _, s_new = _poly_min(man.q(phi_b), prob.lo, prob.hi)
        if not prob.lo < s_new < prob.hi:
            return None
        pb = man.to_p(phi_b)[0]
        ss = np.append(phi_b[kg : kg + self.touches.size], s_new)
        man_b = _Manifold(prob.r, kg, self.margin, ss.size)
        phi_nb = man_b.from_p(pb, ss)
        if man_b.feasible(phi_nb, prob.lo, prob.hi)[0]:
            candb = prob.evaluate(man_b.to_p(phi_nb)[0])
            if candb.feasible and candb.L > self.ev.L:
                return candb, (ss, phi_nb)
        return None

    def _line_search(self, dphi: np.ndarray) -> tuple["_Eval | None", tuple[np.ndarray, np.ndarray] | None, float]:
        """``t = 1, 1/2, ...`` (at most 9/10 of the way to the nearest sample where ``g'`` would
        vanish): the accepted evaluation, a new face if the step went onto one, and ``t``."""
        prob, man, r = self.prob, self.man, self.prob.r
        t = 1.0
        if man.k == 0:
            t = min(1.0, _TO_BOUNDARY * prob.max_feasible_step(self.ev, dphi))
        tried_face = False
        for k in range(self.max_halvings + 1):
            phi_t = self.phi + t * dphi
            ok, qmin, _ = man.feasible(phi_t, prob.lo, prob.hi)
            if ok:
                cand = prob.evaluate(man.to_p(phi_t)[0])
                if cand.feasible and cand.L > self.ev.L:
                    self.halvings += k
                    return cand, None, t
            elif (not tried_face and math.isfinite(qmin) and r - 1 >= 2 * (self.touches.size + 1)
                  and self.face_changes < _MAX_FACE_CHANGES):
                tried_face = True
                onto = self._onto_face(dphi, t)
                if onto is not None:
                    self.halvings += k
                    return onto[0], onto[1], t
            t *= 0.5
        self.halvings += self.max_halvings
        return None, None, t

    def step(self, max_iter: int | None = None) -> str | None:
        """One accepted scoring step; ``None``, or why the iterations stop."""
        prob, ev = self.prob, self.ev
        der = prob.derivatives(ev)
        if ev.at_floor:
            return self._finish("equation error at rounding level", True)
        if max_iter is not None and self.iterations >= max_iter:
            return self._finish("max_iter reached", False)
        grad = prob.gradient(ev, der)
        jtj = der[0] @ der[0].T
        M = prob.info(ev, der, nuisance=False, jtj=jtj)
        # identifiability is judged on J^T J: the sum h h^T only adds information, and
        # a sample close to a touching point of the constraint makes it very large
        self.cond = _equilibrate(jtj)[1]  # raises on a singular information
        dphi = self._direction(grad, M)
        dec = self.dec
        if not math.isfinite(dec):
            raise EstimationError("ml: non-finite scoring step")
        if dec <= self.tol:
            return self._finish("scoring decrement below tol"
                                + (" (on the monotonicity boundary)" if self.touches.size else ""), True)
        accepted, new_face, t = self._line_search(dphi)
        if accepted is None:
            # the likelihood is flat to rounding along the step: the rounding of its
            # terms, and of e relative to its size (nearly noise-free data)
            l_round = 1e3 * _EPS * (0.5 * prob.n * (abs(math.log(ev.s2)) + 3.0)
                                    + float(np.sum(np.abs(np.log(ev.gp))))) \
                + prob.n * 64.0 * _EPS * ev.scale / math.sqrt(ev.s2)
            if 0.5 * dec <= max(l_round, 1e-6):
                return self._finish("no increase beyond rounding", True)
            return self._finish("line search failed", False)
        if new_face is not None:
            self.touches, self.phi = new_face
            self.man = _Manifold(prob.r, prob.kg, self.margin, self.touches.size)
            self.face_changes += 1
        else:
            self.phi = self.phi + t * dphi
            self.touches = self.phi[prob.kg : prob.kg + self.touches.size].copy()  # the touching points move with phi
        self.p, self.ev = accepted.p, accepted
        self.iterations += 1
        self.min_gprime.append(prob.interval_min(self.p)[0])
        return None


# ------------------------------------------------------------------ start
def _start(u: np.ndarray, y: np.ndarray, prob: _Problem, start: Any, iv_iterations: int,
           rho: float, instruments: str, margin: float) -> tuple[np.ndarray, str, str, BatchResult | None]:
    """Initial ``p``, its origin, the reason for a fallback and the 2SIV result (if 2SIV ran)."""
    na, nb, r = prob.na, prob.nb, prob.r
    if isinstance(start, WienerModel):
        if start.orders != (na, nb, r):
            raise DataError(f"start model has orders {start.orders}, expected {(na, nb, r)}")
        gmin = prob.interval_min(pack(start))[0]
        if not gmin > margin:
            raise DataError(f"start model: g is not increasing on the data interval (min g' = {gmin:.3g})")
        return pack(start), "model", "", None
    if start not in ("auto", "2siv", "ls"):
        raise DataError(f"ml: unknown start {start!r}; use 'auto', '2siv', 'ls' or a WienerModel")
    reason = "start='ls' requested"
    res2: BatchResult | None = None
    if start in ("auto", "2siv"):
        try:
            res2 = two_stage_iv(u, y, na, nb, r, iterations=iv_iterations, rho=rho,
                                instruments=instruments)  # type: ignore[arg-type]
        except OnlineWienerError as exc:
            reason = f"2siv failed: {exc}"
        if res2 is not None:
            gmin = prob.interval_min(pack(res2.model))[0]
            if not is_stable(res2.model.a):
                reason = "2siv returned an unstable A"
            elif res2.stability_actions and start == "auto":
                reason = f"2siv needed {res2.stability_actions} stability projection(s) of its auxiliary model"
            elif not gmin > margin:
                reason = f"2siv g is not monotone on the data (min g' = {gmin:.3g} on [min y, max y])"
            else:
                return pack(res2.model), "2siv", "", res2
        if start == "2siv":
            raise EstimationError(f"ml: cannot start from 2SIV: {reason}")
    res_ls = ls(u, y, na, nb, r)
    gamma0 = np.zeros(r + 1)
    gamma0[1] = 1.0
    p0 = pack(WienerModel(a=res_ls.model.a, b=res_ls.model.b, gamma=gamma0))
    return p0, "ls", reason, res2


# -------------------------------------------------------------------- ML
@accepts_delay
def ml(
    u: Any, y: Any, na: int, nb: int, r: int, *,
    start: Any = "auto",
    max_iter: int = 200,
    tol: float = 1e-10,
    max_halvings: int = 40,
    iv_iterations: int = 3,
    rho: float = 0.999,
    instruments: str = DEFAULT_STAGE2_INSTRUMENTS,
    monotone_margin: float = 1e-12,
) -> BatchResult:
    """Maximum-likelihood estimate of ``(a, b, gamma)`` by constrained Fisher scoring.

    Maximises the exact profile log-likelihood (module notes) over
    ``p = (a, b, gamma_0, gamma_2..gamma_r)`` subject to ``g`` increasing on the
    whole data interval, ``g'(y) >= monotone_margin`` on ``[min y, max y]``
    (see "Monotonicity" in the module notes: this contains ``g'(y_i) > 0`` on
    every sample).

    Each iteration solves ``I delta = grad`` with the scoring metric
    ``I = J^T J / sigma^2 + sum h h^T`` (:func:`information` without the nuisance
    term: positive definite away from the optimum) and tries
    ``t = 1, 1/2, 1/4, ...`` (at most 9/10 of the way to the nearest sample
    where ``g'`` would vanish): a trial point is accepted only if ``g`` stays
    increasing on the data interval -- checked exactly, at the roots of ``g''`` --
    and the likelihood strictly increases.  A step that crosses the constraint
    is cut where ``g'`` first touches the margin, at a point ``s`` between the
    samples, and the iterations go on along that face of the constraint, with
    ``g'(y) = (y - s)^2 q(y) + margin`` and ``(s, q)`` as coordinates (a second
    touching point is added the same way when ``r`` allows it; a touching point
    is released when its Lagrange multiplier says the free step leaves the
    face).  Since ``g'`` is linear in ``gamma`` the feasible set is convex.

    The iterations are a :class:`ScoringRun`; this function checks the options, picks the
    start and assembles the result (its length is this docstring).

    Iterations stop (``converged``) when the scoring decrement -- the squared
    step in units of standard errors -- falls below ``tol``; when the equation
    error is at rounding level (noise-free data: ``sigma^2 -> 0``); or when no
    step increases the likelihood although the predicted gain is below the
    rounding of the log-likelihood (or 1e-6).  Otherwise the last iterate is
    returned with ``converged = False``.

    Parameters
    ----------
    u, y : array_like
        Input and output samples.
    na, nb, r : int
        Orders of ``A``, ``B`` and ``g``.
    start : {"auto", "2siv", "ls"} or WienerModel, default "auto"
        ``"auto"``: the 2SIV estimate (:func:`~online_wiener.batch.two_stage_iv`)
        unless 2SIV raises, returns an unstable ``A``, needed a stability
        projection of its auxiliary model (it diverged on the way) or gives a
        ``g`` that is not increasing on the data interval (``g' <= margin``
        somewhere on ``[min y, max y]``, which includes every sample); then the
        LS (24) linear part with ``g(y) = y``.  The likelihood can have poor
        local maxima: when the fit from 2SIV does not converge it is redone from
        the LS start and the better one is kept.  ``"2siv"`` insists on 2SIV (raises instead of falling
        back), ``"ls"`` forces the LS start, a model is used as given.
    max_iter : int, default 200
        Largest number of accepted scoring steps.
    tol : float, default 1e-10
        Threshold of the scoring decrement.
    max_halvings : int, default 40
        Step halvings tried per iteration.
    iv_iterations, rho, instruments
        Passed to 2SIV for the start (``iterations``, ``rho``, ``instruments``).
    monotone_margin : float, default 1e-12
        Smallest ``g'`` allowed on the data interval.  A positive margin keeps a
        touching point a pair of complex roots of ``g'``, so the estimate passes
        :meth:`~online_wiener.model.WienerModel.is_monotone` and can be inverted.

    Returns
    -------
    BatchResult
        ``method="ml"``, ``iterations`` the accepted steps, ``theta`` the
        transformed parameters (22) of the estimate, ``cond`` the condition
        number of the equilibrated ``J^T J`` at the last iterate, ``aux_stable`` /
        ``stability_actions`` those of the 2SIV run for the start (also when
        its estimate was then rejected).  ``extra`` holds
        ``loglik`` (profile log-likelihood), ``converged``, ``stop`` (why the
        iterations stopped), ``se`` (standard errors ``{"a", "b", "gamma"}``
        from the inverse information with ``sigma`` a nuisance; 0 for the fixed
        ``gamma_1``), ``start`` (``"2siv"``, ``"ls"`` or ``"model"``),
        ``start_reason`` (why 2SIV was not used), ``decrement``, ``halvings``
        (total step halvings), ``min_gprime`` (the exact minimum of ``g'`` on
        ``[min y, max y]`` -- so also over the samples -- for the start and every
        accepted iterate: all >= ``monotone_margin`` up to rounding),
        ``touching_points`` (where the final ``g'`` touches the margin; empty if
        the constraint is not active) and ``face_changes``.  When the constraint
        is active the standard errors are those of the unconstrained problem
        (conservative in the constrained direction).

    Raises
    ------
    DataError
        Non-finite or too few samples, bad orders or options.
    EstimationError
        Singular information (input not exciting, orders too high), or neither
        start possible.

    Examples
    --------
    >>> from online_wiener.systems import paper_system, generate
    >>> d = generate(paper_system(), 3000, 0.0, seed=2)
    >>> res = ml(d.u, d.y, 2, 2, 5, start="ls")
    >>> res.extra["start"], bool(abs(res.model.gamma - paper_system().gamma).max() < 1e-8)
    ('ls', True)
    """
    u, y = _check_data(u, y, na, nb, r)
    na, nb, r = int(na), int(nb), int(r)
    if int(max_iter) != max_iter or max_iter < 1:
        raise DataError(f"max_iter must be an integer >= 1, got {max_iter!r}")
    if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
        raise DataError(f"tol must be a finite number > 0, got {tol!r}")
    if int(max_halvings) != max_halvings or max_halvings < 0:
        raise DataError(f"max_halvings must be an integer >= 0, got {max_halvings!r}")

    if not (isinstance(monotone_margin, (int, float)) and math.isfinite(monotone_margin)
            and 0 < monotone_margin < 1e-3):
        raise DataError(f"monotone_margin must be a number in (0, 1e-3), got {monotone_margin!r}")
    eps_m = float(monotone_margin)
    prob = _Problem(u, y, na, nb, r)
    p, origin, reason, res2 = _start(u, y, prob, start, iv_iterations, rho, instruments, eps_m)

    fit = ScoringRun(prob, p, eps_m, tol, max_halvings).run(max_iter)
    if origin == "2siv" and not fit.converged:
        # the likelihood can have poor local maxima: try the neutral start too, keep the better
        p_ls = _start(u, y, prob, "ls", iv_iterations, rho, instruments, eps_m)[0]
        fit_ls = ScoringRun(prob, p_ls, eps_m, tol, max_halvings).run(max_iter)
        if fit_ls.converged or fit_ls.ev.L > fit.ev.L:
            fit = fit_ls
            origin = "ls"
            reason = "the fit from 2SIV did not converge"
    return _ml_result(prob, fit, origin, reason, res2)


def _ml_standard_errors(prob: _Problem, ev: _Eval) -> np.ndarray:
    """Standard errors of ``p`` at ``ev``: ``sigma`` a nuisance parameter (Schur complement),
    or known if that information is not positive definite."""
    der = prob.derivatives(ev)
    Ip = prob.info(ev, der, nuisance=True)
    try:
        cov = _covariance(Ip)
        var = np.diag(cov)
        if not np.all(var >= 0):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        cov = _covariance(prob.info(ev, der, nuisance=False))
        var = np.diag(cov)
    return np.sqrt(np.maximum(var, 0.0))


def _ml_result(prob: _Problem, fit: ScoringRun, origin: str, reason: str,
               res2: BatchResult | None) -> BatchResult:
    """The :class:`BatchResult` of :func:`ml` from its final run."""
    na, nb, r = prob.na, prob.nb, prob.r
    p, ev = fit.p, fit.ev
    se = _ml_standard_errors(prob, ev)
    se_gamma = gamma_of(se, na, nb, fixed=0.0)
    model = unpack(p, na, nb, r)
    extra = {
        "loglik": ev.L,
        "converged": fit.converged,
        "stop": fit.stop,
        "se": {"a": se[:na], "b": se[na : na + nb], "gamma": se_gamma},
        "start": origin,
        "start_reason": reason,
        "decrement": fit.dec,
        "halvings": fit.halvings,
        "min_gprime": fit.min_gprime,
        "touching_points": fit.touches,
        "face_changes": fit.face_changes,
    }
    return BatchResult(
        model=model, method="ml", theta=R.theta_from_model(model.a, model.b, model.gamma),
        sigma2=float(ev.S / prob.n), cond=fit.cond,
        aux_stable=res2.aux_stable if res2 is not None else True,
        stability_actions=res2.stability_actions if res2 is not None else 0,
        iterations=fit.iterations, stable=is_stable(model.a), extra=extra,
    )
