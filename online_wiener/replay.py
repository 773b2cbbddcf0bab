"""Replay of a recording through the online identifier, with comparison.

:func:`replay` reads the aligned ``u``/``y`` samples of one plant from an MCAP
recording (:func:`~online_wiener.mcap_io.read_recording`), runs an
:class:`~online_wiener.recursive.OnlineIdentifier` over them as fast as
possible with the configuration stored in the recording (orders and every
option; both can be overridden), and optionally

* writes the estimates (and the samples) to a new MCAP file,
* compares every replayed estimate with the recorded one at the same ``seq``:
  byte for byte on the numeric platform that made the recording, within a
  tolerance on each field's scale elsewhere (:mod:`online_wiener.comparison`);
  the first difference is reported with its ``seq`` and field.

A recording rotated by the service (metadata ``resume``) starts from the
identifier state stored in it, unless orders, options or a start time are
overridden.  Samples are fed in ``seq`` order.  Where the recording has a gap in ``seq``
(a lost or rejected sample), the identifier's lag buffers are restarted
(:meth:`~online_wiener.recursive.OnlineIdentifier.restart_lags`) and its
estimates are kept, the policy of the live service.  The estimate at ``seq =
i`` includes every sample up to and including ``i``; by default an estimate is
emitted after every ``every``-th sample and after the last one.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from typing import IO, Any, Mapping, Sequence

import numpy as np

from .comparison import MISSING, Rule, choose_rule, field_scale, first_difference
from .controls import apply_control
from .contract import DEFAULT_PREFIX, check_orders, encode, estimate_message, shorten
from .errors import ConfigError, DataError, OnlineWienerError, RecordingError
from .mcap_io import Recorder, make_metadata
from .mcap_reader import PlantData, Recording, read_recording
from .numeric_platform import numeric_platform
from .online.delay_search import DelaySearch
from .recursive import OnlineIdentifier

__all__ = ["replay", "ReplayResult", "Mismatch", "first_difference", "DEFAULT_EVERY", "check_delay_range",
           "new_delay_search"]

DEFAULT_EVERY = 10


@dataclass(frozen=True)
class Mismatch:
    """The first replayed estimate that differs from the recorded one."""

    seq: int
    field: str
    recorded: Any
    replayed: Any
    tolerance: float | None = None  # rtol * field scale, when compared within a tolerance

    def __str__(self) -> str:
        def show(v: Any) -> str:
            return "(absent)" if v is MISSING else json.dumps(v)

        if self.field == "":
            return f"seq {self.seq}: recorded estimate has no replayed counterpart ({self.replayed})"
        beyond = "" if self.tolerance is None else f" by more than the tolerance {self.tolerance:.3g}"
        return (f"seq {self.seq}: field {self.field!r} differs{beyond}: recorded {show(self.recorded)}, "
                f"replayed {show(self.replayed)}")


@dataclass
class ReplayResult:
    """Outcome of :func:`replay`."""

    plant: str
    orders: tuple[int, int, int]
    options: dict[str, Any]
    samples: int
    final: Any  # Estimate
    final_message: dict[str, Any]
    emitted: int
    compared: int
    mismatch: Mismatch | None
    recording: Recording
    seconds: float
    rule: Rule | None = None  # the comparison rule, with compare=True
    output: str | None = None
    messages: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether the comparison (if any) found no difference."""
        return self.mismatch is None

    @property
    def rate(self) -> float:
        """Samples per second of the replay loop (read time excluded)."""
        return self.samples / self.seconds if self.seconds > 0 else float("inf")


def check_delay_range(value: Any) -> tuple[int, int]:
    """``[lo, hi]`` of the online delay search (``serve --delay auto LO HI``, the service key and the
    metadata ``delay_search``) as a pair of integers ``0 <= lo <= hi``.

    Raises
    ------
    ConfigError
        Otherwise, with one line.

    Examples
    --------
    >>> check_delay_range([0, 4])
    (0, 4)
    >>> check_delay_range([3, 1])
    Traceback (most recent call last):
    ...
    online_wiener.errors.ConfigError: delay_search: LO 3 > HI 1 (give [LO, HI] with 0 <= LO <= HI)
    """
    if not isinstance(value, (list, tuple)) or len(value) != 2 or \
            not all(type(v) is int for v in value):
        raise ConfigError(f"delay_search must be two integers [LO, HI], got {shorten(str(value), 40)}")
    lo, hi = value
    if lo < 0 or hi < 0:
        raise ConfigError(f"delay_search: delays must be >= 0, got [{lo}, {hi}]")
    if lo > hi:
        raise ConfigError(f"delay_search: LO {lo} > HI {hi} (give [LO, HI] with 0 <= LO <= HI)")
    if hi > 4096:
        raise ConfigError(f"delay_search: HI must be at most 4096, got {hi}")
    return lo, hi


def new_delay_search(orders: Sequence[int], delays: Sequence[int], options: Mapping[str, Any]) -> DelaySearch:
    """The online delay search of a plant: candidates ``delays[0]..delays[1]`` with the identifier's orders,
    reporting first the identifier's ``delay`` option (default ``lo``) and forgetting with its ``forgetting``.

    Raises
    ------
    ConfigError
        For a bad range or a start delay outside it.
    """
    lo, hi = check_delay_range(list(delays))
    return DelaySearch(*orders, lo, hi, start=options.get("delay", lo), forgetting=options.get("forgetting", 1.0))


class _Progress:
    def __init__(self, total: int, stream: IO[str] | None) -> None:
        self.total = max(total, 1)
        self.stream = stream
        self.t0 = self.last = time.monotonic()

    def __call__(self, done: int) -> None:
        if self.stream is None:
            return
        now = time.monotonic()
        if now - self.last < 0.2 and done < self.total:
            return
        self.last = now
        frac = done / self.total
        width = 30
        bar = "#" * int(frac * width)
        rate = done / max(now - self.t0, 1e-9)
        self.stream.write(f"\rreplay [{bar:<{width}}] {frac:6.1%} {done}/{self.total} samples {rate:,.0f}/s")
        self.stream.flush()

    def close(self) -> None:
        if self.stream is not None:
            self(self.total)
            self.stream.write("\n")
            self.stream.flush()


def _resolve_config(rec: Recording, orders: Sequence[int] | None,
                    options: Mapping[str, Any] | None) -> tuple[tuple[int, int, int], dict[str, Any]]:
    if orders is None:
        if rec.orders is None:
            why = "has no online-wiener metadata" if rec.foreign else "records no orders"
            raise ConfigError(f"{rec.path} {why}: give the orders (--orders NA NB R)")
        orders = rec.orders
    try:
        o = check_orders(list(orders))
    except DataError as exc:
        raise ConfigError(str(exc)) from None
    opts = {**(rec.options or {}), **dict(options or {})}
    return o, opts


def _resume_entry(rec: Recording, plant: str) -> dict[str, Any] | None:
    """The ``resume`` metadata of ``plant`` (service rotation): ``{"state", "since", "next_seq"}``.

    Raises RecordingError for an entry of another shape (``since`` not an
    integer >= 0, ``next_seq`` not an integer or null).
    """
    resume = rec.meta_json("resume")
    if not isinstance(resume, dict):
        return None
    entry = resume.get(plant)
    if not isinstance(entry, dict) or not isinstance(entry.get("state"), dict):
        return None
    since, nxt = entry.get("since", 0), entry.get("next_seq")
    if type(since) is not int or since < 0 or not (nxt is None or (type(nxt) is int and nxt >= 0)):
        raise RecordingError(f"{rec.path}: invalid resume metadata of plant {shorten(plant)} (since/next_seq)")
    return entry


@dataclass
class _Start:
    """The identifier a replay starts from, and where the recording's estimates fall."""

    ident: Any  # OnlineIdentifier
    since: int  # samples since the last estimate before the file started
    next_seq: int | None  # the seq the live service expected first (rotated files)
    search: DelaySearch | None = None  # the online delay search (metadata delay_search)


def _start(rec: Recording, plant: str, orders: tuple[int, int, int], opts: dict[str, Any], every: int,
           fresh: bool) -> _Start:
    """A new identifier, or (a rotated recording, unless ``fresh``) the one of its resume state; with the
    metadata ``delay_search``, the delay search likewise (new, or from the resume state's ``search``)."""
    delays = rec.meta_json("delay_search")
    search = None if delays is None else new_delay_search(orders, delays, opts)
    resume = None if fresh else _resume_entry(rec, plant)
    if resume is None:
        return _Start(OnlineIdentifier(*orders, **opts), 0, None, search)
    try:
        ident = OnlineIdentifier.from_state_dict(resume["state"])
        if search is not None:
            if not isinstance(resume.get("search"), dict):
                raise RecordingError(f"{rec.path}: the resume state of plant {shorten(plant)} has no delay search")
            search = DelaySearch.from_state_dict(resume["search"])
    except OnlineWienerError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError) as exc:
        raise RecordingError(f"{rec.path}: the resume state of plant {shorten(plant)} is unusable "
                             f"({exc.__class__.__name__})") from None
    if ident.orders != orders:
        raise RecordingError(f"{rec.path}: the resume state has orders {ident.orders}, the metadata {orders}")
    return _Start(ident, resume["since"] % every, resume.get("next_seq"), search)


@dataclass
class _Plan:
    """Where a replay emits estimates, restarts its lag buffers, and what it compares."""

    emit: set[int]  # sample indexes after which an estimate is emitted
    bounds: list[int]  # sample indexes after which the loop stops (emit or before a segment start)
    seg_starts: set[int]  # sample indexes where the lag buffers restart
    recorded: dict[int, dict[str, Any]]  # recorded estimates by seq (compare)
    missing_seq: int | None  # the lowest recorded seq the replayed samples do not reach
    rule: Rule | None  # how the estimates are compared (compare)
    controls: dict[int, list[dict[str, Any]]]  # the recorded controls by the sample index they apply before


def _plan(pdata: PlantData, every: int, since: int, next_seq: int | None, rule: Rule | None) -> _Plan:
    n = pdata.n
    seqs = pdata.seq
    emit = set(range(every - 1 - since, n, every))
    emit.discard(-1)
    emit.add(n - 1)
    recorded: dict[int, dict[str, Any]] = {}
    missing_seq: int | None = None
    if rule is not None:
        for m in pdata.estimates:
            recorded.setdefault(m["seq"], m)
        if recorded:
            rseqs = np.fromiter(recorded, dtype=np.int64, count=len(recorded))
            idx = np.searchsorted(seqs, rseqs)
            found = (idx < n) & (seqs[np.minimum(idx, n - 1)] == rseqs)
            emit.update(idx[found].tolist())
            if not found.all():
                missing_seq = int(rseqs[~found].min())
    seg_starts = set(pdata.segment_starts)
    if isinstance(next_seq, int) and int(seqs[0]) != next_seq:
        seg_starts.add(0)  # a gap at the start of a rotated file
    controls: dict[int, list[dict[str, Any]]] = {}
    for c in pdata.controls:
        controls.setdefault(int(np.searchsorted(seqs, c["seq"])), []).append(c)
    bounds = sorted(emit | {s - 1 for s in seg_starts if s > 0} | {i - 1 for i in controls if 0 < i <= n})
    return _Plan(emit, bounds, seg_starts, recorded, missing_seq, rule, controls)


def _writer(rec: Recording, output: str | os.PathLike[str] | None, orders: tuple[int, int, int],
            opts: dict[str, Any], plant: str, every: int) -> Recorder | None:
    if output is None:
        return None
    md = rec.metadata or {}
    carry = {k: md[k] for k in ("system", "seed", "sigma", "dt_ns", "truth", "delay_search") if k in md}
    return Recorder(output, metadata=make_metadata(
        orders, opts, source="replay", replayed_from=os.path.basename(rec.path),
        plant=plant, every=every, **carry), prefix=rec.prefix or DEFAULT_PREFIX)


def _every(rec: Recording, every: int | None) -> int:
    if every is None:
        md_every = rec.meta_json("every")
        every = md_every if type(md_every) is int and md_every >= 1 else DEFAULT_EVERY
    if every < 1:
        raise ConfigError(f"every must be >= 1, got {every}")
    return every


def replay(
    source: str | os.PathLike[str] | Recording,
    *,
    plant: str | None = None,
    orders: Sequence[int] | None = None,
    options: Mapping[str, Any] | None = None,
    every: int | None = None,
    output: str | os.PathLike[str] | None = None,
    output_samples: bool = True,
    compare: bool = False,
    exact: bool = False,
    rtol: float | None = None,
    start: float | None = None,
    end: float | None = None,
    progress: IO[str] | None = None,
    collect: bool = False,
) -> ReplayResult:
    """Run the online identifier over a recording.

    Parameters
    ----------
    source : path or Recording
        The recording (read with :func:`~online_wiener.mcap_io.read_recording`).
    plant : str, optional
        Plant to replay; required when the recording holds several.
    orders : (na, nb, r), optional
        Override the recorded orders (required for a recording without them).
    options : dict, optional
        Identifier options overriding the recorded ones (the defaults for a
        foreign recording).
    every : int, optional
        Emit an estimate after every ``every``-th sample (default: the
        recording's ``every`` metadata, else 10) and after the last sample.
    output : path, optional
        Write the emitted estimates (and, with ``output_samples``, the u/y
        samples) to this MCAP file, with the configuration in its metadata.
    compare : bool
        Also emit at every ``seq`` with a recorded estimate and compare it with
        the recorded one; stop at the first difference (``result.mismatch``).
        The rule (``result.rule``, :func:`~online_wiener.comparison.choose_rule`):
        byte-for-byte equality when the recording's numeric platform (metadata
        ``platform``) is this one, else every number within ``rtol`` of its
        field's scale (:mod:`online_wiener.comparison`).
    exact : bool
        Compare byte for byte whatever the platform.
    rtol : float, optional
        Compare within this tolerance whatever the platform.
    start, end : float, optional
        Time range in seconds from the first sample (see ``read_recording``).
    progress : text stream, optional
        Where to draw a progress bar (e.g. ``sys.stderr`` on a terminal).
    collect : bool
        Keep every emitted message in ``result.messages``.

    Raises
    ------
    RecordingError
        Unusable recording, or no samples in the selection.
    ConfigError
        No orders known, or invalid options.

    Examples
    --------
    >>> import os, tempfile
    >>> from online_wiener.systems import generate, paper_system
    >>> from online_wiener.mcap_io import write_simulation
    >>> path = os.path.join(tempfile.mkdtemp(), "run.mcap")
    >>> write_simulation(path, generate(paper_system(), 300, 0.025, seed=0),
    ...                  with_estimates=True, seed=0, system="paper")
    30
    >>> res = replay(path, compare=True)
    >>> res.ok, res.compared, res.final.n
    (True, 30, 300)
    >>> str(replay(path, compare=True, options={"forgetting": 0.99}).mismatch)[:19]
    "seq 9: field 'a[0]'"
    """
    rec = source if isinstance(source, Recording) else read_recording(source, plant=plant, start=start, end=end)
    pdata = rec.plant(plant)
    if pdata.n == 0:
        raise RecordingError(f"{rec.path}: plant {shorten(pdata.plant)} has no complete u/y sample pair "
                             "in the selection")
    orders3, opts = _resolve_config(rec, orders, options)
    every = _every(rec, every)
    # A rotated recording of the service starts from the identifier state it holds.
    st = _start(rec, pdata.plant, orders3, opts, every, fresh=orders is not None or bool(options) or start is not None)
    rule = choose_rule(rec.meta_json("platform"), numeric_platform(), exact=exact, rtol=rtol) if compare else None
    plan = _plan(pdata, every, st.since, st.next_seq, rule)
    writer = _writer(rec, output, orders3, st.ident.options, pdata.plant, every)
    run = _Run(pdata, st.ident, plan, writer, output_samples, compare, collect, _Progress(pdata.n, progress),
               st.search)
    run.go()
    return run.result(rec, orders3, output)


class _Run:
    """The replay loop over the planned segments (emitting, writing and comparing estimates)."""

    def __init__(self, pdata: PlantData, ident: Any, plan: _Plan, writer: Recorder | None, output_samples: bool,
                 compare: bool, collect: bool, bar: _Progress, search: DelaySearch | None = None) -> None:
        self.pdata, self.ident, self.plan, self.writer = pdata, ident, plan, writer
        self.search = search
        self.output_samples = output_samples and writer is not None
        self.compare, self.collect, self.bar = compare, collect, bar
        self.seq_list = pdata.seq.tolist()
        self.ts = pdata.t.tolist()
        self.messages: list[dict[str, Any]] = []
        self.mismatch: Mismatch | None = None
        self.compared = self.emitted = 0
        self.est: Any = None
        self.pos = 0
        self.seconds = 0.0

    def go(self) -> None:
        pdata, ident, plan, writer, search = self.pdata, self.ident, self.plan, self.writer, self.search
        u, y, ts, seq_list = pdata.u, pdata.y, self.ts, self.seq_list
        u_list, y_list = (u.tolist(), y.tolist()) if self.output_samples else ([], [])
        name = pdata.plant
        t_start = time.perf_counter()
        try:
            for b in plan.bounds:
                pos = self.pos
                if pos in plan.seg_starts:
                    ident.restart_lags()
                    if search is not None:
                        search.restart_lags()
                for c in plan.controls.get(pos, ()):
                    apply_control(ident, c, search)
                    if writer is not None:  # the output replays as the input did
                        t_c = ts[pos - 1] if pos else 0
                        writer.write_encoded(name, "control", encode({**c, "t": t_c}), c["seq"], t_c)
                self.est = ident.update_many(u[pos:b + 1], y[pos:b + 1])
                if search is not None and not ident.frozen:  # as the service: frozen, the search stops too
                    search.update_many(u[pos:b + 1], y[pos:b + 1])
                if writer is not None and self.output_samples:
                    tk = ts[pos : b + 1]
                    writer.write_pairs(name, seq_list[pos : b + 1], tk, u_list[pos : b + 1], tk, y_list[pos : b + 1])
                self.pos = b + 1
                if b in plan.emit and self._emit(b):
                    break
                self.bar(self.pos)
        finally:
            self.seconds = time.perf_counter() - t_start
            if writer is not None:
                writer.close()
            if self.mismatch is None:
                self.bar.close()
            elif self.bar.stream is not None:
                self.bar.stream.write("\n")

    def _emit(self, b: int) -> bool:
        """Emit the estimate after sample ``b``; whether it differs from the recorded one."""
        s = self.seq_list[b]
        msg = estimate_message(self.est, s, self.ts[b], self.choice())
        data = encode(msg)
        self.emitted += 1
        if self.writer is not None:
            self.writer.write_encoded(self.pdata.plant, "estimate", data, s, self.ts[b])
        if self.collect:
            self.messages.append(msg)
        want = self.plan.recorded.get(s) if self.compare else None
        if want is None:
            return False
        self.compared += 1
        if encode(want) == data:
            return False
        rule = self.plan.rule
        assert rule is not None
        diff = rule.difference(want, msg)
        if rule.exact and diff is None:
            diff = ("(encoding)", None, None)
        if diff is None:
            return False
        tol = None if rule.rtol is None else rule.rtol * field_scale(diff[0], want, msg)
        self.mismatch = Mismatch(s, diff[0], diff[1], diff[2], tol)
        return True

    def choice(self) -> Any:
        """The delay search's current choice (``None`` without a search)."""
        return None if self.search is None else self.search.choice()

    def result(self, rec: Recording, orders: tuple[int, int, int],
               output: str | os.PathLike[str] | None) -> ReplayResult:
        n, pos, seq_list, ts = self.pdata.n, self.pos, self.seq_list, self.ts
        mismatch = self.mismatch
        missing = self.plan.missing_seq
        if missing is not None and (mismatch is None or missing < mismatch.seq):
            last = seq_list[min(pos, n) - 1]
            mismatch = Mismatch(missing, "", None, f"the replayed samples end at seq {last} or skip it")
        assert self.est is not None
        final = self.est if pos < n else self.ident.estimate()  # stopped at a mismatch: the one compared
        final_msg = estimate_message(final, seq_list[pos - 1], ts[pos - 1], self.choice())
        return ReplayResult(plant=self.pdata.plant, orders=orders, options=self.ident.options, samples=pos,
                            final=final, final_message=final_msg, emitted=self.emitted, compared=self.compared,
                            mismatch=mismatch, recording=rec, seconds=self.seconds,
                            output=None if output is None else os.fspath(output), messages=self.messages,
                            rule=self.plan.rule)


def default_progress_stream() -> IO[str] | None:
    """``sys.stderr`` when it is a terminal, else ``None`` (no progress bar in logs and pipes)."""
    try:
        return sys.stderr if sys.stderr.isatty() else None
    except (AttributeError, ValueError):
        return None
