"""u and y from recordings of other programs: MCAP message paths or CSV columns, resampled.

:func:`read_mcap_series` reads two message paths (``--u``, ``--y``; see
:mod:`online_wiener.messagepath`) from any MCAP file (ROS 2 bags, Foxglove/JSON
logs, protobuf; :mod:`online_wiener.decoders`), decoding only the selected
topics, and puts both on one uniform grid with the streaming
:class:`~online_wiener.resample.Resampler`; :func:`read_csv_series` does the
same for a CSV file with a time column.  The result, a :class:`Series`, holds
the grid samples, where the lag buffers restart (gaps), and every counter of
the decisions taken.

Time of a message (``time``):

* ``"auto"`` (default): its ``header.stamp`` when the message has one (ROS
  ``sec``/``nanosec``, ROS 1 ``secs``/``nsecs``, protobuf ``seconds``/``nanos``,
  or a number of seconds), else the MCAP log time;
* ``"header"``, ``"log"``, ``"publish"``: that time (``header`` is an error for a
  message without one);
* any other text: a field of the message (``time``, ``meta.t``), a number of
  seconds or a stamp as above.

Per message, after the first one of a topic: a message that cannot be decoded
or misses the field is counted (``u_unreadable``/``y_unreadable``) and skipped.
The first message of a topic must be readable: a wrong path is an error of one
line naming the path, never a count.
"""

from __future__ import annotations

import csv
import math
import numbers
import os
import re
from array import array
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np
from mcap.reader import make_reader

from .data import open_csv
from .decoders import DecoderSet, FastPathMiss, cdr_fast_reader, ros_name
from .errors import DataError
from .mcap_io import PlantData, Recording
from .messagepath import MessagePath
from .mcap_scan import McapScan
from .resample import COUNTERS, PeriodEstimate, Resampler, hold_limit

__all__ = ["HEADER_STAMP", "Series", "read_mcap_series", "read_csv_series", "stamp_ns", "TIME_MODES", "period_ns"]

TIME_MODES = ("auto", "header", "log", "publish")
#: Intervals of y used for the median period (bounded memory on long files).
_PERIOD_SAMPLES = 1 << 16
_STAMP_PAIRS = (("sec", "nanosec"), ("secs", "nsecs"), ("seconds", "nanos"), ("sec", "nsec"))
#: Where a message keeps its own time stamp (ROS, and JSON/protobuf messages shaped like them).
HEADER_STAMP = MessagePath("", ("header", "stamp"))


def stamp_ns(v: Any) -> int | None:
    """A time stamp as integer ns: a number of seconds, or a ``{sec, nanosec}``-like structure; else None.

    Examples
    --------
    >>> stamp_ns({"sec": 2, "nanosec": 5}), stamp_ns(1.5), stamp_ns("x")
    (2000000005, 1500000000, None)
    """
    t = type(v)
    if t is float or t is int:
        return round(v * 1e9) if math.isfinite(v) else None
    if t is dict:
        get: Callable[[str], Any] = v.get
    elif v is None or isinstance(v, (bool, str, bytes, list, tuple)):
        return None
    elif isinstance(v, numbers.Real):  # numpy and other number types
        f = float(v)
        return round(f * 1e9) if math.isfinite(f) else None
    else:  # a message object (rosbags/mcap-ros2 dataclass, protobuf Timestamp)
        get = lambda k: getattr(v, k, None)  # noqa: E731
    for s, n in _STAMP_PAIRS:
        sv, nv = get(s), get(n)
        if sv is None or nv is None:
            continue
        if (type(sv) is int and type(nv) is int) or (
                isinstance(sv, numbers.Integral) and isinstance(nv, numbers.Integral) and not isinstance(sv, bool)):
            return int(sv) * 1_000_000_000 + int(nv)
    return None


def period_ns(seconds: float) -> int:
    """``--period S`` as integer ns (> 0, finite)."""
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise DataError(f"--period must be a finite number of seconds > 0, got {seconds!r}")
    return max(2, round(seconds * 1e9))


@dataclass
class Series:
    """u and y on a uniform grid, with the decisions taken to put them there.

    ``t`` (int64 ns), ``u``, ``y`` hold the emitted grid samples; ``k`` their grid
    index (a missing index is a gap); ``segment_starts`` the positions where the
    lag buffers restart.
    """

    source: str
    u_name: str
    y_name: str
    k: np.ndarray
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    segment_starts: list[int]
    period: int
    period_from: str
    time_from: dict[str, str]
    counts: dict[str, int]
    truncated: str | None = None
    messages: dict[str, int] = field(default_factory=dict)
    hold: int | None = None

    @property
    def n(self) -> int:
        return int(self.t.size)

    def summary(self) -> dict[str, Any]:
        """The resampling decisions as a JSON object (``--json`` output key ``resampling``)."""
        return {"source": self.source, "u": self.u_name, "y": self.y_name, "period_s": self.period / 1e9,
                "period_from": self.period_from,
                "hold_s": None if self.hold is None else self.hold / 1e9, "time": dict(self.time_from), "messages": dict(self.messages),
                "t0_ns": int(self.t[0]) if self.n else None, **self.counts, "truncated": self.truncated}

    def lines(self) -> list[str]:
        """The decisions as text, one line each (printed by the CLI)."""
        c = self.counts
        head = (f"resampled u = {self.u_name} (time: {self.time_from['u']}), y = {self.y_name} "
                f"(time: {self.time_from['y']}) at period {self.period / 1e9:.9g} s ({self.period_from}); u held "
                + ("for ever (not one command per period)" if self.hold is None else
                   f"at most {self.hold / 1e9:.6g} s (one command per period: a lost one is a gap)"))
        body = f"{c['samples']} samples, {c['gaps']} gaps ({c['gap_samples']} grid samples left out)"
        rest = [f"{v} {k.replace('_', ' ')}" for k, v in c.items() if v and k not in ("samples", "gaps", "gap_samples")]
        out = [head, body + ("; " + ", ".join(rest) if rest else "")]
        if self.truncated:
            out.append(f"warning: {self.source} is incomplete: {self.truncated}")
        return out

    def require(self, n: int, what: str) -> None:
        """DataError unless at least ``n`` samples (``what`` says who needs them)."""
        if self.n < n:
            raise DataError(f"{self.source}: {self.n} resampled samples of {self.u_name} / {self.y_name}, "
                            f"fewer than the {n} {what}")

    def recording(self, plant: str) -> Any:
        """The series as a :class:`~online_wiener.mcap_io.Recording` of one plant (seq = grid index), for replay."""
        pd = PlantData(plant=plant, seq=self.k.astype(np.int64), t=self.t.astype(np.int64), u=self.u, y=self.y,
                       estimates=[], counts={}, segment_starts=list(self.segment_starts))
        return Recording(path=self.source, plants={plant: pd}, metadata=None, orders=None, options=None,
                         prefix=None, truncated=self.truncated is not None, stopped_at=self.truncated,
                         library="", message_count=sum(self.messages.values()))


class _Collector:
    """Pulls the grid samples out of a resampler into compact arrays."""

    def __init__(self, res: Resampler) -> None:
        self.res = res
        self.k, self.t = array("q"), array("q")
        self.u, self.y = array("d"), array("d")
        self.starts: list[int] = []

    def take(self) -> None:
        out = self.res._out
        while out:
            s = out.popleft()
            if s.restart:
                self.starts.append(len(self.t))
            self.k.append(s.k)
            self.t.append(s.t)
            self.u.append(s.u)
            self.y.append(s.y)


# ------------------------------------------------------------------- MCAP
class _Topic:
    """Reads the selected values and the time of the messages of one topic."""

    def __init__(self, topic: str, roles: list[tuple[str, MessagePath]], time: str) -> None:
        self.topic = topic
        self.roles = roles
        self.mode = time
        self.time_path = None if time in TIME_MODES else MessagePath(topic, MessagePath.parse('"t".' + time).fields)
        self.readers: dict[int, Callable[[bytes, int, int], tuple[int, list[float]] | None]] = {}
        self.first = True
        self.time_from = time

    def label(self) -> str:
        return self.time_from

    def _time(self, msg: Any, log_time: int, pub_time: int) -> int:
        mode = self.mode
        if mode == "log":
            return log_time
        if mode == "publish":
            return pub_time
        if mode in ("auto", "header"):
            try:
                t = stamp_ns(HEADER_STAMP.get(msg))
            except DataError:
                t = None
            if t is not None:
                if self.first:
                    self.time_from = "header.stamp"
                    self.mode = "header"
                return t
            if mode == "header":
                raise DataError(f"{self.roles[0][1]}: the message has no header.stamp (use --time log)")
            self.time_from, self.mode = "log time", "log"
            return log_time
        assert self.time_path is not None
        t = stamp_ns(self.time_path.get(msg))
        if t is None:
            raise DataError(f"{self.time_path}: not a time (a number of seconds or a sec/nanosec stamp)")
        self.time_from = f"field {self.mode}"
        return t

    def general(self, decode: Callable[[bytes], Any]) -> Callable[..., tuple[int, list[float]]]:
        """``read(buf, start, end, log_time, pub_time) -> (t, values)`` through the decoder."""
        roles = self.roles

        def read(buf: bytes, start: int, end: int, log_time: int, pub_time: int) -> tuple[int, list[float]]:
            msg = decode(buf[start:end])
            t = self._time(msg, log_time, pub_time)
            return t, [p.extract(msg) for _, p in roles]
        return read

    def fast(self, store: Any, typename: str, general: Callable) -> Callable | None:
        """The CDR fast path (values and, for header time, the stamp), same signature as :meth:`general`, or None."""
        if self.mode not in ("header", "log", "publish"):
            return None  # auto: the first message decides, through the general decoder
        leaves = [p.fields for _, p in self.roles]
        header = self.mode == "header"
        if header:
            leaves += [("header", "stamp", "sec"), ("header", "stamp", "nanosec")]
        fn = cdr_fast_reader(store, typename, leaves)
        if fn is None:
            return None
        nv = len(self.roles)
        log = self.mode == "log"

        def read(buf: bytes, start: int, end: int, log_time: int, pub_time: int) -> tuple[int, list[float]]:
            try:
                vals = fn(buf, start, end)
            except FastPathMiss:
                return general(buf, start, end, log_time, pub_time)
            if header:
                return vals[nv] * 1_000_000_000 + vals[nv + 1], [float(v) for v in vals[:nv]]
            return (log_time if log else pub_time), [float(v) for v in vals[:nv]]
        return read


def _check_paths(u: str | MessagePath, y: str | MessagePath) -> tuple[MessagePath, MessagePath]:
    up = u if isinstance(u, MessagePath) else MessagePath.parse(u)
    yp = y if isinstance(y, MessagePath) else MessagePath.parse(y)
    return up, yp


def _summary_topics(path: str) -> tuple[set[str], dict[str, int]] | None:
    """The topics of the summary section and the message count per topic (when the statistics give them);
    None when the file has no summary."""
    try:
        with open(path, "rb") as f:
            summ = make_reader(f).get_summary()
    except Exception:  # no or unreadable summary: the scan finds the channels
        return None
    if summ is None or not summ.channels:
        return None
    topics = {ch.topic for ch in summ.channels.values()}
    counts: dict[str, int] = {}
    stats = summ.statistics
    if stats is not None and stats.channel_message_counts:
        for cid, ch in summ.channels.items():
            counts[ch.topic] = counts.get(ch.topic, 0) + int(stats.channel_message_counts.get(cid, 0))
    return topics, counts


def _no_topic(path: str, p: MessagePath, topics: Iterable[str]) -> DataError:
    names = sorted(set(topics))
    shown = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
    return DataError(f"{p}: no topic {p.topic!r} in {path} (topics: {shown or 'none'})")


class _McapReader:
    """Reads the u and y values with their times from an MCAP file, one message at a time."""

    def __init__(self, path: str, u: MessagePath, y: MessagePath, time: str) -> None:
        self.path = path
        self.u, self.y = u, y
        self.time = time
        known = _summary_topics(path)
        self.expected: dict[str, int] = {}  # messages per topic, from the summary's statistics
        if known is not None:
            for p in (u, y):
                if p.topic not in known[0]:
                    raise _no_topic(path, p, known[0])
            self.expected = known[1]
        self.messages = {"u": 0, "y": 0}
        self._pending_end: str | None = None
        self.truncated: str | None = None
        self.time_from: dict[str, str] = {}
        self.unreadable = {"u": 0, "y": 0}

    def run(self, push: dict[str, Callable[[int, float], Any]], after: Callable[[], Any] | None = None,
            stop: Callable[[], bool] | None = None, ends: dict[str, Callable[[], Any]] | None = None) -> None:
        """Read the streams of ``push`` (``"u"``, ``"y"``): ``push[role](t, value)`` per value in file order.

        ``after()`` is called after each message, ``stop()`` ends the read early
        when it returns true (then the end-of-file checks are skipped);
        ``ends[role]()`` as soon as the last message of the role's topic was
        read (known from the summary's statistics; a stream that ends early
        then no longer holds the other one back in the resampler).
        """
        roles = tuple(r for r in ("u", "y") if r in push)
        paths = {"u": self.u, "y": self.y}
        by_topic: dict[str, _Topic] = {}
        for role in roles:
            p = paths[role]
            by_topic.setdefault(p.topic, _Topic(p.topic, [], self.time)).roles.append((role, p))
        decoders = DecoderSet()
        scan = McapScan(self.path, select=lambda ch: ch.topic in by_topic)
        pushes = {topic: [push[r] for r, _ in tp.roles] for topic, tp in by_topic.items()}
        unreadable = {"u": 0, "y": 0}
        ready: dict[int, tuple[Callable, Callable, Callable | None]] = {}  # channel -> read, push u/y
        left = {topic: self.expected[topic] for topic in by_topic if ends and topic in self.expected}
        for ch, log_time, pub_time, buf, start, end in scan.in_place():
            if left and ch.topic in left:
                left[ch.topic] -= 1
                if left[ch.topic] == 0:  # handled after this message: its value is pushed first
                    del left[ch.topic]
                    self._pending_end = ch.topic
            c = ready.get(ch.id)
            if c is None:
                tp = by_topic[ch.topic]
                fns = pushes[ch.topic]
                if tp.first:
                    try:
                        t, vals = tp.general(self._decode(ch, scan, decoders))(buf, start, end, log_time, pub_time)
                    except DataError:
                        raise
                    except Exception as exc:  # the decoder's own error types
                        raise DataError(f"{tp.roles[0][1]}: the first message of topic {tp.topic!r} cannot be "
                                        f"decoded ({type(exc).__name__}: {exc})") from None
                    tp.first = False
                    ready[ch.id] = (self._reader(tp, ch, scan, decoders), fns[0], fns[1] if len(fns) > 1 else None)
                    for fn, v in zip(fns, vals):
                        fn(t, v)
                    if self._pending_end is not None:
                        self._end(by_topic, ends)
                    if after is not None:
                        after()
                    continue
                c = ready[ch.id] = (self._reader(tp, ch, scan, decoders), fns[0], fns[1] if len(fns) > 1 else None)
            read, f0, f1 = c
            try:
                t, vals = read(buf, start, end, log_time, pub_time)
            except Exception:  # a malformed message after good ones: counted, skipped
                for r, _ in by_topic[ch.topic].roles:
                    unreadable[r] += 1
                if self._pending_end is not None:
                    self._end(by_topic, ends)
                continue
            f0(t, vals[0])
            if f1 is not None:
                f1(t, vals[1])
            if self._pending_end is not None:
                self._end(by_topic, ends)
            if after is not None:
                after()
            if stop is not None and stop():
                return
        seen = {ch.topic for ch in scan.channels.values()}
        for role in roles:
            p = paths[role]
            if p.topic not in seen:
                raise _no_topic(self.path, p, seen)
        for tp in by_topic.values():
            if tp.first:
                raise DataError(f"{tp.roles[0][1]}: topic {tp.topic!r} has no messages in {self.path}")
            for role, _ in tp.roles:
                self.time_from[role] = tp.label()
        for ch_id, ch in scan.channels.items():
            if ch.topic in by_topic:
                for role, _ in by_topic[ch.topic].roles:
                    self.messages[role] += scan.counts[ch_id]
        self.unreadable = unreadable
        self.truncated = scan.stopped_at

    def _end(self, by_topic: dict[str, "_Topic"], ends: dict[str, Callable[[], Any]] | None) -> None:
        topic, self._pending_end = self._pending_end, None
        for role, _ in by_topic[topic].roles:
            if ends and role in ends:
                ends[role]()

    def _decode(self, ch: Any, scan: McapScan, decoders: DecoderSet) -> Callable[[bytes], Any]:
        return decoders.decoder_for(scan.schemas.get(ch.schema_id), ch.message_encoding, ch.topic)

    def _reader(self, tp: _Topic, ch: Any, scan: McapScan, decoders: DecoderSet) -> Callable:
        general = tp.general(self._decode(ch, scan, decoders))
        read = general
        schema = scan.schemas.get(ch.schema_id)
        if (ch.message_encoding or "").lower() == "cdr" and schema is not None and not tp.first:
            fast = tp.fast(decoders.ros().store, ros_name(schema.name), general)
            if fast is not None:
                read = fast
        tp.readers[ch.id] = read
        return read


def read_mcap_series(
    path: str | os.PathLike[str],
    u: str | MessagePath,
    y: str | MessagePath,
    *,
    time: str = "auto",
    period: int | None = None,
    interpolate: bool = False,
    hold: int | str | None = "auto",
    u_offset: int = 0,
    sink: Callable[[Resampler], None] | None = None,
) -> Series:
    """Read message paths ``u`` and ``y`` from an MCAP file and resample them (see the module docstring).

    Parameters
    ----------
    path : str or path-like
        Any MCAP file.
    u, y : str or MessagePath
        Message paths (``/plant/cmd.data``); they may name the same topic.
    time : str
        ``auto``, ``header``, ``log``, ``publish`` or a field (module docstring).
    period : int, optional
        Grid period in ns; default: the median interval of y (a first pass
        over the y topic, refined over its span, see
        :func:`~online_wiener.resample.PeriodEstimate`).
    interpolate : bool
        y by linear interpolation (:class:`~online_wiener.resample.Resampler`).
    hold : "auto", int or None
        Oldest command in force (ns, the resampler's ``max_hold``); ``"auto"``:
        :func:`~online_wiener.resample.hold_limit` (a lost command of a
        periodic command stream is a gap); None: hold for ever.
    u_offset : int
        Added to every command time (ns) before resampling: a negative offset
        puts a command published just after the measurement it answers in
        force at that measurement (the off-by-one of :mod:`online_wiener.resample`).
    sink : callable, optional
        Called with the resampler after each message instead of collecting
        the samples into arrays (the series then holds no samples): streaming
        use with bounded memory, e.g. into an online identifier.

    Raises
    ------
    DataError
        A bad path, unknown topic or field, a non-numeric field, an
        unsupported encoding of a selected topic, no y after the first u (no
        overlap in time).
    RecordingError
        Not an MCAP file.
    """
    path = os.fspath(path)
    up, yp = _check_paths(u, y)
    if time not in TIME_MODES and not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*|\[-?[0-9]+\])*", time):
        raise DataError(f"--time {time!r}: expected header, log, publish or a field such as time or meta.t")
    def shifted(push: Callable[[int, float], Any]) -> Callable[[int, float], Any]:
        return push if not u_offset else (lambda t, v: push(t + u_offset, v))

    def run(push: dict[str, Callable[[int, float], Any]], stop: Callable[[], bool] | None) -> None:
        _McapReader(path, up, yp, time).run({k: shifted(f) if k == "u" else f for k, f in push.items()}, stop=stop)

    period, period_from, max_hold = _first_pass(run, period, hold)
    reader = _McapReader(path, up, yp, time)
    res = Resampler(period, interpolate=interpolate, max_hold=max_hold)
    col = _Collector(res)
    out = res._out
    take = col.take if sink is None else (lambda: sink(res))

    def after() -> None:
        if out:
            take()
    reader.run({"u": shifted(res.push_u), "y": res.push_y}, after, ends={"u": res.end_u, "y": res.end_y})
    res.close()
    take()
    return _series(path, str(up), str(yp), col, res, period_from, reader.time_from,
                   {"u": reader.messages["u"], "y": reader.messages["y"]},
                   {"u_unreadable": reader.unreadable["u"], "y_unreadable": reader.unreadable["y"]},
                   reader.truncated)


def _first_pass(run: Callable[..., None], period: int | None, hold: int | str | None) -> tuple[int, str, int | None]:
    """The period (given, or :class:`PeriodEstimate` of y) and the command hold limit (:func:`hold_limit`).

    ``run(push, stop)`` reads the streams (see :meth:`_McapReader.run`).  Memory:
    the first ``_PERIOD_SAMPLES`` times of each stream.  A given period needs
    only those: the read stops there (and y alone when the hold is not auto).
    """
    if period is not None and hold != "auto":
        return period, "given", None if hold is None else int(hold)
    est = PeriodEstimate(_PERIOD_SAMPLES)
    heads: tuple[list[int], list[int]] = ([], [])
    cap = _PERIOD_SAMPLES

    def push_u(t: int, _v: float) -> None:
        if len(heads[0]) < cap:
            heads[0].append(t)

    def push_y(t: int, _v: float) -> None:
        if period is None:
            est.push(t)
        if len(heads[1]) < cap:
            heads[1].append(t)

    if period is None:
        run({"y": push_y}, None)  # every y: the period over the whole span
    elif hold == "auto":
        run({"y": push_y}, lambda: len(heads[1]) >= cap)
    if hold == "auto":
        run({"u": push_u}, lambda: len(heads[0]) >= cap)
    if period is None:
        period, period_from = est.result(), "median interval of y"
    else:
        period_from = "given"
    if hold != "auto":
        return period, period_from, None if hold is None else int(hold)
    u_head, y_head = heads
    if not u_head or not y_head:
        return period, period_from, None
    first_u = min(u_head)
    later = [t for t in y_head if t >= first_u]
    return period, period_from, (hold_limit(u_head, min(later), period) if later else None)


def _series(source: str, u_name: str, y_name: str, col: _Collector, res: Resampler, period_from: str,
            time_from: dict[str, str], messages: dict[str, int], extra: dict[str, int],
            truncated: str | None) -> Series:
    if not res.started:
        raise DataError(f"{source}: no overlap in time: no {y_name} at or after the first {u_name}")
    if not res.counts["samples"]:
        raise DataError(f"{source}: no overlap in time: no {y_name} with a {u_name} in force "
                        f"({res.counts['gap_samples']} grid instants, {res.counts['u_stale']} with a stale command)")
    counts = {k: res.counts[k] for k in COUNTERS}
    counts.update(extra)
    return Series(source=source, u_name=u_name, y_name=y_name,
                  k=np.frombuffer(col.k, dtype=np.int64), t=np.frombuffer(col.t, dtype=np.int64),
                  u=np.frombuffer(col.u, dtype=float), y=np.frombuffer(col.y, dtype=float),  # views, no copy
                  segment_starts=col.starts, period=res.period, period_from=period_from, time_from=time_from,
                  counts=counts, truncated=truncated, messages=messages, hold=res.max_hold)


# -------------------------------------------------------------------- CSV
def read_csv_series(
    path: str | os.PathLike[str],
    u: str = "u",
    y: str = "y",
    time: str = "t",
    *,
    period: int | None = None,
    interpolate: bool = False,
    hold: int | str | None = "auto",
    u_offset: int = 0,
) -> Series:
    """Columns ``u`` and ``y`` of a CSV file with a time column (seconds), resampled like an MCAP file.

    An empty cell means no sample of that stream in that row (loggers of
    asynchronous streams write such rows); a cell that is not a number is a
    DataError naming the row and the column; NaN/inf are counted and dropped.
    """
    path = os.fspath(path)
    rows: list[tuple[int, float | None, float | None]] = []
    with open_csv(path, (u, y, time)) as (header, reader):
        iu, iy, it = header.index(u), header.index(y), header.index(time)
        row_no = 1
        try:
            for row_no, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    continue

                def cell(i: int, name: str, row: list[str] = row, row_no: int = row_no) -> float | None:
                    text = row[i].strip() if i < len(row) else ""
                    if not text:
                        return None
                    try:
                        return float(text)
                    except ValueError:
                        raise DataError(f"{path}: row {row_no}: column {name} is not a number: {text!r}") from None

                tv = cell(it, time)
                if tv is None or not math.isfinite(tv):
                    raise DataError(f"{path}: row {row_no}: column {time} (time) is empty or not finite")
                rows.append((round(tv * 1e9), cell(iu, u), cell(iy, y)))
        except (csv.Error, UnicodeDecodeError) as exc:
            raise DataError(f"{path}: row {row_no + 1}: unreadable ({exc})") from None
    if not rows:
        raise DataError(f"{path}: no samples after the header")
    rows.sort(key=lambda r: r[0])  # a CSV is one table: its rows in time order
    ordered = ([(1, t, 0.0) for t, _, yv in rows if yv is not None]
               + [(0, t + u_offset, 0.0) for t, uv, _ in rows if uv is not None])
    if not any(s == 1 for s, _, _ in ordered):
        raise DataError(f"{path}: column {y} holds no values")
    def run(push: dict[str, Callable[[int, float], Any]], stop: Callable[[], bool] | None) -> None:
        for st, t, v in ordered:
            fn = push.get("y" if st else "u")
            if fn is not None:
                fn(t, v)
                if stop is not None and stop():
                    return

    period, period_from, max_hold = _first_pass(run, period, hold)
    res = Resampler(period, interpolate=interpolate, max_hold=max_hold, max_pending=max(1 << 16, len(rows) + 1))
    col = _Collector(res)
    nu = ny = 0
    for t, uv, yv in rows:
        if uv is not None:
            nu += 1
            res.push_u(t + u_offset, uv)
        if yv is not None:
            ny += 1
            res.push_y(t, yv)
        col.take()
    res.close()
    col.take()
    return _series(path, u, y, col, res, period_from, {"u": f"column {time}", "y": f"column {time}"},
                   {"u": nu, "y": ny}, {}, None)
