"""The batch instrumental-variables family: LS (24), IV (34)-(36), OVIV (37)-(38) and two-stage IV (39)-(48).

Import them from :mod:`online_wiener.batch`, which also names the exact maximum likelihood
estimator and dispatches by name (:func:`~online_wiener.batch.identify`).  This module
depends on no other estimator: the likelihood takes its starting points from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from . import regressors as R
from .delay import accepts_delay
from .errors import DataError, EstimationError
from .linalg import MAX_CONDITION, solve_checked
from .model import WienerModel, is_stable, stabilize
from .parametrisation import gamma_direct, split_theta

__all__ = [
    "BatchResult",
    "ls",
    "iv",
    "oviv",
    "two_stage_iv",
    "equation_error",
    "min_samples",
    "DEFAULT_STAGE2_INSTRUMENTS",
]

#: Default Stage II instrument variant, chosen by ``benchmarks/paper_tables.py``:
#: instruments from the simulated linear output ``s^ = B/A u`` beat the paper's
#: ``s~`` (41) at every noise level measured (see the README).
DEFAULT_STAGE2_INSTRUMENTS: Literal["simulated", "paper"] = "simulated"


@dataclass(frozen=True)
class BatchResult:
    """Outcome of a batch estimator.

    Attributes
    ----------
    model : WienerModel
        The estimated model.
    method : str
        ``"ls"``, ``"iv"``, ``"oviv"``, ``"2siv"`` (or ``"ml"``).
    theta : ndarray
        Stage I transformed parameters (22) the model was derived from.
    sigma2 : float
        Variance of the equation error ``e_i = A(q) g(y_i) - B(q) u_i`` of ``model``.
    cond : float
        Condition number of the last linear system solved.
    aux_stable : bool
        Whether every auxiliary model ``B/A`` the method simulated was stable as
        estimated (false: it was projected, see ``stability_actions``).
    stability_actions : int
        How many times an unstable auxiliary ``A`` was projected into the unit
        circle (:func:`~online_wiener.model.stabilize`) before simulation.
    iterations : int
        IV iterations used (0 for LS).
    stable : bool
        Whether the returned linear part ``A`` is stable.
    extra : dict
        Method-specific diagnostics (e.g. ``theta2``, ``instruments``).
    """

    model: WienerModel
    method: str
    theta: np.ndarray
    sigma2: float
    cond: float
    aux_stable: bool = True
    stability_actions: int = 0
    iterations: int = 0
    stable: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def diagnostics(self) -> dict[str, Any]:
        """JSON-able diagnostics (no NaN: non-finite numbers become ``None``)."""

        def clean(x: Any) -> Any:
            if isinstance(x, np.ndarray):
                return [clean(v) for v in x.tolist()]
            if isinstance(x, (list, tuple)):
                return [clean(v) for v in x]
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, (float, np.floating)):
                return float(x) if np.isfinite(x) else None
            if isinstance(x, np.integer):
                return int(x)
            if isinstance(x, np.bool_):
                return bool(x)
            return x

        return clean(
            {
                "theta": self.theta,
                "sigma2": self.sigma2,
                "cond": self.cond,
                "aux_stable": self.aux_stable,
                "stability_actions": self.stability_actions,
                "iterations": self.iterations,
                "stable": self.stable,
                **self.extra,
            }
        )


def min_samples(na: int, nb: int, r: int) -> int:
    """Fewest samples the batch estimators accept: ``max(na, nb)`` + the Stage I parameter count.

    Examples
    --------
    >>> min_samples(2, 2, 5)
    19
    """
    return R.start_index(na, nb) + R.n_params(na, nb, r)


#: Largest magnitude (log10) allowed for the entries of the solved systems.
_MAX_LOG10 = 300.0


def as_series(u: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
    """``u`` and ``y`` as 1-D float arrays of equal length with finite values (else :class:`DataError`)."""
    u = np.asarray(u, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if u.size != y.size:
        raise DataError(f"u and y differ in length ({u.size} vs {y.size})")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise DataError("u and y must be finite")
    return u, y


def _check_data(u: Any, y: Any, na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    for name, val in (("na", na), ("nb", nb), ("r", r)):
        if int(val) != val or val < 1:
            raise DataError(f"{name} must be an integer >= 1, got {val!r}")
    u, y = as_series(u, y)
    need = min_samples(na, nb, r)
    if u.size < need:
        raise DataError(f"orders ({na}, {nb}, {r}) need at least {need} samples, got {u.size}")
    # The products summed in (24), (36) and (48) grow like N * max(|y|^r, |u|)^2:
    # refuse data that would overflow them instead of returning inf/NaN.
    ly = r * math.log10(max(float(np.max(np.abs(y))), 1.0))
    lu = math.log10(max(float(np.max(np.abs(u))), 1.0))
    if math.log10(u.size) + 2.0 * max(ly, lu) > _MAX_LOG10:
        raise DataError(
            f"data too large for the orders (max|y| = {float(np.max(np.abs(y))):.3g}, "
            f"max|u| = {float(np.max(np.abs(u))):.3g}, r = {r}): the regression sums would overflow; "
            "rescale the data"
        )
    return u, y


def equation_error(model: WienerModel, u: np.ndarray, y: np.ndarray, start: int | None = None) -> np.ndarray:
    """``e_i = A(q) g(y_i) - B(q) u_i`` for ``i >= n0`` (white ``eps_i`` at the truth).

    ``B(q) u_i = sum_m b_m u_{i-nk-m+1}`` with the model's delay ``nk``;
    ``n0 = max(na, nb, nb + nk - 1)`` (the first sample with a complete past, and
    ``max(na, nb)`` for the paper's ``nk = 1``) unless ``start`` (not before the
    first sample with a complete past) is given.

    Examples
    --------
    >>> m = WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0], delay=0)
    >>> equation_error(m, np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.5, 4.25])).tolist()
    [0.0, 0.0]
    """
    na, nb = model.na, model.nb
    n0 = max(R.start_index(na, nb), model.n_start) if start is None else int(start)
    if n0 < model.n_start:
        raise DataError(f"equation_error: start {n0} is before the first complete sample {model.n_start}")
    gy = model.g(y)
    n = y.size - n0
    e = gy[n0:].copy()
    for m, am in enumerate(model.a, start=1):
        e += am * gy[n0 - m : n0 - m + n]
    for m, bm in enumerate(model.b, start=model.delay):
        e -= bm * u[n0 - m : n0 - m + n]
    return e


def _result(method: str, a, b, gamma, theta, u, y, cond, **kw: Any) -> BatchResult:
    try:
        model = WienerModel(a=a, b=b, gamma=gamma)
    except Exception as exc:  # non-finite estimate
        raise EstimationError(f"{method}: estimate is not finite") from exc
    e = equation_error(model, u, y)
    return BatchResult(
        model=model, method=method, theta=theta, sigma2=float(np.mean(e * e)), cond=cond,
        stable=is_stable(model.a), **kw,
    )


def _ls_theta(u: np.ndarray, y: np.ndarray, na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    X, t = R.stage1_regressors(u, y, na, nb, r)
    if not np.all(np.isfinite(X)):
        raise EstimationError("LS (24): the regressors overflow; rescale the data")
    # (24) solved by an orthogonal factorisation of the equilibrated X, not by
    # forming X^T X, whose condition number is the square of X's.
    scale = np.sqrt(np.sum(X * X, axis=0))
    scale[scale == 0] = 1.0
    sol, _, rank, sv = np.linalg.lstsq(X / scale, t, rcond=None)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    if rank < X.shape[1] or cond > MAX_CONDITION:
        raise EstimationError(f"LS (24): singular regression (condition number {cond:.3g}); is the input exciting?")
    return sol / scale, X, t, cond


@accepts_delay
def ls(u: Any, y: Any, na: int, nb: int, r: int) -> BatchResult:
    """Least squares on the transformed model, eq. (24); inconsistent (Section 3.2).

    ``gamma`` is read off the ``m = 0`` entries (20) and (38), as in the paper's
    Table 2 "LS" column.
    """
    u, y = _check_data(u, y, na, nb, r)
    theta, _, _, cond = _ls_theta(u, y, na, nb, r)
    a, b = split_theta(theta, na, nb)
    return _result("ls", a, b, gamma_direct(theta, na, nb, r)[0], theta, u, y, cond)


def _simulate_aux(a: np.ndarray, b: np.ndarray, u: np.ndarray, rho: float) -> tuple[np.ndarray, bool]:
    a_sim, changed = stabilize(a, rho)
    lin = WienerModel(a=a_sim if a_sim.size else [0.0], b=b, gamma=[0.0, 1.0])
    return lin.linear_output(u), changed


def _iv_theta(u, y, na, nb, r, iterations: int, rho: float):
    if int(iterations) != iterations or iterations < 1:
        raise DataError(f"iterations must be an integer >= 1, got {iterations!r}")
    theta, X, t, cond = _ls_theta(u, y, na, nb, r)
    actions = 0
    it = 0
    for it in range(1, iterations + 1):
        a, b = split_theta(theta, na, nb)
        s_hat, changed = _simulate_aux(a, b, u, rho)
        actions += int(changed)
        Z = R.stage1_instruments(u, s_hat, na, nb, r)
        theta, cond = solve_checked(Z.T @ X, Z.T @ t, f"IV (36), iteration {it}")
    return theta, cond, actions, it


@accepts_delay
def iv(u: Any, y: Any, na: int, nb: int, r: int, *, iterations: int = 3, rho: float = 0.999) -> BatchResult:
    """Instrumental variables, eqs. (34)-(36), iterated ``iterations`` times from LS.

    Each iteration simulates the auxiliary model ``s^ = B/A u`` (34) with the
    previous estimate and solves (36) with the instruments (35).  An unstable
    auxiliary ``A`` is projected inside radius ``rho`` before it is simulated and
    counted in ``stability_actions``.  ``gamma`` is read directly as for LS.
    """
    u, y = _check_data(u, y, na, nb, r)
    theta, cond, actions, it = _iv_theta(u, y, na, nb, r, iterations, rho)
    a, b = split_theta(theta, na, nb)
    return _result("iv", a, b, gamma_direct(theta, na, nb, r)[0], theta, u, y, cond,
                   aux_stable=actions == 0, stability_actions=actions, iterations=it)


def _gamma_overdetermined(theta: np.ndarray, na: int, nb: int, r: int) -> np.ndarray:
    """``gamma_j`` by least squares over ``m = 0..na`` of (37), ``gamma_0`` from (38)."""
    a = theta[:na]
    c = np.concatenate(([1.0], a))
    base = na + nb
    g = np.empty(r + 1)
    g[0] = theta[base] / (1.0 + a.sum())
    g[1] = 1.0
    for j in range(2, r + 1):
        alpha = theta[base + 1 + (j - 2) * (na + 1) : base + 1 + (j - 1) * (na + 1)]
        g[j] = float(c @ alpha) / float(c @ c)
    return g


@accepts_delay
def oviv(u: Any, y: Any, na: int, nb: int, r: int, *, iterations: int = 3, rho: float = 0.999) -> BatchResult:
    """IV followed by the overdetermined equations (37)-(38) for ``gamma`` (OVIV)."""
    u, y = _check_data(u, y, na, nb, r)
    theta, cond, actions, it = _iv_theta(u, y, na, nb, r, iterations, rho)
    a, b = split_theta(theta, na, nb)
    return _result("oviv", a, b, _gamma_overdetermined(theta, na, nb, r), theta, u, y, cond,
                   aux_stable=actions == 0, stability_actions=actions, iterations=it)


def stage2(
    u: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray, r: int, *,
    instruments: Literal["simulated", "paper"] = DEFAULT_STAGE2_INSTRUMENTS, rho: float = 0.999,
) -> tuple[np.ndarray, float, bool]:
    """Stage II, eqs. (39)-(48): ``theta_2 = [gamma_0, gamma_2..gamma_r]`` with ``a, b`` known.

    With ``y*_i = y_i - s~_i`` (47) the model (17) reads ``y*_i = -x-bar_i^T theta_2
    + eps_i`` (the sign lost in the paper's (45)-(48): ``docs/paper-notes.md``), so (48) is solved with ``-y*``.

    ``instruments="paper"`` builds ``z-bar`` (44) from ``s~`` (41), which contains
    measured outputs; ``"simulated"`` builds it from ``s^ = B/A u`` simulated with
    the (stability-projected) linear estimate.  Returns ``(theta_2, cond, projected)``.
    """
    na, nb = len(a), len(b)
    n0 = R.start_index(na, nb)
    s_tilde = R.stage2_s_tilde(u, y, a, b)
    projected = False
    if instruments == "paper":
        w = s_tilde
    elif instruments == "simulated":
        w, projected = _simulate_aux(a, b, u, rho)
    else:
        raise DataError(f"unknown Stage II instruments {instruments!r}; use 'simulated' or 'paper'")
    Xb = R.stage2_regressors(y, a, nb, r)
    Zb = R.stage2_instruments(w, a, nb, r)
    ystar = y[n0:] - s_tilde[n0:]
    theta2, cond = solve_checked(Zb.T @ Xb, -(Zb.T @ ystar), "Stage II IV (48)")
    return theta2, cond, projected


@accepts_delay
def two_stage_iv(
    u: Any, y: Any, na: int, nb: int, r: int, *, iterations: int = 3, rho: float = 0.999,
    instruments: Literal["simulated", "paper"] = DEFAULT_STAGE2_INSTRUMENTS,
) -> BatchResult:
    """Two-stage IV (2SIV): Stage I IV (34)-(36), then Stage II (39)-(48).

    Examples
    --------
    >>> from online_wiener.systems import paper_system, generate
    >>> d = generate(paper_system(), 20000, 0.01, seed=3)
    >>> res = two_stage_iv(d.u, d.y, 2, 2, 5)
    >>> bool(abs(res.model.gamma[2] + 2.0) < 0.05)
    True
    """
    u, y = _check_data(u, y, na, nb, r)
    theta, _, actions, it = _iv_theta(u, y, na, nb, r, iterations, rho)
    a, b = split_theta(theta, na, nb)
    theta2, cond, projected = stage2(u, y, a, b, r, instruments=instruments, rho=rho)
    actions += int(projected)
    gamma = np.concatenate(([theta2[0], 1.0], theta2[1:]))
    return _result("2siv", a, b, gamma, theta, u, y, cond, aux_stable=actions == 0,
                   stability_actions=actions, iterations=it,
                   extra={"theta2": theta2, "instruments": instruments})
