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

The switching rule
    After every block of ``block`` rows the statistics take the block and every candidate
    iterates, **one Newton step per sample**, until its Newton decrement is below ``DEC_STOP``
    (converged) or after ``MAX_STEPS`` steps (not converged this block).  At the end of the
    next block (a fixed sample: the decision never depends on when iterations happen to
    converge) the candidates are *evaluated*: ``L_nk`` is the log-likelihood of candidate
    ``nk``'s iterate, its maximum when it converged (a lower bound otherwise).  The *leader*
    is the converged candidate with the largest ``L`` (ties: the smaller delay).  The
    reported delay changes from the current ``d`` to the leader ``c`` when
    ``L_c - L_d > MARGIN`` (a likelihood ratio above ``e^MARGIN``; ``L_d = -inf`` before
    ``d`` has a valid start) in ``CONFIRM`` consecutive evaluations with the same leader;
    any other evaluation resets the count.  With the true delay the gap to a wrong one grows
    in proportion to the samples (the Kullback-Leibler rate of the wrong model: thousands
    after a few thousand samples at the paper's noise), so the switch comes once, within
    about ``CONFIRM + 1`` blocks of the first clear lead, and stays.  Between two delays that
    explain the data equally well (``b`` ending in a zero) the gap is a log-likelihood ratio
    of order 1 wandering with the noise: the margin keeps the output where it is instead of
    following the leader.  The reported model is the maximiser of the reported delay at the
    last evaluation in which it converged.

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

import math
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from ..errors import ConfigError, DataError
from ..likelihood import point_powers, stats_information, stats_loglik, stats_newton
from ..linalg import solve_psd
from ..model import WienerModel, is_stable, stabilize
from ..parametrisation import gamma_of, w_of
from .refiner import OutputHistogram
from .sums import array_from, block_weights

__all__ = ["DelaySearch", "DelayChoice"]

FORMAT = "online-wiener-delay-search"
VERSION = 1

#: Largest accepted magnitude of ``u`` and of ``y^r`` (as the identifier: the sums could overflow).
_MAX_ABS = 1e150


def _ascent(Hn: np.ndarray, H: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """Newton direction ``Hn^-1 grad`` when the negative Hessian ``Hn`` is positive definite
    (equilibrated eigenvalues above ``1e-10`` of the largest), else the scoring direction
    ``H^-1 grad`` (equilibrated eigen-solve; an ascent direction)."""
    d = np.sqrt(np.abs(np.diag(Hn)))
    if d.all():
        w, V = np.linalg.eigh(Hn / np.outer(d, d))
        if float(w[0]) > 1e-10 * float(w[-1]):
            return (V @ ((V.T @ (grad / d)) / w)) / d
    return solve_psd(H, grad)


class _Candidate:
    """One delay: its sub-block of the statistic, its iterate and its last converged maximiser."""

    def __init__(self, nk: int, idx: np.ndarray, n_par: int) -> None:
        self.nk = nk
        self.idx = idx
        self.phi = np.zeros(n_par)
        self.on = False
        self.status = "idle"  # "iterating", "converged", "failed", "idle" (no start yet)
        self.steps = 0  # Newton steps in this block
        self.base: float | None = None  # log-likelihood of phi on the current statistics
        self.reported: np.ndarray | None = None  # the maximiser of the last evaluation

    def state_dict(self) -> dict[str, Any]:
        return {"nk": self.nk, "phi": self.phi.tolist(), "on": self.on, "status": self.status, "steps": self.steps,
                "reported": None if self.reported is None else self.reported.tolist()}

    def load(self, d: Mapping[str, Any]) -> None:
        if int(d["nk"]) != self.nk:
            raise ValueError(f"candidate delay {d['nk']} where {self.nk} was expected")
        self.phi = array_from(d["phi"], self.phi.shape)
        self.on = bool(d["on"])
        self.status = str(d["status"])
        self.steps = int(d["steps"])
        if self.status not in ("idle", "iterating", "converged", "failed"):
            raise ValueError(f"unknown candidate status {self.status!r}")
        self.reported = None if d["reported"] is None else array_from(d["reported"], self.phi.shape)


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
    :meth:`update`, :meth:`update_many` (in any split) or after a :meth:`state_dict` round trip.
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
        self.reset()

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
        self._m = 0
        self.S = np.zeros((self._De, self._De))
        self.Nw = 0.0
        self.hist = OutputHistogram()
        self._cands = [_Candidate(nk, np.concatenate((np.arange(P), P + (nk - self.lo) + np.arange(nb))),
                                  self.na + self.nb + self.r) for nk in self.delays]
        self._subs: dict[int, np.ndarray] = {}
        self.restart_lags()

    def restart_lags(self) -> None:
        """Forget the past samples (a gap): rows resume ``max(na, hi + nb - 1)`` samples later."""
        self._fill = 0
        self._ypow: list[list[float]] = [[0.0] * (self.r + 1) for _ in range(self.na + 1)]  # y_i .. y_{i-na}
        self._u = [0.0] * self._nu  # u_i .. u_{i-hi-nb+1}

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
        self._take(uf, yf)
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
            us: list[Any] = ua.astype(float).reshape(-1).tolist()
            ys: list[Any] = ya.astype(float).reshape(-1).tolist()
            numeric = True
        else:
            us = ua.reshape(-1).tolist() if isinstance(u, np.ndarray) else list(u)
            ys = ya.reshape(-1).tolist() if isinstance(y, np.ndarray) else list(y)
            numeric = False
        if len(us) != len(ys):
            raise DataError(f"u and y differ in length ({len(us)} vs {len(ys)})")
        if not us:
            return None
        if numeric:
            for uf, yf in zip(us, ys):
                self._take(uf, yf)
        else:
            for ui, yi in zip(us, ys):
                self.update(ui, yi)
        return self.choice()

    def _take(self, u: float, y: float) -> None:
        if not (abs(u) <= _MAX_ABS and abs(y) <= self._ylim):
            self._rejected += 1
            self.restart_lags()
            return
        self._step()
        yp = [1.0] * (self.r + 1)
        for j in range(1, self.r + 1):
            yp[j] = yp[j - 1] * y
        self._ypow.pop()
        self._ypow.insert(0, yp)
        self._u.pop()
        self._u.insert(0, u)
        self._n += 1
        if self._fill >= self._n0:
            row = self._V[self._m]
            row[: self._P] = [v for p in self._ypow for v in p]
            row[self._P :] = self._u[self.lo :]
            self._m += 1
            if self._m == self.block:
                self._end_block()
        self._fill += 1

    # ------------------------------------------------------------------ block
    def _end_block(self) -> None:
        """Evaluate the candidates on the statistics so far, fold the block in, start the iterations."""
        self._evaluate()
        m, V = self._m, self._V[: self._m]
        decay, w = block_weights(self.forgetting, m)
        Vw = V if w is None else V * w[:, None]
        self.S = decay * self.S + Vw.T @ V
        self.Nw = decay * self.Nw + (float(m) if w is None else float(w.sum()))
        self.hist.add(V[:, 1].copy(), decay, w)  # column (k = 0, j = 1): y_i
        self._m = 0
        self._blocks += 1
        self._subs = {}
        restart = self._blocks % self.RESTART_EVERY == 0
        for c in self._cands:
            c.base = self._loglik_of(c, c.phi) if c.on else None
            if not c.on or restart or c.base is None:
                s = self._ls_start(c)
                if s is not None:
                    ls = self._loglik_of(c, s)
                    if ls is not None and (c.base is None or ls > c.base + 1.0):
                        c.phi, c.base, c.on = s, ls, True
            c.status = "iterating" if c.on else "idle"
            c.steps = 0

    def _sub(self, c: _Candidate) -> np.ndarray:
        S = self._subs.get(c.nk)
        if S is None:
            S = self.S[np.ix_(c.idx, c.idx)]
            self._subs[c.nk] = S
        return S

    def _loglik_of(self, c: _Candidate, phi: np.ndarray) -> float | None:
        na, nb, r = self.na, self.nb, self.r
        if not (bool(np.all(np.isfinite(phi))) and is_stable(phi[:na])):
            return None
        Yp, n = self.hist.points(r)
        return stats_loglik(phi, self._sub(c), self.Nw, Yp, n, na, nb, r)

    def _ls_start(self, c: _Candidate) -> np.ndarray | None:
        """Least squares of the transformed linear model (22) on the candidate's sub-block:
        ``y_i`` on the constant, ``y_{i-k}^j`` (``(k, j) != (0, 1)``, ``j >= 1``) and its inputs;
        the linear part with the direct ``gamma`` (or with ``g(y) = y`` when that is not valid)."""
        na, nb, r = self.na, self.nb, self.r
        S = self._sub(c)
        R1 = r + 1
        reg = [0] + [k * R1 + j for k in range(na + 1) for j in range(1, R1) if (k, j) != (0, 1)]
        reg += list(range(self._P, self._P + nb))
        beta = solve_psd(S[np.ix_(reg, reg)], S[reg, 1])
        if not np.all(np.isfinite(beta)):
            return None
        coef = dict(zip(reg, beta.tolist()))
        a = np.array([-coef[m * R1 + 1] for m in range(1, na + 1)])
        if not is_stable(a):
            a, _ = stabilize(a)
        b = beta[-nb:]
        g0 = -coef[0] / (1.0 + float(a.sum())) if abs(1.0 + float(a.sum())) > 1e-12 else 0.0
        gam = np.array([-coef[j] for j in range(2, R1)])
        best, best_ll = None, -math.inf
        for g in (gam, np.zeros(r - 1)):
            phi = np.concatenate((a, b, [g0], g))
            ll = self._loglik_of(c, phi)
            if ll is not None and ll > best_ll:
                best, best_ll = phi, ll
        return best

    def _step(self) -> None:
        """One Newton step of every candidate still iterating (at most ``MAX_STEPS`` per block)."""
        for c in self._cands:
            if c.status == "iterating":
                dec = self._newton(c)
                c.steps += 1
                if dec is None or (dec >= self.DEC_STOP and c.steps >= self.MAX_STEPS):
                    c.status = "failed"
                elif dec < self.DEC_STOP:
                    c.status = "converged"

    def _newton(self, c: _Candidate) -> float | None:
        """A damped Newton step of ``c`` (halved until valid and not lower); its Newton decrement."""
        na, nb, r = self.na, self.nb, self.r
        phi, base = c.phi, c.base
        if base is None:
            return None
        Yp, n = self.hist.points(r)
        grad, H, Hn = stats_newton(phi, self._sub(c), self.Nw, Yp, n, na, nb, r)
        if not (math.isfinite(float(grad.sum())) and math.isfinite(float(Hn.sum()))):
            return None
        step = _ascent(Hn, H, grad)
        dec = float(grad @ step)
        if not math.isfinite(dec):
            return None
        trust = dec < self.DEC_TRUST
        for _ in range(40):
            cand = phi + step
            ll = self._loglik_of(c, cand)
            if ll is not None and (trust or ll >= base):
                c.phi, c.base = cand, ll
                return dec
            step = 0.5 * step
            trust = False
        return None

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
            self._se, self._sigma2 = self._errors(c, c.reported)

    def _errors(self, c: _Candidate, phi: np.ndarray) -> tuple[list[float] | None, float]:
        """Standard errors (inverse information on the bin means; ``None`` when it is singular)
        and ``w^T S w / N`` of ``phi``."""
        na, nb, r = self.na, self.nb, self.r
        S = self._sub(c)
        ybar, n = OutputHistogram.means(self.hist.n, self.hist.s)
        R = stats_information(phi, S, self.Nw, point_powers(ybar, r), n, na, nb, r)
        se: list[float] | None
        try:
            se = np.sqrt(np.abs(np.diagonal(np.linalg.inv(R)))).tolist()
        except np.linalg.LinAlgError:
            se = None
        if se is not None and not all(map(math.isfinite, se)):
            se = None
        wv, _ = w_of(phi, na, nb, r)
        return se, float(wv @ S @ wv) / self.Nw

    # --------------------------------------------------------------- snapshot
    def choice(self) -> DelayChoice:
        """The current choice (immutable)."""
        c = self._cands[self._delay - self.lo]
        model = None
        if c.reported is not None:
            p = c.reported
            model = WienerModel(a=p[: self.na], b=p[self.na : self.na + self.nb], gamma=gamma_of(p, self.na, self.nb),
                                delay=self._delay)
        return DelayChoice(n=self._n, delay=self._delay, leader=self._leader,
                           loglik=tuple((nk, self._loglik[nk]) for nk in self.delays),
                           converged=tuple(nk for nk in self.delays if self._converged[nk]), streak=self._streak,
                           switches=self._switches, evaluations=self._evaluations, rejected=self._rejected,
                           model=model, se=None if model is None or self._se is None else tuple(self._se),
                           sigma2=None if model is None else self._sigma2)

    # ------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """JSON-able state; :meth:`from_state_dict` resumes bit-identically."""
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
            "lags": {"ypow": [list(p) for p in self._ypow], "u": list(self._u)},
            "rows": {"m": self._m, "V": self._V[: self._m].tolist()},
            "S": self.S.tolist(), "Nw": self.Nw, "hist": self.hist.state_dict(),
            "candidates": [c.state_dict() for c in self._cands],
        }

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any]) -> "DelaySearch":
        """Rebuild a search from :meth:`state_dict` output.

        Raises
        ------
        ConfigError
            If the dict is not a state of this class.
        """
        try:
            if d.get("format") != FORMAT or int(d["version"]) != VERSION:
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
            s._ypow = [[float(v) for v in array_from(p, (r + 1,))] for p in ypow]
            s._u = [float(v) for v in array_from(d["lags"]["u"], (s._nu,))]
            m = int(d["rows"]["m"])
            if not 0 <= m < s.block:
                raise ValueError(f"block row count {m} out of range")
            s._m = m
            if m:
                s._V[:m] = array_from(d["rows"]["V"], (m, s._De))
            s.S = array_from(d["S"], (s._De, s._De))
            s.Nw = float(d["Nw"])
            s.hist = OutputHistogram.from_state_dict(d["hist"])
            cands = d["candidates"]
            if len(cands) != len(s._cands):
                raise ValueError("candidates of a wrong count")
            for c, cd in zip(s._cands, cands):
                c.load(cd)
                c.base = s._loglik_of(c, c.phi) if c.on else None  # recomputed to the same bits
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ConfigError(f"not a DelaySearch state: {exc}") from None
        return s
