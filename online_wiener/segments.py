"""Batch identification of a series with gaps (resampled recordings): the likelihood over its segments.

A resampled recording (:mod:`online_wiener.foreign`) has gaps where a
measurement or a command was lost; the samples between two gaps form a
segment, and by (1) no equation error may use lags across a gap.  The batch
estimators of :mod:`online_wiener.batch` take one uninterrupted series, so
:func:`identify_segments`

* runs the chosen method on the segments joined (the ``max(na, nb)`` rows after
  each seam mix lags across the gap: for LS and the IV methods this is the
  estimate, reported with ``extra["joined_segments"]``);
* for ``ml``, takes that estimate as the start and maximises the exact
  log-likelihood of the segments, ``sum_s log p(y | past)`` over the rows of
  each segment only (:func:`online_wiener.likelihood.loglik` per segment with
  one common ``sigma``, profiled: ``sigma^2 = sum e^2 / sum n``), by Fisher
  scoring (:func:`~online_wiener.likelihood.information` with ``sigma`` known,
  summed over the segments) with step halving, subject to ``g'(y) >= MARGIN``
  on the data interval as in :func:`~online_wiener.likelihood.ml`: a step that
  would leave that set goes along the face of the lowest point ``s`` of ``g'``
  (``g'(s) = MARGIN`` and, inside the interval, ``g''(s) = 0``: ``g'`` keeps a
  double root there, the paper's system has one at ``y = 1``), re-chosen at
  every iteration; a trial point is accepted only if ``g`` is increasing on the
  data interval and the likelihood increases.  Standard errors are those of
  the information with ``sigma`` treated as known (the nuisance correction of
  :func:`~online_wiener.likelihood.ml` is omitted: it is ``O(1/n)``).

A segment too short for one row of every parameter (fewer than
``max(na, nb) + na + nb + r + 1`` samples) is left out and counted in
``extra["dropped_samples"]``.  Without gaps this is :func:`online_wiener.batch.identify`.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from numpy.polynomial import polynomial as P

from . import regressors as R
from .batch import BatchResult, equation_error, identify
from .errors import EstimationError, ModelError
from .likelihood import gradient, information, loglik, pack, unpack
from .model import WienerModel, is_stable

__all__ = ["identify_segments", "split"]


def split(n: int, starts: Sequence[int]) -> list[tuple[int, int]]:
    """``[(begin, end)]`` of the segments of ``n`` samples that start at ``starts`` (and 0).

    Examples
    --------
    >>> split(10, [4, 7])
    [(0, 4), (4, 7), (7, 10)]
    """
    cuts = [0] + sorted(s for s in set(starts) if 0 < s < n) + [n]
    return list(zip(cuts[:-1], cuts[1:]))


class _Segments:
    def __init__(self, u: np.ndarray, y: np.ndarray, bounds: list[tuple[int, int]], need: int) -> None:
        self.parts = [(u[a:b], y[a:b]) for a, b in bounds if b - a >= need]
        self.dropped = sum(b - a for a, b in bounds if b - a < need)
        used = np.concatenate([yy for _, yy in self.parts]) if self.parts else np.empty(0)
        self.lo, self.hi = (float(used.min()), float(used.max())) if used.size else (0.0, 0.0)

    def sigma(self, model: WienerModel) -> tuple[float, int]:
        S = n = 0
        for uu, yy in self.parts:
            e = equation_error(model, uu, yy)
            S += float(e @ e)
            n += e.size
        return math.sqrt(S / n), n

    def value(self, model: WienerModel) -> float:
        """Profile log-likelihood of the segments (-inf where g is not increasing on the data)."""
        try:
            if not model.is_monotone(self.lo, self.hi) or float(np.min(model.g_prime(np.array([self.lo, self.hi])))) <= 0:
                return -math.inf
            s, _ = self.sigma(model)
            if not (math.isfinite(s) and s > 0):
                return -math.inf
            return sum(loglik(model, uu, yy, s) for uu, yy in self.parts)
        except (ModelError, FloatingPointError, ValueError):
            return -math.inf


MARGIN = 1e-12  # smallest g' allowed on the data interval (that of likelihood.ml)


def gprime_min(gamma: np.ndarray, lo: float, hi: float) -> tuple[float, float]:
    """``(min g', where)`` on ``[lo, hi]``: at an end or at a real root of ``g''`` inside.

    Examples
    --------
    >>> gprime_min(np.array([0.0, 1.0, -1.0]), -1.0, 1.0)   # g' = 1 - 2y
    (-1.0, 1.0)
    """
    r = gamma.size - 1
    c = np.arange(1, r + 1) * gamma[1:]  # g', lowest power first
    pts = [lo, hi]
    if r >= 3:
        d = np.arange(2, r + 1) * np.arange(1, r) * gamma[2:]
        if np.any(d[1:] != 0):
            pts += [float(x.real) for x in P.polyroots(d) if abs(x.imag) < 1e-9 and lo < x.real < hi]
    vals = P.polyval(np.asarray(pts), c)
    k = int(np.argmin(vals))
    return float(vals[k]), float(pts[k])


def _solve(M: np.ndarray, g: np.ndarray, C: np.ndarray | None = None, e: np.ndarray | None = None) -> np.ndarray:
    """The scoring step ``M delta = g``, or with the linear constraints ``C delta = e`` (KKT), equilibrated."""
    d = np.sqrt(np.abs(np.diag(M)))
    d[d == 0] = 1.0
    Ms, gs = M / np.outer(d, d), g / d
    try:
        if C is None:
            return np.linalg.solve(Ms, gs) / d
        Cs = C / d
        k = Cs.shape[0]
        K = np.block([[Ms, Cs.T], [Cs, np.zeros((k, k))]])
        return np.linalg.solve(K, np.concatenate((gs, np.asarray(e, dtype=float))))[: g.size] / d
    except np.linalg.LinAlgError:
        raise EstimationError("ml over segments: singular information (input not exciting?)") from None


def _face(model: WienerModel, lo: float, hi: float, size: int, kg: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear constraints keeping the lowest point ``s`` of ``g'`` where it is: ``g'(s) = MARGIN`` and, inside
    the interval, ``g''(s) = 0`` (``g' - MARGIN`` keeps a double root at ``s``: ``(y - s)^2 q(y)``)."""
    gamma = np.asarray(model.gamma)
    r = gamma.size - 1
    gmin, at = gprime_min(gamma, lo, hi)
    j = np.arange(2, r + 1)
    rows = [np.zeros(size)]
    rows[0][kg:] = j * at ** (j - 1)
    e = [MARGIN - gmin]
    if lo < at < hi and r >= 3:
        row = np.zeros(size)
        row[kg:] = j * (j - 1) * at ** (j - 2)
        rows.append(row)
        e.append(-float(row[kg:] @ gamma[2:]))
    return np.array(rows), np.array(e)


def _scoring(segs: _Segments, model: WienerModel, na: int, nb: int, r: int, *, max_iter: int = 100,
             tol: float = 1e-10, max_halvings: int = 40) -> tuple[WienerModel, dict[str, Any]]:
    """Fisher scoring of the segments' likelihood; a step that would make ``g`` decrease somewhere on the
    data goes along the face of the lowest point ``s`` of ``g'`` instead (:func:`_face`; ``g'`` is linear in
    gamma, so the face is linear: equalities solved with the step)."""
    L = segs.value(model)
    if not math.isfinite(L):
        raise EstimationError("ml over segments: the start is not increasing on the data interval")
    p = pack(model)
    kg = na + nb + 1  # gamma_2.. in p
    stop, it, dec, halvings, on_face = "max_iter", 0, math.inf, 0, 0
    for it in range(1, max_iter + 1):  # noqa: B007 - the count is reported after the loop
        s, _ = segs.sigma(model)
        g = sum(gradient(model, uu, yy, s) for uu, yy in segs.parts)
        M = sum(information(model, uu, yy, s, sigma_known=True) for uu, yy in segs.parts)
        delta = _solve(M, g)
        try:
            free_ok = math.isfinite(segs.value(unpack(p + delta, na, nb, r)))
        except ModelError:
            free_ok = False
        if not free_ok:  # along the face of the lowest point of g'
            delta = _solve(M, g, *_face(model, segs.lo, segs.hi, p.size, kg))
            on_face += 1
        dec = float(g @ delta)
        if dec < tol:
            stop = "decrement"
            break
        t = 1.0
        for _ in range(max_halvings + 1):
            try:
                cand = unpack(p + t * delta, na, nb, r)
                Lc = segs.value(cand)
            except ModelError:
                Lc = -math.inf
            if Lc > L:
                break
            t *= 0.5
            halvings += 1
        else:
            stop = "no_increase"
            break
        p, model, L = p + t * delta, cand, Lc
    s, n = segs.sigma(model)
    M = sum(information(model, uu, yy, s, sigma_known=True) for uu, yy in segs.parts)
    try:
        se = np.sqrt(np.maximum(np.diag(np.linalg.inv(M)), 0.0))
    except np.linalg.LinAlgError:
        se = np.full(p.size, np.nan)
    se_gamma = np.concatenate((se[na + nb : na + nb + 1], [0.0], se[na + nb + 1 :]))
    ev = np.linalg.eigvalsh(M / np.outer(np.sqrt(np.diag(M)), np.sqrt(np.diag(M))))
    extra = {"loglik": L, "converged": stop == "decrement", "stop": stop, "decrement": dec,
             "halvings": halvings, "face_steps": on_face, "scoring_iterations": it, "sigma2_segments": s * s, "rows": n,
             "se": {"a": se[:na], "b": se[na : na + nb], "gamma": se_gamma},
             "cond_info": float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf}
    return model, extra


def identify_segments(u: Any, y: Any, starts: Sequence[int], na: int, nb: int, r: int,
                      method: str = "2siv", **options: Any) -> BatchResult:
    """Batch ``method`` on a series whose segments start at ``starts`` (see the module docstring).

    Examples
    --------
    >>> from online_wiener.systems import paper_system, generate
    >>> d = generate(paper_system(), 4000, 0.02, seed=3)
    >>> keep = np.ones(4000, bool); keep[[1000, 2500]] = False      # two lost samples
    >>> res = identify_segments(d.u[keep], d.y[keep], [1000, 2499], 2, 2, 5, method="ml")
    >>> res.extra["segments"], res.extra["converged"], bool(res.extra["loglik"] > res.extra["start_loglik"])
    (3, True, True)
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    bounds = split(u.size, starts)
    if len(bounds) == 1:
        return identify(u, y, na, nb, r, method=method, **options)
    res = identify(u, y, na, nb, r, method=method, **options)
    res.extra["joined_segments"] = len(bounds)
    if method != "ml":
        return res
    need = R.start_index(na, nb) + na + nb + r + 1
    segs = _Segments(u, y, bounds, need)
    if not segs.parts:
        raise EstimationError(f"ml over segments: no segment has the {need} samples the orders need")
    model, extra = _scoring(segs, res.model, na, nb, r)
    extra.update({"start": "ml on the joined segments", "start_loglik": res.extra.get("loglik"),
                  "segments": len(segs.parts), "dropped_samples": segs.dropped})
    return BatchResult(model=model, method="ml", theta=R.theta_from_model(model.a, model.b, model.gamma),
                       sigma2=extra["sigma2_segments"], cond=extra["cond_info"], aux_stable=res.aux_stable,
                       stability_actions=res.stability_actions, iterations=extra["scoring_iterations"],
                       stable=is_stable(model.a), extra=extra)
