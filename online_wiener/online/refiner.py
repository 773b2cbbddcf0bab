"""Exact-likelihood refinement of the online estimate (``refine="ml"``).

The exact log-likelihood (``docs/paper-notes.md``, "The likelihood"), with ``sigma``
profiled out, is ``-N/2 log(sum e_i^2 / N) + sum log g'(y_i)`` with
``e_i = A(q) g(y_i) - B(q) u_i``.  ``e_i = w(phi)^T v_i`` with ``v_i`` the lagged output
powers ``y_{i-k}^j`` and inputs ``u_{i-m}``, and ``w`` bilinear in
``phi = (a, b, gamma_0, gamma_2..r)`` (:mod:`online_wiener.parametrisation`), so
``sum e_i^2 = w^T S w`` with the fixed-size sufficient statistic ``S = sum v_i v_i^T``:
exact for every ``phi``.  ``sum log g'(y_i)`` is evaluated on a histogram of the outputs
(:class:`OutputHistogram`).  The formulas are those of :mod:`online_wiener.likelihood`
(``stats_loglik``, ``stats_scoring``, ``stats_information``, ``stats_newton``), evaluated by the
compiled kernels of :mod:`online_wiener.kernels` when numba is installed (the numpy functions
otherwise; the kernel in use is part of the numeric platform).

After every block the statistics take the block (:meth:`LikelihoodRefiner.add_block`,
O(m D^2) with ``D = (na+1)(r+1) + nb``), and damped scoring steps maximise the likelihood
from the current estimate, **one step per sample** over the next samples
(:meth:`LikelihoodRefiner.step`) until the Newton decrement is below ``DEC_STOP``: no call
does the work of all the steps.  So the refined estimate at sample ``i`` is the iterate on
the statistics of the blocks completed before ``i``, after the steps taken since; once
converged (typically 4-6 samples after a block) it is their maximiser.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from .. import kernels
from ..likelihood import point_powers, stats_information, stats_loglik, stats_newton
from ..linalg import solve_psd
from ..model import WienerModel, is_stable
from ..parametrisation import w_size

__all__ = ["OutputHistogram", "LikelihoodRefiner", "RefinedView"]

_LEGACY: Any = object()  # a state entry written before it existed


class OutputHistogram:
    """Counts and sums of the outputs in ``BINS`` equal bins, for ``sum log g'(y_i)``.

    The bins widen by merging pairs when the data leave their range (the old range is
    kept in the half towards the data).  Arrays are replaced, never changed in place,
    so a snapshot may hold them.
    """

    #: histogram bins of the output for the log-Jacobian term of the likelihood
    BINS = 4096
    #: points and weight of the barrier that keeps ``g' > 0`` between the data
    GRID = 256
    BARRIER = 1e-3

    def __init__(self) -> None:
        self.n = np.zeros(self.BINS)
        self.s = np.zeros(self.BINS)
        self.delta = 0.0
        self.origin = 0.0
        self._pts: tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None

    def add(self, Y: np.ndarray, decay: float, w: np.ndarray | None) -> None:
        """Fold the outputs ``Y`` (weights ``w``, ``None`` for ones) in after decaying by ``decay``."""
        B = self.BINS
        if self.delta == 0.0:
            lo, hi = float(Y.min()), float(Y.max())
            width = max(hi - lo, 1e-3 * max(1.0, abs(lo), abs(hi))) * 4.0
            self.delta = width / B
            self.origin = 0.5 * (lo + hi) - 0.5 * width
        while True:
            idx = np.floor((Y - self.origin) / self.delta)
            lo_i, hi_i = float(idx.min()), float(idx.max())
            if lo_i >= 0 and hi_i < B:
                break
            n, s1 = self.n, self.s
            if lo_i < 0:
                self.origin -= B * self.delta
                n = np.concatenate((np.zeros(B), n))
                s1 = np.concatenate((np.zeros(B), s1))
            else:
                n = np.concatenate((n, np.zeros(B)))
                s1 = np.concatenate((s1, np.zeros(B)))
            self.n = n.reshape(B, 2).sum(axis=1)
            self.s = s1.reshape(B, 2).sum(axis=1)
            self.delta *= 2.0
        idx = idx.astype(np.intp)
        wt = np.ones(Y.size) if w is None else w
        self.n = decay * self.n + np.bincount(idx, weights=wt, minlength=B)
        self.s = decay * self.s + np.bincount(idx, weights=wt * Y, minlength=B)

    @staticmethod
    def means(n_all: np.ndarray, s_all: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Means and counts of the occupied bins."""
        mask = n_all > 0
        n = n_all[mask]
        return s_all[mask] / n, n

    def points(self, r: int) -> tuple[np.ndarray, np.ndarray]:
        """Where ``log g'`` is summed, as their powers up to ``r - 1``
        (:func:`~online_wiener.likelihood.point_powers`) and weights: the bin means (weights:
        their counts) and a grid over their range with a tiny weight.

        The grid is a log barrier: it keeps ``g`` monotone on the whole interval of the data,
        also in gaps without data (the paper's ``g' = (y - 1)^4`` leaves one around ``y = 1``),
        at a cost of ``GRID * BARRIER`` samples' worth of weight.  Computed once per histogram.
        """
        cached = self._pts
        if cached is not None and cached[0] is self.n and cached[1] is self.s:
            return cached[2]
        ybar, n = self.means(self.n, self.s)
        grid = np.linspace(ybar[0], ybar[-1], self.GRID)
        pts = point_powers(np.concatenate((ybar, grid)), r), np.concatenate((n, np.full(grid.size, self.BARRIER)))
        self._pts = (self.n, self.s, pts)
        return pts

    def state_dict(self) -> dict[str, Any]:
        return {"n": self.n.tolist(), "s": self.s.tolist(), "delta": self.delta, "origin": self.origin}

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any]) -> "OutputHistogram":
        h = cls()
        h.n = np.array(d["n"], dtype=float).reshape(cls.BINS)
        h.s = np.array(d["s"], dtype=float).reshape(cls.BINS)
        h.delta, h.origin = float(d["delta"]), float(d["origin"])
        return h


@dataclass(frozen=True, slots=True)
class RefinedView:
    """The published estimate of the refinement: the maximiser ``phi``, the statistics it
    maximises and its standard errors ``se`` (computed once, when it is published: reading an
    estimate costs no solve)."""

    phi: np.ndarray
    S: np.ndarray
    hn: np.ndarray
    hs: np.ndarray
    Nw: float
    se: np.ndarray
    _models: dict[int, WienerModel] = field(default_factory=dict, repr=False, compare=False)

    def model(self, na: int, nb: int, delay: int) -> WienerModel:
        """The :class:`~online_wiener.model.WienerModel` of ``phi`` with input delay ``delay``,
        made once per view and shared by every snapshot that holds it (it is immutable): a
        controller reading ``est.model`` every sample pays for it once per publication."""
        model = self._models.get(delay)
        if model is None:
            k = na + nb
            phi = self.phi
            gamma = np.concatenate((phi[k : k + 1], [1.0], phi[k + 1 :]))
            model = self._models[delay] = WienerModel._trusted(phi[:na].copy(), phi[na:k].copy(), gamma, delay=delay)
        return model

    @classmethod
    def of(cls, phi: np.ndarray, S: np.ndarray, hn: np.ndarray, hs: np.ndarray, Nw: float, na: int, nb: int,
           r: int, newton: Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None) -> "RefinedView":
        """The view of ``phi`` on the statistics, with ``se = sqrt(diag(R^-1))`` (``R``: their
        information on ``phi``; with ``newton``, a compiled
        :func:`~online_wiener.likelihood.stats_newton`, its scoring metric, the same formula)."""
        ybar, n = OutputHistogram.means(hn, hs)
        if newton is None:
            R = stats_information(phi, S, Nw, point_powers(ybar, r), n, na, nb, r)
        else:
            R = newton(phi, S, Nw, point_powers(ybar, r), n, na, nb, r)[1]
        try:
            se = np.sqrt(np.abs(np.diagonal(np.linalg.inv(R))))
        except np.linalg.LinAlgError:
            se = np.full(R.shape[0], np.inf)
        phi = phi.copy()
        phi.setflags(write=False)
        se.setflags(write=False)
        return cls(phi, S, hn, hs, Nw, se)


def _newton_step(Hn: np.ndarray, grad: np.ndarray) -> np.ndarray | None:
    """``Hn^-1 grad`` (equilibrated eigen-solve) when the negative Hessian ``Hn`` is positive
    definite (its equilibrated eigenvalues above ``1e-10`` of the largest), else ``None``."""
    d = np.sqrt(np.abs(np.diag(Hn)))
    if not d.all():
        return None
    w, V = np.linalg.eigh(Hn / np.outer(d, d))
    if not float(w[0]) > 1e-10 * float(w[-1]):
        return None
    return (V @ ((V.T @ (grad / d)) / w)) / d


class LikelihoodRefiner:
    """Maximises the exact likelihood on sufficient statistics after every block.

    A step that lowers the likelihood, makes ``g' <= 0`` at a data point (bin mean) or
    ``A`` unstable is halved, never accepted; the histogram's grid barrier keeps ``g' > 0``
    also between the data.  When new data fall where the current ``g' <= 0``, the
    coefficients ``gamma_2..r`` are scaled towards ``g(y) = y`` just enough to be monotone
    on them again.  The first steps (and a restart every ``RESTART_EVERY`` blocks) start from
    the best of the current estimate and the candidates the identifier offers (the Stage II
    model, the LS linear part with ``g(y) = y``).
    """

    #: blocks between looks at the identifier's candidate starting points
    RESTART_EVERY = 20
    #: log-likelihood a candidate must gain over the current maximum to replace it
    SWITCH_MARGIN = 1.0
    #: Newton decrement below which a valid step is taken whole (no likelihood comparison)
    DEC_TRUST = 1e-4
    #: Newton decrement at which the iterations of a block stop (steps of 1e-6 standard errors;
    #: the remaining error after the last one is far smaller)
    DEC_STOP = 1e-12
    #: fraction of the way to ``g' = 0`` a step may go
    TO_BOUNDARY = 0.9
    #: most scoring steps per block
    MAX_STEPS = 40

    def __init__(self, na: int, nb: int, r: int) -> None:
        self.na, self.nb, self.r = na, nb, r
        self.on = False
        self.blocks = 0
        self.phi = np.zeros(na + nb + r)
        D = w_size(na, nb, r)
        self.S = np.zeros((D, D))
        self.Nw = 0.0
        self.hist = OutputHistogram()
        self.pending = False  # scoring steps due on the statistics of the completed blocks
        self.steps = 0        # samples since the last block
        self.status = "iterating"  # of this block's iterations: "iterating", "converged", "failed"
        self.reported: RefinedView | None = None
        # (phi, S, histogram counts, log-likelihood) of the last accepted step: a pure function
        # of the state, kept to save its evaluation (not saved: recomputed to the same bits)
        self._accepted: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None
        # the kernels of the likelihood and its Newton quantities (online_wiener.kernels)
        self._compiled = None if kernels.name() == "numpy" else kernels.compiled()

    def view(self) -> RefinedView | None:
        """The estimate reported: the maximiser of the last block whose iterations converged
        (``None`` before the first)."""
        return self.reported

    def _statistic_rows(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """``v_i`` (module notes) from the Stage I rows (22) and outputs of a block."""
        na, nb, r = self.na, self.nb, self.r
        m = Y.size
        k0 = na + nb + 1
        V = np.empty((m, w_size(na, nb, r)))
        Pw = V[:, : (na + 1) * (r + 1)].reshape(m, na + 1, r + 1)  # y_{i-k}^j
        Pw[:, :, 0] = 1.0
        Pw[:, 0, 1] = Y
        Pw[:, 1:, 1] = -X[:, :na]
        for j in range(2, r + 1):
            Pw[:, :, j] = -X[:, k0 + (j - 2) * (na + 1) : k0 + (j - 1) * (na + 1)]
        V[:, (na + 1) * (r + 1) :] = X[:, na : na + nb]
        return V

    def add_block(self, X: np.ndarray, Y: np.ndarray, decay: float, w: np.ndarray | None,
                  starts: Callable[[], list[np.ndarray]]) -> None:
        """Fold a completed block in and choose where the scoring steps (:meth:`step`) start;
        ``starts()`` gives the candidate starting points other than the current estimate."""
        self._publish()  # the previous block's iterations end here at the latest
        V = self._statistic_rows(X, Y)
        Vw = V if w is None else V * w[:, None]
        self.S = decay * self.S + Vw.T @ V
        self.Nw = decay * self.Nw + (float(Y.size) if w is None else float(w.sum()))
        self.hist.add(Y, decay, w)
        self.blocks += 1
        if not self.on:
            start = self._best(starts(), -math.inf)
            if start is None:
                return
            self.phi, self.on = start, True
        elif self.blocks % self.RESTART_EVERY == 0:
            here = self.loglik(self.phi)
            start = self._best(starts(), -math.inf if here is None else here + self.SWITCH_MARGIN)
            if start is not None:
                self.phi = start
        self.pending, self.steps, self.status = True, 0, "iterating"

    def _view(self, phi: np.ndarray, S: np.ndarray, hn: np.ndarray, hs: np.ndarray, Nw: float) -> RefinedView:
        return RefinedView.of(phi, S, hn, hs, Nw, self.na, self.nb, self.r,
                              None if self._compiled is None else self._compiled[1])

    def _best(self, cands: list[np.ndarray], floor: float) -> np.ndarray | None:
        """The most likely of ``cands`` if its log-likelihood exceeds ``floor``, else ``None``."""
        start, best = None, floor
        for phi in cands:
            ll = self.loglik(phi)
            if ll is not None and ll > best:
                start, best = phi, ll
        return start

    def step(self) -> None:
        """One sample's share of the refinement work (the identifier calls it on every sample
        while ``pending``): a scoring step towards the maximum of the statistics of the
        completed blocks until the Newton decrement ``g^T H^-1 g`` falls below ``DEC_STOP``,
        then nothing; ``MAX_STEPS`` samples after the statistics took the block the
        converged maximiser is published (:meth:`_publish`).  The first of these samples only
        evaluates the new statistics' histogram points and the likelihood the first step starts
        from (:meth:`_prepare`), so that no sample does that and a step.

        A converged iterate is the maximiser to far below its standard error, so it moves
        continuously with the data: no accept/reject decision is taken on a likelihood
        difference at the level of rounding.  An unconverged one depends on the path of the
        steps, and so on the last bits of the data: it is never published.  Publishing at a
        fixed sample (not when the iterations happen to converge) keeps the sample at which
        the reported estimate changes independent of the data's last bits too.
        """
        if self.steps == 0 and self.status == "iterating":
            self._prepare()
        elif self.status == "iterating":
            dec = self.newton()
            if dec is None:
                self.status = "failed"
            elif dec < self.DEC_STOP:
                self.status = "converged"
        self.steps += 1
        if self.steps >= self.MAX_STEPS:
            self._publish()

    def _prepare(self) -> None:
        """The histogram points of the new statistics and the likelihood of the iterate on
        them, kept for the first Newton step (a pure function of the state, so a restored
        refinement that recomputes it gets the same bits)."""
        ll = self.loglik(self.phi)
        if ll is not None:
            self._accepted = (self.phi, self.S, self.hist.n, ll)

    def _publish(self) -> None:
        """End of a block's iterations: the maximiser becomes the reported estimate if they
        converged (else the last one stays)."""
        if self.pending and self.status == "converged":
            self.reported = self._view(self.phi, self.S, self.hist.n, self.hist.s, self.Nw)
        self.pending = False

    def loglik(self, phi: np.ndarray) -> float | None:
        """Profile log-likelihood (up to a constant) on the statistics; ``None`` if invalid
        (not finite, ``A`` unstable, ``g' <= 0`` at a point)."""
        if not (bool(np.all(np.isfinite(phi))) and is_stable(phi[: self.na])):
            return None
        ybar, n = self.hist.points(self.r)
        if self._compiled is None:
            return stats_loglik(phi, self.S, self.Nw, ybar, n, self.na, self.nb, self.r)
        ll = self._compiled[0](phi, self.S, self.Nw, ybar, n, self.na, self.nb, self.r)
        return None if math.isnan(ll) else ll

    def _feasible_towards_identity(self, phi: np.ndarray) -> np.ndarray:
        """``phi`` with ``gamma_2..r`` scaled towards ``g(y) = y`` just enough to be valid again."""
        k = self.na + self.nb + 1
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            cand = phi.copy()
            cand[k:] *= mid
            if self.loglik(cand) is None:
                hi = mid
            else:
                lo = mid
        phi = phi.copy()
        phi[k:] *= lo
        return phi

    def newton(self) -> float | None:
        """One damped Newton step from ``phi`` (the exact Hessian where it is negative definite,
        else the scoring metric: the information); its Newton decrement ``g^T H^-1 g`` (twice
        the predicted gain), ``None`` when no valid step exists."""
        phi = self.phi
        cached = self._accepted
        if cached is not None and cached[0] is phi and cached[1] is self.S and cached[2] is self.hist.n:
            base: float | None = cached[3]  # the likelihood of the step accepted last, on the same statistics
        else:
            base = self.loglik(phi)
        if base is None:
            # new data where g' <= 0: pull the nonlinearity towards g(y) = y just far enough
            phi = self._feasible_towards_identity(phi)
            base = self.loglik(phi)
            if base is None:
                return None
            self.phi = phi
        ybar, n = self.hist.points(self.r)
        newton = stats_newton if self._compiled is None else self._compiled[1]
        grad, H, Hn = newton(phi, self.S, self.Nw, ybar, n, self.na, self.nb, self.r)
        if not (math.isfinite(float(grad.sum())) and math.isfinite(float(Hn.sum()))):
            return None
        step = _newton_step(Hn, grad)
        if step is None:  # the Hessian is not negative definite here: the scoring metric
            step = solve_psd(H, grad)  # the equilibrated eigen-solve: an ascent direction (dec >= 0)
        dec = float(grad @ step)
        if not math.isfinite(dec):
            return None
        trust = dec < self.DEC_TRUST
        if self._compiled is not None:  # the same cut and halvings, compiled
            found, found_ll = self._compiled[2](phi, step, base, trust, self.TO_BOUNDARY, self.S, self.Nw, ybar,
                                                n, self.na, self.nb, self.r)
            if math.isnan(found_ll):
                return None
            self.phi = found
            self._accepted = (found, self.S, self.hist.n, found_ll)
            return dec
        # g' is linear in gamma: stop short of where the step would make it vanish at a point
        k = self.na + self.nb + 1
        jj = np.arange(2, self.r + 1)
        gp = ybar[:, 1:] @ (jj * phi[k:]) + 1.0
        dgp = ybar[:, 1:] @ (jj * step[k:])
        falling = dgp < 0
        if falling.any():
            t_max = float(np.min(gp[falling] / -dgp[falling]))
            if t_max < 1.0 / self.TO_BOUNDARY:
                step = (self.TO_BOUNDARY * t_max) * step
                trust = False
        for _ in range(30):
            cand = phi + step
            ll = self.loglik(cand)
            if ll is not None and (trust or ll >= base):
                self.phi = cand
                self._accepted = (cand, self.S, self.hist.n, ll)
                return dec
            step = 0.5 * step
            trust = False
        return None

    def state_dict(self) -> dict[str, Any]:
        rep = self.reported
        reported: dict[str, Any] | None = None
        if rep is not None:
            current = rep.S is self.S and rep.hn is self.hist.n and rep.hs is self.hist.s
            reported = {"phi": rep.phi.tolist(), "current": current}
            if not current:  # the statistics of an earlier block
                reported.update(S=rep.S.tolist(), Nw=rep.Nw, hn=rep.hn.tolist(), hs=rep.hs.tolist())
        return {"reported": reported, "on": self.on, "blocks": self.blocks, "phi": self.phi.tolist(), "S": self.S.tolist(),
                "Nw": self.Nw, "hist": self.hist.state_dict(), "pending": self.pending, "steps": self.steps,
                "status": self.status}

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any], na: int, nb: int, r: int) -> "LikelihoodRefiner":
        ref = cls(na, nb, r)
        ref.on, ref.blocks = bool(d["on"]), int(d["blocks"])
        ref.phi = np.array(d["phi"], dtype=float).reshape(ref.phi.shape)
        ref.S = np.array(d["S"], dtype=float).reshape(ref.S.shape)
        ref.Nw = float(d["Nw"])
        ref.hist = OutputHistogram.from_state_dict(d["hist"])
        # states written before the steps were spread over the samples have neither
        ref.pending, ref.steps = bool(d.get("pending", False)), int(d.get("steps", 0))
        ref.status = str(d.get("status", "iterating"))
        if ref.status not in ("iterating", "converged", "failed"):
            raise ValueError(f"unknown refinement status {ref.status!r}")
        rep = d.get("reported", _LEGACY)
        if rep is _LEGACY:  # a state of the unspread refinement reported its iterate
            rep = {"phi": d["phi"], "current": True} if ref.on else None
        if rep is not None:
            phi = np.array(rep["phi"], dtype=float).reshape(ref.phi.shape)
            if rep["current"]:
                ref.reported = ref._view(phi, ref.S, ref.hist.n, ref.hist.s, ref.Nw)
            else:
                B = OutputHistogram.BINS
                hn, hs = (np.array(rep[k], dtype=float).reshape(-1) for k in ("hn", "hs"))
                if hn.size != B or hs.size != B:
                    raise ValueError("reported histogram has a wrong size")
                ref.reported = ref._view(phi, np.array(rep["S"], dtype=float).reshape(ref.S.shape), hn, hs,
                                         float(rep["Nw"]))
        return ref
