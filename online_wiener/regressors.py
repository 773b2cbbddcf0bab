"""Regressors and instruments of the transformed model (Stage I) and of Stage II.

Layout of the Stage I parameter vector (22), ``p = na + nb + 1 + (r - 1)(na + 1)``::

    theta = [a_1..a_na, b_1..b_nb, alpha_00, alpha_20..alpha_2na, ..., alpha_r0..alpha_rna]

with (19) ``alpha_00 = (1 + sum a_m) gamma_0`` and (20) ``alpha_j0 = gamma_j``,
``alpha_jm = a_m gamma_j``.  The regressor (23), with the constant ``-1`` missing from the paper
and the power ``j`` of (18) (``docs/paper-notes.md``, "(18)" and "(23)")::

    x_i = [-y_{i-1}..-y_{i-na}, u_{i-1}..u_{i-nb}, -1, -y_i^2..-y_{i-na}^2, ..., -y_i^r..-y_{i-na}^r]

and the instruments (35) put the simulated linear output ``s^_i = B/A u_i`` (34)
in place of ``y`` and ``+1`` in the constant slot.  Row ``k`` of every matrix
here belongs to sample ``i = n0 + k`` with ``n0 = max(na, nb)``.
"""

from __future__ import annotations

import numpy as np

from .errors import DataError

__all__ = [
    "n_params",
    "start_index",
    "powers",
    "stage1_regressors",
    "stage1_instruments",
    "theta_from_model",
    "stage2_s_tilde",
    "stage2_regressors",
    "stage2_instruments",
]


def n_params(na: int, nb: int, r: int) -> int:
    """Number of Stage I parameters, ``na + nb + (r - 1)(na + 1) + 1`` (Section 3.1)."""
    return na + nb + (r - 1) * (na + 1) + 1


def start_index(na: int, nb: int) -> int:
    """First sample with a complete regressor, ``n0 = max(na, nb)``."""
    return max(na, nb)


def powers(y: np.ndarray, r: int) -> np.ndarray:
    """``out[..., j - 1] = y ** j`` for ``j = 1..r`` by repeated multiplication.

    The recursive identifier computes its powers by the same repeated
    multiplication, so batch and recursive regressors are equal to the bit.
    """
    y = np.asarray(y, dtype=float)
    out = np.empty(y.shape + (r,))
    out[..., 0] = y
    for j in range(1, r):
        out[..., j] = out[..., j - 1] * y
    return out


def _check(u: np.ndarray, y: np.ndarray, na: int, nb: int) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(u, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if u.size != y.size:
        raise DataError(f"u and y differ in length ({u.size} vs {y.size})")
    if u.size <= start_index(na, nb):
        raise DataError(f"need more than max(na, nb) = {start_index(na, nb)} samples, got {u.size}")
    return u, y


def _build(sig: np.ndarray, u: np.ndarray, na: int, nb: int, r: int, const: float) -> np.ndarray:
    n0 = start_index(na, nb)
    n = u.size - n0
    pw = powers(sig, r)
    X = np.empty((n, n_params(na, nb, r)))
    col = 0
    for m in range(1, na + 1):
        X[:, col] = -sig[n0 - m : n0 - m + n]
        col += 1
    for m in range(1, nb + 1):
        X[:, col] = u[n0 - m : n0 - m + n]
        col += 1
    X[:, col] = const
    col += 1
    for j in range(2, r + 1):
        for m in range(0, na + 1):
            X[:, col] = -pw[n0 - m : n0 - m + n, j - 1]
            col += 1
    return X


def stage1_regressors(u: np.ndarray, y: np.ndarray, na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Regressor matrix ``X`` (rows ``x_i^T``, eq. (23)) and target ``y_i`` for ``i >= n0``."""
    u, y = _check(u, y, na, nb)
    return _build(y, u, na, nb, r, -1.0), y[start_index(na, nb) :].copy()


def stage1_instruments(u: np.ndarray, s_hat: np.ndarray, na: int, nb: int, r: int) -> np.ndarray:
    """Instrument matrix ``Z`` (rows ``z_i^T``, eq. (35)) from ``s^ = B/A u`` (34)."""
    u, s_hat = _check(u, s_hat, na, nb)
    return _build(s_hat, u, na, nb, r, 1.0)


def theta_from_model(a: np.ndarray, b: np.ndarray, gamma: np.ndarray) -> np.ndarray:
    """True transformed parameters (27)-(29) from ``(a, b, gamma)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    gamma = np.asarray(gamma, dtype=float)
    c = np.concatenate(([1.0], a))
    alpha = [np.array([(1.0 + a.sum()) * gamma[0]])]
    for j in range(2, gamma.size):
        alpha.append(gamma[j] * c)
    return np.concatenate([a, b] + alpha)


def stage2_s_tilde(u: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``s~_i = x~_i^T theta_1`` (40)-(41), aligned with the data (index ``i``).

    Uses measured ``y_{i-m}`` and ``u_{i-m}``; lags before the first sample count as zero.
    """
    u = np.asarray(u, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    n = u.size
    s = np.zeros(n)
    for m, am in enumerate(a, start=1):
        s[m:] -= am * y[: n - m]
    for m, bm in enumerate(b, start=1):
        s[m:] += bm * u[: n - m]
    return s


def _stage2_matrix(sig: np.ndarray, a: np.ndarray, r: int, n0: int) -> np.ndarray:
    """Rows ``[1 + sum a, w_i^2 + sum a_m w_{i-m}^2, ..., w_i^r + ...]`` for ``i >= n0``."""
    n = sig.size - n0
    pw = powers(sig, r)
    out = np.empty((n, r))
    out[:, 0] = 1.0 + float(np.sum(a))
    for j in range(2, r + 1):
        col = pw[n0 : n0 + n, j - 1].copy()
        for m, am in enumerate(a, start=1):
            col += am * pw[n0 - m : n0 - m + n, j - 1]
        out[:, j - 1] = col
    return out


def stage2_regressors(y: np.ndarray, a: np.ndarray, nb: int, r: int) -> np.ndarray:
    """Stage II regressor ``x-bar_i`` (43) for ``i >= n0``."""
    return _stage2_matrix(np.asarray(y, dtype=float), np.asarray(a, dtype=float), r, start_index(len(a), nb))


def stage2_instruments(w: np.ndarray, a: np.ndarray, nb: int, r: int, n0: int | None = None) -> np.ndarray:
    """Stage II instruments ``z-bar_i`` (44) built from a signal ``w``.

    The paper uses ``w = s~`` (41); the ``"simulated"`` variant uses ``w = s^ = B/A u``.
    ``w`` must be aligned with the data (index ``i``); rows start at ``n0``.
    """
    a = np.asarray(a, dtype=float)
    return _stage2_matrix(np.asarray(w, dtype=float), a, r, start_index(len(a), nb) if n0 is None else n0)
