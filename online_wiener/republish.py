"""Live re-publishing of a recording (``online-wiener replay FILE --rate R --connect EP``)."""

from __future__ import annotations

import math
import time
from typing import Any, Sequence

import numpy as np

from .contract import DEFAULT_PREFIX, key, sample_payload
from .errors import ConfigError, DataError
from .mcap_reader import read_recording
from .transport import DEFAULT_ENDPOINT, close_session, open_session, wait_matching, zenoh_config

__all__ = ["republish"]


def republish(path: str, *, rate: float, connect: str | Sequence[str] | None,
              plant: str | None = None, prefix: str | None = DEFAULT_PREFIX) -> int:
    """Re-publish the u/y samples of a recording in real time, scaled by ``rate``.

    Samples keep their ``seq`` and value; they are paced by their recorded
    sample times ``t`` divided by ``rate`` (a recording without increasing
    times is paced at 1 ms per sample) and published with ``t`` set to the
    time of re-publication, so that a live service measures meaningful rates
    and latencies.  All plants of the recording are published unless
    ``plant`` is given.  ``prefix=None`` uses the recording's prefix.  Returns
    0 (the exit code of ``replay --rate``).

    Raises
    ------
    ConfigError
        For a rate that is not a positive number or an unusable endpoint.
    RecordingError
        For an unreadable recording.
    """
    if not (isinstance(rate, (int, float)) and rate > 0 and math.isfinite(rate)):
        raise ConfigError(f"--rate must be a positive number, got {rate!r}")
    rec = read_recording(path, plant=plant)
    if prefix is None:
        prefix = rec.prefix or DEFAULT_PREFIX
    names = [plant] if plant is not None else sorted(rec.plants)
    for name in names:  # the reader skips channels whose topic is not one plant; checked again here
        key(prefix, name, "u")
    events: list[tuple[float, str, int, float, float]] = []
    for name in names:
        pd = rec.plants[name]
        if pd.n == 0:
            continue
        t = pd.t.astype(np.int64)
        rel = (t - t[0]).astype(float) * 1e-9
        if pd.n > 1 and (not np.all(np.diff(rel) >= 0) or rel[-1] <= 0):
            rel = np.arange(pd.n) * 1e-3
        for s, r_, uv, yv in zip(pd.seq.tolist(), (rel / rate).tolist(), pd.u.tolist(), pd.y.tolist()):
            events.append((r_, name, s, uv, yv))
    events.sort(key=lambda e: e[0])
    if not events:
        raise DataError(f"{path}: no samples to re-publish")
    eps = [connect] if isinstance(connect, str) else list(connect or [DEFAULT_ENDPOINT])
    session = open_session(zenoh_config(connect=eps))
    pubs: dict[tuple[str, str], Any] = {}
    try:
        for name in names:
            for kind in ("u", "y"):
                pubs[name, kind] = session.declare_publisher(key(prefix, name, kind))
        wait_matching(pubs.values(), timeout=5.0)
        start = time.monotonic()
        for rel_t, name, s, uv, yv in events:
            delay = start + rel_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.time_ns()
            pubs[name, "u"].put(sample_payload(s, now, uv))
            pubs[name, "y"].put(sample_payload(s, now, yv))
        elapsed = time.monotonic() - start
    finally:
        close_session(session, pubs.values())
    print(f"re-published {len(events)} samples of {', '.join(names)} on {prefix}/<plant>/u|y "
          f"to {', '.join(eps)} in {elapsed:.2f} s (rate x{rate:g})")
    return 0
