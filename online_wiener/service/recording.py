"""The recording of the identifier service: files, rotation (rate-limited), write errors."""

from __future__ import annotations

import math
import os
import time
from typing import Any, Callable, Iterable, Mapping

from ..contract import encode, shorten
from ..mcap_io import Recorder, make_metadata
from ..recursive import Options
from .config import ServiceConfig
from .plant import PlantState

__all__ = ["ServiceRecording"]


class ServiceRecording:
    """The MCAP files of one service run (``--record DIR``).

    Files are named ``<prefix>-<date>-<pid>-<index>.mcap``; a new file starts
    after ``rotate_mb`` MB or ``rotate_s`` seconds, or when a source restarts
    its numbering (``seq`` of one file never goes back), at most once every
    ``rotate_min_s`` seconds: a plant that restarts meanwhile is not recorded
    until the next rotation (:attr:`PlantState.unrecorded`), which happens as
    soon as it is allowed.  Every rotated file holds, in its ``resume``
    metadata, the identifier state of every plant that was fed so far.  A
    write error -- opening the next file included -- closes the recording: the
    service goes on without it and reports :attr:`error`.
    """

    def __init__(self, cfg: ServiceConfig, log: Callable[[str], None], on_error: Callable[[BaseException], None]) -> None:
        self.cfg = cfg
        self.log = log
        self._on_error = on_error
        self.rec: Recorder | None = None
        self.files: list[str] = []
        self.error: str | None = None
        self.rotations = 0
        self.deferred = 0  # rotations asked for during the rotate_min_s hold-off
        self._index = 0
        self._opened = 0.0
        self._checked = 0.0
        self._last_rotation = -math.inf
        self._want: str | None = None  # a rotation to do as soon as it is allowed
        self._options = Options.from_dict(cfg.options).to_dict()
        self._released: set[str] = set()  # plants released while the current file is written

    @property
    def path(self) -> str | None:
        """The file being written, or ``None``."""
        return self.rec.path if self.rec is not None else None

    def metadata(self, resume: Mapping[str, Any] | None) -> dict[str, Any]:
        """The ``online-wiener`` metadata of the next file."""
        md = make_metadata(self.cfg.orders, self._options, source="serve", every=self.cfg.every,
                           plants=list(self.cfg.plants), segment=self._index, **self.cfg.metadata)
        if self.cfg.delay_search is not None:
            md["delay_search"] = list(self.cfg.delay_search)
        if resume:
            md["resume"] = dict(resume)
        if self.files:
            md["previous"] = os.path.basename(self.files[-1])
        return md

    def open(self, resume: Mapping[str, Any] | None) -> None:
        """Open the next file (raises OSError)."""
        stamp = time.strftime("%Y%m%d-%H%M%S")
        name = f"{self.cfg.prefix.replace('/', '_')}-{stamp}-{os.getpid()}-{self._index:03d}.mcap"
        path = os.path.join(self.cfg.record or ".", name)
        self.rec = Recorder(path, metadata=self.metadata(resume), prefix=self.cfg.prefix,
                            chunk_size=64 * 1024, flush_interval=1.0)
        self.files.append(path)
        self._index += 1
        self._opened = time.monotonic()
        self.log(f"recording to {path}")

    def failed(self, exc: BaseException) -> None:
        """Close the recording after a write error; the identification goes on without it."""
        self._on_error(exc)
        rec, self.rec = self.rec, None
        self.error = f"{exc.__class__.__name__}: {exc}"[:200]
        self.log(f"recording stopped after an error ({self.error}); the service goes on without it")
        if rec is not None:
            try:
                rec.close()
            except Exception:
                pass

    # ---------------------------------------------------------------- writes
    def write_pairs(self, ps: PlantState, a: int, b: int) -> None:
        """Record pending pairs ``a:b`` of ``ps`` (unless the plant waits for a rotation)."""
        if self.rec is None:
            return
        if ps.hold_recording:
            ps.unrecorded += b - a
            return
        try:
            self.rec.write_pairs(ps.name, *ps.pending.columns().lists(a, b))
        except Exception as exc:
            self.failed(exc)

    def write_estimate(self, ps: PlantState, est: Any, seq: int, t: int) -> bytes | None:
        """Record an estimate; its encoded message (``None`` when nothing was recorded)."""
        if self.rec is None or ps.hold_recording:
            return None
        try:
            return self.rec.write_estimate(ps.name, est, seq, t, log_time=time.time_ns())
        except Exception as exc:
            self.failed(exc)
            return None

    def write_control(self, ps: PlantState, msg: Mapping[str, Any]) -> None:
        """Record an accepted control (``<prefix>/<plant>/control``; a replay applies it at its ``seq``)."""
        if self.rec is None or ps.hold_recording:
            return
        try:
            self.rec.write_encoded(ps.name, "control", encode(msg), int(msg["seq"]), int(msg["t"]),
                                   log_time=time.time_ns())
        except Exception as exc:
            self.failed(exc)

    # -------------------------------------------------------------- rotation
    def released(self, name: str) -> None:
        """Plant ``name`` was released: if it comes back, its new identifier waits for the next file."""
        if self.rec is not None:
            self._released.add(name)

    def was_released(self, name: str) -> bool:
        """Whether plant ``name`` was released while the current file is written."""
        return name in self._released

    def restart(self, ps: PlantState, now: float, plants: Iterable[PlantState],
                feed: Callable[[PlantState], None]) -> None:
        """A source restarted its numbering: rotate now if allowed, else hold the plant until then."""
        if self.rec is None:
            return
        why = f"restart of plant {shorten(ps.name)}"
        ps.hold_recording = True  # until the rotation (now, or when it is allowed)
        if now - self._last_rotation >= self.cfg.rotate_min_s:
            self.rotate(why, now, plants, feed)
        else:
            self.deferred += 1
            self._want = why

    def tick(self, now: float, plants: Iterable[PlantState], feed: Callable[[PlantState], None]) -> None:
        """Periodic flush; rotation by size, age or a deferred restart (after the flush, once a second)."""
        rec = self.rec
        if rec is None:
            return
        try:
            rec.maybe_flush()
        except Exception as exc:
            self.failed(exc)
            return
        if now - self._last_rotation < self.cfg.rotate_min_s:
            return
        if self._want is not None:
            self.rotate(self._want, now, plants, feed)
            return
        if now - self._checked < 1.0:
            return
        self._checked = now
        try:
            size = os.path.getsize(rec.path)
        except OSError:
            size = 0
        if size >= self.cfg.rotate_mb * 1e6:
            self.rotate(f"size {size} bytes", now, plants, feed)
        elif now - self._opened >= self.cfg.rotate_s:
            self.rotate(f"age {now - self._opened:.0f} s", now, plants, feed)

    def rotate(self, why: str, now: float, plants: Iterable[PlantState], feed: Callable[[PlantState], None]) -> None:
        """Close the current file and open the next; it starts from the current identifier states.
        A file that holds no message yet is not closed (a rotation would leave it empty)."""
        if self.rec is None:
            return
        plants = list(plants)
        for ps in plants:
            feed(ps)  # the pending pairs go to the file being closed
        if self.rec.message_count == 0:  # nothing in the file yet: it goes on (no empty file is
            self._last_rotation = now     # left), as if it had just been opened: the hold-off counts
            self._want = None
            for ps in plants:
                ps.hold_recording = False
            return
        resume = {p.name: p.resume_state() for p in plants if p.fed}
        rec, self.rec = self.rec, None
        self._last_rotation = now
        self._want = None
        self.rotations += 1
        try:
            rec.close()
            self.log(f"rotating the recording ({why})")
            self.open(resume)
        except Exception as exc:  # e.g. the directory is gone: a write error
            self.failed(exc)
            return
        self._released.clear()
        for ps in plants:
            ps.hold_recording = False

    def close(self) -> None:
        """Finalise the current file."""
        rec, self.rec = self.rec, None
        if rec is not None:
            try:
                rec.close()
            except Exception as exc:
                self._on_error(exc)
