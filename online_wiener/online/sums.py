"""Stage I in information form: the sums of LS (24) and IV (36), and the residual variance.

``G = G0 + sum w_i z_i x_i^T`` and ``h = sum w_i z_i y_i`` (``z = x`` for LS, ``G0 = p0^{-1}``),
``theta = G^{-1} h``.  With ``lambda = 1`` and fixed instruments this is the batch solution
exactly, and unlike the covariance-form recursion it does not drift on the badly
conditioned transformed model (condition numbers of 1e7 are common).

Forgetting (``lambda < 1``) weights sample ``i`` by ``lambda^(n - i)`` and forgets *towards
the prior*: ``G <- lambda^m G + (1 - lambda^m) G0 + ...`` and
``h <- lambda^m h + (1 - lambda^m) G0 theta + ...`` (anchored at the current estimate), so
``G >= G0`` always and the covariance stays bounded by ``p0`` during poor excitation
(anti-windup) while the estimate stays where it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..linalg import finite, solve_or_none
from ..model import is_stable

__all__ = ["block_weights", "add_rows", "InformationSums", "LSSums", "IVSums", "ResidualVariance",
           "array_from"]


def block_weights(lam: float, m: int) -> tuple[float, np.ndarray | None]:
    """``(lambda^m, [lambda^(m-1), .., 1])`` for a block of ``m`` rows; ``(1, None)`` without forgetting."""
    if lam == 1.0:
        return 1.0, None
    return lam**m, lam ** np.arange(m - 1, -1, -1, dtype=float)


def add_rows(S: np.ndarray, Z: np.ndarray, V: np.ndarray, lam: float) -> np.ndarray:
    """``lambda^m S + sum_k lambda^(m-1-k) z_k v_k^T`` over the rows of an unfinished block."""
    if lam == 1.0:
        return S + Z.T @ V
    m = Z.shape[0]
    w = lam ** np.arange(m - 1, -1, -1, dtype=float)
    return lam**m * S + (Z * w[:, None]).T @ V


def array_from(value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A float array of ``shape`` from a state dict entry (``ValueError`` on a wrong size)."""
    return np.array(value, dtype=float).reshape(shape)


class InformationSums:
    """``G``, ``h`` and the solved ``theta`` of one Stage I estimator (see the subclasses)."""

    def __init__(self, G0: np.ndarray) -> None:
        self.G = G0.copy()
        self.h = np.zeros(G0.shape[0])
        self.theta = np.zeros(G0.shape[0])

    def _fold(self, G0: np.ndarray, Zw: np.ndarray, X: np.ndarray, Y: np.ndarray,
              decay: float) -> tuple[np.ndarray, np.ndarray]:
        G = decay * self.G + (1.0 - decay) * G0 + Zw.T @ X
        h = decay * self.h + (1.0 - decay) * (G0 @ self.theta) + Zw.T @ Y
        return G, h

    def state_dict(self) -> dict[str, Any]:
        return {"G": self.G.tolist(), "h": self.h.tolist(), "theta": self.theta.tolist()}

    def load(self, d: Mapping[str, Any]) -> None:
        p = self.h.size
        self.G, self.h, self.theta = array_from(d["G"], (p, p)), array_from(d["h"], (p,)), array_from(d["theta"], (p,))


class LSSums(InformationSums):
    """Least squares (24): ``z = x``, ``G`` kept symmetric."""

    def add_block(self, G0: np.ndarray, X: np.ndarray, Y: np.ndarray, decay: float,
                  w: np.ndarray | None) -> int:
        """Fold a block in and solve; 1 (a reset to the prior) when the sums are not finite, else 0."""
        Xw = X if w is None else X * w[:, None]
        G, h = self._fold(G0, Xw, X, Y, decay)
        G = 0.5 * (G + G.T)
        theta = solve_or_none(G, h)
        if finite(G, h):
            self.G, self.h = G, h
            if theta is not None:
                self.theta = theta
            return 0
        self.G, self.h = G0.copy(), np.zeros(self.h.size)
        return 1


class IVSums(InformationSums):
    """Instrumental variables (36) with the instrument moment ``S_zz = sum w z z^T`` for the
    standard errors; ``stable`` says whether the last solve gave a stable ``A`` (an IV estimate
    with an unstable ``A`` is never reported)."""

    def __init__(self, G0: np.ndarray, na: int) -> None:
        super().__init__(G0)
        self.na = na
        self.Szz = np.zeros_like(G0)
        self.stable = True

    def start_from(self, theta: np.ndarray) -> None:
        """Start the IV sums (from the prior alone: LS rows would bias them) at ``theta``."""
        self.theta = theta.copy()

    def add_block(self, G0: np.ndarray, X: np.ndarray, Z: np.ndarray, Y: np.ndarray, decay: float,
                  w: np.ndarray | None, ls: LSSums) -> int:
        """Fold a block in and solve; on non-finite sums restart from the LS sums and return 1."""
        Zw = Z if w is None else Z * w[:, None]
        G, h = self._fold(G0, Zw, X, Y, decay)
        Szz = decay * self.Szz + Zw.T @ Z
        if finite(G, h, Szz):
            self.G, self.h, self.Szz = G, h, Szz
            theta = solve_or_none(G, h)
            if theta is not None:
                self.theta = theta
            self.stable = theta is not None and is_stable(self.theta[: self.na])
            return 0
        self.G, self.h = ls.G.copy(), ls.h.copy()
        self.Szz = np.zeros_like(self.Szz)
        return 1

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "Szz": self.Szz.tolist(), "stable": self.stable}

    def load(self, d: Mapping[str, Any]) -> None:
        super().load(d)
        self.Szz = array_from(d["Szz"], self.Szz.shape)
        self.stable = bool(d["stable"])


@dataclass
class ResidualVariance:
    """Weighted mean square ``sigma2`` of the a-posteriori Stage I residuals, per block."""

    sigma2: float = 0.0
    wsum: float = 0.0

    def add_block(self, res: np.ndarray, decay: float, w: np.ndarray | None) -> None:
        wsum = float(res.size) if w is None else float(w.sum())
        rss = float(res @ res) if w is None else float((w * res) @ res)
        total = decay * self.wsum + wsum
        if math.isfinite(rss) and total > 0:
            self.sigma2 = (decay * self.wsum * self.sigma2 + rss) / total
            self.wsum = total

    def state_dict(self) -> dict[str, Any]:
        return {"sigma2": self.sigma2, "wsum": self.wsum}

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any]) -> "ResidualVariance":
        return cls(float(d["sigma2"]), float(d["wsum"]))
