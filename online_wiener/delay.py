"""Input delay ``nk`` of the linear block, reduced to the paper's ``nk = 1`` by a shift of the data.

With the MATLAB convention ``B(q^-1) = b_1 q^-nk + ... + b_nb q^-(nk+nb-1)`` the
model (1) with (25) reads, in the form of the series-parallel model (17),

.. math::

    A(q^{-1})\\, g(y_i) = \\sum_{m=1}^{n_b} b_m u_{i-n_k-m+1} + \\epsilon_i .

The paper's model is ``nk = 1``: ``sum_m b_m u_{i-m}``.  With the shifted input

.. math::

    u'_j = u_{j-d}, \\qquad d = n_k - 1,

``u'_{i-m} = u_{i-m-nk+1}``, so the model with delay ``nk`` on ``(u, y)`` *is* the
paper's model on the pairs ``(u'_j, y_j)``, with the same ``a``, ``b`` and
``gamma`` (Stage I (18)-(23), the instruments (34)-(35), Stage II (39)-(48) and
the exact likelihood all apply unchanged).  :func:`shift` keeps only the pairs
where both members are measured:

* ``d >= 0`` (``nk >= 1``): ``u' = u[0 : N-d]``, ``y' = y[d : N]``, i.e. sample
  ``j`` of the shifted data is ``(u_j, y_{j+d})``; the last ``d`` inputs (which
  affect no measured output) and the first ``d`` outputs (whose inputs precede
  the record) are dropped.
* ``d = -1`` (``nk = 0``): ``u' = u[1 : N]``, ``y' = y[0 : N-1]``, sample ``j``
  is ``(u_{j+1}, y_j)``: ``y'_j`` is explained by ``u'_{j-1} = u_j``, its own
  time's input; the last output and the first input are dropped.

An estimator for ``nk = 1`` run on the shifted data therefore estimates the
model with delay ``nk``; its conditional likelihood runs over the outputs
``y_i``, ``i >= max(na, nb) + max(d, 0)`` (``i <= N - 2`` for ``nk = 0``): at most
two samples fewer than the direct form, whose first complete sample is
``max(na, nb + nk - 1)``.  :func:`online_wiener.batch.equation_error` computes
``e_i`` directly (without the shift) for every sample with a complete past.

For a live stream ``nk = 0`` means the pair ``(u_i, y_i)`` must be complete
before the update at ``i`` (the output depends on the input of the same sample).

Examples
--------
>>> import numpy as np
>>> u, y = np.arange(6.0), 10 + np.arange(6.0)
>>> [list(map(int, v)) for v in shift(u, y, 3)]
[[0, 1, 2, 3], [12, 13, 14, 15]]
>>> [list(map(int, v)) for v in shift(u, y, 0)]
[[1, 2, 3, 4, 5], [10, 11, 12, 13, 14]]
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from typing import Any, Callable, TypeVar

import numpy as np

from .errors import DataError
from .model import WienerModel, check_delay

__all__ = ["shift", "accepts_delay", "DEFAULT_DELAY"]

#: The paper's delay (4): ``B(q^-1) = b_1 q^-1 + ...``.
DEFAULT_DELAY = 1

F = TypeVar("F", bound=Callable[..., Any])


def shift(u: Any, y: Any, delay: int) -> tuple[np.ndarray, np.ndarray]:
    """The pairs ``(u'_j, y'_j) = (u_{j-d}, y_j)`` with ``d = delay - 1`` (module notes).

    ``delay = 1`` returns the data unchanged (as float arrays).

    Raises
    ------
    DataError
        ``u`` and ``y`` differ in length, or ``delay`` is not an integer >= 0.
    """
    nk = check_delay(delay, DataError)
    u = np.asarray(u, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if u.size != y.size:
        raise DataError(f"u and y differ in length ({u.size} vs {y.size})")
    d = nk - 1
    n = u.size
    if d >= 0:
        return u[: max(n - d, 0)], y[min(d, n):]
    return u[1:], y[: max(n - 1, 0)]


def accepts_delay(estimator: F) -> F:
    """Give a batch estimator ``fn(u, y, na, nb, r, **options)`` of the paper's model a ``delay=`` option.

    ``fn(u, y, na, nb, r, delay=nk, **options)`` runs ``fn`` on :func:`shift`-ed
    data and returns its result with the model's delay set to ``nk`` (all other
    fields are those of the ``nk = 1`` problem on the shifted data, which has the
    same parameters).  A ``start`` model (of :func:`online_wiener.likelihood.ml`)
    must have the delay asked for.  ``delay = 1`` calls ``fn`` unchanged.
    """

    @functools.wraps(estimator)
    def wrapper(u: Any, y: Any, na: int, nb: int, r: int, *args: Any, delay: int = DEFAULT_DELAY,
                **options: Any) -> Any:
        nk = check_delay(delay, DataError)
        start = options.get("start")
        if isinstance(start, WienerModel):
            if start.delay != nk:
                raise DataError(f"start model has delay {start.delay}, expected {nk}")
            options["start"] = start.with_delay(DEFAULT_DELAY)
        if nk == DEFAULT_DELAY:
            return estimator(u, y, na, nb, r, *args, **options)
        us, ys = shift(u, y, nk)
        res = estimator(us, ys, na, nb, r, *args, **options)
        return dataclasses.replace(res, model=res.model.with_delay(nk))

    sig = inspect.signature(estimator)
    params = list(sig.parameters.values())
    tail = [p for p in params if p.kind is inspect.Parameter.VAR_KEYWORD]
    head = [p for p in params if p.kind is not inspect.Parameter.VAR_KEYWORD]
    extra = inspect.Parameter("delay", inspect.Parameter.KEYWORD_ONLY, default=DEFAULT_DELAY, annotation=int)
    wrapper.__signature__ = sig.replace(parameters=head + [extra] + tail)  # type: ignore[attr-defined]
    return wrapper  # type: ignore[return-value]
