"""Two timed streams (u commands, y measurements) put on one uniform sample grid, as a stream.

The identifier needs one pair ``(u_i, y_i)`` per sample period (model (1)).
Recordings made by other programs hold two asynchronous streams with their own
time stamps, jitter, lost and duplicated messages.  :class:`Resampler` takes
the timed samples of both streams one at a time (:meth:`~Resampler.push_u`,
:meth:`~Resampler.push_y`, in the order they arrive) and gives the grid samples
(:meth:`~Resampler.pull`) as soon as they are decided; its memory is bounded by
``max_pending`` samples per stream.  The batch readers (``online_wiener.foreign``)
are built on it, and a live stream can use it the same way.

Convention (times are integer nanoseconds; ``T`` is the period):

* **grid**: ``t_k = t_0 + k T``; ``t_0`` is the time of the first measurement at
  or after the first command (a measurement before any command is counted in
  ``y_before_u`` and dropped);
* **u** is a zero-order hold: the command in force when the measurement used
  for ``t_k`` was taken, i.e. the last command with a time at or before that
  measurement's (a measurement on the grid: at or before ``t_k``; with
  ``interpolate``: at or before ``t_k``).  So u and y written in one message
  with one time stay paired whatever the jitter.  A command replaced before any
  grid sample used it is counted in ``u_superseded``;
* **y** is the measurement nearest to ``t_k`` within half a period: the window
  ``[t_k - T/2, t_k + T/2)`` (the windows tile the time axis, so a measurement
  is used at most once); further measurements in the same window are counted in
  ``y_extra`` and dropped.  With ``interpolate=True``, ``y`` is interpolated
  linearly between the last measurement at or before ``t_k`` and the first after
  it, when both lie within one period of ``t_k``;
* **lost commands**: with ``max_hold``, a command older than ``max_hold`` at
  that instant is not the input in force any more (a command of a periodic stream was
  lost): the grid instant is a gap, counted in ``u_stale`` (see
  :func:`hold_limit` for the default of the readers: periodic commands only);
* **gaps**: a grid instant without a measurement (or without a command in force) is not emitted; it is counted
  in ``gap_samples`` (``gaps`` counts the runs), and the next emitted sample has
  ``restart=True``: the consumer restarts the identifier's lag buffers
  (:meth:`~online_wiener.recursive.OnlineIdentifier.restart_lags`), the policy of
  the live service;
* **duplicates**: a sample with the same time as the previous one of its stream
  is dropped (``u_duplicates``, ``y_duplicates``); an older one is dropped as
  out of order (``u_out_of_order``, ``y_out_of_order``); a non-finite value is
  dropped (``u_nonfinite``, ``y_nonfinite``);
* the grid ends at the last measurement (its window), at :meth:`~Resampler.close`;
  a stream that ends earlier (:meth:`~Resampler.end_u`, :meth:`~Resampler.end_y`,
  e.g. a command topic whose last message was read) no longer holds the other
  one back.

The classic off-by-one: by (1), ``y_i`` depends on ``u`` up to ``i - 1``, and
the command ``u_i`` of sample ``i`` is the one a controller computes from
``y_i``: it reads ``y_i``, then publishes ``u_i`` a little later, so the command
is stamped just *after* the measurement of the same instant.  By the
convention above it is not yet in force when ``y_i`` was measured: grid sample
``i`` gets ``u_{i-1}``.  The grid input then lags by one sample, and ``y_i``
seems to depend on the input of its own sample, which (1) has no term for (a
poor fit).  ``online-wiener inspect`` prints the typical lag between the
streams (median of "time since the latest message of the other topic"): a
command topic that follows the measurement topic by a small fraction of the
period is this case; shift the commands back by about half a period
(``--u-offset``, added to the command times before they are pushed) so that
each is in force at the measurement it answers.

Examples
--------
>>> r = Resampler(period=10)
>>> for t, v in [(0, 1.0), (10, 2.0), (20, 3.0)]:
...     r.push_u(t, v)
>>> for t, v in [(1, 0.1), (9, 0.2), (22, 0.3), (41, 0.5)]:
...     r.push_y(t, v)
>>> r.close()
>>> [(s.t, s.u, s.y, s.restart) for s in r.drain()]
[(1, 1.0, 0.1, False), (11, 1.0, 0.2, False), (21, 3.0, 0.3, False), (41, 3.0, 0.5, True)]
>>> r.counts["gap_samples"], r.counts["gaps"]
(1, 1)
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Iterator, NamedTuple

import numpy as np

from .errors import DataError

_ALWAYS = -(1 << 63)

__all__ = ["Resampler", "GridSample", "COUNTERS", "PeriodEstimate", "median_period", "hold_limit"]

#: The counters of :attr:`Resampler.counts`, in print order.
COUNTERS = (
    "samples", "gaps", "gap_samples", "interpolated",
    "u_duplicates", "y_duplicates", "u_out_of_order", "y_out_of_order", "u_nonfinite", "y_nonfinite",
    "u_stale", "y_before_u", "y_extra", "u_superseded",
)


class GridSample(NamedTuple):
    """One grid sample: index ``k``, time ``t`` (ns), ``u``, ``y``; ``restart`` after a gap."""

    k: int
    t: int
    u: float
    y: float
    restart: bool


class Resampler:
    """Streaming zero-order-hold / nearest-sample resampler of u and y (see the module docstring).

    Parameters
    ----------
    period : int
        Grid period ``T`` in ns (>= 2).
    interpolate : bool
        y by linear interpolation instead of the nearest measurement.
    max_hold : int, optional
        Oldest command (ns before ``t_k``) still in force; None: hold for ever
        (commands sent on change).
    max_pending : int
        Most samples a stream may run ahead of the other before a DataError
        (bounded memory).
    """

    def __init__(self, period: int, *, interpolate: bool = False, max_hold: int | None = None,
                 max_pending: int = 1 << 16) -> None:
        period = int(period)
        if period < 2:
            raise DataError(f"the sample period must be at least 2 ns, got {period}")
        self.period = period
        self.interpolate = bool(interpolate)
        self.max_hold = None if max_hold is None else int(max_hold)
        self.max_pending = int(max_pending)
        self._lo = period // 2          # window [t_k - lo, t_k + hi)
        self._hi = period - self._lo
        self._u: deque[tuple[int, float]] = deque()
        self._y: deque[tuple[int, float]] = deque()
        self._u_last: int | None = None   # time of the latest pushed u / y
        self._y_last: int | None = None
        self._u_first: int | None = None
        self._u_cur: tuple[int, float] | None = None  # the command in force
        self._u_seen = True               # whether a grid instant used the command in force
        self._y_prev: tuple[int, float] | None = None  # interpolation: the last y at or before t_k
        self._k = 0
        self._tk: int | None = None
        self._restart = False
        self._u_done = self._y_done = False  # the stream has ended (end_u, end_y, close)
        self._out: deque[GridSample] = deque()
        self.counts: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        # the next grid instant is decidable once u and y reach these times (before t_0: at once)
        self._need_u = self._need_y = _ALWAYS

    # ------------------------------------------------------------ input
    def push_u(self, t: int, value: float) -> None:
        """Add a command at time ``t`` (ns)."""
        last = self._u_last
        if last is not None and t <= last:
            self.counts["u_duplicates" if t == last else "u_out_of_order"] += 1
            return
        if not math.isfinite(value):
            self.counts["u_nonfinite"] += 1
            return
        self._u_last = t
        if self._u_first is None:
            self._u_first = t
        self._u.append((t, value))
        if len(self._u) > self.max_pending:
            raise DataError(f"u runs more than {self.max_pending} samples ahead of y (a recording not in time order?)")
        if t >= self._need_u and (self._y_done or (self._y_last is not None and self._y_last >= self._need_y)):
            self._advance()

    def push_y(self, t: int, value: float) -> None:
        """Add a measurement at time ``t`` (ns)."""
        last = self._y_last
        if last is not None and t <= last:
            self.counts["y_duplicates" if t == last else "y_out_of_order"] += 1
            return
        if not math.isfinite(value):
            self.counts["y_nonfinite"] += 1
            return
        self._y_last = t
        self._y.append((t, value))
        if len(self._y) > self.max_pending:
            raise DataError(f"y runs more than {self.max_pending} samples ahead of u (a recording not in time order?)")
        if t >= self._need_y and (self._u_done or (self._u_last is not None and self._u_last >= self._need_u)):
            self._advance()

    def hold_u_until(self, t: int) -> None:
        """No command before ``t`` will come (a live wait for it expired): decide up to there.

        The command in force is held (``max_hold`` still applies); a command
        that comes later with a time at or before ``t`` is out of order.
        Nothing happens before the first command.
        """
        if self._u_first is None or (self._u_last is not None and t <= self._u_last):
            return
        self._u_last = t
        if t >= self._need_u and (self._y_done or (self._y_last is not None and self._y_last >= self._need_y)):
            self._advance()

    def hold_y_until(self, t: int) -> None:
        """No measurement before ``t`` will come (a live wait for it expired): the instants up to there
        without one are gaps; a measurement that comes later with a time at or before ``t`` is out of order."""
        if self._y_last is not None and t <= self._y_last:
            return
        self._y_last = t
        if t >= self._need_y and (self._u_done or (self._u_last is not None and self._u_last >= self._need_u)):
            self._advance()

    @property
    def last_u(self) -> int | None:
        """The time up to which commands are known (the latest pushed, or held until), ns."""
        return self._u_last

    @property
    def last_y(self) -> int | None:
        """The time up to which measurements are known, ns."""
        return self._y_last

    @property
    def pending_u(self) -> int:
        """Commands pushed and not yet used or dropped."""
        return len(self._u)

    @property
    def pending_y(self) -> int:
        """Measurements pushed and not yet used or dropped."""
        return len(self._y)

    def end_u(self) -> None:
        """No more commands will come: the one in force is held from now on (the y stream goes on deciding)."""
        self._u_done = True
        self._advance()

    def end_y(self) -> None:
        """No more measurements will come: the grid ends at the last one."""
        self._y_done = True
        self._advance()

    def close(self) -> None:
        """End of both streams: decide every remaining grid instant up to the last measurement."""
        self._u_done = self._y_done = True
        self._advance()

    # ----------------------------------------------------------- output
    def pull(self) -> GridSample | None:
        """The next decided grid sample, or None."""
        return self._out.popleft() if self._out else None

    def drain(self) -> Iterator[GridSample]:
        """Every decided grid sample, in grid order."""
        out = self._out
        while out:
            yield out.popleft()

    @property
    def started(self) -> bool:
        """Whether the grid start ``t_0`` is decided."""
        return self._tk is not None

    @property
    def t0(self) -> int | None:
        """The grid start in ns (None before it is decided)."""
        return None if self._tk is None else self._tk - self._k * self.period

    # ---------------------------------------------------------- deciding
    def _start(self) -> bool:
        if self._u_first is None:
            if self._u_done:
                self.counts["y_before_u"] += len(self._y)
                self._y.clear()
            return False
        y = self._y
        while y and y[0][0] < self._u_first:
            y.popleft()
            self.counts["y_before_u"] += 1
        if not y:
            return False
        self._tk = y[0][0]
        return True

    def _advance(self) -> None:
        if self._tk is None and not self._start():
            return
        T, lo, hi = self.period, self._lo, self._hi
        u, counts, out = self._u, self.counts, self._out
        ahead = T if self.interpolate else hi
        after = 0 if self.interpolate else lo  # the last grid instant is within this of the last y
        u_ahead = 1 if self.interpolate else hi  # u must be known past the instant it is taken at
        while True:
            tk = self._tk
            assert tk is not None
            if self._y_done and (self._y_last is None or tk > self._y_last + after):
                return  # the grid ends at the last measurement
            if not ((self._u_done or (self._u_last is not None and self._u_last >= tk + u_ahead))
                    and (self._y_done or (self._y_last is not None and self._y_last >= tk + ahead))):
                self._need_u, self._need_y = tk + u_ahead, tk + ahead
                return
            if self.interpolate:
                value, at = self._interpolated(tk), tk
            else:
                best = self._nearest(tk, lo, hi)
                value, at = (None, tk) if best is None else (best[1], best[0])
            while u and u[0][0] <= at:           # zero-order hold: the command in force at the measurement
                if not self._u_seen:
                    counts["u_superseded"] += 1
                self._u_cur = u.popleft()
                self._u_seen = False
            if self._u_cur is None:  # the measurement nearest t_0 came before the first command
                value = None
            elif value is not None and self.max_hold is not None and at - self._u_cur[0] > self.max_hold:
                counts["u_stale"] += 1
                value = None
            if value is None:
                counts["gap_samples"] += 1
                if not self._restart and counts["samples"]:
                    counts["gaps"] += 1
                self._restart = counts["samples"] > 0
            else:
                assert self._u_cur is not None
                self._u_seen = True
                out.append(GridSample(self._k, tk, self._u_cur[1], value, self._restart))
                counts["samples"] += 1
                self._restart = False
            self._k += 1
            self._tk = tk + T

    def _nearest(self, tk: int, lo: int, hi: int) -> tuple[int, float] | None:
        y = self._y
        start, end = tk - lo, tk + hi
        while y and y[0][0] < start:  # only before t_0 or after a jump of the grid (none: windows tile)
            y.popleft()
            self.counts["y_extra"] += 1
        best: tuple[int, float] | None = None
        while y and y[0][0] < end:
            s = y.popleft()
            if best is None:
                best = s
            else:
                self.counts["y_extra"] += 1
                if abs(s[0] - tk) < abs(best[0] - tk):
                    best = s
        return best

    def _interpolated(self, tk: int) -> float | None:
        y, T = self._y, self.period
        while y and y[0][0] <= tk:
            self._y_prev = y.popleft()
        prev, nxt = self._y_prev, (y[0] if y else None)
        if prev is not None and prev[0] == tk:
            return prev[1]
        if prev is None or nxt is None or tk - prev[0] > T or nxt[0] - tk > T:
            return None
        self.counts["interpolated"] += 1
        w = (tk - prev[0]) / (nxt[0] - prev[0])
        return prev[1] + w * (nxt[1] - prev[1])

    # ------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The resampler's state as JSON-able values (pending samples included)."""
        return {
            "period": self.period, "interpolate": self.interpolate, "max_hold": self.max_hold,
            "max_pending": self.max_pending,
            "u": [list(s) for s in self._u], "y": [list(s) for s in self._y],
            "u_last": self._u_last, "y_last": self._y_last, "u_first": self._u_first,
            "u_cur": None if self._u_cur is None else list(self._u_cur), "u_seen": self._u_seen,
            "y_prev": None if self._y_prev is None else list(self._y_prev),
            "k": self._k, "tk": self._tk, "restart": self._restart, "u_done": self._u_done, "y_done": self._y_done,
            "out": [list(s) for s in self._out], "counts": dict(self.counts),
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, Any]) -> "Resampler":
        """A resampler that continues exactly where the one of :meth:`state_dict` was."""
        r = cls(d["period"], interpolate=d["interpolate"], max_hold=d["max_hold"], max_pending=d["max_pending"])
        r._u = deque((int(t), float(v)) for t, v in d["u"])
        r._y = deque((int(t), float(v)) for t, v in d["y"])
        r._u_last, r._y_last, r._u_first = d["u_last"], d["y_last"], d["u_first"]
        r._u_cur = None if d["u_cur"] is None else (int(d["u_cur"][0]), float(d["u_cur"][1]))
        r._u_seen = bool(d["u_seen"])
        r._y_prev = None if d["y_prev"] is None else (int(d["y_prev"][0]), float(d["y_prev"][1]))
        r._k, r._tk, r._restart = int(d["k"]), d["tk"], bool(d["restart"])
        r._u_done, r._y_done = bool(d["u_done"]), bool(d["y_done"])
        r._out = deque(GridSample(int(k), int(t), float(u), float(y), bool(s)) for k, t, u, y, s in d["out"])
        r.counts = {**dict.fromkeys(COUNTERS, 0), **d["counts"]}
        return r


class PeriodEstimate:
    """The sample period of a stream of times: the median interval, fitted over the whole span.

    The median of the intervals is robust to lost samples and outliers, but
    its error accumulates over a long recording (a grid 0.1 % too short loses a
    period every 1000 samples).  So the median ``m`` of the first ``first``
    intervals only counts the periods in each interval, ``round(dt / m)`` (a lost
    sample makes an interval of two), and the period is the whole span divided
    by the number of periods in it.  Memory: ``first`` times.

    Examples
    --------
    >>> est = PeriodEstimate()
    >>> for t in [0, 10, 20, 31, 40, 60, 70]:
    ...     est.push(t)
    >>> est.result()
    10
    """

    def __init__(self, first: int = 1 << 16) -> None:
        self.first = int(first)
        self._head: list[int] = []
        self._median: float | None = None
        self._t0: int | None = None
        self._last: int | None = None
        self._steps = 0

    def push(self, t: int) -> None:
        """The next time (ns); times at or before the previous one are ignored."""
        if self._last is not None and t <= self._last:
            return
        if self._t0 is None:
            self._t0 = t
        if self._median is None:
            self._head.append(t)
            if len(self._head) > self.first:
                self._settle()
        else:
            self._steps += max(1, round((t - self._last) / self._median))
        self._last = t

    def _settle(self) -> None:
        head = np.asarray(self._head, dtype=np.int64)
        dt = np.diff(head)
        self._median = float(np.median(dt))
        self._steps = int(np.maximum(1, np.rint(dt / self._median)).sum())
        self._head = []

    def state_dict(self) -> dict[str, Any]:
        """The estimate's state as JSON-able values."""
        return {"first": self.first, "head": list(self._head), "median": self._median, "t0": self._t0,
                "last": self._last, "steps": self._steps}

    @classmethod
    def from_state_dict(cls, d: dict[str, Any]) -> "PeriodEstimate":
        """An estimate that continues where the one of :meth:`state_dict` was."""
        est = cls(d["first"])
        est._head, est._median, est._t0 = [int(t) for t in d["head"]], d["median"], d["t0"]
        est._last, est._steps = d["last"], int(d["steps"])
        return est

    def result(self) -> int:
        """The period in ns; DataError with fewer than two distinct times."""
        if self._median is None:
            if len(self._head) < 2:
                raise DataError("fewer than two distinct times: cannot find the sample period (give --period)")
            self._settle()
        assert self._t0 is not None and self._last is not None
        return max(2, round((self._last - self._t0) / self._steps))


def median_period(times: Any) -> int:
    """:class:`PeriodEstimate` of an array of times (sorted first; duplicates ignored).

    Examples
    --------
    >>> median_period([0, 10, 20, 31, 40, 60])
    10
    """
    est = PeriodEstimate(first=1 << 62)
    for t in np.unique(np.asarray(times, dtype=np.int64)).tolist():
        est.push(t)
    return est.result()


def hold_limit(u_times: Any, t0: int, period: int) -> int | None:
    """The default ``max_hold``: for commands sent once per period, their phase plus half a period.

    ``u_times`` are (the first) command times, ``t0`` the grid start.  When the
    commands come once per grid period (their :func:`median_period` within 2 %
    of ``period``), the command in force at a grid instant is normally ``a``
    old, ``a`` its phase before the grid (circular mean); a lost command makes
    it ``a + period`` old, so the limit is ``a + period / 2``.  Commands at
    another rate (or sent on change) are held for ever: None.

    Examples
    --------
    >>> hold_limit([3, 13, 23, 33, 43], 10, 10)   # commands 7 ns before each grid instant
    12
    >>> hold_limit([3, 50, 51, 90], 10, 10) is None
    True
    """
    t = np.unique(np.asarray(u_times, dtype=np.int64))
    if t.size < 3:
        return None
    if abs(median_period(t) - period) > 0.02 * period:
        return None
    ang = 2 * np.pi * (((t0 - t) % period) / period)
    a = float(np.angle(np.mean(np.exp(1j * ang)))) % (2 * np.pi)
    return round(a / (2 * np.pi) * period + period / 2)
