"""Simulated plant: publishes the u/y samples of a reference system at a steady rate.

The samples are precomputed with :func:`online_wiener.systems.generate` (so
publishing costs no simulation time) and published on ``<prefix>/<name>/u``
and ``<prefix>/<name>/y`` following the key contract of
:mod:`online_wiener.contract`: one message per sample, or one batch message
per ``batch`` samples.  Sample ``i`` gets ``seq = start_seq + i`` and the
sample time ``t = t0 + i dt`` (wall clock, ns; ``dt = 1/rate``); it is
published at that time, paced by a monotonic clock (a batch when its last
sample is due).  The publishers use congestion control ``BLOCK`` so that a
busy link delays samples rather than dropping them.  The plant stops by itself
after its samples (or ``duration``).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

import zenoh

from ..contract import DEFAULT_PREFIX, MAX_BATCH, batch_payload, check_plant, key, sample_payload
from ..errors import ConfigError, DataError
from ..systems import SYSTEMS, Dataset, generate
from ..transport import close_session, open_session, wait_matching, zenoh_config

__all__ = ["PlantPublisher", "PlantStats"]


@dataclass(frozen=True)
class PlantStats:
    """What a plant run did."""

    name: str
    samples: int
    messages: int
    elapsed: float
    rate: float
    max_behind: float
    matched: bool
    stopped: bool

    def line(self) -> str:
        """One-line summary."""
        return (f"plant {self.name!r}: published {self.samples} samples in {self.messages} messages "
                f"in {self.elapsed:.2f} s ({self.rate:.0f} samples/s, at most {self.max_behind * 1e3:.1f} ms "
                f"behind schedule){'' if self.matched else '; no subscriber was matched before the start'}"
                f"{'; stopped early' if self.stopped else ''}")


class PlantPublisher:
    """Publish a simulated plant's samples on Zenoh.

    Parameters
    ----------
    system : str
        Reference system (:data:`online_wiener.systems.SYSTEMS`).
    rate : float
        Samples per second.
    batch : int
        Samples per message (1: single-sample messages).
    samples, duration : int, float, optional
        Number of samples, or seconds of data at ``rate`` (default 10 s).
    sigma, seed
        Noise standard deviation and seed of :func:`~online_wiener.systems.generate`.
    name, prefix : str
        Plant name and key prefix: keys ``<prefix>/<name>/u`` and ``/y``.
    zenoh : dict, connect, listen, mode
        Zenoh configuration (see :func:`~online_wiener.transport.zenoh_config`).
    wait : float
        Seconds to wait for a matching subscriber before the first sample.
    start_seq : int
        ``seq`` of the first sample.
    dataset : Dataset, optional
        Publish these samples instead of simulating ``system``.
    """

    def __init__(self, *, system: str = "paper", rate: float = 1000.0, batch: int = 1,
                 samples: int | None = None, duration: float | None = None, sigma: float = 0.025,
                 seed: int | None = 0, name: str = "paper", prefix: str = DEFAULT_PREFIX,
                 zenoh: dict[str, Any] | None = None, connect: Sequence[str] | None = None,
                 listen: Sequence[str] | None = None, mode: str | None = None, wait: float = 5.0,
                 start_seq: int = 0, dataset: Dataset | None = None) -> None:
        if system not in SYSTEMS:
            raise ConfigError(f"unknown system {system!r} (known: {', '.join(sorted(SYSTEMS))})")
        if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
            raise ConfigError(f"--rate must be a positive number, got {rate!r}")
        if not (isinstance(batch, int) and 1 <= batch <= MAX_BATCH):
            raise ConfigError(f"--batch must be an integer in 1..{MAX_BATCH}, got {batch!r}")
        if samples is None:
            d = 10.0 if duration is None else duration
            if not (math.isfinite(d) and d > 0):
                raise ConfigError(f"--duration must be a positive number, got {duration!r}")
            samples = max(1, int(round(d * rate)))
        if not (isinstance(samples, int) and samples >= 1):
            raise ConfigError(f"--samples must be an integer >= 1, got {samples!r}")
        if not (math.isfinite(sigma) and sigma >= 0):
            raise ConfigError(f"--sigma must be a finite number >= 0, got {sigma!r}")
        try:
            check_plant(name)
            key(prefix, name, "u")
        except DataError as exc:
            raise ConfigError(str(exc)) from None
        if start_seq < 0:
            raise ConfigError("start seq must be >= 0")
        self.system, self.rate, self.batch, self.samples = system, float(rate), batch, samples
        self.sigma, self.seed, self.name, self.prefix = float(sigma), seed, name, prefix
        self.wait, self.start_seq = float(wait), int(start_seq)
        self._zcfg = zenoh_config(zenoh, mode=mode, connect=connect, listen=listen)
        self._dataset = dataset
        self.published = 0

    @property
    def model(self) -> Any:
        """The true model of the published samples."""
        return self._dataset.model if self._dataset is not None else SYSTEMS[self.system]()

    def dataset(self) -> Dataset:
        """The samples to publish (simulated on first use)."""
        if self._dataset is None:
            self._dataset = generate(SYSTEMS[self.system](), self.samples, self.sigma, seed=self.seed)
        return self._dataset

    def run(self, stop: threading.Event | None = None) -> PlantStats:
        """Publish every sample (or until ``stop`` is set); return the statistics."""
        stop = stop or threading.Event()
        d = self.dataset()
        u = np.asarray(d.u, dtype=float)[: self.samples].tolist()
        y = np.asarray(d.y, dtype=float)[: self.samples].tolist()
        n = len(u)
        session = open_session(self._zcfg)
        pubs: list[Any] = []
        try:
            block = zenoh.CongestionControl.BLOCK
            pu = session.declare_publisher(key(self.prefix, self.name, "u"), congestion_control=block)
            py = session.declare_publisher(key(self.prefix, self.name, "y"), congestion_control=block)
            pubs = [pu, py]
            matched = wait_matching(pubs, self.wait) if self.wait > 0 else True
            period = 1.0 / self.rate
            dt_ns = int(round(1e9 / self.rate))
            batch, s0 = self.batch, self.start_seq
            t0 = time.monotonic()
            t0_ns = time.time_ns()
            i = msgs = 0
            behind = 0.0
            put_u, put_y = pu.put, py.put
            while i < n:
                j = min(i + batch, n)
                due = t0 + (j - 1) * period
                while True:
                    now = time.monotonic()
                    ahead = due - now
                    if ahead <= 2e-4 or stop.is_set():
                        break
                    if ahead > 0.02:
                        stop.wait(min(ahead - 0.01, 0.1))
                    else:
                        time.sleep(ahead)
                if stop.is_set():
                    break
                behind = max(behind, now - due)
                if batch == 1:
                    t = t0_ns + i * dt_ns
                    put_u(sample_payload(s0 + i, t, u[i]))
                    put_y(sample_payload(s0 + i, t, y[i]))
                else:
                    t = t0_ns + i * dt_ns
                    put_u(batch_payload(s0 + i, t, dt_ns, u[i:j]))
                    put_y(batch_payload(s0 + i, t, dt_ns, y[i:j]))
                msgs += 2
                i = j
                self.published = i
            elapsed = time.monotonic() - t0
        finally:
            close_session(session, pubs)
        return PlantStats(name=self.name, samples=i, messages=msgs, elapsed=elapsed,
                          rate=i / elapsed if elapsed > 0 else 0.0, max_behind=max(0.0, behind),
                          matched=matched, stopped=i < n)
