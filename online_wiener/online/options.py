"""Options of the online identifier: one frozen set of defaults shared by the command line,
replay and the service (:class:`Options`), and the prior-matrix parser (:func:`matrix_option`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError
from ..instrumental import DEFAULT_STAGE2_INSTRUMENTS

__all__ = ["Options", "matrix_option"]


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
    aux_every : int, default 100
        Block length: refresh period (samples) of the Stage I solve and of the
        auxiliary model ``B/A`` (34), and the step of the refinement's statistics.
        The block steps cost the same whatever the length (they combine sums the
        samples kept), so their share of the cost per sample falls as ``1 / aux_every``;
        the Stage I/II estimates include every sample whatever the length, and the
        refined one the blocks published (``MAX_STEPS + 2`` samples after each).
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
    refine : {"ml", None}, default "ml"
        ``"ml"``: the exact-likelihood refinement after Stage II has settled, with the
        two-stage IV as its warm start (the estimate at the Cramer-Rao bound).  ``None``:
        the paper's two-stage IV estimator itself.  The refinement assumes constant
        parameters over the forgetting horizon; with ``mode="kalman"`` (fast drift) pass
        ``refine=None`` to report the Kalman estimate.
    delay : int, default 1
        Input delay ``nk >= 0`` (MATLAB convention): ``B(q) = b_1 q^-nk + .. +
        b_nb q^-(nk+nb-1)``; 1 is the paper.  With ``nk = 0`` (direct feedthrough)
        ``y_i`` depends on ``u_i``: :meth:`update` with ``(u_i, y_i)`` puts ``u_i`` in
        the regressor of ``y_i``.
    """

    forgetting: float = 1.0
    p0: Any = 1e4
    iv_start: int = 200
    iv_settle: int = 200
    aux_every: int = 100
    instruments: str = DEFAULT_STAGE2_INSTRUMENTS
    rho: float = 0.999
    mode: str = "rls"
    drift: Any = 0.0
    noise_var: float = 1.0
    refine: str | None = "ml"
    delay: int = 1

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise ConfigError(msg)

        def number(v: Any) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        if not (number(self.forgetting) and 0.0 < self.forgetting <= 1.0):
            bad(f"forgetting must be in (0, 1], got {self.forgetting!r}")
        for name in ("iv_start", "iv_settle", "aux_every", "delay"):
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


def matrix_option(spec: Any, p: int, what: str) -> np.ndarray:
    """A scalar (times identity), a diagonal or a full ``p x p`` matrix option as a matrix."""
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
