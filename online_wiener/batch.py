"""Batch estimators: LS (24), IV (34)-(36), OVIV (37)-(38), two-stage IV (39)-(48) and exact ML.

The public face of the batch methods.  The instrumental-variables family lives in
:mod:`online_wiener.instrumental`, the exact maximum likelihood estimator in
:mod:`online_wiener.likelihood` (which starts from the former); this module names them
all and dispatches by name (:func:`identify`), so the modules depend on each other in one
direction only: ``instrumental <- likelihood <- batch``.

All estimators are generic in ``na``, ``nb`` and ``r`` and return a
:class:`BatchResult`: the :class:`~online_wiener.model.WienerModel` plus the
diagnostics a user needs to trust it.

Examples
--------
>>> from online_wiener.systems import paper_system, generate
>>> d = generate(paper_system(), 5000, 0.0, seed=0)
>>> res = identify(d.u, d.y, 2, 2, 5, method="2siv")
>>> bool(abs(res.model.gamma - paper_system().gamma).max() < 1e-8)
True
"""

from __future__ import annotations

from typing import Any, Callable

from .errors import DataError
from .instrumental import (
    DEFAULT_STAGE2_INSTRUMENTS,
    BatchResult,
    as_series,
    equation_error,
    iv,
    ls,
    min_samples,
    oviv,
    stage2,
    two_stage_iv,
)
from .instrumental import __all__ as _instrumental_names
from .likelihood import ml
from .linalg import MAX_CONDITION

__all__ = [*_instrumental_names, "ml", "stage2", "identify", "as_series", "METHODS", "MAX_CONDITION",
           "DEFAULT_STAGE2_INSTRUMENTS", "equation_error", "min_samples"]

METHODS: dict[str, Callable[..., BatchResult]] = {
    "ls": ls,
    "iv": iv,
    "oviv": oviv,
    "2siv": two_stage_iv,
    "ml": ml,
}


def identify(u: Any, y: Any, na: int, nb: int, r: int, method: str = "2siv", **options: Any) -> BatchResult:
    """Run the batch estimator ``method`` (one of :data:`METHODS`) on ``(u, y)``."""
    try:
        fn = METHODS[method]
    except KeyError:
        raise DataError(f"unknown method {method!r}; choose from {', '.join(METHODS)}") from None
    return fn(u, y, na, nb, r, **options)
