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
O(m D^2) with ``D = (na+1)(r+1) + nb``).  Iterations start on every block while the
statistics hold fewer than ``2 / GAIN`` blocks, then on every ``2^k``-th block with ``2^k`` at
most ``GAIN`` of the blocks they hold (a geometric schedule: ``1 / GAIN`` starts per doubling of
the data, so their cost per sample falls as ``log(N) / N``), and on every block after
iterations that did not converge: damped scoring steps maximise the likelihood from the
current estimate until the Newton decrement is below ``DEC_STOP``, spread over the next
samples **one phase per sample** (:meth:`LikelihoodRefiner.step`): the histogram points;
the starting likelihood; on the first start and the first at or after every
``RESTART_EVERY``-th block, the candidate starts, each solved on one sample and evaluated on
the next; then per step its Newton quantities and direction on one sample and its line search
(``SEARCH_TRIES`` points) on the next; where new data fall where ``g' <= 0``, the bisection
that pulls the nonlinearity towards ``g(y) = y`` (``BISECT_PER_SAMPLE`` steps per sample);
after convergence the view of the maximiser (its standard errors).  No call does the work of two phases.

The statistics take a block on the second sample after its last one (the first carries the
identifier's Stage II and IV folds), and its converged maximiser is published ``MAX_STEPS``
samples later, on a sample that does nothing else (or when the next block is taken, if that
comes first); iterations that have not converged by then go on until the next block is taken,
which publishes them if they converged (a sample fixed by the block count too).  So the
refined estimate at sample ``i`` is the maximiser of the statistics of the blocks whose last
sample is at least ``MAX_STEPS + 2`` samples before ``i`` (``aux_every + 2`` when blocks are
shorter), up to the last that started iterations that converged: at least ``1 - GAIN`` of
those blocks (an estimate within about 5 % of the variance of the maximiser of them all); the
iterations typically converge 8-12 samples after the block.

With the compiled kernels (numba) every phase is one or two kernel calls: the statistics fold
(:func:`~online_wiener.kernels._fold_sums`, from the block's sums ``X^T X``, ``X^T Y``, ``Y^T Y``
the per-sample path kept: O(D^2), not O(m D^2); :func:`~online_wiener.kernels._fold` from the
rows off that path), the points, the likelihood, the Newton direction with
an equilibrated Cholesky solve (:func:`~online_wiener.kernels._direction`: a pivot test stands
for the reference's eigenvalue test, :func:`~online_wiener.kernels._cholesky`), the line search
points and the published standard errors (:func:`~online_wiener.kernels._information_se`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from .. import kernels
from ..likelihood import point_powers, stats_information, stats_loglik, stats_newton
from ..linalg import solve_psd
from ..model import WienerModel, is_stable
from ..parametrisation import w_size
from .sums import BlockSums

__all__ = ["OutputHistogram", "LikelihoodRefiner", "RefinedView"]

_LEGACY: Any = object()  # a state entry written before it existed
#: :meth:`LikelihoodRefiner.idle` past the publication sample: every sample until the next block
LATE = 1 << 62


@functools.lru_cache(maxsize=8)
def _ones(n: int) -> np.ndarray:
    """The unit weights of a block of ``n`` rows without forgetting, made once (``np.ones`` costs
    more than the compiled fold of a block's sums); only the kernels read it."""
    return np.ones(n)


class OutputHistogram:
    """Counts and sums of the outputs in ``BINS`` equal bins, for ``sum log g'(y_i)``.

    The bins widen by merging pairs when the data leave their range (the old range is
    kept in the half towards the data).  Arrays are replaced, never changed in place,
    so a snapshot may hold them.
    """

    #: histogram bins of the output for the log-Jacobian term of the likelihood
    BINS = 1024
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

    def points(self, r: int, kernel: kernels.Refinement | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Where ``log g'`` is summed, as their powers up to ``r - 1``
        (:func:`~online_wiener.likelihood.point_powers`) and weights: the bin means (weights:
        their counts) and a grid over their range with a tiny weight.

        The grid is a log barrier: it keeps ``g`` monotone on the whole interval of the data,
        also in gaps without data (the paper's ``g' = (y - 1)^4`` leaves one around ``y = 1``),
        at a cost of ``GRID * BARRIER`` samples' worth of weight.  Computed once per histogram,
        by ``kernel.points`` when given (the same values: the same products and quotients).
        """
        cached = self._pts
        if cached is not None and cached[0] is self.n and cached[1] is self.s:
            return cached[2]
        if kernel is not None:
            pts = kernel.points(self.n, self.s, r, self.GRID, self.BARRIER)
        else:
            ybar, n = self.means(self.n, self.s)
            grid = np.linspace(ybar[0], ybar[-1], self.GRID)
            pts = point_powers(np.concatenate((ybar, grid)), r), np.concatenate((n, np.full(grid.size, self.BARRIER)))
        self._pts = (self.n, self.s, pts)
        return pts

    def state_dict(self) -> dict[str, Any]:
        return {"n": self.n.tolist(), "s": self.s.tolist(), "delta": self.delta, "origin": self.origin}

    @classmethod
    def merged(cls, n: Any, s: Any) -> tuple[np.ndarray, np.ndarray, int]:
        """Counts and sums of a state as ``BINS`` bins, and how many old bins make one: states
        written with the former 4096 bins are merged four by four, as if binned
        with the same origin and four times the width from the start."""
        n, s = np.array(n, dtype=float).reshape(-1), np.array(s, dtype=float).reshape(-1)
        k = n.size // cls.BINS
        if k not in (1, 4) or n.size != k * cls.BINS or s.size != n.size:
            raise ValueError(f"a histogram of {n.size} bins")
        if k > 1:
            n, s = n.reshape(cls.BINS, k).sum(axis=1), s.reshape(cls.BINS, k).sum(axis=1)
        return n, s, k

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any]) -> "OutputHistogram":
        h = cls()
        h.n, h.s, k = cls.merged(d["n"], d["s"])
        h.delta, h.origin = float(d["delta"]) * k, float(d["origin"])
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
            v = self.phi.tolist()  # lists of the same floats: no array until the model's one
            model = self._models[delay] = WienerModel._trusted(v[:na], v[na:k], [v[k], 1.0, *v[k + 1 :]], delay=delay)
        return model

    @classmethod
    def of(cls, phi: np.ndarray, S: np.ndarray, hn: np.ndarray, hs: np.ndarray, Nw: float, na: int, nb: int,
           r: int, kernel: kernels.Refinement | None = None) -> "RefinedView":
        """The view of ``phi`` on the statistics, with ``se = sqrt(diag(R^-1))`` (``R``: their
        information on ``phi`` on the bin means).  With ``kernel`` (the compiled kernels) ``R``
        is :func:`~online_wiener.likelihood.stats_newton`'s scoring metric (the same formula) and
        ``diag(R^-1)`` comes from the Cholesky factor of the equilibrated ``R``
        (``kernel.information_se``); the reference inverts ``R`` (also the kernel's fallback
        when ``R`` is not numerically positive definite)."""
        se = None
        if kernel is not None:
            ok, se_k = kernel.information_se(phi, S, Nw, hn, hs, na, nb, r)
            se = se_k if ok else None
        if se is None:
            ybar, n = OutputHistogram.means(hn, hs)
            if kernel is None:
                R = stats_information(phi, S, Nw, point_powers(ybar, r), n, na, nb, r)
            else:
                R = kernel.newton(phi, S, Nw, point_powers(ybar, r), n, na, nb, r)[1]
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
    definite (its equilibrated eigenvalues above ``1e-10`` of the largest), else ``None``: the
    reference of the compiled solve, whose test on the Cholesky pivots of the same equilibrated
    matrix (:func:`~online_wiener.kernels._cholesky`) accepts every matrix this one accepts."""
    d = np.sqrt(np.abs(np.diag(Hn)))
    if not d.all():
        return None
    w, V = np.linalg.eigh(Hn / np.outer(d, d))
    if not float(w[0]) > 1e-10 * float(w[-1]):
        return None
    return (V @ ((V.T @ (grad / d)) / w)) / d


def ascent_step(kernel: kernels.Refinement | None, phi: np.ndarray, S: np.ndarray, Nw: float, Yp: np.ndarray,
                n: np.ndarray, na: int, nb: int, r: int, pd_tol: float, dec_trust: float,
                to_boundary: float) -> tuple[np.ndarray, float, bool] | None:
    """``(step, decrement, trusted)`` of a damped Newton step from ``phi`` on the statistics
    ``S, Nw`` at the histogram points ``Yp, n``: the exact Hessian's direction where it is
    negative definite, else the scoring metric's (the information); cut to ``to_boundary`` of
    the way to where it would make ``g'`` vanish at a point (``inf``: no cut); its Newton
    decrement ``g^T H^-1 g``, trusted below ``dec_trust``.  ``None`` when not finite.  Compiled
    (``kernel.direction``: the pivot test ``pd_tol``) or the numpy reference."""
    if kernel is not None:
        code, step, dec, trust = kernel.direction(phi, S, Nw, Yp, n, na, nb, r, pd_tol, dec_trust, to_boundary)
        return (step, dec, trust) if code == 0 else None
    grad, H, Hn = stats_newton(phi, S, Nw, Yp, n, na, nb, r)
    if not (math.isfinite(float(grad.sum())) and math.isfinite(float(Hn.sum()))):
        return None
    newton_step = _newton_step(Hn, grad)
    # where the Hessian is not negative definite: the scoring metric, by the equilibrated
    # eigen-solve (an ascent direction, dec >= 0)
    step = solve_psd(H, grad) if newton_step is None else newton_step
    dec = float(grad @ step)
    if not math.isfinite(dec):
        return None
    trust = dec < dec_trust
    # g' is linear in gamma: stop short of where the step would make it vanish at a point
    kk = na + nb + 1
    jj = np.arange(2, r + 1)
    gp = Yp[:, 1:] @ (jj * phi[kk:]) + 1.0
    dgp = Yp[:, 1:] @ (jj * step[kk:])
    falling = dgp < 0
    if falling.any():
        t_max = float(np.min(gp[falling] / -dgp[falling]))
        if t_max < 1.0 / to_boundary:
            step = (to_boundary * t_max) * step
            trust = False
    return step, dec, trust


def line_search(kernel: kernels.Refinement | None, phi: np.ndarray, step: np.ndarray, base: float, trust: bool,
                tries: int, S: np.ndarray, Nw: float, points: Callable[[], tuple[np.ndarray, np.ndarray]],
                na: int, nb: int, r: int,
                loglik: Callable[[np.ndarray], float | None]) -> tuple[bool, np.ndarray, float, np.ndarray, bool]:
    """``tries`` points of the line search of ``step`` from ``phi`` (likelihood ``base``):
    ``phi + step``, accepted when valid and, unless ``trust``, not less likely than ``phi``, else
    the step halved (and no longer trusted).  ``(found, point, its likelihood, step, trust)``
    (the last two for the next points).  Compiled (``kernel.halvings``, at the histogram
    ``points()``) or the numpy reference with ``loglik``."""
    if kernel is not None:
        Yp, n = points()
        return kernel.halvings(phi, step, base, trust, tries, S, Nw, Yp, n, na, nb, r)
    for _ in range(tries):
        cand = phi + step
        ll = loglik(cand)
        if ll is not None and (trust or ll >= base):
            return True, cand, ll, step, trust
        step = 0.5 * step
        trust = False
    return False, phi, math.nan, step, trust


class LikelihoodRefiner:
    """Maximises the exact likelihood on sufficient statistics, on a schedule of the blocks.

    A step that lowers the likelihood, makes ``g' <= 0`` at a data point (bin mean) or
    ``A`` unstable is halved, never accepted; the histogram's grid barrier keeps ``g' > 0``
    also between the data.  When new data fall where the current ``g' <= 0``, the
    coefficients ``gamma_2..r`` are scaled towards ``g(y) = y`` just enough to be monotone
    on them again.  The first steps (and a restart every ``RESTART_EVERY`` blocks) start from
    the best of the current estimate and the candidates the identifier offers (the Stage II
    model, the LS linear part with ``g(y) = y``).

    The work after a block is done in phases of bounded cost, one per sample (:meth:`step`).
    """

    #: blocks between looks at the identifier's candidate starting points (on the first start
    #: at or after each multiple of it)
    RESTART_EVERY = 20
    #: iterations start at least once per this fraction of the blocks the statistics hold:
    #: on the blocks whose count is a multiple of the largest power of two not above ``GAIN``
    #: times ``Nw`` over the block's weight
    GAIN = 0.05
    #: log-likelihood a candidate must gain over the current maximum to replace it
    SWITCH_MARGIN = 1.0
    #: Newton decrement below which a valid step is taken whole (no likelihood comparison)
    DEC_TRUST = 1e-4
    #: Newton decrement at which the iterations of a block stop (steps of 1e-6 standard errors;
    #: the remaining error after the last one is far smaller)
    DEC_STOP = 1e-12
    #: fraction of the way to ``g' = 0`` a step may go
    TO_BOUNDARY = 0.9
    #: samples (phases) after the statistics took a block at which its maximiser is published if
    #: the iterations converged by then (else at the next block's statistics if they converge
    #: by then: see :meth:`step`)
    MAX_STEPS = 45
    #: points of a line search (halvings of the step) before a step fails
    MAX_TRIES = 30
    #: points of a line search per sample
    SEARCH_TRIES = 1
    #: pivot test of the compiled Newton solve (:func:`~online_wiener.kernels._cholesky`): the
    #: pivots of the equilibrated matrix above this, where the reference asks the same of its
    #: eigenvalues relative to the largest (:func:`_newton_step`)
    PD_TOL = 1e-10
    #: bisection steps of the pull of ``gamma_2..r`` towards ``g(y) = y``, and per sample
    BISECT_STEPS = 40
    BISECT_PER_SAMPLE = 6
    #: what a sample of the iterations does next
    PHASES = ("points", "base", "candidates", "solve", "search", "identity")

    def __init__(self, na: int, nb: int, r: int) -> None:
        self.na, self.nb, self.r = na, nb, r
        self.on = False
        self.blocks = 0
        self.phi = np.zeros(na + nb + r)
        D = w_size(na, nb, r)
        self.S = np.zeros((D, D))
        self.Nw = 0.0
        self.hist = OutputHistogram()
        self.pending = False  # work due on the statistics of the completed blocks
        self.looked = 0       # blocks taken at the last look at the candidate starts
        self.steps = 0        # samples since the last block
        self.status = "iterating"  # of this block's iterations: "iterating", "converged", "failed"
        self.phase = "points"  # of the next sample's work (PHASES)
        # candidate starts still to evaluate (each gives its phi when called: the identifier's
        # snapshot at the block, solved on the sample that evaluates it), and the most likely
        # so far with its log-likelihood (the floor it must exceed while none is)
        self._cands: list[Callable[[], np.ndarray]] = []
        self._choice: tuple[np.ndarray | None, float] = (None, -math.inf)
        self._cand: np.ndarray | None = None  # the next candidate, solved, its likelihood due
        # the pull towards g(y) = y under bisection: (phi, lo, hi, bisection steps done)
        self._toward: tuple[np.ndarray, float, float, int] | None = None
        # the step under line search: (step, base log-likelihood, decrement, trusted, points tried)
        self._line: tuple[np.ndarray, float, float, bool, int] | None = None
        self.reported: RefinedView | None = None
        # the view of the converged maximiser, made on the sample after convergence for the
        # publication (a pure function of the state: not saved, made again when restored)
        self._ready: RefinedView | None = None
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
                  starts: Callable[[], list[Callable[[], np.ndarray]]], sums: BlockSums | None = None) -> None:
        """Fold a completed block in: ``S <- decay S + sum_i w_i v_i v_i^T``, ``Nw`` and the
        histogram (compiled: :func:`~online_wiener.kernels._fold`, or from the block's weighted
        sums ``sums`` when the compiled path kept them, :func:`~online_wiener.kernels._fold_sums`),
        and start its iterations.
        On the first block and every ``RESTART_EVERY`` blocks ``starts()`` gives the candidate
        starting points other than the current estimate, each as a function giving it; they
        are evaluated on the following samples (:meth:`step`), one per sample."""
        self._publish()  # the previous block's iterations end here at the latest
        k = self._compiled
        if k is None:
            V = self._statistic_rows(X, Y)
            Vw = V if w is None else V * w[:, None]
            self.S = decay * self.S + Vw.T @ V
            self.Nw = decay * self.Nw + (float(Y.size) if w is None else float(w.sum()))
            self.hist.add(Y, decay, w)
        else:
            h = self.hist
            wt = _ones(Y.size) if w is None else w
            if sums is None:
                self.S, self.Nw, inside, hn, hs = k.fold(X, Y, wt, decay, self.S, self.Nw, h.n, h.s, h.origin,
                                                         h.delta, self.na, self.nb, self.r)
            else:
                self.S, self.Nw, inside, hn, hs = k.fold_sums(sums.acc, sums.XY, sums.YY, X.shape[1], Y, wt, decay,
                                                              self.S, self.Nw, h.n, h.s, h.origin, h.delta, self.na,
                                                              self.nb, self.r)
            if inside:
                h.n, h.s = hn, hs
            else:  # the first block, or outputs outside the bins: the histogram widens
                h.add(Y, decay, w)
        self.blocks += 1
        if self.on and self.status == "converged" and self.blocks % self._period(Y.size if w is None else w.sum()):
            return  # the statistics wait for more data; the reported maximiser stays
        # the previous block's unfinished work is dropped (with blocks shorter than its phases)
        restart = not self.on or self.blocks // self.RESTART_EVERY > self.looked // self.RESTART_EVERY
        self._cands = starts() if restart else []
        if restart:
            self.looked = self.blocks
        self._cand, self._choice, self._line, self._toward = None, (None, -math.inf), None, None
        self.pending, self.steps, self.status, self.phase = True, 0, "iterating", "points"

    def _period(self, weight: float) -> int:
        """Blocks between starts of the iterations (:attr:`GAIN`): a function of the block count
        and the forgetting factor only (``Nw`` over the block's weight is the number of blocks
        the statistics hold, exact without forgetting), so the blocks that start iterations do
        not depend on the data or on an earlier path (a restored state, a failed block)."""
        held = int(self.Nw / float(weight) * self.GAIN + 1e-9) if weight > 0 else 0
        return 1 << (held.bit_length() - 1) if held > 1 else 1

    def _view(self, phi: np.ndarray, S: np.ndarray, hn: np.ndarray, hs: np.ndarray, Nw: float) -> RefinedView:
        return RefinedView.of(phi, S, hn, hs, Nw, self.na, self.nb, self.r, self._compiled)

    def step(self) -> None:
        """One sample's share of the refinement work (the identifier calls it on every sample
        while ``pending``), one phase of the iterations towards the maximum of the statistics
        of the completed blocks, in this order:

        ``"points"``
            the histogram points of the new statistics;
        ``"base"``
            the likelihood of the iterate on them (:meth:`_prepare`);
        ``"candidates"``
            on the first block and every ``RESTART_EVERY`` blocks, the candidate starts, each
            solved on one sample and its likelihood on the next; the most likely replaces the
            iterate when it gains ``SWITCH_MARGIN`` (:meth:`_candidate`);
        ``"solve"``
            the Newton quantities and the direction of a damped scoring step (:meth:`_solve`);
        ``"search"``
            ``SEARCH_TRIES`` points of its line search (:meth:`_search`), until one is accepted
            (then ``"solve"`` again) or ``MAX_TRIES`` failed;
        ``"identity"``
            when new data fall where ``g' <= 0`` at the iterate: ``BISECT_PER_SAMPLE`` steps of
            the bisection that scales ``gamma_2..r`` towards ``g(y) = y``, then the likelihood of
            the scaled point (:meth:`_towards_identity`), then ``"solve"``;

        until the Newton decrement ``g^T H^-1 g`` of an accepted step falls below
        ``DEC_STOP``; the next sample makes the view of the converged maximiser (its standard
        errors), the following ones nothing.  The ``MAX_STEPS``-th of these samples publishes
        it (:meth:`_publish`) and does nothing else.  Iterations still running then go on, one
        phase per sample, until the next block's statistics (:meth:`add_block`), which publish
        their maximiser if they converged by then: the samples of a long block all work
        towards it (the first blocks, from a far start), while a block that converges in time
        is published as early as in a short one.

        A converged iterate is the maximiser to far below its standard error, so it moves
        continuously with the data: no accept/reject decision is taken on a likelihood
        difference at the level of rounding.  An unconverged one depends on the path of the
        steps, and so on the last bits of the data: it is never published.  Publishing at a
        fixed sample (not when the iterations happen to converge) keeps the sample at which
        the reported estimate changes independent of the data's last bits too.
        """
        self.steps += 1
        if self.steps == self.MAX_STEPS and self.status != "iterating":
            self._publish()
        elif self.status == "iterating":
            if self.phase == "points":
                self._points()
                self.phase = "base"
            elif self.phase == "base":
                self._prepare()
            elif self.phase == "candidates":
                self._candidate()
            elif self.phase == "solve":
                self._solve()
            elif self.phase == "search":
                self._search()
            else:
                self._towards_identity()
        elif self.status == "converged" and self._ready is None:
            self._ready = self._view(self.phi, self.S, self.hist.n, self.hist.s, self.Nw)

    def idle(self) -> int:
        """How many of the next :meth:`step` calls only count their sample: the block's
        iterations have ended (converged with the view made, or failed) and the publication
        sample is not yet reached (or is past: then every call until the next block's
        statistics, :data:`LATE`); 0 while there is work or at the publication."""
        if not self.pending or self.status == "iterating" or (self.status == "converged" and self._ready is None):
            return 0
        return self.MAX_STEPS - 1 - self.steps if self.steps < self.MAX_STEPS else LATE

    def skip(self, k: int) -> None:
        """``k <= idle()`` calls of :meth:`step` at once (what they do: count the samples)."""
        if not 0 <= k <= self.idle():
            raise ValueError(f"cannot skip {k} steps ({self.idle()} idle)")
        self.steps += k

    def advance(self, k: int) -> None:
        """The :meth:`step` calls of ``k`` samples while :attr:`pending` (none after it ends), the
        idle ones counted at once (:meth:`skip`)."""
        if k == 1 and self.idle():  # the plain samples' call: an idle sample only counts
            self.steps += 1
            return
        while k > 0 and self.pending:
            idle = self.idle()
            if idle:
                n = min(idle, k)
                self.steps += n  # skip(n), known valid
                k -= n
            else:
                self.step()
                k -= 1

    def _points(self) -> tuple[np.ndarray, np.ndarray]:
        return self.hist.points(self.r, self._compiled)

    def _prepare(self) -> None:
        """The likelihood of the iterate on the new statistics, kept for the first Newton step
        (a pure function of the state, so a restored refinement that recomputes it gets the
        same bits); the floor of the candidates."""
        ll = self.loglik(self.phi) if self.on else None
        if ll is not None:
            self._accepted = (self.phi, self.S, self.hist.n, ll)
        if self._cands:
            self._choice = (None, -math.inf if ll is None else ll + self.SWITCH_MARGIN)
            self.phase = "candidates"
        else:
            self.phase = "solve"

    def _candidate(self) -> None:
        """Half of a candidate start: solve it (the point the identifier gives, a Stage II
        solve), or, on the next sample, its likelihood: kept when it is the most likely so far
        above the floor.  After the last, the most likely becomes the iterate (the refinement
        starts with the first one; with none valid it waits for the next block)."""
        if self._cand is None:
            self._cand = np.asarray(self._cands.pop(0)(), dtype=float)
            return
        phi, self._cand = self._cand, None
        ll = self.loglik(phi)
        if ll is not None and ll > self._choice[1]:
            self._choice = (phi, ll)
        if self._cands:
            return
        start, ll = self._choice
        self._choice = (None, -math.inf)
        if start is not None:
            self.phi, self.on = start, True
            self._accepted = (start, self.S, self.hist.n, ll)
        elif not self.on:
            self.pending = False
            return
        self.phase = "solve"

    def _publish(self) -> None:
        """End of a block's iterations: the maximiser becomes the reported estimate if they
        converged (else the last one stays)."""
        if self.pending and self.status == "converged":
            ready = self._ready
            self.reported = ready if ready is not None else self._view(self.phi, self.S, self.hist.n, self.hist.s,
                                                                        self.Nw)
        self._ready = None
        self.pending = False

    def loglik(self, phi: np.ndarray) -> float | None:
        """Profile log-likelihood (up to a constant) on the statistics; ``None`` if invalid
        (not finite, ``A`` unstable, ``g' <= 0`` at a point)."""
        ybar, n = self._points()
        k = self._compiled
        if k is not None:
            ll = k.valid_loglik(phi, self.S, self.Nw, ybar, n, self.na, self.nb, self.r)
            return None if math.isnan(ll) else ll
        if not (bool(np.all(np.isfinite(phi))) and is_stable(phi[: self.na])):
            return None
        return stats_loglik(phi, self.S, self.Nw, ybar, n, self.na, self.nb, self.r)

    def _towards_identity(self) -> None:
        """``BISECT_PER_SAMPLE`` steps of the bisection for the largest scale (to
        ``2^-BISECT_STEPS``) of ``gamma_2..r`` towards ``g(y) = y`` at which the iterate is valid
        again; after the last, the scaled iterate and its likelihood (the iterations fail when it
        is not valid)."""
        assert self._toward is not None
        phi, lo, hi, done = self._toward
        k = self.na + self.nb + 1
        if done < self.BISECT_STEPS:
            count = min(self.BISECT_PER_SAMPLE, self.BISECT_STEPS - done)
            kern = self._compiled
            if kern is not None:
                ybar, _ = self._points()
                lo, hi = kern.bisect_identity(phi, lo, hi, count, self.S, ybar, self.na, self.nb, self.r)
            else:
                for _ in range(count):
                    mid = 0.5 * (lo + hi)
                    cand = phi.copy()
                    cand[k:] *= mid
                    if self.loglik(cand) is None:
                        hi = mid
                    else:
                        lo = mid
            self._toward = (phi, lo, hi, done + count)
            return
        self._toward = None
        phi = phi.copy()
        phi[k:] *= lo
        base = self.loglik(phi)
        if base is None:
            self.status = "failed"
            return
        self.phi = phi
        self._accepted = (phi, self.S, self.hist.n, base)
        self.phase = "solve"

    def _solve(self) -> None:
        """The direction of a damped Newton step from ``phi``: the exact Hessian's where it is
        negative definite, else the scoring metric's (the information); cut short of where it
        would make ``g'`` vanish at a point; its Newton decrement ``g^T H^-1 g`` (twice the
        predicted gain).  The iterations fail when no valid direction exists."""
        phi = self.phi
        cached = self._accepted
        if cached is not None and cached[0] is phi and cached[1] is self.S and cached[2] is self.hist.n:
            base: float | None = cached[3]  # the likelihood of the step accepted last, on the same statistics
        else:
            base = self.loglik(phi)
        if base is None:
            # new data where g' <= 0: pull the nonlinearity towards g(y) = y just far enough
            self._toward = (phi, 0.0, 1.0, 0)
            self.phase = "identity"
            return
        line = self._direction(phi)
        if line is None:
            self.status = "failed"
            return
        step, dec, trust = line
        self._line = (step, base, dec, trust, 0)
        self.phase = "search"

    def _direction(self, phi: np.ndarray) -> tuple[np.ndarray, float, bool] | None:
        """``(step, decrement, trusted)`` of :meth:`_solve`, ``None`` when not finite."""
        Yp, n = self._points()
        return ascent_step(self._compiled, phi, self.S, self.Nw, Yp, n, self.na, self.nb, self.r, self.PD_TOL,
                           self.DEC_TRUST, self.TO_BOUNDARY)

    def _search(self) -> None:
        """Up to ``SEARCH_TRIES`` points of the line search of the step of :meth:`_solve`:
        ``phi + step``, accepted when valid and, unless trusted, not less likely than ``phi``;
        else the step is halved.  An accepted step with a decrement below ``DEC_STOP`` ends the
        iterations (converged); ``MAX_TRIES`` points without one end them (failed)."""
        assert self._line is not None
        step, base, dec, trust, tried = self._line
        phi = self.phi
        tries = min(self.SEARCH_TRIES, self.MAX_TRIES - tried)
        found, cand, ll, step, trust = line_search(self._compiled, phi, step, base, trust, tries, self.S, self.Nw,
                                                   self._points, self.na, self.nb, self.r, self.loglik)
        if found:
            self.phi = cand
            self._accepted = (cand, self.S, self.hist.n, ll)
            self._line = None
            self.phase = "solve"
            if dec < self.DEC_STOP:
                self.status = "converged"
        elif tried + tries >= self.MAX_TRIES:
            self._line = None
            self.status = "failed"
        else:
            self._line = (step, base, dec, trust, tried + tries)

    def state_dict(self) -> dict[str, Any]:
        """The state; the candidate starts still due are written as their points (each solved
        here: the same bits as when the sample that evaluates it solves it)."""
        rep = self.reported
        reported: dict[str, Any] | None = None
        if rep is not None:
            current = rep.S is self.S and rep.hn is self.hist.n and rep.hs is self.hist.s
            reported = {"phi": rep.phi.tolist(), "current": current}
            if not current:  # the statistics of an earlier block
                reported.update(S=rep.S.tolist(), Nw=rep.Nw, hn=rep.hn.tolist(), hs=rep.hs.tolist())
        start, floor = self._choice
        toward = None
        if self._toward is not None:
            phi_t, lo, hi, done = self._toward
            toward = {"phi": phi_t.tolist(), "lo": lo, "hi": hi, "done": done}
        line = None
        if self._line is not None:
            step, base, dec, trust, tried = self._line
            line = {"step": step.tolist(), "base": base, "dec": dec, "trust": trust, "tried": tried}
        return {"reported": reported, "on": self.on, "blocks": self.blocks, "phi": self.phi.tolist(), "S": self.S.tolist(),
                "Nw": self.Nw, "looked": self.looked, "hist": self.hist.state_dict(), "pending": self.pending,
                "steps": self.steps,
                "status": self.status, "phase": self.phase,
                "candidates": [np.asarray(c(), dtype=float).tolist() for c in self._cands],
                "candidate": None if self._cand is None else self._cand.tolist(),
                "choice": {"phi": None if start is None else start.tolist(),
                           "ll": floor if math.isfinite(floor) else None},
                "line": line, "toward": toward}

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any], na: int, nb: int, r: int) -> "LikelihoodRefiner":
        ref = cls(na, nb, r)
        P = ref.phi.size
        ref.on, ref.blocks = bool(d["on"]), int(d["blocks"])
        ref.phi = np.array(d["phi"], dtype=float).reshape(P)
        ref.S = np.array(d["S"], dtype=float).reshape(ref.S.shape)
        ref.Nw = float(d["Nw"])
        ref.looked = int(d.get("looked", ref.blocks))
        ref.hist = OutputHistogram.from_state_dict(d["hist"])
        # states written before the steps were spread over the samples have neither
        ref.pending, ref.steps = bool(d.get("pending", False)), int(d.get("steps", 0))
        ref.status = str(d.get("status", "iterating"))
        if ref.status not in ("iterating", "converged", "failed"):
            raise ValueError(f"unknown refinement status {ref.status!r}")
        # states written before the phases: the first sample after a block prepared, the
        # others took a whole step
        ref.phase = str(d.get("phase", "points" if ref.steps == 0 else "solve"))
        if ref.phase not in cls.PHASES:
            raise ValueError(f"unknown refinement phase {ref.phase!r}")
        ref._cands = [functools.partial(np.array, np.array(c, dtype=float).reshape(P))
                      for c in d.get("candidates", [])]
        cand = d.get("candidate")
        ref._cand = None if cand is None else np.array(cand, dtype=float).reshape(P)
        choice = d.get("choice") or {}
        start, floor = choice.get("phi"), choice.get("ll")
        ref._choice = (None if start is None else np.array(start, dtype=float).reshape(P),
                       -math.inf if floor is None else float(floor))
        toward = d.get("toward")
        if toward is not None:
            ref._toward = (np.array(toward["phi"], dtype=float).reshape(P), float(toward["lo"]), float(toward["hi"]),
                           int(toward["done"]))
        line = d.get("line")
        if line is not None:
            ref._line = (np.array(line["step"], dtype=float).reshape(P), float(line["base"]), float(line["dec"]),
                         bool(line["trust"]), int(line["tried"]))
        if (ref.phase == "candidates" and not ref._cands and ref._cand is None
                or ref.phase == "search" and ref._line is None or ref.phase == "identity" and ref._toward is None):
            raise ValueError(f"refinement phase {ref.phase!r} without its state")
        rep = d.get("reported", _LEGACY)
        if rep is _LEGACY:  # a state of the unspread refinement reported its iterate
            rep = {"phi": d["phi"], "current": True} if ref.on else None
        if rep is not None:
            phi = np.array(rep["phi"], dtype=float).reshape(P)
            if rep["current"]:
                ref.reported = ref._view(phi, ref.S, ref.hist.n, ref.hist.s, ref.Nw)
            else:
                hn, hs, _ = OutputHistogram.merged(rep["hn"], rep["hs"])
                ref.reported = ref._view(phi, np.array(rep["S"], dtype=float).reshape(ref.S.shape), hn, hs,
                                         float(rep["Nw"]))
        return ref
