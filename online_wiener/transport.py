"""Zenoh transport of the sample/estimate contract: configuration, sessions, receive channels.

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

The key contract, the payloads and their validation live in
:mod:`online_wiener.contract`, the alignment policy in
:mod:`online_wiener.alignment` (both re-exported here).

Every Zenoh configuration built here has multicast scouting and gossip off
and, unless told otherwise, loopback endpoints only (:func:`zenoh_config`).
"""

from __future__ import annotations

import copy
import json
import math
import signal
import socket
import threading
import time
from collections import deque
from typing import Any, Iterable, Mapping, Sequence

import zenoh

from .alignment import Aligner, Gap
from .contract import (
    DEFAULT_PREFIX,
    MAX_PAYLOAD_BYTES,
    MAX_BATCH,
    Message,
    PayloadError,
    batch_payload,
    key,
    parse_payload,
    plant_problem,
)
from .errors import ConfigError

__all__ = [
    "RingInbox",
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
]

#: Endpoint of the default configuration (a router on this host, loopback only).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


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


class RingInbox:
    """What every receiver of ring channels shares: the polling wait, emptying and undeclaring.

    Subclasses keep their subscribers in ``self._subs`` as tuples whose last item is the
    subscriber (:class:`Inbox`, and the time-paired streams of the service).
    """

    #: seconds between two takes without messages: the shortest while samples flow, the longest when idle
    POLL_MIN, POLL_MAX = 0.0002, 0.005
    _subs: list[tuple[Any, ...]]

    def wait(self, idle: float) -> None:
        """Sleep before the next take when the last one found nothing.

        A ring channel has no blocking wait over several channels, so the
        worker polls: ``idle`` is the time since messages last came; the sleep
        is a quarter of it, from :attr:`POLL_MIN` while samples flow up to
        :attr:`POLL_MAX` when idle (about 1 % of a core).
        """
        time.sleep(min(self.POLL_MAX, max(self.POLL_MIN, 0.25 * idle)))

    def discard(self, limit: int = 100_000) -> int:
        """Empty the channels without reading the payloads; the number of messages (at most ``limit``)."""
        n = 0
        for entry in self._subs:
            sub = entry[-1]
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
        for entry in subs:
            try:
                entry[-1].undeclare()
            except Exception:
                pass


class Inbox(RingInbox):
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

    def __init__(self, session: Any, prefix: str, patterns: Sequence[str], capacity: int,
                 max_payload: int = MAX_PAYLOAD_BYTES) -> None:
        if not (type(capacity) is int and capacity >= 1):
            raise ConfigError(f"queue size must be an integer >= 1, got {capacity!r}")
        self.capacity = capacity
        self._max = int(max_payload)
        self._prefix = prefix
        self._head = len(prefix) + 1
        self._patterns = [zenoh.KeyExpr(key(prefix, p, "u", pattern=True)) for p in patterns]
        self._owner: dict[str, int] = {}  # plant -> index of the first pattern that includes it
        #: messages whose key is not ``<prefix>/<plant>/u|y`` with a plant name (wildcards, reserved characters)
        self.invalid_names = 0
        self._subs: list[tuple[int, str, Any]] = []
        try:
            for i, p in enumerate(patterns):
                for kind in self.KINDS:
                    sub = session.declare_subscriber(key(prefix, p, kind, pattern=True),
                                                     zenoh.handlers.RingChannel(self.capacity))
                    self._subs.append((i, kind, sub))
        except BaseException:
            self.undeclare()
            raise

    def _owner_of(self, plant: str) -> int:
        """Index of the first pattern that includes ``plant`` (-1: not a plant name)."""
        own = self._owner.get(plant)
        if own is not None:
            return own
        own = -1
        if plant_problem(plant) is None:
            k = zenoh.KeyExpr(f"{self._prefix}/{plant}/u")
            own = next((i for i, ke in enumerate(self._patterns) if ke.includes(k)), -1)
        if own >= 0:
            if len(self._owner) >= 65536:  # bounded: forgotten names are looked up again
                self._owner.clear()
            self._owner[plant] = own
        return own

    def take(self, limit: int = 1024, until: float = math.inf) -> list[tuple[str, str, bytes | None]]:
        """Up to about ``limit`` waiting messages as ``(plant, kind, payload)``, never blocking.

        The channels are taken in turns of a few messages each, so that u and y
        stay close in the result even with long backlogs of batch messages.
        ``payload`` is ``None`` for a message larger than ``max_payload``.  No
        new turn starts after the monotonic time ``until``.

        A message is taken only when its key names one plant (a put on a key
        expression with wildcards such as ``wiener/*/u`` is counted in
        :attr:`invalid_names` and dropped) and only from the first pattern that
        includes that plant (overlapping patterns never deliver a message
        twice).
        """
        out: list[tuple[str, str, bytes | None]] = []
        head, mx, owner = self._head, self._max, self._owner
        live = [(i, kind, sub.try_recv) for i, kind, sub in self._subs]
        clock = time.monotonic
        while live and len(out) < limit and (until == math.inf or clock() <= until):
            for entry in list(live):
                i, kind, recv = entry
                for _ in range(8):
                    try:
                        smp = recv()
                    except Exception:  # undeclared meanwhile
                        smp = None
                    if smp is None:
                        live.remove(entry)
                        break
                    plant = str(smp.key_expr)[head:-2]
                    own = owner.get(plant)
                    if own is None:
                        own = self._owner_of(plant)
                    if own != i:
                        if own < 0:
                            self.invalid_names += 1
                        continue  # another pattern of this inbox delivers it
                    pl = smp.payload
                    out.append((plant, kind, pl.to_bytes() if len(pl) <= mx else None))
        return out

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
