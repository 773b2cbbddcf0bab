"""Reference systems and data generation (paper, Section 5, eqs. (49)-(52))."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ModelError
from .model import WienerModel, check_delay

__all__ = ["paper_system", "selection_systems", "Dataset", "generate", "generate_with_change", "orders_data", "SYSTEMS"]


def paper_system() -> WienerModel:
    """The paper's example: (49) with ``f0(v) = (5 v)^(1/5) + 1`` (50), i.e. the inverse (51).

    ``B0/A0 = (0.3631 q^-1 - 0.3160 q^-2) / (1 - 1.6253 q^-1 + 0.6592 q^-2)`` and
    ``g0(y) = -0.2 + y - 2 y^2 + 2 y^3 - y^4 + 0.2 y^5 = 0.2 (y - 1)^5``, strictly
    increasing on the whole real line.  (Table 1's ``b_2 = 0.3168`` is a
    misprint of (49): ``docs/paper-notes.md``, "Table 1".)

    Examples
    --------
    >>> paper_system().orders
    (2, 2, 5)
    """
    return WienerModel(
        a=[-1.6253, 0.6592],
        b=[0.3631, -0.3160],
        gamma=[-0.2, 1.0, -2.0, 2.0, -1.0, 0.2],
    )


SYSTEMS = {"paper": paper_system}


def selection_systems() -> dict[str, WienerModel]:
    """Four systems with different orders and delays, for the order and delay selection checks.

    All stable, with ``g`` strictly increasing on the outputs that :func:`generate`
    produces (uniform input on [-1, 1]); an even ``r`` has a ``y_range`` on which
    ``g`` is monotone.  None of them is the paper's.

    ==== ==== ==== === ==== ==================================================
    name  na   nb   r   nk
    ==== ==== ==== === ==== ==================================================
    S1    1    2    3   0   direct feed-through, ``g = y + 0.2 y^3``
    S2    2    1    2   3   complex poles (radius 0.71), quadratic ``g``
    S3    2    3    4   5   the longest delay, quartic ``g``
    S4    3    2    3   2   a slow pole (0.82), offset ``gamma_0 = -0.1``
    ==== ==== ==== === ==== ==================================================

    Examples
    --------
    >>> sorted((k, m.orders, m.delay) for k, m in selection_systems().items())[0]
    ('S1', (1, 2, 3), 0)
    """
    return {
        "S1": WienerModel(a=[-0.6], b=[1.0, 0.4], gamma=[0.0, 1.0, 0.0, 0.2], delay=0),
        "S2": WienerModel(a=[-1.2, 0.5], b=[0.6], gamma=[0.05, 1.0, 0.08], y_range=(-6.0, 8.0), delay=3),
        "S3": WienerModel(a=[-0.5, 0.2], b=[0.8, -0.4, 0.3], gamma=[0.0, 1.0, 0.1, 0.15, 0.1],
                          y_range=(-1.5, 3.0), delay=5),
        "S4": WienerModel(a=[-1.5, 0.8, -0.2], b=[0.4, 0.3], gamma=[-0.1, 1.0, 0.0, 0.1], delay=2),
    }


@dataclass(frozen=True)
class Dataset:
    """A simulated experiment: input ``u``, output ``y``, linear output ``v``, noise ``eps``."""

    u: np.ndarray
    y: np.ndarray
    v: np.ndarray
    eps: np.ndarray
    sigma: float
    model: WienerModel


def generate(
    model: WienerModel,
    n_samples: int,
    sigma: float,
    seed: int | np.random.Generator | None = None,
    *,
    delay: int | None = None,
) -> Dataset:
    """Simulate ``model`` with uniform input on [-1, 1] and noise of std ``sigma``.

    The disturbance follows (25)/(52): white Gaussian ``eps_i`` with standard
    deviation ``sigma`` enters *before* the nonlinearity, filtered by ``1/A0``, so
    ``A0(q) g0(y_i) = B0(q) u_i + eps_i``.  ``sigma`` is the standard deviation
    (the paper's "N(0,0025)" is ambiguous: ``docs/paper-notes.md``, "The noise").  The input is drawn first,
    then the noise, from one seeded :class:`numpy.random.Generator`.

    ``delay`` (an integer >= 0) simulates ``model.with_delay(delay)`` instead of
    ``model`` (whose own delay is used when it is omitted): ``A0(q) g0(y_i) =
    sum_m b_m u_{i-nk-m+1} + eps_i`` from rest; the returned ``model`` has that delay.

    Examples
    --------
    >>> d = generate(paper_system(), 1000, 0.025, seed=1)
    >>> d.u.shape, bool(abs(d.u).max() <= 1)
    ((1000,), True)
    >>> generate(paper_system(), 100, 0.0, seed=1, delay=3).model.delay
    3
    """
    if delay is not None:
        model = model.with_delay(check_delay(delay, ModelError))
    u, eps = _draw(n_samples, sigma, seed)
    v = model.linear_output(u, eps)
    y = model.f(v)
    return Dataset(u=u, y=np.asarray(y), v=v, eps=eps, sigma=float(sigma), model=model)


def _draw(n_samples: int, sigma: float, seed: int | np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """The input (uniform on [-1, 1]) and then the noise (std ``sigma``) of :func:`generate`."""
    if n_samples < 1:
        raise ModelError("n_samples must be >= 1")
    if not (sigma >= 0 and np.isfinite(sigma)):
        raise ModelError("sigma must be a finite number >= 0")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, n_samples)
    return u, rng.standard_normal(n_samples) * sigma


def generate_with_change(
    model: WienerModel,
    n_samples: int,
    sigma: float,
    seed: int | np.random.Generator | None,
    *,
    at: int,
    a_after: "np.ndarray | list[float] | tuple[float, ...]",
) -> Dataset:
    """As :func:`generate`, with ``A`` switched to ``a_after`` from sample ``at`` on.

    ``A_i(q) v_i = B0(q) u_i + eps_i`` (eq. (1) with (25), time-varying ``A``) runs
    through the change with its state, from rest; ``y_i = f0(v_i)`` (``B`` and
    ``g`` unchanged).  Input and noise are drawn as in :func:`generate`.  The
    returned ``model`` is the one after the change.

    Examples
    --------
    >>> d = generate_with_change(paper_system(), 200, 0.01, seed=1, at=100, a_after=[-1.5, 0.5339])
    >>> d.model.a.tolist(), d.y.shape
    ([-1.5, 0.5339], (200,))
    """
    after = WienerModel(a=np.asarray(a_after, dtype=float), b=model.b, gamma=model.gamma, delay=model.delay)
    if after.a.size != model.a.size:
        raise ModelError(f"a_after must have {model.a.size} entries, got {after.a.size}")
    u, eps = _draw(n_samples, sigma, seed)
    ul, el, b = u.tolist(), eps.tolist(), model.b.tolist()
    a0, a1 = model.a.tolist(), after.a.tolist()
    v = [0.0] * n_samples
    for i in range(n_samples):
        a = a0 if i < at else a1
        acc = el[i]
        for k, bk in enumerate(b, start=model.delay):
            if i - k >= 0:
                acc += bk * ul[i - k]
        for k, ak in enumerate(a, start=1):
            if i - k >= 0:
                acc -= ak * v[i - k]
        v[i] = acc
    va = np.asarray(v)
    return Dataset(u=u, y=np.asarray(after.f(va)), v=va, eps=eps, sigma=float(sigma), model=after)


def orders_data(na: int, nb: int, r: int, n_samples: int, seed: int = 0) -> Dataset:
    """Data of a plant of any orders ``(na, nb, r)`` that :func:`generate` can always simulate.

    ``B/A`` has unit gain and a positive impulse response (at most three poles, at 0.5; ``b_k``
    proportional to ``0.5^k``), so that ``|x| <= max |u| = 1`` without the noise; ``eps`` has std
    ``0.01 A(1)``, at most 0.01 through ``1/A``; ``g = y + 0.2 y^3`` for ``r >= 3``, ``y + 0.05 y^2``
    for ``r = 2`` (increasing over ``x > -5``), ``y`` for ``r = 1``.  What the service runs its
    identifier over before its first sample (:func:`online_wiener.service.identifier.warm_up`).

    Examples
    --------
    >>> d = orders_data(4, 3, 2, 500)
    >>> d.model.orders, bool(abs(d.v).max() < 1.1)
    ((4, 3, 2), True)
    """
    a = np.poly([0.5] * min(na, 3) + [0.0] * max(na - 3, 0))
    b = 0.5 ** np.arange(nb)
    gamma = [0.0, 1.0] + [0.0] * (r - 1)
    if r >= 2:
        gamma[3 if r >= 3 else 2] = 0.2 if r >= 3 else 0.05
    model = WienerModel(a=a[1:], b=b * (a.sum() / b.sum()), gamma=gamma)
    return generate(model, n_samples, 0.01 * a.sum(), seed=seed)
