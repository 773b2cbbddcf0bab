"""Order and delay selection: batch ML over a grid of ``(na, nb, r, nk)``, ranked by BIC, AIC or fit.

:func:`select` splits the data: the first ``fraction`` (default 2/3) of the
samples is the estimation part, the rest the validation part.  Every candidate
is fitted by the exact-likelihood estimator :func:`online_wiener.likelihood.ml`
on the estimation part (with its delay, :mod:`online_wiener.delay`), and scored:

``loglik``
    the conditional log-likelihood of the fitted model (module notes of
    :mod:`online_wiener.likelihood`, ``sigma`` profiled) on one **common window**
    of outputs ``i0 <= i < N_est - 1``, ``i0 = max(na_hi, nb_hi) + max(nk_hi - 1, 0)``:
    the same samples for every candidate (each candidate's own fit uses at
    most a few samples more), so the likelihoods are comparable;
``bic``, ``aic``
    ``-2 loglik + k log n`` and ``-2 loglik + 2 k`` with ``k = na + nb + r + 1``
    free parameters (``gamma_1 = 1`` is fixed; ``+1`` for ``sigma``) and ``n`` the
    window's size;
``fit``, ``fit_1step``
    the free-run simulation fit and the one-step prediction fit
    (:func:`online_wiener.validation.fit_percent`) on the validation part, the
    simulation running from rest over all the data.

Ranked by ``criterion``: ``"bic"`` (default) or ``"aic"``, smallest first, or
``"fit"``, largest validation fit first; ties go to fewer parameters, then the
smaller delay.  A candidate that cannot be fitted (too few samples for its
orders, singular information) is listed last with its ``error``.

Efficiency: the candidates of one ``(na, nb, nk)`` are fitted in one task in
increasing ``r``, on data shifted once, each started from the previous fit with
``gamma_{r} = 0`` appended (the same ``g``, so the likelihood of the larger model
starts where the smaller one ended and never ends lower; the LS start (24)
when that start is not strictly inside the monotonicity constraint, and also
when the warm start does not converge, keeping the better).  The tasks run in
parallel on ``workers`` processes (default: the cores this process may use;
started by ``spawn``, each with one BLAS thread; in this process when the main
script is not a file, e.g. read from stdin, or when a worker dies); the fits stop at a scoring decrement of
:data:`FIT_TOL`.

Examples
--------
>>> from online_wiener import WienerModel
>>> from online_wiener.systems import generate
>>> truth = WienerModel(a=[-0.6], b=[1.0, 0.4], gamma=[0.0, 1.0, 0.0, 0.2], delay=2)
>>> d = generate(truth, 3000, 0.1, seed=0)
>>> s = select(d.u, d.y, na=(1, 2), nb=(1, 2), r=(3, 3), delay=(1, 3), workers=1)
>>> b = s.best
>>> (b.na, b.nb, b.r, b.delay), len(s.candidates)
((1, 2, 3, 2), 12)
"""

from __future__ import annotations

import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .batch import as_series, equation_error
from .errors import DataError, EstimationError, OnlineWienerError
from .likelihood import ml
from .model import WienerModel
from .validation import fit_percent, responses

__all__ = ["Candidate", "Selection", "select", "CRITERIA", "DEFAULT_FRACTION", "MAX_CANDIDATES"]

#: Ranking criteria.
CRITERIA = ("bic", "aic", "fit")
#: Share of the samples in the estimation part.
DEFAULT_FRACTION = 2.0 / 3.0
#: Largest grid accepted.
MAX_CANDIDATES = 5000
#: Scoring-decrement threshold of the fits (:func:`~online_wiener.likelihood.ml`'s ``tol``): the
#: log-likelihood left to gain is about half of it, far below the BIC steps of ``log n / 2``.
FIT_TOL = 1e-6
#: Environment variables that set the BLAS threads of a worker process.
_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class Candidate:
    """One fitted candidate (module notes); ``error`` is set when it could not be fitted."""

    na: int
    nb: int
    r: int
    delay: int
    model: WienerModel | None = None
    loglik: float | None = None
    n: int = 0
    converged: bool = False
    iterations: int = 0
    fit: float | None = None
    fit_1step: float | None = None
    error: str | None = None
    seconds: float = 0.0

    @property
    def params(self) -> int:
        """Free parameters ``na + nb + r + 1`` (with ``sigma``)."""
        return self.na + self.nb + self.r + 1

    @property
    def bic(self) -> float | None:
        """``-2 loglik + k log n``."""
        return None if self.loglik is None else -2.0 * self.loglik + self.params * math.log(self.n)

    @property
    def aic(self) -> float | None:
        """``-2 loglik + 2 k``."""
        return None if self.loglik is None else -2.0 * self.loglik + 2.0 * self.params

    def score(self, criterion: str) -> float:
        """The ranking key (smaller is better; ``inf`` when not available)."""
        if criterion == "fit":
            v = self.fit
            return math.inf if v is None else -v
        v = self.bic if criterion == "bic" else self.aic
        return math.inf if v is None else v

    def to_dict(self) -> dict[str, Any]:
        """JSON-able: orders, delay, scores, model (``None`` when not fitted)."""
        return {
            "na": self.na, "nb": self.nb, "r": self.r, "delay": self.delay, "params": self.params,
            "loglik": self.loglik, "bic": self.bic, "aic": self.aic, "fit": self.fit,
            "fit_1step": self.fit_1step, "converged": self.converged, "iterations": self.iterations,
            "error": self.error, "seconds": self.seconds,
            "model": None if self.model is None else self.model.to_dict(),
        }


@dataclass(frozen=True)
class Selection:
    """Result of :func:`select`: the candidates ranked by ``criterion``, best first."""

    criterion: str
    candidates: list[Candidate]
    n_estimation: int
    n_validation: int
    window: tuple[int, int]
    fraction: float
    workers: int
    seconds: float

    @property
    def best(self) -> Candidate:
        """The first-ranked candidate."""
        return self.candidates[0]

    def to_dict(self) -> dict[str, Any]:
        """``{"best": {...}, "candidates": [...], ...}`` (the ``--json`` output)."""
        return {
            "best": self.best.to_dict(), "candidates": [c.to_dict() for c in self.candidates],
            "criterion": self.criterion, "fraction": self.fraction, "n_estimation": self.n_estimation,
            "n_validation": self.n_validation, "window": list(self.window), "workers": self.workers,
            "seconds": self.seconds,
        }

    def table(self) -> str:
        """The ranked table as text."""

        def num(v: float | None, fmt: str) -> str:
            return "-" if v is None else format(v, fmt)

        head = (f"{'rank':>4} {'na':>3} {'nb':>3} {'r':>3} {'nk':>3} {'k':>3} {'loglik':>12} {'BIC':>12} "
                f"{'AIC':>12} {'fit %':>7} {'1-step %':>8}")
        rows = [head]
        for i, c in enumerate(self.candidates, start=1):
            row = (f"{i:>4} {c.na:>3} {c.nb:>3} {c.r:>3} {c.delay:>3} {c.params:>3} {num(c.loglik, '.2f'):>12} "
                   f"{num(c.bic, '.2f'):>12} {num(c.aic, '.2f'):>12} {num(c.fit, '.2f'):>7} "
                   f"{num(c.fit_1step, '.2f'):>8}")
            if c.error:
                row += f"  {c.error}"
            elif not c.converged:
                row += "  (not converged)"
            rows.append(row)
        return "\n".join(rows)


def _range(name: str, rng: Sequence[int], low: int) -> range:
    try:
        lo, hi = (int(v) for v in rng)
    except (TypeError, ValueError):
        raise DataError(f"{name}: expected two integers LO HI, got {rng!r}") from None
    if any(int(v) != v for v in rng):
        raise DataError(f"{name}: expected two integers LO HI, got {rng!r}")
    if lo < low:
        raise DataError(f"{name}: LO must be >= {low}, got {lo}")
    if lo > hi:
        raise DataError(f"{name}: LO {lo} is above HI {hi}")
    return range(lo, hi + 1)


@dataclass(frozen=True)
class _Data:
    u: np.ndarray
    y: np.ndarray
    n_est: int
    window: tuple[int, int]


def _window_loglik(model: WienerModel, data: _Data) -> float | None:
    """Profile log-likelihood of ``model`` on the common window (module notes)."""
    i0, i1 = data.window
    u, y = data.u[: data.n_est], data.y[: data.n_est]
    e = equation_error(model, u, y, start=i0)[: i1 - i0]
    gp = model.g_prime(y[i0:i1])
    if not (np.all(np.isfinite(e)) and np.all(gp > 0)):
        return None
    n = e.size
    s2 = max(float(e @ e) / n, 1e-300)
    return float(-0.5 * n * (math.log(2.0 * math.pi * s2) + 1.0) + np.sum(np.log(gp)))


def _fit_one(data: _Data, na: int, nb: int, r: int, nk: int, warm: WienerModel | None) -> Candidate:
    t0 = time.perf_counter()
    u, y = data.u[: data.n_est], data.y[: data.n_est]
    try:
        res = None
        if warm is not None:
            start = WienerModel(a=warm.a, b=warm.b, gamma=np.append(warm.gamma, 0.0), delay=nk)
            try:
                res = ml(u, y, na, nb, r, delay=nk, start=start, tol=FIT_TOL)
            except DataError:  # the warm start touches the monotonicity constraint
                res = None
        if res is None or not res.extra["converged"]:
            cold = ml(u, y, na, nb, r, delay=nk, start="ls", tol=FIT_TOL)
            if res is None or cold.extra["converged"] or cold.extra["loglik"] > res.extra["loglik"]:
                res = cold
    except OnlineWienerError as exc:
        return Candidate(na, nb, r, nk, error=str(exc), seconds=time.perf_counter() - t0)
    model = res.model
    loglik = _window_loglik(model, data)
    fit = fit1 = None
    if data.n_est < data.u.size:
        try:
            y_sim, y_pred = responses(model, data.u, data.y, start=data.n_est)
            fit = fit_percent(data.y[data.n_est:], y_sim[data.n_est:])
            fit1 = fit_percent(data.y[data.n_est:], y_pred[data.n_est:])
        except OnlineWienerError:
            pass
    return Candidate(na, nb, r, nk, model=model, loglik=loglik, n=data.window[1] - data.window[0],
                     converged=bool(res.extra["converged"]), iterations=res.iterations, fit=fit,
                     fit_1step=fit1, error=None if loglik is not None else "g' <= 0 on the common window",
                     seconds=time.perf_counter() - t0)


def _fit_group(data: _Data, na: int, nb: int, nk: int, rs: Sequence[int]) -> list[Candidate]:
    """The candidates ``(na, nb, r, nk)`` for ``r`` in ``rs`` (increasing), each warm-started from the last."""
    out: list[Candidate] = []
    warm: WienerModel | None = None
    for r in rs:
        c = _fit_one(data, na, nb, r, nk, warm)
        out.append(c)
        warm = c.model
    return out


_WORKER_DATA: _Data | None = None


def _init_worker(data: _Data) -> None:
    global _WORKER_DATA
    _WORKER_DATA = data


def _worker_group(na: int, nb: int, nk: int, rs: Sequence[int]) -> list[Candidate]:
    assert _WORKER_DATA is not None
    return _fit_group(_WORKER_DATA, na, nb, nk, rs)


def _default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class _OneBlasThread:
    """Child processes started inside get one BLAS thread (the variables are read when numpy loads)."""

    def __enter__(self) -> None:
        self._old = {k: os.environ.get(k) for k in _BLAS_VARS}
        for k in _BLAS_VARS:
            os.environ[k] = "1"

    def __exit__(self, *exc: Any) -> None:
        for k, v in self._old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _spawnable() -> bool:
    """Whether spawned processes can start: they re-import the main script, which must be a file."""
    path = getattr(sys.modules.get("__main__"), "__file__", None)
    return path is None or os.path.isfile(path)


def _run(data: _Data, groups: list[tuple[int, int, int, list[int]]], workers: int) -> list[Candidate]:
    """Fit the groups on ``workers`` processes (in this one when 1, or when processes cannot start)."""
    if workers > 1 and len(groups) > 1 and _spawnable():
        ctx = multiprocessing.get_context("spawn")  # a fresh numpy, with the BLAS setting below
        try:
            with _OneBlasThread():
                pool = ProcessPoolExecutor(max_workers=min(workers, len(groups)), mp_context=ctx,
                                           initializer=_init_worker, initargs=(data,))
                futures = [pool.submit(_worker_group, *g) for g in groups]  # the workers start here
            with pool:
                return [c for f in futures for c in f.result()]
        except BrokenProcessPool:
            pass  # a worker could not start or died: do it here
    return [c for g in groups for c in _fit_group(data, *g)]


def select(
    u: Any, y: Any, *,
    na: Sequence[int], nb: Sequence[int], r: Sequence[int], delay: Sequence[int],
    criterion: str = "bic",
    fraction: float = DEFAULT_FRACTION,
    workers: int | None = None,
) -> Selection:
    """Fit every ``(na, nb, r, nk)`` of the grid by batch ML and rank them (module notes).

    Parameters
    ----------
    u, y : array_like
        The data.
    na, nb, r, delay : (int, int)
        Inclusive ranges ``(LO, HI)``; ``na, nb, r >= 1``, ``delay >= 0``.
    criterion : {"bic", "aic", "fit"}
        Ranking criterion.
    fraction : float
        Share of the samples used for estimation, in ``(0, 1)``; the rest validates.
    workers : int, optional
        Processes; default the cores available; 1 runs in this process.

    Raises
    ------
    DataError
        A range with ``LO > HI`` or below its minimum, a grid of more than
        :data:`MAX_CANDIDATES`, a bad criterion, fraction or workers, bad data,
        an estimation part too short for the common window or a validation part
        of fewer than 10 samples.
    EstimationError
        No candidate could be fitted.
    """
    t0 = time.perf_counter()
    ra, rb, rr, rk = (_range("na", na, 1), _range("nb", nb, 1), _range("r", r, 1), _range("delay", delay, 0))
    size = len(ra) * len(rb) * len(rr) * len(rk)
    if size > MAX_CANDIDATES:
        raise DataError(f"the grid has {size} candidates, more than {MAX_CANDIDATES}")
    if criterion not in CRITERIA:
        raise DataError(f"unknown criterion {criterion!r}; choose from {', '.join(CRITERIA)}")
    if not (isinstance(fraction, (int, float)) and 0.0 < fraction < 1.0):
        raise DataError(f"fraction must be in (0, 1), got {fraction!r}")
    nw = _default_workers() if workers is None else workers
    if isinstance(nw, bool) or int(nw) != nw or nw < 1:
        raise DataError(f"workers must be an integer >= 1, got {workers!r}")
    u, y = as_series(u, y)
    n_est = int(math.floor(fraction * u.size))
    if u.size - n_est < 10:
        raise DataError(f"{u.size} samples leave {u.size - n_est} for validation; at least 10 needed")
    i0 = max(ra[-1], rb[-1]) + max(rk[-1] - 1, 0)
    i1 = n_est - 1
    if i1 - i0 < 10:
        raise DataError(f"the estimation part ({n_est} samples) is too short for the orders and delays asked")
    data = _Data(u=u, y=y, n_est=n_est, window=(i0, i1))
    groups = [(a, b, k, list(rr)) for a in ra for b in rb for k in rk]
    groups.sort(key=lambda g: -(g[0] + g[1] + g[2]))  # the slowest first: better balance
    cands = _run(data, groups, int(nw))
    if all(c.error for c in cands):
        raise EstimationError(f"no candidate could be fitted: {cands[0].error}")
    cands.sort(key=lambda c: (c.error is not None, c.score(criterion), c.params, c.delay, c.na, c.nb, c.r))
    return Selection(criterion=criterion, candidates=cands, n_estimation=n_est, n_validation=u.size - n_est,
                     window=(i0, i1), fraction=float(fraction), workers=int(nw), seconds=time.perf_counter() - t0)
