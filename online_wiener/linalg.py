"""The regularised solves and the conditioning limit shared by batch, online and likelihood.

One home for how the project solves its (often badly conditioned) linear systems: the
normal/IV systems (24), (36), (48) of the batch estimators, the information-form Stage I
of the online identifier, and the scoring systems of the likelihood.  Every solve
equilibrates (divides the columns, or rows and columns, by their norms) before it
factorises: the transformed model (21)-(23) mixes powers ``y^j`` of very different size.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import EstimationError

__all__ = [
    "MAX_CONDITION",
    "STAGE2_MAX_COND",
    "finite",
    "solve_or_none",
    "solve_checked",
    "equilibrate",
    "solve_psd",
    "covariance",
]

#: Largest condition number accepted for a solved system (batch normal/IV systems,
#: the likelihood's information).
MAX_CONDITION = 1e14

#: The limit of the online Stage II solve (48), whose condition is *estimated* by the
#: max-norm product ``r |M|_max |M^-1|_max``, which can exceed the 2-norm condition by
#: up to ``r^2`` (about 100 for the orders used): the same limit, with that margin.
STAGE2_MAX_COND = MAX_CONDITION / 100.0


def finite(*arrays: np.ndarray) -> bool:
    """Whether every entry is finite (one reduction per array: a non-finite entry makes the sum non-finite)."""
    for a in arrays:
        if not math.isfinite(a.sum()):
            return False
    return True


def solve_or_none(G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    """``G^{-1} h`` with column equilibration; ``None`` when singular or non-finite (the online solves).

    Examples
    --------
    >>> solve_or_none(np.array([[2.0, 0.0], [0.0, 4.0]]), np.array([1.0, 1.0])).tolist()
    [0.5, 0.25]
    >>> solve_or_none(np.zeros((2, 2)), np.ones(2)) is None
    True
    """
    scale = np.sqrt(np.einsum("ij,ij->j", G, G))
    if not finite(scale) or not scale.all():
        return None
    try:
        sol = np.linalg.solve(G / scale, h) / scale
    except np.linalg.LinAlgError:
        return None
    return sol if finite(sol) else None


def solve_checked(M: np.ndarray, rhs: np.ndarray, what: str) -> tuple[np.ndarray, float]:
    """Solve a square system with column equilibration; return the solution and the condition number.

    Raises
    ------
    EstimationError
        Non-finite entries, or a condition number above :data:`MAX_CONDITION` (``what`` names the system).
    """
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(rhs))):
        raise EstimationError(f"{what}: the system has non-finite entries (overflow)")
    scale = np.sqrt(np.sum(M * M, axis=0))
    scale[scale == 0] = 1.0
    Ms = M / scale
    cond = float(np.linalg.cond(Ms))
    if not np.isfinite(cond) or cond > MAX_CONDITION:
        raise EstimationError(f"{what}: singular system (condition number {cond:.3g}); is the input exciting?")
    return np.linalg.solve(Ms, rhs) / scale, cond


def equilibrate(M: np.ndarray, what: str = "ml") -> tuple[np.ndarray, float]:
    """Diagonal scaling ``d`` of a symmetric ``M`` and the condition number of ``M / (d d^T)``.

    Raises
    ------
    EstimationError
        A zero or non-finite diagonal entry, or a condition number above :data:`MAX_CONDITION`.
    """
    d = np.sqrt(np.abs(np.diag(M)))
    if not np.all(np.isfinite(d)) or np.any(d == 0):
        raise EstimationError(f"{what}: singular information matrix (a parameter has no influence on the "
                              "likelihood); is the input exciting and are the orders not too high?")
    cond = float(np.linalg.cond(M / np.outer(d, d)))
    if not math.isfinite(cond) or cond > MAX_CONDITION:
        raise EstimationError(f"{what}: singular information matrix (condition number {cond:.3g}); "
                              "is the input exciting and are the orders not too high?")
    return d, cond


def solve_psd(M: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Minimum-norm solution of ``M x = rhs`` for a positive semi-definite ``M`` (equilibrated eigen-solve).

    Used on the monotonicity boundary of the likelihood, whose coordinates degenerate where
    the touching point is a root of ``g'`` of order higher than two.
    """
    d = np.sqrt(np.abs(np.diag(M)))
    d[d == 0] = 1.0
    w, V = np.linalg.eigh(M / np.outer(d, d))
    keep = w > 1e-13 * float(w.max())
    x = V[:, keep] @ ((V[:, keep].T @ (rhs / d)) / w[keep])
    return x / d


def covariance(M: np.ndarray) -> np.ndarray:
    """``M^{-1}`` of a symmetric information matrix, inverted equilibrated."""
    d = np.sqrt(np.abs(np.diag(M)))
    d[d == 0] = 1.0
    return np.linalg.inv(M / np.outer(d, d)) / np.outer(d, d)
