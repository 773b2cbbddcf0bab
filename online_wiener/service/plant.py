"""What the service holds for one plant: its identifier, alignment, pending pairs and counters."""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any, NamedTuple, Sequence

import numpy as np

from ..alignment import COUNTERS, Aligner, PairRun

__all__ = ["Columns", "PendingPairs", "Latency", "PlantState"]


class Columns(NamedTuple):
    """Pending pairs as columns: lists (pairs appended one by one) or arrays (runs were added)."""

    seq: Sequence[int]
    tu: Sequence[int]
    u: Sequence[float]
    ty: Sequence[int]
    y: Sequence[float]

    def lists(self, a: int, b: int) -> "Columns":
        """Pairs ``a:b`` as lists of Python numbers."""
        return Columns(*(c[a:b].tolist() if isinstance(c, np.ndarray) else list(c[a:b]) for c in self))


class PendingPairs:
    """Aligned pairs not yet given to the identifier (``seq``, ``t_u``, ``u``, ``t_y``, ``y`` columns).

    Pairs come one by one (:meth:`append`) or as slices of a :class:`~online_wiener.alignment.PairRun`
    (:meth:`extend`); :meth:`columns` gives them in order, as lists while only single pairs
    came, else as arrays (int64 ``seq`` and times, float64 values).

    Examples
    --------
    >>> p = PendingPairs()
    >>> p.append((3, 30, 0.5, 31, -0.5)); p.append((4, 40, 0.25, 41, -0.25))
    >>> len(p), p.columns().seq, p.columns().y
    (2, [3, 4], [-0.5, -0.25])
    >>> p.extend(PairRun(5, np.array([50]), np.array([0.125]), np.array([51]), np.array([-0.125])))
    >>> p.columns().seq.tolist(), p.columns().y.tolist()
    ([3, 4, 5], [-0.5, -0.25, -0.125])
    >>> p.clear(); len(p)
    0
    """

    __slots__ = ("_tail", "_chunks", "_n")

    def __init__(self) -> None:
        self._tail: tuple[list[int], list[int], list[float], list[int], list[float]] = ([], [], [], [], [])
        self._chunks: list[tuple[np.ndarray, ...]] = []  # column arrays, in order (the tail follows)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, pair: tuple[int, int, float, int, float]) -> None:
        """Add one aligned pair ``(seq, t_u, u, t_y, y)``."""
        seq, tu, uv, ty, yv = pair
        t = self._tail
        t[0].append(seq)
        t[1].append(tu)
        t[2].append(uv)
        t[3].append(ty)
        t[4].append(yv)
        self._n += 1

    def extend(self, run: PairRun, a: int = 0, b: int | None = None) -> None:
        """Add pairs ``a:b`` of ``run`` (all of them by default)."""
        n = len(run)
        b = n if b is None else b
        if b <= a:
            return
        self._flush()
        whole = a == 0 and b == n
        self._chunks.append((np.arange(run.seq + a, run.seq + b, dtype=np.int64),
                             *((c if whole else c[a:b]) for c in (run.tu, run.u, run.ty, run.y))))
        self._n += b - a

    def _flush(self) -> None:
        t = self._tail
        if t[0]:
            self._chunks.append(tuple(np.array(c, dtype=np.int64 if k in (0, 1, 3) else np.float64)
                                      for k, c in enumerate(t)))
            for c in t:
                c.clear()

    def columns(self) -> Columns:
        """The pending pairs as columns, in ``seq`` order of arrival."""
        if not self._chunks:
            return Columns(*self._tail)
        self._flush()
        if len(self._chunks) > 1:
            self._chunks = [tuple(np.concatenate(c) for c in zip(*self._chunks))]
        return Columns(*self._chunks[0])

    def clear(self) -> None:
        """Forget every pair (after they were fed)."""
        for c in self._tail:
            c.clear()
        self._chunks.clear()
        self._n = 0


class Latency:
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


class PlantState:
    """Everything the service holds for one plant (worker-thread state)."""

    def __init__(self, name: str, ident: Any, aligner: Aligner, now: float, search: Any = None) -> None:
        self.name = name
        self.ident = ident
        self.search = search  # the online delay search (DelaySearch) of --delay auto, or None
        self.aligner = aligner
        self.pub: Any = None
        self.token: Any = None
        self.ros2: Any = None  # the Ros2Publisher of --ros2-out
        self.messages = {"u": 0, "y": 0}
        self.samples = {"u": 0, "y": 0}
        self.rejected = 0
        self.reasons: dict[str, int] = {}
        self.fed = 0
        self.since = 0  # pairs fed or pending since the last published estimate
        self.estimates = 0
        self.controls = 0  # controls accepted
        self.unrecorded = 0  # pairs not recorded (a restart waiting for the next rotation)
        self.hold_recording = False
        self.pending = PendingPairs()
        self.lat_pending: list[int] = []  # y times of fed samples not yet in a published estimate
        self.latency = Latency()
        self.last_est: Any = None
        self.last_seq: int | None = None
        self.last_t: int | None = None
        self.last_data: bytes | None = None
        self.first_seen = time.time()
        self.last_heard = now  # monotonic time of the last message
        self.rate_hist: deque[tuple[float, int]] = deque(maxlen=64)
        self.rate = 0.0

    def reject(self, reason: str, n: int = 1) -> None:
        self.rejected += n
        self.reasons[reason] = self.reasons.get(reason, 0) + n

    def tick(self, now: float) -> None:
        """Update the sample rate over the last 5 s."""
        h = self.rate_hist
        h.append((now, self.fed + len(self.pending)))
        old = next((x for x in h if now - x[0] <= 5.0), h[0])
        self.rate = (h[-1][1] - old[1]) / (now - old[0]) if now > old[0] else 0.0

    def counters(self) -> dict[str, Any]:
        """The plant's part of the status: the latest estimate, the stream, alignment and feed counters."""
        al, est = self.aligner, self.last_est
        d: dict[str, Any] = {
            "n": int(est.n) if est is not None else 0,
            "stage": est.stage if est is not None else "warming",
            "seq": self.last_seq,
            "messages": dict(self.messages),
            "samples": dict(self.samples),
            "rejected": self.rejected,
            "rejected_reasons": dict(self.reasons),
        }
        d.update({c: getattr(al, c) for c in COUNTERS})
        d.update({
            "pending": al.pending + len(self.pending),
            "pairs": al.pairs,
            "fed": self.fed,
            "unrecorded": self.unrecorded,
            "estimates": self.estimates,
            "controls": self.controls,
            "frozen": bool(getattr(self.ident, "frozen", False)),
            "forgetting": self.ident.options.get("forgetting") if hasattr(self.ident, "options") else None,
            "rate_hz": round(self.rate, 3),
            "latency_ms": self.latency.summary(),
            "identifier": ({"rejected": est.rejected, "projections": est.projections, "resets": est.resets}
                           if est is not None else None),
        })
        if self.search is not None:
            choice = self.choice()
            d.update({k: v for k, v in choice.to_dict().items() if k.startswith("delay")})
        return d

    def choice(self) -> Any:
        """The delay search's current choice (``None`` without a search)."""
        return None if self.search is None else self.search.choice()

    def resume_state(self) -> dict[str, Any]:
        """What a rotated file or a standby resumes this plant from: the identifier's state, ``fed``,
        ``since``, ``next_seq`` and, with the delay search, its state under ``search``."""
        d: dict[str, Any] = {"state": self.ident.state_dict(), "fed": self.fed, "since": self.since,
                             "next_seq": self.aligner.next_seq}
        if self.search is not None:
            d["search"] = self.search.state_dict()
        return d
