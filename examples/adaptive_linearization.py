"""Adaptive linearisation of a Wiener plant with the online inverse nonlinearity ``g``.

A control loop at a fixed rate on the simulated paper plant (49)-(51): the linear
block ``B0/A0`` followed by ``y = f0(v)``, with the disturbance entering before the
nonlinearity, ``A0(q) v_i = B0(q) u_i + eps_i``, ``y_i = f0(v_i)`` (25)/(52).

The plant is strongly nonlinear on the output range 0.2 .. 1.8: its local gain
``dy/dv = 1 / g0'(y) = 1 / (y - 1)^4`` goes from 2.4 at the ends of the range to
infinity at ``y = 1``.  A PI controller tuned once for the linear block ``B0/A0``
therefore works everywhere **if** it acts in the ``v`` domain: with the online
estimate ``g_hat`` of ``g0 = f0^{-1}`` (an :class:`~online_wiener.OnlineIdentifier`
fed with the loop's own ``u, y`` samples),

    v_ref = g_hat(y_ref),   v_meas = g_hat(y),   u = PI(v_ref - v_meas) + dither.

The dither (a small random binary signal, +-0.001, added to the control input)
keeps the identifier excited while the loop holds a setpoint.  Only ``g_hat``
itself is needed, never its inverse.  The noise (``sigma = 2e-4`` before the
nonlinearity) is small in absolute terms because the whole setpoint range maps to
``v`` in [-0.066, 0.066]: relative to that range it is about a third of the
paper's ``sigma = 0.01`` relative to its open-loop experiment (``v`` within about
+-1).  Near ``y = 1`` any noise
is amplified without bound (``f0`` has infinite slope there), so the errors at the
setpoints 0.8 .. 1.2 are mostly noise for both loops.

The comparison loop runs the *same* PI (same gains) on ``y`` without
linearisation; its error is brought to ``v`` units by one constant, the secant
slope of the true ``g0`` over the setpoint range, ``(g0(1.8) - g0(0.2)) / 1.6``
(a natural single-gain conversion, and one that uses the true plant).
Until the identifier is ready the adaptive loop uses the same secant, so the two
loops are identical during the start.  Both plants see the same noise and dither.

Identification in closed loop
    The inputs of a feedback loop are mostly a function of past outputs, so the
    linear part ``a, b`` is poorly determined from them.  Stage I IV builds its
    instruments from the linear part of the LS estimate (34); with a poor ``a`` they
    are weak, and the IV / Stage II ``g`` is unreliable in this loop.  Measured with
    the paper's two-stage options (``refine=None``), seeds 0, 1, 2: ``g_hat`` was
    never usable (seed 0), the linearised loop did 2.0 times *worse* than the plain
    PI (seed 1), 0.40 of its IAE (seed 2).  The identifier's defaults (``--iv``) now add
    the exact-likelihood refinement, a prediction-error estimate that needs no
    instruments: full runs of seeds 0, 1, 2 reach IAE ratios 0.34, 0.36, 0.35 with
    ``max |g_hat - g0|`` 0.0005, 0.0002, 0.0009 (recursive LS: 0.0018, 0.0036, 0.0025), but in
    short runs (600 warm-up samples) its iterations may not converge on this loop's data
    (the maximiser sits where ``g'`` nearly vanishes near ``y = 1``) and the output stays at
    the unusable IV stage.  The LS ``g`` (read from the ``m = 0``
    entries (20), (38)) is only slightly biased at this noise level (maximum error
    on the range 0.002 .. 0.005, seeds 0-5), so the example runs the identifier as
    recursive LS (``iv_start`` beyond the run): IAE ratio 0.34 .. 0.37 (seeds 0-5).

Run it::

    .venv/bin/python examples/adaptive_linearization.py                 # as fast as possible
    .venv/bin/python examples/adaptive_linearization.py --rate 100      # paced at 100 Hz

The simulated plant inverts ``g0`` by bisection to the last bit (:meth:`WienerModel.f`,
about 0.2 ms per sample for its two lanes), which leaves room for ``--rate 1000``; the loop
counts the samples it could not deliver on time (``overruns``).
    .venv/bin/python examples/adaptive_linearization.py --plot loop.png

Examples
--------
>>> res = run(warmup=0, samples_per_setpoint=20, setpoints=(1.2,), adapt=False)
>>> res.samples, len(res.iae_per_setpoint)
(20, 1)
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from online_wiener import OnlineIdentifier, WienerModel
from online_wiener.systems import paper_system

#: Setpoints of the evaluation sequence, covering the output range 0.2 .. 1.8.
DEFAULT_SETPOINTS: tuple[float, ...] = (0.3, 1.7, 1.0, 0.5, 1.4, 0.2, 1.8, 0.8, 1.2, 0.6)
#: Output range the setpoints live in (for the secant and the monotonicity check).
Y_RANGE = (0.2, 1.8)
#: PI gains tuned once for the linear block B0/A0 (v domain): gain margin 3.3, a closed-loop
#: step overshoots by 3 % and is within 5 % after 3 samples.
KP, KI = 1.2, 0.5
#: Control input limits (the paper's input range).
U_MIN, U_MAX = -1.0, 1.0


class WienerPlant:
    """The simulated Wiener plant, one sample at a time, on several lanes at once.

    ``v_i = -sum a_m v_{i-m} + sum b_m u_{i-m} + eps_i`` (the linear block with the
    disturbance (25)) and ``y_i = f0(v_i)`` computed by :meth:`WienerModel.f`.  Each
    lane is an independent copy of the plant with its own input; all lanes get the same
    noise ``eps_i`` (common random numbers, so that loops compare fairly).

    Parameters
    ----------
    model : WienerModel
        The plant (``a``, ``b`` and ``f = g^{-1}``).
    sigma : float
        Standard deviation of ``eps``.
    seed : int
        Seed of the noise.
    lanes : int
        Number of plant copies.

    Examples
    --------
    >>> p = WienerPlant(paper_system(), sigma=0.0, seed=0, lanes=2)
    >>> p.step([0.0, 0.0]).round(3).tolist()    # at rest: v = 0, y = f0(0) = 1
    [1.001, 1.001]
    """

    def __init__(self, model: WienerModel, sigma: float, seed: int, lanes: int = 1) -> None:
        self.model = model
        self.sigma = float(sigma)
        self._rng = np.random.default_rng(seed)
        self._a = model.a.copy()
        self._b = model.b.copy()
        self._v = np.zeros((model.na, lanes))  # v_{i-1}, v_{i-2}, ...
        self._u = np.zeros((model.nb, lanes))  # u_{i-1}, u_{i-2}, ...

    def step(self, u: Sequence[float] | np.ndarray) -> np.ndarray:
        """Apply ``u_i`` (one value per lane) and return ``y_i`` of every lane.

        ``y_i`` depends on ``u_{i-1}, u_{i-2}, ...`` (no feed-through, (4)); ``u_i``
        acts from the next sample on.
        """
        eps = self._rng.standard_normal() * self.sigma
        v = eps - self._a @ self._v + self._b @ self._u
        self._v = np.vstack([v[None, :], self._v[:-1]])
        self._u = np.vstack([np.asarray(u, dtype=float)[None, :], self._u[:-1]])
        return np.asarray(self.model.f(v), dtype=float)


@dataclass
class PI:
    """PI controller ``u = kp e + ki sum e`` with output limits and conditional
    integration (the integrator holds while the output is saturated)."""

    kp: float
    ki: float
    lo: float = U_MIN
    hi: float = U_MAX
    integral: float = 0.0

    def __call__(self, e: float) -> float:
        integral = self.integral + self.ki * e
        u = self.kp * e + integral
        if u > self.hi:
            return self.hi
        if u < self.lo:
            return self.lo
        self.integral = integral
        return u


@dataclass
class Result:
    """Outcome of :func:`run`: tracking errors and the identifier's final state."""

    iae_linearised: float
    iae_baseline: float
    iae_per_setpoint: list[tuple[float, float, float]]
    samples: int
    switched_at: int | None
    refreshes: int
    gamma: list[float]
    g_error: float
    stage: str
    overruns: int
    elapsed: float
    y: np.ndarray = field(repr=False)
    #: wall time (ns) of the identifier's work at each sample: ``update`` and, on a refresh, the read of its estimate
    call_ns: np.ndarray = field(repr=False)
    y_ref: np.ndarray = field(repr=False)

    @property
    def ratio(self) -> float:
        """IAE of the linearised loop over the IAE of the plain PI."""
        return self.iae_linearised / self.iae_baseline if self.iae_baseline > 0 else math.inf


#: Grid on which a candidate ``g_hat`` is checked.
_GRID = np.linspace(Y_RANGE[0], Y_RANGE[1], 161)
#: Largest negative slope of ``g_hat`` accepted, relative to its mean slope on the range.
MONOTONE_TOL = 0.2


def _usable(gamma: np.ndarray) -> bool:
    """Whether ``g_hat`` can linearise the loop: increasing over :data:`Y_RANGE` up to a
    small tolerance (``g_hat' >= -MONOTONE_TOL`` times its mean slope on the range).

    The true ``g0' = (y - 1)^4`` vanishes at ``y = 1``, so estimates dip slightly below
    zero there; a clearly non-monotone ``g_hat`` (an early estimate from a few setpoints)
    would reverse the loop's sign and is not used.
    """
    P = np.polynomial.polynomial
    lo, hi = Y_RANGE
    mean_slope = float(P.polyval(hi, gamma) - P.polyval(lo, gamma)) / (hi - lo)
    if not mean_slope > 0:
        return False
    return float(np.min(P.polyval(_GRID, P.polyder(gamma)))) >= -MONOTONE_TOL * mean_slope


def _secant(model: WienerModel) -> tuple[float, float]:
    lo, hi = Y_RANGE
    c1 = float(model.g(hi) - model.g(lo)) / (hi - lo)
    return float(model.g(lo)) - c1 * lo, c1


def run(
    *,
    setpoints: Sequence[float] = DEFAULT_SETPOINTS,
    samples_per_setpoint: int = 300,
    warmup: int = 2000,
    sigma: float = 0.0002,
    dither: float = 0.001,
    kp: float = KP,
    ki: float = KI,
    seed: int = 0,
    rate: float | None = None,
    refresh: int = 50,
    min_samples: int = 200,
    iv: bool = False,
    adapt: bool = True,
    plant: WienerModel | None = None,
    log: Any = None,
) -> Result:
    """Run both loops: a warm-up on random setpoints, then the evaluation sequence.

    Parameters
    ----------
    setpoints : sequence of float
        Evaluation setpoints, each held for ``samples_per_setpoint`` samples.
    warmup : int
        Samples before the evaluation, on random setpoints in :data:`Y_RANGE` held for
        100 samples each (both loops; the identifier learns ``g`` meanwhile).
    sigma, dither : float
        Noise standard deviation (before the nonlinearity) and dither amplitude
        (a random +-dither added to the control input of both loops).
    kp, ki : float
        PI gains (the same for both loops).
    rate : float, optional
        Pace the loop at this many samples per second (``None``: as fast as possible).
    refresh : int
        Samples between refreshes of ``g_hat`` from the identifier's estimate.  An
        estimate is taken once it includes ``min_samples`` samples and ``g_hat``
        increases over :data:`Y_RANGE` (see :func:`_usable`); otherwise the previous
        map stays.
    min_samples : int
        Samples the identifier must have seen before its ``g_hat`` is used.
    iv : bool
        Use the identifier's default two-stage options instead of recursive LS.
    adapt : bool
        ``False`` keeps the secant in both loops (a check of the set-up).
    plant : WienerModel, optional
        The plant (default the paper system).
    log : file, optional
        Progress lines go here.
    """
    truth = plant if plant is not None else paper_system()
    lo, hi = Y_RANGE
    ramp = np.random.default_rng(seed + 1)
    warm_sp = ramp.uniform(lo, hi, warmup // 100 + 1)
    y_ref = np.concatenate([np.repeat(warm_sp, 100)[:warmup], np.repeat(np.asarray(setpoints, float), samples_per_setpoint)])
    n = y_ref.size
    dith = dither * np.where(ramp.random(n) < 0.5, -1.0, 1.0)
    sim = WienerPlant(truth, sigma, seed, lanes=2)
    c0, c1 = _secant(truth)
    ident = OnlineIdentifier(truth.na, truth.nb, truth.r, **({} if iv else {"iv_start": 10**9}))
    ctrl = [PI(kp, ki), PI(kp, ki)]
    g_hat: np.ndarray | None = None  # coefficients of the map in use (lane 0)
    switched_at, refreshes, overruns = None, 0, 0
    y_log = np.empty((n, 2))
    call_ns = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    u = np.zeros(2)
    period = 1.0 / rate if rate else 0.0
    # the set-up is done: what the process holds (numba's modules among it, ~170,000 objects)
    # stays out of the collector's full passes while the loop runs (one would stop it 25-100 ms)
    gc.collect()
    gc.freeze()
    start = time.perf_counter()
    try:
        for i in range(n):
            if period:
                wait = start + i * period - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                elif wait < -period:
                    overruns += 1
            y = sim.step(u)
            y_log[i] = y
            r = float(y_ref[i])
            # lane 0: linearised with g_hat once available; lane 1: plain PI on y (secant units)
            if g_hat is None:
                e0 = c1 * (r - float(y[0]))
            else:
                e0 = float(np.polynomial.polynomial.polyval(r, g_hat) - np.polynomial.polynomial.polyval(y[0], g_hat))
            e1 = c1 * (r - float(y[1]))
            u = np.array([ctrl[0](e0) + dith[i], ctrl[1](e1) + dith[i]])
            t0 = clock()
            est = ident.update(float(u[0]), float(y[0]))
            gamma = est.model.gamma if adapt and (i + 1) % refresh == 0 else None
            call_ns[i] = clock() - t0
            if gamma is not None:
                if est.stage != "warming" and est.n >= min_samples and _usable(gamma):
                    g_hat = gamma.copy()
                    refreshes += 1
                    if switched_at is None:
                        switched_at = i + 1
                        if log is not None:
                            print(f"sample {i + 1}: g_hat ready ({est.stage}), linearising", file=log)
    finally:
        gc.unfreeze()
    elapsed = time.perf_counter() - start
    ev = slice(warmup, n)
    err = np.abs(y_log[ev] - y_ref[ev, None])
    per = []
    for k, sp in enumerate(setpoints):
        s = slice(k * samples_per_setpoint, (k + 1) * samples_per_setpoint)
        per.append((float(sp), float(err[s, 0].sum()), float(err[s, 1].sum())))
    final = ident.estimate()
    yy = np.linspace(lo, hi, 161)
    g_use = g_hat if g_hat is not None else np.array([c0, c1])
    g_err = float(np.max(np.abs(np.polynomial.polynomial.polyval(yy, g_use) - truth.g(yy))))
    return Result(
        iae_linearised=float(err[:, 0].sum()),
        iae_baseline=float(err[:, 1].sum()),
        iae_per_setpoint=per,
        samples=int(n),
        switched_at=switched_at,
        refreshes=refreshes,
        gamma=[float(v) for v in g_use] if g_hat is not None else [],
        g_error=g_err,
        stage=final.stage,
        overruns=overruns,
        elapsed=elapsed,
        y=y_log,
        y_ref=y_ref,
        call_ns=call_ns,
    )


def _plot(res: Result, path: str, warmup: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(res.samples)
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(t, res.y_ref, "k--", lw=1, label="y_ref")
    ax[0].plot(t, res.y[:, 1], lw=0.8, label="PI on y")
    ax[0].plot(t, res.y[:, 0], lw=0.8, label="PI on g_hat(y)")
    ax[0].axvline(warmup, color="grey", lw=0.5)
    ax[0].set_ylabel("y")
    ax[0].legend(loc="upper right")
    ax[1].plot(t, np.abs(res.y[:, 1] - res.y_ref), lw=0.6, label="|error| PI on y")
    ax[1].plot(t, np.abs(res.y[:, 0] - res.y_ref), lw=0.6, label="|error| linearised")
    ax[1].set_xlabel("sample")
    ax[1].legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: run the loops, print the tracking errors per setpoint."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rate", type=float, default=None, help="loop rate in Hz (default: as fast as possible)")
    p.add_argument("--samples-per-setpoint", type=int, default=300, help="samples each setpoint is held (default 300)")
    p.add_argument("--warmup", type=int, default=2000, help="warm-up samples on random setpoints (default 2000)")
    p.add_argument("--sigma", type=float, default=0.0002, help="noise std before the nonlinearity (default 0.0002)")
    p.add_argument("--dither", type=float, default=0.001, help="dither amplitude on u (default 0.001)")
    p.add_argument("--kp", type=float, default=KP, help=f"PI proportional gain (default {KP})")
    p.add_argument("--ki", type=float, default=KI, help=f"PI integral gain (default {KI})")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--iv", action="store_true", help="identifier with the default two-stage IV options")
    p.add_argument("--plot", default=None, metavar="PNG", help="write a plot of both loops")
    ns = p.parse_args(argv)
    for name in ("samples_per_setpoint", "warmup"):
        if getattr(ns, name) < (1 if name == "samples_per_setpoint" else 0):
            p.error(f"--{name.replace('_', '-')} is too small")
    if ns.rate is not None and not (ns.rate > 0 and math.isfinite(ns.rate)):
        p.error("--rate must be a positive number")
    res = run(samples_per_setpoint=ns.samples_per_setpoint, warmup=ns.warmup, sigma=ns.sigma, dither=ns.dither,
              kp=ns.kp, ki=ns.ki, seed=ns.seed, rate=ns.rate, iv=ns.iv, log=sys.stdout)
    print(f"{res.samples} samples in {res.elapsed:.2f} s"
          + (f" at {ns.rate:g} Hz ({res.overruns} overruns)" if ns.rate else " (as fast as possible)"))
    print(f"identifier: stage {res.stage}, g_hat in use since sample {res.switched_at}, "
          f"refreshed {res.refreshes} times, max |g_hat - g0| on {Y_RANGE} = {res.g_error:.4f}")
    print(f"{'setpoint':>8} {'IAE linearised':>15} {'IAE PI on y':>12}")
    for sp, e0, e1 in res.iae_per_setpoint:
        print(f"{sp:8.2f} {e0:15.3f} {e1:12.3f}")
    print(f"{'total':>8} {res.iae_linearised:15.3f} {res.iae_baseline:12.3f}   ratio {res.ratio:.3f}")
    if ns.plot:
        _plot(res, ns.plot, ns.warmup)
        print(f"wrote {ns.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
