"""The immutable snapshot of the online identifier, built from named views of its components.

:class:`Estimate` holds the counters and the views the identifier's components give
(:class:`~online_wiener.online.stage1.InformationView` or
:class:`~online_wiener.online.stage1.KalmanView`,
:class:`~online_wiener.online.stage2.Stage2View`,
:class:`~online_wiener.online.refiner.RefinedView`), or on the compiled per-sample path what
:func:`~online_wiener.online.readout.read` solves in one compiled call; the solves and standard
errors are computed the first time they are read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..model import WienerModel
from ..parametrisation import gamma_direct
from .readout import Read, read
from .refiner import RefinedView
from .stage1 import Stage1View
from .stage2 import Stage2View, point_gamma, std_errors

__all__ = ["Estimate"]


class _lazy:
    """A computed-once attribute of an immutable snapshot (``functools.cached_property``
    without its lock: a race only computes the same value twice)."""

    def __init__(self, fn: Any) -> None:
        self.fn = fn
        self.name = fn.__name__
        self.__doc__ = fn.__doc__

    def __get__(self, obj: Any, cls: Any = None) -> Any:
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.fn(obj)
        return value


def _json_num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _json_list(xs: list[float]) -> list[float] | list[float | None]:
    return xs if all(map(math.isfinite, xs)) else [v if math.isfinite(v) else None for v in xs]


@dataclass(frozen=True, eq=False)
class Estimate:
    """Immutable snapshot of :class:`OnlineIdentifier` after a sample.

    Attributes
    ----------
    n : int
        Samples included in the estimate (accepted while not frozen).
    stage : {"warming", "ls", "iv", "ml"}
        ``"warming"`` before ``p`` regression updates, then Stage I LS, then IV
        (Stage I IV with Stage II), then ``"ml"`` once the exact-likelihood
        refinement (``refine="ml"``) has started.  An IV estimate whose ``A`` is unstable is
        never reported: the output falls back to ``"ls"`` until IV is stable again.
    theta : ndarray
        Stage I transformed parameters (22) in use (LS or IV).
    model : WienerModel
        The current model (``a``, ``b`` from Stage I; ``gamma`` from Stage II
        once it has settled, else from (20)/(38)).
    error : float
        Prediction error ``y_i - x_i^T theta`` of the last sample against the
        estimate of the last completed block (0.0 while the lag buffers fill).
    sigma2 : float
        Weighted mean square of the Stage I residuals (a posteriori, per block).
    rejected, projections, resets : int
        Counters: rejected samples, auxiliary-model projections, resets of
        non-finite sums.
    frozen : bool
        Whether the identifier was frozen (predicting without adapting).
    delay : int
        Input delay ``nk`` of the model (``B(q) = b_1 q^-nk + ..``), also carried by
        :attr:`model`; ``b`` are the coefficients of ``q^-nk .. q^-(nk+nb-1)``.

    Notes
    -----
    The snapshot holds references to the identifier's sums and views of its block
    rows (neither is modified in place afterwards); the Stage I and Stage II
    solves and the standard errors are computed the first time they are read.  With
    the refinement (stage ``"ml"``) ``a``, ``b``, ``gamma`` and :attr:`model` are read from
    the published maximiser without any solve, and so are its standard errors (computed once,
    when it was published).

    Which samples an estimate includes: ``n`` counts every sample taken.  The Stage I/II
    estimates include every sample up to the current one.  The refined estimate is the
    published maximiser of the statistics of the blocks (``aux_every`` samples) up to the last
    that started iterations (:mod:`~online_wiener.online.refiner`: every block early on, then a
    geometric schedule that leaves out at most 5 % of the blocks) and whose last sample is at
    least ``MAX_STEPS + 2`` samples back (the statistics take a block two samples after it; the
    scoring phases follow one per sample).
    """

    n: int
    stage: str
    error: float
    sigma2: float
    rejected: int
    projections: int
    resets: int
    frozen: bool
    delay: int
    _orders: tuple[int, int, int] = field(repr=False)
    #: ``(make, args)``: ``make(_m, *args)`` gives the Stage I and Stage II views, made when first
    #: read from what the identifier captured at the snapshot (references to arrays it
    #: replaces, never changes); ``None`` on the compiled path, read by :attr:`_reader`
    _views: tuple[Any, tuple[Any, ...]] | None = field(repr=False)
    #: rows of the unfinished block the snapshot includes
    _m: int = field(repr=False, default=0)
    _refined: RefinedView | None = field(repr=False, default=None)
    #: what :func:`~online_wiener.online.readout.read` takes after ``se``, the orders and ``_m``
    #: on the compiled path (what the identifier captured, as for :attr:`_views`), else ``None``
    _reader: tuple[Any, ...] | None = field(repr=False, default=None)

    @classmethod
    def _of(cls, fields: dict[str, Any], n: int, error: float, m: int) -> "Estimate":
        """The snapshot of the other ``fields`` (a dict of them all), with ``n``, ``error`` and
        ``_m``, without the frozen dataclass's per-field ``object.__setattr__`` (1.7 us per
        snapshot against 0.3 us): the identifier's snapshots."""
        obj = object.__new__(cls)
        d = obj.__dict__
        d.update(fields)
        d["n"] = n
        d["error"] = error
        d["_m"] = m
        return obj

    @_lazy
    def _made(self) -> tuple[Stage1View, Stage2View | None]:
        """The Stage I and Stage II views (made on the first read)."""
        assert self._views is not None  # made by the identifier whenever _reader is None
        make, args = self._views
        return make(self._m, *args)

    @property
    def _stage1(self) -> Stage1View:
        return self._made[0]

    @property
    def _stage2(self) -> Stage2View | None:
        return self._made[1]

    @_lazy
    def _read_point(self) -> Read | None:
        """The Stage I/II estimate without the covariances in one compiled call (the block steps'
        kernels in their order, :mod:`~online_wiener.online.readout`), ``None`` without :attr:`_reader`."""
        return None if self._reader is None else read(False, self._orders, self._m, *self._reader)

    @_lazy
    def _read_full(self) -> Read | None:
        """:attr:`_read_point` with the covariances."""
        return None if self._reader is None else read(True, self._orders, self._m, *self._reader)

    def _read_any(self) -> Read | None:
        """:attr:`_read_full` when it was made, else :attr:`_read_point`."""
        got = self.__dict__.get("_read_full")
        return self._read_point if got is None else got

    @_lazy
    def _theta_cov(self) -> tuple[np.ndarray, np.ndarray]:
        """``(theta, d)``: Stage I parameters and ``diag(cov) / sigma2`` (inf when unsolvable)."""
        got = self._read_full
        return self._stage1.solve() if got is None else (got.theta, got.d)

    @_lazy
    def theta(self) -> np.ndarray:
        """Stage I parameters (22)."""
        out = self._theta_cov[0].copy()
        out.setflags(write=False)
        return out

    @_lazy
    def _se1(self) -> list[float]:
        """Standard errors of Stage I as a list (see :attr:`se_theta`)."""
        return std_errors(self.sigma2, self._theta_cov[1])

    @_lazy
    def se_theta(self) -> np.ndarray:
        """Standard errors of the Stage I parameters: ``sqrt(sigma2 diag(G^-1))`` for
        LS, ``sqrt(sigma2 diag(G^-1 S_zz G^-T))`` for IV."""
        out = np.array(self._se1)
        out.setflags(write=False)
        return out

    @_lazy
    def _theta_point(self) -> np.ndarray:
        """The Stage I parameters without their covariance (:meth:`Stage1View.point`: the bits of
        :attr:`theta`)."""
        got = self._read_any()
        return self._stage1.point() if got is None else got.theta

    @_lazy
    def _gamma(self) -> list[float]:
        """``gamma``: refined (no solve), else Stage II (48) when settled, else (20)/(38), without
        the standard errors (the values of :attr:`_solution`)."""
        na, nb, r = self._orders
        if self._refined is not None:
            k = na + nb
            phi = self._refined.phi.tolist()
            return [phi[k], 1.0] + phi[k + 1 :]
        if "_solution" in self.__dict__:
            return self._solution[0]
        got = self._read_any()
        if got is None:
            return point_gamma(self._stage2, self._theta_point, na, nb, r)
        return gamma_direct(got.theta, na, nb, r)[0].tolist() if got.gamma is None else got.gamma

    @_lazy
    def _solution(self) -> tuple[list[float], list[float]]:
        """``(gamma, se_gamma)``: refined, Stage II (48) when settled, else (20)/(38)."""
        na, nb, r = self._orders
        if self._refined is not None:
            k = na + nb
            se = self._refined_se.tolist()
            return self._gamma, [se[k], 0.0] + se[k + 1 :]
        theta = self._theta_cov[0]
        got = self._read_full
        if got is not None:
            if got.gamma is not None and got.d2 is not None:
                se2 = std_errors(self.sigma2, got.d2)
                return got.gamma, [se2[0], 0.0] + se2[1:]
        elif self._stage2 is not None:
            solved = self._stage2.solve(theta, self.sigma2, na, nb, r)
            if solved is not None:
                return solved
        gamma, se = gamma_direct(theta, na, nb, r, self.se_theta)
        return gamma.tolist(), se.tolist()

    @_lazy
    def _refined_se(self) -> np.ndarray:
        """Standard errors of the refinement: ``sqrt(diag(R^-1))`` (``R`` is the information)."""
        assert self._refined is not None
        return self._refined.se

    def _ab(self) -> tuple[list[float], list[float]]:
        """``[a, b]`` and their standard errors as lists."""
        k = self._orders[0] + self._orders[1]
        if self._refined is not None:
            return self._ab_values(), self._refined_se[:k].tolist()
        se = self._se1[:k]  # first: the point is then that of the read with the covariances
        return self._ab_values(), se

    def _ab_values(self) -> list[float]:
        """``[a, b]`` as a list, without the standard errors."""
        k = self._orders[0] + self._orders[1]
        if self._refined is not None:
            return self._refined.phi[:k].tolist()
        return self._theta_point[:k].tolist()

    @property
    def a(self) -> np.ndarray:
        """``a_1..a_na`` (of the refined model when stage is ``"ml"``)."""
        return np.array(self._ab_values()[: self._orders[0]])

    @property
    def b(self) -> np.ndarray:
        """``b_1..b_nb`` (of ``q^-nk .. q^-(nk+nb-1)``, ``nk`` = :attr:`delay`)."""
        return np.array(self._ab_values()[self._orders[0] :])

    @property
    def gamma(self) -> np.ndarray:
        """``gamma_0..gamma_r`` (``gamma_1 = 1``)."""
        return np.array(self._gamma)

    @property
    def se_a(self) -> np.ndarray:
        """Standard errors of ``a``."""
        return np.array(self._ab()[1][: self._orders[0]])

    @property
    def se_b(self) -> np.ndarray:
        """Standard errors of ``b``."""
        return np.array(self._ab()[1][self._orders[0] :])

    @property
    def se_gamma(self) -> np.ndarray:
        """Standard errors of ``gamma`` (0 for the fixed ``gamma_1``)."""
        return np.array(self._solution[1])

    def _point(self) -> np.ndarray:
        """``(a, b, gamma_0, gamma_2..r)`` without any standard error: the refinement's starting
        point from this snapshot (:meth:`Stage1View.point`, :meth:`Stage2View.point`)."""
        na, nb, r = self._orders
        if self._refined is not None:
            return self._refined.phi.copy()
        gamma = self._gamma
        return np.concatenate((self._theta_point[: na + nb], [gamma[0]], gamma[2:]))

    @property
    def model_key(self) -> object | None:
        """An object shared by the estimates whose ``a``, ``b``, ``gamma`` and standard errors are
        the same (stage ``"ml"``: one per published maximiser), ``None`` when they may differ from
        one estimate to the next; lets a publisher encode them once per published maximiser."""
        return self._refined

    @_lazy
    def model(self) -> WienerModel:
        """The current :class:`~online_wiener.model.WienerModel`, with the input delay :attr:`delay`
        (in stage ``"ml"`` the one model of the published maximiser, shared by the snapshots)."""
        if self._refined is not None:
            return self._refined.model(self._orders[0], self._orders[1], self.delay)
        got = self._read_any()
        if got is not None and got.vec is not None:
            return WienerModel._viewing(got.vec, self._orders[0], self._orders[1], delay=self.delay)
        na, ab = self._orders[0], self._ab_values()
        return WienerModel._trusted(ab[:na], ab[na:], self._gamma, delay=self.delay)

    def to_dict(self) -> dict[str, Any]:
        """Flat JSON-able dict: the estimate message of the MCAP/Zenoh contract.

        Keys ``n, stage, delay, a, b, gamma, sigma2, error, se_a, se_b, se_gamma,
        rejected, projections, resets``; a non-finite number is written as ``None``.
        """
        na = self._orders[0]
        ab, se_ab = self._ab()
        gamma, se_gamma = self._solution
        return {
            "n": self.n,
            "stage": self.stage,
            "delay": self.delay,
            "a": _json_list(ab[:na]),
            "b": _json_list(ab[na:]),
            "gamma": _json_list(gamma),
            "sigma2": _json_num(self.sigma2),
            "error": _json_num(self.error),
            "se_a": _json_list(se_ab[:na]),
            "se_b": _json_list(se_ab[na:]),
            "se_gamma": _json_list(se_gamma),
            "rejected": self.rejected,
            "projections": self.projections,
            "resets": self.resets,
        }
