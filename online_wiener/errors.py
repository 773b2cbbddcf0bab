"""Error hierarchy of online-wiener.

Every error the library raises on purpose derives from :class:`OnlineWienerError`,
so a caller (and the command-line interface, which maps them to exit code 2)
can catch one type.  The subclasses also derive from the closest built-in type
(``ValueError`` or ``RuntimeError``) so that generic code keeps working.
"""

from __future__ import annotations

__all__ = [
    "OnlineWienerError",
    "ModelError",
    "NotMonotoneError",
    "OutOfRangeError",
    "DataError",
    "EstimationError",
    "RecordingError",
    "ConfigError",
]


class OnlineWienerError(Exception):
    """Base class of all errors raised by online-wiener."""


class ModelError(OnlineWienerError, ValueError):
    """Invalid model orders or parameters (non-finite values, ``gamma[1] != 1``...)."""


class NotMonotoneError(ModelError):
    """The inverse nonlinearity ``g`` is not strictly monotone where it must be inverted."""


class OutOfRangeError(ModelError):
    """A value lies outside the interval on which the nonlinearity can be inverted."""


class DataError(OnlineWienerError, ValueError):
    """Unusable input data: missing columns, non-numeric or non-finite values, too few samples."""


class EstimationError(OnlineWienerError, RuntimeError):
    """An estimator could not produce an estimate (singular system, no convergence)."""


class RecordingError(OnlineWienerError, ValueError):
    """An MCAP recording cannot be read or does not follow the online-wiener contract."""


class ConfigError(OnlineWienerError, ValueError):
    """Invalid service or identifier configuration."""
