"""The parametrisations of the polynomial Wiener model and the maps between them.

Three vectors describe the same model (orders ``na, nb, r``; ``gamma_1 = 1`` (A4)):

``theta`` (22)
    the Stage I transformed parameters of (21)-(23):
    ``[a_1..a_na, b_1..b_nb, alpha_0, alpha_2(0..na), .., alpha_r(0..na)]`` with
    ``alpha_0 = gamma_0 (1 + sum a)`` (38) and ``alpha_j(m) = a_m gamma_j`` (``a_0 = 1``) (20).
``p`` (also ``phi``)
    the free parameters ``(a_1..a_na, b_1..b_nb, gamma_0, gamma_2..gamma_r)`` of the
    likelihood (:func:`parameter_names`, :func:`pack`, :func:`unpack`).
``w(p)``
    the coefficients of the equation error as a bilinear form in ``p``:
    ``e_i = A(q) g(y_i) - B(q) u_i = w(p)^T v_i`` with ``v_i`` the lagged output powers
    ``y_{i-k}^j`` (``k = 0..na``, ``j = 0..r``, row-major) followed by ``u_{i-1}..u_{i-nb}``,
    so ``sum e_i^2 = w^T S w`` with ``S = sum v_i v_i^T`` (:func:`w_of`, :func:`w_jacobian`).

Used by the batch estimators, the likelihood, the bounds and the online identifier.
"""

from __future__ import annotations

import numpy as np

from .errors import ModelError
from .model import WienerModel

__all__ = [
    "parameter_names", "pack", "unpack", "gamma_of", "split_theta", "gamma_direct", "w_size", "w_of", "w_jacobian",
]


def parameter_names(na: int, nb: int, r: int) -> list[str]:
    """Names of the free parameters ``p``, in order.

    Examples
    --------
    >>> parameter_names(2, 1, 3)
    ['a1', 'a2', 'b1', 'gamma0', 'gamma2', 'gamma3']
    """
    return ([f"a{m}" for m in range(1, na + 1)] + [f"b{m}" for m in range(1, nb + 1)]
            + ["gamma0"] + [f"gamma{j}" for j in range(2, r + 1)])


def pack(model: WienerModel) -> np.ndarray:
    """The free parameter vector ``p = (a, b, gamma_0, gamma_2..gamma_r)`` of ``model``.

    Examples
    --------
    >>> pack(WienerModel(a=[-0.5], b=[1.0], gamma=[0.1, 1.0, 0.3])).tolist()
    [-0.5, 1.0, 0.1, 0.3]
    """
    return np.concatenate((model.a, model.b, model.gamma[:1], model.gamma[2:]))


def gamma_of(p: np.ndarray, na: int, nb: int, fixed: float = 1.0) -> np.ndarray:
    """``gamma = (gamma_0, 1, gamma_2..gamma_r)`` from ``p`` (or, with ``fixed = 0``, the
    standard errors of ``gamma`` from those of ``p``).

    Examples
    --------
    >>> gamma_of(np.array([-0.5, 1.0, 0.1, 0.3]), 1, 1).tolist()
    [0.1, 1.0, 0.3]
    """
    return np.concatenate((p[na + nb : na + nb + 1], [fixed], p[na + nb + 1 :]))


def unpack(p: np.ndarray, na: int, nb: int, r: int) -> WienerModel:
    """Inverse of :func:`pack` (``gamma_1 = 1`` is put back).

    Raises
    ------
    ModelError
        If ``p`` has the wrong length or a non-finite entry.
    """
    p = np.asarray(p, dtype=float).reshape(-1)
    if p.size != na + nb + r:
        raise ModelError(f"parameter vector must have na + nb + r = {na + nb + r} entries, got {p.size}")
    return WienerModel(a=p[:na], b=p[na : na + nb], gamma=gamma_of(p, na, nb))


def split_theta(theta: np.ndarray, na: int, nb: int) -> tuple[np.ndarray, np.ndarray]:
    """Copies of ``a`` and ``b`` from ``theta`` (22)."""
    return theta[:na].copy(), theta[na : na + nb].copy()


def gamma_direct(theta: np.ndarray, na: int, nb: int, r: int,
                 sd: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``gamma`` read off ``theta`` (22): ``gamma_0`` from (38), ``gamma_j = alpha_j(0)`` (20).

    ``sd`` are standard errors of ``theta``; those of ``gamma`` are returned beside it
    (zeros without ``sd``; 0 for the fixed ``gamma_1``).  A degenerate ``1 + sum a = 0``
    gives ``gamma_0 = 0``.

    Examples
    --------
    >>> theta = np.array([-0.5, 1.0, 0.05, 0.3, -0.15])   # na = nb = 1, r = 2, gamma = (0.1, 1, 0.3)
    >>> gamma_direct(theta, 1, 1, 2)[0].tolist()
    [0.1, 1.0, 0.3]
    """
    gamma = np.empty(r + 1)
    se = np.zeros(r + 1)
    base = na + nb
    s = 1.0 + float(np.sum(theta[:na]))
    gamma[0] = theta[base] / s if s != 0.0 else 0.0
    gamma[1] = 1.0
    if sd is not None:
        se[0] = sd[base] / abs(s) if s != 0.0 else 0.0
    for j in range(2, r + 1):
        k = base + 1 + (j - 2) * (na + 1)
        gamma[j] = theta[k]
        if sd is not None:
            se[j] = sd[k]
    return gamma, se


def w_size(na: int, nb: int, r: int) -> int:
    """Length ``D = (na + 1)(r + 1) + nb`` of ``w(p)`` and ``v_i``."""
    return (na + 1) * (r + 1) + nb


def w_of(p: np.ndarray, na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    """``w(p)`` (module notes) and ``gamma``.

    Examples
    --------
    >>> w, gamma = w_of(np.array([-0.5, 2.0, 0.1, 0.3]), 1, 1, 2)
    >>> w.tolist(), gamma.tolist()
    ([0.1, 1.0, 0.3, -0.05, -0.5, -0.15, -2.0], [0.1, 1.0, 0.3])
    """
    c = np.concatenate(([1.0], p[:na]))
    gam = np.concatenate(([p[na + nb], 1.0], p[na + nb + 1 :]))
    wv = np.empty(w_size(na, nb, r))
    wv[: (na + 1) * (r + 1)] = np.outer(c, gam).ravel()
    wv[(na + 1) * (r + 1) :] = -p[na : na + nb]
    return wv, gam


def w_jacobian(p: np.ndarray, na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``w(p)``, ``J = d w / d p`` (``D x (na + nb + r)``) and ``gamma``."""
    wv, gam = w_of(p, na, nb, r)
    c = np.concatenate(([1.0], p[:na]))
    J = np.zeros((wv.size, na + nb + r))
    for mm in range(1, na + 1):
        J[mm * (r + 1) : (mm + 1) * (r + 1), mm - 1] = gam
    for mm in range(nb):
        J[(na + 1) * (r + 1) + mm, na + mm] = -1.0
    for col, j in enumerate([0] + list(range(2, r + 1))):
        J[np.arange(na + 1) * (r + 1) + j, na + nb + col] = c
    return wv, J, gam
