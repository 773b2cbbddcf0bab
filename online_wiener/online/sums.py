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

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, NamedTuple

import numpy as np

from .. import kernels
from ..linalg import finite, solve_or_none
from ..model import is_stable

__all__ = ["block_weights", "add_rows", "InformationSums", "LSSums", "IVSums", "ResidualVariance",
           "array_from", "compiled_folds", "BlockSums"]


class BlockSums(NamedTuple):
    """The weighted sums of a block's rows (``sum_k lambda^(m-1-k) z_k v_k^T``), kept row by row by
    the compiled path in one array ``acc``, and where each starts in it
    (:func:`~online_wiener.online.rowkernels.sum_offsets`): ``X^T X``, ``X^T Y``, ``Y^T Y``,
    ``Z^T X``, ``Z^T Y``, ``Z^T Z``, ``Z2^T Q2``, ``Z2^T Z2`` (row-major)."""

    acc: np.ndarray
    XX: int
    XY: int
    YY: int
    ZX: int
    ZY: int
    ZZ: int
    Z2Q2: int
    Z2Z2: int


# --------------------------------------------------------------------------- compiled twins
# The block step's folds and solves as fixed-order loops (no BLAS, no FMA contraction), compiled
# by numba, for the compiled per-sample path: it keeps the block's weighted sums row by row
# (online_wiener.online.rowkernels), and the block step combines them with the information sums.
# The numpy expressions of the classes below are the reference.  The same formulas, in the same
# association.

def _combine(G: np.ndarray, h: np.ndarray, G0: np.ndarray, theta: np.ndarray, acc: np.ndarray, oT: int, ot: int,
             decay: float, sym: bool) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`InformationSums._fold` from the block's sums ``T = sum w z x^T``, ``t = sum w z y``
    (at ``oT``, ``ot`` in ``acc``; and the LS symmetrisation with ``sym``): new arrays."""
    p = G.shape[0]
    keep = 1.0 - decay
    Gn = np.empty((p, p))
    hn = np.empty(p)
    for a in range(p):
        g0t = 0.0
        for b in range(p):
            g0t += G0[a, b] * theta[b]
            Gn[a, b] = (decay * G[a, b] + keep * G0[a, b]) + acc[oT + a * p + b]
        hn[a] = (decay * h[a] + keep * g0t) + acc[ot + a]
    if sym:
        for a in range(p):
            for b in range(a + 1, p):
                v = 0.5 * (Gn[a, b] + Gn[b, a])
                Gn[a, b] = v
                Gn[b, a] = v
    return Gn, hn


def _decayed(S: np.ndarray, acc: np.ndarray, o: int, decay: float) -> np.ndarray:
    """``decay S + T`` (``T`` at ``o`` in ``acc``, of the shape of ``S``), a new array."""
    n1, n2 = S.shape
    out = np.empty((n1, n2))
    for a in range(n1):
        for b in range(n2):
            out[a, b] = decay * S[a, b] + acc[o + a * n2 + b]
    return out


def _equilibrated(G: np.ndarray, A: np.ndarray, scale: np.ndarray) -> bool:
    """``A = G diag(1 / scale)`` with ``scale`` the columns' 2-norms; ``False`` when one is zero
    or not finite."""
    p = G.shape[0]
    for j in range(p):
        acc = 0.0
        for i in range(p):
            acc += G[i, j] * G[i, j]
        scale[j] = math.sqrt(acc)
        if not (math.isfinite(scale[j]) and scale[j] != 0.0):
            return False
    for i in range(p):
        for j in range(p):
            A[i, j] = G[i, j] / scale[j]
    return True


def _gauss_jordan(A: np.ndarray, inv: np.ndarray) -> bool:
    """``inv = A^-1`` by Gauss-Jordan elimination with partial pivoting (``A`` is reduced to the
    identity, ``inv`` starts as it); ``False`` when a pivot is zero."""
    n = A.shape[0]
    for c in range(n):
        piv = c
        for i in range(c + 1, n):
            if abs(A[i, c]) > abs(A[piv, c]):
                piv = i
        if not abs(A[piv, c]) > 0.0:
            return False
        for j in range(n):
            t = A[c, j]
            A[c, j] = A[piv, j]
            A[piv, j] = t
            t = inv[c, j]
            inv[c, j] = inv[piv, j]
            inv[piv, j] = t
        d = A[c, c]
        for j in range(n):
            A[c, j] = A[c, j] / d
            inv[c, j] = inv[c, j] / d
        for i in range(n):
            if i != c:
                f = A[i, c]
                if f != 0.0:
                    for j in range(n):
                        A[i, j] -= f * A[c, j]
                        inv[i, j] -= f * inv[c, j]
    return True


def _sandwich_diag(inv: np.ndarray, S: np.ndarray, i: int) -> float:
    """``(inv S inv^T)[i, i]`` in a fixed order."""
    n = inv.shape[0]
    v = 0.0
    for j in range(n):
        acc = 0.0
        for k in range(n):
            acc += S[j, k] * inv[i, k]
        v += inv[i, j] * acc
    return v


def _solve(G: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, bool]:
    """:func:`~online_wiener.linalg.solve_or_none`: column equilibration, then LU with partial
    pivoting; ``(x, False)`` when singular or non-finite."""
    p = G.shape[0]
    x = np.zeros(p)
    scale = np.empty(p)
    A = np.empty((p, p))
    if not _equilibrated(G, A, scale):
        return x, False
    b = h.copy()
    for c in range(p):
        piv = c
        big = abs(A[c, c])
        for i in range(c + 1, p):
            if abs(A[i, c]) > big:
                big = abs(A[i, c])
                piv = i
        if not big > 0.0:
            return x, False
        if piv != c:
            for j in range(p):
                tmp = A[c, j]
                A[c, j] = A[piv, j]
                A[piv, j] = tmp
            tmp = b[c]
            b[c] = b[piv]
            b[piv] = tmp
        for i in range(c + 1, p):
            f = A[i, c] / A[c, c]
            if f != 0.0:
                for j in range(c + 1, p):
                    A[i, j] -= f * A[c, j]
                b[i] -= f * b[c]
    for i in range(p - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, p):
            acc -= A[i, j] * x[j]
        x[i] = acc / A[i, i]
    for i in range(p):
        x[i] = x[i] / scale[i]
        if not math.isfinite(x[i]):
            return x, False
    return x, True


def _inverse_diag(G: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, bool]:
    """``diag(G^-1)`` (``S`` empty: LS) or ``diag(G^-1 S G^-T)`` (IV), the covariance of (24) or
    (36) over ``sigma2``: ``G^-1`` by Gauss-Jordan with partial pivoting on the column-equilibrated
    ``G`` (as :func:`_solve`), in a fixed order; ``(d, False)`` when singular or not finite."""
    p = G.shape[0]
    d = np.zeros(p)
    scale = np.empty(p)
    A = np.empty((p, p))
    inv = np.eye(p)
    if not (_equilibrated(G, A, scale) and _gauss_jordan(A, inv)):
        return d, False
    for i in range(p):  # G^-1 = diag(1 / scale) A^-1
        for j in range(p):
            inv[i, j] = inv[i, j] / scale[i]
    for i in range(p):
        v = inv[i, i] if S.shape[0] == 0 else _sandwich_diag(inv, S, i)
        if not math.isfinite(v):
            return d, False
        d[i] = v
    return d, True


def _residual(X: np.ndarray, Y: np.ndarray, theta: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """``(sum w, sum w (y - x^T theta)^2)`` of a block (``w`` empty: ones)."""
    wsum = 0.0
    rss = 0.0
    for k in range(X.shape[0]):
        acc = 0.0
        for j in range(X.shape[1]):
            acc += X[k, j] * theta[j]
        e = Y[k] - acc
        wk = w[k] if w.size else 1.0
        wsum += wk
        rss += (wk * e) * e
    return wsum, rss


_stable = kernels._stable  # the compiled Schur-Cohn test (online_wiener.model.is_stable)


def _finite(x: np.ndarray) -> bool:
    """:func:`~online_wiener.linalg.finite` of one array: its sum is finite."""
    acc = 0.0
    for v in x.ravel():
        acc += v
    return math.isfinite(acc)


def _ls_step(G: np.ndarray, h: np.ndarray, G0: np.ndarray, theta: np.ndarray, acc: np.ndarray, oT: int, ot: int,
             decay: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, bool]:
    """:meth:`LSSums.add_block` from the block's sums: ``(G, h, theta, solved, finite)``."""
    Gn, hn = _combine(G, h, G0, theta, acc, oT, ot, decay, True)
    x, ok = _solve(Gn, hn)
    return Gn, hn, x, ok, _finite(Gn) and _finite(hn)


def _iv_step(G: np.ndarray, h: np.ndarray, Szz: np.ndarray, G0: np.ndarray, theta: np.ndarray, acc: np.ndarray,
             oT: int, ot: int, oZ: int, decay: float,
             na: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool, bool, bool]:
    """:meth:`IVSums.add_block` from the block's sums: ``(G, h, Szz, theta, solved, stable, finite)``."""
    Gn, hn = _combine(G, h, G0, theta, acc, oT, ot, decay, False)
    Sn = _decayed(Szz, acc, oZ, decay)
    fin = _finite(Gn) and _finite(hn) and _finite(Sn)
    x, ok = _solve(Gn, hn)
    stable = ok and _stable(x, na, 1.0)
    return Gn, hn, Sn, x, ok, stable, fin


def _stage2_step(G2: np.ndarray, S2: np.ndarray, acc: np.ndarray, oG: int, oS: int,
                 decay: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """:meth:`~online_wiener.online.stage2.Stage2Sums.add_block` from the block's sums."""
    Gn = _decayed(G2, acc, oG, decay)
    Sn = _decayed(S2, acc, oS, decay)
    return Gn, Sn, _finite(Gn) and _finite(Sn)


_NO_WEIGHTS = np.empty(0)


def compiled_folds() -> dict[str, Callable[..., Any]] | None:
    """The compiled block steps ``ls_step``, ``iv_step``, ``stage2_step``, ``residual``, the
    solves ``solve`` and ``inverse_diag`` (the covariances of Stage I) and the stability test ``stable`` (:func:`online_wiener.kernels._stable`) when the compiled kernels are
    in use (:func:`online_wiener.kernels.name`), else ``None`` (the numpy reference)."""
    return None if kernels.name() == "numpy" else _compiled_folds()


@functools.lru_cache(maxsize=1)
def _compiled_folds() -> dict[str, Callable[..., Any]]:
    k = kernels.compile_functions((_combine, _decayed, _equilibrated, _gauss_jordan, _sandwich_diag, _solve,
                                   _inverse_diag, _residual, kernels._stable, _finite, _ls_step, _iv_step,
                                   _stage2_step))
    return {name.lstrip("_"): fn for name, fn in k.items()}


def _weights(w: np.ndarray | None) -> np.ndarray:
    return _NO_WEIGHTS if w is None else w


def block_weights(lam: float, m: int) -> tuple[float, np.ndarray | None]:
    """``(lambda^m, [lambda^(m-1), .., 1])`` for a block of ``m`` rows; ``(1, None)`` without forgetting.

    The powers are the C library's ``pow`` (Python's ``**`` on floats), the same bits on any x86-64
    CPU: numpy's array power is a SIMD kernel chosen by the CPU, and its AVX-512 one differs from
    the others in the last bit of some powers (so did the residual variance and the refinement's
    statistics of a run with forgetting).  Made once per ``(lambda, m)``; a new array each call.

    Examples
    --------
    >>> decay, w = block_weights(0.5, 3)
    >>> decay, w.tolist()
    (0.125, [0.25, 0.5, 1.0])
    """
    if lam == 1.0:
        return 1.0, None
    return lam**m, _powers(lam, m).copy()


@functools.lru_cache(maxsize=64)
def _powers(lam: float, m: int) -> np.ndarray:
    return np.array([lam**k for k in range(m - 1, -1, -1)])


def add_rows(S: np.ndarray, Z: np.ndarray, V: np.ndarray, lam: float) -> np.ndarray:
    """``lambda^m S + sum_k lambda^(m-1-k) z_k v_k^T`` over the rows of an unfinished block."""
    if lam == 1.0:
        return S + Z.T @ V
    decay, w = block_weights(lam, Z.shape[0])
    assert w is not None
    return decay * S + (Z * w[:, None]).T @ V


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
                  w: np.ndarray | None, sums: BlockSums | None = None) -> int:
        """Fold a block in and solve; 1 (a reset to the prior) when the sums are not finite, else 0.

        With ``sums`` (the block's weighted sums kept by the compiled path) the compiled
        combination and solve; else the numpy reference on the rows."""
        if sums is None:
            Xw = X if w is None else X * w[:, None]
            G, h = self._fold(G0, Xw, X, Y, decay)
            G = 0.5 * (G + G.T)
            theta = solve_or_none(G, h)
            fin = finite(G, h)
        else:
            G, h, theta, ok, fin = _compiled_folds()["ls_step"](self.G, self.h, G0, self.theta, sums.acc, sums.XX,
                                                                 sums.XY, decay)
            theta = theta if ok else None
        if fin:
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
                  w: np.ndarray | None, ls: LSSums, sums: BlockSums | None = None) -> int:
        """Fold a block in and solve; on non-finite sums restart from the LS sums and return 1
        (``sums`` as for :meth:`LSSums.add_block`)."""
        if sums is None:
            Zw = Z if w is None else Z * w[:, None]
            G, h = self._fold(G0, Zw, X, Y, decay)
            Szz = decay * self.Szz + Zw.T @ Z
            fin = finite(G, h, Szz)
            if fin:
                theta = solve_or_none(G, h)
                stable = theta is not None and is_stable(theta[: self.na])
        else:
            G, h, Szz, theta, ok, stable, fin = _compiled_folds()["iv_step"](
                self.G, self.h, self.Szz, G0, self.theta, sums.acc, sums.ZX, sums.ZY, sums.ZZ, decay, self.na)
            theta = theta if ok else None
        if fin:
            self.G, self.h, self.Szz = G, h, Szz
            if theta is not None:
                self.theta = theta
            self.stable = bool(stable)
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

    def add_block(self, X: np.ndarray, Y: np.ndarray, theta: np.ndarray, decay: float,
                  w: np.ndarray | None) -> None:
        """Fold in the residuals ``Y - X theta`` of a block."""
        k = compiled_folds()
        if k is None:
            res = Y - X @ theta
            wsum = float(res.size) if w is None else float(w.sum())
            rss = float(res @ res) if w is None else float((w * res) @ res)
        else:
            wsum, rss = k["residual"](X, Y, theta, _weights(w))
        total = decay * self.wsum + wsum
        if math.isfinite(rss) and total > 0:
            self.sigma2 = (decay * self.wsum * self.sigma2 + rss) / total
            self.wsum = total

    def state_dict(self) -> dict[str, Any]:
        return {"sigma2": self.sigma2, "wsum": self.wsum}

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any]) -> "ResidualVariance":
        return cls(float(d["sigma2"]), float(d["wsum"]))
