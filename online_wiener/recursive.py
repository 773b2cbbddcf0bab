"""Recursive two-stage identification: one sample in, updated Stage I and Stage II out.

:class:`OnlineIdentifier` runs the batch method of :mod:`online_wiener.batch` as a
per-sample recursion whose memory and work do not grow with the number of samples.

Stage I
    Least squares (24) on the transformed model (21)-(23) from the first complete
    regressor, then instrumental variables (36) with the instruments (35) built
    from an auxiliary linear model ``s^_i = B/A u_i`` (34) simulated sample by
    sample.  Both are kept in *information form*: the (exponentially weighted)
    sums ``G = G0 + sum w_i z_i x_i^T`` and ``h = sum w_i z_i y_i`` (``z = x`` for
    LS, ``G0 = p0^{-1}``), and ``theta = G^{-1} h``.  With ``lambda = 1`` and the
    instruments fixed this is the batch solution exactly, and unlike the
    covariance-form recursion it does not drift on the badly conditioned
    transformed model (condition numbers of 1e7 are common).
    The IV sums start after ``iv_start`` regression updates (from the prior
    ``G0`` alone: LS rows would bias them) and IV replaces LS in the output after
    ``iv_settle`` IV updates.
Auxiliary model
    Refreshed every ``aux_every`` samples from the Stage I LS estimate, so the
    instruments never depend on the IV estimate they produce (measured to be as
    accurate as iterating, and free of that feedback loop).  It is never
    unstable: an unstable ``A`` is projected inside radius ``rho``
    (:func:`~online_wiener.model.stabilize`) and counted in ``projections``.
Stage II
    Recursive IV of ``theta_2`` (39)-(48).  The regressor (43) is linear in
    ``c = [1, a_1..a_na]`` (``x-bar_i = W_i c``, ``W_i`` made of output powers only)
    and ``y*_i = y_i - x~_i^T theta_1`` (41), (47) is linear in ``theta_1``, so the
    recursion accumulates the instrument-weighted sums of ``W_i``, ``x~_i`` and
    ``y_i`` and solves (48) with the *current* Stage I estimate when an estimate
    is read: what the batch Stage II would give with the current linear part.

Exact-likelihood refinement (``refine="ml"``)
    Once Stage II has settled, the exact log-likelihood (ERRATA, last note) is
    maximised on fixed-size sufficient statistics after every block (see
    :meth:`OnlineIdentifier._refine_block`); the output then has stage ``"ml"``.

Samples are accumulated in blocks of ``aux_every`` rows; at the end of a block the
sums take the block as one matrix product, Stage I is solved (O(p^3) once per
block) and the auxiliary model refreshed.  Every estimate includes every sample
up to the current one.  Work per sample is O(p^2 + p^3 / aux_every), memory
O(p^2 + aux_every p).

Forgetting (``lambda < 1``) weights sample ``i`` by ``lambda^(n - i)`` in every
sum and forgets *towards the prior*: ``G <- lambda^m G + (1 - lambda^m) G0 + ...``
and ``h <- lambda^m h + (1 - lambda^m) G0 theta + ...`` (anchored at the current
estimate).  So ``G >= G0`` always and the covariance stays bounded by ``p0``
during poor excitation (anti-windup), while the estimate stays where it is.

Bad samples (NaN, infinity, a non-number, ``|u|`` or ``|y|^r`` above 1e150, where
the sums could overflow; ``|y|`` is compared with ``1e150^(1/r)``) are rejected and counted; the estimates are left exactly
as they were and the lag buffers restart: the next ``max(na, nb)`` samples refill them and are used for nothing
else (the auxiliary simulation restarts from rest).  :meth:`OnlineIdentifier.restart_lags`
does the same for a gap in the sample sequence.

Examples
--------
>>> from online_wiener import OnlineIdentifier
>>> from online_wiener.systems import paper_system, generate
>>> d = generate(paper_system(), 3000, 0.01, seed=0)
>>> ident = OnlineIdentifier(2, 2, 5)
>>> est = ident.update_many(d.u, d.y)
>>> est.n, est.stage
(3000, 'iv')
>>> bool(abs(est.model.a[0] + 1.6253) < 0.05)
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Iterable, Literal, Mapping

import numpy as np

from . import __version__
from .batch import DEFAULT_STAGE2_INSTRUMENTS
from .errors import ConfigError, DataError
from .model import WienerModel, is_stable, stabilize
from .regressors import n_params, start_index

__all__ = ["OnlineIdentifier", "Estimate", "Options"]

Stage = Literal["warming", "ls", "iv", "ml"]

#: Largest accepted magnitude of ``u`` and of ``y^r``: beyond it the sums could overflow.
_MAX_ABS = 1e150

#: Largest condition number accepted for the Stage II solve (48).
_STAGE2_MAX_COND = 1e12


@dataclass(frozen=True)
class Options:
    """Every option of :class:`OnlineIdentifier`, with the defaults shared by the
    command line, replay and the service.

    Parameters
    ----------
    forgetting : float, default 1.0
        Forgetting factor ``lambda`` in (0, 1]; 1 means no forgetting.
    p0 : float, list or list of lists, default 1e4
        Prior covariance of Stage I (its inverse is the prior information
        ``G0``): a scalar (times identity), the diagonal, or the full ``p x p``
        matrix.  Also the covariance restored by a non-finite reset.
    iv_start : int, default 200
        Regression updates of LS before the IV sums start (rounded up to a block).
    iv_settle : int, default 200
        IV updates before IV replaces LS in the output (stage ``"iv"``).
    aux_every : int, default 50
        Block length: refresh period (samples) of the Stage I solve and of the
        auxiliary model ``B/A`` (34).
    instruments : {"simulated", "paper"}
        Stage II instruments: from ``s^ = B/A u`` or from ``s~`` (41), as in batch.
    rho : float, default 0.999
        Stability radius of the auxiliary model.
    mode : {"rls", "kalman"}, default "rls"
        ``"kalman"`` runs Stage I as a random-walk Kalman filter
        (``filterpy.kalman.KalmanFilter``, ``F = I``, drift covariance ``Q =
        drift``, measurement variance ``R = noise_var``) for fast parameter
        drift.  It is an LS-type estimator (no IV stage: the output stays at
        stage ``"ls"``, biased by noise as LS is); Stage II still runs.  Slower:
        filterpy works per sample.
    drift : float or list, default 0.0
        ``Q`` of the Kalman mode: scalar (times identity) or diagonal.
    noise_var : float, default 1.0
        ``R`` of the Kalman mode.
    refine : {None, "ml"}
        Exact-likelihood refinement after Stage II has settled.
    """

    forgetting: float = 1.0
    p0: Any = 1e4
    iv_start: int = 200
    iv_settle: int = 200
    aux_every: int = 50
    instruments: str = DEFAULT_STAGE2_INSTRUMENTS
    rho: float = 0.999
    mode: str = "rls"
    drift: Any = 0.0
    noise_var: float = 1.0
    refine: str | None = None

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise ConfigError(msg)

        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        if not (number(self.forgetting) and 0.0 < self.forgetting <= 1.0):
            bad(f"forgetting must be in (0, 1], got {self.forgetting!r}")
        for name in ("iv_start", "iv_settle", "aux_every"):
            v = getattr(self, name)
            low = 1 if name == "aux_every" else 0
            if not isinstance(v, int) or isinstance(v, bool) or v < low:
                bad(f"{name} must be an integer >= {low}, got {v!r}")
        if self.instruments not in ("simulated", "paper"):
            bad(f"instruments must be 'simulated' or 'paper', got {self.instruments!r}")
        if not (number(self.rho) and 0.0 < self.rho < 1.0):
            bad(f"rho must be in (0, 1), got {self.rho!r}")
        if self.mode not in ("rls", "kalman"):
            bad(f"mode must be 'rls' or 'kalman', got {self.mode!r}")
        if not (number(self.noise_var) and self.noise_var > 0):
            bad(f"noise_var must be a finite number > 0, got {self.noise_var!r}")
        if self.refine not in (None, "ml"):
            bad(f"refine must be None or 'ml', got {self.refine!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of every option."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Options":
        """Options from a dict; unknown keys raise :class:`ConfigError`."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown identifier option(s): {', '.join(unknown)}")
        return cls(**dict(d))


def _matrix(spec: Any, p: int, what: str) -> np.ndarray:
    try:
        arr = np.array(spec, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be a number, a list of {p} numbers or a {p}x{p} matrix") from None
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{what} must be finite")
    if arr.ndim == 0:
        out = np.eye(p) * float(arr)
    elif arr.shape == (p,):
        out = np.diag(arr)
    elif arr.shape == (p, p):
        out = arr.copy()
    else:
        raise ConfigError(f"{what} must be a number, a list of {p} numbers or a {p}x{p} matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(out)):
        raise ConfigError(f"{what} must be finite")
    return out


def _pows(v: float, r: int) -> list[float]:
    """``[v, v^2, .., v^r]`` by repeated multiplication, as :func:`~online_wiener.regressors.powers`."""
    out = [v] * r
    for j in range(1, r):
        out[j] = out[j - 1] * v
    return out


def _finite(*arrays: np.ndarray) -> bool:
    """Whether every entry is finite (one reduction per array: a non-finite entry makes the sum non-finite)."""
    for a in arrays:
        if not math.isfinite(a.sum()):
            return False
    return True


def _solve(G: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    """``G^{-1} h`` with column equilibration; ``None`` when singular or non-finite."""
    scale = np.sqrt(np.einsum("ij,ij->j", G, G))
    if not _finite(scale) or not scale.all():
        return None
    try:
        sol = np.linalg.solve(G / scale, h) / scale
    except np.linalg.LinAlgError:
        return None
    return sol if _finite(sol) else None


def _add_rows(S: np.ndarray, Z: np.ndarray, V: np.ndarray, lam: float) -> np.ndarray:
    """``lambda^m S + sum_k lambda^(m-1-k) z_k v_k^T`` over the rows of an unfinished block."""
    if lam == 1.0:
        return S + Z.T @ V
    m = Z.shape[0]
    w = lam ** np.arange(m - 1, -1, -1, dtype=float)
    return lam**m * S + (Z * w[:, None]).T @ V


def _gamma_direct(theta: np.ndarray, sd: np.ndarray, na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    """``gamma`` from (38) and the ``m = 0`` entries of (20), as batch LS does."""
    gamma = np.empty(r + 1)
    se = np.zeros(r + 1)
    base = na + nb
    s = 1.0 + float(np.sum(theta[:na]))
    gamma[0] = theta[base] / s if s != 0.0 else 0.0
    se[0] = sd[base] / abs(s) if s != 0.0 else 0.0
    gamma[1] = 1.0
    for j in range(2, r + 1):
        k = base + 1 + (j - 2) * (na + 1)
        gamma[j] = theta[k]
        se[j] = sd[k]
    return gamma, se


def _ml_w(phi: np.ndarray, na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray]:
    """``w(phi)`` and ``gamma`` for ``sum e_i^2 = w^T S w`` (refinement)."""
    c = np.concatenate(([1.0], phi[:na]))
    gam = np.concatenate(([phi[na + nb], 1.0], phi[na + nb + 1 :]))
    wv = np.empty((na + 1) * (r + 1) + nb)
    wv[: (na + 1) * (r + 1)] = np.outer(c, gam).ravel()
    wv[(na + 1) * (r + 1) :] = -phi[na : na + nb]
    return wv, gam


def _ml_parts(phi: np.ndarray, na: int, nb: int, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``w(phi)``, ``d w / d phi`` and ``gamma`` (see :func:`_ml_w`)."""
    wv, gam = _ml_w(phi, na, nb, r)
    c = np.concatenate(([1.0], phi[:na]))
    J = np.zeros((wv.size, na + nb + r))
    for mm in range(1, na + 1):
        J[mm * (r + 1) : (mm + 1) * (r + 1), mm - 1] = gam
    for mm in range(nb):
        J[(na + 1) * (r + 1) + mm, na + mm] = -1.0
    for col, j in enumerate([0] + list(range(2, r + 1))):
        J[np.arange(na + 1) * (r + 1) + j, na + nb + col] = c
    return wv, J, gam


def _ml_information(phi: np.ndarray, S: np.ndarray, hn: np.ndarray, hs: np.ndarray, Nw: float,
                    na: int, nb: int, r: int) -> np.ndarray:
    """Fisher information of the refinement parameters on the statistics (standard errors)."""
    wv, J, gam = _ml_parts(phi, na, nb, r)
    Q = float(wv @ S @ wv)
    mask = hn > 0
    n = hn[mask]
    ybar = hs[mask] / n
    dg = np.polynomial.polynomial.polyval(ybar, np.polynomial.polynomial.polyder(gam))
    kappa = np.zeros((ybar.size, na + nb + r))
    for col, j in enumerate(range(2, r + 1), start=na + nb + 1):
        kappa[:, col] = j * ybar ** (j - 1) / dg
    return (Nw / Q) * (J.T @ S @ J) + (kappa * n[:, None]).T @ kappa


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


def _std_errors(sigma2: float, d: np.ndarray) -> list[float]:
    """``sqrt(|sigma2 d|)`` element by element, on Python floats (no warnings: an
    overflow gives inf, ``0 * inf`` gives nan)."""
    return [math.sqrt(abs(sigma2 * v)) for v in d.tolist()]


def _json_num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _json_list(xs: list[float]) -> list[float | None]:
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

    Notes
    -----
    The snapshot holds references to the identifier's sums and views of its block
    rows (neither is modified in place afterwards); the Stage I and Stage II
    solves and the standard errors are computed the first time they are read.
    """

    n: int
    stage: str
    error: float
    sigma2: float
    rejected: int
    projections: int
    resets: int
    frozen: bool
    _orders: tuple[int, int, int] = field(repr=False)
    _stage1: tuple[Any, ...] = field(repr=False)
    _stage2: tuple[Any, ...] | None = field(repr=False)
    _refined: tuple[Any, ...] | None = field(repr=False, default=None)

    @_lazy
    def _theta_cov(self) -> tuple[np.ndarray, np.ndarray]:
        """``(theta, d)``: Stage I parameters and ``diag(cov) / sigma2`` (inf when unsolvable)."""
        kind = self._stage1[0]
        if kind == "kalman":
            _, theta, Pdiag = self._stage1
            return theta, Pdiag
        _, G, h, Szz, fallback, X, Z, Y, lam, G0 = self._stage1
        if X is not None:
            G, h = _add_rows(G, Z, X, lam), _add_rows(h, Z, Y, lam)
            if lam != 1.0:
                keep = 1.0 - lam ** X.shape[0]
                G = G + keep * G0
                h = h + keep * (G0 @ fallback)
            if Szz is not None:
                Szz = _add_rows(Szz, Z, Z, lam)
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

    @_lazy
    def theta(self) -> np.ndarray:  # type: ignore[override]
        """Stage I parameters (22)."""
        out = self._theta_cov[0].copy()
        out.setflags(write=False)
        return out

    @_lazy
    def _se1(self) -> list[float]:
        """Standard errors of Stage I as a list (see :attr:`se_theta`)."""
        return _std_errors(self.sigma2, self._theta_cov[1])

    @_lazy
    def se_theta(self) -> np.ndarray:
        """Standard errors of the Stage I parameters: ``sqrt(sigma2 diag(G^-1))`` for
        LS, ``sqrt(sigma2 diag(G^-1 S_zz G^-T))`` for IV."""
        out = np.array(self._se1)
        out.setflags(write=False)
        return out

    @_lazy
    def _solution(self) -> tuple[list[float], list[float]]:
        """``(gamma, se_gamma)``: refined, Stage II (48) when settled, else (20)/(38)."""
        na, nb, r = self._orders
        if self._refined is not None:
            k = na + nb
            phi = self._refined[0].tolist()
            se = self._refined_se.tolist()
            return [phi[k], 1.0] + phi[k + 1 :], [se[k], 0.0] + se[k + 1 :]
        theta = self._theta_cov[0]
        if self._stage2 is not None:
            G2, S2, Z2, Q2, lam = self._stage2
            if Z2 is not None:
                G2, S2 = _add_rows(G2, Z2, Q2, lam), _add_rows(S2, Z2, Z2, lam)
            k = r * (na + 1)
            c = np.array([1.0] + theta[:na].tolist())
            M = G2[:, :k].reshape(r, r, na + 1) @ c
            rhs = G2[:, -1] - G2[:, k : k + na + nb] @ theta[: na + nb]
            try:
                Minv = np.linalg.inv(M)
            except np.linalg.LinAlgError:
                Minv = None
            # max-norm condition estimate: cheap, within a factor r^2 of the 2-norm one
            if Minv is not None and float(np.abs(M).max()) * float(np.abs(Minv).max()) * r < _STAGE2_MAX_COND:
                theta2 = (-(Minv @ rhs)).tolist()
                if all(map(math.isfinite, theta2)):
                    se2 = _std_errors(self.sigma2, ((Minv @ S2) * Minv).sum(axis=1))
                    return [theta2[0], 1.0] + theta2[1:], [se2[0], 0.0] + se2[1:]
        gamma, se = _gamma_direct(theta, self.se_theta, na, nb, r)
        return gamma.tolist(), se.tolist()

    @_lazy
    def _refined_se(self) -> np.ndarray:
        """Standard errors of the refinement: ``sqrt(diag(R^-1))`` (``R`` is the information)."""
        phi, S, hn, hs, Nw = self._refined  # type: ignore[misc]
        R = _ml_information(phi, S, hn, hs, Nw, *self._orders)
        try:
            return np.sqrt(np.abs(np.diagonal(np.linalg.inv(R))))
        except np.linalg.LinAlgError:
            return np.full(R.shape[0], np.inf)

    def _ab(self) -> tuple[list[float], list[float]]:
        """``[a, b]`` and their standard errors as lists."""
        k = self._orders[0] + self._orders[1]
        if self._refined is not None:
            return self._refined[0][:k].tolist(), self._refined_se[:k].tolist()
        return self._theta_cov[0][:k].tolist(), self._se1[:k]

    @property
    def a(self) -> np.ndarray:
        """``a_1..a_na`` (of the refined model when stage is ``"ml"``)."""
        return np.array(self._ab()[0][: self._orders[0]])

    @property
    def b(self) -> np.ndarray:
        """``b_1..b_nb``."""
        return np.array(self._ab()[0][self._orders[0] :])

    @property
    def gamma(self) -> np.ndarray:
        """``gamma_0..gamma_r`` (``gamma_1 = 1``)."""
        return np.array(self._solution[0])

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

    @_lazy
    def model(self) -> WienerModel:
        """The current :class:`~online_wiener.model.WienerModel`."""
        return WienerModel._trusted(self.a, self.b, self.gamma)

    def to_dict(self) -> dict[str, Any]:
        """Flat JSON-able dict: the estimate message of the MCAP/Zenoh contract.

        Keys ``n, stage, a, b, gamma, sigma2, error, se_a, se_b, se_gamma,
        rejected, projections, resets``; a non-finite number is written as ``None``.
        """
        na = self._orders[0]
        ab, se_ab = self._ab()
        gamma, se_gamma = self._solution
        return {
            "n": self.n,
            "stage": self.stage,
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


class OnlineIdentifier:
    """Recursive two-stage IV identifier of a polynomial Wiener system.

    Parameters
    ----------
    na, nb, r : int
        Orders of ``A``, ``B`` and of the inverse polynomial ``g`` (all >= 1).
    **options
        See :class:`Options`; unknown names raise :class:`ConfigError`.

    Notes
    -----
    The identifier does no I/O and starts no threads.  The same samples give
    bit-identical estimates whether they arrive through :meth:`update`,
    :meth:`update_many` (in any split) or after a :meth:`state_dict` round trip.

    Examples
    --------
    >>> ident = OnlineIdentifier(1, 1, 2, forgetting=0.999)
    >>> est = ident.update(0.5, 0.1)
    >>> est.n, est.stage
    (1, 'warming')
    >>> ident.update(float("nan"), 0.2).rejected
    1
    """

    def __init__(self, na: int, nb: int, r: int, **options: Any) -> None:
        for name, v in (("na", na), ("nb", nb), ("r", r)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
        self.na, self.nb, self.r = int(na), int(nb), int(r)
        self._opts = Options.from_dict(options)
        self.p = n_params(self.na, self.nb, self.r)
        P0 = _matrix(self._opts.p0, self.p, "p0")
        if not np.allclose(P0, P0.T) or np.any(np.linalg.eigvalsh(0.5 * (P0 + P0.T)) <= 0):
            raise ConfigError("p0 must be symmetric positive definite")
        self._P0 = P0
        self._G0 = np.linalg.inv(P0)
        self._Q = _matrix(self._opts.drift, self.p, "drift") if self._opts.mode == "kalman" else None
        self._trace_max = float(np.trace(P0))
        self._q2 = self.r * (self.na + 1) + self.na + self.nb + 1  # Stage II row length
        self._n0 = start_index(self.na, self.nb)
        self._ylim = _MAX_ABS ** (1.0 / self.r)  # |y|^r <= _MAX_ABS
        self._kf: Any = None
        self._gathers: dict[int, tuple[np.ndarray, ...]] = {}
        self.reset()

    # ---------------------------------------------------------------- options
    @property
    def options(self) -> dict[str, Any]:
        """Every option (JSON-able): the constructor's plus the defaults."""
        return self._opts.to_dict()

    @property
    def orders(self) -> tuple[int, int, int]:
        """``(na, nb, r)``."""
        return self.na, self.nb, self.r

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything: back to the state of a new identifier (options kept)."""
        na, nb, r, p, K = self.na, self.nb, self.r, self.p, self._opts.aux_every
        # counters and flags
        self._n = 0
        self._nreg = 0
        self._niv = 0
        self._fill = 0
        self._m = 0  # rows in the current block
        self._rejected = 0
        self._projections = 0
        self._resets = 0
        self._frozen = False
        self._iv_on = self._opts.iv_start == 0  # second phase: Stage I IV (rls) and Stage II
        self._aux_hold = False
        self._iv_ok = True
        # exact-likelihood refinement (refine="ml")
        self._ml_on = False
        self._ml_blocks = 0
        self._phi = np.zeros(na + nb + r)
        D = (na + 1) * (r + 1) + nb
        self._S = np.zeros((D, D))
        self._Nw = 0.0
        self._hn = np.zeros(self._ML_BINS)
        self._ml_pts: tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None
        self._hs = np.zeros(self._ML_BINS)
        self._hdelta = 0.0
        self._horigin = 0.0
        self._error = 0.0
        self._sigma2 = 0.0
        self._wsum = 0.0
        # lag buffers
        self.restart_lags()
        # block rows
        self._Xb = np.zeros((K, p))
        self._Zb = np.zeros((K, p))
        self._Yb = np.zeros(K)
        self._Q2b = np.zeros((K, self._q2))
        self._Z2b = np.zeros((K, r))
        # sums
        self._G_ls = self._G0.copy()
        self._h_ls = np.zeros(p)
        self._G_iv = self._G0.copy()
        self._h_iv = np.zeros(p)
        self._Szz = np.zeros((p, p))
        self._G2 = np.zeros((r, self._q2))
        self._S2 = np.zeros((r, r))
        # solved estimates and auxiliary model
        self._theta_ls = np.zeros(p)
        self._theta_iv = np.zeros(p)
        self._aux_a = [0.0] * na
        self._aux_b = [0.0] * nb
        if self._opts.mode == "kalman":
            from filterpy.kalman import KalmanFilter

            kf = KalmanFilter(dim_x=p, dim_z=1)
            kf.x = np.zeros((p, 1))
            kf.P = self._P0.copy()
            kf.F = np.eye(p)
            kf.Q = self._Q.copy()
            kf.R = np.array([[float(self._opts.noise_var)]])
            self._kf = kf

    def freeze(self) -> None:
        """Stop adapting: :meth:`update` still computes the prediction error and
        shifts the lag buffers, but no sum changes and ``n`` stays."""
        self._flush()
        self._frozen = True

    def unfreeze(self) -> None:
        """Resume adapting after :meth:`freeze`."""
        self._frozen = False

    @property
    def frozen(self) -> bool:
        """Whether the identifier is frozen."""
        return self._frozen

    def restart_lags(self) -> None:
        """Restart the lag buffers (after a gap or a rejected sample).

        The estimates and sums are kept; the next ``max(na, nb)`` samples refill
        the buffers; the auxiliary simulation restarts from rest.
        """
        na, nb, r = self.na, self.nb, self.r
        self._fill = 0
        # plain lists: cheaper than small arrays for per-sample shifting
        self._ypl = [[0.0] * r for _ in range(na + 1)]  # ypl[m]: powers of y_{i-m}
        self._ul = [0.0] * nb  # u_{i-1}..u_{i-nb}
        self._spl = [[0.0] * r for _ in range(na + 1)]  # powers of s^_{i-m}
        self._s2pl = [[0.0] * r for _ in range(na + 1)]  # powers of s~_{i-m} (Stage II "paper")
        self._sl = [0.0] * na  # s^_{i-1}..s^_{i-na}

    def set_auxiliary(self, a: Iterable[float], b: Iterable[float], *, hold: bool = True) -> None:
        """Seed the auxiliary model ``B/A`` (34) that generates the instruments.

        Use a known linear model (e.g. from a batch fit) to get good instruments
        from the first sample.  With ``hold`` the model is never refreshed.

        Raises
        ------
        ConfigError
            Wrong lengths, non-finite values or an ``A`` outside radius ``rho``.
        """
        a = np.array(a, dtype=float).reshape(-1)
        b = np.array(b, dtype=float).reshape(-1)
        if a.size != self.na or b.size != self.nb or not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise ConfigError(f"auxiliary model needs {self.na} + {self.nb} finite coefficients")
        if not is_stable(a, self._opts.rho):
            raise ConfigError(f"auxiliary A must be stable within radius {self._opts.rho}")
        self._aux_a, self._aux_b, self._aux_hold = a.tolist(), b.tolist(), bool(hold)

    # ----------------------------------------------------------------- update
    @property
    def stage(self) -> Stage:
        """Current stage."""
        return self._stage(self._ml_on)

    def _stage(self, refined: bool) -> Stage:
        if self._nreg < self.p:
            return "warming"
        if refined:
            return "ml"
        return "iv" if self._reports_iv() else "ls"

    def _theta_cur(self) -> np.ndarray:
        """Stage I estimate of the last completed block, for the stage in use."""
        if self._kf is not None:
            return self._kf.x[:, 0]
        return self._theta_iv if self._reports_iv() else self._theta_ls

    def _reports_iv(self) -> bool:
        return self._iv_on and self._kf is None and self._niv >= self._opts.iv_settle and self._iv_ok

    def update(self, u: float, y: float) -> Estimate:
        """Take sample ``i`` (input ``u_i``, output ``y_i``); return the new estimate.

        By (1) the update at ``i`` uses ``y_i`` and ``u_{i-1}, u_{i-2}, ...``; ``u_i``
        enters the lag buffers for the next samples.  A non-finite sample is
        rejected (counted in ``rejected``), leaves every estimate untouched and
        restarts the lag buffers.
        """
        self._push(u, y)
        return self.estimate()

    def update_many(self, u: Iterable[float], y: Iterable[float]) -> Estimate | None:
        """Take a sequence of samples; return the estimate after the last one.

        Bit-identical to :meth:`update` on each pair; ``None`` for empty input.
        """
        ua, ya = np.asarray(u), np.asarray(y)
        if ua.dtype.kind not in "fiu" or ya.dtype.kind not in "fiu":
            ul = ua.reshape(-1).tolist() if isinstance(u, np.ndarray) else list(u)
            yl = ya.reshape(-1).tolist() if isinstance(y, np.ndarray) else list(y)
            if len(ul) != len(yl):
                raise DataError(f"u and y differ in length ({len(ul)} vs {len(yl)})")
            if not ul:
                return None
            for ui, yi in zip(ul, yl):
                self._push(ui, yi)
            return self.estimate()
        us = np.asarray(ua, dtype=float).reshape(-1)
        ys = np.asarray(ya, dtype=float).reshape(-1)
        if us.size != ys.size:
            raise DataError(f"u and y differ in length ({us.size} vs {ys.size})")
        if us.size == 0:
            return None
        push = self._push
        if self._kf is not None or self._frozen or self._opts.instruments != "simulated":
            for ui, yi in zip(us.tolist(), ys.tolist()):
                push(ui, yi)
        else:
            self._push_block(us.tolist(), ys.tolist())
        return self.estimate()

    def _push_block(self, us: list[float], ys: list[float]) -> None:
        """Fast path of :meth:`update_many` (default Stage II instruments, RLS mode).

        Same arithmetic as :meth:`_push`: the sequential parts (validity, the
        auxiliary simulation) run per sample on Python floats and the block rows
        are built with element-wise array operations from the same values, so the
        rows, the sums and hence every estimate are identical to the bit.
        """
        na, n0, K, ylim = self.na, self._n0, self._Yb.size, self._ylim
        yl = [row[0] for row in self._ypl]  # y_{i-1}..y_{i-1-na} (newest first)
        sv = [row[0] for row in self._spl]  # s^_{i-1}..
        ul, sl = self._ul, self._sl
        pend_y: list[float] = []
        pend_u: list[float] = []
        pend_s: list[float] = []
        lag: tuple[list[float], list[float], list[float]] | None = None

        def build() -> None:
            nonlocal lag
            if pend_y:
                assert lag is not None
                self._build_rows(lag, pend_y, pend_u, pend_s)
                pend_y.clear(), pend_u.clear(), pend_s.clear()
            lag = None

        for u, y in zip(us, ys):
            if not (abs(u) <= _MAX_ABS and abs(y) <= ylim):  # also false for NaN
                build()
                self._sync_lags(yl, sv)
                self._rejected += 1
                self.restart_lags()
                yl = [0.0] * (na + 1)
                sv = [0.0] * (na + 1)
                ul, sl = self._ul, self._sl
                continue
            s = 0.0
            for bm, um in zip(self._aux_b, ul):
                s += bm * um
            for am, sm in zip(self._aux_a, sl):
                s -= am * sm
            if self._fill >= n0:
                if lag is None:
                    # lags oldest first: y_{i-na}..y_{i-1}, u_{i-nb}..u_{i-1}, s^_{i-na}..s^_{i-1}
                    lag = (yl[na - 1 :: -1] if na else [], ul[::-1], sv[na - 1 :: -1] if na else [])
                pend_y.append(y)
                pend_u.append(u)
                pend_s.append(s)
                self._nreg += 1
                if self._iv_on:
                    self._niv += 1
                if self._m + len(pend_y) == K:
                    build()
                    self._flush()
            self._n += 1
            self._fill += 1
            yl.pop()
            yl.insert(0, y)
            sv.pop()
            sv.insert(0, s)
            self._shift(u, s)
        build()
        self._sync_lags(yl, sv)

    def _sync_lags(self, yl: list[float], sv: list[float]) -> None:
        """Rebuild the power lists of :meth:`_push` from the lag values."""
        r = self.r
        self._ypl = [_pows(v, r) for v in yl]
        self._spl = [_pows(v, r) for v in sv]

    def _gather(self, k: int) -> tuple[np.ndarray, ...]:
        """Index and sign arrays that build ``k`` block rows with one gather each.

        The source vector of a segment is ``[P (r rows, row-major), u, 1]`` where
        ``P[j - 1]`` holds the ``j``-th powers of ``[y lags, y of the segment, s^ lags,
        s^ of the segment]`` (see :meth:`_build_rows`); the result depends on ``k``
        only, so it is cached.
        """
        cached = self._gathers.get(k)
        if cached is not None:
            return cached
        na, nb, r = self.na, self.nb, self.r
        n2 = 2 * (na + k)  # values per power row
        OU = r * n2  # u: lags oldest first, then the segment
        OC = OU + nb + k  # the constant 1
        t = np.arange(k)[:, None]

        def rows(v_off: int, const_sign: float, *, q: bool = False):
            # v_off: first y (0) or s^ (na + k) value in a power row
            base, stride, sign = [], [], []
            if not q:
                for mm in range(1, na + 1):  # -y_{i-mm} (or -s^)
                    base.append(v_off + na - mm), stride.append(1), sign.append(-1.0)
                for mm in range(1, nb + 1):  # u_{i-mm}
                    base.append(OU + nb - mm), stride.append(1), sign.append(1.0)
                base.append(OC), stride.append(0), sign.append(const_sign)
            else:
                for _ in range(na + 1):
                    base.append(OC), stride.append(0), sign.append(1.0)
            for j in range(2, r + 1):
                for mm in range(na + 1):
                    base.append((j - 1) * n2 + v_off + na - mm), stride.append(1)
                    sign.append(1.0 if q else -1.0)
            if q:  # x~_i (the first na + nb regressors), then y_i
                for mm in range(1, na + 1):
                    base.append(na - mm), stride.append(1), sign.append(-1.0)
                for mm in range(1, nb + 1):
                    base.append(OU + nb - mm), stride.append(1), sign.append(1.0)
                base.append(na), stride.append(1), sign.append(1.0)
            return np.asarray(base) + t * np.asarray(stride), np.asarray(sign)

        ix, sx = rows(0, -1.0)
        iz, sz = rows(na + k, 1.0)
        iq, sq = rows(0, 1.0, q=True)
        out = (ix, sx, np.hstack((ix, iz, iq)), np.concatenate((sx, sz, sq)))
        self._gathers[k] = out
        return out

    def _build_rows(self, lag: tuple[list[float], list[float], list[float]],
                    ys: list[float], us: list[float], ss: list[float]) -> None:
        """Write rows ``m, m+1, ...`` of the block from consecutive samples (see :meth:`_push_block`).

        The rows are gathered from the powers of the same values :meth:`_push` uses,
        computed by the same repeated multiplication (copies and sign changes
        only), so they are identical to the bit.
        """
        na, r = self.na, self.r
        k = len(ys)
        m0 = self._m
        v = np.array(lag[0] + ys + lag[2] + ss)
        P = np.empty((r, v.size))
        P[0] = v
        for j in range(1, r):
            np.multiply(P[j - 1], v, out=P[j])
        src = np.concatenate((P.ravel(), lag[1] + us + [1.0]))
        ix, sx, iall, sall = self._gather(k)
        self._Yb[m0 : m0 + k] = ys
        if self._iv_on:
            rows = src[iall] * sall  # [x_i, z_i, q_i] side by side
            p = self.p
            self._Xb[m0 : m0 + k] = rows[:, :p]
            self._Zb[m0 : m0 + k] = rows[:, p : 2 * p]
            self._Q2b[m0 : m0 + k] = rows[:, 2 * p :]
            c = [1.0] + self._aux_a
            Z2 = self._Z2b[m0 : m0 + k]
            Z2[:, 0] = sum(c)
            o = 2 * na + k  # s^_i in a power row
            acc = c[0] * P[1:, o : o + k]
            for mm in range(1, na + 1):
                acc = acc + c[mm] * P[1:, o - mm : o - mm + k]
            Z2[:, 1:] = acc.T
        else:
            self._Xb[m0 : m0 + k] = src[ix] * sx
        self._m = m0 + k

    def _push(self, u: Any, y: Any) -> None:
        if isinstance(u, (str, bytes, bool, np.bool_)) or isinstance(y, (str, bytes, bool, np.bool_)):
            self._rejected += 1
            self.restart_lags()
            return
        try:
            u = float(u)
            y = float(y)
        except (TypeError, ValueError):
            self._rejected += 1
            self.restart_lags()
            return
        if not (abs(u) <= _MAX_ABS and abs(y) <= self._ylim):  # also false for NaN
            self._rejected += 1
            self.restart_lags()
            return
        na, r = self.na, self.r
        ypl = self._ypl
        ypl.pop()
        ypl.insert(0, _pows(y, r))  # ypl[m] = powers of y_{i-m}
        ul, sl = self._ul, self._sl
        # s^_i = B/A u_i (34) from u_{i-1}.. and s^_{i-1}..
        s = 0.0
        for bm, um in zip(self._aux_b, ul):
            s += bm * um
        for am, sm in zip(self._aux_a, sl):
            s -= am * sm
        spl = self._spl
        spl.pop()
        spl.insert(0, _pows(s, r))
        if self._fill >= self._n0:
            m = self._m
            row = [-ypl[k][0] for k in range(1, na + 1)]
            row += ul
            row.append(-1.0)
            row += [-ypl[k][j] for j in range(1, r) for k in range(na + 1)]
            x = self._Xb[m]
            x[:] = row
            theta = self._theta_cur()
            if self._frozen:
                self._error = y - float(x @ theta)
            else:
                self._Yb[m] = y
                if self._iv_on:
                    if self._kf is None:
                        zrow = [-spl[k][0] for k in range(1, na + 1)]
                        zrow += ul
                        zrow.append(1.0)
                        zrow += [-spl[k][j] for j in range(1, r) for k in range(na + 1)]
                        self._Zb[m] = zrow
                    self._stage2_row(m, row, y, theta)
                if self._kf is not None:
                    self._kalman_step(x, y)
                self._m = m + 1
                self._nreg += 1
                if self._iv_on:
                    self._niv += 1
                if self._m == self._Yb.size:
                    self._flush()
        if not self._frozen:
            self._n += 1
        self._fill += 1
        self._shift(u, s)

    def _shift(self, u: float, s: float) -> None:
        """``u_i`` and ``s^_i`` into the lag lists for the next sample."""
        if self.nb:
            self._ul.pop()
            self._ul.insert(0, u)
        if self.na:
            self._sl.pop()
            self._sl.insert(0, s)

    def _stage2_row(self, m: int, row: list[float], y: float, theta: np.ndarray) -> None:
        """Row ``m`` of the Stage II block: instruments ``z-bar_i`` (44) and
        ``[W_i, x~_i, y_i]`` with ``x-bar_i = W_i c`` (43)."""
        na, nb, r = self.na, self.nb, self.r
        c = [1.0] + self._aux_a
        if self._opts.instruments == "simulated":
            wp = self._spl
        else:
            # s~_i = x~_i^T theta_1 (41) with the current Stage I estimate
            st = 0.0
            for xv, tv in zip(row[: na + nb], theta[: na + nb].tolist()):
                st += xv * tv
            wp = self._s2pl
            wp.pop()
            wp.insert(0, _pows(st, r))
        zb = [0.0] * r
        zb[0] = sum(c)
        for j in range(1, r):
            acc = 0.0
            for k in range(na + 1):
                acc += c[k] * wp[k][j]
            zb[j] = acc
        self._Z2b[m] = zb
        ypl = self._ypl
        q = [1.0] * (na + 1)
        q += [ypl[k][j] for j in range(1, r) for k in range(na + 1)]
        q += row[: na + nb]
        q.append(y)
        self._Q2b[m] = q

    def _kalman_step(self, x: np.ndarray, y: float) -> None:
        """Random-walk Kalman step of Stage I with filterpy (``mode="kalman"``)."""
        kf = self._kf
        x_prev = kf.x.copy()
        kf.predict()
        kf.update(np.array([[y]]), H=x[None, :])
        tr = float(np.trace(kf.P))
        if tr > self._trace_max:  # bound the trace (drift with poor excitation)
            kf.P *= self._trace_max / tr
        if not (np.all(np.isfinite(kf.x)) and np.all(np.isfinite(kf.P))):
            kf.x, kf.P = x_prev, self._P0.copy()
            self._resets += 1

    # ------------------------------------------------------------------ block
    def _weights(self, m: int) -> tuple[float, np.ndarray | None]:
        lam = self._opts.forgetting
        if lam == 1.0:
            return 1.0, None
        return lam**m, lam ** np.arange(m - 1, -1, -1, dtype=float)

    def _flush(self) -> None:
        """Add the block to the sums, solve Stage I, refresh the auxiliary model."""
        m = self._m
        if m == 0:
            return
        X, Y = self._Xb[:m], self._Yb[:m]
        self._error = float(Y[m - 1]) - float(X[m - 1] @ self._theta_cur())
        decay, w = self._weights(m)
        Xw = X if w is None else X * w[:, None]
        if self._kf is None:
            G_ls = decay * self._G_ls + (1.0 - decay) * self._G0 + Xw.T @ X
            G_ls = 0.5 * (G_ls + G_ls.T)
            h_ls = decay * self._h_ls + (1.0 - decay) * (self._G0 @ self._theta_ls) + Xw.T @ Y
            theta_ls = _solve(G_ls, h_ls)
            if _finite(G_ls, h_ls):
                self._G_ls, self._h_ls = G_ls, h_ls
                if theta_ls is not None:
                    self._theta_ls = theta_ls
            else:
                self._G_ls, self._h_ls = self._G0.copy(), np.zeros(self.p)
                self._resets += 1
        if self._iv_on and self._kf is None:
            Z = self._Zb[:m]
            Zw = Z if w is None else Z * w[:, None]
            G_iv = decay * self._G_iv + (1.0 - decay) * self._G0 + Zw.T @ X
            h_iv = decay * self._h_iv + (1.0 - decay) * (self._G0 @ self._theta_iv) + Zw.T @ Y
            Szz = decay * self._Szz + Zw.T @ Z
            if _finite(G_iv, h_iv, Szz):
                self._G_iv, self._h_iv, self._Szz = G_iv, h_iv, Szz
                theta_iv = _solve(G_iv, h_iv)
                if theta_iv is not None:
                    self._theta_iv = theta_iv
                # output guard: an IV estimate with an unstable A is not reported
                self._iv_ok = theta_iv is not None and is_stable(self._theta_iv[: self.na])
            else:
                self._G_iv, self._h_iv = self._G_ls.copy(), self._h_ls.copy()
                self._Szz = np.zeros_like(self._Szz)
                self._resets += 1
        if self._iv_on:
            Z2, Q2 = self._Z2b[:m], self._Q2b[:m]
            Z2w = Z2 if w is None else Z2 * w[:, None]
            G2 = decay * self._G2 + Z2w.T @ Q2
            S2 = decay * self._S2 + Z2w.T @ Z2
            if _finite(G2, S2):
                self._G2, self._S2 = G2, S2
            else:
                self._G2, self._S2 = np.zeros_like(G2), np.zeros_like(S2)
                self._resets += 1
        # a-posteriori residual variance of the block
        res = Y - X @ self._theta_cur()
        wsum = float(m) if w is None else float(w.sum())
        rss = float(res @ res) if w is None else float((w * res) @ res)
        total = decay * self._wsum + wsum
        if math.isfinite(rss) and total > 0:
            self._sigma2 = (decay * self._wsum * self._sigma2 + rss) / total
            self._wsum = total
        self._m = 0
        if self._opts.refine == "ml" and self._iv_on and self._niv >= self._opts.iv_settle:
            self._refine_block(X, Y)
        if self._nreg >= self.p and not self._aux_hold:
            self._refresh_aux()
        if not self._iv_on and self._nreg >= self._opts.iv_start:
            # start the IV sums (from the prior alone; see the module notes)
            self._iv_on = True
            self._theta_iv = self._theta_ls.copy()
        # fresh block buffers: snapshots keep views of the old ones
        for name in ("_Xb", "_Zb", "_Yb", "_Q2b", "_Z2b"):
            setattr(self, name, np.zeros_like(getattr(self, name)))

    # ------------------------------------------------------------- refinement
    #: histogram bins of the output for the log-Jacobian term of the likelihood
    _ML_BINS = 4096

    def _refine_block(self, X: np.ndarray, Y: np.ndarray) -> None:
        """Exact-likelihood refinement on the rows of a completed block (``refine="ml"``).

        The exact log-likelihood (ERRATA, last note), with ``sigma`` profiled out, is
        ``-N/2 log(sum e_i^2 / N) + sum log g'(y_i)`` with ``e_i = A(q) g(y_i) - B(q) u_i``.
        ``e_i = w(phi)^T v_i`` with ``v_i`` the lagged output powers ``y_{i-k}^j`` and
        inputs ``u_{i-m}``, and ``w`` bilinear in ``phi = (a, b, gamma_0, gamma_2..r)``,
        so ``sum e_i^2 = w^T S w`` with the fixed-size sufficient statistic
        ``S = sum v_i v_i^T``: exact for every ``phi``.  ``sum log g'(y_i)`` is
        evaluated on a histogram of the outputs (``_ML_BINS`` bins, their counts and
        means; the bins widen by merging pairs when the data leave their range).
        After every block a few damped Newton (scoring) steps maximise this
        likelihood from the current estimate; a step that lowers it, makes
        ``g' <= 0`` at a data point (bin mean), or ``A`` unstable, is halved,
        never accepted; a light log barrier on a grid keeps ``g' > 0`` also between
        the data (:meth:`_ml_points`).  When new data fall where the current ``g' <= 0``, the
        coefficients ``gamma_2..r`` are scaled towards ``g(y) = y`` just enough to
        be monotone on them again.  The first steps start from the Stage II model or, if
        that is not monotone on the data, has an unstable ``A`` or a lower
        likelihood, from the LS linear part with ``g(y) = y``.  Work: O(m D^2)
        per block (``D = (na+1)(r+1) + nb``), nothing per sample.
        """
        na, nb, r = self.na, self.nb, self.r
        m = Y.size
        k0 = na + nb + 1
        V = np.empty((m, (na + 1) * (r + 1) + nb))
        Pw = V[:, : (na + 1) * (r + 1)].reshape(m, na + 1, r + 1)  # y_{i-k}^j
        Pw[:, :, 0] = 1.0
        Pw[:, 0, 1] = Y
        Pw[:, 1:, 1] = -X[:, :na]
        for j in range(2, r + 1):
            Pw[:, :, j] = -X[:, k0 + (j - 2) * (na + 1) : k0 + (j - 1) * (na + 1)]
        V[:, (na + 1) * (r + 1) :] = X[:, na : na + nb]
        decay, w = self._weights(m)
        Vw = V if w is None else V * w[:, None]
        self._S = decay * self._S + Vw.T @ V
        self._Nw = decay * self._Nw + (float(m) if w is None else float(w.sum()))
        self._hist_add(Y, decay, w)
        iters = 2
        self._ml_blocks += 1
        if not self._ml_on or self._ml_blocks % 20 == 0:
            # (re)start from the best of: current estimate, Stage II, LS with g(y) = y
            cands = [self._phi] if self._ml_on else []
            est = self._snapshot(refined=False)
            if est.stage == "iv":
                mod = est.model
                cands.append(np.concatenate((mod.a, mod.b, [mod.gamma[0]], mod.gamma[2:])))
            t = self._theta_ls if self._kf is None else self._kf.x[:, 0]
            cands.append(np.concatenate((t[:na], t[na : na + nb], np.zeros(r))))
            start, best = None, -math.inf
            for phi in cands:
                ll = self._ml_loglik(phi)
                if ll is not None and ll > best:
                    start, best = phi, ll
            if start is None:
                return
            if not self._ml_on or start is not self._phi:
                iters = 20
            self._phi = start
            self._ml_on = True
        ll: float | None = None
        for _ in range(iters):
            ll = self._ml_newton(ll)
            if ll is None:
                break

    def _hist_add(self, Y: np.ndarray, decay: float, w: np.ndarray | None) -> None:
        B = self._ML_BINS
        if self._hdelta == 0.0:
            lo, hi = float(Y.min()), float(Y.max())
            width = max(hi - lo, 1e-3 * max(1.0, abs(lo), abs(hi))) * 4.0
            self._hdelta = width / B
            self._horigin = 0.5 * (lo + hi) - 0.5 * width
        while True:
            idx = np.floor((Y - self._horigin) / self._hdelta)
            lo_i, hi_i = float(idx.min()), float(idx.max())
            if lo_i >= 0 and hi_i < B:
                break
            # widen: merge bin pairs, keep the old range in the half towards the data
            n, s1 = self._hn, self._hs
            if lo_i < 0:
                self._horigin -= B * self._hdelta
                n = np.concatenate((np.zeros(B), n))
                s1 = np.concatenate((np.zeros(B), s1))
            else:
                n = np.concatenate((n, np.zeros(B)))
                s1 = np.concatenate((s1, np.zeros(B)))
            self._hn = n.reshape(B, 2).sum(axis=1)
            self._hs = s1.reshape(B, 2).sum(axis=1)
            self._hdelta *= 2.0
        idx = idx.astype(np.intp)
        wt = np.ones(Y.size) if w is None else w
        self._hn = decay * self._hn + np.bincount(idx, weights=wt, minlength=B)
        self._hs = decay * self._hs + np.bincount(idx, weights=wt * Y, minlength=B)

    def _ml_loglik(self, phi: np.ndarray) -> float | None:
        """Profile log-likelihood (up to a constant) on the statistics; ``None`` if invalid."""
        if not self._ml_valid(phi):
            return None
        wv, gam = _ml_w(phi, self.na, self.nb, self.r)
        Q = float(wv @ self._S @ wv)
        ybar, n = self._ml_points()
        dg = np.polynomial.polynomial.polyval(ybar, np.polynomial.polynomial.polyder(gam))
        if not (Q > 0 and np.all(dg > 0)):
            return None
        N = self._Nw
        return -0.5 * N * math.log(Q / N) + float(n @ np.log(dg))

    #: points and weight of the barrier that keeps ``g' > 0`` between the data
    _ML_GRID = 256
    _ML_BARRIER = 1e-3

    def _ml_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Where ``log g'`` is summed: the histogram bin means (weights: their counts)
        and a grid over their range with a tiny weight.

        The grid is a log barrier: it keeps ``g`` monotone on the whole interval of
        the data, also in gaps without data (the paper's ``g' = (y - 1)^4`` leaves
        one around ``y = 1``), at a cost of ``_ML_GRID * _ML_BARRIER`` samples' worth
        of weight.
        """
        hn, hs = self._hn, self._hs
        cached = self._ml_pts
        if cached is not None and cached[0] is hn and cached[1] is hs:  # the arrays are replaced, not changed
            return cached[2]
        mask = hn > 0
        n = hn[mask]
        ybar = hs[mask] / n
        grid = np.linspace(ybar[0], ybar[-1], self._ML_GRID)
        pts = np.concatenate((ybar, grid)), np.concatenate((n, np.full(grid.size, self._ML_BARRIER)))
        self._ml_pts = (hn, hs, pts)
        return pts

    def _ml_newton(self, base: float | None = None) -> float | None:
        """One damped scoring step from ``_phi`` (log-likelihood ``base``, computed when ``None``);
        the log-likelihood it reached, ``None`` when no improving step exists."""
        na, nb, r = self.na, self.nb, self.r
        phi = self._phi
        if base is None:
            base = self._ml_loglik(phi)
        if base is None:
            # New data where g' <= 0: restore feasibility by pulling the
            # nonlinearity towards g(y) = y (always monotone) just far enough.
            k = na + nb + 1
            lo, hi = 0.0, 1.0
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                cand = phi.copy()
                cand[k:] *= mid
                if self._ml_loglik(cand) is None:
                    hi = mid
                else:
                    lo = mid
            phi = phi.copy()
            phi[k:] *= lo
            base = self._ml_loglik(phi)
            if base is None:
                return None
            self._phi = phi
        wv, J, gam = _ml_parts(phi, na, nb, r)
        Sw = self._S @ wv
        Q = float(wv @ Sw)
        N = self._Nw
        ybar, n = self._ml_points()
        dg = np.polynomial.polynomial.polyval(ybar, np.polynomial.polynomial.polyder(gam))
        q = na + nb + r
        kappa = np.zeros((ybar.size, q))
        for col, j in enumerate(range(2, r + 1), start=na + nb + 1):
            kappa[:, col] = j * ybar ** (j - 1) / dg
        grad = -(N / Q) * (J.T @ Sw) + kappa.T @ n
        H = (N / Q) * (J.T @ self._S @ J) + (kappa * n[:, None]).T @ kappa
        step = _solve(H, grad)
        if step is None:
            return None
        for _ in range(30):
            cand = phi + step
            ll = self._ml_loglik(cand)
            if ll is not None and ll >= base:
                self._phi = cand
                return ll if ll > base else None
            step = 0.5 * step
        return None

    def _ml_valid(self, phi: np.ndarray) -> bool:
        """Finite with a stable ``A`` (``g' > 0`` on the data is checked by :meth:`_ml_loglik`)."""
        return bool(np.all(np.isfinite(phi))) and is_stable(phi[: self.na])

    def _refresh_aux(self) -> None:
        """Refresh the auxiliary model ``B/A`` (34) from the Stage I LS estimate.

        The instruments always come from the LS linear part, as in the first IV
        iteration of the paper's scheme: ``benchmarks/paper_tables.py`` measures
        one such pass to be as accurate as iterating at the paper's noise levels,
        and it leaves no loop from the IV estimate back into its own instruments.
        An unstable ``A`` is projected inside radius ``rho`` and counted.
        """
        na, nb = self.na, self.nb
        t = self._kf.x[:, 0] if self._kf is not None else self._theta_ls
        a, b = t[:na].copy(), t[na : na + nb].copy()
        if not is_stable(a, self._opts.rho):
            a, _ = stabilize(a, self._opts.rho)
            self._projections += 1
        self._aux_a, self._aux_b = a.tolist(), b.tolist()

    # --------------------------------------------------------------- snapshot
    def estimate(self) -> Estimate:
        """The current estimate: an immutable snapshot including every sample so far.

        Cheap to take: it holds references to the sums (replaced, never
        modified in place) and views of the unfinished block's rows (rows
        written once; a flush starts new buffers); solves happen when the
        snapshot is read.
        """
        return self._snapshot(self._ml_on)

    def _snapshot(self, refined: bool) -> Estimate:
        """:meth:`estimate`, with or without the refinement (the Stage I/II estimate it starts from)."""
        stage = self._stage(refined)
        m = self._m
        lam = self._opts.forgetting
        # Views, not copies: rows below m never change, and a flush replaces the buffers.
        X = self._Xb[:m] if m else None
        Y = self._Yb[:m] if m else None
        if self._kf is not None:
            stage1: tuple[Any, ...] = ("kalman", self._kf.x[:, 0].copy(),
                                       np.diagonal(self._kf.P) / float(self._opts.noise_var))
        elif self._reports_iv():
            Z = self._Zb[:m] if m else None
            stage1 = ("iv", self._G_iv, self._h_iv, self._Szz, self._theta_iv, X, Z, Y, lam, self._G0)
        else:
            stage1 = ("ls", self._G_ls, self._h_ls, None, self._theta_ls, X, X, Y, lam, self._G0)
        stage2 = None
        if self._iv_on and self._niv >= self._opts.iv_settle and stage != "warming":
            Z2 = self._Z2b[:m] if m else None
            Q2 = self._Q2b[:m] if m else None
            stage2 = (self._G2, self._S2, Z2, Q2, lam)
        error = self._error
        if m:
            error = float(self._Yb[m - 1]) - float(self._Xb[m - 1] @ self._theta_cur())
        return Estimate(
            n=self._n,
            stage=stage,
            error=error,
            sigma2=float(self._sigma2),
            rejected=self._rejected,
            projections=self._projections,
            resets=self._resets,
            frozen=self._frozen,
            _orders=(self.na, self.nb, self.r),
            _stage1=stage1,
            _stage2=stage2,
            _refined=((self._phi.copy(), self._S, self._hn, self._hs, self._Nw) if refined else None),
        )

    # ------------------------------------------------------------ persistence
    _LISTS = ("_ypl", "_ul", "_spl", "_s2pl", "_sl", "_aux_a", "_aux_b")
    _ARRAYS = (
        "_Xb", "_Zb", "_Yb", "_Q2b", "_Z2b",
        "_G_ls", "_h_ls", "_G_iv", "_h_iv", "_Szz", "_G2", "_S2", "_theta_ls", "_theta_iv", "_phi", "_S", "_hn", "_hs",
    )
    _SCALARS = (
        "_n", "_nreg", "_niv", "_fill", "_m", "_rejected", "_projections", "_resets",
        "_frozen", "_iv_on", "_iv_ok", "_aux_hold", "_ml_on", "_ml_blocks", "_Nw", "_hdelta", "_horigin", "_error", "_sigma2", "_wsum",
    )

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state; :meth:`from_state_dict` resumes bit-identically.

        Floats survive JSON exactly (``json`` writes the shortest repr that reads
        back to the same double).
        """
        d: dict[str, Any] = {
            "format": "online-wiener/OnlineIdentifier/1",
            "version": __version__,
            "orders": [self.na, self.nb, self.r],
            "options": self.options,
            "scalars": {k[1:]: getattr(self, k) for k in self._SCALARS},
            "arrays": {k[1:]: getattr(self, k).tolist() for k in self._ARRAYS},
            "lists": {k[1:]: [list(v) if isinstance(v, list) else v for v in getattr(self, k)] for k in self._LISTS},
        }
        if self._kf is not None:
            d["kalman"] = {"x": self._kf.x[:, 0].tolist(), "P": self._kf.P.tolist()}
        return d

    @classmethod
    def from_state_dict(cls, d: Mapping[str, Any]) -> "OnlineIdentifier":
        """Rebuild an identifier from :meth:`state_dict` output.

        Raises
        ------
        ConfigError
            If the dict is not a state of this class (missing keys, wrong shapes).
        """
        try:
            if d.get("format") != "online-wiener/OnlineIdentifier/1":
                raise ValueError(f"unknown format {d.get('format')!r}")
            na, nb, r = (int(v) for v in d["orders"])
            ident = cls(na, nb, r, **d["options"])
            for k in cls._SCALARS:
                cur = getattr(ident, k)
                setattr(ident, k, type(cur)(d["scalars"][k[1:]]))
            for k in cls._LISTS:
                cur = getattr(ident, k)
                val = [[float(x) for x in v] if isinstance(v, list) else float(v) for v in d["lists"][k[1:]]]
                if len(val) != len(cur):
                    raise ValueError(f"{k[1:]} has {len(val)} entries, expected {len(cur)}")
                setattr(ident, k, val)
            for k in cls._ARRAYS:
                cur = getattr(ident, k)
                setattr(ident, k, np.array(d["arrays"][k[1:]], dtype=float).reshape(cur.shape))
            if ident._kf is not None:
                ident._kf.x = np.array(d["kalman"]["x"], dtype=float).reshape(-1, 1)
                ident._kf.P = np.array(d["kalman"]["P"], dtype=float).reshape(ident.p, ident.p)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ConfigError(f"not an OnlineIdentifier state: {exc}") from None
        return ident
