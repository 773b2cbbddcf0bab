"""Stage I estimators behind one protocol: recursive LS/IV (:class:`RLSStage1`) and the
random-walk Kalman filter (:class:`KalmanStage1`).

Stage I estimates the transformed linear-in-parameters model (21)-(23).  The identifier
talks to either through :class:`Stage1`: per-row observation (the Kalman filter adapts per
sample), a block step (the information sums adapt per block), the estimate in use, the
linear part that drives the auxiliary model, and a view for snapshots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol

import numpy as np

from .sums import BlockSums, IVSums, LSSums, add_rows, array_from, compiled_folds

_NO_S = np.empty((0, 0))  # LS: no instrument moment (sums._inverse_diag)

__all__ = ["Stage1", "Stage1View", "InformationView", "KalmanView", "RLSStage1", "KalmanStage1"]


class Stage1View(Protocol):
    """What a snapshot keeps of Stage I; solved when the snapshot is read."""

    def solve(self) -> tuple[np.ndarray, np.ndarray]:
        """``(theta, d)``: the parameters (22) and ``diag(cov) / sigma2`` (inf when unsolvable)."""

    def point(self) -> np.ndarray:
        """The parameters (22) alone (cheaper when no standard error is needed)."""


@dataclass(slots=True, eq=False)  # never changed once made; not frozen, which costs 3x to make on every read
class InformationView:
    """LS or IV sums at a snapshot plus the rows of the unfinished block (``X is None``: none).

    ``Szz`` is ``None`` for LS (covariance ``G^-1``), the instrument moment for IV
    (covariance ``G^-1 S_zz G^-T``); ``fallback`` is the estimate of the last block.

    With the compiled kernels (and the paper's Stage II instruments, which keep the identifier off
    the compiled per-sample path, whose snapshots :func:`~online_wiener.online.readout.read` reads)
    the parameters are the compiled LU solve's, :meth:`point` and :meth:`solve` alike, and the
    covariance the compiled Gauss-Jordan inverse's (:func:`~online_wiener.online.sums._inverse_diag`;
    the reference: numpy's inverse).  The sums and the solve are made once per view.
    """

    G: np.ndarray
    h: np.ndarray
    Szz: np.ndarray | None
    fallback: np.ndarray
    X: np.ndarray | None
    Z: np.ndarray | None
    Y: np.ndarray | None
    lam: float
    G0: np.ndarray
    # made on the first read: (G, h, Szz) with the rows, then the compiled solve (or None)
    _made: list[Any] = field(default_factory=list, repr=False, compare=False)

    def _with_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(G, h, Szz)`` with the rows of the unfinished block added."""
        if self._made:
            return self._made[0]
        G, h, Szz, fallback = self.G, self.h, self.Szz, self.fallback
        if self.X is not None:
            X, Z, Y, lam = self.X, self.Z, self.Y, self.lam
            assert Z is not None and Y is not None
            G, h = add_rows(G, Z, X, lam), add_rows(h, Z, Y, lam)
            if lam != 1.0:
                keep = 1.0 - lam ** X.shape[0]
                G = G + keep * self.G0
                h = h + keep * (self.G0 @ fallback)
            if Szz is not None:
                Szz = add_rows(Szz, Z, Z, lam)
        self._made.append((G, h, Szz))
        return G, h, Szz

    def solve(self) -> tuple[np.ndarray, np.ndarray]:
        G, h, Szz = self._with_rows()
        fallback = self.fallback
        k = compiled_folds()
        if k is not None:  # the compiled LU's parameters, the compiled inverse's covariance
            theta = self.point()
            if theta is not fallback:
                d, ok = k["inverse_diag"](G, _NO_S if Szz is None else Szz)
                if ok:
                    return theta, d
            return theta, np.full(fallback.size, np.inf)
        try:
            Ginv = np.linalg.inv(G)
        except np.linalg.LinAlgError:
            Ginv = None
        if Ginv is not None and math.isfinite(Ginv.sum()):
            theta = Ginv @ h
            if math.isfinite(theta.sum()):
                if Szz is None:
                    return theta, np.diagonal(Ginv).copy()
                return theta, ((Ginv @ Szz) * Ginv).sum(axis=1)  # diag(G^-1 Szz G^-T)
        return fallback, np.full(fallback.size, np.inf)

    def point(self) -> np.ndarray:
        """The parameters alone, without their covariance: the compiled LU solve when the
        compiled kernels are in use (the fallback when it fails), else :meth:`solve`'s."""
        k = compiled_folds()
        if k is None:
            return self.solve()[0]
        G, h, _ = self._with_rows()
        if len(self._made) < 2:
            theta, ok = k["solve"](G, h)
            self._made.append(theta if ok else self.fallback)
        return self._made[1]


@dataclass(frozen=True, slots=True)
class KalmanView:
    """The Kalman state at a snapshot: ``x`` and ``diag(P) / R``."""

    theta: np.ndarray
    pdiag: np.ndarray

    def solve(self) -> tuple[np.ndarray, np.ndarray]:
        return self.theta, self.pdiag

    def point(self) -> np.ndarray:
        return self.theta


class Stage1(Protocol):
    """The Stage I estimator the identifier conducts."""

    #: whether the instrument rows ``z_i`` (35) are needed
    uses_instruments: bool
    #: whether :meth:`observe` must see every row (else it does nothing)
    adapts_per_row: bool

    def can_report_iv(self) -> bool:
        """Whether an IV estimate may be reported (never for the Kalman filter)."""

    def theta(self, iv: bool) -> np.ndarray:
        """The estimate of the last completed block (per sample for Kalman), IV when ``iv``."""

    def linear_theta(self) -> np.ndarray:
        """The LS-type estimate whose linear part drives the auxiliary model (34)."""

    def observe(self, x: np.ndarray, y: float) -> int:
        """One row; returns the resets it caused."""

    def add_block(self, X: np.ndarray, Z: np.ndarray | None, Y: np.ndarray, decay: float,
                  w: np.ndarray | None, sums: BlockSums | None = None) -> int:
        """One completed block (``Z`` given once the IV phase runs); returns the resets.
        ``sums``: the block's weighted sums when the compiled path kept them."""

    def add_iv_block(self, X: np.ndarray, Z: np.ndarray, Y: np.ndarray, decay: float,
                     w: np.ndarray | None, sums: BlockSums | None = None) -> int:
        """The IV sums' part of a block given to :meth:`add_block` without ``Z``, after it
        (the identifier's split block step); returns the resets."""

    def start_iv(self) -> None:
        """The IV phase starts."""

    def capture(self, iv: bool) -> Any:
        """What a snapshot keeps now of the estimate (LS, or IV when ``iv``) for :meth:`view_of`."""

    def view_of(self, cap: Any, X: np.ndarray | None, Z: np.ndarray | None, Y: np.ndarray | None,
                lam: float) -> Stage1View:
        """The view of a :meth:`capture` with the rows of the unfinished block."""

    def state_dict(self) -> dict[str, Any]: ...

    def load(self, d: Mapping[str, Any]) -> None: ...


class RLSStage1:
    """LS (24) from the first complete regressor, IV (36) once the IV phase runs; both in
    information form (:mod:`online_wiener.online.sums`), solved once per block."""

    uses_instruments = True
    adapts_per_row = False

    def __init__(self, G0: np.ndarray, na: int) -> None:
        self.G0 = G0
        self.ls = LSSums(G0)
        self.iv = IVSums(G0, na)

    def can_report_iv(self) -> bool:
        return self.iv.stable

    def theta(self, iv: bool) -> np.ndarray:
        return self.iv.theta if iv else self.ls.theta

    def linear_theta(self) -> np.ndarray:
        return self.ls.theta

    def observe(self, x: np.ndarray, y: float) -> int:
        return 0

    def add_block(self, X: np.ndarray, Z: np.ndarray | None, Y: np.ndarray, decay: float,
                  w: np.ndarray | None, sums: BlockSums | None = None) -> int:
        resets = self.ls.add_block(self.G0, X, Y, decay, w, sums)
        if Z is not None:
            resets += self.add_iv_block(X, Z, Y, decay, w, sums)
        return resets

    def add_iv_block(self, X: np.ndarray, Z: np.ndarray, Y: np.ndarray, decay: float,
                     w: np.ndarray | None, sums: BlockSums | None = None) -> int:
        return self.iv.add_block(self.G0, X, Z, Y, decay, w, self.ls, sums)

    def start_iv(self) -> None:
        self.iv.start_from(self.ls.theta)

    def capture(self, iv: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """``(G, h, Szz, theta)`` of IV or LS (``Szz`` None): arrays replaced, never changed in place."""
        s = self.iv if iv else self.ls
        return s.G, s.h, self.iv.Szz if iv else None, s.theta

    def view_of(self, cap: tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray], X: np.ndarray | None,
                Z: np.ndarray | None, Y: np.ndarray | None, lam: float) -> InformationView:
        G, h, Szz, theta = cap
        return InformationView(G, h, Szz, theta, X, Z if Szz is not None else X, Y, lam, self.G0)

    def state_dict(self) -> dict[str, Any]:
        return {"ls": self.ls.state_dict(), "iv": self.iv.state_dict()}

    def load(self, d: Mapping[str, Any]) -> None:
        self.ls.load(d["ls"])
        self.iv.load(d["iv"])


class KalmanStage1:
    """Random-walk Kalman filter (``filterpy.kalman.KalmanFilter``, ``F = I``, ``Q = drift``,
    ``R = noise_var``) per sample, for fast parameter drift (``mode="kalman"``).

    An LS-type estimator: no IV stage.  The trace of ``P`` is bounded by that of ``P0``
    (drift with poor excitation); a non-finite step restores the previous ``x`` and ``P0``.

    filterpy is imported here, not at the top of the module: it imports scipy, which costs
    0.6 s (measured with ``python -X importtime``: ``import online_wiener`` takes 0.09 s
    without it), paid by every command and service that does not use the Kalman mode.
    """

    uses_instruments = False
    adapts_per_row = True

    def __init__(self, P0: np.ndarray, Q: np.ndarray, noise_var: float) -> None:
        from filterpy.kalman import KalmanFilter  # noqa: PLC0415 - 0.6 s of scipy imports: see the class notes

        p = P0.shape[0]
        self.P0 = P0
        self.noise_var = float(noise_var)
        self.trace_max = float(np.trace(P0))
        kf = KalmanFilter(dim_x=p, dim_z=1)
        kf.x = np.zeros((p, 1))
        kf.P = P0.copy()
        kf.F = np.eye(p)
        kf.Q = Q.copy()
        kf.R = np.array([[self.noise_var]])
        self.kf = kf

    def can_report_iv(self) -> bool:
        return False

    def theta(self, iv: bool) -> np.ndarray:
        return self.kf.x[:, 0]

    def linear_theta(self) -> np.ndarray:
        return self.kf.x[:, 0]

    def observe(self, x: np.ndarray, y: float) -> int:
        kf = self.kf
        x_prev = kf.x.copy()
        kf.predict()
        kf.update(np.array([[y]]), H=x[None, :])
        tr = float(np.trace(kf.P))
        if tr > self.trace_max:
            kf.P *= self.trace_max / tr
        if not (np.all(np.isfinite(kf.x)) and np.all(np.isfinite(kf.P))):
            kf.x, kf.P = x_prev, self.P0.copy()
            return 1
        return 0

    def add_block(self, X: np.ndarray, Z: np.ndarray | None, Y: np.ndarray, decay: float,
                  w: np.ndarray | None, sums: BlockSums | None = None) -> int:
        return 0

    def add_iv_block(self, X: np.ndarray, Z: np.ndarray, Y: np.ndarray, decay: float,
                     w: np.ndarray | None, sums: BlockSums | None = None) -> int:
        return 0

    def start_iv(self) -> None:
        pass

    def capture(self, iv: bool) -> KalmanView:
        """The view itself (``P`` is scaled in place: copied now)."""
        return KalmanView(self.kf.x[:, 0].copy(), np.diagonal(self.kf.P) / self.noise_var)

    def view_of(self, cap: KalmanView, X: np.ndarray | None, Z: np.ndarray | None, Y: np.ndarray | None,
                lam: float) -> KalmanView:
        return cap

    def state_dict(self) -> dict[str, Any]:
        return {"x": self.kf.x[:, 0].tolist(), "P": self.kf.P.tolist()}

    def load(self, d: Mapping[str, Any]) -> None:
        p = self.P0.shape[0]
        self.kf.x = array_from(d["x"], (p, 1))
        self.kf.P = array_from(d["P"], (p, p))
