"""A standby identifier service (``online-wiener serve --standby``): takes over when the primary dies.

The standby runs with the primary's configuration and holds no output while the primary's
liveliness token ``<prefix>/<plant>/alive`` exists: it declares no estimate publisher, no
token and no queryable.  It receives the plants' u/y samples as the primary does (aligned by
the same policy, kept as the last ``window`` pairs per plant) and the resume states the primary
publishes every :data:`~online_wiener.service.identifier.RESUME_S` second on
``<prefix>/<plant>/resume`` while a standby listens (the identifier state, ``fed``, ``since``
and ``next_seq``, as in a rotated recording).  When a plant's token vanishes (the primary
stopped, or its machine or process died: Zenoh drops the token with the session), the standby
takes the plant over: it restores the identifier from the latest resume state, feeds the pairs
from ``next_seq`` on (restarting the lag buffers where ``seq`` jumps), declares the plant's
publisher and token and, at its first takeover, the queryables and the recording; from then on
it is the plant's service.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import zenoh

from ..alignment import Aligner, PairRun
from ..contract import key, parse_json, plant_problem, shorten
from ..errors import ConfigError, DataError
from ..online.delay_search import DelaySearch
from ..recursive import OnlineIdentifier
from ..transport import Inbox, close_session
from .identifier import IdentifierService
from .plant import PlantState

__all__ = ["StandbyService"]


class StandbyService(IdentifierService):
    """The identifier service in standby (see the module docstring); :attr:`takeovers` records each takeover."""

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        if self.cfg.timed:
            raise ConfigError("--standby takes our own sample keys; streams paired by time (--u/--y) have no standby")
        self._active: set[str] = set()
        self._states: dict[str, dict[str, Any]] = {}
        self._pairs: dict[str, deque[tuple[int, int, float, int, float]]] = {}
        self._subs: list[Any] = []
        self._outputs = False
        #: ``(plant, monotonic time of the token's deletion seen, pairs fed from the buffer)``
        self.takeovers: list[tuple[str, float, int]] = []

    def _declare(self) -> None:
        cfg, s = self.cfg, self._session
        self._inbox = Inbox(s, cfg.prefix, cfg.plants, cfg.capacity, cfg.max_payload)
        for p in cfg.plants:
            self._subs.append(s.declare_subscriber(key(cfg.prefix, p, "resume", pattern=True),
                                                   zenoh.handlers.RingChannel(4 * cfg.max_plants)))
            self._subs.append(s.liveliness().declare_subscriber(key(cfg.prefix, p, "alive", pattern=True),
                                                                history=True, handler=zenoh.handlers.RingChannel(
                                                                    4 * cfg.max_plants)))
        self.log("standby: no output while the primary's tokens exist")

    def _close_all(self) -> None:
        close_session(None, self._subs)
        self._subs = []
        super()._close_all()

    # --------------------------------------------------------------- plants
    def _plant(self, name: str, now: float) -> PlantState | None:
        if name in self._active:
            return super()._plant(name, now)
        ps = self._plants.get(name)
        if ps is not None:
            return ps
        if len(self._plants) >= self.cfg.max_plants:
            self._refused["messages_over_limit"] += 1
            return None
        ps = PlantState(name, None, Aligner(self.cfg.window, self.cfg.max_wait), now)  # no identifier, no output yet
        self._plants[name] = ps
        return ps

    def _feed(self, ps: PlantState, publish: bool) -> None:
        if ps.name in self._active:
            return super()._feed(ps, publish)
        buf = self._pairs.get(ps.name)
        if buf is None:
            buf = self._pairs[ps.name] = deque(maxlen=self.cfg.window)
        p = ps.pending
        buf.extend(zip(*p.columns().lists(0, len(p))))
        p.clear()
        ps.since = 0

    def _process(self, ps: PlantState, now: float, force: bool = False) -> None:
        if ps.ident is None:  # standby: pairs are kept, gaps show as jumps of seq
            for ev in ps.aligner.pop(now, force=force):
                if type(ev) is tuple:
                    ps.pending.append(ev)
                elif type(ev) is PairRun:
                    ps.pending.extend(ev)
            self._feed(ps, publish=False)
            return
        super()._process(ps, now, force)

    # -------------------------------------------------------------- takeover
    def _tick(self, now: float) -> None:
        self._poll()
        super()._tick(now)

    def _poll(self) -> None:
        resume, alive = self._subs[0::2], self._subs[1::2]
        head = len(self.cfg.prefix) + 1
        for sub in resume:
            while (smp := sub.try_recv()) is not None:
                name = str(smp.key_expr)[head:-len("/resume")]
                try:
                    entry = parse_json(smp.payload.to_bytes())
                    if plant_problem(name) is None and isinstance(entry, dict) and isinstance(entry.get("state"), dict):
                        self._states[name] = entry
                except DataError:  # a malformed state is ignored
                    pass
        for sub in alive:
            while (smp := sub.try_recv()) is not None:
                name = str(smp.key_expr)[head:-len("/alive")]
                if smp.kind == zenoh.SampleKind.DELETE and plant_problem(name) is None and name not in self._active:
                    self._take_over(name, time.monotonic())

    def _take_over(self, name: str, seen: float) -> None:
        ps = self._plants.get(name) or self._plant(name, seen)
        if ps is None:
            return
        entry = self._states.get(name)
        nxt = None
        ps.ident = OnlineIdentifier(*self.cfg.orders, **self.cfg.options)
        ps.search = self._new_search()
        if entry is not None:
            try:
                ps.ident = OnlineIdentifier.from_state_dict(entry["state"])
                if ps.search is not None and isinstance(entry.get("search"), dict):
                    ps.search = DelaySearch.from_state_dict(entry["search"])
                ps.fed = int(entry.get("fed", 0))
                ps.since = int(entry.get("since", 0)) % self.cfg.every
                nxt = entry.get("next_seq")
            except Exception as exc:  # an unusable state: start afresh
                self._error(exc)
        self._active.add(name)
        s = self._session
        self._declare_outputs(ps)  # publisher, token, ROS 2 publisher and Foxglove channels as the primary's
        if not self._outputs:
            self._outputs = True
            self.queries.declare(s, self.cfg.plants)
            self._resume_probe = s.declare_publisher(key(self.cfg.prefix, "*", "resume", pattern=True))
            if self.cfg.record is not None:
                try:
                    self.recording.open(resume=None)
                except OSError as exc:
                    self.recording.failed(exc)
        pairs = [p for p in self._pairs.pop(name, ()) if type(nxt) is not int or p[0] >= nxt]
        prev = nxt if type(nxt) is int else (pairs[0][0] if pairs else None)
        for pair in pairs:
            if prev is not None and pair[0] != prev:
                self._feed(ps, publish=False)
                ps.ident.restart_lags()
                if ps.search is not None:
                    ps.search.restart_lags()
            prev = pair[0] + 1
            ps.pending.append(pair)
            ps.since += 1
            if ps.since >= self.cfg.every:
                self._feed(ps, publish=True)
        self._feed(ps, publish=False)
        self.takeovers.append((name, seen, len(pairs)))
        self.log(f"took over plant {shorten(name)} (state {'of the primary' if entry else 'none: a new identifier'}, "
                 f"{len(pairs)} buffered pairs fed)")
