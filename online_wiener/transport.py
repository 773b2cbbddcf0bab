"""Zenoh transport of the sample/estimate contract: configuration, payloads, alignment.

Key contract (prefix configurable, default ``wiener``):

``<prefix>/<plant>/u``, ``<prefix>/<plant>/y``
    samples, JSON ``{"seq": int, "t": int ns, "value": float}`` or a batch
    ``{"seq": first, "t": ns, "dt": ns, "values": [...]}`` (sample ``k`` of the
    batch has ``seq + k`` and time ``t + k dt``).
``<prefix>/<plant>/estimate``
    the MCAP estimate message (:func:`online_wiener.mcap_io.estimate_message`).
``<prefix>/<plant>/model``, ``<prefix>/<plant>/status``
    queryables: latest model JSON (with ``n``) and the service counters.
``<prefix>/<plant>/alive``
    liveliness token of the service owning the plant.

Sample ``i`` of the system (1) pairs ``u`` and ``y`` with the same ``seq``.
:class:`Aligner` is the bounded reorder buffer that turns the two streams into
pairs in ``seq`` order; its policy:

* **duplicates** -- a ``seq`` already received on the same stream (pending or
  already used) is dropped and counted.
* **start** -- alignment starts at the lowest ``seq`` received before the
  first pair is complete.
* **late** -- a ``seq`` below the next expected one that was skipped by a gap
  (or precedes the start) is dropped and counted.
* **gaps** -- when the next pair stays incomplete while a later complete pair
  waits for ``max_wait`` seconds, or when a sample arrives ``window`` or more
  ahead of the next expected ``seq``, the missing ``seq`` values are skipped: a
  :class:`Gap` event is emitted (the service restarts the identifier's lag
  buffers and keeps the estimates), counted in ``gaps`` and ``gap_samples``.
* **restarts** -- a ``seq`` more than ``window`` *below* the next expected one
  means that the source restarted its numbering: pending samples are dropped
  (counted in ``gap_samples``), a :class:`Gap` with ``restart=True`` is emitted
  and alignment starts again at that ``seq``.

Every Zenoh configuration built here has multicast scouting and gossip off
and, unless told otherwise, loopback endpoints only (:func:`zenoh_config`).
"""

from __future__ import annotations

import copy
import json
import math
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, NamedTuple, Sequence

from .errors import ConfigError, DataError
from .mcap_io import CANONICAL_SAMPLE

__all__ = [
    "DEFAULT_PREFIX",
    "DEFAULT_ENDPOINT",
    "MAX_PAYLOAD_BYTES",
    "MAX_BATCH",
    "PayloadError",
    "Message",
    "parse_payload",
    "batch_payload",
    "Gap",
    "Aligner",
    "BoundedQueue",
    "Inbox",
    "free_port",
    "loopback_endpoint",
    "zenoh_config",
    "open_session",
    "open_router",
    "run_router",
    "ROUTER_PROGRAM",
    "close_session",
    "is_matched",
    "wait_matching",
    "key",
    "republish",
]

DEFAULT_PREFIX = "wiener"
#: Endpoint of the default configuration (a router on this host, loopback only).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: Largest accepted sample payload (bytes); larger messages are rejected unread.
MAX_PAYLOAD_BYTES = 1 << 20
#: Largest accepted number of values in one batch message.
MAX_BATCH = 65536

_INT64 = 1 << 63


# ------------------------------------------------------------------- payloads
class PayloadError(DataError):
    """A sample payload that does not follow the contract.

    ``reason`` is one of ``"oversized"``, ``"not-json"``, ``"not-object"``,
    ``"missing"``, ``"type"``, ``"non-finite"``, ``"range"``.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class Message(NamedTuple):
    """A parsed sample message: ``len(values)`` samples from ``seq`` on, ``dt`` ns apart."""

    seq: int
    t: int
    dt: int
    values: tuple[float, ...]

    def samples(self) -> Iterable[tuple[int, int, float]]:
        """``(seq, t, value)`` of every sample of the message."""
        s, t, dt = self.seq, self.t, self.dt
        return ((s + k, t + k * dt, v) for k, v in enumerate(self.values))


def _bad_constant(name: str) -> float:
    raise PayloadError("non-finite", f"non-finite number {name} (JSON has no NaN/Infinity)")


_decode = json.JSONDecoder(parse_constant=_bad_constant).decode
_canonical = CANONICAL_SAMPLE.fullmatch


def _int_field(d: Mapping[str, Any], name: str, lo: int) -> int:
    if name not in d:
        raise PayloadError("missing", f"missing field {name!r}")
    v = d[name]
    if type(v) is not int:
        raise PayloadError("type", f"field {name!r} must be an integer, got {type(v).__name__}")
    if not (lo <= v < _INT64):
        raise PayloadError("range", f"field {name!r} out of range: {v}")
    return v


def _number(v: Any, name: str) -> float:
    tv = type(v)
    if tv is float:
        if not math.isfinite(v):
            raise PayloadError("non-finite", f"{name} is not finite")
        return v
    if tv is int:
        try:
            return float(v)
        except OverflowError:
            raise PayloadError("non-finite", f"{name} overflows a double") from None
    raise PayloadError("type", f"{name} must be a number, got {tv.__name__}")


def parse_payload(data: bytes | bytearray | memoryview | str, *, max_bytes: int = MAX_PAYLOAD_BYTES,
                  max_values: int = MAX_BATCH) -> Message:
    """Parse and validate one sample message (single or batch).

    ``seq`` must be an integer >= 0, ``t`` an integer >= 0 (ns), ``value``
    a finite number; a batch has an integer ``dt >= 0`` and a non-empty list
    ``values`` of at most ``max_values`` finite numbers.  Booleans are not
    numbers.  Unknown fields are ignored.

    Raises
    ------
    PayloadError
        With ``reason`` naming the violation.

    Examples
    --------
    >>> parse_payload(b'{"seq": 4, "t": 1000, "value": 0.5}')
    Message(seq=4, t=1000, dt=0, values=(0.5,))
    >>> list(parse_payload(b'{"seq": 0, "t": 0, "dt": 10, "values": [1, 2.5]}').samples())
    [(0, 0, 1.0), (1, 10, 2.5)]
    >>> parse_payload(b'{"seq": 1, "t": 0, "value": NaN}')
    Traceback (most recent call last):
    ...
    online_wiener.transport.PayloadError: non-finite number NaN (JSON has no NaN/Infinity)
    """
    if len(data) > max_bytes:
        raise PayloadError("oversized", f"payload of {len(data)} bytes exceeds {max_bytes}")
    g = _canonical(data) if type(data) is bytes else None
    if g is not None:  # fast path: a valid single-sample message as sample_payload writes it
        seq, t, v = int(g[1]), int(g[2]), float(g[3])
        if seq < _INT64 and 0 <= t < _INT64 and v - v == 0.0:
            return Message(seq, t, 0, (v,))
    try:
        text = data if isinstance(data, str) else bytes(data).decode("utf-8")
        d = _decode(text)
    except PayloadError:
        raise
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise PayloadError("not-json", f"not JSON: {str(exc)[:60]}") from None
    if type(d) is dict and "values" not in d:  # fast path of a valid single-sample message
        seq, t, v = d.get("seq"), d.get("t"), d.get("value")
        if (type(seq) is int and type(t) is int and type(v) is float and 0 <= seq < _INT64
                and 0 <= t < _INT64 and v - v == 0.0):
            return Message(seq, t, 0, (v,))
    if not isinstance(d, dict):
        raise PayloadError("not-object", f"a sample message is a JSON object, got {type(d).__name__}")
    seq = _int_field(d, "seq", 0)
    t = _int_field(d, "t", 0)
    if "values" in d:
        if "value" in d:
            raise PayloadError("type", "a message has either 'value' or 'values', not both")
        dt = _int_field(d, "dt", 0)
        vals = d["values"]
        if type(vals) is not list:
            raise PayloadError("type", f"field 'values' must be a list, got {type(vals).__name__}")
        if not vals:
            raise PayloadError("range", "field 'values' is empty")
        if len(vals) > max_values:
            raise PayloadError("oversized", f"batch of {len(vals)} values exceeds {max_values}")
        if seq + len(vals) > _INT64 or t + len(vals) * dt >= _INT64:
            raise PayloadError("range", "batch runs past the 64-bit seq/t range")
        out = []
        for k, v in enumerate(vals):
            out.append(_number(v, f"values[{k}]"))
        return Message(seq, t, dt, tuple(out))
    if "value" not in d:
        raise PayloadError("missing", "missing field 'value' (or 'values' for a batch)")
    return Message(seq, t, 0, (_number(d["value"], "value"),))


def batch_payload(seq: int, t: int, dt: int, values: Sequence[float]) -> bytes:
    """Encode a batch message (floats in shortest round-trip form).

    Examples
    --------
    >>> batch_payload(10, 0, 1000, [0.5, -1.0])
    b'{"seq":10,"t":0,"dt":1000,"values":[0.5,-1.0]}'
    """
    vals = ",".join(repr(float(v)) for v in values)
    return f'{{"seq":{int(seq)},"t":{int(t)},"dt":{int(dt)},"values":[{vals}]}}'.encode()


# ------------------------------------------------------------------ alignment
@dataclass(frozen=True, slots=True)
class Gap:
    """Samples ``first .. resume-1`` are missing; alignment resumes at ``resume``.

    ``restart`` is true when the source restarted its numbering (``resume`` is
    then below ``first``).
    """

    first: int
    resume: int
    restart: bool = False


class Aligner:
    """Bounded reorder buffer pairing the ``u`` and ``y`` streams of one plant by ``seq``.

    Parameters
    ----------
    window : int
        Largest distance (in ``seq``) between the next expected sample and a
        buffered one; bounds the memory to ``2 window`` samples.
    max_wait : float
        Seconds an incomplete next pair may hold back a later complete pair
        before the missing samples are declared lost (a gap).

    :meth:`push` takes samples in any order, :meth:`pop` returns the events in
    ``seq`` order: a pair ``(seq, t_u, u, t_y, y)`` or a :class:`Gap`.  The
    policy is in the module docstring; the counters are attributes
    (``duplicates``, ``late``, ``gaps``, ``gap_samples``, ``restarts``,
    ``pairs``).

    Examples
    --------
    >>> al = Aligner(window=8, max_wait=0.1)
    >>> for kind, seq in [("u", 0), ("y", 1), ("y", 0), ("u", 1), ("u", 1)]:
    ...     _ = al.push(kind, seq, 0, float(seq), now=0.0)
    >>> [e[0] for e in al.pop(now=0.0)], al.duplicates
    ([0, 1], 1)
    >>> for seq in (3, 4):
    ...     _ = al.push("u", seq, 0, 0.0, now=0.0), al.push("y", seq, 0, 0.0, now=0.0)
    >>> [e[0] for e in al.pop(now=0.0)]          # seq 2 missing: wait
    []
    >>> al.pop(now=0.5)
    [Gap(first=2, resume=3, restart=False), (3, 0, 0.0, 0, 0.0), (4, 0, 0.0, 0, 0.0)]
    """

    def __init__(self, window: int = 4096, max_wait: float = 0.5) -> None:
        if not (isinstance(window, int) and window >= 1):
            raise ConfigError(f"reorder window must be an integer >= 1, got {window!r}")
        if not (max_wait >= 0 and math.isfinite(max_wait)):
            raise ConfigError(f"max_wait must be a finite number >= 0, got {max_wait!r}")
        self.window = window
        self.max_wait = float(max_wait)
        self._u: dict[int, tuple[int, float]] = {}
        self._y: dict[int, tuple[int, float]] = {}
        self._next: int | None = None
        self._start: int | None = None
        self._skipped: deque[tuple[int, int]] = deque(maxlen=1024)
        self._stall: float | None = None
        self._fixed = False  # whether a pair or a gap has been decided (the start is then fixed)
        self._out: list[Any] = []
        self.duplicates = 0
        self.late = 0
        self.gaps = 0
        self.gap_samples = 0
        self.restarts = 0
        self.pairs = 0

    @property
    def next_seq(self) -> int | None:
        """The next ``seq`` to be paired (``None`` before the first sample)."""
        return self._next

    @property
    def pending(self) -> int:
        """Buffered samples (u and y) waiting for their partner or their turn."""
        return len(self._u) + len(self._y)

    def _was_skipped(self, seq: int) -> bool:
        if self._start is not None and seq < self._start:
            return True
        return any(lo <= seq < hi for lo, hi in self._skipped)

    def _skip(self, resume: int, restart: bool = False) -> None:
        nxt = self._next
        assert nxt is not None
        if restart:
            self.gap_samples += len(self._u) + len(self._y)
            self._u.clear()
            self._y.clear()
            self._skipped.clear()
            self._start = resume
            self.restarts += 1
        else:
            for d in (self._u, self._y):
                for k in [k for k in d if k < resume]:
                    del d[k]
            self._skipped.append((nxt, resume))
            self.gap_samples += resume - nxt
        self.gaps += 1
        self._fixed = True
        self._out.append(Gap(nxt, resume, restart))
        self._next = resume
        self._stall = None

    def push(self, kind: str, seq: int, t: int, value: float, now: float) -> bool:
        """Buffer sample ``seq`` of stream ``kind`` (``'u'`` or ``'y'``); return whether it was kept."""
        if kind == "u":
            mine = self._u
        elif kind == "y":
            mine = self._y
        else:
            raise DataError(f"stream kind must be 'u' or 'y', got {kind!r}")
        nxt = self._next
        if nxt is None:
            self._next = self._start = nxt = seq
        elif seq < nxt and not self._fixed and nxt - seq < self.window:
            self._next = self._start = nxt = seq  # nothing decided yet: start at the lowest seq
        elif seq < nxt:
            if nxt - seq > self.window:
                self._emit_ready()
                self._skip(seq, restart=True)
            elif self._was_skipped(seq):
                self.late += 1
                return False
            else:
                self.duplicates += 1
                return False
        elif seq >= nxt + self.window:
            # Make room: everything below seq - window + 1 is decided now.
            self._emit_ready()
            base = seq - self.window + 1
            other = self._y if mine is self._u else self._u
            while self._next is not None and self._next < base:
                complete = [k for k in mine if k < base and k in other]
                if complete:
                    k = min(complete)
                    if k > self._next:
                        self._skip(k)
                    self._emit_ready()
                    continue
                later = [k for k in (*mine, *other) if k >= base]
                self._skip(min([seq, *later]))
        if seq in mine:
            self.duplicates += 1
            return False
        mine[seq] = (t, value)
        return True

    def _emit_ready(self) -> bool:
        u, y, out = self._u, self._y, self._out
        nxt = self._next
        if nxt is None:
            return False
        start = nxt
        while nxt in u and nxt in y:
            tu, uv = u.pop(nxt)
            ty, yv = y.pop(nxt)
            out.append((nxt, tu, uv, ty, yv))
            nxt += 1
        self._next = nxt
        if nxt != start:
            self.pairs += nxt - start
            self._fixed = True
            return True
        return False

    def pop(self, now: float, force: bool = False) -> list[Any]:
        """The events that are decided at monotonic time ``now`` (seconds), in ``seq`` order.

        With ``force`` (at shutdown) missing samples are skipped without waiting,
        so that every complete pair is returned.
        """
        while True:
            if self._emit_ready():
                self._stall = None
            if not self._u or not self._y:
                self._stall = None
                break
            if self._stall is None:
                self._stall = now
            if now - self._stall < self.max_wait and not force:
                break
            u, y = self._u, self._y
            small, big = (u, y) if len(u) <= len(y) else (y, u)
            complete = [k for k in small if k in big]
            if not complete:
                break
            self._skip(min(complete))
        out, self._out = self._out, []
        return out

    def stats(self) -> dict[str, int]:
        """The counters as a dict."""
        return {"pairs": self.pairs, "duplicates": self.duplicates, "late": self.late, "gaps": self.gaps,
                "gap_samples": self.gap_samples, "restarts": self.restarts, "pending": self.pending}


class BoundedQueue:
    """A bounded FIFO between a Zenoh callback (producer) and one worker thread.

    :meth:`put` never blocks: when the queue holds ``maxsize`` items the item is
    refused and counted in :attr:`dropped` (a full queue is never a silent
    loss).

    Examples
    --------
    >>> q = BoundedQueue(2)
    >>> [q.put(i) for i in range(3)], q.dropped
    ([True, True, False], 1)
    >>> q.get_many(10, timeout=0.0)
    [0, 1]
    """

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ConfigError(f"queue size must be >= 1, got {maxsize}")
        self.maxsize = int(maxsize)
        self._dq: deque[Any] = deque()
        self._ev = threading.Event()
        self._lock = threading.Lock()
        self.dropped = 0
        self.high_water = 0

    def __len__(self) -> int:
        return len(self._dq)

    def put(self, item: Any) -> bool:
        """Append ``item`` unless the queue is full; return whether it was taken."""
        dq = self._dq
        n = len(dq)
        if n >= self.maxsize:
            with self._lock:
                self.dropped += 1
            return False
        dq.append(item)
        if n >= self.high_water:
            self.high_water = n + 1
        if not self._ev.is_set():
            self._ev.set()
        return True

    def get_many(self, limit: int, timeout: float) -> list[Any]:
        """Up to ``limit`` items, waiting at most ``timeout`` seconds for the first one."""
        dq = self._dq
        if not dq:
            self._ev.clear()
            if not dq:
                self._ev.wait(timeout)
        out = []
        pop = dq.popleft
        try:
            for _ in range(limit):
                out.append(pop())
        except IndexError:
            pass
        return out

    def wake(self) -> None:
        """Wake a worker blocked in :meth:`get_many`."""
        self._ev.set()


class Inbox:
    """The u/y sample streams of a set of plants, received into Zenoh ring channels.

    One subscriber per stream and plant pattern, ``<prefix>/<pattern>/u`` and
    ``.../y``, each with a ``zenoh.handlers.RingChannel(capacity)``: Zenoh's
    receiving threads put the samples there without running any Python code
    (no callback, so no contention for the interpreter lock with the worker:
    measured, this took the service's 10 kHz p99 latency from 10-16 ms to 3 ms).
    The one worker takes them with :meth:`take`.

    A full channel drops its **oldest** message (Zenoh's ring policy): receiving
    never blocks the session, so a slow identifier never slows the publishers,
    the router or the status queries.  The samples lost that way are missing
    ``seq`` numbers when the streams are aligned: the :class:`Aligner` counts
    them in ``gaps`` / ``gap_samples``, as it counts samples lost anywhere else.

    Parameters
    ----------
    session : zenoh.Session
        Open session (the inbox declares and undeclares its subscribers).
    prefix : str
        Key prefix.
    patterns : sequence of str
        Plant names or key-expression chunks (``*``, ``p1$*``).
    capacity : int
        Messages each channel holds.
    max_payload : int
        Larger payloads are not copied: :meth:`take` gives ``None`` for them.

    Examples
    --------
    >>> ep = loopback_endpoint(free_port())
    >>> a, b = open_router(ep), open_session(zenoh_config(connect=[ep]))
    >>> inbox = Inbox(a, "wiener", ["p1"], capacity=1024)
    >>> pub = b.declare_publisher("wiener/p1/y")
    >>> wait_matching([pub], 10.0)
    True
    >>> pub.put(b'{"seq": 0, "t": 0, "value": 0.5}')
    >>> got = []
    >>> for _ in range(500):  # the worker polls
    ...     got += inbox.take()
    ...     if got:
    ...         break
    ...     time.sleep(0.01)
    >>> got
    [('p1', 'y', b'{"seq": 0, "t": 0, "value": 0.5}')]
    >>> inbox.undeclare(); close_session(b, [pub]); close_session(a)
    """

    KINDS = ("u", "y")
    #: seconds between two takes without messages: the shortest while samples flow, the longest when idle
    POLL_MIN, POLL_MAX = 0.0002, 0.005

    def __init__(self, session: Any, prefix: str, patterns: Sequence[str], capacity: int,
                 max_payload: int = MAX_PAYLOAD_BYTES) -> None:
        import zenoh

        if capacity < 1:
            raise ConfigError(f"queue size must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self._max = int(max_payload)
        self._head = len(prefix) + 1
        self._subs: list[tuple[str | None, str, Any]] = []
        try:
            for p in patterns:
                fixed = None if any(c in p for c in "*$") else p
                for kind in self.KINDS:
                    sub = session.declare_subscriber(key(prefix, p, kind), zenoh.handlers.RingChannel(self.capacity))
                    self._subs.append((fixed, kind, sub))
        except BaseException:
            self.undeclare()
            raise

    def take(self, limit: int = 1024, until: float = math.inf) -> list[tuple[str, str, bytes | None]]:
        """Up to about ``limit`` waiting messages as ``(plant, kind, payload)``, never blocking.

        The channels are taken in turns of a few messages each, so that u and y
        stay close in the result even with long backlogs of batch messages.
        ``payload`` is ``None`` for a message larger than ``max_payload``.  No
        new turn starts after the monotonic time ``until``.
        """
        out: list[tuple[str, str, bytes | None]] = []
        head, mx = self._head, self._max
        live = [(fixed, kind, sub.try_recv) for fixed, kind, sub in self._subs]
        clock = time.monotonic
        while live and len(out) < limit and (until == math.inf or clock() <= until):
            for entry in list(live):
                fixed, kind, recv = entry
                for _ in range(8):
                    try:
                        smp = recv()
                    except Exception:  # undeclared meanwhile
                        smp = None
                    if smp is None:
                        live.remove(entry)
                        break
                    plant = fixed or str(smp.key_expr)[head:-2]
                    pl = smp.payload
                    out.append((plant, kind, pl.to_bytes() if len(pl) <= mx else None))
        return out

    def wait(self, idle: float) -> None:
        """Sleep before the next :meth:`take` when the last one found nothing.

        A ring channel has no blocking wait over several channels, so the
        worker polls: ``idle`` is the time since messages last came; the sleep
        is a quarter of it, from :attr:`POLL_MIN` while samples flow up to
        :attr:`POLL_MAX` when idle (about 1 % of a core).
        """
        time.sleep(min(self.POLL_MAX, max(self.POLL_MIN, 0.25 * idle)))

    def discard(self, limit: int = 100_000) -> int:
        """Empty the channels without reading the payloads; the number of messages (at most ``limit``)."""
        n = 0
        for _, _, sub in self._subs:
            while n < limit:
                try:
                    if sub.try_recv() is None:
                        break
                except Exception:
                    break
                n += 1
        return n

    def undeclare(self) -> None:
        """Undeclare the subscribers (what their channels still hold is discarded)."""
        subs, self._subs = self._subs, []
        for _, _, sub in subs:
            try:
                sub.undeclare()
            except Exception:
                pass


# ---------------------------------------------------------------------- zenoh
def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to port 0).

    Examples
    --------
    >>> 0 < free_port() < 65536
    True
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    """``tcp/127.0.0.1:<port>``.

    Examples
    --------
    >>> loopback_endpoint(7447)
    'tcp/127.0.0.1:7447'
    """
    return f"tcp/127.0.0.1:{int(port)}"


def key(prefix: str, plant: str, kind: str) -> str:
    """The key ``<prefix>/<plant>/<kind>``.

    Examples
    --------
    >>> key("wiener", "paper", "estimate")
    'wiener/paper/estimate'
    """
    return f"{prefix}/{plant}/{kind}"


def _check_endpoints(eps: Any, what: str) -> list[str]:
    if isinstance(eps, str):
        eps = [eps]
    if not isinstance(eps, (list, tuple)) or not all(isinstance(e, str) and e for e in eps):
        raise ConfigError(f"{what} endpoints must be strings like {DEFAULT_ENDPOINT!r}")
    for e in eps:
        proto, sep, rest = e.partition("/")
        if not sep or not proto or not rest:
            raise ConfigError(f"invalid {what} endpoint {e!r} (expected e.g. {DEFAULT_ENDPOINT!r})")
    return list(eps)


def _section(cfg: dict[str, Any], name: str) -> dict[str, Any]:
    sec = cfg.get(name)
    if sec is None:
        sec = cfg[name] = {}
    if not isinstance(sec, dict):
        raise ConfigError(f"zenoh config: {name!r} must be an object")
    return sec


def zenoh_config(
    base: Mapping[str, Any] | None = None,
    *,
    mode: str | None = None,
    connect: Sequence[str] | str | None = None,
    listen: Sequence[str] | str | None = None,
) -> Any:
    """A :class:`zenoh.Config` from a passthrough dict plus safe defaults.

    ``base`` is any Zenoh configuration (as a dict: mode, endpoints, TLS,
    access control...).  ``mode``, ``connect`` and ``listen`` override it.
    What ``base`` leaves unset gets the safe defaults:

    * ``scouting/multicast/enabled: false`` and ``scouting/gossip/enabled: false``;
    * the mode: ``peer`` when listening, else ``client``;
    * a client connects to :data:`DEFAULT_ENDPOINT` (``tcp/127.0.0.1:7447``);
    * a router listens on :data:`DEFAULT_ENDPOINT`, a peer or client on nothing
      (never on all interfaces, Zenoh's own default);
    * reconnection is retried every 0.25 s to 1 s.

    Raises
    ------
    ConfigError
        For an invalid configuration or endpoint.

    Examples
    --------
    >>> c = zenoh_config(listen="tcp/127.0.0.1:7448")
    >>> c.get_json("mode"), c.get_json("scouting/multicast/enabled")
    ('"peer"', 'false')
    >>> zenoh_config().get_json("connect/endpoints")
    '["tcp/127.0.0.1:7447"]'
    """
    import zenoh

    cfg: dict[str, Any] = copy.deepcopy(dict(base or {}))
    if mode is not None:
        cfg["mode"] = mode
    if connect:
        _section(cfg, "connect")["endpoints"] = _check_endpoints(connect, "connect")
    if listen:
        _section(cfg, "listen")["endpoints"] = _check_endpoints(listen, "listen")
    listen_eps = (cfg.get("listen") or {}).get("endpoints") if isinstance(cfg.get("listen"), dict) else None
    if "mode" not in cfg:
        cfg["mode"] = "peer" if listen_eps else "client"
    m = cfg["mode"]
    if m not in ("client", "peer", "router"):
        raise ConfigError(f"zenoh mode must be 'client', 'peer' or 'router', got {m!r}")
    conn = _section(cfg, "connect")
    if "endpoints" not in conn:
        conn["endpoints"] = [DEFAULT_ENDPOINT] if m == "client" else []
    conn.setdefault("retry", {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2})
    lis = _section(cfg, "listen")
    if "endpoints" not in lis:
        lis["endpoints"] = [DEFAULT_ENDPOINT] if m == "router" else []
    scouting = _section(cfg, "scouting")
    for part in ("multicast", "gossip"):
        sec = scouting.get(part)
        if sec is None:
            sec = scouting[part] = {}
        if not isinstance(sec, dict):
            raise ConfigError(f"zenoh config: scouting/{part} must be an object")
        sec.setdefault("enabled", False)
    try:
        return zenoh.Config.from_json5(json.dumps(cfg))
    except Exception as exc:  # zenoh.ZError and parse errors
        raise ConfigError(f"invalid zenoh configuration: {_one_line(exc)}") from None


def _one_line(exc: BaseException) -> str:
    s = str(exc).strip().splitlines()
    return (s[0] if s else exc.__class__.__name__)[:300]


def open_session(config: Any) -> Any:
    """``zenoh.open(config)``, with a one-line :class:`ConfigError` on failure."""
    import zenoh

    try:
        return zenoh.open(config)
    except Exception as exc:
        where = ""
        try:
            where = f" (connect {config.get_json('connect/endpoints')}, listen {config.get_json('listen/endpoints')})"
        except Exception:
            pass
        msg = _one_line(exc).split(" at /")[0]
        raise ConfigError(f"cannot open a zenoh session{where}: {msg}") from None


def open_router(endpoint: str) -> Any:
    """An embedded Zenoh router listening on ``endpoint`` (multicast and gossip off).

    Examples
    --------
    >>> r = open_router(loopback_endpoint(free_port()))
    >>> r.close()
    """
    return open_session(zenoh_config(mode="router", listen=[endpoint]))


def run_router(endpoint: str) -> None:
    """Run an embedded router on ``endpoint`` until SIGTERM or SIGINT (a stand-alone process).

    Prints ``up`` once it listens, so a parent process can wait for it::

        python -c "import sys; from online_wiener.transport import run_router; run_router(sys.argv[1])" tcp/127.0.0.1:7447
    """
    import signal
    import threading

    router = open_router(endpoint)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print("up", flush=True)
    try:
        stop.wait()
    finally:
        router.close()


#: ``python -c`` program that runs :func:`run_router` on ``sys.argv[1]``.
ROUTER_PROGRAM = "import sys; from online_wiener.transport import run_router; run_router(sys.argv[1])"


def close_session(session: Any, entities: Iterable[Any] = ()) -> None:
    """Undeclare ``entities`` (subscribers, queryables, tokens, publishers), then close ``session``.

    Errors while undeclaring are ignored (the session may already be gone).
    """
    for ent in entities:
        if ent is None:
            continue
        try:
            ent.undeclare()
        except Exception:
            pass
    if session is not None:
        try:
            session.close()
        except Exception:
            pass


def is_matched(publisher: Any) -> bool:
    """Whether a subscriber matches ``publisher`` (Zenoh matching status)."""
    st = publisher.matching_status
    return bool(getattr(st, "matching", st))


def wait_matching(publishers: Iterable[Any], timeout: float) -> bool:
    """Poll until every publisher has a matching subscriber or ``timeout`` seconds pass.

    Returns whether all matched (publishing then loses no sample to a
    subscriber that is still being declared).
    """
    pubs = list(publishers)
    deadline = time.monotonic() + timeout
    while True:
        if all(is_matched(p) for p in pubs):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)


# ------------------------------------------------------------------ republish
def republish(path: str, *, rate: float, connect: str | Sequence[str] | None,
              plant: str | None = None, prefix: str | None = DEFAULT_PREFIX) -> int:
    """Re-publish the u/y samples of a recording in real time, scaled by ``rate``.

    Samples keep their ``seq`` and value; they are paced by their recorded
    sample times ``t`` divided by ``rate`` (a recording without increasing
    times is paced at 1 ms per sample) and published with ``t`` set to the
    time of re-publication, so that a live service measures meaningful rates
    and latencies.  All plants of the recording are published unless
    ``plant`` is given.  ``prefix=None`` uses the recording's prefix.  Returns
    0 (the exit code of ``replay --rate``).

    Raises
    ------
    ConfigError
        For a rate that is not a positive number or an unusable endpoint.
    RecordingError
        For an unreadable recording.
    """
    import numpy as np

    from .mcap_io import read_recording, sample_payload

    if not (isinstance(rate, (int, float)) and rate > 0 and math.isfinite(rate)):
        raise ConfigError(f"--rate must be a positive number, got {rate!r}")
    rec = read_recording(path, plant=plant)
    if prefix is None:
        prefix = rec.prefix or DEFAULT_PREFIX
    names = [plant] if plant is not None else sorted(rec.plants)
    events: list[tuple[float, str, int, float, float]] = []
    for name in names:
        pd = rec.plants[name]
        if pd.n == 0:
            continue
        t = pd.t.astype(np.int64)
        rel = (t - t[0]).astype(float) * 1e-9
        if pd.n > 1 and (not np.all(np.diff(rel) >= 0) or rel[-1] <= 0):
            rel = np.arange(pd.n) * 1e-3
        for s, r_, uv, yv in zip(pd.seq.tolist(), (rel / rate).tolist(), pd.u.tolist(), pd.y.tolist()):
            events.append((r_, name, s, uv, yv))
    events.sort(key=lambda e: e[0])
    if not events:
        raise DataError(f"{path}: no samples to re-publish")
    eps = [connect] if isinstance(connect, str) else list(connect or [DEFAULT_ENDPOINT])
    session = open_session(zenoh_config(connect=eps))
    pubs: dict[tuple[str, str], Any] = {}
    try:
        for name in names:
            for kind in ("u", "y"):
                pubs[name, kind] = session.declare_publisher(key(prefix, name, kind))
        wait_matching(pubs.values(), timeout=5.0)
        start = time.monotonic()
        for rel_t, name, s, uv, yv in events:
            delay = start + rel_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.time_ns()
            pubs[name, "u"].put(sample_payload(s, now, uv))
            pubs[name, "y"].put(sample_payload(s, now, yv))
        elapsed = time.monotonic() - start
    finally:
        close_session(session, pubs.values())
    print(f"re-published {len(events)} samples of {', '.join(names)} on {prefix}/<plant>/u|y "
          f"to {', '.join(eps)} in {elapsed:.2f} s (rate x{rate:g})")
    return 0
