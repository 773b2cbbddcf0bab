"""Comparing a replayed estimate with a recorded one: exact, or within the platform tolerance.

A recording replays **exactly** (every encoded estimate equal byte for byte) on the numeric
platform that wrote it (:mod:`online_wiener.numeric_platform`).  On another platform (another
BLAS kernel, numpy SIMD path, CPU) the same arithmetic rounds differently in the last bits, and
the estimator carries those differences along: ``benchmarks/platform_drift.py`` measures how far
(see ``docs/replay-tolerance.md``).  There the comparison is **tolerant**:

* integers and strings (``seq``, ``t``, ``n``, ``stage``, the counters) must be equal;
* a number ``x`` recorded and ``x'`` replayed must satisfy ``|x - x'| <= rtol * scale``, with
  the scale of :func:`field_scale`: the field's magnitude, and for a parameter
  (``a[i]``, ``b[i]``, ``gamma[i]``, ``theta[i]``) the larger of its magnitude and its standard
  error; for the prediction error ``error`` (one residual, near zero by chance) the larger of
  its magnitude and ``sqrt(sigma2) / 10``;
* a ``null`` (a non-finite value) must stay ``null``.

The default ``rtol`` (:data:`DEFAULT_RTOL`, 2e-5) is six times the largest platform difference
measured along the committed recordings (3.3e-6 of the scale, ``docs/replay-tolerance.md``), and
five times below a change of one part in 1e4 of a field, which must fail: such a change of ``x``
is ``1e-4 |x|``, above ``rtol * scale`` whenever ``|x|`` exceeds a fifth of its scale, i.e. for
every parameter whose magnitude is over a fifth of its standard error (98.6 % of the values in
the committed recordings).  Values below that are statistically indistinguishable from zero, and
there the platforms themselves differ by up to 3e-4 of the value.

Examples
--------
>>> rec = {"seq": 9, "n": 10, "a": [-1.5], "se_a": [0.1], "sigma2": 0.01, "error": 0.1}
>>> tolerant_difference(rec, dict(rec, a=[-1.5 * (1 + 1e-9)])) is None
True
>>> tolerant_difference(rec, dict(rec, a=[-1.5 * (1 + 1e-4)]))[0]
'a[0]'
>>> first_difference(rec, dict(rec, n=11))
('n', 10, 11)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

from .mcap_io import encode
from .numeric_platform import describe, differences, same_platform

__all__ = ["DEFAULT_RTOL", "MISSING", "Rule", "choose_rule", "field_scale", "first_difference", "tolerant_difference"]

DEFAULT_RTOL = 2e-5
MISSING: Any = object()  # a field one of the two messages lacks
_PARAMETERS = ("a", "b", "gamma", "theta")


def _pairs(recorded: Mapping[str, Any], replayed: Mapping[str, Any]):
    """``(name, recorded value, replayed value)`` in sorted key order, then array index."""
    for key in sorted(set(recorded) | set(replayed)):
        rv = recorded.get(key, MISSING)
        pv = replayed.get(key, MISSING)
        if isinstance(rv, list) and isinstance(pv, list):
            for i in range(max(len(rv), len(pv))):
                yield (f"{key}[{i}]", rv[i] if i < len(rv) else MISSING, pv[i] if i < len(pv) else MISSING)
        else:
            yield key, rv, pv


def _enc(v: Any) -> bytes:
    return encode({"v": v})


def first_difference(recorded: Mapping[str, Any], replayed: Mapping[str, Any]) -> tuple[str, Any, Any] | None:
    """The first field (sorted key order, then array index) whose encoding differs, or ``None``.

    Values are compared by their JSON encoding, so ``-0.0`` differs from
    ``0.0`` and ``1`` from ``1.0``, as in a byte comparison of the messages.

    Examples
    --------
    >>> first_difference({"a": [1.0, 2.0], "n": 3}, {"a": [1.0, 2.5], "n": 3})
    ('a[1]', 2.0, 2.5)
    >>> first_difference({"n": 3}, {"n": 3}) is None
    True
    """
    for name, a, b in _pairs(recorded, replayed):
        if a is MISSING or b is MISSING or _enc(a) != _enc(b):
            return name, a, b
    return None


def _element(msg: Mapping[str, Any], key: str, i: int) -> float:
    v = msg.get(key)
    if isinstance(v, list) and i < len(v) and isinstance(v[i], (int, float)) and not isinstance(v[i], bool):
        return abs(float(v[i]))
    return 0.0


def field_scale(name: str, recorded: Mapping[str, Any], replayed: Mapping[str, Any]) -> float:
    """The scale a numeric field's tolerance is relative to (see the module docstring).

    Never zero: a field whose magnitude and standard error are zero gets the smallest normal float,
    so only an exact match passes.

    Examples
    --------
    >>> field_scale("a[0]", {"a": [0.001], "se_a": [0.2]}, {"a": [0.001], "se_a": [0.2]})
    0.2
    >>> field_scale("sigma2", {"sigma2": 0.5}, {"sigma2": 0.25})
    0.5
    """
    key, _, idx = name.partition("[")
    if idx:
        i = int(idx[:-1])
        scale = max(_element(recorded, key, i), _element(replayed, key, i))
        if key in _PARAMETERS:
            scale = max(scale, _element(recorded, "se_" + key, i), _element(replayed, "se_" + key, i))
    else:
        scale = max(abs(_number(recorded.get(key))), abs(_number(replayed.get(key))))
        if key == "error":
            scale = max(scale, 0.1 * math.sqrt(abs(_number(recorded.get("sigma2")))))
    return scale if scale > 0 else 2.2250738585072014e-308


def _number(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else 0.0


def _is_float(v: Any) -> bool:
    return isinstance(v, float)


def tolerant_difference(recorded: Mapping[str, Any], replayed: Mapping[str, Any],
                        rtol: float = DEFAULT_RTOL) -> tuple[str, Any, Any] | None:
    """The first field outside the platform tolerance ``rtol * field_scale``, or ``None``.

    Integers, strings, ``null`` and the set of fields must match exactly; two floats match when
    ``|x - x'| <= rtol * field_scale(...)``.
    """
    for name, a, b in _pairs(recorded, replayed):
        if _is_float(a) and _is_float(b):
            if not abs(a - b) <= rtol * field_scale(name, recorded, replayed):
                return name, a, b
        elif a is MISSING or b is MISSING or type(a) is not type(b) or a != b:
            return name, a, b
    return None


@dataclass(frozen=True)
class Rule:
    """How a replay compares its estimates with the recorded ones.

    ``rtol`` is ``None`` for exact comparison; ``reason`` says in one line why this rule was chosen.
    """

    rtol: float | None
    reason: str

    @property
    def exact(self) -> bool:
        return self.rtol is None

    def difference(self, recorded: Mapping[str, Any], replayed: Mapping[str, Any]) -> tuple[str, Any, Any] | None:
        """The first differing field under this rule, or ``None``."""
        if self.rtol is None:
            return first_difference(recorded, replayed)
        return tolerant_difference(recorded, replayed, self.rtol)


def choose_rule(recorded_platform: Mapping[str, Any] | None, here: Mapping[str, Any], *,
                exact: bool = False, rtol: float | None = None) -> Rule:
    """Exact comparison on the recording's own platform (or when forced), else the tolerance.

    Examples
    --------
    >>> p = {"blas": "openblas 0.3 Haswell", "numpy": "2.1"}
    >>> choose_rule(p, p).exact
    False
    >>> from online_wiener.numeric_platform import numeric_platform
    >>> here = numeric_platform()
    >>> choose_rule(here, here).exact
    True
    >>> choose_rule(None, here).reason.startswith("the recording names no numeric platform")
    True
    >>> choose_rule(None, here, exact=True).exact
    True
    """
    if exact:
        return Rule(None, "exact comparison requested")
    if rtol is not None:
        return Rule(float(rtol), f"tolerance {rtol:g} requested")
    if same_platform(recorded_platform, here):
        return Rule(None, "the recording was made on this numeric platform")
    if recorded_platform is None:
        return Rule(DEFAULT_RTOL, "the recording names no numeric platform (an older or foreign writer)")
    diff = ", ".join(differences(recorded_platform, here))
    return Rule(DEFAULT_RTOL, f"the recording was made on another numeric platform ({describe(recorded_platform)};"
                              f" differs in {diff})")
