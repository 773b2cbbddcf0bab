"""The numeric platform: what decides the last bits of a floating-point result here.

The same code on the same samples gives bit-identical estimates only on the same numeric
platform: the BLAS/LAPACK library, its version and the kernel it picked for this CPU
(OpenBLAS chooses e.g. ``Haswell`` or ``SkylakeX`` at run time), numpy's version and the SIMD
paths its dispatcher enabled (AVX2, AVX-512, ...), the C library (``libm``), the Python version,
the CPU architecture and the kernel of the refinement's likelihood (``kernel``: ``numpy`` or
``numba <version>``, :mod:`online_wiener.kernels`).  :func:`numeric_platform` reads all of these; every recording the
project writes stores it in its metadata (key ``platform``), and ``replay --compare`` uses it to
decide between exact and tolerant comparison (:mod:`online_wiener.comparison`).

Examples
--------
>>> p = numeric_platform()
>>> sorted(p)
['blas', 'kernel', 'lapack', 'libc', 'machine', 'numpy', 'python', 'simd']
>>> same_platform(p, dict(p))
True
>>> same_platform(p, None)
False
"""

from __future__ import annotations

import functools
import platform
from typing import Any, Mapping

import numpy as np
import threadpoolctl

from . import kernels

try:  # numpy >= 2
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
except ImportError:  # pragma: no cover - numpy 1.26
    from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__  # type: ignore[no-redef]

__all__ = ["numeric_platform", "same_platform", "describe", "differences", "KEYS"]

KEYS = ("numpy", "blas", "lapack", "simd", "libc", "python", "machine", "kernel")


def _blas() -> str:
    """``<library> <version> <kernel>`` of the BLAS numpy calls, as threadpoolctl reads it at run time.

    Other BLAS libraries in the process (scipy's own OpenBLAS, loaded with filterpy) are not
    numpy's: the one whose version numpy was built against is taken, else the first.
    """
    blas = [i for i in threadpoolctl.threadpool_info() if i.get("user_api") == "blas"]
    if not blas:
        return "unknown"
    built = _build_dependency("blas").rsplit(" ", 1)[-1]
    info = next((i for i in blas if i.get("version") == built), blas[0])
    parts = [info.get("internal_api") or "?", info.get("version") or "?"]
    if info.get("architecture"):
        parts.append(str(info["architecture"]))
    return " ".join(parts)


def _build_dependency(name: str) -> str:
    """``<name> <version>`` of a library numpy was built with (numpy's own build record)."""
    try:
        deps: Any = np.show_config(mode="dicts")["Build Dependencies"]
        lib = deps.get(name, {})
        return f"{lib.get('name', '?')} {lib.get('version', '?')}"
    except Exception:  # noqa: BLE001 - numpy builds without a build record: say so, never fail
        return "unknown"


@functools.lru_cache(maxsize=1)
def _static() -> dict[str, str]:
    libc = platform.libc_ver()
    return {
        "numpy": np.__version__,
        "lapack": _build_dependency("lapack"),
        "simd": " ".join(t for t in __cpu_dispatch__ if __cpu_features__.get(t)) or "baseline",
        "libc": " ".join(v for v in libc if v) or "unknown",
        "python": platform.python_version(),
        "machine": platform.machine() or "unknown",
        "kernel": kernels.name(),
    }


def numeric_platform() -> dict[str, str]:
    """The numeric platform of this process, as flat strings (see the module docstring).

    ``blas`` is read each call (a program may load or reconfigure its BLAS); the rest once.
    """
    out = dict(_static())
    out["blas"] = _blas()
    return {k: out[k] for k in sorted(KEYS)}


def same_platform(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> bool:
    """Whether two platform records name the same numeric platform (every key equal).

    A missing or incomplete record (an older recording, a foreign writer) is never the same.
    """
    if not isinstance(a, Mapping) or not isinstance(b, Mapping):
        return False
    return all(k in a and k in b and a[k] == b[k] for k in KEYS)


def describe(p: Mapping[str, Any] | None) -> str:
    """One line naming a platform record, or ``unknown platform``.

    Examples
    --------
    >>> describe(None)
    'unknown platform'
    >>> describe({"machine": "x86_64", "blas": "openblas 0.3 Haswell", "simd": "X86_V3",
    ...           "numpy": "2.1", "python": "3.11.7"})
    'x86_64, blas openblas 0.3 Haswell, simd X86_V3, numpy 2.1, python 3.11.7, kernel ?'
    """
    if not isinstance(p, Mapping):
        return "unknown platform"
    return (f"{p.get('machine', '?')}, blas {p.get('blas', '?')}, simd {p.get('simd', '?')}, "
            f"numpy {p.get('numpy', '?')}, python {p.get('python', '?')}, kernel {p.get('kernel', '?')}")


def differences(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> list[str]:
    """The keys in which two platform records differ (every key when one is missing).

    Examples
    --------
    >>> differences({"blas": "x", "numpy": "2"}, {"blas": "y", "numpy": "2"})[:1]
    ['blas']
    """
    if not isinstance(a, Mapping) or not isinstance(b, Mapping):
        return list(KEYS)
    return [k for k in KEYS if a.get(k) != b.get(k)]
