"""``online-wiener inspect FILE.mcap``: what a recording holds and what to pass to ``--u``/``--y``.

:func:`inspect_mcap` reads an MCAP file once (:class:`~online_wiener.mcap_scan.McapScan`)
and reports per topic the schema name and encodings, the message count, the
time span and rate, the time source (``header.stamp`` or log time, the rule of
:mod:`online_wiener.foreign`) and the numeric leaf paths of its first message
(message paths ready for ``--u``/``--y``); a topic whose encoding cannot be
decoded is listed with the reason, never an error.  For every ordered pair of
topics with numeric fields it gives the **typical lag**: the median, over the
messages of topic B, of the time since the latest message of topic A.  A
command topic that follows the measurement topic by a small fraction of the
period is the off-by-one case of :mod:`online_wiener.resample`.

Times of the first ``max_times`` messages per topic are kept for the rates and
lags (bounded memory); counts and spans cover the whole file.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from .decoders import DecoderSet
from .errors import DataError
from .foreign import HEADER_STAMP, stamp_ns
from .mcap_scan import McapScan
from .messagepath import MessagePath, numeric_leaves

__all__ = ["inspect_mcap", "format_inspection"]


class _TopicInfo:
    def __init__(self, ch: Any, schema: Any, decoders: DecoderSet) -> None:
        self.topic = ch.topic
        self.schema = "" if schema is None else schema.name
        self.schema_encoding = "" if schema is None else schema.encoding
        self.message_encoding = ch.message_encoding
        self.count = 0
        self.times: list[int] = []
        self.first_log: int | None = None
        self.last_log: int | None = None
        self.time_from = "log time"
        self.fields: list[str] = []
        self.error: str | None = None
        self.undecodable = 0
        self.decode: Any = None
        self.header: bool | None = None
        try:
            self.decode = decoders.decoder_for(schema, ch.message_encoding, ch.topic)
        except DataError as exc:
            self.error = str(exc)

    def add(self, log_time: int, data: bytes, max_times: int) -> None:
        self.count += 1
        if self.first_log is None:
            self.first_log = log_time
        self.last_log = log_time
        if self.decode is None or len(self.times) >= max_times:
            return
        try:
            msg = self.decode(data)
        except Exception:  # counted: one bad message does not stop the listing
            self.undecodable += 1
            return
        if self.header is None:
            self.fields = [str(MessagePath(self.topic, f)) for f, _ in numeric_leaves(msg)]
            try:
                self.header = stamp_ns(HEADER_STAMP.get(msg)) is not None
            except DataError:
                self.header = False
            self.time_from = "header.stamp" if self.header else "log time"
        t = None
        if self.header:
            try:
                t = stamp_ns(HEADER_STAMP.get(msg))
            except DataError:
                t = None
        self.times.append(log_time if t is None else t)

    def to_dict(self) -> dict[str, Any]:
        t = np.asarray(self.times, dtype=np.int64)
        rate = None
        if t.size >= 2 and t.max() > t.min():
            rate = (t.size - 1) / ((t.max() - t.min()) / 1e9)
        return {"topic": self.topic, "schema": self.schema, "schema_encoding": self.schema_encoding,
                "message_encoding": self.message_encoding, "messages": self.count,
                "start_s": None if self.first_log is None else self.first_log / 1e9,
                "end_s": None if self.last_log is None else self.last_log / 1e9,
                "rate_hz": rate, "time": self.time_from if self.decode is not None else "log time",
                "fields": self.fields, "undecodable": self.undecodable, "error": self.error}


def _median_lag(a: np.ndarray, b: np.ndarray) -> float | None:
    """Median over ``b`` of ``t_b`` minus the latest ``t_a <= t_b`` (seconds), None without such pairs."""
    a = np.sort(a)
    idx = np.searchsorted(a, b, side="right") - 1
    ok = idx >= 0
    if not ok.any():
        return None
    return float(np.median(b[ok] - a[idx[ok]])) / 1e9


def inspect_mcap(path: str | os.PathLike[str], *, max_times: int = 100_000, max_lag_topics: int = 16) -> dict[str, Any]:
    """The summary of an MCAP file as a JSON object (module docstring; ``inspect --json``).

    Raises
    ------
    RecordingError
        Not an MCAP file.
    """
    path = os.fspath(path)
    scan = McapScan(path)
    decoders = DecoderSet()
    infos: dict[int, _TopicInfo] = {}
    for ch, log_time, _pub, data in scan.messages():
        info = infos.get(ch.id)
        if info is None:
            info = infos[ch.id] = _TopicInfo(ch, scan.schemas.get(ch.schema_id), decoders)
        info.add(log_time, data, max_times)
    for cid, ch in scan.channels.items():  # channels without messages
        if cid not in infos:
            infos[cid] = _TopicInfo(ch, scan.schemas.get(ch.schema_id), decoders)
    topics = sorted(infos.values(), key=lambda i: i.topic)
    starts = [i.first_log for i in topics if i.first_log is not None]
    ends = [i.last_log for i in topics if i.last_log is not None]
    lags = []
    numeric = [i for i in topics if i.fields and len(i.times) >= 2][:max_lag_topics]
    for a in numeric:
        ta = np.asarray(a.times, dtype=np.int64)
        for b in numeric:
            if a is b:
                continue
            lag = _median_lag(ta, np.asarray(b.times, dtype=np.int64))
            if lag is not None:
                period = b.to_dict()["rate_hz"]
                lags.append({"after": a.topic, "topic": b.topic, "median_s": lag,
                             "periods": None if not period else lag * period})
    return {"file": path, "size_bytes": os.path.getsize(path), "library": scan.library,
            "messages": sum(scan.counts.values()),
            "start_s": min(starts) / 1e9 if starts else None, "end_s": max(ends) / 1e9 if ends else None,
            "duration_s": (max(ends) - min(starts)) / 1e9 if starts else None,
            "truncated": scan.stopped_at, "topics": [i.to_dict() for i in topics], "lags": lags}


def format_inspection(info: dict[str, Any], *, max_fields: int = 24) -> str:
    """The text form of :func:`inspect_mcap` (like ``ros2 bag info``)."""
    def num(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    lines = [f"File:      {info['file']} ({info['size_bytes']:,} bytes, library {info['library'] or 'unknown'})",
             f"Duration:  {num(info['duration_s'], '.6g')} s (log time {num(info['start_s'], '.9f')} "
             f"to {num(info['end_s'], '.9f')})",
             f"Messages:  {info['messages']:,}"]
    if info["truncated"]:
        lines.append(f"Warning:   incomplete file: {info['truncated']}")
    lines.append("Topics:")
    for t in info["topics"]:
        enc = f"{t['schema_encoding'] or 'no schema'}/{t['message_encoding'] or '-'}"
        lines.append(f"  {t['topic']}  {t['schema'] or '(no schema name)'} ({enc})  {t['messages']:,} messages  "
                     f"{num(t['rate_hz'], '.6g')} Hz  time: {t['time']}")
        if t["error"]:
            lines.append(f"      not decodable: {t['error']}")
        if t["undecodable"]:
            lines.append(f"      {t['undecodable']} messages could not be decoded")
        shown = t["fields"][:max_fields]
        for f in shown:
            lines.append(f"      {f}")
        if len(t["fields"]) > len(shown):
            lines.append(f"      ... {len(t['fields']) - len(shown)} more (--json lists all)")
    if info["lags"]:
        lines.append("Typical lag (median over the messages of a topic of the time since the latest message of another):")
        for g in info["lags"]:
            per = "" if g["periods"] is None else f" ({g['periods']:.3g} of its periods)"
            lines.append(f"  {g['topic']} after {g['after']}: {g['median_s'] * 1e3:.6g} ms{per}")
    return "\n".join(lines)
