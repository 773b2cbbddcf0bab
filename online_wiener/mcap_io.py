"""MCAP recording and reading of samples and online estimates.

The contract (shared with the Zenoh service):

* Topics equal the Zenoh key expressions ``<prefix>/<plant>/u``,
  ``<prefix>/<plant>/y`` and ``<prefix>/<plant>/estimate`` (default prefix
  ``wiener``).
* Schema encoding ``jsonschema``, message encoding ``json``.  A sample is
  ``{"seq": int, "t": int (ns), "value": float}`` (:data:`SAMPLE_SCHEMA`); an
  estimate is ``{"seq", "t"}`` plus the flat fields of ``Estimate.to_dict()``
  (:data:`ESTIMATE_SCHEMA`).  JSON has no NaN/Infinity: a non-finite number is
  written as ``null`` and both schemas say so.  ``seq`` pairs ``u_i`` with
  ``y_i`` (sample ``i`` of the system (1)); the estimate at ``seq = i`` includes
  the samples up to and including ``i``.
* ``log_time`` is the receive/processing time in ns, ``publish_time`` the sample
  time ``t``; the MCAP ``sequence`` field holds ``seq`` modulo 2^32.
* A metadata record named ``online-wiener`` (:data:`METADATA_NAME`) holds the
  package version, the prefix, the orders and every identifier option (JSON
  encoded; MCAP metadata maps strings to strings), so that a recording alone
  is enough to replay it with the same configuration, and the numeric platform
  of the writer (``platform``, :func:`~online_wiener.numeric_platform.numeric_platform`),
  which decides whether a replay can be compared byte for byte.
* Chunked (small chunks), zstd compressed, with chunk, data-section and summary
  CRCs and a summary section.  :class:`Recorder` flushes complete chunks to the
  file at least every ``flush_interval`` seconds, so a writer killed with
  SIGKILL leaves every complete chunk readable.

:class:`Recorder` writes through a small chunk writer of this module whose
records, except the per-sample message record, are serialised by the ``mcap``
package (``mcap.records``); the tests read its files with the official Python
(CRC validation) and TypeScript readers.  Reading is in
:mod:`online_wiener.mcap_reader` (:func:`read_recording`, re-exported here):
file order, record by record, budgets on every chunk, the sample validator of
:mod:`online_wiener.contract` and the alignment policy of
:mod:`online_wiener.alignment`, each case counted in :attr:`PlantData.counts`.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import threading
import time
import zlib
from contextlib import contextmanager
from typing import IO, Any, Iterable, Iterator, Mapping, Sequence

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from . import __version__
from .contract import (
    CANONICAL_SAMPLE,
    CHANNEL_SCHEMAS,
    DEFAULT_PREFIX,
    ESTIMATE_SCHEMA,
    ESTIMATE_SCHEMA_NAME,
    MESSAGE_ENCODING,
    MODEL_SCHEMA,
    MODEL_SCHEMA_NAME,
    SAMPLE_SCHEMA,
    SAMPLE_SCHEMA_NAME,
    SCHEMA_ENCODING,
    check_prefix,
    encode,
    estimate_message,
    estimate_payload,
    jsonable,
    sample_payload,
    sample_payloads,
    topic,
)
from .numeric_platform import numeric_platform
from .errors import DataError, RecordingError
from .mcap_reader import MAGIC, METADATA_NAME, OP_MESSAGE, PlantData, Recording, read_recording
from .recursive import OnlineIdentifier

__all__ = [
    "SAMPLE_SCHEMA",
    "ESTIMATE_SCHEMA",
    "SAMPLE_SCHEMA_NAME",
    "ESTIMATE_SCHEMA_NAME",
    "MODEL_SCHEMA",
    "MODEL_SCHEMA_NAME",
    "METADATA_NAME",
    "DEFAULT_PREFIX",
    "estimate_message",
    "encode",
    "jsonable",
    "sample_payload",
    "topic",
    "CANONICAL_SAMPLE",
    "make_metadata",
    "Recorder",
    "PlantData",
    "Recording",
    "read_recording",
    "write_simulation",
    "closing_on_signals",
]


def make_metadata(
    orders: Sequence[int] | None = None,
    options: Mapping[str, Any] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Metadata for a :class:`Recorder`: orders and identifier options plus extra keys.

    Values that are not strings are JSON-encoded by the recorder.

    Examples
    --------
    >>> make_metadata((2, 2, 5), {"forgetting": 0.999}, system="paper")
    {'orders': [2, 2, 5], 'options': {'forgetting': 0.999}, 'system': 'paper'}
    """
    md: dict[str, Any] = {}
    if orders is not None:
        md["orders"] = [int(v) for v in orders]
    if options is not None:
        md["options"] = jsonable(dict(options))
    md.update(extra)
    return md


def _metadata_strings(metadata: Mapping[str, Any], prefix: str) -> dict[str, str]:
    out: dict[str, str] = {"version": __version__, "prefix": prefix}
    for k, v in metadata.items():
        out[str(k)] = v if isinstance(v, str) else json.dumps(jsonable(v), allow_nan=False, sort_keys=True)
    out["prefix"] = prefix
    out["platform"] = json.dumps(numeric_platform(), sort_keys=True)  # the writer's, whatever was passed
    return out


# ------------------------------------------------------------------ writing
class _SignalGuard(threading.local):
    """Defers the exception of a :func:`closing_on_signals` handler while a writer is mid-record.

    An exception raised inside the ``mcap`` writer would leave a half-written
    record (or statistics that count a message never written); the handler
    only notes the signal then, and :meth:`Recorder` raises it when the record
    is complete.  Per thread: the handlers run in the main thread and look at
    the main thread's writes only.
    """

    def __init__(self) -> None:
        self.depth = 0
        self.pending: int | None = None

    def __enter__(self) -> None:
        self.depth += 1

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        self.depth -= 1
        if self.depth == 0 and self.pending is not None and exc_type is None:
            signum, self.pending = self.pending, None
            _raise_for_signal(signum)


_GUARD = _SignalGuard()
_MSG_RECORD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length, channel id, length of the entries
_U64 = 1 << 64  # MCAP's times (ns) are unsigned 64-bit integers


def _message_index(channel_id: int, entries: list[int]) -> bytes:
    """The message index record of a channel in a chunk, ``entries`` its messages' log times and
    offsets in turn: the bytes of ``mcap.records.MessageIndex`` (checked in the tests), packed at
    once (the ``mcap`` package writes an entry in two calls: a fifth of a recording's time in a profile)."""
    n = len(entries)
    return _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + 8 * n, channel_id, 8 * n) + struct.pack(f"<{n}Q", *entries)


def _log_time(log_time: int | None) -> int:
    """A message's log time: now (ns) when ``None``, else ``log_time`` as an int in ``[0, 2^64)``."""
    if log_time is None:
        return time.time_ns()
    lt = int(log_time)
    if not 0 <= lt < _U64:
        raise DataError(f"log_time must be in [0, 2^64) ns, got {lt}")
    return lt


def _raise_for_signal(signum: int) -> None:
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + signum)


class _Writer:
    """A chunked MCAP writer: zstd chunks with CRCs, message and chunk indexes,
    metadata index, statistics, the repeated schemas and channels and summary
    offsets in the summary section, and the data-section CRC.

    The records are those of ``mcap.writer.Writer`` and every record but the
    message is serialised by the ``mcap`` package itself (``mcap.records``); a
    message, the one record written per sample, is packed here with one
    ``struct.pack`` (``mcap.writer.Writer.add_message`` costs about five times
    as much, which bounds the rate of a recording service).  Files are checked
    with the official readers (Python with CRC validation, TypeScript) in the
    tests.
    """

    def __init__(self, stream: IO[bytes], chunk_size: int) -> None:
        self._stream = stream
        self._chunk_size = int(chunk_size)
        self._zstd = zstandard.ZstdCompressor()
        self._pos = 0  # bytes written
        self._crc = 0  # of the data section
        self._schemas: list[Any] = []
        self._channels: list[Any] = []
        self._chunk_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._counts: dict[int, int] = {}  # messages per channel
        self._messages = 0
        self._start = self._end = 0  # message log times of the file
        self._metadata_count = 0
        self._buf = bytearray()  # records of the chunk in progress
        self._index: dict[int, list[int]] = {}  # channel -> log_time, offset in the chunk, of each message
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0

    @staticmethod
    def _bytes(record: Any) -> bytes:
        b = RecordBuilder()
        record.write(b)
        return b.end()

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def start(self, library: str) -> None:
        self._write(MAGIC)
        self._write(self._bytes(Header(profile="", library=library)))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        rec = self._bytes(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(rec), name=name))
        self._metadata_count += 1
        self._write(rec)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._buf += self._bytes(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: Mapping[str, str]) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata))
        self._channels.append(channel)
        self._counts[channel.id] = 0
        self._buf += self._bytes(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        self._add(((channel_id, log_time, data, publish_time, sequence),))

    def add_pairs(self, cu: int, cy: int, log_times: Sequence[int], sequences: Sequence[int], tu: Sequence[int],
                  pu: Sequence[bytes], ty: Sequence[int], py: Sequence[bytes]) -> None:
        """:meth:`add_message` of the input (channel ``cu``) then the output (``cy``) of each pair
        ``k``: log time ``log_times[k]``, sequence ``sequences[k]``, publish times ``tu[k]``,
        ``ty[k]``, data ``pu[k]``, ``py[k]``."""
        self._add(m for lt, s, a, da, b, db in zip(log_times, sequences, tu, pu, ty, py)
                  for m in ((cu, lt, da, a, s), (cy, lt, db, b, s)))

    def _add(self, messages: Iterable[tuple[int, int, bytes, int, int]]) -> None:
        """The records of ``(channel_id, log_time, data, publish_time, sequence)`` in turn; a
        chunk closes after the message that takes it past the chunk size.  A message that
        cannot be packed raises before anything of it is written; the ones before it stay
        written and counted."""
        buf, index, counts, size = self._buf, self._index, self._counts, self._chunk_size
        pack = _MSG_RECORD.pack
        count, t0, t1 = self._chunk_messages, self._chunk_start, self._chunk_end
        try:
            for channel_id, log_time, data, publish_time, sequence in messages:
                head = pack(OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
                entries = index.get(channel_id)
                if entries is None:
                    entries = index[channel_id] = []
                entries += (log_time, len(buf))
                buf += head
                buf += data
                counts[channel_id] += 1
                if not count:
                    t0 = t1 = log_time
                elif log_time < t0:
                    t0 = log_time
                elif log_time > t1:
                    t1 = log_time
                count += 1
                if len(buf) > size:
                    self._chunk_messages, self._chunk_start, self._chunk_end = count, t0, t1
                    self._finish_chunk()
                    buf, index, count = self._buf, self._index, 0
        finally:
            self._chunk_messages, self._chunk_start, self._chunk_end = count, t0, t1

    def _finish_chunk(self) -> None:
        if not self._chunk_messages:
            return  # schemas and channels wait for the first message, as in mcap.writer
        data = bytes(self._buf)
        packed = self._zstd.compress(data)
        t0, t1 = self._chunk_start, self._chunk_end
        rec = self._bytes(Chunk(compression="zstd", data=packed, message_start_time=t0, message_end_time=t1,
                                uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data)))
        start = self._pos
        self._write(rec)
        offsets: dict[int, int] = {}
        parts = []
        at = self._pos
        for cid, entries in self._index.items():
            offsets[cid] = at
            part = _message_index(cid, entries)
            parts.append(part)
            at += len(part)
        indexes = b"".join(parts)
        self._write(indexes)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=t0, message_end_time=t1, chunk_start_offset=start, chunk_length=len(rec),
            message_index_offsets=offsets, message_index_length=len(indexes), compression="zstd",
            compressed_size=len(packed), uncompressed_size=len(data)))
        if self._messages:
            self._start, self._end = min(self._start, t0), max(self._end, t1)
        else:
            self._start, self._end = t0, t1
        self._messages += self._chunk_messages
        self._buf = bytearray()
        self._index = {}
        self._chunk_messages = 0

    def flush(self) -> None:
        """Close the chunk in progress (if it holds a message) and flush the stream."""
        self._finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Last chunk, data end, summary section, footer and closing magic (the stream stays open)."""
        self._finish_chunk()
        self._write(self._bytes(DataEnd(data_section_crc=self._crc)))
        summary_start = self._pos
        stats = Statistics(message_count=self._messages, schema_count=len(self._schemas),
                           channel_count=len(self._channels), attachment_count=0,
                           metadata_count=self._metadata_count, chunk_count=len(self._chunk_indexes),
                           message_start_time=self._start, message_end_time=self._end,
                           channel_message_counts=dict(self._counts))
        groups = [(Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels), (Opcode.STATISTICS, [stats]),
                  (Opcode.CHUNK_INDEX, self._chunk_indexes), (Opcode.ATTACHMENT_INDEX, []),
                  (Opcode.METADATA_INDEX, self._metadata_indexes)]
        summary = bytearray()
        offsets = []
        for opcode, records in groups:
            start = len(summary)
            for r in records:
                summary += self._bytes(r)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=len(summary) - start))
        offset_start = summary_start + len(summary)
        for o in offsets:
            summary += self._bytes(o)
        crc = zlib.crc32(bytes(summary))
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc)
        self._stream.write(bytes(summary))
        self._stream.write(self._bytes(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                                              summary_crc=crc)))
        self._stream.write(MAGIC)


class Recorder:
    """Write samples and estimates of one or more plants to an MCAP file.

    Parameters
    ----------
    path : str or path-like
        Output file (created or truncated).
    metadata : dict
        Content of the ``online-wiener`` metadata record (see
        :func:`make_metadata`); ``version`` and ``prefix`` are added.
        Non-string values are JSON-encoded.
    prefix : str
        Topic prefix (the Zenoh key prefix).
    chunk_size : int
        Uncompressed chunk size in bytes before a chunk is closed.
    flush_interval : float
        :meth:`maybe_flush` (also called by every ``write_*``) closes the chunk
        in progress and flushes the file when this many seconds have passed.

    The recorder starts no thread; it is not thread-safe (use one writer
    thread).  Channels are registered on first use per plant.

    Examples
    --------
    >>> import os, tempfile
    >>> path = os.path.join(tempfile.mkdtemp(), "run.mcap")
    >>> with Recorder(path, metadata=make_metadata((1, 1, 2), {})) as rec:
    ...     for i in range(3):
    ...         rec.write_sample("p", "u", i, i * 1000, 0.5 * i)
    ...         rec.write_sample("p", "y", i, i * 1000, 0.25 * i)
    >>> read_recording(path).plant().y.tolist()
    [0.0, 0.25, 0.5]
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, Any],
        prefix: str = DEFAULT_PREFIX,
        chunk_size: int = 32 * 1024,
        flush_interval: float = 1.0,
    ) -> None:
        check_prefix(prefix)
        self.path = os.fspath(path)
        self.prefix = prefix
        self.flush_interval = float(flush_interval)
        self._file: IO[bytes] | None = open(self.path, "wb")
        try:
            with _GUARD:
                self._start(metadata, chunk_size)
        except BaseException:
            self._file.close()
            self._file = None
            raise
        self._channels: dict[tuple[str, str], int] = {}
        self._last_flush = time.monotonic()
        self.message_count = 0

    def _start(self, metadata: Mapping[str, Any], chunk_size: int) -> None:
        prefix = self.prefix
        # all indexes, message indexes included (16 bytes per message, ~40 % of a sample
        # recording): the indexed TypeScript reader (Foxglove) refuses chunk indexes without them
        self._writer = _Writer(self._file, chunk_size)
        self._writer.start(library=f"online-wiener {__version__}")
        self.metadata = _metadata_strings(metadata, prefix)
        self._writer.add_metadata(METADATA_NAME, self.metadata)
        self._schema_ids = {
            SAMPLE_SCHEMA_NAME: self._writer.register_schema(
                SAMPLE_SCHEMA_NAME, SCHEMA_ENCODING, json.dumps(SAMPLE_SCHEMA, sort_keys=True).encode()),
            ESTIMATE_SCHEMA_NAME: self._writer.register_schema(
                ESTIMATE_SCHEMA_NAME, SCHEMA_ENCODING, json.dumps(ESTIMATE_SCHEMA, sort_keys=True).encode()),

        }
        self._writer.flush()

    # -------------------------------------------------------------- channels
    def _channel(self, plant: str, kind: str) -> int:
        key = (plant, kind)
        cid = self._channels.get(key)
        if cid is None:
            if self._file is None:
                raise RecordingError(f"recorder for {self.path} is closed")
            schema_name = CHANNEL_SCHEMAS[kind][0] if kind in CHANNEL_SCHEMAS else None
            name = topic(self.prefix, plant, kind)
            assert schema_name is not None
            if schema_name not in self._schema_ids:  # the control schema: only in files with controls
                self._schema_ids[schema_name] = self._writer.register_schema(
                    schema_name, SCHEMA_ENCODING, json.dumps(CHANNEL_SCHEMAS[kind][1], sort_keys=True).encode())
            cid = self._writer.register_channel(
                name, MESSAGE_ENCODING, self._schema_ids[schema_name], {"plant": plant, "kind": kind})
            self._channels[key] = cid
        return cid

    # ---------------------------------------------------------------- writes
    def _checked(self, seq: int, t: int) -> tuple[int, int]:
        """``(seq, t)`` as ints, for an open recorder; else the error to raise."""
        if self._file is None:
            raise RecordingError(f"recorder for {self.path} is closed")
        seq, t = int(seq), int(t)
        if seq < 0 or not 0 <= t < _U64:
            raise DataError(f"seq must be >= 0 and t in [0, 2^64) ns, got seq={seq} t={t}")
        return seq, t

    def write_sample(self, plant: str, kind: str, seq: int, t: int, value: float,
                     log_time: int | None = None) -> None:
        """Record sample ``seq`` (time ``t`` ns) of the input (``kind='u'``) or output (``'y'``)."""
        if kind not in ("u", "y"):
            raise DataError(f"sample kind must be 'u' or 'y', got {kind!r}")
        seq, t = self._checked(seq, t)
        data = sample_payload(seq, t, value)
        lt = _log_time(log_time)
        with _GUARD:
            self._writer.add_message(self._channel(plant, kind), log_time=lt, data=data, publish_time=t,
                                     sequence=seq & 0xFFFFFFFF)
            self.message_count += 1
            self.maybe_flush()

    def write_pairs(self, plant: str, seq: Sequence[int], tu: Sequence[int], u: Sequence[float],
                    ty: Sequence[int], y: Sequence[float], log_times: Sequence[int] | None = None) -> None:
        """Record the pairs ``k``: input sample ``seq[k]`` at ``tu[k]`` and output sample at ``ty[k]``.

        The same records as :meth:`write_sample` on each ``u`` then ``y`` sample,
        with one argument check and one flush check for the whole batch.
        ``log_times`` (one per pair) defaults to the current time.
        """
        if self._file is None:
            raise RecordingError(f"recorder for {self.path} is closed")
        seq, tu, ty = [int(v) for v in seq], [int(v) for v in tu], [int(v) for v in ty]
        n = len(seq)
        if not len(tu) == len(u) == len(ty) == len(y) == n or (log_times is not None and len(log_times) != n):
            raise DataError("write_pairs: the sequences differ in length")
        if not n:
            return
        if min(seq) < 0 or min(tu) < 0 or min(ty) < 0 or max(tu) >= _U64 or max(ty) >= _U64:
            raise DataError("seq must be >= 0 and t in [0, 2^64) ns")
        lts = [time.time_ns()] * n if log_times is None else [_log_time(v) for v in log_times]
        cu, cy = self._channel(plant, "u"), self._channel(plant, "y")
        pu, py = sample_payloads(seq, tu, u), sample_payloads(seq, ty, y)
        with _GUARD:
            self._writer.add_pairs(cu, cy, lts, [s & 0xFFFFFFFF for s in seq], tu, pu, ty, py)
            self.message_count += 2 * n
            self.maybe_flush()

    def write_estimate(self, plant: str, estimate: Any, seq: int, t: int,
                       log_time: int | None = None) -> bytes:
        """Record an estimate (an ``Estimate`` or a message dict) as of sample ``seq``.

        Returns the encoded message (what :func:`encode` gives for
        :func:`estimate_message`).
        """
        seq, t = self._checked(seq, t)
        data = estimate_payload(estimate, seq, t)
        lt = _log_time(log_time)
        with _GUARD:
            self._writer.add_message(self._channel(plant, "estimate"), log_time=lt, data=data, publish_time=t,
                                     sequence=seq & 0xFFFFFFFF)
            self.message_count += 1
            self.maybe_flush()
        return data

    def write_encoded(self, plant: str, kind: str, data: bytes, seq: int, t: int,
                      log_time: int | None = None) -> None:
        """Record an already encoded message (e.g. from :func:`encode`) on ``kind``'s channel.

        The caller vouches that ``data`` follows the channel's schema.
        """
        seq, t = self._checked(seq, t)
        lt = _log_time(log_time)
        with _GUARD:
            self._writer.add_message(self._channel(plant, kind), log_time=lt, data=bytes(data), publish_time=t,
                                     sequence=seq & 0xFFFFFFFF)
            self.message_count += 1
            self.maybe_flush()

    # ---------------------------------------------------------------- flush
    def maybe_flush(self) -> bool:
        """Flush if ``flush_interval`` seconds have passed since the last flush; return whether it did."""
        if self._file is not None and time.monotonic() - self._last_flush >= self.flush_interval:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the chunk in progress and flush the file (complete chunks survive a kill)."""
        if self._file is None:
            return
        with _GUARD:
            self._writer.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the last chunk, the summary section and the footer; idempotent."""
        if self._file is None:
            return
        with _GUARD:
            f, self._file = self._file, None
            try:
                self._writer.finish()
            finally:
                f.close()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has run."""
        return self._file is None

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort on forgotten recorders
        try:
            if getattr(self, "_file", None) is not None:
                self.close()
        except Exception:
            pass


@contextmanager
def closing_on_signals() -> Iterator[None]:
    """Turn SIGTERM into ``SystemExit(143)`` (and keep SIGINT as ``KeyboardInterrupt``) meanwhile.

    Both exceptions unwind the ``with Recorder(...)`` blocks of the caller, so
    the writers are closed (summary and footer written) before the process
    exits.  A signal that arrives while a :class:`Recorder` is inside the
    ``mcap`` writer is raised as soon as the record is complete, so no
    record is ever half written.  Only acts in the main thread; restores the
    previous handlers.

    Examples
    --------
    >>> with closing_on_signals():
    ...     pass
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _handler(signum: int, frame: Any) -> None:
        if _GUARD.depth:
            _GUARD.pending = signum  # a record is half written: raise when it is complete
            return
        _raise_for_signal(signum)

    old_term = signal.signal(signal.SIGTERM, _handler)
    old_int = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)


# --------------------------------------------------------------- simulation
SIMULATION_DT_NS = 1_000_000  # 1 ms between samples of a simulated recording


def write_simulation(
    path: str | os.PathLike[str],
    dataset: Any,
    *,
    with_estimates: bool,
    seed: int | None,
    system: str,
    prefix: str = DEFAULT_PREFIX,
    plant: str = "paper",
    every: int = 10,
    options: Mapping[str, Any] | None = None,
    orders: Sequence[int] | None = None,
    truth: Sequence[tuple[int, Any]] | None = None,
    extra_metadata: Mapping[str, Any] | None = None,
) -> int:
    """Record a simulated :class:`~online_wiener.systems.Dataset` (and its online estimates).

    Sample ``i`` gets ``seq = i`` and ``t = i * 1 ms``; ``log_time = t``, so the
    file depends only on its inputs.  With ``with_estimates``, an
    ``OnlineIdentifier`` of the model's orders (or ``orders``) with default
    options (or ``options``) runs over the samples and its estimate is recorded
    after every ``every``-th sample (``seq = every-1, 2 every-1, ...``) and
    after the last one; the estimate at ``seq = i`` includes samples ``0..i``.

    ``truth`` is a list of ``(first_seq, WienerModel)`` for recordings whose
    true system changes; by default it is ``[(0, dataset.model)]``.

    Returns the number of estimates written.

    Examples
    --------
    >>> import os, tempfile
    >>> from online_wiener.systems import generate, paper_system
    >>> path = os.path.join(tempfile.mkdtemp(), "sim.mcap")
    >>> write_simulation(path, generate(paper_system(), 50, 0.025, seed=1), with_estimates=False,
    ...                  seed=1, system="paper")
    0
    >>> read_recording(path).plant("paper").n
    50
    """
    if every < 1:
        raise DataError("every must be >= 1")
    u = np.asarray(dataset.u, dtype=float).tolist()
    y = np.asarray(dataset.y, dtype=float).tolist()
    model = dataset.model
    orders = tuple(int(v) for v in (orders or model.orders))
    ident = None
    if with_estimates:
        ident = OnlineIdentifier(*orders, **dict(options or {}))
        opts = dict(ident.options)
    else:
        opts = dict(options or {})
    truth_list = [(0, model)] if truth is None else list(truth)
    md = make_metadata(
        orders, opts, source="simulate", system=system, seed=seed, sigma=float(dataset.sigma),
        samples=len(u), dt_ns=SIMULATION_DT_NS, every=every,
        truth=[{"seq": int(s), "model": m.to_dict()} for s, m in truth_list],
        **dict(extra_metadata or {}),
    )
    n_est = 0
    with Recorder(path, metadata=md, prefix=prefix) as rec:
        for a in range(0, len(u), every):  # a block of samples, then its estimate
            b = min(a + every, len(u))
            seq = list(range(a, b))
            ts = [i * SIMULATION_DT_NS for i in seq]
            rec.write_pairs(plant, seq, ts, u[a:b], ts, y[a:b], log_times=ts)
            if ident is not None:
                rec.write_estimate(plant, ident.update_many(u[a:b], y[a:b]), b - 1, ts[-1], log_time=ts[-1])
                n_est += 1
    return n_est
