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
  summed over the segments) with step halving; a trial point is accepted only
  if ``g`` is increasing on the data interval and the likelihood increases
  (when that constraint is active at the optimum the iterations stop with
  ``stop = "no_increase"`` and ``converged = False`` at the best point found:
  unlike :func:`~online_wiener.likelihood.ml` they do not follow the face of
  the constraint).
  Standard errors are those of that information (``sigma`` treated as known,
  the nuisance correction of :func:`~online_wiener.likelihood.ml` is omitted:
  it is ``O(1/n)``).

A segment too short for one row of every parameter (fewer than
``max(na, nb) + na + nb + r + 1`` samples) is left out and counted in
``extra["dropped_samples"]``.  Without gaps this is :func:`online_wiener.batch.identify`.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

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


def _scoring(segs: _Segments, model: WienerModel, na: int, nb: int, r: int, *, max_iter: int = 100,
             tol: float = 1e-10, max_halvings: int = 40) -> tuple[WienerModel, dict[str, Any]]:
    L = segs.value(model)
    if not math.isfinite(L):
        raise EstimationError("ml over segments: the start is not increasing on the data interval")
    p = pack(model)
    stop, it, dec, halvings = "max_iter", 0, math.inf, 0
    for it in range(1, max_iter + 1):
        s, _ = segs.sigma(model)
        g = sum(gradient(model, uu, yy, s) for uu, yy in segs.parts)
        M = sum(information(model, uu, yy, s, sigma_known=True) for uu, yy in segs.parts)
        d = np.sqrt(np.abs(np.diag(M)))
        d[d == 0] = 1.0
        try:
            delta = np.linalg.solve(M / np.outer(d, d), g / d) / d
        except np.linalg.LinAlgError:
            raise EstimationError("ml over segments: singular information (input not exciting?)") from None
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
             "halvings": halvings, "scoring_iterations": it, "sigma2_segments": s * s, "rows": n,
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
    >>> res.extra["segments"], bool(res.extra["loglik"] > res.extra["start_loglik"])
    (3, True)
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
