"""Validation of a model on data: simulation and prediction fit, residual whiteness and independence.

:func:`validate` compares a :class:`~online_wiener.model.WienerModel` (with its
delay) with measured ``(u, y)``:

``fit``
    free-run simulation ``y_sim = f(B/A u)`` from rest (eqs. (1)-(2) without
    noise), over all ``N`` samples:
    ``fit = 100 (1 - |y - y_sim| / |y - mean y|)`` percent (:func:`fit_percent`;
    100 is perfect, 0 is no better than the mean, negative is worse).
``fit_1step``
    the same for the one-step prediction (the value of
    :meth:`~online_wiener.model.WienerModel.predict`: the series-parallel model
    (16) in the ``v`` domain), over the samples ``i >= n_start`` with a complete
    past.
residuals
    the equation error ``e_i = A(q) g(y_i) - B(q) u_i`` (:func:`online_wiener.batch.equation_error`),
    the model's estimate of the white noise ``epsilon_i`` of (1)/(25), for
    ``i >= n_start``.  Their autocorrelation ``r_e(k)``, ``k = 1..25``, is held
    against the 99 % band ``+-2.576 / sqrt(n)`` of a white sequence, and their
    cross-correlation with the input ``r_eu(k) = corr(e_i, u_{i-k})``,
    ``k = -25..25``, against the same band (valid for any input when ``e`` is
    white and independent of ``u``).  The decisions are portmanteau tests at the
    1 % level: ``white`` when ``Q = n sum_k r_e(k)^2`` is below the 99 %
    quantile of chi-square with 25 degrees of freedom, ``independent`` when
    ``Q = n r_eu^T R_u^{-1} r_eu`` (``R_u``: the input's autocorrelation matrix,
    which makes ``Q`` chi-square with 51 degrees of freedom for a coloured input
    too) is below its 99 % quantile.  The lags outside the band are listed.

The inverse nonlinearity is inverted where the model says (its ``y_range``), else
on the bracket :meth:`~online_wiener.model.WienerModel.f` finds; when ``g`` is not
monotone on such a bracket, on the data interval ``[min y, max y]`` widened by
10 % (or not widened, if ``g`` is monotone only there), with values beyond it
clipped to its ends.  A model that cannot be simulated (``A`` unstable, ``g``
not monotone on the data) has ``fit`` / ``fit_1step`` ``None`` and the reason in
``simulation_error``; the residual tests need no inversion and are always given.

Examples
--------
>>> from online_wiener.systems import generate, paper_system
>>> d = generate(paper_system(), 4000, 0.02, seed=1)
>>> v = validate(paper_system(), d.u, d.y)
>>> round(v.fit), round(v.fit_1step), v.white, v.independent
(45, 85, True, True)

(The paper's noise enters before ``1/A``, whose static gain is 29.5: a free-run
simulation of even the true model explains less than the one-step prediction.)
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .batch import as_series, equation_error
from .errors import DataError, ModelError, NotMonotoneError, OutOfRangeError
from .model import WienerModel

__all__ = ["Validation", "validate", "responses", "fit_percent", "chi2_99", "LAGS"]

#: Largest lag of the correlation tests.
LAGS = 25
#: Two-sided 99 % quantile of the standard normal distribution.
_Z99 = 2.5758293035489004
#: One-sided 99 % quantile of the standard normal (for the chi-square quantile).
_Z99_ONE = 2.3263478740408408


def fit_percent(y: Any, yhat: Any) -> float | None:
    """``100 (1 - |y - yhat| / |y - mean y|)`` (Euclidean norms); ``None`` for a constant ``y``.

    Examples
    --------
    >>> fit_percent([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    100.0
    >>> fit_percent([1.0, 2.0, 3.0], [2.0, 2.0, 2.0])
    0.0
    """
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    den = float(np.linalg.norm(y - y.mean()))
    if not den > 0:
        return None
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


def chi2_99(dof: int) -> float:
    """99 % quantile of chi-square with ``dof`` degrees of freedom (Wilson-Hilferty, ~0.1 % at 25).

    Examples
    --------
    >>> round(chi2_99(25), 1)
    44.3
    """
    c = 2.0 / (9.0 * dof)
    return float(dof * (1.0 - c + _Z99_ONE * math.sqrt(c)) ** 3)


@dataclass(frozen=True)
class Validation:
    """Result of :func:`validate` (module notes); :meth:`to_dict` is the ``--json`` output."""

    model: WienerModel
    n: int
    fit: float | None
    fit_1step: float | None
    simulation_error: str | None
    sigma2: float
    band: float
    autocorr: np.ndarray
    q_auto: float
    white: bool
    cross_lags: np.ndarray
    crosscorr: np.ndarray
    q_cross: float
    independent: bool
    y: np.ndarray = field(repr=False)
    y_sim: np.ndarray | None = field(repr=False)
    y_pred: np.ndarray | None = field(repr=False)
    residuals: np.ndarray = field(repr=False)

    @property
    def auto_outside(self) -> list[int]:
        """Lags ``k >= 1`` with ``|r_e(k)|`` beyond the 99 % band."""
        return [k + 1 for k in np.flatnonzero(np.abs(self.autocorr) > self.band).tolist()]

    @property
    def cross_outside(self) -> list[int]:
        """Lags ``k`` with ``|r_eu(k)|`` beyond the 99 % band."""
        return self.cross_lags[np.abs(self.crosscorr) > self.band].tolist()

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (no arrays of samples)."""
        return {
            "model": self.model.to_dict(),
            "n": self.n,
            "fit": self.fit,
            "fit_1step": self.fit_1step,
            "simulation_error": self.simulation_error,
            "sigma2": self.sigma2,
            "whiteness": {
                "lags": self.autocorr.size, "band": self.band, "autocorr": self.autocorr.tolist(),
                "outside": self.auto_outside, "q": self.q_auto, "q_limit": chi2_99(self.autocorr.size),
                "white": self.white,
            },
            "crosscorr": {
                "lags": self.cross_lags.tolist(), "band": self.band, "values": self.crosscorr.tolist(),
                "outside": self.cross_outside, "q": self.q_cross, "q_limit": chi2_99(self.cross_lags.size),
                "independent": self.independent,
            },
        }

    def plot(self, directory: str | os.PathLike[str]) -> str:
        """Write ``validation.png`` in ``directory`` (created if needed); returns its path.

        Three panels: measured, simulated and predicted output over the first
        300 samples; the residual autocorrelation and the cross-correlation with
        ``u``, each with its 99 % band.
        """
        # matplotlib (about 0.3 s) only when a plot is asked for: select's worker processes import this module
        from matplotlib.figure import Figure  # noqa: PLC0415

        os.makedirs(directory, exist_ok=True)
        path = os.path.join(os.fspath(directory), "validation.png")
        fig = Figure(figsize=(8, 7.5))
        axes = fig.subplots(3, 1)
        k = min(self.y.size, 300)
        t = np.arange(k)
        ax = axes[0]
        ax.plot(t, self.y[:k], color="k", lw=0.8, label="measured")
        if self.y_sim is not None:
            ax.plot(t, self.y_sim[:k], color="C0", lw=0.9, label=f"simulated (fit {self.fit:.1f} %)")
        if self.y_pred is not None:
            ax.plot(t, self.y_pred[:k], color="C1", lw=0.7, ls="--",
                    label=f"one-step prediction (fit {self.fit_1step:.1f} %)")
        ax.set_xlabel("sample")
        ax.set_ylabel("y")
        m = self.model
        ax.set_title(f"na={m.na} nb={m.nb} r={m.r} delay={m.delay}: output on {self.n} samples")
        ax.legend(fontsize=7, loc="lower left", ncol=3, framealpha=0.9)
        ax.grid(alpha=0.3)
        for ax, lags, vals, title in (
            (axes[1], np.arange(1, self.autocorr.size + 1), self.autocorr,
             f"residual autocorrelation ({'white' if self.white else 'NOT white'}, Q = {self.q_auto:.1f})"),
            (axes[2], self.cross_lags, self.crosscorr,
             f"cross-correlation of residuals with u(i-k) "
             f"({'independent' if self.independent else 'NOT independent'}, Q = {self.q_cross:.1f})"),
        ):
            ax.vlines(lags, 0, vals, color="C0")
            ax.plot(lags, vals, "o", color="C0", ms=3)
            ax.axhspan(-self.band, self.band, color="C2", alpha=0.2, lw=0, label="99 % band")
            ax.axhline(0, color="k", lw=0.5)
            ax.set_title(title, fontsize=10)
            ax.set_xlabel("lag k")
            ax.legend(fontsize=7, loc="upper right")
            ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(path, dpi=80)
        return path


#: Halvings of the bisection that inverts ``g`` (see :meth:`~online_wiener.model.WienerModel.f`).
_HALVINGS = 64


def responses(model: WienerModel, u: Any, y: Any, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Free-run simulation ``y_sim`` and one-step prediction ``y_pred`` of the samples ``i >= start``.

    The simulation runs from rest at sample 0; samples before ``start`` (and
    before ``n_start`` for the prediction) are ``nan``.

    ``y_pred_i = f(v^_i)`` with ``v^_i = -sum_m a_m g(y_{i-m}) + B(q) u_i = g(y_i) - e_i``
    (the equation error, (16) in the ``v`` domain); ``g`` is inverted as the module
    notes say.

    Raises
    ------
    ModelError
        ``A`` unstable, or ``g`` not monotone on the data interval.
    """
    u, y = as_series(u, y)
    tries = [model]
    lo, hi = float(np.min(y)), float(np.max(y))
    if model.y_range is None and lo < hi:
        pad = 0.1 * (hi - lo)
        tries += [WienerModel(a=model.a, b=model.b, gamma=model.gamma, y_range=iv, delay=model.delay)
                  for iv in ((lo - pad, hi + pad), (lo, hi)) if model.is_monotone(*iv)]
    err: ModelError = NotMonotoneError(f"g is not monotone on the data interval [{lo:.6g}, {hi:.6g}]")
    start = max(int(start), 0)
    v_sim = model.linear_output(u)[start:]  # raises for an unstable A
    n0 = max(model.n_start, start)
    v_pred = model.g(y[n0:]) - equation_error(model, u, y, start=n0)
    for m in tries:
        try:
            clip = m.y_range is not None
            y_sim = np.full(y.size, np.nan)
            y_sim[start:] = m.f(v_sim, clip=clip, iterations=_HALVINGS)
            y_pred = np.full(y.size, np.nan)
            y_pred[n0:] = m.f(v_pred, clip=clip, iterations=_HALVINGS)
            return y_sim, y_pred
        except (NotMonotoneError, OutOfRangeError) as exc:
            err = exc
    raise err


def _corr(x: np.ndarray, z: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """``sum_i x_i z_{i-k} / sqrt(sum x^2 sum z^2)`` (centred, biased estimate) for each lag ``k``."""
    x = x - x.mean()
    z = z - z.mean()
    den = math.sqrt(float(x @ x) * float(z @ z))
    n = x.size
    out = np.zeros(lags.size)
    if not den > 0:
        return out
    for j, k in enumerate(lags.tolist()):
        if k >= 0:
            out[j] = float(x[k:] @ z[: n - k]) / den
        else:
            out[j] = float(x[: n + k] @ z[-k:]) / den
    return out


def validate(model: WienerModel, u: Any, y: Any, *, lags: int = LAGS) -> Validation:
    """Validate ``model`` on ``(u, y)`` (module notes).

    Raises
    ------
    DataError
        ``u``/``y`` not finite or of different lengths, or fewer than
        ``n_start + 2 lags + 2`` samples.
    """
    u, y = as_series(u, y)
    lags = int(lags)
    if lags < 1:
        raise DataError(f"lags must be >= 1, got {lags}")
    n0 = model.n_start
    if y.size < n0 + 2 * lags + 2:
        raise DataError(f"validation needs at least {n0 + 2 * lags + 2} samples for this model, got {y.size}")
    e = equation_error(model, u, y, start=n0)
    if not np.all(np.isfinite(e)):
        raise DataError("the residuals overflow: the data are far outside the model's range")
    n = e.size
    band = _Z99 / math.sqrt(n)
    auto = _corr(e, e, np.arange(1, lags + 1))
    cross_lags = np.arange(-lags, lags + 1)
    cross = _corr(e, u[n0:], cross_lags)
    ru = _corr(u[n0:], u[n0:], np.arange(0, 2 * lags + 1))
    if ru[0] == 0.0:  # a constant input: nothing to correlate with
        q_cross = 0.0
    else:
        R = ru[np.abs(np.subtract.outer(np.arange(2 * lags + 1), np.arange(2 * lags + 1)))]
        q_cross = float(n * cross @ np.linalg.lstsq(R, cross, rcond=None)[0])
    q_auto = float(n * auto @ auto)

    y_sim = y_pred = None
    fit = fit1 = None
    reason = None
    try:
        y_sim, y_pred = responses(model, u, y)
        fit = fit_percent(y, y_sim)
        fit1 = fit_percent(y[n0:], y_pred[n0:])
    except ModelError as exc:
        reason = str(exc)
        y_sim = y_pred = None
    return Validation(
        model=model, n=int(y.size), fit=fit, fit_1step=fit1, simulation_error=reason,
        sigma2=float(np.mean(e * e)), band=band, autocorr=auto, q_auto=q_auto,
        white=bool(q_auto <= chi2_99(lags)), cross_lags=cross_lags, crosscorr=cross, q_cross=q_cross,
        independent=bool(q_cross <= chi2_99(cross_lags.size)), y=y, y_sim=y_sim, y_pred=y_pred, residuals=e,
    )
