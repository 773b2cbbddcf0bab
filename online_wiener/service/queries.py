"""The queryables of the identifier service: ``<prefix>/<plant>/model``, ``/status`` and ``/control``."""

from __future__ import annotations

import json
import threading
import time
from typing import Any, Callable

import zenoh

from ..contract import key
from ..transport import BoundedQueue

__all__ = ["QueryServer"]

#: Seconds a status answered to a wildcard query may be old (a wildcard query over many plants
#: would otherwise build every status again: 100 such queries a second stalled the answers).
WILDCARD_STATUS_AGE = 0.5


class QueryServer:
    """Answers the model and status queries of the service's plants on a thread of its own.

    The Zenoh callback of a queryable only puts the query into a bounded queue
    (a full queue refuses it, counted in :attr:`dropped`); the query thread
    answers, so no reply is ever built on a Zenoh receiving thread.  A query
    with a key expression gets one reply per matching plant; answers to
    wildcard queries reuse a status at most :data:`WILDCARD_STATUS_AGE`
    seconds old.  :meth:`close` undeclares the queryables first, then stops
    the thread and drops the queries still queued, so no query outlives the
    session.

    Parameters
    ----------
    prefix : str
        Key prefix.
    plants : callable
        Returns the current ``{name: state}`` of the plants (read-only).
    status, model : callable
        ``status(name) -> dict`` and ``model(name) -> dict | None``.
    on_error : callable
        Receives the exceptions of the query thread.
    on_control : callable, optional
        Takes a ``/control`` query over (the worker answers it; ``False``: refused, busy).
    """

    def __init__(self, prefix: str, plants: Callable[[], dict[str, Any]], status: Callable[[str], dict[str, Any]],
                 model: Callable[[str], dict[str, Any] | None], on_error: Callable[[BaseException], None],
                 on_control: Callable[[Any], bool] | None = None) -> None:
        self._on_control = on_control
        self.prefix = prefix
        self._plants = plants
        self._status = status
        self._model = model
        self._on_error = on_error
        self._queue = BoundedQueue(256)
        self._queryables: list[Any] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cache: dict[str, tuple[float, str]] = {}
        self.answered = 0

    @property
    def dropped(self) -> int:
        """Queries refused because the queue was full."""
        return self._queue.dropped

    def declare(self, session: Any, patterns: list[str]) -> None:
        """Declare the queryables of ``patterns`` and start the query thread."""
        for p in patterns:
            for kind in ("model", "status") + (("control",) if self._on_control is not None else ()):
                # a direct callback (it only queues the query): an indirect one runs in a Python thread of
                # zenoh's that may still be alive when the interpreter exits, which aborts the process
                self._queryables.append(session.declare_queryable(
                    key(self.prefix, p, kind, pattern=True),
                    zenoh.handlers.Callback(self._callback(kind), indirect=False)))
        self._thread = threading.Thread(target=self._serve, name="identifier-queries", daemon=True)
        self._thread.start()

    def _callback(self, kind: str) -> Callable[[Any], None]:
        put = self._queue.put

        def on_query(query: Any) -> None:
            put((kind, query))

        return on_query

    def close(self) -> None:
        """Undeclare the queryables, stop the thread, drop the queries left (before the session closes)."""
        qs, self._queryables = self._queryables, []
        for q in qs:
            try:
                q.undeclare()
            except Exception:
                pass
        self._stop.set()
        self._queue.wake()
        if self._thread is not None:
            # never leave the thread inside a reply: a daemon thread still in Zenoh's code when the
            # interpreter exits aborts the process ("FATAL: exception not rethrown") on a loaded machine
            self._thread.join(timeout=10.0)
        for _kind, query in self._queue.get_many(1 << 20, timeout=0.0):
            self._drop(query)

    @staticmethod
    def _drop(query: Any) -> None:
        try:
            query.drop()
        except Exception:
            pass

    def _serve(self) -> None:
        while not self._stop.is_set():
            for kind, query in self._queue.get_many(64, timeout=0.1):
                handed = False
                try:
                    if not self._stop.is_set():
                        if kind == "control":
                            assert self._on_control is not None
                            handed = self._on_control(query)
                            if not handed:
                                query.reply_err(json.dumps({"error": "the service is busy with other controls"}))
                        else:
                            self._answer(kind, query)
                except Exception as exc:
                    self._on_error(exc)
                finally:
                    if not handed:
                        self._drop(query)

    def _answer(self, kind: str, query: Any) -> None:
        qk = query.key_expr
        text = str(qk)
        wildcard = "*" in text or "$" in text
        for name in list(self._plants()):
            if self._stop.is_set():
                return
            k = key(self.prefix, name, kind)
            if wildcard:
                if not zenoh.KeyExpr(k).intersects(qk):
                    continue
            elif k != text:
                continue
            if kind == "status":
                query.reply(k, self._status_json(name, wildcard))
            else:
                m = self._model(name)
                if m is None:
                    query.reply_err(json.dumps({"plant": name, "n": 0, "error": "no estimate yet"}))
                else:
                    query.reply(k, json.dumps(m, allow_nan=False))
            self.answered += 1

    def _status_json(self, name: str, cached: bool) -> str:
        now = time.monotonic()
        if cached:
            hit = self._cache.get(name)
            if hit is not None and now - hit[0] <= WILDCARD_STATUS_AGE:
                return hit[1]
        text = json.dumps(self._status(name), allow_nan=False)
        if len(self._cache) > 4 * 65536:
            self._cache.clear()
        self._cache[name] = (now, text)
        return text
