"""The online identifier as a Zenoh service (``online-wiener serve``).

One :class:`~online_wiener.recursive.OnlineIdentifier` per plant, fed from the
``<prefix>/<plant>/u`` and ``<prefix>/<plant>/y`` sample streams (the key
contract of :mod:`online_wiener.transport`).  Threads:

* **Zenoh's receiving threads** put the samples into bounded ring channels
  (:class:`~online_wiener.transport.Inbox`; no Python callback runs for a
  sample); a full channel drops its oldest message, which the alignment then
  counts as missing samples (``gaps``, ``gap_samples``);
* the **worker** takes the messages from the channels, parses and validates
  them (a malformed one is counted in ``rejected``), aligns u and y by
  ``seq`` (:class:`~online_wiener.transport.Aligner`), feeds the identifier with the pair ``(u_i, y_i)`` of sample ``i`` -- by (1)
  the update at ``i`` uses ``y_i`` and ``u`` up to ``i-1``; ``u_i`` enters the
  lag buffers -- publishes ``<prefix>/<plant>/estimate`` every ``every``
  samples, records to MCAP and rotates the files;
* the **query thread** answers ``<prefix>/<plant>/model`` and
  ``<prefix>/<plant>/status``.

Gap policy: when samples are missing (see the Aligner), the identifier's lag
buffers are restarted (:meth:`~online_wiener.recursive.OnlineIdentifier.restart_lags`)
and its estimates kept; the next ``max(na, nb)`` samples only refill the
buffers.  The recording then has a gap in ``seq`` and a replay restarts its
lag buffers at the same place, so that the replay of a recording gives the
live estimates bit for bit.  When a source restarts its numbering, the
recording is rotated (``seq`` of one file never goes back); every rotated file
holds, in its metadata (``resume``), the identifier state it starts from.

Shutdown (SIGINT/SIGTERM, :meth:`IdentifierService.stop`): the worker takes
what the channels hold and undeclares the subscribers (no new samples), the
messages are processed (bounded in time; what is left is counted), the pending
samples are fed and a last estimate published, the recording is finalised,
the queryables, tokens and publishers are undeclared and the session closed.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Mapping, Sequence

from online_wiener import __version__
from online_wiener.errors import ConfigError, OnlineWienerError
from online_wiener.mcap_io import jsonable
from online_wiener.transport import (
    DEFAULT_PREFIX,
    MAX_PAYLOAD_BYTES,
    Aligner,
    BoundedQueue,
    Gap,
    Inbox,
    PayloadError,
    close_session,
    key,
    open_session,
    parse_payload,
    zenoh_config,
)

__all__ = ["ServiceConfig", "IdentifierService", "load_config_file", "serve", "DEFAULT_ORDERS"]

DEFAULT_ORDERS = (2, 2, 5)
_WILDCARDS = "*$"
_DRAIN_MESSAGES = 16384  # messages taken from the channels at shutdown
_FORBIDDEN = "/?#"


@dataclass
class ServiceConfig:
    """Configuration of :class:`IdentifierService`.

    Attributes
    ----------
    prefix : str
        Key prefix (default ``wiener``).
    plants : list of str
        Plant names or key-expression chunks (``*``, ``p1$*``...), one Zenoh
        key chunk each; the service owns ``<prefix>/<plant>/...`` for each.
        A pattern runs one identifier per plant seen.
    orders : (na, nb, r)
        Orders of the identifier (default (2, 2, 5), the paper system).
    every : int
        Publish an estimate every ``every`` samples (default 10).
    options : dict
        :class:`~online_wiener.recursive.OnlineIdentifier` options.
    record : str or None
        Directory of the MCAP recordings (``None``: no recording).
    rotate_mb, rotate_s : float
        Start a new recording file after this many MB or seconds.
    queue : int
        Capacity (messages) of each receive channel (one per stream and plant pattern).
    window : int
        Reorder window (samples) of the u/y alignment.
    max_wait : float
        Seconds a missing sample may hold back later ones before it counts as lost.
    max_plants : int
        Largest number of plants one service identifies (more are rejected and counted).
    max_payload : int
        Largest accepted message (bytes).
    zenoh : dict
        Zenoh configuration passthrough (mode, endpoints, TLS, access control...).
    mode, connect, listen
        Override the Zenoh mode and endpoints (see :func:`~online_wiener.transport.zenoh_config`).
    metadata : dict
        Extra entries of the recordings' ``online-wiener`` metadata (e.g. ``truth``).
    """

    prefix: str = DEFAULT_PREFIX
    plants: list[str] = field(default_factory=lambda: ["*"])
    orders: tuple[int, int, int] = DEFAULT_ORDERS
    every: int = 10
    options: dict[str, Any] = field(default_factory=dict)
    record: str | None = None
    rotate_mb: float = 256.0
    rotate_s: float = 3600.0
    queue: int = 65536
    window: int = 16384
    max_wait: float = 0.5
    max_plants: int = 1024
    max_payload: int = MAX_PAYLOAD_BYTES
    zenoh: dict[str, Any] = field(default_factory=dict)
    mode: str | None = None
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)

    #: keys of the ``service`` section of a configuration file
    FILE_KEYS = ("prefix", "plants", "plant", "orders", "every", "record", "rotate_mb", "rotate_s", "queue",
                 "window", "max_wait", "max_plants", "max_payload")

    def validate(self) -> "ServiceConfig":
        """Check every field; raise :class:`ConfigError` with one line otherwise; return self."""
        if not isinstance(self.prefix, str) or not self.prefix or self.prefix.startswith("/") \
                or self.prefix.endswith("/") or any(c in self.prefix for c in "*$?#"):
            raise ConfigError(f"invalid prefix {self.prefix!r} (non-empty key without wildcards or leading/trailing /)")
        if isinstance(self.plants, str):
            self.plants = [self.plants]
        if not self.plants:
            raise ConfigError("no plant given (use a name or '*')")
        for p in self.plants:
            if not isinstance(p, str) or not p or any(c in p for c in _FORBIDDEN) or "**" in p:
                raise ConfigError(f"invalid plant {p!r}: one key chunk (no / ? # **), a name or a pattern like '*'")
        try:
            o = tuple(int(v) for v in self.orders)
        except (TypeError, ValueError):
            raise ConfigError(f"orders must be three integers, got {self.orders!r}") from None
        if len(o) != 3 or min(o) < 1:
            raise ConfigError(f"orders must be three integers >= 1, got {list(self.orders)}")
        self.orders = (o[0], o[1], o[2])

        def posint(name: str) -> None:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")

        for name in ("every", "queue", "window", "max_plants", "max_payload"):
            posint(name)
        for name in ("rotate_mb", "rotate_s", "max_wait"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0 \
                    or (v == 0 and name != "max_wait"):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        if not isinstance(self.options, dict):
            raise ConfigError("identifier options must be an object")
        if not isinstance(self.zenoh, dict):
            raise ConfigError("the zenoh section must be an object")
        from online_wiener.recursive import OnlineIdentifier

        OnlineIdentifier(*self.orders, **self.options)  # raises ConfigError for a bad option
        return self

    def zenoh_config(self) -> Any:
        """The :class:`zenoh.Config` of the service (safe defaults, see ``transport.zenoh_config``)."""
        return zenoh_config(self.zenoh, mode=self.mode, connect=self.connect or None, listen=self.listen or None)


def load_config_file(path: str) -> dict[str, Any]:
    """Read a JSON5 service configuration file into ``{"zenoh", "service", "identifier"}`` dicts.

    The file is an object with up to three sections::

        {
          zenoh: { mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] } },
          service: { prefix: "wiener", plant: "*", orders: [2, 2, 5], every: 10,
                     record: "recordings/live", rotate_mb: 256, rotate_s: 3600 },
          identifier: { forgetting: 1.0, iv_start: 200 },
        }

    ``zenoh`` is passed to Zenoh as it is (any Zenoh configuration key).  The
    file is parsed with Zenoh's own JSON5 parser.
    """
    import zenoh

    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    head = "{plugins: {online_wiener: "
    try:
        # Zenoh's parser keeps any JSON under "plugins": use it as the JSON5 reader.
        doc = json.loads(zenoh.Config.from_json5(head + text + "\n}}").get_json("plugins/online_wiener"))
    except Exception as exc:
        msg = str(exc)
        where = ""
        for line in msg.splitlines():
            line = line.strip()
            if line.startswith("-->"):
                try:
                    ln, col = (int(v) for v in line[3:].strip().split(":"))
                    where = f" at line {ln}, column {col - len(head) if ln == 1 else col}"
                except ValueError:
                    pass
        detail = [s.strip(" =") for s in msg.splitlines() if s.strip().startswith("=")]
        raise ConfigError(f"{path}: invalid JSON5{where}" + (f": {detail[0]}" if detail else "")) from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: the configuration must be a JSON5 object")
    unknown = sorted(set(doc) - {"zenoh", "service", "identifier"})
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {', '.join(unknown)} (expected zenoh, service, identifier)")
    out = {k: doc.get(k) or {} for k in ("zenoh", "service", "identifier")}
    for k, v in out.items():
        if not isinstance(v, dict):
            raise ConfigError(f"{path}: section {k!r} must be an object")
    bad = sorted(set(out["service"]) - set(ServiceConfig.FILE_KEYS))
    if bad:
        raise ConfigError(f"{path}: unknown service option(s) {', '.join(bad)}")
    return out


def config_from_file(path: str | None, **overrides: Any) -> ServiceConfig:
    """A validated :class:`ServiceConfig` from a file (optional) and overrides (``None`` = not given)."""
    cfg = ServiceConfig()
    if path is not None:
        doc = load_config_file(path)
        svc = dict(doc["service"])
        if "plant" in svc:
            svc["plants"] = svc.pop("plant")
        for k, v in svc.items():
            setattr(cfg, k, v)
        cfg.options = dict(doc["identifier"])
        cfg.zenoh = dict(doc["zenoh"])
    names = {f.name for f in fields(ServiceConfig)}
    for k, v in overrides.items():
        if k not in names:
            raise ConfigError(f"unknown service option {k!r}")
        if v is None:
            continue
        if k == "options":
            cfg.options = {**cfg.options, **v}
        else:
            setattr(cfg, k, v)
    return cfg.validate()


# --------------------------------------------------------------- plant state
class _Latency:
    """Latency samples (ns) of the last ``size`` samples, percentiles on demand."""

    def __init__(self, size: int = 8192) -> None:
        self._d: deque[int] = deque(maxlen=size)
        self.count = 0

    def extend(self, values: Sequence[int]) -> None:
        self._d.extend(values)
        self.count += len(values)

    def summary(self) -> dict[str, Any]:
        vals = sorted(self._d)
        if not vals:
            return {"p50": None, "p99": None, "max": None, "window": 0}
        n = len(vals)

        def q(p: float) -> float:
            return round(vals[min(n - 1, int(math.ceil(p * n)) - 1)] / 1e6, 4)

        return {"p50": q(0.50), "p99": q(0.99), "max": round(vals[-1] / 1e6, 4), "window": n}


class _Plant:
    """Everything the service holds for one plant (worker-thread state)."""

    def __init__(self, name: str, ident: Any, aligner: Aligner) -> None:
        self.name = name
        self.ident = ident
        self.aligner = aligner
        self.pub: Any = None
        self.token: Any = None
        self.messages = {"u": 0, "y": 0}
        self.samples = {"u": 0, "y": 0}
        self.rejected = 0
        self.reasons: dict[str, int] = {}
        self.fed = 0
        self.since = 0  # pairs fed or pending since the last published estimate
        self.estimates = 0
        self.chunk_seq: list[int] = []
        self.chunk_tu: list[int] = []
        self.chunk_u: list[float] = []
        self.chunk_ty: list[int] = []
        self.chunk_y: list[float] = []
        self.lat_pending: list[int] = []  # y times of fed samples not yet in a published estimate
        self.latency = _Latency()
        self.last_est: Any = None
        self.last_seq: int | None = None
        self.last_t: int | None = None
        self.last_data: bytes | None = None
        self.first_seen = time.time()
        self.rate_hist: deque[tuple[float, int]] = deque(maxlen=64)
        self.rate = 0.0

    def reject(self, reason: str, n: int = 1) -> None:
        self.rejected += n
        self.reasons[reason] = self.reasons.get(reason, 0) + n


# --------------------------------------------------------------------- service
class IdentifierService:
    """The Zenoh identifier service (see the module docstring).

    Parameters
    ----------
    config : ServiceConfig
        Validated configuration.
    log : callable, optional
        Receives one-line messages (default: print to stderr).

    Use :meth:`start` and :meth:`stop` (or :func:`serve`, which adds signal
    handling).  All Zenoh entities are declared and undeclared by this object.
    """

    def __init__(self, config: ServiceConfig, *, log: Callable[[str], None] | None = None) -> None:
        self.cfg = config
        self.log = log or (lambda s: print(f"online-wiener serve: {s}", file=sys.stderr, flush=True))
        self._inbox: Inbox | None = None
        self._queries = BoundedQueue(256)
        self._plants: dict[str, _Plant] = {}
        self._over_limit = 0
        self._query_drops = 0
        self._errors = 0
        self._last_error = ""
        self._session: Any = None
        self._queryables: list[Any] = []
        self._worker: threading.Thread | None = None
        self._querier: threading.Thread | None = None
        self._stop_worker = threading.Event()
        self._stop_queries = threading.Event()
        self._shutdown_dropped = 0  # samples
        self._shutdown_unread = 0  # messages received but not parsed
        self._drain_deadline = math.inf
        self._started = 0.0
        self._rec: Any = None
        self._rec_index = 0
        self._rec_opened = 0.0
        self._rec_checked = 0.0
        self._rec_files: list[str] = []
        self._rec_error: str | None = None
        self._last_tick = 0.0
        self.final_estimates: dict[str, bytes] = {}

    # ------------------------------------------------------------- lifecycle
    @property
    def recordings(self) -> list[str]:
        """Paths of the recording files written so far (in order)."""
        return list(self._rec_files)

    def start(self) -> None:
        """Open the session, declare subscribers and queryables, start the threads."""
        cfg = self.cfg
        zcfg = cfg.zenoh_config()
        if cfg.record is not None:
            try:
                os.makedirs(cfg.record, exist_ok=True)
                self._open_recording(resume=None)
            except OSError as exc:
                raise ConfigError(f"--record {cfg.record}: {exc.strerror or exc}") from None
        try:
            self._session = open_session(zcfg)
        except OnlineWienerError:
            rec_files = list(self._rec_files)
            self._close_all()
            for path in rec_files:  # nothing was recorded: do not leave empty files behind
                try:
                    os.remove(path)
                except OSError:
                    pass
            self._rec_files = []
            raise
        self._started = time.monotonic()
        try:
            for p in cfg.plants:
                if not any(c in p for c in _WILDCARDS):
                    self._plant(p)  # declare its token and publisher now
            self._inbox = Inbox(self._session, cfg.prefix, cfg.plants, cfg.queue, cfg.max_payload)
            for p in cfg.plants:
                for kind in ("model", "status"):
                    self._queryables.append(self._session.declare_queryable(
                        key(cfg.prefix, p, kind), self._query_callback(kind)))
        except OnlineWienerError:
            self._close_all()
            raise
        except Exception as exc:
            self._close_all()
            raise ConfigError(f"cannot declare the service keys: {str(exc).splitlines()[0] if str(exc) else exc}") from None
        self._worker = threading.Thread(target=self._work, name="identifier-worker", daemon=True)
        self._querier = threading.Thread(target=self._serve_queries, name="identifier-queries", daemon=True)
        self._worker.start()
        self._querier.start()

    def stop(self, drain_timeout: float = 0.5) -> None:
        """Stop taking samples, drain, publish the last estimates, finalise, undeclare, close."""
        self._drain_deadline = time.monotonic() + drain_timeout
        self._stop_worker.set()
        if self._worker is not None:
            self._worker.join(timeout=drain_timeout + 1.0)
        self._stop_queries.set()
        self._queries.wake()
        if self._querier is not None:
            self._querier.join(timeout=0.5)
        self._close_all()

    def _close_all(self) -> None:
        if self._inbox is not None:
            self._inbox.undeclare()
        ents: list[Any] = list(self._queryables)
        for p in list(self._plants.values()):
            ents += [p.token, p.pub]
        self._queryables = []
        close_session(self._session, ents)
        self._session = None
        if self._rec is not None:  # worker did not finish in time
            try:
                self._rec.close()
            except Exception:
                pass
            self._rec = None

    # ------------------------------------------------------------- callbacks
    def _query_callback(self, kind: str) -> Callable[[Any], None]:
        def on_query(query: Any) -> None:
            if not self._queries.put((kind, query)):
                self._query_drops += 1

        return on_query

    # ----------------------------------------------------------------- plants
    def _plant(self, name: str) -> _Plant | None:
        ps = self._plants.get(name)
        if ps is not None:
            return ps
        if len(self._plants) >= self.cfg.max_plants:
            self._over_limit += 1
            return None
        from online_wiener.recursive import OnlineIdentifier

        ps = _Plant(name, OnlineIdentifier(*self.cfg.orders, **self.cfg.options),
                    Aligner(self.cfg.window, self.cfg.max_wait))
        s = self._session
        ps.pub = s.declare_publisher(key(self.cfg.prefix, name, "estimate"))
        ps.token = s.liveliness().declare_token(key(self.cfg.prefix, name, "alive"))
        self._plants[name] = ps
        return ps

    # ----------------------------------------------------------------- worker
    def _work(self) -> None:
        inbox = self._inbox
        assert inbox is not None
        idle_since = time.monotonic()
        while True:
            if self._stop_worker.is_set():
                # What was received until now, then no more samples.  At most what the
                # drain time can process (~30 us a message); a longer backlog is counted.
                items = inbox.take(_DRAIN_MESSAGES, until=self._drain_deadline)
                self._shutdown_unread += inbox.discard()
                inbox.undeclare()
                for a in range(0, len(items), 512):
                    if time.monotonic() > self._drain_deadline:
                        self._shutdown_unread += len(items) - a
                        break
                    self._step(items[a : a + 512], time.monotonic())
                break
            items = inbox.take(512)
            now = time.monotonic()
            self._step(items, now)
            if items:
                idle_since = now
            else:
                inbox.wait(now - idle_since)
        self._finish()

    def _step(self, items: list[Any], now: float) -> None:
        """Ingest ``items`` (received at ``now``), process the plants they touched, tick."""
        try:
            touched = self._ingest(items, now) if items else set()
            if now - self._last_tick >= 0.05:
                touched = set(self._plants)
            for name in touched:
                self._process(self._plants[name], now)
            if now - self._last_tick >= 0.05:
                self._tick(now)
        except Exception as exc:  # never let the worker die
            self._error(exc)

    def _error(self, exc: BaseException) -> None:
        self._errors += 1
        msg = f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        if msg != self._last_error or self._errors % 1000 == 1:
            self.log(f"error (#{self._errors}): {msg}")
        self._last_error = msg

    def _ingest(self, items: list[Any], recv: float) -> set[str]:
        touched: set[str] = set()
        maxb, plants = self.cfg.max_payload, self._plants
        for plant, kind, data in items:
            try:
                ps = plants.get(plant) or self._plant(plant)
            except Exception as exc:  # e.g. the session is closing: counted, the other items go on
                self._error(exc)
                continue
            if ps is None:
                continue
            touched.add(plant)
            if data is None:  # larger than max_payload, not copied
                ps.reject("oversized")
                continue
            try:
                msg = parse_payload(data, max_bytes=maxb)
            except PayloadError as exc:
                ps.reject(exc.reason)
                continue
            ps.messages[kind] += 1
            vals = msg.values
            ps.samples[kind] += len(vals)
            push = ps.aligner.push
            if len(vals) == 1:
                push(kind, msg.seq, msg.t, vals[0], recv)
            else:
                s, t, dt = msg.seq, msg.t, msg.dt
                for k, v in enumerate(vals):
                    push(kind, s + k, t + k * dt, v, recv)
        return touched

    def _process(self, ps: _Plant, now: float, force: bool = False) -> None:
        events = ps.aligner.pop(now, force=force)
        if not events:
            return
        every = self.cfg.every
        cs, ctu, cu, cty, cy = ps.chunk_seq, ps.chunk_tu, ps.chunk_u, ps.chunk_ty, ps.chunk_y
        for k, ev in enumerate(events):
            if k & 255 == 255 and self._past_hard_deadline():
                self._shutdown_dropped += sum(1 for e in events[k:] if type(e) is not Gap)
                break
            if type(ev) is Gap:
                self._feed(ps, publish=False)
                ps.ident.restart_lags()
                if ev.restart and self._rec is not None:
                    self._rotate("restart of plant " + ps.name)
                continue
            seq, tu, uv, ty, yv = ev
            cs.append(seq)
            ctu.append(tu)
            cu.append(uv)
            cty.append(ty)
            cy.append(yv)
            ps.since += 1
            if ps.since >= every:
                self._feed(ps, publish=True)

    def _feed(self, ps: _Plant, publish: bool) -> None:
        """Feed the pending pairs to the identifier (recording them); publish an estimate if asked."""
        n = len(ps.chunk_seq)
        if not n:
            return
        step = 8192  # bounds the time of one call (shutdown deadline)
        done = 0
        for a in range(0, n, step):
            if a and self._past_hard_deadline():
                self._shutdown_dropped += n - a
                break
            b = min(n, a + step)
            us, ys = (ps.chunk_u, ps.chunk_y) if n <= step else (ps.chunk_u[a:b], ps.chunk_y[a:b])
            self._record_samples(ps, a, b)
            try:
                ps.last_est = ps.ident.update_many(us, ys)
            except Exception as exc:  # the identifier keeps its state on errors; count and go on
                self._error(exc)
            done = b
        ps.fed += done
        ps.last_seq = ps.chunk_seq[done - 1]
        ps.last_t = ps.chunk_ty[done - 1]
        ps.lat_pending.extend(ps.chunk_ty[:done])
        for lst in (ps.chunk_seq, ps.chunk_tu, ps.chunk_u, ps.chunk_ty, ps.chunk_y):
            lst.clear()  # in place: _process holds references to these lists
        if publish:
            self._publish(ps)

    def _record_samples(self, ps: _Plant, a: int, b: int) -> None:
        rec = self._rec
        if rec is None:
            return
        try:
            rec.write_pairs(ps.name, ps.chunk_seq[a:b], ps.chunk_tu[a:b], ps.chunk_u[a:b], ps.chunk_ty[a:b],
                            ps.chunk_y[a:b])
        except Exception as exc:
            self._recording_failed(exc)

    def _recording_failed(self, exc: BaseException) -> None:
        """Close the recording after a write error; the identification goes on without it."""
        self._error(exc)
        rec, self._rec = self._rec, None
        self._rec_error = f"{exc.__class__.__name__}: {exc}"[:200]
        self.log(f"recording stopped after an error ({self._rec_error}); the service goes on without it")
        if rec is not None:
            try:
                rec.close()
            except Exception:
                pass

    def _past_hard_deadline(self) -> bool:
        return self._stop_worker.is_set() and time.monotonic() > self._drain_deadline + 0.4

    def _publish(self, ps: _Plant) -> None:
        from online_wiener.mcap_io import encode, estimate_message

        est, seq, t = ps.last_est, ps.last_seq, ps.last_t
        data = None
        if self._rec is not None:
            try:
                data = self._rec.write_estimate(ps.name, est, seq, t, log_time=time.time_ns())
            except Exception as exc:
                self._recording_failed(exc)
        if data is None:
            data = encode(estimate_message(est, seq, t))
        ps.pub.put(data)
        done = time.time_ns()
        ps.latency.extend([done - ty for ty in ps.lat_pending])
        ps.lat_pending = []
        ps.last_data = data
        ps.estimates += 1
        ps.since = 0

    def _tick(self, now: float) -> None:
        self._last_tick = now
        for ps in self._plants.values():
            h = ps.rate_hist
            h.append((now, ps.fed + len(ps.chunk_seq)))
            old = next((x for x in h if now - x[0] <= 5.0), h[0])
            ps.rate = (h[-1][1] - old[1]) / (now - old[0]) if now > old[0] else 0.0
        rec = self._rec
        if rec is not None:
            try:
                rec.maybe_flush()
            except Exception as exc:
                self._recording_failed(exc)
                return
            if now - self._rec_checked >= 1.0:
                self._rec_checked = now
                try:
                    size = os.path.getsize(rec.path)
                except OSError:
                    size = 0
                if size >= self.cfg.rotate_mb * 1e6:
                    self._rotate(f"size {size} bytes")
                elif now - self._rec_opened >= self.cfg.rotate_s:
                    self._rotate(f"age {now - self._rec_opened:.0f} s")

    # -------------------------------------------------------------- recording
    def _metadata(self, resume: Mapping[str, Any] | None) -> dict[str, Any]:
        from online_wiener.mcap_io import make_metadata
        from online_wiener.recursive import OnlineIdentifier

        opts = OnlineIdentifier(*self.cfg.orders, **self.cfg.options).options
        md = make_metadata(self.cfg.orders, opts, source="serve", every=self.cfg.every,
                           plants=list(self.cfg.plants), segment=self._rec_index, **self.cfg.metadata)
        if resume:
            md["resume"] = dict(resume)
        if self._rec_files:
            md["previous"] = os.path.basename(self._rec_files[-1])
        return md

    def _open_recording(self, resume: Mapping[str, Any] | None) -> None:
        from online_wiener.mcap_io import Recorder

        stamp = time.strftime("%Y%m%d-%H%M%S")
        name = f"{self.cfg.prefix.replace('/', '_')}-{stamp}-{os.getpid()}-{self._rec_index:03d}.mcap"
        path = os.path.join(self.cfg.record, name)  # type: ignore[arg-type]
        self._rec = Recorder(path, metadata=self._metadata(resume), prefix=self.cfg.prefix,
                             chunk_size=64 * 1024, flush_interval=1.0)
        self._rec_files.append(path)
        self._rec_index += 1
        self._rec_opened = time.monotonic()
        self.log(f"recording to {path}")

    def _rotate(self, why: str) -> None:
        """Close the current file and open the next; it starts from the current identifier states."""
        rec = self._rec
        if rec is None:
            return
        for ps in self._plants.values():
            self._feed(ps, publish=False)
        resume = {p.name: {"state": p.ident.state_dict(), "fed": p.fed, "since": p.since,
                           "next_seq": p.aligner.next_seq} for p in self._plants.values()}
        rec.close()
        self._rec = None
        self.log(f"rotating the recording ({why})")
        self._open_recording(resume)

    def _finish(self) -> None:
        """Feed what is pending, publish the last estimates, close the recording."""
        for ps in self._plants.values():
            try:
                self._process(ps, time.monotonic(), force=True)
                if ps.chunk_seq:
                    self._feed(ps, publish=True)
                elif ps.last_data is not None:
                    ps.pub.put(ps.last_data)  # the last estimate again, for late subscribers
                if ps.last_data is not None:
                    self.final_estimates[ps.name] = ps.last_data
            except Exception as exc:
                self._error(exc)
        rec, self._rec = self._rec, None
        if rec is not None:
            try:
                rec.close()
            except Exception as exc:
                self._error(exc)

    # ---------------------------------------------------------------- queries
    def _serve_queries(self) -> None:
        import zenoh

        while not self._stop_queries.is_set():
            for kind, query in self._queries.get_many(64, timeout=0.1):
                try:
                    qk = query.key_expr
                    for ps in list(self._plants.values()):
                        k = key(self.cfg.prefix, ps.name, kind)
                        if not zenoh.KeyExpr(k).intersects(qk):
                            continue
                        if kind == "status":
                            query.reply(k, json.dumps(self.status(ps.name), allow_nan=False))
                        else:
                            m = self.model(ps.name)
                            if m is None:
                                query.reply_err(json.dumps({"plant": ps.name, "n": 0, "error": "no estimate yet"}))
                            else:
                                query.reply(k, json.dumps(m, allow_nan=False))
                except Exception as exc:
                    self._error(exc)
                finally:
                    try:
                        query.drop()
                    except Exception:
                        pass

    def model(self, plant: str) -> dict[str, Any] | None:
        """The latest model of ``plant`` as JSON-able dict (with ``n``), or ``None`` before the first."""
        ps = self._plants.get(plant)
        if ps is None or ps.last_est is None:
            return None
        est = ps.last_est
        d = est.model.to_dict()
        d.update({"plant": plant, "n": int(est.n), "stage": est.stage, "seq": ps.last_seq, "t": ps.last_t})
        return jsonable(d)

    def status(self, plant: str) -> dict[str, Any]:
        """The counters of ``plant`` (see the README's status table)."""
        ps = self._plants[plant]
        al = ps.aligner
        est = ps.last_est
        return jsonable({
            "plant": plant,
            "version": __version__,
            "pid": os.getpid(),
            "uptime_s": round(time.monotonic() - self._started, 3),
            "orders": list(self.cfg.orders),
            "every": self.cfg.every,
            "n": int(est.n) if est is not None else 0,
            "stage": est.stage if est is not None else "warming",
            "seq": ps.last_seq,
            "messages": dict(ps.messages),
            "samples": dict(ps.samples),
            "rejected": ps.rejected,
            "rejected_reasons": dict(ps.reasons),
            "duplicates": al.duplicates,
            "late": al.late,
            "gaps": al.gaps,
            "gap_samples": al.gap_samples,
            "restarts": al.restarts,
            "pending": al.pending + len(ps.chunk_seq),
            "pairs": al.pairs,
            "fed": ps.fed,
            "estimates": ps.estimates,
            "rate_hz": round(ps.rate, 3),
            "latency_ms": ps.latency.summary(),
            "identifier": ({"rejected": est.rejected, "projections": est.projections, "resets": est.resets}
                           if est is not None else None),
            "queue": {"capacity": self.cfg.queue},
            "plants_over_limit": self._over_limit,
            "errors": self._errors,
            "recording": self._rec.path if self._rec is not None else None,
            "recording_error": self._rec_error,
            "shutdown_dropped": self._shutdown_dropped,
        })


# ----------------------------------------------------------------------- serve
def serve(config: ServiceConfig, *, stop: threading.Event | None = None,
          log: Callable[[str], None] | None = None) -> int:
    """Run the service until SIGINT/SIGTERM (or ``stop`` is set); return the exit code 0.

    Signal handlers are installed only when called from the main thread.
    """
    stop = stop or threading.Event()
    svc = IdentifierService(config, log=log)
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        def on_signal(signum: int, frame: Any) -> None:
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
    started = stopped = False
    try:
        svc.start()
        started = True
        eps = config.zenoh_config()
        svc.log(f"ready: plants {', '.join(key(config.prefix, p, '{u,y}') for p in config.plants)}, "
                f"orders {' '.join(map(str, config.orders))}, estimate every {config.every}; "
                f"mode {json.loads(eps.get_json('mode'))}, connect {eps.get_json('connect/endpoints')}, "
                f"listen {eps.get_json('listen/endpoints')}")
        while not stop.wait(0.2):
            pass
        t0 = time.monotonic()
        stopped = True
        svc.stop()
        total = sum(p.fed for p in svc._plants.values())
        svc.log(f"stopped in {time.monotonic() - t0:.2f} s: {len(svc._plants)} plant(s), {total} samples"
                + (f", {svc._shutdown_dropped} samples and {svc._shutdown_unread} received messages left "
                   "unprocessed at the shutdown deadline" if svc._shutdown_dropped or svc._shutdown_unread else "")
                + (f", recordings: {', '.join(svc.recordings)}" if svc.recordings else ""))
    finally:
        if started and not stopped:
            svc.stop()
        for sig, h in old.items():
            signal.signal(sig, h)
    return 0
