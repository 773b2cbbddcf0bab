"""Live streams of other programs: ``serve --u SPEC --y SPEC``, paired by time on a uniform grid.

A stream is named by a **spec**:

* ``ros2:/topic.field.path`` -- a ROS 2 topic over rmw_zenoh (:mod:`online_wiener.rmw_zenoh`):
  the service subscribes to :func:`~online_wiener.rmw_zenoh.subscription_key` (the type
  hash unpinned), reads the type name from each received key and decodes the CDR payload
  with rosbags' type store (the standard message packages, plus the ``.msg`` files given
  with ``--msg-file``);
* ``KEYEXPR.field.path`` -- JSON payloads on a Zenoh key expression, with any field names.

The field path is a Foxglove message path (:class:`~online_wiener.messagepath.MessagePath`).
The **time** of a message is its ``header.stamp`` when it has one, else the source
timestamp of its rmw_zenoh attachment, else its arrival time (the system clock when the
worker takes it).  The two streams go through the streaming
:class:`~online_wiener.resample.Resampler` -- the convention of ``identify``/``replay
--u/--y`` for recordings: zero-order hold for u, the measurement nearest each grid instant
within half a period for y, gaps where either is missing -- and :class:`TimedAligner` hands
the grid samples to the service as aligned pairs with ``seq`` = the grid index, so the
service feeds, records and publishes them as it does pairs aligned by ``seq``, and a replay
of the recording reproduces the live estimates.

Bounded wait: a grid instant is decided when both streams have reached past it.  When one
stream has samples beyond the other's latest for ``max_wait`` seconds (wall clock) while the
other sends nothing, the lagging stream is taken as known up to the leading one's latest time
(:meth:`~online_wiener.resample.Resampler.hold_u_until`, ``hold_y_until``): the command in
force is held, missing measurements are gaps.  Counted in ``waits``; a message that comes
after its instants were decided is counted in ``late`` and dropped.

Lost commands (``hold``): ``auto`` decides the hold limit from the first
:data:`HOLD_PROBE` commands (:func:`~online_wiener.resample.hold_limit`: commands once per
period are stale after their phase plus half a period; others are held for ever); the
samples are buffered until then.  ``inf`` holds for ever, a number of seconds sets it.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from typing import Any, Sequence

import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError

from ..alignment import Gap
from ..errors import ConfigError, DataError
from ..foreign import HEADER_STAMP, stamp_ns
from ..messagepath import MessagePath
from ..resample import COUNTERS as RESAMPLE_COUNTERS
from ..resample import Resampler, hold_limit
from ..rmw_zenoh import AttachmentError, Ros2KeyError, decode_attachment, parse_topic_key, subscription_key
from ..transport import RingInbox

__all__ = ["StreamSpec", "MessageDecoder", "TimedAligner", "TimedInbox", "message_time", "TIME_SOURCES", "HOLD_PROBE", "parse_hold"]

ROS2_SCHEME = "ros2:"
#: Where the time of a message came from (the ``time_sources`` counters of the status).
TIME_SOURCES = ("header", "attachment", "arrival")
#: Commands seen before the hold limit is decided (``hold auto``).
HOLD_PROBE = 64


@dataclass(frozen=True)
class StreamSpec:
    """One live stream: ``ros2`` or ``json``, the Zenoh key expression to subscribe to, the field path."""

    text: str
    kind: str
    key: str
    path: MessagePath

    @classmethod
    def parse(cls, text: str, domain: int) -> "StreamSpec":
        """Parse ``ros2:/topic.field`` or ``KEYEXPR.field``; ConfigError with one line otherwise.

        Examples
        --------
        >>> StreamSpec.parse("ros2:/plant/state.point.x", 0).key
        '0/plant/state/*/*'
        >>> StreamSpec.parse("lab/rig1/io.meas.y", 0).path.fields
        ('meas', 'y')
        """
        if not isinstance(text, str):
            raise ConfigError(f"stream {text!r}: expected ros2:/topic.field or KEYEXPR.field")
        ros = text.startswith(ROS2_SCHEME)
        body = text[len(ROS2_SCHEME):] if ros else text
        try:
            path = MessagePath.parse(body)
        except DataError as exc:
            raise ConfigError(f"stream {text!r}: {exc}") from None
        if not path.fields:
            raise ConfigError(f"stream {text!r}: no field (e.g. {body}.data)")
        if ros:
            try:
                key = subscription_key(domain, path.topic)
            except (Ros2KeyError, ConfigError) as exc:
                raise ConfigError(f"stream {text!r}: {exc}") from None
            return cls(text, "ros2", key, path)
        topic = path.topic
        if not topic or topic.startswith("/") or topic.endswith("/") or "//" in topic or any(c in topic for c in " ?#"):
            raise ConfigError(f"stream {text!r}: {topic!r} is not a Zenoh key expression "
                              "(for a ROS 2 topic write ros2:/topic.field)")
        return cls(text, "json", topic, path)


def _msg_type_name(path: str) -> str:
    """``.../<pkg>/msg/<Type>.msg`` -> ``pkg/msg/Type``."""
    parts = os.path.normpath(os.path.abspath(path)).split(os.sep)
    name, ext = os.path.splitext(parts[-1])
    if ext != ".msg" or len(parts) < 3 or parts[-2] != "msg" or not parts[-3]:
        raise ConfigError(f"--msg-file {path}: expected a file <package>/msg/<Type>.msg")
    return f"{parts[-3]}/msg/{name}"


class MessageDecoder:
    """Decodes the messages of the live streams: ROS 2 CDR by the type in the key, or JSON.

    Parameters
    ----------
    msg_files : sequence of str
        ``.msg`` definitions of custom types (``<package>/msg/<Type>.msg``).
    """

    def __init__(self, msg_files: Sequence[str] = ()) -> None:
        self.store = get_typestore(Stores.LATEST)
        for path in msg_files:
            name = _msg_type_name(path)
            try:
                with open(path, encoding="utf-8") as f:
                    text = f.read(1 << 20)
                self.store.register(get_types_from_msg(text, name))
            except OSError as exc:
                raise ConfigError(f"--msg-file {path}: {exc.strerror or exc}") from None
            except (TypesysError, UnicodeDecodeError, ValueError) as exc:
                raise ConfigError(f"--msg-file {path}: cannot parse the definition of {name} "
                                  f"({' '.join(str(exc).split())[:160]})") from None
        self._types: dict[str, str] = {}  # received key -> type name

    def decode(self, spec: StreamSpec, key: str, payload: bytes) -> Any:
        """The message; DataError with a reason (``unknown_type``, ``undecodable``) in ``.reason``."""
        if spec.kind == "json":
            try:
                return json.loads(payload)
            except (ValueError, UnicodeDecodeError):
                raise _Reject("not_json") from None
        name = self._types.get(key)
        if name is None:
            try:
                name = parse_topic_key(key).type_name
            except Ros2KeyError:
                raise _Reject("bad_key") from None
            if name not in self.store.fielddefs:
                raise _Reject("unknown_type")
            if len(self._types) < 4096:
                self._types[key] = name
        try:
            return self.store.deserialize_cdr(payload, name)
        except Exception:
            raise _Reject("undecodable") from None


class _Reject(DataError):
    """A message that cannot be used; ``reason`` is its counter name."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def message_time(msg: Any, attachment: Any, arrival: int) -> tuple[int, str]:
    """The time of a message (ns) and its source: ``header.stamp``, else the attachment, else arrival.

    Examples
    --------
    >>> message_time({"header": {"stamp": {"sec": 1, "nanosec": 5}}}, None, 9)
    (1000000005, 'header')
    >>> message_time({"value": 1.0}, None, 9)
    (9, 'arrival')
    """
    try:
        t = stamp_ns(HEADER_STAMP.get(msg))
    except DataError:
        t = None
    if t is not None and t >= 0:
        return t, "header"
    if attachment is not None:
        try:
            ts = decode_attachment(attachment.to_bytes()).source_timestamp
        except AttachmentError:
            ts = -1
        if ts >= 0:
            return ts, "attachment"
    return arrival, "arrival"


def parse_hold(value: Any) -> str | float:
    """``auto``, ``inf`` or a number of seconds > 0 (the ``hold`` option); ConfigError otherwise."""
    if value in ("auto", "inf"):
        return value
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if isinstance(value, bool) or not (v > 0 and v < 1e9):
        raise ConfigError(f"hold must be auto, inf or a number of seconds > 0, got {value!r}")
    return v


class TimedAligner:
    """The service's aligner for two timed streams: a :class:`Resampler` behind the Aligner's interface.

    :meth:`pop` returns what :meth:`online_wiener.alignment.Aligner.pop` returns: pairs
    ``(seq, t, u, t, y)`` with ``seq`` the grid index and ``t`` the grid time, and a
    :class:`~online_wiener.alignment.Gap` before the first pair after missing instants.

    Parameters
    ----------
    period : int
        Grid period (ns).
    max_wait : float
        Seconds a stream with samples beyond the other's latest waits for the other.
    hold : ``"auto"``, ``"inf"`` or seconds
        The oldest command still in force (see the module docstring).
    max_pending : int
        Most samples a stream may run ahead of the other (older ones are dropped,
        counted in ``overflow``).
    """

    def __init__(self, period: int, max_wait: float, hold: str | float = "auto", max_pending: int = 1 << 16) -> None:
        self.period = int(period)
        self.max_wait = float(max_wait)
        self.hold = hold
        self.max_pending = int(max_pending)
        self._res: Resampler | None = None
        self._probe: list[tuple[str, int, float]] = []  # samples before the hold limit is decided
        if hold != "auto":
            self._make(None if hold == "inf" else round(float(hold) * 1e9))
        self._heard = {"u": 0.0, "y": 0.0}  # monotonic time of the latest sample of each stream
        self._pairs = 0
        self.waits = {"u": 0, "y": 0}
        self._late = {"u": 0, "y": 0}
        self.overflow = {"u": 0, "y": 0}
        self.time_sources = {"u": dict.fromkeys(TIME_SOURCES, 0), "y": dict.fromkeys(TIME_SOURCES, 0)}
        self._held = {"u": -1, "y": -1}  # a wait expired: the stream was taken as known up to here
        self._last_k: int | None = None

    def _make(self, max_hold: int | None) -> None:
        self._res = Resampler(self.period, max_hold=max_hold, max_pending=self.max_pending + 1)

    @property
    def max_hold(self) -> int | None:
        """The hold limit in ns (None: for ever; before it is decided: None)."""
        return None if self._res is None else self._res.max_hold

    # ------------------------------------------------------------- input
    def push(self, kind: str, t: int, value: float, now: float) -> None:
        """Add a sample of ``u`` or ``y`` at time ``t`` (ns), received at monotonic ``now``."""
        self._heard[kind] = now
        res = self._res
        if res is None:
            self._probe.append((kind, t, value))
            if sum(1 for k, _, _ in self._probe if k == "u") >= HOLD_PROBE or len(self._probe) >= 8 * HOLD_PROBE:
                self._decide_hold()
            return
        if t <= self._held[kind]:
            self._late[kind] += 1
            return
        if (res.pending_u if kind == "u" else res.pending_y) >= self.max_pending:
            self.overflow[kind] += 1
            return
        (res.push_u if kind == "u" else res.push_y)(t, value)

    def _decide_hold(self) -> None:
        probe, self._probe = self._probe, []
        ut = sorted(t for k, t, _ in probe if k == "u")
        yt = sorted(t for k, t, _ in probe if k == "y")
        t0 = next((t for t in yt if ut and t >= ut[0]), None)
        self._make(hold_limit(ut, t0, self.period) if t0 is not None and len(ut) >= 3 else None)
        for kind, t, v in probe:
            self.push(kind, t, v, self._heard[kind])

    # ------------------------------------------------------------ output
    def pop(self, now: float, force: bool = False) -> list[Any]:
        """The decided grid samples as aligned pairs (and gaps); ``force``: both streams ended."""
        res = self._res
        if res is None:
            if not (force or (self._probe and now - max(self._heard.values()) >= self.max_wait)):
                return []
            self._decide_hold()
            res = self._res
            assert res is not None
        if force:
            res.close()
        else:
            lu, ly = res.last_u, res.last_y
            if lu is not None and ly is not None:
                if ly > lu and now - self._heard["u"] >= self.max_wait and res.pending_y:
                    self.waits["u"] += 1
                    self._held["u"] = ly
                    res.hold_u_until(ly)
                elif lu > ly and now - self._heard["y"] >= self.max_wait and res.pending_u:
                    self.waits["y"] += 1
                    self._held["y"] = lu
                    res.hold_y_until(lu)
        out: list[Any] = []
        for s in res.drain():
            if s.restart:
                first = 0 if self._last_k is None else self._last_k + 1
                out.append(Gap(first, s.k))
            out.append((s.k, s.t, s.u, s.t, s.y))
            self._last_k = s.k
            self._pairs += 1
        return out

    # ---------------------------------------------------------- counters
    @property
    def counts(self) -> dict[str, int]:
        """The resampler's counters (:data:`online_wiener.resample.COUNTERS`)."""
        return dict(self._res.counts) if self._res is not None else dict.fromkeys(RESAMPLE_COUNTERS, 0)

    @property
    def next_seq(self) -> int | None:
        return None if self._last_k is None else self._last_k + 1

    @property
    def pending(self) -> int:
        r = self._res
        return len(self._probe) if r is None else r.pending_u + r.pending_y

    @property
    def pairs(self) -> int:
        return self._pairs

    # the Aligner's counters (alignment.COUNTERS), read by the service's status, as the grid counts them
    @property
    def duplicates(self) -> int:
        c = self.counts
        return c["u_duplicates"] + c["y_duplicates"]

    @property
    def out_of_order(self) -> int:
        c = self.counts
        return c["u_out_of_order"] + c["y_out_of_order"]

    @property
    def late(self) -> int:
        return self._late["u"] + self._late["y"]

    @property
    def unpaired(self) -> int:
        return self.counts["u_superseded"]

    @property
    def gaps(self) -> int:
        return self.counts["gaps"]

    @property
    def gap_samples(self) -> int:
        return self.counts["gap_samples"]

    restarts = 0  # a grid never restarts its numbering

    def status(self) -> dict[str, Any]:
        """The ``time_pairing`` part of the status: period, hold, every decision counted."""
        return {"period_ns": self.period, "max_hold_ns": self.max_hold, "hold": self.hold,
                **self.counts, "waits": dict(self.waits), "late": dict(self._late),
                "overflow": dict(self.overflow), "time_sources": {k: dict(v) for k, v in self.time_sources.items()}}


class TimedInbox(RingInbox):
    """The subscribers of the two live streams, received into Zenoh ring channels (as :class:`Inbox`).

    :meth:`take` gives ``(plant, kinds, (key, payload, attachment))`` items; ``kinds`` is
    ``"u"``, ``"y"`` or ``"uy"`` when both streams are fields of one topic.
    ``payload`` is ``None`` for a message larger than ``max_payload``.
    """

    def __init__(self, session: Any, plant: str, u: StreamSpec, y: StreamSpec, capacity: int,
                 max_payload: int) -> None:
        self.plant = plant
        self._max = int(max_payload)
        self.invalid_names = 0
        self._subs: list[tuple[str, Any]] = []
        streams = [("uy", u.key)] if u.key == y.key else [("u", u.key), ("y", y.key)]
        try:
            for kinds, k in streams:
                self._subs.append((kinds, session.declare_subscriber(k, zenoh.handlers.RingChannel(capacity))))
        except BaseException:
            self.undeclare()
            raise

    def take(self, limit: int = 1024, until: float = float("inf")) -> list[tuple[str, str, Any]]:
        """Up to about ``limit`` waiting messages, the channels in turns of a few messages, never blocking."""
        out: list[tuple[str, str, Any]] = []
        live = [(kinds, sub.try_recv) for kinds, sub in self._subs]
        clock, mx, plant = time.monotonic, self._max, self.plant
        while live and len(out) < limit and (until == float("inf") or clock() <= until):
            for entry in list(live):
                kinds, recv = entry
                for _ in range(8):
                    try:
                        smp = recv()
                    except Exception:
                        smp = None
                    if smp is None:
                        live.remove(entry)
                        break
                    pl = smp.payload
                    out.append((plant, kinds, (str(smp.key_expr), pl.to_bytes() if len(pl) <= mx else None,
                                               smp.attachment)))
        return out

