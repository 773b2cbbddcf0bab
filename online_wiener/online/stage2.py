"""Stage II online: recursive IV of ``theta_2 = (gamma_0, gamma_2..gamma_r)`` (39)-(48).

The regressor (43) is linear in ``c = [1, a_1..a_na]`` (``x-bar_i = W_i c``, ``W_i`` made of
output powers only) and ``y*_i = y_i - x~_i^T theta_1`` (41), (47) is linear in
``theta_1``, so the recursion accumulates the instrument-weighted sums of
``q_i = [W_i, x~_i, y_i]`` (:class:`Stage2Sums`) and solves (48) with the *current* Stage I
estimate when an estimate is read (:meth:`Stage2View.solve`): what the batch Stage II
would give with the current linear part.  The sign of (45)-(48) is the corrected one
(``docs/paper-notes.md``, "Stage II sign").
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from .. import kernels
from ..linalg import STAGE2_MAX_COND, finite
from ..parametrisation import gamma_direct
from .sums import BlockSums, _gauss_jordan, _sandwich_diag, add_rows, array_from, compiled_folds

__all__ = ["Stage2Sums", "Stage2View", "stage2_row_length", "std_errors", "point_gamma"]


def stage2_row_length(na: int, nb: int, r: int) -> int:
    """Length of ``q_i = [W_i (r x (na + 1)), x~_i (na + nb), y_i]``."""
    return r * (na + 1) + na + nb + 1


def std_errors(sigma2: float, d: np.ndarray) -> list[float]:
    """``sqrt(|sigma2 d|)`` element by element, on Python floats (no warnings: an
    overflow gives inf, ``0 * inf`` gives nan)."""
    return [math.sqrt(abs(sigma2 * v)) for v in d.tolist()]


def _theta2(G2: np.ndarray, theta: np.ndarray, na: int, nb: int, r: int,
            max_cond: float) -> tuple[np.ndarray, bool, np.ndarray]:
    """``(theta_2, ok, M^-1)``: ``theta_2`` of (48) as :meth:`Stage2View.solve` gives it: ``M``,
    the right-hand side, ``M^-1`` by Gauss-Jordan with partial pivoting, the same conditioning
    test (``G2`` with the rows of the snapshot)."""
    k = r * (na + 1)
    M = np.empty((r, r))
    rhs = np.empty(r)
    for i in range(r):
        for j in range(r):
            acc = 0.0
            for m in range(na + 1):
                acc += G2[i, j * (na + 1) + m] * (1.0 if m == 0 else theta[m - 1])
            M[i, j] = acc
        acc = 0.0
        for j in range(na + nb):
            acc += G2[i, k + j] * theta[j]
        rhs[i] = G2[i, G2.shape[1] - 1] - acc
    A = M.copy()
    inv = np.eye(r)
    out = np.zeros(r)
    if not _gauss_jordan(A, inv):
        return out, False, inv
    mmax = 0.0
    imax = 0.0
    for i in range(r):
        for j in range(r):
            mmax = max(mmax, abs(M[i, j]))
            imax = max(imax, abs(inv[i, j]))
    if not mmax * imax * r < max_cond:
        return out, False, inv
    for i in range(r):
        acc = 0.0
        for j in range(r):
            acc += inv[i, j] * rhs[j]
        out[i] = -acc
        if not math.isfinite(out[i]):
            return out, False, inv
    return out, True, inv


def _point(G2: np.ndarray, S2: np.ndarray, theta: np.ndarray, na: int, nb: int, r: int,
           max_cond: float) -> tuple[np.ndarray, bool, np.ndarray]:
    """``(theta_2, ok, d)``: :func:`_theta2`, and ``d = diag(M^-1 S2 M^-T)``, its covariance over
    ``sigma2``, in a fixed order (zeros when not ``ok``)."""
    out, ok, inv = _theta2(G2, theta, na, nb, r, max_cond)
    dg = np.zeros(r)
    if ok:
        for i in range(r):
            dg[i] = _sandwich_diag(inv, S2, i)
    return out, ok, dg


def point_gamma(view: "Stage2View | None", theta: np.ndarray, na: int, nb: int, r: int) -> list[float]:
    """``gamma`` without standard errors with the Stage I ``theta``: Stage II (48) of ``view``
    (:meth:`Stage2View.point`) when it is given and solvable, else (20)/(38) read off ``theta``."""
    gamma = None if view is None else view.point(theta, na, nb, r)
    return gamma_direct(theta, na, nb, r)[0].tolist() if gamma is None else gamma


@functools.lru_cache(maxsize=1)
def compiled_point() -> Callable[..., tuple[np.ndarray, bool, np.ndarray]]:
    """:func:`_point`, compiled (numba required)."""
    return kernels.compile_functions((_gauss_jordan, _sandwich_diag, _theta2, _point))["_point"]


@dataclass(slots=True, eq=False)  # never changed once made; not frozen, which costs 3x to make on every read
class Stage2View:
    """The Stage II sums at a snapshot and the rows of the unfinished block (``None``: none), as
    :class:`~online_wiener.online.stage1.InformationView`."""

    G2: np.ndarray
    S2: np.ndarray
    Z2: np.ndarray | None
    Q2: np.ndarray | None
    lam: float
    # made on the first read: (G2, S2) with the rows
    _made: list[Any] = field(default_factory=list, repr=False, compare=False)

    def _with_rows(self) -> tuple[np.ndarray, np.ndarray]:
        if self._made:
            return self._made[0]
        G2, S2 = self.G2, self.S2
        if self.Z2 is not None:
            assert self.Q2 is not None
            G2, S2 = add_rows(G2, self.Z2, self.Q2, self.lam), add_rows(S2, self.Z2, self.Z2, self.lam)
        self._made.append((G2, S2))
        return G2, S2

    def point(self, theta: np.ndarray, na: int, nb: int, r: int) -> list[float] | None:
        """``gamma`` of (48) without its standard errors (the compiled :func:`_point` when the
        compiled kernels are in use, else :meth:`solve`'s); ``None`` as :meth:`solve`."""
        if compiled_folds() is None:
            solved = self.solve(theta, 0.0, na, nb, r)
            return None if solved is None else solved[0]
        got = self._compiled(theta, na, nb, r)
        return None if got is None else got[0]

    def _compiled(self, theta: np.ndarray, na: int, nb: int, r: int) -> tuple[list[float], np.ndarray] | None:
        """``(gamma, d)`` of the compiled :func:`_point` (``None``: not solvable), made once per
        view and Stage I estimate."""
        made = self._made
        if len(made) > 1 and made[1][0] is theta:
            return made[1][1]
        G2, S2 = self._with_rows()
        theta2, ok, d = compiled_point()(G2, S2, theta, na, nb, r, STAGE2_MAX_COND)
        got = None
        if ok:
            t2 = theta2.tolist()
            got = [t2[0], 1.0] + t2[1:], d
        del made[1:]
        made.append((theta, got))
        return got

    def solve(self, theta: np.ndarray, sigma2: float, na: int, nb: int,
              r: int) -> tuple[list[float], list[float]] | None:
        """``(gamma, se_gamma)`` from (48) with the Stage I ``theta``; ``None`` when the system is
        singular or too badly conditioned (:data:`~online_wiener.linalg.STAGE2_MAX_COND`).  With
        the compiled kernels both are :func:`_point`'s (its test decides)."""
        if compiled_folds() is not None:
            got = self._compiled(theta, na, nb, r)
            if got is None:
                return None
            se2 = std_errors(sigma2, got[1])
            return got[0], [se2[0], 0.0] + se2[1:]
        G2, S2 = self._with_rows()
        k = r * (na + 1)
        c = np.array([1.0] + theta[:na].tolist())
        M = G2[:, :k].reshape(r, r, na + 1) @ c
        rhs = G2[:, -1] - G2[:, k : k + na + nb] @ theta[: na + nb]
        try:
            Minv = np.linalg.inv(M)
        except np.linalg.LinAlgError:
            Minv = None
        # max-norm condition estimate: cheap, within a factor r^2 of the 2-norm one
        if Minv is None or float(np.abs(M).max()) * float(np.abs(Minv).max()) * r >= STAGE2_MAX_COND:
            return None
        theta2 = (-(Minv @ rhs)).tolist()
        if not all(map(math.isfinite, theta2)):
            return None
        se2 = std_errors(sigma2, ((Minv @ S2) * Minv).sum(axis=1))
        return [theta2[0], 1.0] + theta2[1:], [se2[0], 0.0] + se2[1:]


class Stage2Sums:
    """``G2 = sum w z-bar_i q_i^T`` and ``S2 = sum w z-bar_i z-bar_i^T`` (instruments (44))."""

    def __init__(self, na: int, nb: int, r: int) -> None:
        self.G2 = np.zeros((r, stage2_row_length(na, nb, r)))
        self.S2 = np.zeros((r, r))

    def add_block(self, Z2: np.ndarray, Q2: np.ndarray, decay: float, w: np.ndarray | None,
                  sums: BlockSums | None = None) -> int:
        """Fold a block in; 1 (sums restarted from zero) when they are not finite, else 0.  With
        ``sums`` (the block's weighted sums kept by the compiled path) the compiled combination."""
        if sums is None:
            Z2w = Z2 if w is None else Z2 * w[:, None]
            G2 = decay * self.G2 + Z2w.T @ Q2
            S2 = decay * self.S2 + Z2w.T @ Z2
            fin = finite(G2, S2)
        else:
            k = compiled_folds()
            assert k is not None
            G2, S2, fin = k["stage2_step"](self.G2, self.S2, sums.acc, sums.Z2Q2, sums.Z2Z2, decay)
        if fin:
            self.G2, self.S2 = G2, S2
            return 0
        self.G2, self.S2 = np.zeros_like(G2), np.zeros_like(S2)
        return 1

    def view(self, Z2: np.ndarray | None, Q2: np.ndarray | None, lam: float) -> Stage2View:
        return Stage2View(self.G2, self.S2, Z2, Q2, lam)

    def state_dict(self) -> dict[str, Any]:
        return {"G2": self.G2.tolist(), "S2": self.S2.tolist()}

    def load(self, d: Mapping[str, Any]) -> None:
        self.G2, self.S2 = array_from(d["G2"], self.G2.shape), array_from(d["S2"], self.S2.shape)
