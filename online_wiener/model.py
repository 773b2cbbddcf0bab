"""The polynomial Wiener model with a polynomial inverse nonlinearity.

The system (paper, Section 2, eqs. (1)-(5), with the noise model (25)/(52)) is

.. math::

    A(q^{-1})\\, g(y_i) = B(q^{-1})\\, u_i + \\epsilon_i, \\qquad
    g(y) = f^{-1}(y) = \\gamma_0 + y + \\gamma_2 y^2 + \\dots + \\gamma_r y^r,

with ``A(q^-1) = 1 + a_1 q^-1 + ... + a_na q^-na`` (3), ``B(q^-1) = b_1 q^-1 + ...
+ b_nb q^-nb`` (4) and white ``epsilon_i``: the linear block output
``v_i = B/A u_i + epsilon_i / A`` drives the static element ``y_i = f(v_i)`` (2).
``gamma_1 = 1`` by assumption (A4).

Input delay ``nk >= 0`` (MATLAB's convention): ``B(q^-1) = b_1 q^-nk + ... +
b_nb q^-(nk+nb-1)``.  ``nk = 1`` is the paper's (4) and the default; ``nk = 0`` is
direct feed-through (``y_i`` depends on ``u_i``).  See :mod:`online_wiener.delay`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
from numpy.polynomial import polynomial as P

from .errors import ModelError, NotMonotoneError, OutOfRangeError

__all__ = ["WienerModel", "mse_index", "is_stable", "stabilize", "check_delay"]

ArrayLike = Sequence[float] | np.ndarray


def _frozen(x: ArrayLike, name: str) -> np.ndarray:
    try:
        arr = np.array(x, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{name} must be a sequence of numbers") from exc
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name} contains a non-finite value: {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def check_delay(delay: Any, error: type[Exception] = ModelError) -> int:
    """``delay`` as an ``int >= 0`` (a bool or a non-integer raises ``error``).

    Examples
    --------
    >>> check_delay(2.0)
    2
    """
    if isinstance(delay, bool) or not isinstance(delay, (int, float, np.integer, np.floating)) \
            or not math.isfinite(delay) or int(delay) != delay or delay < 0:
        raise error(f"delay must be an integer >= 0, got {delay!r}")
    return int(delay)


def is_stable(a: ArrayLike, rho: float = 1.0) -> bool:
    """Whether ``A(q^-1) = 1 + a_1 q^-1 + ...`` has all its roots strictly inside radius ``rho``.

    Schur-Cohn step-down test on ``a_m / rho^m`` (pure Python, O(na^2), cheap
    enough to run on every refresh of a recursive estimator).

    Examples
    --------
    >>> is_stable([-1.6253, 0.6592])
    True
    >>> is_stable([-2.1, 1.0])
    False
    """
    coef = [float(v) for v in np.asarray(a, dtype=float).reshape(-1)]
    if not all(math.isfinite(v) for v in coef):
        return False
    k = [1.0] + [v / rho ** (m + 1) for m, v in enumerate(coef)]
    for n in range(len(k) - 1, 0, -1):
        kn = k[n]
        if not abs(kn) < 1.0:
            return False
        d = 1.0 - kn * kn
        k = [(k[j] - kn * k[n - j]) / d for j in range(n)]
    return True


def stabilize(a: ArrayLike, rho: float = 0.999) -> tuple[np.ndarray, bool]:
    """Project ``A(q^-1)`` onto the polynomials with all roots inside radius ``rho``.

    Roots outside the unit circle are reflected (``z -> 1/conj(z)``), which keeps
    the shape of the amplitude response, and any root still at a radius of at
    least ``rho`` is pulled in to ``rho``.  This is the projection used for every
    auxiliary model that is simulated: an unstable ``A`` is never simulated.

    Returns
    -------
    a_stable : ndarray
        The projected coefficients (a copy; equal to ``a`` when nothing was done).
    changed : bool
        Whether a projection was needed.

    Examples
    --------
    >>> a, changed = stabilize([-2.5, 1.0])
    >>> changed, is_stable(a)
    (True, True)
    """
    a = np.array(a, dtype=float)
    if a.size == 0 or (np.all(np.isfinite(a)) and is_stable(a, rho)):
        return a, False
    if not np.all(np.isfinite(a)):
        return np.zeros_like(a), True
    roots = np.roots(np.concatenate(([1.0], a)))
    mag = np.abs(roots)
    out = np.where(mag > 1.0, 1.0 / np.conj(roots), roots)
    mag = np.abs(out)
    out = np.where(mag >= rho, out * (rho / np.maximum(mag, 1e-300)), out)
    new = np.real(np.poly(out))[1:]
    return new, True


#: at most this many values are inverted one by one in Python floats (:meth:`WienerModel.f`)
_FEW = 8


@dataclass(frozen=True, eq=False)
class WienerModel:
    """An immutable polynomial Wiener model ``B(q)/A(q)`` followed by ``f = g^{-1}``.

    Parameters
    ----------
    a : array_like, shape (na,)
        Denominator coefficients ``a_1 .. a_na`` of ``A(q^-1)`` (eq. (9)); ``na >= 1``.
    b : array_like, shape (nb,)
        Numerator coefficients ``b_1 .. b_nb`` of ``B(q^-1)`` (eq. (10)), ``nb >= 1``;
        ``b_m`` multiplies ``u_{i-nk-m+1}``.
    gamma : array_like, shape (r + 1,)
        Coefficients ``gamma_0 .. gamma_r`` of the inverse nonlinearity (12), lowest
        power first, with ``gamma[1] == 1`` (assumption (A4)); ``r >= 1``.
    y_range : (float, float), optional
        The output interval on which ``g`` is to be inverted.  When omitted,
        :meth:`f` searches a bracket (see there).
    delay : int, default 1
        Input delay ``nk >= 0``: ``B(q^-1) = b_1 q^-nk + ... + b_nb q^-(nk+nb-1)``
        (``1``: the paper's (4); ``0``: direct feed-through).

    Raises
    ------
    ModelError
        For orders below 1, a delay that is not an integer >= 0, non-finite values
        or ``gamma[1] != 1``.

    Examples
    --------
    >>> m = WienerModel(a=[-1.6253, 0.6592], b=[0.3631, -0.3160],
    ...                 gamma=[-0.2, 1.0, -2.0, 2.0, -1.0, 0.2])
    >>> m.na, m.nb, m.r
    (2, 2, 5)
    >>> round(float(m.f(m.g(1.7))), 12)
    1.7
    >>> WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0], delay=3).delay
    3
    """

    a: np.ndarray
    b: np.ndarray
    gamma: np.ndarray
    y_range: tuple[float, float] | None = field(default=None)
    delay: int = 1

    if TYPE_CHECKING:  # the generated __init__ takes any sequence of numbers and stores read-only arrays
        def __init__(self, a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray,
                     gamma: Sequence[float] | np.ndarray, y_range: tuple[float, float] | None = None,
                     delay: int = 1) -> None: ...

    def __post_init__(self) -> None:
        a = _frozen(self.a, "a")
        b = _frozen(self.b, "b")
        gamma = _frozen(self.gamma, "gamma")
        if a.size < 1:
            raise ModelError("na must be >= 1")
        if b.size < 1:
            raise ModelError("nb must be >= 1")
        if gamma.size < 2:
            raise ModelError("r must be >= 1 (gamma needs r + 1 >= 2 coefficients)")
        if gamma[1] != 1.0:
            raise ModelError(f"gamma[1] must be 1 (normalisation (A4)), got {gamma[1]!r}")
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "delay", check_delay(self.delay, ModelError))
        if self.y_range is not None:
            lo, hi = (float(v) for v in self.y_range)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ModelError(f"y_range must be a finite interval lo < hi, got {self.y_range!r}")
            object.__setattr__(self, "y_range", (lo, hi))

    @classmethod
    def _trusted(cls, a: np.ndarray | list[float], b: np.ndarray | list[float], gamma: np.ndarray | list[float],
                 delay: int = 1) -> "WienerModel":
        """Fast constructor for estimators: float arrays or lists of Python floats of valid
        sizes, ``gamma[1] == 1``; the model's ``a``, ``b`` and ``gamma`` are read-only views of
        one copy of them.

        Skips the validation of ``__init__`` (which costs more than a recursive update);
        non-finite values still raise :class:`ModelError`.
        """
        na, nb = len(a), len(b)
        flat = [x for v in (a, b, gamma) for x in (v.tolist() if type(v) is np.ndarray else v)]
        # on Python floats: one sum (an overflowing sum of finite values only takes the
        # validating path)
        if not math.isfinite(sum(flat)) or flat[na + nb + 1] != 1.0:
            return cls(a=a, b=b, gamma=gamma, delay=delay)  # raises the proper error
        return cls._viewing(np.array(flat, dtype=float), na, nb, delay)

    @classmethod
    def _viewing(cls, vec: np.ndarray, na: int, nb: int, delay: int = 1) -> "WienerModel":
        """:meth:`_trusted` of ``vec = [a, b, gamma]`` that the caller checked (finite values,
        ``gamma[1] == 1``) and never changes: the model's arrays are read-only views of it."""
        vec.setflags(write=False)
        obj = object.__new__(cls)
        d = obj.__dict__
        d["a"], d["b"], d["gamma"] = vec[:na], vec[na : na + nb], vec[na + nb :]
        d["y_range"] = None
        d["delay"] = delay
        return obj

    def with_delay(self, delay: int) -> "WienerModel":
        """The same model with input delay ``delay``.

        Examples
        --------
        >>> WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0]).with_delay(0).delay
        0
        """
        return WienerModel(a=self.a, b=self.b, gamma=self.gamma, y_range=self.y_range, delay=delay)

    # ------------------------------------------------------------------ orders
    @property
    def na(self) -> int:
        """Order of ``A``."""
        return int(self.a.size)

    @property
    def nb(self) -> int:
        """Order of ``B``."""
        return int(self.b.size)

    @property
    def r(self) -> int:
        """Degree of the inverse polynomial ``g``."""
        return int(self.gamma.size - 1)

    @property
    def n_start(self) -> int:
        """First sample with a complete past, ``max(na, nb + nk - 1)`` (all lags at index >= 0)."""
        return max(self.na, self.nb + self.delay - 1)

    @property
    def orders(self) -> tuple[int, int, int]:
        """``(na, nb, r)``."""
        return self.na, self.nb, self.r

    # ----------------------------------------------------------- nonlinearity
    def g(self, y: ArrayLike | float) -> np.ndarray:
        """Inverse nonlinearity ``g(y) = f^{-1}(y)``, eq. (12); vectorised."""
        return P.polyval(np.asarray(y, dtype=float), self.gamma)

    def g_prime(self, y: ArrayLike | float) -> np.ndarray:
        """Derivative ``g'(y)``; vectorised."""
        return P.polyval(np.asarray(y, dtype=float), P.polyder(self.gamma))

    def _critical_points(self, lo: float, hi: float) -> np.ndarray:
        real = self.__dict__.get("_real_roots")
        if real is None:  # the real roots of g', once per model (an eigenvalue problem; gamma never changes)
            d = P.polyder(self.gamma)
            if d.size <= 1:
                real = np.empty(0)
            else:
                roots = P.polyroots(d)
                real = np.sort(roots[np.abs(roots.imag) <= 1e-9 * np.maximum(1.0, np.abs(roots.real))].real)
            object.__setattr__(self, "_real_roots", real)
        return real[(real > lo) & (real < hi)]

    def is_monotone(self, lo: float, hi: float) -> bool:
        """Whether ``g`` is strictly monotone on ``[lo, hi]``.

        Exact: ``g`` is monotone between consecutive real roots of ``g'``, so it is
        strictly monotone on the interval iff its values at the ends and at the
        interior critical points form a strictly monotone sequence (a double root
        of ``g'``, as in the paper's ``g' = (y - 1)^4``, is allowed).

        Examples
        --------
        >>> m = WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0, -1.0])
        >>> m.is_monotone(-1.0, 0.4), m.is_monotone(-1.0, 1.0)
        (True, False)
        """
        lo, hi = float(lo), float(hi)
        if not lo < hi:
            raise ModelError(f"interval must satisfy lo < hi, got [{lo}, {hi}]")
        pts = np.concatenate(([lo], self._critical_points(lo, hi), [hi]))
        vals = self.g(pts)
        dv = np.diff(vals)
        return bool(np.all(dv > 0) or np.all(dv < 0))

    def _bracket(self, v: np.ndarray) -> tuple[float, float]:
        if self.y_range is not None:
            return self.y_range
        vmin, vmax = float(np.min(v)), float(np.max(v))
        width = 1.0
        for _ in range(60):
            lo, hi = -width, width
            glo, ghi = float(self.g(lo)), float(self.g(hi))
            if self.is_monotone(lo, hi):
                if min(glo, ghi) <= vmin and vmax <= max(glo, ghi):
                    return lo, hi
            else:
                break
            width *= 2.0
        raise NotMonotoneError(
            "g is not monotone on a bracket containing the requested values "
            f"[{vmin:.6g}, {vmax:.6g}]; give the model a y_range"
        )

    def f(self, v: ArrayLike | float, *, clip: bool = False, iterations: int | None = None) -> np.ndarray:
        """Forward nonlinearity ``f = g^{-1}`` (eq. (2)), by vectorised bisection.

        The inversion works on an output interval ``[lo, hi]``: ``y_range`` when the
        model has one, else the smallest symmetric interval ``[-2^k, 2^k]`` on which
        ``g`` is monotone and whose image contains every value asked for.  The
        bisection runs to the last bit, so ``f(g(y)) == y`` to rounding.

        Parameters
        ----------
        v : array_like
            Values of the linear block output.  Must be finite.
        clip : bool, default False
            With a ``y_range``: map values beyond ``g(lo)``/``g(hi)`` to the end
            of the interval instead of raising.
        iterations : int, optional
            At most this many halvings of the interval (64 leave ``2^-64`` of its
            width, far below any noise).  By default the bisection runs to the
            last bit, which takes up to about 1100 halvings for outputs near 0.

        Raises
        ------
        NotMonotoneError
            ``g`` is not strictly monotone on the interval.
        OutOfRangeError
            A value lies outside ``g([lo, hi])`` and ``clip`` is false.
        """
        v = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(v)):
            raise OutOfRangeError("f: non-finite input")
        lo, hi = self._bracket(v) if v.size else (0.0, 1.0)
        if not self.is_monotone(lo, hi):
            raise NotMonotoneError(f"g is not strictly monotone on [{lo:.6g}, {hi:.6g}]")
        glo, ghi = float(self.g(lo)), float(self.g(hi))
        increasing = ghi > glo
        vmin, vmax = min(glo, ghi), max(glo, ghi)
        outside = (v < vmin) | (v > vmax)
        if np.any(outside):
            if not clip:
                bad = v[outside].reshape(-1)[0]
                raise OutOfRangeError(
                    f"f: value {bad:.6g} outside g([{lo:.6g}, {hi:.6g}]) = [{vmin:.6g}, {vmax:.6g}]"
                )
            v = np.clip(v, vmin, vmax)
        sign = 1.0 if increasing else -1.0
        target = sign * v
        steps = 1100 if iterations is None else int(iterations)
        if v.size <= _FEW:
            out = np.array([self._bisect(t, lo, hi, sign, steps) for t in target.reshape(-1).tolist()]).reshape(v.shape)
            return out if out.ndim else out[()]
        low = np.full(v.shape, lo)
        high = np.full(v.shape, hi)
        for _ in range(steps):  # stops when no interval can shrink
            mid = 0.5 * (low + high)
            below = sign * self.g(mid) < target
            new_low = np.where(below, mid, low)
            new_high = np.where(below, high, mid)
            if np.array_equal(new_low, low) and np.array_equal(new_high, high):
                break
            low, high = new_low, new_high
        # pick the closer end point
        out = np.where(np.abs(sign * self.g(low) - target) <= np.abs(sign * self.g(high) - target), low, high)
        return out if out.ndim else out[()]

    def _bisect(self, target: float, low: float, high: float, sign: float, steps: int) -> float:
        """:meth:`f`'s bisection of one value in Python floats: the same operations in the same
        order (``g`` by Horner as ``numpy.polynomial.polynomial.polyval`` evaluates it), so the
        same bits, without numpy's per-call cost for a few values (a simulator's sample)."""
        gam = self.gamma.tolist()[::-1]

        def g(x: float) -> float:
            c0 = gam[0] + x * 0.0
            for c in gam[1:]:
                c0 = c + c0 * x
            return c0

        for _ in range(steps):  # until the interval cannot shrink
            mid = 0.5 * (low + high)
            if sign * g(mid) < target:
                if mid == low:
                    break
                low = mid
            else:
                if mid == high:
                    break
                high = mid
        return low if abs(sign * g(low) - target) <= abs(sign * g(high) - target) else high

    # ---------------------------------------------------------------- dynamics
    def linear_output(self, u: ArrayLike, eps: ArrayLike | None = None) -> np.ndarray:
        """``v_i = B/A u_i + eps_i/A`` from rest (eq. (1) with (25)), ``B u_i = sum_m b_m u_{i-nk-m+1}``.

        Raises
        ------
        ModelError
            If ``A`` is unstable: an unstable model is never simulated.
        """
        if not is_stable(self.a):
            raise ModelError(f"A is unstable (a = {self.a.tolist()}); refusing to simulate")
        u = np.asarray(u, dtype=float)
        n = u.size
        drive = np.zeros(n)
        for m, bm in enumerate(self.b, start=self.delay):
            if m < n:
                drive[m:] += bm * u[: n - m]
        if eps is not None:
            drive += np.asarray(eps, dtype=float)
        return _ar_filter(self.a, drive)

    def simulate(self, u: ArrayLike, eps: ArrayLike | None = None) -> np.ndarray:
        """Output ``y_i = f(v_i)``; noise-free when ``eps`` is omitted."""
        return self.f(self.linear_output(u, eps))

    def predict(self, u: ArrayLike, y: ArrayLike) -> np.ndarray:
        """One-step-ahead prediction ``y^_i = f(-sum a_m g(y_{i-m}) + B u_i)``.

        Uses measured outputs up to ``i-1`` and inputs up to ``i-nk`` (eq. (16) in the
        ``v`` domain; with ``nk = 0`` the current input ``u_i``); samples before
        the start are taken as zero input and ``g(y) = 0``.  The value is the
        conditional median of ``y_i``.
        """
        u = np.asarray(u, dtype=float)
        y = np.asarray(y, dtype=float)
        if u.shape != y.shape:
            raise ModelError("u and y must have the same length")
        gy = self.g(y)
        n = u.size
        vhat = np.zeros(n)
        for m, am in enumerate(self.a, start=1):
            vhat[m:] -= am * gy[: n - m]
        for m, bm in enumerate(self.b, start=self.delay):
            if m < n:
                vhat[m:] += bm * u[: n - m]
        return self.f(vhat, clip=self.y_range is not None)

    # -------------------------------------------------------------- transport
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict ``{"na", "nb", "r", "delay", "a", "b", "gamma"}`` (+ ``y_range``)."""
        d: dict[str, Any] = {
            "na": self.na,
            "nb": self.nb,
            "r": self.r,
            "delay": self.delay,
            "a": self.a.tolist(),
            "b": self.b.tolist(),
            "gamma": self.gamma.tolist(),
        }
        if self.y_range is not None:
            d["y_range"] = list(self.y_range)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "WienerModel":
        """Inverse of :meth:`to_dict`; extra keys are ignored, orders are checked.

        A dict without ``delay`` (written before delays existed) has ``delay = 1``.

        Examples
        --------
        >>> m = WienerModel(a=[-0.5], b=[1.0], gamma=[0.1, 1.0])
        >>> WienerModel.from_dict(m.to_dict()) == m
        True
        """
        try:
            model = cls(a=d["a"], b=d["b"], gamma=d["gamma"], y_range=d.get("y_range"), delay=d.get("delay", 1))
        except KeyError as exc:
            raise ModelError(f"model JSON lacks the key {exc.args[0]!r}") from exc
        for key, val in (("na", model.na), ("nb", model.nb), ("r", model.r)):
            if key in d and int(d[key]) != val:
                raise ModelError(f"model JSON says {key}={d[key]} but has {val} coefficients")
        return model

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, WienerModel):
            return NotImplemented
        return (
            np.array_equal(self.a, other.a)
            and np.array_equal(self.b, other.b)
            and np.array_equal(self.gamma, other.gamma)
            and self.y_range == other.y_range
            and self.delay == other.delay
        )

    def __hash__(self) -> int:
        return hash((self.a.tobytes(), self.b.tobytes(), self.gamma.tobytes(), self.y_range, self.delay))

    def __repr__(self) -> str:
        def fmt(x: np.ndarray) -> str:
            return "[" + ", ".join(f"{v:.6g}" for v in x) + "]"

        nk = "" if self.delay == 1 else f", delay={self.delay}"
        return f"WienerModel(a={fmt(self.a)}, b={fmt(self.b)}, gamma={fmt(self.gamma)}{nk})"


def _ar_filter(a: np.ndarray, drive: np.ndarray) -> np.ndarray:
    """Solve ``A(q^-1) v = drive`` from rest (a loop over Python floats: fast for small na).

    ``v_i = drive_i - a_1 v_{i-1} - a_2 v_{i-2} - ...``, subtracted in that order.
    """
    coef = [float(x) for x in a]
    na = len(coef)
    d = drive.tolist()
    out = [0.0] * len(d)
    if na == 2:  # the common case, unrolled
        c0, c1 = coef
        p1 = p2 = 0.0
        for i, di in enumerate(d):
            acc = di - c0 * p1 - c1 * p2
            out[i] = acc
            p2, p1 = p1, acc
        return np.asarray(out)
    hist = [0.0] * na  # hist[m-1] = v_{i-m}
    for i, di in enumerate(d):
        acc = di
        for m in range(na):
            acc -= coef[m] * hist[m]
        out[i] = acc
        hist.insert(0, acc)
        hist.pop()
    return np.asarray(out)


def mse_index(estimate: WienerModel, truth: WienerModel) -> float:
    """MSE index (53): mean squared error of ``gamma_0, gamma_2 .. gamma_r``.

    Generic in ``r``: the mean over the ``r`` free coefficients (``gamma_1 = 1`` is
    fixed).  With ``r = 5`` this is exactly the paper's ``1/5 [...]``.

    Examples
    --------
    >>> t = WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0, 0.5])
    >>> e = WienerModel(a=[-0.5], b=[1.0], gamma=[0.1, 1.0, 0.4])
    >>> round(mse_index(e, t), 12)
    0.01
    """
    if estimate.r != truth.r:
        raise ModelError(f"mse_index needs equal degrees, got r={estimate.r} and r={truth.r}")
    d = np.delete(estimate.gamma - truth.gamma, 1)
    return float(np.mean(d**2))
