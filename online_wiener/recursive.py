"""Recursive two-stage identification: one sample in, updated Stage I and Stage II out.

:class:`OnlineIdentifier` runs the batch method of :mod:`online_wiener.batch` as a
per-sample recursion with O(p^2) memory and work per sample:

* **Stage I** -- recursive least squares on the transformed model (21)-(23) from
  the first complete regressor, then recursive IV with the instruments (35) built
  from an auxiliary linear model ``s^_i = B/A u_i`` (34) simulated sample by
  sample.  The IV recursion starts after ``iv_start`` samples (from the LS
  estimate, with the initial covariance) and replaces LS in the output after
  ``iv_settle`` more.  The auxiliary model is refreshed from the current estimate
  every ``aux_every`` samples and is never unstable: an unstable ``A`` is
  projected inside radius ``rho`` (:func:`~online_wiener.model.stabilize`) and
  counted in ``projections``.
* **Stage II** -- recursive IV of ``theta_2`` (39)-(48).  The regressor (43) is
  linear in ``c = [1, a_1..a_na]``: ``x-bar_i = W_i c`` with ``W_i`` made of
  output powers only, and ``y*_i = y_i - x~_i^T theta_1`` (41), (47) is linear
  in ``theta_1``.  The recursion therefore accumulates the instrument-weighted
  sums of ``W_i``, ``x~_i`` and ``y_i`` and solves (48) with the *current* Stage I
  estimate whenever an estimate is read: the same solution the batch Stage II
  would give with the current linear part, for O(r^2 na) work per sample.

Bad samples (NaN, infinity) are rejected and counted; the state is left exactly
as it was, and the lag buffers are restarted: the next ``max(na, nb)`` samples
refill them and are used for nothing else (the auxiliary simulation restarts
from rest).  The same holds for :meth:`OnlineIdentifier.restart_lags`, which a
service calls on a gap in the sample sequence.

Examples
--------
>>> from online_wiener import OnlineIdentifier
>>> from online_wiener.systems import paper_system, generate
>>> d = generate(paper_system(), 3000, 0.01, seed=0)
>>> ident = OnlineIdentifier(2, 2, 5)
>>> est = ident.update_many(d.u, d.y)
>>> est.n, est.stage
(3000, 'iv')
>>> bool(abs(est.model.a[0] + 1.6253) < 0.01)
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from typing import Any, Iterable, Literal, Mapping

import numpy as np

from . import __version__
from .batch import DEFAULT_STAGE2_INSTRUMENTS
from .errors import ConfigError, DataError, ModelError
from .model import WienerModel, is_stable, stabilize
from .regressors import n_params, start_index

__all__ = ["OnlineIdentifier", "Estimate", "Options"]

Stage = Literal["warming", "ls", "iv"]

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
        Initial covariance of Stage I: a scalar (times identity), the diagonal,
        or the full ``p x p`` matrix.  Also the covariance the IV recursion
        starts from and the one restored by a non-finite reset.
    iv_start : int, default 200
        Regression updates of LS before the IV recursion starts.
    iv_settle : int, default 200
        IV updates before IV replaces LS in the output (stage ``"iv"``).
    aux_every : int, default 10
        Refresh period (samples) of the auxiliary model ``B/A`` (34).
    aux_gain : float, default 0.1
        Low-pass gain of the auxiliary-model refresh once IV has settled, in (0, 1].
    instruments : {"simulated", "paper"}
        Stage II instruments: from ``s^ = B/A u`` or from ``s~`` (41), as in batch.
    rho : float, default 0.999
        Stability radius of the auxiliary model.
    mode : {"rls", "kalman"}, default "rls"
        ``"kalman"`` runs Stage I as a random-walk Kalman filter
        (``filterpy.kalman.KalmanFilter``, ``F = I``, drift covariance ``Q``).
    drift : float or list, default 0.0
        ``Q`` of the Kalman mode: scalar (times identity) or diagonal.
    noise_var : float, default 1.0
        Measurement variance ``R`` of the Kalman mode (RLS has an implicit 1).
    trace_max : float or None, default None
        Bound on ``trace(P)``; ``None`` means ``trace(p0)``.  While the trace is at
        the bound forgetting is suspended (anti-windup under poor excitation), and
        a larger trace (Kalman drift) is scaled back to it.
    p_floor : float, default 0.0
        Floor on the diagonal of the LS covariance (0 disables).
    refine : {None, "ml"}
        Exact-likelihood refinement after Stage II has converged.
    """

    forgetting: float = 1.0
    p0: Any = 1e4
    iv_start: int = 200
    iv_settle: int = 200
    aux_every: int = 10
    aux_gain: float = 0.1
    instruments: str = DEFAULT_STAGE2_INSTRUMENTS
    rho: float = 0.999
    mode: str = "rls"
    drift: Any = 0.0
    noise_var: float = 1.0
    trace_max: float | None = None
    p_floor: float = 0.0
    refine: str | None = None

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise ConfigError(msg)

        if not (isinstance(self.forgetting, (int, float)) and 0.0 < self.forgetting <= 1.0):
            bad(f"forgetting must be in (0, 1], got {self.forgetting!r}")
        for name in ("iv_start", "iv_settle", "aux_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < (1 if name == "aux_every" else 0):
                bad(f"{name} must be an integer >= {1 if name == 'aux_every' else 0}, got {v!r}")
        if not (isinstance(self.aux_gain, (int, float)) and 0.0 < self.aux_gain <= 1.0):
            bad(f"aux_gain must be in (0, 1], got {self.aux_gain!r}")
        if self.instruments not in ("simulated", "paper"):
            bad(f"instruments must be 'simulated' or 'paper', got {self.instruments!r}")
        if not (isinstance(self.rho, (int, float)) and 0.0 < self.rho < 1.0):
            bad(f"rho must be in (0, 1), got {self.rho!r}")
        if self.mode not in ("rls", "kalman"):
            bad(f"mode must be 'rls' or 'kalman', got {self.mode!r}")
        if not (isinstance(self.noise_var, (int, float)) and self.noise_var > 0 and math.isfinite(self.noise_var)):
            bad(f"noise_var must be a finite number > 0, got {self.noise_var!r}")
        if self.trace_max is not None and not (self.trace_max > 0 and math.isfinite(self.trace_max)):
            bad(f"trace_max must be a finite number > 0 or None, got {self.trace_max!r}")
        if not (self.p_floor >= 0 and math.isfinite(self.p_floor)):
            bad(f"p_floor must be a finite number >= 0, got {self.p_floor!r}")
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


@dataclass(frozen=True, eq=False)
class Estimate:
    """Immutable snapshot of :class:`OnlineIdentifier` after a sample.

    Attributes
    ----------
    n : int
        Samples included in the estimate (accepted and adapted on).
    stage : {"warming", "ls", "iv"}
        Stage reached: ``"warming"`` before ``p`` regression updates, then LS,
        then IV (Stage I IV and Stage II).
    theta : ndarray
        Stage I transformed parameters (22) in use (LS or IV).
    error : float
        A-priori prediction error ``y_i - x_i^T theta_{i-1}`` of the last sample
        (0.0 while the lag buffers fill; unchanged by a rejected sample).
    sigma2 : float
        Running variance of the a-posteriori Stage I residual.
    rejected, projections, resets : int
        Counters: rejected samples, auxiliary-model projections, covariance resets.
    frozen : bool
        Whether the identifier was frozen (predicting without adapting).
    """

    n: int
    stage: str
    theta: np.ndarray
    error: float
    sigma2: float
    rejected: int
    projections: int
    resets: int
    frozen: bool
    _orders: tuple[int, int, int] = field(repr=False)
    _cov: tuple[np.ndarray, ...] = field(repr=False)
    _stage2: tuple[np.ndarray, ...] | None = field(repr=False)

    @cached_property
    def _se_theta_diag(self) -> np.ndarray:
        """Stage I standard errors: ``sigma2 * diag(P)`` (LS), ``sigma2 * diag(P S_zz P^T)`` (IV)."""
        if len(self._cov) == 2:
            P, Szz = self._cov
            d = np.einsum("ij,jk,ik->i", P, Szz, P)
        else:
            d = self._cov[0]
        return np.sqrt(np.abs(self.sigma2 * d))

    @cached_property
    def _solution(self) -> tuple[np.ndarray, np.ndarray]:
        """``(gamma, se_gamma)``: Stage II (48) when available, else (20)/(38)."""
        na, nb, r = self._orders
        theta = self.theta
        if self._stage2 is not None:
            A3, C2, c1, S2 = self._stage2
            c = np.concatenate(([1.0], theta[:na]))
            M = A3 @ c
            rhs = c1 - C2 @ theta[: na + nb]
            try:
                if np.linalg.cond(M) < _STAGE2_MAX_COND:
                    Minv = np.linalg.inv(M)
                    theta2 = -(Minv @ rhs)
                    if np.all(np.isfinite(theta2)):
                        cov = self.sigma2 * (Minv @ S2 @ Minv.T)
                        se2 = np.sqrt(np.abs(np.diag(cov)))
                        gamma = np.concatenate(([theta2[0], 1.0], theta2[1:]))
                        se = np.concatenate(([se2[0], 0.0], se2[1:]))
                        return gamma, se
            except np.linalg.LinAlgError:
                pass
        # (38) and the m = 0 entries of (20), as for batch LS.
        sd = self._se_theta_diag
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

    @property
    def a(self) -> np.ndarray:
        """``a_1..a_na``."""
        return self.theta[: self._orders[0]].copy()

    @property
    def b(self) -> np.ndarray:
        """``b_1..b_nb``."""
        na, nb, _ = self._orders
        return self.theta[na : na + nb].copy()

    @property
    def gamma(self) -> np.ndarray:
        """``gamma_0..gamma_r`` (``gamma_1 = 1``)."""
        return self._solution[0].copy()

    @property
    def se_a(self) -> np.ndarray:
        """Standard errors of ``a`` (from the Stage I covariance diagonal)."""
        return self._se_theta_diag[: self._orders[0]].copy()

    @property
    def se_b(self) -> np.ndarray:
        """Standard errors of ``b``."""
        na, nb, _ = self._orders
        return self._se_theta_diag[na : na + nb].copy()

    @property
    def se_gamma(self) -> np.ndarray:
        """Standard errors of ``gamma`` (0 for the fixed ``gamma_1``)."""
        return self._solution[1].copy()

    @property
    def se_theta(self) -> np.ndarray:
        """Standard errors of the Stage I parameters."""
        return self._se_theta_diag.copy()

    @cached_property
    def model(self) -> WienerModel:
        """The current :class:`~online_wiener.model.WienerModel`."""
        return WienerModel(a=self.a, b=self.b, gamma=self._solution[0])

    def to_dict(self) -> dict[str, Any]:
        """Flat JSON-able dict (the estimate message of the MCAP/Zenoh contract).

        Non-finite numbers would be written as ``None``; the identifier never
        produces them.
        """

        def num(x: float) -> float | None:
            x = float(x)
            return x if math.isfinite(x) else None

        def arr(x: np.ndarray) -> list[float | None]:
            return [num(v) for v in x]

        m = self.model
        return {
            "n": self.n,
            "stage": self.stage,
            "a": arr(m.a),
            "b": arr(m.b),
            "gamma": arr(m.gamma),
            "sigma2": num(self.sigma2),
            "error": num(self.error),
            "se_a": arr(self.se_a),
            "se_b": arr(self.se_b),
            "se_gamma": arr(self.se_gamma),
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
        See :class:`Options`.

    Notes
    -----
    Memory and work per sample are O(p^2) with ``p = na + nb + 1 + (r-1)(na+1)``;
    nothing grows with the number of samples.  The identifier does no I/O and
    starts no threads.  The same samples give bit-identical estimates whether
    they arrive through :meth:`update`, :meth:`update_many` or a restored
    :meth:`state_dict`.

    Examples
    --------
    >>> ident = OnlineIdentifier(1, 1, 2, forgetting=0.999)
    >>> est = ident.update(0.5, 0.1)
    >>> est.n, est.stage
    (1, 'warming')
    """

    def __init__(self, na: int, nb: int, r: int, **options: Any) -> None:
        for name, v in (("na", na), ("nb", nb), ("r", r)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
        self.na, self.nb, self.r = int(na), int(nb), int(r)
        self._opts = Options.from_dict(options)
        self.p = n_params(self.na, self.nb, self.r)
        self._P0 = _matrix(self._opts.p0, self.p, "p0")
        if not np.allclose(self._P0, self._P0.T) or np.any(np.linalg.eigvalsh(0.5 * (self._P0 + self._P0.T)) <= 0):
            raise ConfigError("p0 must be symmetric positive definite")
        self._Q = _matrix(self._opts.drift, self.p, "drift") if self._opts.mode == "kalman" else None
        self._trace_max = float(self._opts.trace_max) if self._opts.trace_max is not None else float(np.trace(self._P0))
        self._kf = None
        self.reset()

    # ---------------------------------------------------------------- options
    @property
    def options(self) -> dict[str, Any]:
        """Every option (JSON-able), as given to the constructor plus defaults."""
        return self._opts.to_dict()

    @property
    def orders(self) -> tuple[int, int, int]:
        """``(na, nb, r)``."""
        return self.na, self.nb, self.r

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget everything: back to the state of a new identifier (options kept)."""
        na, nb, r, p = self.na, self.nb, self.r, self.p
        self._n = 0  # samples adapted on
        self._nreg = 0  # Stage I regression updates
        self._niv = 0  # IV updates
        self._fill = 0  # valid lags in the buffers
        self._rejected = 0
        self._projections = 0
        self._resets = 0
        self._frozen = False
        self._error = 0.0
        self._sigma2 = 0.0
        self._ypow = np.zeros((na + 1, r))  # row m: powers of y_{i-m}
        self._ubuf = np.zeros(nb)  # u_{i-1}..u_{i-nb}
        self._spow = np.zeros((na + 1, r))  # row m: powers of s^_{i-m}
        self._s2pow = np.zeros((na + 1, r))  # row m: powers of s~_{i-m} (Stage II "paper")
        self._sbuf = np.zeros(na)  # s^_{i-1}..s^_{i-na}
        self._x = np.zeros(p)
        self._z = np.zeros(p)
        self._theta_ls = np.zeros(p)
        self._P_ls = self._P0.copy()
        self._theta_iv = np.zeros(p)
        self._P_iv = self._P0.copy()
        self._Szz = np.zeros((p, p))
        self._aux_a = np.zeros(na)
        self._aux_b = np.zeros(nb)
        self._c_aux = np.concatenate(([1.0], self._aux_a))
        # Stage II sums (from the IV start)
        self._A3 = np.zeros((r, r, na + 1))
        self._C2 = np.zeros((r, na + nb))
        self._c1 = np.zeros(r)
        self._S2 = np.zeros((r, r))
        if self._opts.mode == "kalman":
            self._kf = self._make_kf()

    def _make_kf(self) -> Any:
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=self.p, dim_z=1)
        kf.x = np.zeros((self.p, 1))
        kf.P = self._P0.copy()
        kf.F = np.eye(self.p)
        kf.Q = self._Q.copy()
        kf.R = np.array([[float(self._opts.noise_var)]])
        return kf

    def freeze(self) -> None:
        """Stop adapting: :meth:`update` still predicts and shifts the lag buffers."""
        self._frozen = True

    def unfreeze(self) -> None:
        """Resume adapting after :meth:`freeze`."""
        self._frozen = False

    @property
    def frozen(self) -> bool:
        """Whether the identifier is frozen."""
        return self._frozen

    def restart_lags(self) -> None:
        """Restart the lag buffers (after a gap): estimates are kept, the next
        ``max(na, nb)`` samples refill the buffers, the auxiliary simulation restarts from rest."""
        self._fill = 0
        self._ypow[:] = 0.0
        self._ubuf[:] = 0.0
        self._spow[:] = 0.0
        self._s2pow[:] = 0.0
        self._sbuf[:] = 0.0

    # ----------------------------------------------------------------- update
    @property
    def stage(self) -> Stage:
        """Current stage."""
        if self._nreg < self.p:
            return "warming"
        if self._niv >= self._opts.iv_settle and self._nreg > self._opts.iv_start:
            return "iv"
        return "ls"

    def _theta(self) -> np.ndarray:
        if self.stage == "iv":
            return self._theta_iv
        if self._kf is not None and self._niv == 0:
            return self._kf.x[:, 0]
        return self._theta_ls

    def update(self, u: float, y: float) -> Estimate:
        """Take sample ``i``: input ``u_i`` and output ``y_i``; return the new estimate.

        By (1) the update at ``i`` uses ``y_i`` and ``u_{i-1}, u_{i-2}, ...``; ``u_i``
        enters the buffers for the next samples.  A non-finite sample is rejected
        (counted in ``rejected``), leaves the estimates untouched and restarts the
        lag buffers.
        """
        self._step(u, y)
        return self.estimate()

    def update_many(self, u: Iterable[float], y: Iterable[float]) -> Estimate | None:
        """Take a sequence of samples; return the estimate after the last one.

        Bit-identical to calling :meth:`update` on each pair.  Returns ``None``
        for empty input.
        """
        us = np.asarray(u, dtype=float).reshape(-1)
        ys = np.asarray(y, dtype=float).reshape(-1)
        if us.size != ys.size:
            raise DataError(f"u and y differ in length ({us.size} vs {ys.size})")
        if us.size == 0:
            return None
        step = self._step
        for ui, yi in zip(us.tolist(), ys.tolist()):
            step(ui, yi)
        return self.estimate()

    def _step(self, u: float, y: float) -> None:
        try:
            u = float(u)
            y = float(y)
        except (TypeError, ValueError):
            self._reject()
            return
        if not (math.isfinite(u) and math.isfinite(y)):
            self._reject()
            return
        na, nb, r = self.na, self.nb, self.r
        # powers of y_i into row 0 (rows 1.. hold the lags)
        ypow = self._ypow
        ypow[1:] = ypow[:-1]
        pw = [y] * r
        for j in range(1, r):
            pw[j] = pw[j - 1] * y
        ypow[0] = pw
        n0 = start_index(na, nb)
        iv_on = self._nreg >= self._opts.iv_start
        if self._fill >= n0:
            x = self._x
            x[:na] = -ypow[1:, 0]
            x[na : na + nb] = self._ubuf
            x[na + nb] = -1.0
            x[na + nb + 1 :] = -ypow[:, 1:].T.ravel()
            if iv_on and self._niv == 0 and not self._frozen:
                self._start_iv()
            w = self._instrument_signal(u)
            if iv_on:
                z = self._z
                sp = self._spow
                z[:na] = -sp[1:, 0]
                z[na : na + nb] = self._ubuf
                z[na + nb] = 1.0
                z[na + nb + 1 :] = -sp[:, 1:].T.ravel()
            if not self._frozen:
                self._adapt(x, y, iv_on)
                self._n += 1
            else:
                self._error = y - float(x @ self._theta())
        else:
            w = self._instrument_signal(u)
            if not self._frozen:
                self._n += 1
        self._fill += 1
        self._push_lags(u, w)

    def _instrument_signal(self, u: float) -> float:
        """The signal ``w_i`` whose powers form the instruments at ``i`` (row 0 of ``_spow``).

        ``s^_i = -sum a_m s^_{i-m} + sum b_m u_{i-m}`` (34) for the auxiliary model;
        for Stage II "paper" instruments the Stage II part uses ``s~_i`` (41) instead,
        but Stage I always uses ``s^``.
        """
        s = float(self._aux_b @ self._ubuf - self._aux_a @ self._sbuf)
        pw = [s] * self.r
        for j in range(1, self.r):
            pw[j] = pw[j - 1] * s
        sp = self._spow
        sp[1:] = sp[:-1]
        sp[0] = pw
        return s

    def _push_lags(self, u: float, s: float) -> None:
        ub = self._ubuf
        ub[1:] = ub[:-1]
        ub[0] = u
        if self.na:
            sb = self._sbuf
            sb[1:] = sb[:-1]
            sb[0] = s

    def _reject(self) -> None:
        self._rejected += 1
        self.restart_lags()

    def _start_iv(self) -> None:
        """Start the IV recursion from the LS estimate and its covariance.

        Starting from ``P_ls`` (the inverse LS information) instead of ``p0`` keeps
        the first IV steps as well determined as LS; the LS information it carries
        weighs ``iv_start / n`` of the total and fades as samples accumulate.
        """
        self._theta_iv = self._theta_ls.copy() if self._kf is None else self._kf.x[:, 0].copy()
        self._P_iv = (self._P_ls if self._kf is None else self._kf.P).copy()

    def _refresh_aux(self) -> None:
        """Refresh the auxiliary model ``B/A`` (34) that generates the instruments.

        Before IV has settled it follows the LS estimate; afterwards it moves
        towards the IV estimate by the fraction ``aux_gain`` (a first-order
        low-pass filter), so the instruments never jump with a noisy estimate.
        An unstable result is projected inside radius ``rho`` and counted.
        """
        na, nb = self.na, self.nb
        if self._niv >= self._opts.iv_settle:
            g = self._opts.aux_gain
            target = self._theta_iv
            a = self._aux_a + g * (target[:na] - self._aux_a)
            b = self._aux_b + g * (target[na : na + nb] - self._aux_b)
        else:
            src = self._theta_ls if self._kf is None else self._kf.x[:, 0]
            a = src[:na].copy()
            b = src[na : na + nb].copy()
        if not is_stable(a, self._opts.rho):
            a, _ = stabilize(a, self._opts.rho)
            self._projections += 1
        self._aux_a = a
        self._aux_b = b
        self._c_aux = np.concatenate(([1.0], a))

    def _forgetting(self, P: np.ndarray) -> float:
        lam = self._opts.forgetting
        if lam < 1.0 and np.trace(P) >= self._trace_max:
            return 1.0  # anti-windup: no forgetting while the covariance is at its bound
        return lam

    def _adapt(self, x: np.ndarray, y: float, iv_on: bool) -> None:
        opts = self._opts
        self._nreg += 1
        e_ls = self._ls_update(x, y) if (not iv_on or self._niv < opts.iv_settle) else 0.0
        if iv_on:
            e, lam = self._iv_update(x, y)
            self._niv += 1
            self._stage2_accumulate(x, y, lam)
            self._error = e if self._niv >= opts.iv_settle else e_ls
            if self._niv % opts.aux_every == 0:
                self._refresh_aux()
        elif self._nreg >= self.p and self._nreg % opts.aux_every == 0:
            # keep the auxiliary simulation in steady state before IV starts
            self._refresh_aux()

    def _iv_update(self, x: np.ndarray, y: float) -> tuple[float, float]:
        """One recursive IV step of (36): ``k = P z / (lambda + x^T P z)``,
        ``P <- (P - k x^T P) / lambda``; in Kalman mode ``P <- P + Q`` first and
        ``R`` replaces ``lambda``.  Returns the a-priori error and the factor used."""
        z = self._z
        P = self._P_iv
        if self._kf is not None:
            P = P + self._Q
            lam, rterm = 1.0, float(self._opts.noise_var)
        else:
            lam = self._forgetting(P)
            rterm = lam
        Pz = P @ z
        xP = x @ P
        denom = rterm + float(xP @ z)
        e = y - float(x @ self._theta_iv)
        if not (math.isfinite(denom) and abs(denom) > 1e-300):
            self._P_iv = self._P0.copy()
            self._resets += 1
            return e, lam
        k = Pz / denom
        theta_new = self._theta_iv + k * e
        P_new = P - k[:, None] * xP[None, :]
        if lam != 1.0:
            P_new /= lam
        if self._kf is not None:
            tr = float(np.trace(P_new))
            if tr > self._trace_max:
                P_new *= self._trace_max / tr
        if math.isfinite(float(theta_new.sum())) and math.isfinite(float(P_new.sum())):
            self._theta_iv = theta_new
            self._P_iv = P_new
            if lam != 1.0:
                self._Szz *= lam
            self._Szz += z[:, None] * z[None, :]
            if self._niv >= self._opts.iv_settle:
                self._track_sigma2(e * rterm / denom)
        else:
            self._P_iv = self._P0.copy()
            self._resets += 1
        return e, lam

    def _ls_update(self, x: np.ndarray, y: float) -> float:
        """One LS step (RLS, or the Kalman filter in ``mode="kalman"``); returns the a-priori error."""
        opts = self._opts
        if self._kf is not None:
            kf = self._kf
            kf.predict()
            e = y - float(x @ kf.x[:, 0])
            kf.update(np.array([[y]]), H=x[None, :])
            tr = float(np.trace(kf.P))
            if tr > self._trace_max:
                kf.P *= self._trace_max / tr
            if not (np.all(np.isfinite(kf.P)) and np.all(np.isfinite(kf.x))):
                kf.x = self._theta_ls[:, None].copy()
                kf.P = self._P0.copy()
                self._resets += 1
            else:
                self._theta_ls = kf.x[:, 0].copy()
            denom = 1.0
        else:
            P = self._P_ls
            lam = self._forgetting(P)
            Px = P @ x
            denom = lam + float(x @ Px)
            e = y - float(x @ self._theta_ls)
            k = Px / denom
            theta_new = self._theta_ls + k * e
            P_new = P - k[:, None] * Px[None, :]
            if lam != 1.0:
                P_new /= lam
            if self._nreg % opts.aux_every == 0:
                P_new = 0.5 * (P_new + P_new.T)
                if opts.p_floor > 0.0:
                    d = np.diagonal(P_new).copy()
                    np.fill_diagonal(P_new, np.maximum(d, opts.p_floor))
            if math.isfinite(float(theta_new.sum())) and math.isfinite(float(P_new.sum())) and denom > 0:
                self._theta_ls = theta_new
                self._P_ls = P_new
            else:
                self._P_ls = self._P0.copy()
                self._resets += 1
            denom = denom / lam
        if self.stage != "iv":
            self._error = e
            self._track_sigma2(e / denom)
        return e

    def _track_sigma2(self, post: float) -> None:
        lam = self._opts.forgetting
        w = 1.0 / min(self._nreg, 1.0 / (1.0 - lam)) if lam < 1.0 else 1.0 / self._nreg
        self._sigma2 += w * (post * post - self._sigma2)

    def _stage2_accumulate(self, x: np.ndarray, y: float, lam: float) -> None:
        """Add sample ``i`` to the Stage II sums of (48) (see the module notes)."""
        na, nb, r = self.na, self.nb, self.r
        c = self._c_aux
        if self._opts.instruments == "simulated":
            sp = self._spow
        else:
            # s~_i = x~_i^T theta_1 (41) with the current Stage I estimate.
            th = self._theta()
            s = float(x[: na + nb] @ th[: na + nb])
            sp = self._s2pow
            sp[1:] = sp[:-1]
            pw = [s] * r
            for j in range(1, r):
                pw[j] = pw[j - 1] * s
            sp[0] = pw
        zbar = np.empty(r)
        zbar[0] = float(c.sum())
        zbar[1:] = c @ sp[:, 1:]
        W = np.empty((r, na + 1))
        W[0] = 1.0
        W[1:] = self._ypow[:, 1:].T
        if lam != 1.0:
            self._A3 *= lam
            self._C2 *= lam
            self._c1 *= lam
            self._S2 *= lam
        self._A3 += zbar[:, None, None] * W[None, :, :]
        self._C2 += zbar[:, None] * x[None, : na + nb]
        self._c1 += zbar * y
        self._S2 += zbar[:, None] * zbar[None, :]

    # --------------------------------------------------------------- snapshot
    def estimate(self) -> Estimate:
        """The current estimate: an immutable snapshot.

        Cheap to take: the Stage II solve (48) and the standard errors are computed
        from copies of the sums the first time they are read.
        """
        stage = self.stage
        if stage == "iv":
            cov: tuple[np.ndarray, ...] = (self._P_iv.copy(), self._Szz.copy())
            stage2 = (self._A3.copy(), self._C2.copy(), self._c1.copy(), self._S2.copy())
        else:
            if self._kf is not None:
                cov = (np.diagonal(self._kf.P) / float(self._opts.noise_var),)
            else:
                cov = (np.diagonal(self._P_ls).copy(),)
            stage2 = None
        return Estimate(
            n=self._n,
            stage=stage,
            theta=self._theta().copy(),
            error=float(self._error),
            sigma2=float(self._sigma2),
            rejected=self._rejected,
            projections=self._projections,
            resets=self._resets,
            frozen=self._frozen,
            _orders=(self.na, self.nb, self.r),
            _cov=cov,
            _stage2=stage2,
        )

    # ------------------------------------------------------------ persistence
    _ARRAYS = (
        "_ypow", "_ubuf", "_spow", "_s2pow", "_sbuf", "_x", "_z", "_theta_ls", "_P_ls", "_theta_iv", "_P_iv",
        "_Szz", "_aux_a", "_aux_b", "_c_aux", "_A3", "_C2", "_c1", "_S2",
    )
    _SCALARS = ("_n", "_nreg", "_niv", "_fill", "_rejected", "_projections", "_resets", "_frozen",
                "_error", "_sigma2")

    def state_dict(self) -> dict[str, Any]:
        """JSON-able state; :meth:`from_state_dict` resumes bit-identically.

        Floats are kept exactly (``json`` writes the shortest repr that reads back
        to the same double).
        """
        d: dict[str, Any] = {
            "version": __version__,
            "orders": [self.na, self.nb, self.r],
            "options": self.options,
            "scalars": {k[1:]: getattr(self, k) for k in self._SCALARS},
            "arrays": {k[1:]: getattr(self, k).tolist() for k in self._ARRAYS},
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
            na, nb, r = (int(v) for v in d["orders"])
            ident = cls(na, nb, r, **d["options"])
            for k in cls._SCALARS:
                val = d["scalars"][k[1:]]
                cur = getattr(ident, k)
                setattr(ident, k, type(cur)(val))
            for k in cls._ARRAYS:
                cur = getattr(ident, k)
                arr = np.array(d["arrays"][k[1:]], dtype=float).reshape(cur.shape)
                setattr(ident, k, arr)
            if ident._kf is not None:
                ident._kf.x = np.array(d["kalman"]["x"], dtype=float).reshape(-1, 1)
                ident._kf.P = np.array(d["kalman"]["P"], dtype=float).reshape(ident.p, ident.p)
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"not an OnlineIdentifier state: {exc}") from None
        return ident
