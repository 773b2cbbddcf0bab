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

Runs.  Batch messages carry runs of consecutive ``seq``: :meth:`Aligner.push_runs`
takes the runs of both streams at once and gives what :meth:`Aligner.push`
gives on their samples, u and y alternately, sample by sample.  While every
buffered sample of each stream lies in one run that starts at the next
expected ``seq`` (the regular case: each stream goes on where it stopped), the
runs are kept as arrays, a u run and the y run of the same ``seq`` range pair
in one operation and the pairs come out of :meth:`Aligner.pop` as one
:class:`PairRun`; the reorder window then cuts the runs where
:meth:`Aligner.push` would decide pairs or gaps, at the same places.  Any
other case (an overlap, a duplicate, a gap, a reorder, a restart, a single
:meth:`Aligner.push`) puts the runs' samples into the per-sample buffer and
goes on sample by sample, until the buffer is again one run per stream from
the next expected ``seq``.  Both ways give the same events and counters.
"""

from __future__ import annotations

import heapq
import math
from bisect import bisect_right
from collections import deque
from dataclasses import dataclass
from itertools import zip_longest
from typing import Any, Iterator, Sequence

import numpy as np

from .errors import ConfigError, DataError

__all__ = ["Gap", "PairRun", "Aligner", "COUNTERS"]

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


@dataclass(frozen=True, slots=True, eq=False)
class PairRun:
    """The pairs of ``seq`` values ``seq .. seq+len-1``, as columns (an event of :meth:`Aligner.pop`).

    The same pairs as the tuples ``(seq + k, tu[k], u[k], ty[k], y[k])``:
    ``tu``, ``ty`` are int64 arrays (ns), ``u``, ``y`` float64 arrays.
    """

    seq: int
    tu: np.ndarray
    u: np.ndarray
    ty: np.ndarray
    y: np.ndarray

    def __len__(self) -> int:
        return len(self.u)

    def seqs(self) -> np.ndarray:
        """The ``seq`` column (int64)."""
        return np.arange(self.seq, self.seq + len(self.u), dtype=np.int64)

    def pairs(self) -> list[tuple[int, int, float, int, float]]:
        """The pairs as the tuples :meth:`Aligner.push` gives (Python numbers)."""
        s = self.seq
        return [(s + k, a, b, c, d) for k, (a, b, c, d) in
                enumerate(zip(self.tu.tolist(), self.u.tolist(), self.ty.tolist(), self.y.tolist()))]


_INT64 = 1 << 63
_FLOAT = {float}


class _Run:
    """The buffered samples of one stream, ``seq`` values ``next .. next+n-1``, as array pieces."""

    __slots__ = ("pieces", "n")

    def __init__(self) -> None:
        self.pieces: deque[tuple[np.ndarray, np.ndarray]] = deque()  # (t int64, value float64)
        self.n = 0

    def add(self, t: np.ndarray, v: np.ndarray) -> None:
        if len(v):
            self.pieces.append((t, v))
            self.n += len(v)

    def take(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The first ``n`` samples (t, value), removed."""
        ts, vs = [], []
        pieces = self.pieces
        self.n -= n
        while n:
            t, v = pieces[0]
            k = len(v)
            if k <= n:
                pieces.popleft()
                ts.append(t)
                vs.append(v)
                n -= k
            else:
                ts.append(t[:n])
                vs.append(v[:n])
                pieces[0] = (t[n:], v[n:])
                n = 0
        if len(vs) == 1:
            return ts[0], vs[0]
        return np.concatenate(ts), np.concatenate(vs)

    def clear(self) -> None:
        self.pieces.clear()
        self.n = 0

    def samples(self) -> Iterator[tuple[int, float]]:
        """``(t, value)`` of every sample, in ``seq`` order (Python numbers)."""
        for t, v in self.pieces:
            yield from zip(t.tolist(), v.tolist())


def _run_arrays(runs: Sequence[Any], start: int, top: int) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """The ``(t, value)`` arrays of ``runs`` when they follow each other from ``start`` (none below
    ``top``), their times fit int64 and their values are floats; else ``None``."""
    if not runs:
        return []
    if runs[0][0] < top:
        return None
    out = []
    s = start
    for seq, t, dt, values in runs:
        n = len(values)
        if (type(seq) is not int or seq != s or type(t) is not int or type(dt) is not int or not n
                or t < 0 or dt < 0 or t + (n - 1) * dt >= _INT64):
            return None
        if isinstance(values, np.ndarray):
            if values.dtype != np.float64 or values.ndim != 1:
                return None
            v = values
        elif set(map(type, values)) == _FLOAT:
            v = np.array(values, dtype=np.float64)
        else:
            return None  # not floats: the arrays would not give them back as they are
        tt = np.arange(n, dtype=np.int64)
        if dt != 1:
            tt *= dt
        if t:
            tt += t
        out.append((tt, v))
        s += n
    return out if s < _INT64 else None


class _Cursor:
    """Position in the samples of a stream's runs of one take (the concatenation of their arrays)."""

    __slots__ = ("arrs", "seq0", "i", "end", "_k", "_off")

    def __init__(self, arrs: list[tuple[np.ndarray, np.ndarray]], seq0: int) -> None:
        self.arrs = arrs
        self.seq0 = seq0  # seq of sample 0
        self.i = 0  # next sample to add
        self.end = sum(len(v) for _, v in arrs)
        self._k = 0  # the array of sample i, and its first sample
        self._off = 0

    def rest(self) -> Iterator[tuple[int, int, float]]:
        """The samples ``(seq, t, value)`` from ``i`` on (Python numbers)."""
        s, a = self.seq0 + self.i, self.i - self._off
        for t, v in self.arrs[self._k:]:
            for tt, vv in zip(t[a:].tolist(), v[a:].tolist()):
                yield s, tt, vv
                s += 1
            a = 0

    def add_to(self, run: _Run, j: int) -> None:
        """Add samples ``i .. j-1`` to ``run``."""
        while self.i < j:
            t, v = self.arrs[self._k]
            a = self.i - self._off
            b = min(len(v), j - self._off)
            run.add(t[a:b] if a or b < len(v) else t, v[a:b] if a or b < len(v) else v)
            self.i = self._off + b
            if b == len(v):
                self._k += 1
                self._off += len(v)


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

    :meth:`push` takes samples in any order, :meth:`push_runs` runs of
    consecutive samples, :meth:`pop` returns the events in ``seq`` order: a
    pair ``(seq, t_u, u, t_y, y)``, a :class:`PairRun` of pairs (from runs) or
    a :class:`Gap`.  The policy is in the module docstring; the counters are
    attributes (:data:`COUNTERS` and ``pairs``).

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
    >>> _ = al.push_runs([(5, 50, 10, [0.5, 0.25, 0.125])], [(5, 51, 10, [1.0, 2.0])], now=0.5)
    >>> run, = al.pop(now=0.5)
    >>> run.pairs(), al.pending
    ([(5, 50, 0.5, 51, 1.0), (6, 60, 0.25, 61, 2.0)], 1)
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
        self._run = {"u": _Run(), "y": _Run()}  # runs from next_seq on, while the dicts are empty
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
        return len(self._d["u"]) + len(self._d["y"]) + self._run["u"].n + self._run["y"].n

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

    # ------------------------------------------------------------------ runs
    def _emit_runs(self) -> None:
        """The pairs of the two runs (from ``next_seq``), as one :class:`PairRun` (as :meth:`_emit_ready`)."""
        ru, ry = self._run["u"], self._run["y"]
        m = min(ru.n, ry.n)
        if not m:
            return
        tu, uv = ru.take(m)
        ty, yv = ry.take(m)
        nxt = self._next
        assert nxt is not None
        self._out.append(PairRun(nxt, tu, uv, ty, yv))
        self._next = nxt + m
        self.pairs += m
        self._fixed = True
        self._gap_open = False

    def _room_runs(self, seq: int, kind: str) -> None:
        """:meth:`_make_room` for ``seq`` of stream ``kind`` while the buffer is the two runs."""
        assert self.window is not None and self._next is not None
        self._emit_runs()
        base = seq - self.window + 1
        nxt = self._next
        if nxt < base:  # the other stream is empty (what it had is paired): drop, skip
            self._run[kind].take(base - nxt)
            self.unpaired += base - nxt
            self._skip(base)

    def _take_runs(self, kind_runs: dict[str, list[tuple[np.ndarray, np.ndarray]]]) -> tuple[_Cursor, _Cursor, bool]:
        """Add the runs of both streams to the two runs, as :meth:`push` on their samples u, y alternately.

        Sample ``j`` of the u runs is pushed before sample ``j`` of the y runs and after sample
        ``j - 1`` of the y runs.  The pushes that reach ``window`` ahead of ``next_seq`` are the
        only ones that decide something: the samples before such a push are added at once.
        The two cursors, and whether every sample was taken; if not, the cursors are at the
        samples that are left for :meth:`push` (a gap skipped past the other stream's next ones).
        """
        runs, window = self._run, self.window
        nxt = self._next
        assert nxt is not None
        cur = {k: _Cursor(kind_runs[k], nxt + runs[k].n) for k in ("u", "y")}
        cu, cy = cur["u"], cur["y"]
        while True:
            if window is None:
                cu.add_to(runs["u"], cu.end)
                cy.add_to(runs["y"], cy.end)
                return cu, cy, True
            nxt = self._next
            assert nxt is not None
            for k, ko in (("u", "y"), ("y", "u")):  # one stream left alone: its last sample decides
                c = cur[k]
                if c.i < c.end and cur[ko].i >= cur[ko].end and not runs[ko].n:
                    c.add_to(runs[k], c.end)
                    last = c.seq0 + c.end - 1
                    if last >= nxt + window:
                        self._room_runs(last, k)
                    return cu, cy, True
            # the first push that reaches the window: u sample j at position 2j, y sample j at 2j + 1
            ju = max(cu.i, nxt + window - cu.seq0)
            jy = max(cy.i, nxt + window - cy.seq0)
            pu = 2 * ju if ju < cu.end else -1
            py = 2 * jy + 1 if jy < cy.end else -1
            if pu < 0 and py < 0:
                cu.add_to(runs["u"], cu.end)
                cy.add_to(runs["y"], cy.end)
                return cu, cy, True
            p, k = (pu, "u") if py < 0 or 0 <= pu < py else (py, "y")
            cu.add_to(runs["u"], min(cu.end, (p + 1) // 2))
            cy.add_to(runs["y"], min(cy.end, p // 2))
            other = "y" if k == "u" else "u"
            c, o = cur[k], cur[other]
            self._room_runs(c.seq0 + c.i, k)
            c.add_to(runs[k], c.i + 1)
            after = self._next
            assert after is not None
            if o.i < o.end and o.seq0 + o.i != after + runs[other].n:
                return cu, cy, False  # a gap passed the other stream's next samples: they go one by one

    def _spill(self) -> None:
        """Put the samples of the two runs into the per-sample buffer (they go on sample by sample)."""
        nxt = self._next
        assert nxt is not None
        ru, ry = self._run["u"], self._run["y"]
        for kind, r in (("u", ru), ("y", ry)):
            if r.n:
                d, h = self._d[kind], self._h[kind]
                for s, tv in enumerate(r.samples(), nxt):
                    d[s] = tv
                h.extend(range(nxt, nxt + r.n))
                heapq.heapify(h)
        m = min(ru.n, ry.n)
        if m:
            self._both.extend(range(nxt, nxt + m))
            heapq.heapify(self._both)
        ru.clear()
        ry.clear()

    def _gather(self) -> bool:
        """Turn the per-sample buffer (not empty) into the two runs when it is one run of one stream
        from ``next_seq`` (the other stream empty); whether the buffer is now the two runs."""
        du, dy = self._d["u"], self._d["y"]
        if du and dy:
            return False
        kind, d = ("u", du) if du else ("y", dy)
        nxt, n = self._next, len(d)
        if nxt is None or self._h[kind][0] != nxt or self._top[kind] != nxt + n - 1:
            return False  # the seq values are n distinct ones from nxt to top: nxt .. nxt+n-1
        ts, vs = zip(*(d[s] for s in range(nxt, nxt + n)))
        if set(map(type, ts)) != {int} or set(map(type, vs)) != {float}:
            return False  # the arrays would not hold them exactly
        try:
            t = np.array(ts, dtype=np.int64)
        except OverflowError:
            return False
        v = np.array(vs, dtype=np.float64)
        d.clear()
        self._h[kind].clear()
        self._both.clear()  # no seq is in both streams
        self._run[kind].add(t, v)
        return True

    # ----------------------------------------------------------------- API
    def push_runs(self, u: Sequence[Any], y: Sequence[Any], now: float) -> int:
        """Buffer runs of consecutive samples of both streams; the number of samples kept.

        ``u`` and ``y`` hold runs ``(seq, t, dt, values)`` (e.g. :class:`~online_wiener.contract.Message`):
        samples ``seq + k`` at ``t + k dt`` with the float ``values[k]``.  The same as :meth:`push`
        on the samples of the u runs and of the y runs, alternately (u sample ``j``, then y sample
        ``j``), in the order of the runs.  Regular runs (each stream goes on where it stopped)
        are kept as arrays and pair in one operation; the others go sample by sample.

        Examples
        --------
        >>> al = Aligner(window=4)
        >>> al.push_runs([(0, 0, 10, [0.5, 0.25])], [(0, 1, 10, [-1.0, -2.0, -3.0])], now=0.0)
        5
        >>> [type(e).__name__ for e in al.pop(now=0.0)], al.pending
        (['PairRun'], 1)
        """
        nxt = self._next
        if not (self._d["u"] or self._d["y"]) or self._gather():
            start = nxt
            if start is None:  # the first push sets next_seq
                first = u[0] if u else (y[0] if y else None)
                start = first[0] if first is not None else None
            if start is not None and type(start) is int:
                au = _run_arrays(u, start + self._run["u"].n, self._top["u"])
                ay = _run_arrays(y, start + self._run["y"].n, self._top["y"]) if au is not None else None
                if au is not None and ay is not None:
                    if nxt is None:
                        self._next = self._start = start
                    cu, cy, done = self._take_runs({"u": au, "y": ay})
                    for kind, c in (("u", cu), ("y", cy)):
                        if c.i:
                            self._top[kind] = c.seq0 + c.i - 1
                    if done:
                        return cu.i + cy.i
                    self._spill()
                    return cu.i + cy.i + self._push_samples(cu.rest(), cy.rest(), cu.i > cy.i, now)
        if self._run["u"].n or self._run["y"].n:
            self._spill()
        su = ((s + k, t + k * dt, v) for s, t, dt, vals in u for k, v in enumerate(vals))
        sy = ((s + k, t + k * dt, v) for s, t, dt, vals in y for k, v in enumerate(vals))
        return self._push_samples(su, sy, False, now)

    def _push_samples(self, su: Iterator[tuple[int, int, float]], sy: Iterator[tuple[int, int, float]],
                      y_first: bool, now: float) -> int:
        """:meth:`push` on the samples ``(seq, t, value)`` of u and y alternately (y first if asked)."""
        push = self.push
        kept = 0
        if y_first:
            b = next(sy, None)
            if b is not None:
                kept += push("y", b[0], b[1], b[2], now)
        for a, b in zip_longest(su, sy):
            if a is not None:
                kept += push("u", a[0], a[1], a[2], now)
            if b is not None:
                kept += push("y", b[0], b[1], b[2], now)
        return kept

    def push_run(self, kind: str, seq: int, t: int, dt: int, values: Sequence[float], now: float) -> int:
        """Buffer the run ``values`` of stream ``kind`` from ``seq`` on (:meth:`push_runs` of one run)."""
        if kind == "u":
            return self.push_runs([(seq, t, dt, values)], [], now)
        if kind == "y":
            return self.push_runs([], [(seq, t, dt, values)], now)
        raise DataError(f"stream kind must be 'u' or 'y', got {str(kind)[:20]!r}")

    def push(self, kind: str, seq: int, t: int, value: float, now: float) -> bool:
        """Buffer sample ``seq`` of stream ``kind`` (``'u'`` or ``'y'``); return whether it was kept."""
        mine = self._d.get(kind)
        if mine is None:
            raise DataError(f"stream kind must be 'u' or 'y', got {str(kind)[:20]!r}")
        if self._run["u"].n or self._run["y"].n:
            self._spill()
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
        if self._run["u"].n and self._run["y"].n:
            self._emit_runs()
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
            self._run[kind].clear()
        self._both.clear()
        return out

    def stats(self) -> dict[str, int]:
        """The counters (:data:`COUNTERS`, ``pairs`` and ``pending``) as a dict."""
        d = {name: getattr(self, name) for name in COUNTERS}
        d["pairs"] = self.pairs
        d["pending"] = self.pending
        return d
