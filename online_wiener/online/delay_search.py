"""Online choice of the input delay: one exact-likelihood candidate per delay on shared statistics.

For the delays ``nk = lo..hi`` one sufficient statistic ``S = sum v_i v_i^T`` serves every
candidate.  ``v_i`` is the extended vector of the lagged output powers ``y_{i-k}^j``
(``k = 0..na``, ``j = 0..r``) and the inputs ``u_{i-lo}, .., u_{i-hi-nb+1}``; the equation
error of candidate ``nk`` is ``e_i = w(phi)^T v_i^(nk)`` with ``v_i^(nk)`` the output powers
and its own inputs ``u_{i-nk}..u_{i-nk-nb+1}`` (:mod:`online_wiener.parametrisation`), so
``sum e_i^2 = w^T S_nk w`` with ``S_nk`` the sub-block of ``S`` on those rows and columns.
The log-Jacobian term ``sum log g'(y_i)`` does not depend on the delay: one output histogram
(:class:`~online_wiener.online.refiner.OutputHistogram`) serves all.  So a candidate costs its
own Newton iterations on a ``D x D`` sub-block (``D = (na+1)(r+1) + nb``), not an identifier;
the statistic costs ``O(D_e^2)`` per sample with ``D_e = D + hi - lo``.

The rows
    A row is made once the buffers hold ``y_{i-na}`` and ``u_{i-hi-nb+1}``: from sample
    ``max(na, hi + nb - 1)`` after the start (or a restart: a gap, a rejected sample).  Every
    candidate sees exactly the same rows, also the low delays that could start earlier, so
    their likelihoods are on the same samples.

The criterion
    The candidates have the same number of parameters and the same samples, so their
    maximised exact log-likelihoods (:func:`~online_wiener.likelihood.stats_loglik`, ``sigma``
    profiled out) compare directly: a difference is the log-likelihood ratio, and BIC or AIC
    differences are the same number times 2.  A candidate is maximised by damped Newton steps
    (the exact Hessian where it is negative definite, else the information), started from the
    least-squares fit of the transformed linear model (22) on its own sub-block, warm-started
    from its last maximiser afterwards.

The work per sample
    Every sample does a bounded amount of work: its row, and **one phase of every candidate
    that still has work** (:meth:`DelaySearch._phase`), in this order after each block:
    ``"base"`` its log-likelihood on the new statistics (the first candidate's also makes the
    histogram points); on the first block, every ``RESTART_EVERY``-th and while it has no
    valid start, ``"start"`` the least-squares start solved and ``"trial"`` the likelihood of
    each of its two points, one per sample; then per Newton step ``"solve"`` the Newton
    quantities and direction on one sample and ``"search"`` ``SEARCH_TRIES`` points of its
    line search (halvings) on each next one; after convergence ``"view"`` the standard errors
    of the maximiser.  The row of a sample goes into the block's sums as it comes
    (``O(D_e^2)``), so the sample that completes a block only adds those sums to ``S`` and
    its outputs to the histogram, and evaluates (below).  With numba (the kernel in use,
    :func:`online_wiener.kernels.name`) the rows run in compiled loops for a whole run of
    samples (:func:`_take_rows`: a call returns at the end of a block) and each phase is one
    compiled kernel of the refinement (:func:`online_wiener.kernels.compiled`: ``valid_loglik``,
    ``direction``, ``halvings``, ``points``, ``information_se``; the least-squares start by
    :func:`_ls_solve`); the numpy reference builds the rows in Python and folds a block by one
    matrix product.  The two agree within rounding.

The switching rule
    After every block of ``block`` rows the statistics take the block and every candidate
    iterates, one phase per sample, until its Newton decrement is below ``DEC_STOP``
    (converged) or after ``MAX_STEPS`` steps or a failed line search (not converged this
    block).  At the sample that completes the next block (a fixed sample: the decision never
    depends on when iterations happen to converge), before that block is added, the
    candidates are *evaluated*: ``L_nk`` is the log-likelihood of candidate ``nk``'s iterate,
    its maximum when it converged (a lower bound otherwise).  The *leader* is the converged
    candidate with the largest ``L`` (ties: the smaller delay).  The reported delay changes
    from the current ``d`` to the leader ``c`` when ``L_c - L_d > MARGIN`` (a likelihood ratio
    above ``e^MARGIN``; ``L_d = -inf`` before ``d`` has a valid start) in ``CONFIRM``
    consecutive evaluations with the same leader; any other evaluation resets the count.
    With the true delay the gap to a wrong one grows in proportion to the samples (the
    Kullback-Leibler rate of the wrong model: thousands after a few thousand samples at the
    paper's noise), so the switch comes once, within about ``CONFIRM + 1`` blocks of the first
    clear lead, and stays.  Between two delays that explain the data equally well (``b``
    ending in a zero) the gap is a log-likelihood ratio of order 1 wandering with the noise:
    the margin keeps the output where it is instead of following the leader.

What a choice includes
    The delay, leader and likelihoods reported after sample ``i`` are those of the last
    evaluation, on the sample that completed the last block; they use the statistics of the
    blocks before that one (the rows made ``block`` rows or more before that sample).  The reported model
    is the maximiser of the reported delay at the last evaluation in which it converged, on the
    statistics of that evaluation, with its standard errors and ``sigma2`` on them.

Examples
--------
>>> from online_wiener.systems import paper_system, generate
>>> d = generate(paper_system(), 6000, 0.025, seed=0, delay=3)
>>> search = DelaySearch(2, 2, 5, lo=1, hi=4, start=1)
>>> choice = search.update_many(d.u, d.y)
>>> choice.delay, choice.switches
(3, 1)
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from .. import kernels
from ..errors import ConfigError, DataError
from ..kernels import _histogram_fold, _psd_solve
from ..likelihood import point_powers, stats_information, stats_loglik
from ..linalg import solve_psd
from ..model import WienerModel, is_stable, stabilize
from ..parametrisation import gamma_of, w_of
from .refiner import LikelihoodRefiner, OutputHistogram, ascent_step, line_search
from .sums import array_from, block_weights

__all__ = ["DelaySearch", "DelayChoice"]

FORMAT = "online-wiener-delay-search"
#: 2: the candidates' phases (states of version 1, whose candidates took a whole Newton step
#: per sample, still load)
VERSION = 2

#: Largest accepted magnitude of ``u`` and of ``y^r`` (as the identifier: the sums could overflow).
_MAX_ABS = 1e150


class _Candidate:
    """One delay: its sub-block of the statistic, its iterate, the phase of its iterations and
    its last converged maximiser."""

    #: what the candidate's next phase does (:meth:`DelaySearch._phase`); "done": nothing until the next block
    PHASES = ("base", "start", "trial", "solve", "search", "view", "done")

    def __init__(self, nk: int, idx: np.ndarray, n_par: int) -> None:
        self.nk = nk
        self.idx = idx
        self.phi = np.zeros(n_par)
        self.on = False
        self.status = "idle"  # "iterating", "converged", "failed", "idle" (no start yet)
        self.phase = "done"
        self.steps = 0  # Newton steps in this block
        self.base: float | None = None  # log-likelihood of phi on the current statistics
        self.reported: np.ndarray | None = None  # the maximiser of the last evaluation
        # the step under line search: (step, decrement, trusted, points tried)
        self.line: tuple[np.ndarray, float, bool, int] | None = None
        self.trials: list[np.ndarray] = []  # least-squares start points whose likelihood is due
        self.best: tuple[np.ndarray, float] | None = None  # the most likely of them so far
        # (se, sigma2) of the converged phi on the current statistics: a pure function of the
        # state, not saved (made again when needed)
        self.view: tuple[list[float] | None, float] | None = None

    def state_dict(self) -> dict[str, Any]:
        line = None
        if self.line is not None:
            step, dec, trust, tried = self.line
            line = {"step": step.tolist(), "dec": dec, "trust": trust, "tried": tried}
        return {"nk": self.nk, "phi": self.phi.tolist(), "on": self.on, "status": self.status, "steps": self.steps,
                "reported": None if self.reported is None else self.reported.tolist(),
                "phase": self.phase, "line": line, "trials": [p.tolist() for p in self.trials],
                "best": None if self.best is None else {"phi": self.best[0].tolist(), "ll": self.best[1]}}

    def load(self, d: Mapping[str, Any]) -> None:
        if int(d["nk"]) != self.nk:
            raise ValueError(f"candidate delay {d['nk']} where {self.nk} was expected")
        shape = self.phi.shape
        self.phi = array_from(d["phi"], shape)
        self.on = bool(d["on"])
        self.status = str(d["status"])
        self.steps = int(d["steps"])
        if self.status not in ("idle", "iterating", "converged", "failed"):
            raise ValueError(f"unknown candidate status {self.status!r}")
        self.reported = None if d["reported"] is None else array_from(d["reported"], shape)
        # a state of version 1 took a whole Newton step on each sample while iterating
        self.phase = str(d.get("phase", "solve" if self.status == "iterating" else "done"))
        if self.phase not in self.PHASES:
            raise ValueError(f"unknown candidate phase {self.phase!r}")
        line = d.get("line")
        self.line = None if line is None else (array_from(line["step"], shape), float(line["dec"]),
                                               bool(line["trust"]), int(line["tried"]))
        self.trials = [array_from(p, shape) for p in d.get("trials", [])]
        best = d.get("best")
        self.best = None if best is None else (array_from(best["phi"], shape), float(best["ll"]))
        if self.phase == "search" and self.line is None or self.phase == "trial" and not self.trials:
            raise ValueError(f"candidate phase {self.phase!r} without its state")
        self.view = None


@dataclass(frozen=True, slots=True)
class DelayChoice:
    """The search's snapshot after a sample.

    Attributes
    ----------
    n : int
        Samples taken (rejected ones not counted).
    delay : int
        The reported delay (the current candidate).
    leader : int or None
        The candidate with the largest log-likelihood at the last evaluation.
    loglik : tuple of (int, float or None)
        ``(nk, L_nk)`` of the last evaluation: the log-likelihood of the candidate's iterate, its
        maximum when it converged; ``None`` before its first valid start.
    converged : tuple of int
        The delays whose iterations had converged at the last evaluation (only those can lead).
    streak : int
        Consecutive evaluations in which the leader beat the current delay by more than the margin.
    switches, evaluations, rejected : int
        Changes of the reported delay, evaluations made, samples rejected.
    model : WienerModel or None
        The maximiser of the reported delay at the last evaluation in which it converged (with
        that delay).
    se : tuple of float or None
        Its standard errors, ``p = (a, b, gamma_0, gamma_2..r)`` order (the inverse information
        of the statistics it maximises).
    sigma2 : float or None
        Its equation-error variance ``w^T S w / N`` on those statistics.
    """

    n: int
    delay: int
    leader: int | None
    loglik: tuple[tuple[int, float | None], ...]
    converged: tuple[int, ...]
    streak: int
    switches: int
    evaluations: int
    rejected: int
    model: WienerModel | None
    se: tuple[float, ...] | None
    sigma2: float | None

    def estimate_fields(self) -> dict[str, Any]:
        """The fields of an estimate message (``Estimate.to_dict`` keys) that the search
        replaces once it has a model: ``delay, a, b, gamma, sigma2, se_a, se_b, se_gamma``
        of the reported delay's maximiser, plus every ``delay_*`` field of :meth:`to_dict`
        (only those before the first model)."""
        out = {k: v for k, v in self.to_dict().items() if k.startswith("delay")}
        m = self.model
        if m is not None:
            na, nb = m.na, m.nb
            se: list[float | None] = list(self.se) if self.se is not None else [None] * (na + nb + m.r)
            out.update({"a": m.a.tolist(), "b": m.b.tolist(), "gamma": m.gamma.tolist(),
                        "sigma2": self.sigma2 if self.sigma2 is not None and math.isfinite(self.sigma2) else None,
                        "se_a": se[:na], "se_b": se[na : na + nb], "se_gamma": [se[na + nb], 0.0] + se[na + nb + 1 :]})
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-able fields (``json.dumps(..., allow_nan=False)`` safe); the model as its JSON dict."""
        return {
            "n": self.n, "delay": self.delay, "delay_leader": self.leader,
            "delay_loglik": {str(nk): (ll if ll is not None and math.isfinite(ll) else None) for nk, ll in self.loglik},
            "delay_converged": list(self.converged), "delay_streak": self.streak, "delay_switches": self.switches, "delay_evaluations": self.evaluations,
            "rejected": self.rejected,
            "model": None if self.model is None else self.model.to_dict(),
        }


# ------------------------------------------------------------- compiled sample path
#: :func:`_take_rows` consumed every sample
_END = 0
#: the sample before the returned index completed a block
_BLOCK = 1


def _accumulate_row(acc: np.ndarray, v: np.ndarray, lam: float) -> None:
    """``acc <- lambda acc + v v^T`` on the upper triangle (``b >= a``): after a block's ``m``
    rows ``acc = sum_k lambda^(m-1-k) v_k v_k^T``, the block's part of ``S``."""
    D = v.size
    if lam != 1.0:
        for a in range(D):
            row = acc[a]
            for b in range(a, D):
                row[b] = lam * row[b]
    for a in range(D):
        va = v[a]
        row = acc[a]
        for b in range(a, D):
            row[b] += va * v[b]


def _reaccumulate_rows(acc: np.ndarray, V: np.ndarray, m: int, lam: float) -> None:
    """``acc`` of the first ``m`` rows of ``V`` anew, in their order (a restored state): the
    same bits as row by row."""
    D = acc.shape[0]
    for a in range(D):
        for b in range(D):
            acc[a, b] = 0.0
    for k in range(m):
        _accumulate_row(acc, V[k], lam)


def _take_rows(us: np.ndarray, ys: np.ndarray, i0: int, fill: int, m: int, lag: np.ndarray, V: np.ndarray,
               acc: np.ndarray, lam: float, umax: float, ylim: float, dims: np.ndarray
               ) -> tuple[int, int, int, int, int, int]:
    """Samples ``us[i0:], ys[i0:]`` until the end or the sample that completes a block: what
    :meth:`DelaySearch._take_reference` does sample after sample (validity, the lags, the row
    ``v_i`` into ``V[m]``), each row added to the block's sums ``acc`` (:func:`_accumulate_row`).

    ``dims = [na, r, lo, nu, n0, block]``; ``lag = [y_i^0..y_i^r, .., y_{i-na}^r, u_i..u_{i-nu+1}]``.
    Returns ``(i, event, fill, m, valid samples taken, rejected)``; ``event`` is ``_BLOCK`` when
    the sample before ``i`` completed a block, else ``_END``."""
    na, r, lo, nu, n0, block = dims[0], dims[1], dims[2], dims[3], dims[4], dims[5]
    R1 = r + 1
    P = (na + 1) * R1
    De = V.shape[1]
    taken = 0
    rejected = 0
    i = i0
    while i < us.size:
        u = us[i]
        y = ys[i]
        i += 1
        if not (abs(u) <= umax and abs(y) <= ylim):
            rejected += 1
            fill = 0
            for k in range(lag.size):
                lag[k] = 0.0
            continue
        taken += 1
        for k in range(P - 1, R1 - 1, -1):
            lag[k] = lag[k - R1]
        lag[0] = 1.0
        for j in range(1, R1):
            lag[j] = lag[j - 1] * y
        for t in range(P + nu - 1, P, -1):
            lag[t] = lag[t - 1]
        lag[P] = u
        if fill >= n0:
            row = V[m]
            for a in range(P):
                row[a] = lag[a]
            for t in range(De - P):
                row[P + t] = lag[P + lo + t]
            _accumulate_row(acc, row, lam)
            m += 1
            if m == block:
                return i, _BLOCK, fill + 1, m, taken, rejected
        fill += 1
    return i, _END, fill, m, taken, rejected


def _fold_rows(acc: np.ndarray, S: np.ndarray, decay: float, V: np.ndarray, m: int, wt: np.ndarray,
               hn: np.ndarray, hs: np.ndarray, origin: float, delta: float
               ) -> tuple[np.ndarray, bool, np.ndarray, np.ndarray]:
    """A block into the statistics: ``S <- decay S + acc`` (``acc`` from :func:`_accumulate_row`,
    mirrored to the lower triangle) and, when every output ``y_i = V[i, 1]`` of its ``m`` rows
    falls in the histogram's bins, its counts and sums with the weights ``wt``
    (``OutputHistogram.add``: the same sums as ``numpy.bincount``'s, as
    :func:`~online_wiener.kernels._fold`).  Returns ``(S, in_range, counts, sums)``."""
    D = S.shape[0]
    S2 = np.empty((D, D))
    for a in range(D):
        for b in range(a, D):
            v = decay * S[a, b] + acc[a, b]
            S2[a, b] = v
            S2[b, a] = v
    Y = np.empty(m)
    for i in range(m):
        Y[i] = V[i, 1]
    inside, n2, s2 = _histogram_fold(Y, wt, m, decay, hn, hs, origin, delta)
    return S2, inside, n2, s2


def _ls_solve(S: np.ndarray, reg: np.ndarray, col: int) -> np.ndarray:
    """The least-squares start's normal equations ``S[reg, reg] beta = S[reg, col]`` by the
    minimum-norm eigen-solve of :func:`~online_wiener.linalg.solve_psd` (eigenvalues below
    ``1e-13`` of the largest dropped), compiled (:func:`~online_wiener.kernels._psd_solve`).
    The normal equations of the output powers are ill-conditioned: a Cholesky solve, 50 times
    cheaper, gives other starting points in the directions the eigen-solve drops, and the
    iterations from them take longer on the first blocks."""
    q = reg.size
    M = np.empty((q, q))
    rhs = np.empty(q)
    for a in range(q):
        rhs[a] = S[reg[a], col]
        for b in range(q):
            M[a, b] = S[reg[a], reg[b]]
    return _psd_solve(M, rhs)


@functools.lru_cache(maxsize=1)
def _sample_kernels() -> tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any], Callable[..., Any]]:
    """The compiled ``(take, reaccumulate, fold, ls_solve)`` of the sample path and the
    least-squares start (numba required)."""
    k = kernels.compile_functions((_accumulate_row, _reaccumulate_rows, _take_rows, kernels._histogram_fold, _fold_rows,
                                   kernels._psd_solve, _ls_solve))
    return k["_take_rows"], k["_reaccumulate_rows"], k["_fold_rows"], k["_ls_solve"]


@kernels.once_per_process
def _warm_up() -> None:
    """Bring the compiled kernels of the search into the process before its first sample (else
    the first sample waits 0.1-0.3 s for numba's cache): a short search on simulated data through
    the row path, the block step, the start and the Newton phases, and a state round trip.  Once
    per process; the constructor calls it on the compiled path."""
    from ..systems import generate, paper_system  # noqa: PLC0415 - the online layer's own imports, at first use

    d = generate(paper_system(), 700, 0.025, seed=0, delay=2)
    search = DelaySearch(2, 2, 5, lo=1, hi=3, block=50, forgetting=0.999)
    search.update_many(d.u[:400], d.y[:400])
    for i in range(400, 700):
        search.update(d.u[i], d.y[i])
    DelaySearch.from_state_dict(search.state_dict()).update_many(d.u[:60], d.y[:60])


class DelaySearch:
    """Candidates ``nk = lo..hi`` of the input delay on one shared statistic (module notes).

    Parameters
    ----------
    na, nb, r : int
        Orders of ``A``, ``B`` and ``g`` (all >= 1), the same for every candidate.
    lo, hi : int
        The delays searched, ``0 <= lo <= hi``.
    start : int, optional
        The delay reported before the evidence says otherwise (default ``lo``).
    forgetting : float
        Exponential forgetting of the statistics (``0 < lambda <= 1``), per sample.
    block : int
        Rows per block (statistic update, Newton iterations, evaluation).

    Notes
    -----
    Does no I/O and starts no threads.  The same samples give bit-identical choices through
    :meth:`update`, :meth:`update_many` (in any split) or after a :meth:`state_dict` round trip,
    on the compiled path and on the numpy reference alike (the two agree within rounding).
    """

    #: log-likelihood ratio by which a candidate must beat the current delay
    MARGIN = 8.0
    #: consecutive evaluations with that lead before the reported delay changes
    CONFIRM = 3
    #: Newton decrement at which a candidate's iterations stop
    DEC_STOP = 1e-10
    #: most Newton steps of a candidate per block (then it counts as not converged until the next)
    MAX_STEPS = 40
    #: Newton decrement below which a valid step is taken whole
    DEC_TRUST = 1e-4
    #: blocks between looks at the least-squares start (taken if better by 1 in log-likelihood)
    RESTART_EVERY = 20
    #: points of a line search (halvings of the step) before a step fails, and per sample (two:
    #: steps of the wrong delays often end near ``g' = 0`` and need halvings; with one the
    #: iterations of a block of 100 rows do not all converge)
    MAX_TRIES = 40
    SEARCH_TRIES = 2
    #: pivot test of the compiled Newton solve (the refinement's)
    PD_TOL = LikelihoodRefiner.PD_TOL

    def __init__(self, na: int, nb: int, r: int, lo: int, hi: int, *, start: int | None = None,
                 forgetting: float = 1.0, block: int = 100) -> None:
        for name, v in (("na", na), ("nb", nb), ("r", r), ("block", block)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
        for name, v in (("lo", lo), ("hi", hi)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"delay {name} must be an integer >= 0, got {v!r}")
        if hi < lo:
            raise ConfigError(f"delay range {lo}..{hi} is empty")
        start = lo if start is None else start
        if not isinstance(start, (int, np.integer)) or isinstance(start, bool) or not lo <= start <= hi:
            raise ConfigError(f"start delay must be an integer in {lo}..{hi}, got {start!r}")
        if not (isinstance(forgetting, (int, float)) and 0.0 < float(forgetting) <= 1.0):
            raise ConfigError(f"forgetting must be in (0, 1], got {forgetting!r}")
        self.na, self.nb, self.r = int(na), int(nb), int(r)
        self.lo, self.hi, self.start = int(lo), int(hi), int(start)
        self.forgetting, self.block = float(forgetting), int(block)
        self._P = (self.na + 1) * (self.r + 1)  # output powers in v
        self._nu = self.hi + self.nb  # inputs kept: u_i .. u_{i-hi-nb+1}
        self._De = self._P + self.hi - self.lo + self.nb
        self._n0 = max(self.na, self.hi + self.nb - 1)
        self._ylim = _MAX_ABS ** (1.0 / self.r)
        # the refinement's kernels and the compiled sample path (online_wiener.kernels)
        self._k = None if kernels.name() == "numpy" else kernels.compiled()
        self._rows = None if self._k is None else _sample_kernels()
        self._dims = np.array([self.na, self.r, self.lo, self._nu, self._n0, self.block], dtype=np.int64)
        self._u1, self._y1 = np.zeros(1), np.zeros(1)  # one sample of update() for the compiled path
        self.reset()
        if self._k is not None:
            _warm_up()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to a new search (options kept)."""
        P, nb = self._P, self.nb
        self._n = 0
        self._rejected = 0
        self._blocks = 0
        self._evaluations = 0
        self._switches = 0
        self._streak = 0
        self._leader: int | None = None
        self._delay = self.start
        self._loglik: dict[int, float | None] = {nk: None for nk in self.delays}
        self._converged: dict[int, bool] = {nk: False for nk in self.delays}
        self._se: list[float] | None = None  # of the reported model
        self._sigma2: float | None = None
        self._V = np.zeros((self.block, self._De))
        self._acc = np.zeros((self._De, self._De))  # the block's sums (compiled path, upper triangle)
        self._m = 0
        self.S = np.zeros((self._De, self._De))
        self.Nw = 0.0
        self.hist = OutputHistogram()
        self._cands = [_Candidate(nk, np.concatenate((np.arange(P), P + (nk - self.lo) + np.arange(nb))),
                                  self.na + self.nb + self.r) for nk in self.delays]
        self._subs: dict[int, np.ndarray] = {}
        self._lag = np.zeros(self._P + self._nu)
        self._fill = 0
        self._tuples()

    def restart_lags(self) -> None:
        """Forget the past samples (a gap): rows resume ``max(na, hi + nb - 1)`` samples later."""
        self._fill = 0
        self._lag[:] = 0.0  # y_i^0..y_i^r .. y_{i-na}^r, then u_i .. u_{i-hi-nb+1}

    @property
    def delays(self) -> range:
        """The candidate delays."""
        return range(self.lo, self.hi + 1)

    # ----------------------------------------------------------------- update
    def update(self, u: float, y: float) -> DelayChoice:
        """Take sample ``i`` (``u_i``, ``y_i``); return the choice.  A non-finite sample, or one
        with ``|u|`` or ``|y|^r`` above 1e150, is rejected (counted) and restarts the lags."""
        try:
            uf, yf = float(u), float(y)
        except (TypeError, ValueError):
            uf = yf = math.nan
        if isinstance(u, (str, bytes, bool, np.bool_)) or isinstance(y, (str, bytes, bool, np.bool_)):
            uf = math.nan
        if self._rows is None:
            self._take(uf, yf)
        else:
            self._u1[0], self._y1[0] = uf, yf
            self._run(self._u1, self._y1)
        return self.choice()

    def update_many(self, u: Iterable[float], y: Iterable[float]) -> DelayChoice | None:
        """Take a sequence of samples (bit-identical to :meth:`update` on each: a sample that is
        not a number is rejected); ``None`` for empty input.

        Raises
        ------
        DataError
            If ``u`` and ``y`` differ in length (nothing is taken).
        """
        ua, ya = np.asarray(u), np.asarray(y)
        if ua.dtype.kind in "fiu" and ya.dtype.kind in "fiu":
            uv, yv = ua.astype(float).reshape(-1), ya.astype(float).reshape(-1)
            if uv.size != yv.size:
                raise DataError(f"u and y differ in length ({uv.size} vs {yv.size})")
            if not uv.size:
                return None
            if self._rows is None:
                for uf, yf in zip(uv.tolist(), yv.tolist()):
                    self._take(uf, yf)
            else:
                self._run(uv, yv)
            return self.choice()
        us = ua.reshape(-1).tolist() if isinstance(u, np.ndarray) else list(u)
        ys = ya.reshape(-1).tolist() if isinstance(y, np.ndarray) else list(y)
        if len(us) != len(ys):
            raise DataError(f"u and y differ in length ({len(us)} vs {len(ys)})")
        if not us:
            return None
        for ui, yi in zip(us, ys):
            self.update(ui, yi)
        return self.choice()

    def _run(self, us: np.ndarray, ys: np.ndarray) -> None:
        """The compiled path: the rows of a run of samples (:func:`_take_rows`, which stops after
        a sample that completes a block), then the candidates' phases of the samples it took
        (they do not depend on the rows of the unfinished block), then the block's end."""
        assert self._rows is not None
        take = self._rows[0]
        i = 0
        while i < us.size:
            i, event, self._fill, self._m, taken, rejected = take(
                us, ys, i, self._fill, self._m, self._lag, self._V, self._acc, self.forgetting, _MAX_ABS,
                self._ylim, self._dims)
            self._n += taken
            self._rejected += rejected
            self._advance(taken)
            if event == _BLOCK:
                self._end_block()

    def _take(self, u: float, y: float) -> None:
        """The numpy reference of one sample: validity, the candidates' phases, the lags, the row."""
        if not (abs(u) <= _MAX_ABS and abs(y) <= self._ylim):
            self._rejected += 1
            self.restart_lags()
            return
        self._advance(1)
        P, R1, lag = self._P, self.r + 1, self._lag
        yp = [1.0] * R1
        for j in range(1, R1):
            yp[j] = yp[j - 1] * y
        lag[R1:P] = lag[: P - R1].copy()
        lag[:R1] = yp
        lag[P + 1 :] = lag[P : P + self._nu - 1].copy()
        lag[P] = u
        self._n += 1
        if self._fill >= self._n0:
            row = self._V[self._m]
            row[:P] = lag[:P]
            row[P:] = lag[P + self.lo :]
            self._m += 1
            if self._m == self.block:
                self._end_block()
        self._fill += 1

    # ------------------------------------------------------------------ block
    def _end_block(self) -> None:
        """Evaluate the candidates on the statistics so far, fold the block in, start the iterations."""
        self._evaluate()
        m, h = self._m, self.hist
        decay, w = block_weights(self.forgetting, m)
        if self._rows is not None:
            wt = np.ones(m) if w is None else w
            self.S, inside, hn, hs = self._rows[2](self._acc, self.S, decay, self._V, m, wt, h.n, h.s, h.origin,
                                                   h.delta)
            self._acc[:] = 0.0
            if inside:
                h.n, h.s = hn, hs
            else:  # the first block, or outputs outside the bins: the histogram widens
                h.add(self._V[:m, 1].copy(), decay, w)
        else:
            V = self._V[:m]
            Vw = V if w is None else V * w[:, None]
            self.S = decay * self.S + Vw.T @ V
            h.add(V[:, 1].copy(), decay, w)  # column (k = 0, j = 1): y_i
        self.Nw = decay * self.Nw + (float(m) if w is None else float(w.sum()))
        self._m = 0
        self._blocks += 1
        self._subs = {}
        for c in self._cands:
            c.status = "iterating" if c.on else "idle"
            c.phase, c.steps, c.line, c.trials, c.best, c.view = "base", 0, None, [], None, None

    def _sub(self, c: _Candidate) -> np.ndarray:
        S = self._subs.get(c.nk)
        if S is None:
            S = self.S[np.ix_(c.idx, c.idx)]
            self._subs[c.nk] = S
        return S

    def _points(self) -> tuple[np.ndarray, np.ndarray]:
        return self.hist.points(self.r, self._k)

    def _loglik_of(self, c: _Candidate, phi: np.ndarray) -> float | None:
        na, nb, r = self.na, self.nb, self.r
        Yp, n = self._points()
        k = self._k
        if k is not None:
            ll = k.valid_loglik(phi, self._sub(c), self.Nw, Yp, n, na, nb, r)
            return None if math.isnan(ll) else ll
        if not (bool(np.all(np.isfinite(phi))) and is_stable(phi[:na])):
            return None
        return stats_loglik(phi, self._sub(c), self.Nw, Yp, n, na, nb, r)

    # ----------------------------------------------------------------- phases
    def _advance(self, k: int) -> None:
        """The phases of ``k`` samples: on each, one phase of every candidate with work."""
        cands = self._cands
        for _ in range(k):
            busy = False
            for c in cands:
                if c.phase != "done":
                    busy = True
                    self._phase(c)
            if not busy:
                return

    def _phase(self, c: _Candidate) -> None:
        """One phase of ``c``'s work on the statistics of the completed blocks (module notes):

        ``"base"``
            the log-likelihood of its iterate; then ``"start"`` on the first block, every
            ``RESTART_EVERY`` blocks and while it has no valid iterate, else ``"solve"``;
        ``"start"``
            the least-squares start (:meth:`_ls_points`): its two points (the direct ``gamma``,
            ``g(y) = y``);
        ``"trial"``
            the likelihood of one of them; after the last the most likely replaces the iterate
            when it gains 1 (:meth:`_started`);
        ``"solve"``
            the Newton quantities and direction of a damped Newton step (:meth:`_solve`);
        ``"search"``
            ``SEARCH_TRIES`` points of its line search (:meth:`_search`);
        ``"view"``
            the standard errors and ``sigma2`` of the converged maximiser (:meth:`_errors`).
        """
        phase = c.phase
        if phase == "search":
            self._search(c)
        elif phase == "solve":
            self._solve(c)
        elif phase == "base":
            c.base = self._loglik_of(c, c.phi) if c.on else None
            if not c.on or c.base is None or self._blocks % self.RESTART_EVERY == 0:
                c.phase = "start"
            else:
                c.phase = "solve"
        elif phase == "start":
            c.trials, c.best = self._ls_points(c), None
            if c.trials:
                c.phase = "trial"
            else:
                self._started(c)
        elif phase == "trial":
            phi = c.trials.pop(0)
            ll = self._loglik_of(c, phi)
            if ll is not None and (c.best is None or ll > c.best[1]):
                c.best = (phi, ll)
            if not c.trials:
                self._started(c)
        elif phase == "view":
            c.view = self._errors(c, c.phi)
            c.phase = "done"

    def _started(self, c: _Candidate) -> None:
        """The least-squares start replaces the iterate when valid and 1 more likely (or the
        iterate has none); the iterations begin (none without a valid iterate)."""
        best, c.best = c.best, None
        if best is not None and (c.base is None or best[1] > c.base + 1.0):
            c.phi, c.base, c.on = best[0], best[1], True
        if not c.on:
            c.status, c.phase = "idle", "done"
        elif c.base is None:
            c.status, c.phase = "failed", "done"
        else:
            c.status, c.phase = "iterating", "solve"

    def _ls_points(self, c: _Candidate) -> list[np.ndarray]:
        """Least squares of the transformed linear model (22) on the candidate's sub-block:
        ``y_i`` on the constant, ``y_{i-k}^j`` (``(k, j) != (0, 1)``, ``j >= 1``) and its inputs;
        the linear part with the direct ``gamma`` and with ``g(y) = y`` (none when not finite)."""
        na, nb, r = self.na, self.nb, self.r
        S = self._sub(c)
        R1 = r + 1
        reg = [0] + [k * R1 + j for k in range(na + 1) for j in range(1, R1) if (k, j) != (0, 1)]
        reg += list(range(self._P, self._P + nb))
        if self._rows is not None:
            beta = self._rows[3](S, np.array(reg, dtype=np.int64), 1)
        else:
            beta = solve_psd(S[np.ix_(reg, reg)], S[reg, 1])
        if not np.all(np.isfinite(beta)):
            return []
        coef = dict(zip(reg, beta.tolist()))
        a = np.array([-coef[m * R1 + 1] for m in range(1, na + 1)])
        if not is_stable(a):
            a, _ = stabilize(a)
        b = beta[-nb:]
        g0 = -coef[0] / (1.0 + float(a.sum())) if abs(1.0 + float(a.sum())) > 1e-12 else 0.0
        gam = np.array([-coef[j] for j in range(2, R1)])
        return [np.concatenate((a, b, [g0], g)) for g in (gam, np.zeros(r - 1))]

    def _solve(self, c: _Candidate) -> None:
        """The direction of a damped Newton step of ``c``: ``Hn^-1 grad`` where the negative
        Hessian ``Hn`` is positive definite, else the scoring direction ``H^-1 grad``; its
        Newton decrement ``grad^T step``.  The iterations fail when it is not finite."""
        Yp, n = self._points()
        # no cut at the boundary g' = 0 (to_boundary = inf): the line search halves such steps
        line = ascent_step(self._k, c.phi, self._sub(c), self.Nw, Yp, n, self.na, self.nb, self.r, self.PD_TOL,
                           self.DEC_TRUST, math.inf)
        if line is None:
            c.steps += 1
            c.status, c.phase = "failed", "done"
            return
        c.line = (*line, 0)
        c.phase = "search"

    def _search(self, c: _Candidate) -> None:
        """``SEARCH_TRIES`` points of the line search of ``c``'s step: ``phi + step``, accepted when
        valid and, unless trusted, not less likely than ``phi``, else the step halved.  An
        accepted step with a decrement below ``DEC_STOP`` ends the iterations (converged), as do
        ``MAX_STEPS`` steps or ``MAX_TRIES`` points without an accepted one (failed)."""
        assert c.line is not None and c.base is not None
        step, dec, trust, tried = c.line
        tries = min(self.SEARCH_TRIES, self.MAX_TRIES - tried)
        found, cand, ll, step, trust = line_search(self._k, c.phi, step, c.base, trust, tries, self._sub(c), self.Nw,
                                                   self._points, self.na, self.nb, self.r,
                                                   lambda phi: self._loglik_of(c, phi))
        if found:
            c.phi, c.base, c.line = cand, ll, None
            c.steps += 1
            if dec < self.DEC_STOP:
                c.status, c.phase = "converged", "view"
            elif c.steps >= self.MAX_STEPS:
                c.status, c.phase = "failed", "done"
            else:
                c.phase = "solve"
        elif tried + tries >= self.MAX_TRIES:
            c.steps += 1
            c.line = None
            c.status, c.phase = "failed", "done"
        else:
            c.line = (step, dec, trust, tried + tries)

    def _evaluate(self) -> None:
        """The switching rule (module notes) on the candidates' converged maximisers."""
        if self._blocks == 0:
            return
        self._evaluations += 1
        for c in self._cands:
            self._loglik[c.nk] = c.base
            self._converged[c.nk] = c.status == "converged"
            if c.status == "converged":
                c.reported = c.phi.copy()
        valid = [(ll, nk) for nk, ll in self._loglik.items() if ll is not None and self._converged[nk]]
        if not valid:
            self._leader = None
            self._streak = 0
            self._tuples()
            return
        best_ll, leader = max(valid, key=lambda t: (t[0], -t[1]))  # ties: the smaller delay
        if leader != self._leader:
            self._streak = 0
        self._leader = leader
        cur = self._loglik[self._delay]
        if leader != self._delay and (cur is None or best_ll - cur > self.MARGIN):
            self._streak += 1
            if self._streak >= self.CONFIRM:
                self._delay = leader
                self._switches += 1
                self._streak = 0
        else:
            self._streak = 0
        c = self._cands[self._delay - self.lo]
        if self._converged[self._delay] and c.reported is not None:
            if c.view is None:  # converged on this sample: its view was due on the next
                c.view = self._errors(c, c.phi)
            self._se, self._sigma2 = c.view
        self._tuples()

    def _errors(self, c: _Candidate, phi: np.ndarray) -> tuple[list[float] | None, float]:
        """Standard errors (inverse information on the bin means; ``None`` when it is singular)
        and ``w^T S w / N`` of ``phi`` (compiled: :func:`~online_wiener.kernels._information_se`,
        the reference's inverse where it finds the information not positive definite)."""
        na, nb, r = self.na, self.nb, self.r
        S = self._sub(c)
        se: list[float] | None = None
        if self._k is not None:
            ok, se_k = self._k.information_se(phi, S, self.Nw, self.hist.n, self.hist.s, na, nb, r)
            if ok:
                se = se_k.tolist()
        if se is None:
            ybar, n = OutputHistogram.means(self.hist.n, self.hist.s)
            R = stats_information(phi, S, self.Nw, point_powers(ybar, r), n, na, nb, r)
            try:
                se = np.sqrt(np.abs(np.diagonal(np.linalg.inv(R)))).tolist()
            except np.linalg.LinAlgError:
                se = None
        if se is not None and not all(map(math.isfinite, se)):
            se = None
        wv, _ = w_of(phi, na, nb, r)
        return se, float(wv @ S @ wv) / self.Nw

    # --------------------------------------------------------------- snapshot
    def _tuples(self) -> None:
        """The evaluation's fields of the snapshot, made once per evaluation."""
        self._ll_t = tuple((nk, self._loglik[nk]) for nk in self.delays)
        self._conv_t = tuple(nk for nk in self.delays if self._converged[nk])
        self._se_t = None if self._se is None else tuple(self._se)
        self._model: tuple[np.ndarray, int, WienerModel] | None = None

    def choice(self) -> DelayChoice:
        """The current choice (immutable)."""
        c = self._cands[self._delay - self.lo]
        model = None
        p = c.reported
        if p is not None:
            cached = self._model
            if cached is not None and cached[0] is p and cached[1] == self._delay:
                model = cached[2]
            else:
                na, nb = self.na, self.nb
                model = WienerModel._trusted(p[:na], p[na : na + nb], gamma_of(p, na, nb),
                                             delay=self._delay)
                self._model = (p, self._delay, model)
        return DelayChoice(n=self._n, delay=self._delay, leader=self._leader, loglik=self._ll_t,
                           converged=self._conv_t, streak=self._streak, switches=self._switches,
                           evaluations=self._evaluations, rejected=self._rejected, model=model,
                           se=None if model is None else self._se_t, sigma2=None if model is None else self._sigma2)

    # ------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """JSON-able state; :meth:`from_state_dict` resumes bit-identically."""
        P, lag = self._P, self._lag
        return {
            "format": FORMAT, "version": VERSION,
            "orders": [self.na, self.nb, self.r], "delays": [self.lo, self.hi], "start": self.start,
            "forgetting": self.forgetting, "block": self.block,
            "counters": {"n": self._n, "rejected": self._rejected, "blocks": self._blocks,
                         "evaluations": self._evaluations, "switches": self._switches, "streak": self._streak,
                         "leader": self._leader, "delay": self._delay, "fill": self._fill},
            "loglik": [self._loglik[nk] for nk in self.delays],
            "converged": [self._converged[nk] for nk in self.delays],
            "se": self._se, "sigma2": self._sigma2,
            "lags": {"ypow": lag[:P].reshape(self.na + 1, self.r + 1).tolist(), "u": lag[P:].tolist()},
            "rows": {"m": self._m, "V": self._V[: self._m].tolist()},
            "S": self.S.tolist(), "Nw": self.Nw, "hist": self.hist.state_dict(),
            "candidates": [c.state_dict() for c in self._cands],
        }

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any]) -> "DelaySearch":
        """Rebuild a search from :meth:`state_dict` output (also of version 1, written before
        the candidates' phases: an iterating candidate goes on with a Newton direction).

        Raises
        ------
        ConfigError
            If the dict is not a state of this class.
        """
        try:
            if d.get("format") != FORMAT or int(d["version"]) not in (1, VERSION):
                raise ValueError("format or version")
            na, nb, r = (int(v) for v in d["orders"])
            lo, hi = (int(v) for v in d["delays"])
            s = cls(na, nb, r, lo, hi, start=int(d["start"]), forgetting=float(d["forgetting"]),
                    block=int(d["block"]))
            k = d["counters"]
            s._n, s._rejected, s._blocks = int(k["n"]), int(k["rejected"]), int(k["blocks"])
            s._evaluations, s._switches, s._streak = int(k["evaluations"]), int(k["switches"]), int(k["streak"])
            s._leader = None if k["leader"] is None else int(k["leader"])
            s._delay, s._fill = int(k["delay"]), int(k["fill"])
            if s._delay not in s.delays or (s._leader is not None and s._leader not in s.delays):
                raise ValueError("delay outside the range")
            lls = list(d["loglik"])
            if len(lls) != len(s.delays):
                raise ValueError("log-likelihoods of a wrong length")
            s._loglik = {nk: (None if ll is None else float(ll)) for nk, ll in zip(s.delays, lls)}
            conv = list(d["converged"])
            if len(conv) != len(s.delays):
                raise ValueError("convergence flags of a wrong length")
            s._converged = {nk: bool(v) for nk, v in zip(s.delays, conv)}
            s._se = None if d["se"] is None else [float(v) for v in array_from(d["se"], (na + nb + r,))]
            s._sigma2 = None if d["sigma2"] is None else float(d["sigma2"])
            ypow = d["lags"]["ypow"]
            if len(ypow) != na + 1:
                raise ValueError("output lags of a wrong length")
            s._lag[: s._P] = np.concatenate([array_from(p, (r + 1,)) for p in ypow])
            s._lag[s._P :] = array_from(d["lags"]["u"], (s._nu,))
            m = int(d["rows"]["m"])
            if not 0 <= m < s.block:
                raise ValueError(f"block row count {m} out of range")
            s._m = m
            if m:
                s._V[:m] = array_from(d["rows"]["V"], (m, s._De))
            if s._rows is not None:
                s._rows[1](s._acc, s._V, m, s.forgetting)
            s.S = array_from(d["S"], (s._De, s._De))
            s.Nw = float(d["Nw"])
            s.hist = OutputHistogram.from_state_dict(d["hist"])
            cands = d["candidates"]
            if len(cands) != len(s._cands):
                raise ValueError("candidates of a wrong count")
            for c, cd in zip(s._cands, cands):
                c.load(cd)
                c.base = s._loglik_of(c, c.phi) if c.on and c.phase != "base" else None  # the same bits
            s._tuples()
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ConfigError(f"not a DelaySearch state: {exc}") from None
        return s
