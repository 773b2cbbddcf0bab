"""The online identifier as a Zenoh service (``online-wiener serve``).

One :class:`~online_wiener.recursive.OnlineIdentifier` per plant, fed from the
``<prefix>/<plant>/u`` and ``<prefix>/<plant>/y`` sample streams (the key
contract of :mod:`online_wiener.contract`).  Threads:

* **Zenoh's receiving threads** put the samples into bounded ring channels
  (:class:`~online_wiener.transport.Inbox`; no Python callback runs for a
  sample); a full channel drops its oldest message, which the alignment then
  counts as missing samples (``gaps``, ``gap_samples``);
* the **worker** takes the messages from the channels, parses and validates
  them (:func:`~online_wiener.contract.parse_payload`; a malformed one is
  counted in ``rejected``), aligns u and y by ``seq``
  (:class:`~online_wiener.alignment.Aligner`), feeds the identifier with the
  pair ``(u_i, y_i)`` of sample ``i`` -- by (1) the update at ``i`` uses
  ``y_i`` and ``u`` up to ``i-1``; ``u_i`` enters the lag buffers --
  publishes ``<prefix>/<plant>/estimate`` every ``every`` samples, records to
  MCAP (:class:`~online_wiener.service.recording.ServiceRecording`) and
  releases the plants that went quiet;
* the **query thread** (:class:`~online_wiener.service.queries.QueryServer`)
  answers ``<prefix>/<plant>/model`` and ``<prefix>/<plant>/status``.

Gap policy: when samples are missing (see :mod:`online_wiener.alignment`),
the identifier's lag buffers are restarted
(:meth:`~online_wiener.recursive.OnlineIdentifier.restart_lags`) and its
estimates kept.  The recording then has a gap in ``seq`` and a replay restarts
its lag buffers at the same place, so that the replay of a recording gives the
live estimates bit for bit.

Budgets (each refusal is counted in ``status``): the receive channels hold at
most ``queue_bytes`` (``--queue``, ``--queue-mb``, ``--max-payload``), the
alignment ``2 window`` samples per plant, the plant table ``max_plants``
plants (a plant quiet for ``plant_idle`` seconds is released), the query
queue 256 queries, rotations one per ``rotate_min_s``, error lines 200
characters.

Shutdown (SIGINT/SIGTERM, :meth:`IdentifierService.stop`): the worker takes
what the channels hold and undeclares the subscribers (no new samples), the
messages are processed (bounded in time; what is left is counted), the pending
samples are fed and a last estimate published, the recording is finalised;
then the queryables are undeclared and the queries still queued dropped, the
tokens and publishers undeclared and the session closed.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from typing import Any, Callable

import numpy as np
import zenoh

from .. import __version__
from ..alignment import Aligner, Gap, PairRun
from ..contract import (Message, PayloadError, encode, estimate_message, estimate_payload, jsonable, key,
                        parse_control, parse_payload, shorten)
from ..controls import apply_control
from ..errors import ConfigError, DataError, OnlineWienerError
from ..foreign import period_ns
from ..foxglove_live import FoxgloveLive
from ..recursive import OnlineIdentifier
from ..replay import new_delay_search
from ..rmw_zenoh import Ros2Publisher
from ..ros2_msg import WIENER_ESTIMATE, WIENER_ESTIMATE_HASH, estimate_cdr, estimate_topic
from ..systems import orders_data
from ..transport import BoundedQueue, Inbox, close_session, is_matched, open_session
from .config import ServiceConfig
from .plant import Columns, PlantState
from .queries import QueryServer
from .recording import ServiceRecording
from .timed import MessageDecoder, StreamSpec, TimedAligner, TimedInbox, message_time

__all__ = ["IdentifierService", "RESUME_S", "ESTIMATE_QOS"]

#: How the estimates are published: JSON; dropped rather than blocking the worker when a link is
#: congested (an estimate is a snapshot, the next one replaces it); above the sample streams' priority.
ESTIMATE_QOS = {"encoding": zenoh.Encoding.APPLICATION_JSON, "congestion_control": zenoh.CongestionControl.DROP,
                "priority": zenoh.Priority.DATA_HIGH}

_DRAIN_MESSAGES = 16384  # messages taken from the channels at shutdown
#: Seconds between two publications of the resume states (only while a standby listens).
RESUME_S = 1.0


#: Samples of :func:`warm_up`: past the start of the default options' refinement (about sample 450)
#: and its first iterations.
WARM_SAMPLES = 700
#: The most time :func:`warm_up` takes (seconds): orders of hundreds of parameters stop there
#: (700 samples of ``(500, 1, 1)`` took 24 s; ``(12, 12, 12)`` 2.1 s, the paper's orders 0.05 s
#: after the first 1.3 s of any, in which the compiled kernels come in from numba's cache).
WARM_SECONDS = 5.0


def warm_up(ident: OnlineIdentifier, search: Any = None) -> None:
    """Run ``ident`` (and ``search``), new ones of the service's configuration to be dropped after,
    over :data:`WARM_SAMPLES` samples of a simulated plant of its orders
    (:func:`~online_wiener.systems.orders_data`; or as many as
    :data:`WARM_SECONDS` allow), encoding each sample's estimate as the service publishes it.

    The service calls it before it opens its session, so that the first samples a plant's
    identifier takes find warm what they run: the compiled kernels, which come into the process
    at their first call (cold, the refinement's first step stalled the worker for 15-18 ms at
    10 kHz), the interpreter's specialised code and the caches (cold, the updates of the first
    450 samples took 50-56 us each in the service, warm 15-22 us; ``benchmarks/README.md``).

    Examples
    --------
    >>> ident = OnlineIdentifier(2, 2, 3)
    >>> warm_up(ident)
    >>> est = ident.estimate()
    >>> est.n, est.stage
    (700, 'ml')
    """
    d = orders_data(*ident.orders, WARM_SAMPLES)
    end = time.monotonic() + WARM_SECONDS
    for i, (u, y) in enumerate(zip(d.u.tolist(), d.y.tolist())):
        estimate_payload(ident.update(u, y), i, i)
        if search is not None:
            search.update(u, y)
        if time.monotonic() > end:
            break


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
        self._inbox: Inbox | TimedInbox | None = None
        self._decoder: MessageDecoder | None = None  # streams paired by time (--u/--y)
        self._specs: dict[str, StreamSpec] = {}
        self._foxglove: FoxgloveLive | None = None
        self._plants: dict[str, PlantState] = {}
        self._refused_plants: set[str] = set()  # names refused by the plant limit (bounded)
        self._refused = {"plants_over_limit": 0, "messages_over_limit": 0, "released_idle": 0}
        self._errors = 0
        self._last_error = ""
        self._session: Any = None
        self._worker: threading.Thread | None = None
        self._stop_worker = threading.Event()
        self._shutdown_dropped = 0  # samples
        self._shutdown_unread = 0  # messages received but not parsed
        self._drain_deadline = math.inf
        self._started = 0.0
        self._last_tick = 0.0
        self._resume_probe: Any = None  # matched when a standby listens for the resume states
        self._resume_at = 0.0
        self.recording = ServiceRecording(config, self.log, self._error)
        self._controls = BoundedQueue(64)  # control queries handed to the worker
        self.queries = QueryServer(config.prefix, lambda: self._plants, self.status, self.model, self._error,
                                   on_control=self._controls.put)
        self.final_estimates: dict[str, bytes] = {}

    # ------------------------------------------------------------- lifecycle
    @property
    def recordings(self) -> list[str]:
        """Paths of the recording files written so far (in order)."""
        return list(self.recording.files)

    def start(self) -> None:
        """Open the session, declare subscribers and queryables, start the threads."""
        cfg = self.cfg
        # an identifier (and a delay search) of the configuration first: a configuration they
        # refuse fails here, before anything is opened, and what the samples run is warm before
        # the first of them arrives
        warm_up(OnlineIdentifier(*cfg.orders, **cfg.options), self._new_search())
        zcfg = cfg.zenoh_config()
        if cfg.timed:
            assert cfg.u is not None and cfg.y is not None
            self._specs = {"u": StreamSpec.parse(cfg.u, cfg.domain), "y": StreamSpec.parse(cfg.y, cfg.domain)}
            self._decoder = MessageDecoder(cfg.msg_files)
            # the recording holds the resampled samples: say where they came from and the grid period
            cfg.metadata.setdefault("streams", {"u": cfg.u, "y": cfg.y, "period_ns": period_ns(cfg.period),
                                                "hold": cfg.hold, "ros_domain": cfg.domain})
            cfg.metadata.setdefault("dt_ns", period_ns(cfg.period))
        if cfg.foxglove is not None:
            self._foxglove = FoxgloveLive(cfg.foxglove, prefix=cfg.prefix)
        if cfg.record is not None:
            try:
                os.makedirs(cfg.record, exist_ok=True)
                self.recording.open(resume=None)
            except OSError as exc:
                raise ConfigError(f"--record {shorten(cfg.record, 80)}: {exc.strerror or exc}") from None
        try:
            self._session = open_session(zcfg)
        except OnlineWienerError:
            files = list(self.recording.files)
            self._close_all()
            for path in files:  # nothing was recorded: do not leave empty files behind
                try:
                    os.remove(path)
                except OSError:
                    pass
            self.recording.files.clear()
            raise
        self._started = time.monotonic()
        try:
            self._declare()
        except OnlineWienerError:
            self._close_all()
            raise
        except Exception as exc:
            self._close_all()
            raise ConfigError(f"cannot declare the service keys: {str(exc).splitlines()[0][:200] if str(exc) else exc}") \
                from None
        self._worker = threading.Thread(target=self._work, name="identifier-worker", daemon=True)
        self._worker.start()

    def _declare(self) -> None:
        """Declare the plants given by name (token and publisher), the inbox, the queryables."""
        cfg = self.cfg
        for p in cfg.plants:
            if not any(c in p for c in "*$"):
                self._plant(p, self._started)
        if cfg.timed:
            self._inbox = TimedInbox(self._session, cfg.plants[0], self._specs["u"], self._specs["y"],
                                     cfg.capacity, cfg.max_payload)
        else:
            self._inbox = Inbox(self._session, cfg.prefix, cfg.plants, cfg.capacity, cfg.max_payload)
        self.queries.declare(self._session, cfg.plants)
        self._resume_probe = self._session.declare_publisher(key(cfg.prefix, "*", "resume", pattern=True))

    def stop(self, drain_timeout: float = 0.5) -> None:
        """Stop taking samples, drain, publish the last estimates, finalise, undeclare, close."""
        self._drain_deadline = time.monotonic() + drain_timeout
        self._stop_worker.set()
        if self._worker is not None:
            self._worker.join(timeout=drain_timeout + 1.0)
            if self._worker.is_alive():  # inside a long step (a rotation): a complete file beats a fast exit
                self.log("the worker is still busy; waiting for it before closing the recording")
                self._worker.join(timeout=10.0)
        self._close_all()

    def _close_all(self) -> None:
        if self._inbox is not None:
            self._inbox.undeclare()
        self.queries.close()  # queryables first: no query outlives the session
        for query in self._controls.get_many(1 << 10, timeout=0.0):
            self._answer_control(query, None, {"error": "the service is stopping"})
        ents: list[Any] = [self._resume_probe]
        for p in list(self._plants.values()):
            if p.ros2 is not None:
                p.ros2.close()
            ents += [p.token, p.pub]
        close_session(self._session, ents)
        self._session = None
        self.recording.close()  # worker did not finish in time
        if self._foxglove is not None:
            self._foxglove.close()

    # ----------------------------------------------------------------- plants
    def _plant(self, name: str, now: float) -> PlantState | None:
        ps = self._plants.get(name)
        if ps is not None:
            return ps
        if len(self._plants) >= self.cfg.max_plants:
            self._refused["messages_over_limit"] += 1
            if name not in self._refused_plants:
                if len(self._refused_plants) >= 65536:
                    self._refused_plants.clear()
                self._refused_plants.add(name)
                self._refused["plants_over_limit"] += 1
            return None
        cfg = self.cfg
        aligner: Any = (TimedAligner(period_ns(cfg.period), cfg.max_wait, cfg.hold, cfg.window) if cfg.timed
                        else Aligner(cfg.window, cfg.max_wait))
        ps = PlantState(name, OnlineIdentifier(*cfg.orders, **cfg.options), aligner, now, self._new_search())
        self._declare_outputs(ps)
        self._plants[name] = ps
        if self.recording.was_released(name):  # a new identifier: the file holds the old one's samples
            self.recording.restart(ps, now, self._plants.values(), self._feed_quietly)
        return ps

    def _new_search(self) -> Any:
        """A new delay search for a plant (``--delay auto LO HI``), or ``None``."""
        cfg = self.cfg
        return None if cfg.delay_search is None else new_delay_search(cfg.orders, cfg.delay_search, cfg.options)

    def _declare_outputs(self, ps: PlantState) -> None:
        """The plant's estimate publisher, liveliness token, ROS 2 publisher and Foxglove channels."""
        cfg, s = self.cfg, self._session
        ps.pub = s.declare_publisher(key(cfg.prefix, ps.name, "estimate"), **ESTIMATE_QOS)
        ps.token = s.liveliness().declare_token(key(cfg.prefix, ps.name, "alive"))
        if cfg.ros2_out:
            try:
                ps.ros2 = Ros2Publisher(s, cfg.domain, estimate_topic(ps.name), WIENER_ESTIMATE, WIENER_ESTIMATE_HASH)
            except DataError as exc:  # a plant of a pattern whose name is not a ROS 2 name
                self._error(exc)
        if self._foxglove is not None:
            self._foxglove.add_plant(ps.name)

    def _release_idle(self, now: float) -> None:
        """Release the plants without a message for ``plant_idle`` seconds (fed, published, undeclared)."""
        idle = self.cfg.plant_idle
        for ps in [p for p in self._plants.values() if now - p.last_heard >= idle]:
            self._process(ps, now, force=True)
            self._feed(ps, publish=bool(len(ps.pending)))
            del self._plants[ps.name]
            self.recording.released(ps.name)
            self._refused["released_idle"] += 1
            if ps.ros2 is not None:
                ps.ros2.close()
            close_session(None, [ps.token, ps.pub])
            self.log(f"released plant {shorten(ps.name)} after {now - ps.last_heard:.0f} s without a message")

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
            if len(self._controls):
                self._take_controls(now)
            touched = self._ingest(items, now) if items else set()
            tick = now - self._last_tick >= 0.05
            for name in (list(self._plants) if tick else touched):
                ps = self._plants.get(name)
                if ps is not None:
                    self._process(ps, now)
            if tick:
                self._tick(now)
        except Exception as exc:  # never let the worker die
            self._error(exc)

    # --------------------------------------------------------------- controls
    def _take_controls(self, now: float) -> None:
        """Apply the control queries handed over by the query thread, answer them (worker thread)."""
        for query in self._controls.get_many(64, timeout=0.0):
            try:
                plant, reply = self._control(query, now)
                self._answer_control(query, plant, reply)
            except Exception as exc:
                self._error(exc)
                self._answer_control(query, None, {"error": f"{type(exc).__name__}: {str(exc)[:200]}"})

    def _control(self, query: Any, now: float) -> tuple[str | None, dict[str, Any]]:
        """Apply one control; ``(plant, new status)``, or ``(None, {"error": reason})`` when refused."""
        prefix = self.cfg.prefix
        text = str(query.key_expr)
        plant = text[len(prefix) + 1 : -len("/control")] if text.startswith(prefix + "/") else ""
        ps = self._plants.get(plant)
        if ps is None or ps.pub is None:
            why = "name one plant" if any(c in plant for c in "*$") else f"no plant {shorten(plant)!r} here"
            return None, {"plant": plant, "error": why}
        payload = query.payload
        try:
            cmd = parse_control(None if payload is None else payload.to_bytes())
        except OnlineWienerError as exc:
            return None, {"plant": plant, "error": str(exc)}
        self._process(ps, now)
        self._feed(ps, publish=False)  # the control applies between the samples fed so far and the next
        try:
            apply_control(ps.ident, cmd, ps.search)
        except ConfigError as exc:
            return None, {"plant": plant, "error": str(exc)}
        seq = 0 if ps.last_seq is None else ps.last_seq + 1
        self.recording.write_control(ps, {"seq": seq, "t": ps.last_t or 0, **cmd})
        ps.controls += 1
        self.log(f"plant {shorten(plant)}: control {encode(cmd).decode()} before seq {seq}")
        return plant, self.status(plant)

    def _answer_control(self, query: Any, plant: str | None, reply: dict[str, Any]) -> None:
        try:
            if plant is None:
                query.reply_err(encode(reply))
            else:
                query.reply(key(self.cfg.prefix, plant, "control"), encode(reply))
        except Exception:
            pass
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def _error(self, exc: BaseException) -> None:
        self._errors += 1
        text = str(exc)
        msg = f"{exc.__class__.__name__}: {text.splitlines()[0][:200] if text else ''}"
        if msg != self._last_error or self._errors % 1000 == 1:
            self.log(f"error (#{self._errors}): {msg}")
        self._last_error = msg

    def _ingest(self, items: list[Any], recv: float) -> set[str]:
        """Parse the messages of a take and push their samples (u and y of a plant interleaved)."""
        if self._decoder is not None:
            return self._ingest_timed(items, recv)
        maxb, plants = self.cfg.max_payload, self._plants
        taken: dict[str, tuple[PlantState, list[Message], list[Message]]] = {}
        for plant, kind, data in items:
            try:
                entry = taken.get(plant)
                if entry is None:
                    ps = plants.get(plant) or self._plant(plant, recv)
                    if ps is None:
                        continue
                    entry = taken[plant] = (ps, [], [])
                ps = entry[0]
                ps.last_heard = recv
                if data is None:  # larger than max_payload, not copied
                    ps.reject("oversized")
                    continue
                try:
                    msg = parse_payload(data, max_bytes=maxb)
                except PayloadError as exc:
                    ps.reject(exc.reason)
                    continue
                ps.messages[kind] += 1
                ps.samples[kind] += len(msg.values)
                entry[1 if kind == "u" else 2].append(msg)
            except Exception as exc:  # counted; the other items go on
                self._error(exc)
        for ps, ums, yms in taken.values():
            try:
                self._push(ps, ums, yms, recv)
            except Exception as exc:
                self._error(exc)
        return set(taken)

    def _ingest_timed(self, items: list[Any], recv: float) -> set[str]:
        """Decode the messages of the live streams, time them and push them to the grid (:mod:`.timed`)."""
        decoder, specs = self._decoder, self._specs
        assert decoder is not None
        arrival = time.time_ns()
        touched: set[str] = set()
        for plant, kinds, (k, payload, attachment) in items:
            try:
                ps = self._plants.get(plant) or self._plant(plant, recv)
                if ps is None:
                    continue
                touched.add(plant)
                ps.last_heard = recv
                if payload is None:
                    ps.reject("oversized")
                    continue
                try:
                    msg = decoder.decode(specs[kinds[0]], k, payload)
                except DataError as exc:
                    ps.reject(getattr(exc, "reason", "undecodable"))
                    continue
                t, source = message_time(msg, attachment, arrival)
                al = ps.aligner
                for kind in kinds:
                    try:
                        v = specs[kind].path.extract(msg)
                    except DataError:
                        ps.reject(f"{kind}_field")
                        continue
                    ps.messages[kind] += 1
                    ps.samples[kind] += 1
                    al.time_sources[kind][source] += 1
                    al.push(kind, t, v, recv)
            except Exception as exc:  # counted; the other items go on
                self._error(exc)
        return touched

    @staticmethod
    def _push(ps: PlantState, ums: list[Message], yms: list[Message], recv: float) -> None:
        """Push the samples of a take into the aligner, u and y alternately.

        A batch of u and the batch of y with the same ``seq`` values taken
        together then pair as they go, however long they are compared with the
        reorder window.  Batches go as runs (:meth:`~online_wiener.alignment.Aligner.push_runs`,
        the same events as their samples one by one), single samples one by one.
        """
        if any(len(m.values) > 1 for m in ums) or any(len(m.values) > 1 for m in yms):
            ps.aligner.push_runs(ums, yms, recv)  # runs of consecutive seq: pairs by slices
            return
        push = ps.aligner.push  # single samples (a message has at least one)
        nu, ny = len(ums), len(yms)
        for k in range(max(nu, ny)):
            if k < nu:
                m = ums[k]
                push("u", m.seq, m.t, m.values[0], recv)
            if k < ny:
                m = yms[k]
                push("y", m.seq, m.t, m.values[0], recv)

    def _process(self, ps: PlantState, now: float, force: bool = False) -> None:
        events = ps.aligner.pop(now, force=force)
        if not events:
            return
        every = self.cfg.every
        pending = ps.pending
        for k, ev in enumerate(events):
            if k & 255 == 255 and self._past_hard_deadline():
                self._shutdown_dropped += sum(len(e) if type(e) is PairRun else 1 for e in events[k:]
                                              if type(e) is not Gap)
                break
            te = type(ev)
            if te is PairRun:
                self._take_run(ps, ev, every)
                continue
            if te is Gap:
                self._feed(ps, publish=False)
                ps.ident.restart_lags()
                if ps.search is not None:
                    ps.search.restart_lags()
                if ev.restart:
                    self.recording.restart(ps, now, self._plants.values(), self._feed_quietly)
                continue
            pending.append(ev)
            ps.since += 1
            if ps.since >= every:
                self._feed(ps, publish=True)

    def _take_run(self, ps: PlantState, run: PairRun, every: int) -> None:
        """Queue the pairs of ``run``; fed and published where its pairs one by one would be."""
        n, a = len(run), 0
        pending = ps.pending
        while a < n:
            b = min(n, a + max(1, every - ps.since))
            pending.extend(run, a, b)
            ps.since += b - a
            if ps.since >= every:
                self._feed(ps, publish=True)
            a = b

    def _feed_quietly(self, ps: PlantState) -> None:
        self._feed(ps, publish=False)

    def _feed(self, ps: PlantState, publish: bool) -> None:
        """Feed the pending pairs to the identifier (recording them); publish an estimate if asked."""
        p = ps.pending
        n = len(p)
        if not n:
            return
        c = p.columns()
        step = 8192  # bounds the time of one call (shutdown deadline)
        done = 0
        for a in range(0, n, step):
            if a and self._past_hard_deadline():
                self._shutdown_dropped += n - a
                break
            b = min(n, a + step)
            us, ys = (c.u, c.y) if n <= step else (c.u[a:b], c.y[a:b])
            self.recording.write_pairs(ps, a, b)
            one = n == 1  # one pair (an estimate every sample): update, the same bits without the arrays
            try:
                ps.last_est = ps.ident.update(us[0], ys[0]) if one else ps.ident.update_many(us, ys)
            except Exception as exc:  # the identifier keeps its state on errors; count and go on
                self._error(exc)
            if ps.search is not None and not ps.ident.frozen:  # frozen: the search stops too
                try:
                    if one:
                        ps.search.update(us[0], ys[0])
                    else:
                        ps.search.update_many(us, ys)
                except Exception as exc:
                    self._error(exc)
            done = b
        ps.fed += done
        if self._foxglove is not None:
            self._log_samples(ps.name, c.lists(0, done))
        ps.last_seq = int(c.seq[done - 1])
        ps.last_t = int(c.ty[done - 1])
        ty = c.ty[:done]
        ps.lat_pending.extend(ty.tolist() if isinstance(ty, np.ndarray) else ty)
        p.clear()
        if publish:
            self._publish(ps)

    def _log_samples(self, plant: str, c: Columns) -> None:
        """The fed u/y samples to Foxglove (log time = sample time), while a viewer subscribes."""
        fx = self._foxglove
        assert fx is not None
        for kind, times, values in (("u", c.tu, c.u), ("y", c.ty, c.y)):
            if fx.subscribed(plant, kind):
                for i in range(len(c.seq)):
                    fx.log_sample(plant, kind, c.seq[i], times[i], values[i])

    def _past_hard_deadline(self) -> bool:
        return self._stop_worker.is_set() and time.monotonic() > self._drain_deadline + 0.4

    def _publish(self, ps: PlantState) -> None:
        est, seq, t = ps.last_est, ps.last_seq, ps.last_t
        if est is None or seq is None or t is None:
            return
        if ps.pub is None:  # a standby plant: no output
            return
        msg: dict[str, Any] | None = None
        if ps.search is not None:  # the search's delay and model over the identifier's message
            est = msg = estimate_message(est, seq, t, ps.choice())
        data = self.recording.write_estimate(ps, est, seq, t)
        if msg is None and (ps.ros2 is not None or self._foxglove):
            msg = estimate_message(est, seq, t)
        if data is None:
            data = encode(msg) if msg is not None else estimate_payload(est, seq, t)
        ps.pub.put(data)
        if ps.ros2 is not None:
            try:
                ps.ros2.put(estimate_cdr(msg))
            except OnlineWienerError as exc:
                self._error(exc)
        if self._foxglove is not None:
            self._foxglove.log(ps.name, "estimate", msg)
            model = self.model(ps.name)
            if model is not None:
                self._foxglove.log(ps.name, "model", model)
        done = time.time_ns()
        ps.latency.extend([done - ty for ty in ps.lat_pending])
        ps.lat_pending = []
        ps.last_data = data
        ps.estimates += 1
        ps.since = 0

    def _tick(self, now: float) -> None:
        self._last_tick = now
        for ps in self._plants.values():
            ps.tick(now)
        self.recording.tick(now, self._plants.values(), self._feed_quietly)
        self._release_idle(now)
        if now - self._resume_at >= RESUME_S and self._resume_probe is not None and is_matched(self._resume_probe):
            self._resume_at = now
            self._publish_resume()

    def _publish_resume(self) -> None:
        """Put every plant's resume state on ``<prefix>/<plant>/resume`` (for a standby service)."""
        for ps in list(self._plants.values()):
            if ps.pub is None:
                continue
            self._feed(ps, publish=False)
            self._session.put(key(self.cfg.prefix, ps.name, "resume"), encode(ps.resume_state()))

    def _finish(self) -> None:
        """Feed what is pending, publish the last estimates, close the recording."""
        for ps in list(self._plants.values()):
            try:
                self._process(ps, time.monotonic(), force=True)
                if len(ps.pending):
                    self._feed(ps, publish=True)
                elif ps.last_data is not None and ps.pub is not None:
                    ps.pub.put(ps.last_data)  # the last estimate again, for late subscribers
                if ps.last_data is not None:
                    self.final_estimates[ps.name] = ps.last_data
            except Exception as exc:
                self._error(exc)
        self.recording.close()

    # ---------------------------------------------------------------- answers
    def model(self, plant: str) -> dict[str, Any] | None:
        """The latest model of ``plant`` as JSON-able dict (with ``n``), or ``None`` before the first."""
        ps = self._plants.get(plant)
        if ps is None or ps.last_est is None:
            return None
        est = ps.last_est
        choice = ps.choice()
        d = (choice.model if choice is not None and choice.model is not None else est.model).to_dict()
        d.update({"plant": plant, "n": int(est.n), "stage": est.stage, "seq": ps.last_seq, "t": ps.last_t})
        return jsonable(d)

    def status(self, plant: str) -> dict[str, Any]:
        """The counters of ``plant`` (see the README's status table)."""
        ps = self._plants[plant]
        inbox = self._inbox
        refused = dict(self._refused)
        refused["invalid_names"] = inbox.invalid_names if inbox is not None else 0
        refused["queries_dropped"] = self.queries.dropped
        refused["rotations_deferred"] = self.recording.deferred
        d: dict[str, Any] = {"plant": plant, "version": __version__, "pid": os.getpid(),
                             "uptime_s": round(time.monotonic() - self._started, 3), "orders": list(self.cfg.orders),
                             "every": self.cfg.every}
        d.update(ps.counters())
        if isinstance(ps.aligner, TimedAligner):
            d["time_pairing"] = ps.aligner.status()
        d.update({
            "queue": {"capacity": self.cfg.capacity},
            "queue_bytes": self.cfg.queue_bytes,
            "plants": len(self._plants),
            "plants_over_limit": refused["plants_over_limit"],
            "refused": refused,
            "errors": self._errors,
            "recording": self.recording.path,
            "recording_error": self.recording.error,
            "shutdown_dropped": self._shutdown_dropped,
        })
        return jsonable(d)
