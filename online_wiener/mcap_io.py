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
(CRC validation) and TypeScript readers.  :func:`read_recording` reads a file
in file order, record by record, with the record parsers of the ``mcap``
package, so a truncated file (a killed writer) yields everything up to the last
complete chunk, and reports where it stopped.

Alignment policy of :func:`read_recording` (every case is counted in
:attr:`PlantData.counts`, nothing is dropped silently):

``invalid``
    a u/y message that is not a JSON object with an integer ``seq >= 0``, an
    integer ``t`` and a numeric (or ``null``) ``value``: dropped.
``nonfinite``
    ``value`` is ``null``, NaN or infinite: the sample is dropped.
``duplicates``
    a ``seq`` already seen on the same channel: the later message is dropped
    (the first one wins).
``out_of_order``
    a ``seq`` lower than an earlier one on the same channel: kept, and put in
    its place (samples are ordered by ``seq``, not by file position).
``unpaired``
    a ``seq`` present on only one of u and y (after the rules above): dropped.
``gaps``
    the number of places where the paired ``seq`` values are not consecutive;
    :attr:`PlantData.segment_starts` gives the index of the first sample after
    each gap, so that a replay can restart its lag buffers there.
``invalid_estimates``
    an estimate message that is not a JSON object with an integer ``seq``.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import struct
import threading
import time
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from io import BytesIO
from typing import IO, Any, Iterator, Mapping, Sequence

import numpy as np

from . import __version__
from .numeric_platform import numeric_platform
from .errors import DataError, RecordingError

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
    "make_metadata",
    "Recorder",
    "PlantData",
    "Recording",
    "read_recording",
    "write_simulation",
    "closing_on_signals",
]

DEFAULT_PREFIX = "wiener"
METADATA_NAME = "online-wiener"
SAMPLE_SCHEMA_NAME = "online_wiener.Sample"
ESTIMATE_SCHEMA_NAME = "online_wiener.Estimate"
MODEL_SCHEMA_NAME = "online_wiener.Model"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
KINDS = ("u", "y", "estimate")

_NULLABLE = "null stands for a non-finite value (JSON has no NaN/Infinity)"
_num_or_null = {"type": ["number", "null"], "description": _NULLABLE}

SAMPLE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": SAMPLE_SCHEMA_NAME,
    "description": "One sample of the input u or the output y of a plant; u and y with the same seq form sample i of A(q) g(y_i) = B(q) u_i + eps_i.",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "minimum": 0, "description": "sample index i (pairs u_i with y_i)"},
        "t": {"type": "integer", "minimum": 0, "description": "sample time in nanoseconds"},
        "value": {"type": ["number", "null"], "description": "sample value; " + _NULLABLE},
    },
    "required": ["seq", "t", "value"],
}


def _num_array(desc: str) -> dict[str, Any]:
    return {"type": "array", "items": dict(_num_or_null), "description": desc}


ESTIMATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": ESTIMATE_SCHEMA_NAME,
    "description": "Online estimate of the polynomial Wiener model after the sample seq (it includes samples 0..seq). "
    + _NULLABLE + ".",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "minimum": 0, "description": "seq of the last sample included"},
        "t": {"type": "integer", "minimum": 0, "description": "sample time of that sample, ns"},
        "n": {"type": "integer", "minimum": 0, "description": "number of samples the estimate includes"},
        "stage": {"type": "string", "enum": ["warming", "ls", "iv", "ml"], "description": "estimator stage"},
        "a": _num_array("a_1..a_na of A(q^-1), eq. (9)"),
        "b": _num_array("b_1..b_nb of B(q^-1), eq. (10)"),
        "gamma": _num_array("gamma_0..gamma_r of g(y), eq. (12), gamma_1 = 1"),
        "sigma2": dict(_num_or_null, description="estimated variance of eps; " + _NULLABLE),
        "error": dict(_num_or_null, description="a-priori prediction error of the last sample; " + _NULLABLE),
        "se_a": _num_array("standard errors of a"),
        "se_b": _num_array("standard errors of b"),
        "se_gamma": _num_array("standard errors of gamma"),
        "rejected": {"type": "integer", "minimum": 0, "description": "samples rejected so far"},
        "projections": {"type": "integer", "minimum": 0, "description": "stability projections so far"},
        "resets": {"type": "integer", "minimum": 0, "description": "estimator resets so far"},
    },
    "required": ["seq", "t", "n", "stage", "a", "b", "gamma"],
}

#: The latest model of a plant, as the service answers ``<prefix>/<plant>/model`` queries.
MODEL_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": MODEL_SCHEMA_NAME,
    "description": "The latest polynomial Wiener model of a plant (WienerModel.to_dict() with the estimate's n, "
    "stage, seq and t). " + _NULLABLE + ".",
    "type": "object",
    "properties": {
        "plant": {"type": "string", "description": "plant name"},
        "na": {"type": "integer", "minimum": 0, "description": "order of A(q^-1)"},
        "nb": {"type": "integer", "minimum": 0, "description": "order of B(q^-1)"},
        "r": {"type": "integer", "minimum": 1, "description": "degree of g(y)"},
        "a": _num_array("a_1..a_na of A(q^-1), eq. (9)"),
        "b": _num_array("b_1..b_nb of B(q^-1), eq. (10)"),
        "gamma": _num_array("gamma_0..gamma_r of g(y), eq. (12), gamma_1 = 1"),
        "y_range": _num_array("interval [lo, hi] on which g is inverted, when set"),
        "n": {"type": "integer", "minimum": 0, "description": "number of samples the estimate includes"},
        "stage": {"type": "string", "enum": ["warming", "ls", "iv", "ml"], "description": "estimator stage"},
        "seq": {"type": ["integer", "null"], "description": "seq of the last sample included"},
        "t": {"type": ["integer", "null"], "description": "sample time of that sample, ns"},
    },
    "required": ["na", "nb", "r", "a", "b", "gamma"],
}

_SCHEMAS = {"u": (SAMPLE_SCHEMA_NAME, SAMPLE_SCHEMA), "y": (SAMPLE_SCHEMA_NAME, SAMPLE_SCHEMA),
            "estimate": (ESTIMATE_SCHEMA_NAME, ESTIMATE_SCHEMA)}
# Fields a foreign JSON schema must declare to be accepted for a channel.
_REQUIRED_PROPS = {"u": ("seq", "t", "value"), "y": ("seq", "t", "value"), "estimate": ("seq", "a", "b", "gamma")}


# ------------------------------------------------------------------ encoding
def jsonable(x: Any) -> Any:
    """``x`` with plain JSON values: non-finite floats become ``None``, numpy
    scalars and arrays plain numbers and lists, tuples lists, keys strings.

    What :func:`encode` writes, and what ``json.dumps(..., allow_nan=False)``
    accepts.

    Examples
    --------
    >>> jsonable({"a": np.array([1.0, np.nan]), 2: (np.int64(3), float("inf"))})
    {'a': [1.0, None], '2': [3, None]}
    """
    tx = type(x)
    if tx is float:
        return x if math.isfinite(x) else None
    if tx is int or tx is str or tx is bool or x is None:
        return x
    if tx is list or tx is tuple:
        return [jsonable(v) for v in x]
    if tx is dict or isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    return x


def encode(msg: Mapping[str, Any]) -> bytes:
    """Encode a message as compact JSON with sorted keys (deterministic bytes).

    Non-finite numbers become ``null`` (never NaN/Infinity); numpy scalars and
    arrays become plain numbers and lists.  Floats are written with Python's
    shortest round-trip representation, so decoding gives back the same bits.

    Examples
    --------
    >>> encode({"t": 5, "seq": 1, "value": float("nan")})
    b'{"seq":1,"t":5,"value":null}'
    >>> encode({"a": np.array([0.5, np.inf])})
    b'{"a":[0.5,null]}'
    """
    try:
        s = _ENCODER.encode(msg)
    except (TypeError, ValueError):
        s = _ENCODER.encode(jsonable(msg))
    return s.encode("utf-8")


_ENCODER = json.JSONEncoder(allow_nan=False, sort_keys=True, separators=(",", ":"))


def sample_payload(seq: int, t: int, value: float) -> bytes:
    """The encoded sample message: ``encode({"seq": seq, "t": t, "value": float(value)})``, faster.

    Examples
    --------
    >>> sample_payload(3, 3000000, 0.25)
    b'{"seq":3,"t":3000000,"value":0.25}'
    >>> sample_payload(3, 0, float("inf")) == encode({"seq": 3, "t": 0, "value": float("inf")})
    True
    """
    v = float(value)
    vs = repr(v) if math.isfinite(v) else "null"
    return f'{{"seq":{int(seq)},"t":{int(t)},"value":{vs}}}'.encode()


def estimate_message(estimate: Any, seq: int, t: int) -> dict[str, Any]:
    """The estimate message: ``{"seq": seq, "t": t}`` plus ``estimate.to_dict()``.

    ``estimate`` is an ``Estimate`` (anything with ``to_dict()``) or a mapping of
    the same fields; ``seq`` and ``t`` given here take precedence.  The values
    are cleaned (non-finite -> ``None``, numpy -> plain Python).

    Examples
    --------
    >>> m = estimate_message({"n": 10, "stage": "ls", "a": [0.1], "b": [0.2], "gamma": [0.0, 1.0],
    ...                       "sigma2": float("nan")}, seq=9, t=9000000)
    >>> m["seq"], m["n"], m["sigma2"]
    (9, 10, None)
    """
    from .recursive import Estimate

    if isinstance(estimate, Estimate):
        msg = estimate.to_dict()  # plain JSON values already (None for non-finite)
    else:
        msg = jsonable(estimate.to_dict() if hasattr(estimate, "to_dict") else dict(estimate))
    msg["seq"] = int(seq)
    msg["t"] = int(t)
    return msg


def topic(prefix: str, plant: str, kind: str) -> str:
    """The topic (= Zenoh key) of ``kind`` ('u', 'y' or 'estimate') of ``plant``.

    Examples
    --------
    >>> topic("wiener", "paper", "estimate")
    'wiener/paper/estimate'
    """
    if kind not in KINDS:
        raise DataError(f"unknown channel kind {kind!r} (expected one of {', '.join(KINDS)})")
    if not plant or "/" in plant or any(c in plant for c in "*$?#"):
        raise DataError(f"invalid plant name {plant!r} (one non-empty key chunk without / * $ ? #)")
    return f"{prefix}/{plant}/{kind}"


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
        import zstandard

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
        self._index: dict[int, list[tuple[int, int]]] = {}  # channel -> (log_time, offset) in the chunk
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0

    @staticmethod
    def _bytes(record: Any) -> bytes:
        from mcap.data_stream import RecordBuilder

        b = RecordBuilder()
        record.write(b)
        return b.end()

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def start(self, library: str) -> None:
        from mcap.records import Header

        self._write(_MAGIC)
        self._write(self._bytes(Header(profile="", library=library)))

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex

        rec = self._bytes(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(rec), name=name))
        self._metadata_count += 1
        self._write(rec)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        from mcap.records import Schema

        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._buf += self._bytes(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: Mapping[str, str]) -> int:
        from mcap.records import Channel

        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata))
        self._channels.append(channel)
        self._counts[channel.id] = 0
        self._buf += self._bytes(channel)
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        buf = self._buf
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index.append((log_time, len(buf)))
        buf += _MSG_RECORD.pack(_OP_MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
        buf += data
        self._counts[channel_id] += 1
        if self._chunk_messages:
            if log_time < self._chunk_start:
                self._chunk_start = log_time
            if log_time > self._chunk_end:
                self._chunk_end = log_time
        else:
            self._chunk_start = self._chunk_end = log_time
        self._chunk_messages += 1
        if len(buf) > self._chunk_size:
            self._finish_chunk()

    def _finish_chunk(self) -> None:
        from mcap.records import Chunk, ChunkIndex, MessageIndex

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
        for cid, records in self._index.items():
            offsets[cid] = at
            part = self._bytes(MessageIndex(channel_id=cid, records=records))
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
        from mcap.opcode import Opcode
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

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
        self._stream.write(_MAGIC)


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
        if not prefix or prefix.startswith("/") or prefix.endswith("/"):
            raise DataError(f"invalid topic prefix {prefix!r}")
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
            schema_name = _SCHEMAS[kind][0] if kind in _SCHEMAS else None
            name = topic(self.prefix, plant, kind)
            assert schema_name is not None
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
        if seq < 0 or t < 0:
            raise DataError(f"seq and t must be >= 0, got seq={seq} t={t}")
        return seq, t

    def write_sample(self, plant: str, kind: str, seq: int, t: int, value: float,
                     log_time: int | None = None) -> None:
        """Record sample ``seq`` (time ``t`` ns) of the input (``kind='u'``) or output (``'y'``)."""
        if kind not in ("u", "y"):
            raise DataError(f"sample kind must be 'u' or 'y', got {kind!r}")
        seq, t = self._checked(seq, t)
        data = sample_payload(seq, t, value)
        lt = time.time_ns() if log_time is None else int(log_time)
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
        if min(seq) < 0 or min(tu) < 0 or min(ty) < 0:
            raise DataError("seq and t must be >= 0")
        lts = [time.time_ns()] * n if log_times is None else [int(v) for v in log_times]
        cu, cy = self._channel(plant, "u"), self._channel(plant, "y")
        add = self._writer.add_message
        with _GUARD:
            for s, a, ua, b, yb, lt in zip(seq, tu, u, ty, y, lts):
                add(cu, lt, sample_payload(s, a, ua), a, s & 0xFFFFFFFF)
                add(cy, lt, sample_payload(s, b, yb), b, s & 0xFFFFFFFF)
            self.message_count += 2 * n
            self.maybe_flush()

    def write_estimate(self, plant: str, estimate: Any, seq: int, t: int,
                       log_time: int | None = None) -> bytes:
        """Record an estimate (an ``Estimate`` or a message dict) as of sample ``seq``.

        Returns the encoded message (what :func:`encode` gives for
        :func:`estimate_message`).
        """
        seq, t = self._checked(seq, t)
        data = encode(estimate_message(estimate, seq, t))
        lt = time.time_ns() if log_time is None else int(log_time)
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
        lt = time.time_ns() if log_time is None else int(log_time)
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


# ------------------------------------------------------------------ reading
@dataclass
class PlantData:
    """The aligned samples and the recorded estimates of one plant.

    ``seq``, ``t``, ``u`` and ``y`` are ordered by ``seq`` and hold only the
    pairs that passed the policy of the module docstring; ``counts`` holds the
    counters of that policy; ``estimates`` the recorded estimate messages
    (decoded dicts) in file order.
    """

    plant: str
    seq: np.ndarray
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    estimates: list[dict[str, Any]]
    counts: dict[str, int]
    segment_starts: list[int] = field(default_factory=list)

    @property
    def n(self) -> int:
        """Number of aligned samples."""
        return int(self.seq.size)

    def problems(self) -> list[str]:
        """One line per non-zero counter of the alignment policy."""
        return [f"plant {self.plant!r}: {v} {k.replace('_', ' ')}" for k, v in self.counts.items() if v]


@dataclass
class Recording:
    """What :func:`read_recording` found in a file."""

    path: str
    plants: dict[str, PlantData]
    metadata: dict[str, str] | None
    orders: tuple[int, int, int] | None
    options: dict[str, Any] | None
    prefix: str | None
    truncated: bool
    stopped_at: str | None
    library: str
    message_count: int

    def plant(self, name: str | None = None) -> PlantData:
        """The data of plant ``name``; with ``None``, the only plant of the recording."""
        if name is None:
            if len(self.plants) != 1:
                raise RecordingError(
                    f"{self.path}: holds plants {', '.join(sorted(self.plants))}; choose one (--plant)")
            return next(iter(self.plants.values()))
        try:
            return self.plants[name]
        except KeyError:
            raise RecordingError(
                f"{self.path}: no plant {name!r} (plants: {', '.join(sorted(self.plants)) or 'none'})") from None

    @property
    def foreign(self) -> bool:
        """Whether the file has no ``online-wiener`` metadata record."""
        return self.metadata is None

    def meta_json(self, key: str, default: Any = None) -> Any:
        """A JSON-encoded metadata value, decoded (``default`` when absent)."""
        if self.metadata is None or key not in self.metadata:
            return default
        try:
            return json.loads(self.metadata[key])
        except ValueError:
            raise RecordingError(f"{self.path}: metadata {key!r} is not valid JSON") from None


# The C scanner of the standard JSON decoder: decodes one value at an index, 3x
# faster than json.loads for small messages (no encoding detection).
_SCAN = json.JSONDecoder().scan_once
_INT = rb"-?(?:0|[1-9][0-9]*)"
#: A sample message exactly as :func:`sample_payload` writes it (sorted keys, no
#: spaces); groups ``seq``, ``t``, ``value`` (JSON numbers: ``int()``/``float()``
#: of them give what ``json.loads`` gives).  Readers use it as a fast path and
#: hand anything else to ``json``.
CANONICAL_SAMPLE = re.compile(rb'\{"seq":(0|[1-9][0-9]*),"t":(' + _INT + rb'),"value":(' + _INT
                              + rb'(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?)\}')
_TOPIC_RE = re.compile(r"^(?P<prefix>.+)/(?P<plant>[^/]+)/(?P<kind>u|y|estimate)$")
_MSG_HEAD = struct.Struct("<HIQQ")
_MSG_RECORD = struct.Struct("<BQHIQQ")  # opcode, record length, then _MSG_HEAD
_REC_HEAD = struct.Struct("<BQ")


def _schema_ok(kind: str, schema: Any, channel: Any, topic_name: str) -> None:
    """Raise RecordingError unless the channel carries our JSON sample/estimate schema."""
    expected_name = _SCHEMAS[kind][0]
    if channel.message_encoding != MESSAGE_ENCODING or schema is None or schema.encoding != SCHEMA_ENCODING:
        enc = "none" if schema is None else (schema.encoding or "none")
        raise RecordingError(
            f"channel {topic_name!r}: unknown schema {getattr(schema, 'name', '') or '(none)'!r} "
            f"(schema encoding {enc}, message encoding {channel.message_encoding or 'none'}); "
            f"expected {expected_name} (jsonschema/json)")
    if schema.name == expected_name:
        return
    try:
        doc = json.loads(bytes(schema.data))
        props = doc.get("properties", {})
        ok = isinstance(props, dict) and all(p in props for p in _REQUIRED_PROPS[kind])
    except (ValueError, AttributeError, UnicodeDecodeError):
        ok = False
    if not ok:
        raise RecordingError(
            f"channel {topic_name!r}: unknown schema {schema.name!r}: expected {expected_name} "
            f"or a JSON schema with properties {', '.join(_REQUIRED_PROPS[kind])}")


def _decompress(chunk: Any) -> bytes:
    comp = chunk.compression
    if comp == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if comp == "lz4":
        try:
            import lz4.frame  # type: ignore[import-not-found]
        except ImportError:
            raise RecordingError("the recording uses lz4 chunks: install the lz4 package") from None
        return lz4.frame.decompress(chunk.data)
    if comp == "":
        return bytes(chunk.data)
    raise RecordingError(f"unsupported chunk compression {comp!r}")


_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_OP_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message", 0x06: "chunk",
             0x07: "message index", 0x08: "chunk index", 0x09: "attachment", 0x0A: "attachment index",
             0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index", 0x0E: "summary offset",
             0x0F: "data end"}


class _Stop(Exception):
    """Reading stopped before the footer (truncated or corrupt file)."""


def _parse(cls: Any, body: bytes) -> Any:
    from mcap.data_stream import ReadDataStream

    return cls.read(ReadDataStream(BytesIO(body)))


def read_recording(
    path: str | os.PathLike[str],
    *,
    plant: str | None = None,
    start: float | None = None,
    end: float | None = None,
) -> Recording:
    """Read an MCAP recording of samples and estimates in file order.

    The file is read sequentially, record by record (never through the
    summary section, which a killed writer never wrote); the records are
    decoded with the parsers of the ``mcap`` package, chunk CRCs and the data
    section CRC are checked.  Reading stops at the footer, or at the first
    record that is incomplete (the file was cut) or unreadable (corrupt): what
    came before it is kept, and ``truncated``/``stopped_at`` say where it
    stopped.  A chunk is used whole or not at all.

    Parameters
    ----------
    path : str or path-like
        The MCAP file.
    plant : str, optional
        Keep only this plant (RecordingError if it is not in the file).
    start, end : float, optional
        Keep the samples and estimates with sample time ``t`` in ``[start,
        end)``, in seconds from the first sample time of the recording.

    Returns
    -------
    Recording

    Raises
    ------
    RecordingError
        Not an MCAP file, a u/y/estimate channel with an unknown schema, a
        plant with no u or no y channel, no plant at all, invalid metadata, a
        data-section CRC mismatch.

    Examples
    --------
    >>> import os, tempfile
    >>> path = os.path.join(tempfile.mkdtemp(), "bad.mcap")
    >>> _ = open(path, "w").write("u,y\\n1,2\\n")
    >>> read_recording(path)
    Traceback (most recent call last):
    ...
    online_wiener.errors.RecordingError: ...bad.mcap: not an MCAP file (bad magic)
    """
    from mcap.records import Channel, Chunk, DataEnd, Header, Metadata, Schema

    path = os.fspath(path)
    try:
        size = os.path.getsize(path)
        f = open(path, "rb")
    except OSError as exc:
        raise RecordingError(f"{path}: {exc.strerror or exc}") from None

    schemas: dict[int, Any] = {}
    chan_info: dict[int, tuple[str, str, str]] = {}  # id -> (prefix, plant, kind)
    seen_channels: set[int] = set()
    metadata: dict[str, str] | None = None
    library = ""
    footer = False
    stopped_at: str | None = None
    msgs: dict[tuple[str, str], list[tuple[bytes, int]]] = {}
    by_channel: dict[int, list[tuple[bytes, int]] | None] = {}
    message_count = 0
    in_summary = False

    def on_channel(ch: Any) -> None:
        seen_channels.add(ch.id)
        m = _TOPIC_RE.match(ch.topic)
        if not m:
            return
        if metadata is not None and "prefix" in metadata and m.group("prefix") != metadata["prefix"]:
            return
        kind = m.group("kind")
        _schema_ok(kind, schemas.get(ch.schema_id), ch, ch.topic)
        chan_info[ch.id] = (m.group("prefix"), m.group("plant"), kind)

    def target(cid: int) -> list[tuple[bytes, int]] | None:
        """The message list of channel ``cid`` (None: a channel of another prefix/topic)."""
        lst = by_channel.get(cid, False)
        if lst is False:
            info = chan_info.get(cid)
            if info is None:
                if cid not in seen_channels:
                    raise ValueError(f"message on unknown channel id {cid}")
                by_channel[cid] = None
                return None
            lst = by_channel[cid] = msgs.setdefault((info[1], info[2]), [])
        return lst

    def on_records(data: bytes, off: int, n: int) -> None:
        """The records of ``data[off:n]`` (a decompressed chunk, or one record); messages inline."""
        nonlocal message_count
        rec_head, msg_head = _REC_HEAD.unpack_from, _MSG_HEAD.unpack_from
        while off < n:
            if off + 9 > n:
                raise ValueError("chunk ends inside a record header")
            op, ln = rec_head(data, off)
            off += 9
            end = off + ln
            if end > n:
                raise ValueError("chunk ends inside a record")
            if op == _OP_MESSAGE:
                if ln < 22:
                    raise ValueError("message record shorter than its header")
                cid, _s, _lt, pt = msg_head(data, off)
                message_count += 1
                lst = target(cid)
                if lst is not None:
                    lst.append((data[off + 22 : end], pt))
            else:
                dispatch(op, data[off:end])
            off = end

    def dispatch(op: int, body: bytes) -> None:
        nonlocal metadata
        if op == _OP_SCHEMA:
            sc = _parse(Schema, body)
            schemas.setdefault(sc.id, sc)
        elif op == _OP_CHANNEL:
            ch = _parse(Channel, body)
            if ch.id not in seen_channels:
                on_channel(ch)
        elif op == _OP_METADATA:
            md = _parse(Metadata, body)
            if md.name == METADATA_NAME and metadata is None:
                metadata = dict(md.metadata)

    with f:
        magic = f.read(8)
        if magic != _MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (bad magic)")
        crc = zlib.crc32(magic)
        pos, op = 8, 0
        try:
            while True:
                head = f.read(9)
                if len(head) < 9:
                    raise _Stop(("the file ends after a complete record" if not head else
                                 "the file ends inside a record header") + " (the summary section is missing)")
                op, ln = _REC_HEAD.unpack(head)
                if pos + 9 + ln > size:
                    raise _Stop(f"the file ends inside a {_OP_NAMES.get(op, 'record')} of {ln} bytes"
                                " (the summary section is missing)")
                body = f.read(ln)
                if op == _OP_HEADER and pos == 8:
                    library = _parse(Header, body).library
                elif pos == 8:
                    raise RecordingError(f"{path}: not an MCAP file (no header record)")
                elif op == _OP_FOOTER:
                    footer = True
                    if f.read(8) != _MAGIC:
                        raise _Stop("the closing magic is missing")
                    break
                elif op == _OP_DATA_END:
                    want = _parse(DataEnd, body).data_section_crc
                    if want and want != crc:
                        raise RecordingError(f"{path}: data section CRC mismatch: the file is corrupt")
                    in_summary = True
                elif in_summary:
                    pass  # schemas/channels repeated, statistics, indexes: already known
                elif op == _OP_CHUNK:
                    chunk = _parse(Chunk, body)
                    data = _decompress(chunk)
                    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                        raise ValueError("chunk CRC mismatch")
                    on_records(data, 0, len(data))
                elif op == _OP_MESSAGE:  # a message outside chunks
                    on_records(head + body, 0, 9 + ln)
                else:
                    dispatch(op, body)
                if not in_summary:
                    crc = zlib.crc32(body, zlib.crc32(head, crc))
                pos += 9 + ln
        except _Stop as stop:
            if not library:
                raise RecordingError(f"{path}: not a complete MCAP file (it ends inside its header record)") from None
            stopped_at = f"byte {pos} of {size}: {stop}"
        except RecordingError:
            raise
        except Exception as exc:  # struct.error, zstd errors, CRC mismatch, bad UTF-8...
            if not library:
                raise RecordingError(f"{path}: not an MCAP file ({exc.__class__.__name__})") from None
            stopped_at = (f"byte {pos} of {size}: unreadable {_OP_NAMES.get(op, 'record')} "
                          f"({exc.__class__.__name__}: {str(exc)[:80]})")
    truncated = not footer or stopped_at is not None
    if not library:
        raise RecordingError(f"{path}: not an MCAP file (no header record)")

    orders, options, prefix = None, None, None
    if metadata is not None:
        prefix = metadata.get("prefix")
        try:
            if "orders" in metadata:
                o = json.loads(metadata["orders"])
                if not (isinstance(o, list) and len(o) == 3 and all(isinstance(v, int) and v >= 1 for v in o)):
                    raise ValueError
                orders = (o[0], o[1], o[2])
            if "options" in metadata:
                options = json.loads(metadata["options"])
                if not isinstance(options, dict):
                    raise ValueError
        except ValueError:
            raise RecordingError(f"{path}: invalid online-wiener metadata (orders/options)") from None

    plant_names = sorted({p for (p, _k) in msgs} | {info[1] for info in chan_info.values()})
    if plant is not None:
        if plant not in plant_names:
            raise RecordingError(f"{path}: no plant {plant!r} (plants: {', '.join(plant_names) or 'none'})")
        plant_names = [plant]
    if not plant_names:
        why = f" (the file is incomplete: it stops at {stopped_at})" if truncated else ""
        raise RecordingError(f"{path}: no <prefix>/<plant>/u and /y channels{why}")

    decoded: dict[str, tuple[dict[str, int], dict[int, tuple[int, float]], dict[int, tuple[int, float]]]] = {}
    for name in plant_names:
        kinds = {info[2] for info in chan_info.values() if info[1] == name}
        for k in ("u", "y"):
            if k not in kinds:
                raise RecordingError(
                    f"{path}: plant {name!r} has no {k} channel ({prefix or '<prefix>'}/{name}/{k})")
        counts = dict.fromkeys(("invalid", "nonfinite", "duplicates", "out_of_order", "unpaired", "gaps",
                                "invalid_estimates"), 0)
        decoded[name] = (counts, _decode_samples(msgs.get((name, "u"), []), counts),
                         _decode_samples(msgs.get((name, "y"), []), counts))
    lo = hi = None
    if start is not None or end is not None:
        # seconds from the first sample time t of the selected plants
        t0 = min((tv[0] for c, us, ys in decoded.values() for d in (us, ys) for tv in d.values()), default=0)
        lo = None if start is None else t0 + int(round(start * 1e9))
        hi = None if end is None else t0 + int(round(end * 1e9))
    plants = {name: _align(name, *decoded[name], msgs.get((name, "estimate"), []), lo, hi)
              for name in plant_names}
    return Recording(path=path, plants=plants, metadata=metadata, orders=orders, options=options,
                     prefix=prefix, truncated=truncated, stopped_at=stopped_at if truncated else None,
                     library=library, message_count=message_count)


def _decode_samples(lst: list[tuple[bytes, int]], counts: dict[str, int]) -> dict[int, tuple[int, float]]:
    out: dict[int, tuple[int, float]] = {}
    last = -1
    scan = _SCAN
    fast = CANONICAL_SAMPLE.fullmatch
    for payload, _pt in lst:
        g = fast(payload)
        if g is not None:  # the canonical form this package writes: same values as json.loads
            seq, t, v = int(g[1]), int(g[2]), float(g[3])
        else:
            try:
                text = payload.decode("utf-8")
                try:
                    m, end = scan(text, 0)
                    if end != len(text) and text[end:].strip():
                        raise ValueError("trailing data")
                except StopIteration:
                    m = json.loads(text)  # leading whitespace, or invalid (raises ValueError)
                seq = m["seq"]
                t = m["t"]
                v = m["value"]
            except (ValueError, TypeError, KeyError, IndexError, UnicodeDecodeError):
                counts["invalid"] += 1
                continue
            if (type(seq) is not int or type(t) is not int or seq < 0
                    or not (v is None or type(v) is float or type(v) is int)):
                counts["invalid"] += 1
                continue
        if v is None or not math.isfinite(v):
            counts["nonfinite"] += 1
            continue
        if seq in out:
            counts["duplicates"] += 1
            continue
        if seq < last:
            counts["out_of_order"] += 1
        else:
            last = seq
        out[seq] = (t, float(v))
    return out


def _align(name: str, counts: dict[str, int], us: dict[int, tuple[int, float]], ys: dict[int, tuple[int, float]],
           elist: list[tuple[bytes, int]], lo: int | None, hi: int | None) -> PlantData:
    if lo is not None or hi is not None:
        a = -(2 ** 63) if lo is None else lo
        b = 2 ** 63 if hi is None else hi
        us = {s: tv for s, tv in us.items() if a <= tv[0] < b}
        ys = {s: tv for s, tv in ys.items() if a <= tv[0] < b}
    common = us.keys() & ys.keys()
    counts["unpaired"] = len(us) + len(ys) - 2 * len(common)
    seq = np.fromiter(sorted(common), dtype=np.int64, count=len(common))
    sl = seq.tolist()
    t = np.fromiter((ys[s][0] for s in sl), dtype=np.int64, count=len(sl))
    u = np.fromiter((us[s][1] for s in sl), dtype=float, count=len(sl))
    y = np.fromiter((ys[s][1] for s in sl), dtype=float, count=len(sl))
    starts = (np.flatnonzero(np.diff(seq) != 1) + 1).tolist() if seq.size > 1 else []
    counts["gaps"] = len(starts)
    estimates: list[dict[str, Any]] = []
    for payload, _pt in elist:
        try:
            m = json.loads(payload)
            ok = isinstance(m, dict) and type(m.get("seq")) is int and type(m.get("t", 0)) is int
        except (ValueError, UnicodeDecodeError):
            ok = False
        if not ok:
            counts["invalid_estimates"] += 1
            continue
        tt = m.get("t")
        if tt is not None and ((lo is not None and tt < lo) or (hi is not None and tt >= hi)):
            continue
        estimates.append(m)
    return PlantData(plant=name, seq=seq, t=t, u=u, y=y, estimates=estimates, counts=counts,
                     segment_starts=starts)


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
        from .recursive import OnlineIdentifier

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
