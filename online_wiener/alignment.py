"""Alignment of the ``u`` and ``y`` streams of a plant by ``seq``: one policy, live and from files.

Sample ``i`` of the system (1) pairs ``u_i`` and ``y_i`` with the same
``seq``.  :class:`Aligner` turns the two streams into pairs in ``seq`` order;
the live service pushes the samples as they arrive, the recording reader
(:mod:`online_wiener.mcap_reader`) pushes a file's samples in file order with
an unbounded window and takes every complete pair at the end.  Both report the
same counters (:data:`COUNTERS`), so that a replay restarts the identifier's
lag buffers exactly where the live service did.  The policy:

``duplicates``
    a ``seq`` already received on the same stream (pending or already used)
    is dropped (the first one wins).
``out_of_order``
    a ``seq`` lower than an earlier one on the same stream: kept, and put in
    its place.
start
    alignment starts at the lowest ``seq`` received before the first pair (or
    gap) is decided.
``late``
    a ``seq`` below the next expected one that was skipped by a gap (or
    precedes the start) is dropped.
``gaps``, ``gap_samples``
    when the next pair stays incomplete while a later complete pair waits for
    ``max_wait`` seconds, or when a sample arrives ``window`` or more ahead of
    the next expected ``seq``, the missing ``seq`` values are skipped: a
    :class:`Gap` event is emitted (the service restarts the identifier's lag
    buffers and keeps the estimates).  ``gaps`` counts the places where the
    paired ``seq`` values are not consecutive (skips with no pair between
    them are one gap), ``gap_samples`` the skipped ``seq`` values.
``unpaired``
    a sample dropped because its partner never came (it was skipped by a gap,
    or pending at a restart or at the end of a file).
``restarts``
    a ``seq`` more than ``window`` *below* the next expected one means that the
    source restarted its numbering: pending samples are dropped (counted in
    ``gap_samples`` and ``unpaired``), a :class:`Gap` with ``restart=True`` is
    emitted and alignment starts again at that ``seq``.
``pairs``
    pairs emitted.

Every operation costs O(log n) in the number ``n`` of buffered samples
(heaps of the pending ``seq`` values, of the complete pairs and of the
skipped ranges), never a scan of the buffer: a stream running far ahead of
the other costs the same per sample as an aligned one.  The buffer holds at
most ``2 window`` samples.
"""

from __future__ import annotations

import heapq
import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError, DataError

__all__ = ["Gap", "Aligner", "COUNTERS"]

#: The counters of the alignment policy (status keys of the service, ``PlantData.counts`` of the reader).
COUNTERS = ("duplicates", "out_of_order", "late", "unpaired", "gaps", "gap_samples", "restarts")

#: Skipped ranges remembered to tell a late sample from a duplicate.
_SKIPPED_KEEP = 4096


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
    window : int or None
        Largest distance (in ``seq``) between the next expected sample and a
        buffered one; bounds the memory to ``2 window`` samples.  ``None``:
        unbounded (a recording, whose samples are all in memory anyway).
    max_wait : float
        Seconds an incomplete next pair may hold back a later complete pair
        before the missing samples are declared lost (a gap).

    :meth:`push` takes samples in any order, :meth:`pop` returns the events in
    ``seq`` order: a pair ``(seq, t_u, u, t_y, y)`` or a :class:`Gap`.  The
    policy is in the module docstring; the counters are attributes
    (:data:`COUNTERS` and ``pairs``).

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

    def __init__(self, window: int | None = 4096, max_wait: float = 0.5) -> None:
        if window is not None and not (type(window) is int and window >= 1):
            raise ConfigError(f"reorder window must be an integer >= 1, got {window!r}")
        if not (isinstance(max_wait, (int, float)) and max_wait >= 0
                and (math.isfinite(max_wait) or max_wait == math.inf)):
            raise ConfigError(f"max_wait must be a number >= 0, got {max_wait!r}")
        self.window = window
        self.max_wait = float(max_wait)
        self._d: dict[str, dict[int, tuple[int, float]]] = {"u": {}, "y": {}}
        self._h: dict[str, list[int]] = {"u": [], "y": []}  # pending seq values (lazy deletion)
        self._both: list[int] = []  # complete pairs (lazy deletion)
        self._top = {"u": -1, "y": -1}  # highest seq kept per stream
        self._next: int | None = None
        self._start: int | None = None
        self._skip_lo: list[int] = []
        self._skip_hi: list[int] = []
        self._stall: float | None = None
        self._fixed = False  # whether a pair or a gap has been decided (the start is then fixed)
        self._gap_open = False  # a gap was decided and no pair since
        self._out: list[Any] = []
        self.duplicates = 0
        self.out_of_order = 0
        self.late = 0
        self.unpaired = 0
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
        return len(self._d["u"]) + len(self._d["y"])

    # ------------------------------------------------------------- internals
    def _was_skipped(self, seq: int) -> bool:
        if self._start is not None and seq < self._start:
            return True
        i = bisect_right(self._skip_lo, seq) - 1
        return i >= 0 and seq < self._skip_hi[i]

    def _remember_skip(self, lo: int, hi: int) -> None:
        los, his = self._skip_lo, self._skip_hi
        if his and his[-1] == lo:
            his[-1] = hi
            return
        los.append(lo)
        his.append(hi)
        if len(los) > 2 * _SKIPPED_KEEP:  # amortised: the oldest ranges are forgotten
            del los[:_SKIPPED_KEEP], his[:_SKIPPED_KEEP]

    def _drop_below(self, resume: int) -> None:
        """Drop the pending samples below ``resume`` (they lost their turn: unpaired)."""
        for kind in ("u", "y"):
            d, h = self._d[kind], self._h[kind]
            while h and h[0] < resume:
                k = heapq.heappop(h)
                if d.pop(k, None) is not None:
                    self.unpaired += 1

    def _min_complete(self) -> int | None:
        both, nxt = self._both, self._next
        u, y = self._d["u"], self._d["y"]
        while both and (nxt is None or both[0] < nxt or both[0] not in u or both[0] not in y):
            heapq.heappop(both)
        return both[0] if both else None

    def _skip(self, resume: int, restart: bool = False) -> None:
        nxt = self._next
        assert nxt is not None
        if restart:
            n = self.pending
            self.gap_samples += n
            self.unpaired += n
            for kind in ("u", "y"):
                self._d[kind].clear()
                self._h[kind].clear()
                self._top[kind] = -1
            self._both.clear()
            self._skip_lo.clear()
            self._skip_hi.clear()
            self._start = resume
            self.restarts += 1
            self.gaps += 1
        else:
            self._drop_below(resume)
            self._remember_skip(nxt, resume)
            self.gap_samples += resume - nxt
            if not self._gap_open:
                self.gaps += 1
        out = self._out
        last = out[-1] if out else None
        if not restart and type(last) is Gap and last.resume == nxt and not last.restart:
            out[-1] = Gap(last.first, resume)  # no pair between the two skips: one gap
        else:
            out.append(Gap(nxt, resume, restart))
        self._fixed = True
        self._gap_open = True
        self._next = resume
        self._stall = None

    def _emit_ready(self) -> bool:
        nxt = self._next
        if nxt is None:
            return False
        u, y, out = self._d["u"], self._d["y"], self._out
        start = nxt
        while nxt in u and nxt in y:
            tu, uv = u.pop(nxt)
            ty, yv = y.pop(nxt)
            out.append((nxt, tu, uv, ty, yv))
            nxt += 1
        if nxt == start:
            return False
        self._next = nxt
        self.pairs += nxt - start
        self._fixed = True
        self._gap_open = False
        for h in (self._h["u"], self._h["y"], self._both):  # the used seq values leave the heaps
            while h and h[0] < nxt:
                heapq.heappop(h)
        return True

    def _make_room(self, seq: int) -> None:
        """``seq`` is ``window`` or more ahead: decide everything below ``seq - window + 1``."""
        assert self.window is not None
        self._emit_ready()
        base = seq - self.window + 1
        while self._next is not None and self._next < base:
            c = self._min_complete()
            if c is not None and c < base:
                if c > self._next:
                    self._skip(c)
                self._emit_ready()
                continue
            self._drop_below(base)
            hu, hy = self._h["u"], self._h["y"]
            self._skip(min(seq, hu[0] if hu else seq, hy[0] if hy else seq))

    # ----------------------------------------------------------------- API
    def push(self, kind: str, seq: int, t: int, value: float, now: float) -> bool:
        """Buffer sample ``seq`` of stream ``kind`` (``'u'`` or ``'y'``); return whether it was kept."""
        mine = self._d.get(kind)
        if mine is None:
            raise DataError(f"stream kind must be 'u' or 'y', got {str(kind)[:20]!r}")
        nxt, window = self._next, self.window
        if nxt is None:
            self._next = self._start = nxt = seq
        elif seq < nxt:
            if not self._fixed and (window is None or nxt - seq < window):
                self._next = self._start = nxt = seq  # nothing decided yet: start at the lowest seq
            elif window is not None and nxt - seq > window:
                self._emit_ready()
                self._skip(seq, restart=True)
            elif self._was_skipped(seq):
                self.late += 1
                return False
            else:
                self.duplicates += 1
                return False
        elif window is not None and seq >= nxt + window:
            self._make_room(seq)
        if seq in mine:
            self.duplicates += 1
            return False
        if seq < self._top[kind]:
            self.out_of_order += 1
        else:
            self._top[kind] = seq
        mine[seq] = (t, value)
        heapq.heappush(self._h[kind], seq)
        if seq in self._d["y" if kind == "u" else "u"]:
            heapq.heappush(self._both, seq)
        return True

    def pop(self, now: float, force: bool = False) -> list[Any]:
        """The events that are decided at monotonic time ``now`` (seconds), in ``seq`` order.

        With ``force`` (at shutdown, at the end of a file) missing samples are
        skipped without waiting, so that every complete pair is returned.
        """
        while True:
            if self._emit_ready():
                self._stall = None
            c = self._min_complete()
            if c is None:
                self._stall = None
                break
            if self._stall is None:
                self._stall = now
            if now - self._stall < self.max_wait and not force:
                break
            self._skip(c)
        out, self._out = self._out, []
        return out

    def finish(self) -> list[Any]:
        """Every remaining complete pair (as ``pop(force=True)``); the samples left are ``unpaired``."""
        out = self.pop(0.0, force=True)
        self.unpaired += self.pending
        for kind in ("u", "y"):
            self._d[kind].clear()
            self._h[kind].clear()
        self._both.clear()
        return out

    def stats(self) -> dict[str, int]:
        """The counters (:data:`COUNTERS`, ``pairs`` and ``pending``) as a dict."""
        d = {name: getattr(self, name) for name in COUNTERS}
        d["pairs"] = self.pairs
        d["pending"] = self.pending
        return d
