"""Reading MCAP recordings in file order, in layers (as the ``mcap`` package's own stream reader).

1. :func:`iter_records` -- a generator of the records of a file in file order,
   the records inside chunks included: it checks the magic, the chunk CRCs and
   the data-section CRC, decompresses each chunk within a budget
   (:class:`Limits`) and checks its framing before yielding any of its records,
   so a chunk is used whole or not at all.  It stops at the footer; a file that
   ends early or holds an unreadable record raises :class:`Truncated` after the
   complete records (``where`` says at which byte and why).
2. :class:`RecordingReader` -- built on it: collects the schemas, the channels
   of the ``<prefix>/<plant>/u|y|estimate`` topics (plant names checked with
   :func:`online_wiener.contract.check_plant`), the ``online-wiener`` metadata
   and the message payloads per channel.
3. :meth:`RecordingReader.recording` -- validates each sample with the one
   sample validator of the contract (:func:`online_wiener.contract.parse_payload`)
   and aligns u and y with the one alignment policy
   (:class:`online_wiener.alignment.Aligner`, unbounded window): the
   :class:`PlantData` and :class:`Recording` that :func:`read_recording` returns.

Every budget is checked before the memory is taken: a chunk whose declared or
actual decompressed size exceeds ``Limits.max_chunk`` (or whose actual size
exceeds its declared size) stops the reading there; the number of channels is
bounded; error messages never list more than a few names.  Counters of the
policy (:attr:`PlantData.counts`): the alignment counters
(:data:`online_wiener.alignment.COUNTERS`), ``invalid`` (a u/y message the
validator rejects), ``nonfinite`` (its value is ``null``, NaN or infinite),
``invalid_estimates`` (an estimate that is not a JSON object with an integer
``seq``).
"""

from __future__ import annotations

import math
import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from typing import IO, Any, Iterator

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, DataEnd, Header, Metadata, Schema

from .alignment import COUNTERS, Aligner
from .contract import (
    CHANNEL_SCHEMAS,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    SCHEMA_REQUIRED,
    PayloadError,
    check_orders,
    encode,
    parse_control,
    parse_json,
    parse_payload,
    plant_problem,
    shorten,
    shorten_list,
)
from .errors import DataError, RecordingError

__all__ = ["Limits", "Truncated", "RecordStream", "iter_records", "RecordingReader", "PlantData", "Recording", "read_recording",
           "METADATA_NAME", "MAGIC"]

#: Name of the metadata record of the package (version, prefix, orders, options, ...).
METADATA_NAME = "online-wiener"
MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_METADATA, OP_DATA_END = 0x0C, 0x0F
_OP_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message", 0x06: "chunk",
             0x07: "message index", 0x08: "chunk index", 0x09: "attachment", 0x0A: "attachment index",
             0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index", 0x0E: "summary offset",
             0x0F: "data end"}
MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
REC_HEAD = struct.Struct("<BQ")  # opcode, record length
_TOPIC_RE = re.compile(r"^(?P<prefix>.+)/(?P<plant>[^/]+)/(?P<kind>u|y|estimate|control)$")


@dataclass(frozen=True)
class Limits:
    """Budgets of the reader.

    Attributes
    ----------
    max_chunk : int
        Largest decompressed chunk (bytes, default 256 MiB); the recorder
        writes 32-64 KiB chunks.
    max_channels : int
        Largest number of channels (default 65536).
    max_metadata : int
        Largest ``online-wiener`` metadata record (bytes, default 64 MiB: it
        may hold the resume state of many plants).
    """

    max_chunk: int = 256 << 20
    max_channels: int = 65536
    max_metadata: int = 64 << 20


class Truncated(Exception):
    """The file stops (or becomes unreadable) before its footer; ``where`` says why."""

    def __init__(self, where: str) -> None:
        super().__init__(where)
        self.where = where


def _parse(cls: Any, body: bytes | memoryview) -> Any:
    return cls.read(ReadDataStream(BytesIO(body)))


def _decompress(chunk: Any, limits: Limits) -> bytes:
    """The records of a chunk record (:func:`decompress_chunk`)."""
    return decompress_chunk(chunk.compression, chunk.data, int(chunk.uncompressed_size), limits)


def decompress_chunk(compression: str, data: bytes | memoryview, declared: int, limits: Limits = Limits()) -> bytes:
    """A chunk's records from its compressed bytes; never allocates more than ``min(declared, max_chunk)`` + 1 bytes.

    The one decompression of every MCAP reader of the project (this module's and
    :mod:`~online_wiener.mcap_scan`'s): a chunk that declares more than ``limits.max_chunk``,
    a zstd frame that claims more than the chunk declares, or data that decompress to another
    size than declared raise ``ValueError`` with the reason, before any large allocation.

    Examples
    --------
    >>> decompress_chunk("", b"abc", 3)
    b'abc'
    >>> decompress_chunk("zstd", zstandard.ZstdCompressor().compress(b"0" * 100), 10)
    Traceback (most recent call last):
    ...
    ValueError: zstd frame of 100 bytes in a chunk that declares 10
    """
    if declared > limits.max_chunk:
        raise ValueError(f"chunk declares {declared} bytes, more than the {limits.max_chunk}-byte budget")
    if compression == "zstd":
        size = zstandard.frame_content_size(data)
        if size > declared:
            raise ValueError(f"zstd frame of {size} bytes in a chunk that declares {declared}")
        with zstandard.ZstdDecompressor().stream_reader(BytesIO(data), read_across_frames=True) as r:
            out = r.read(declared + 1)
    elif compression == "lz4":
        out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=declared + 1)
    elif compression == "":
        out = bytes(data)
    else:
        raise ValueError(f"unsupported chunk compression {shorten(str(compression), 20)}")
    if len(out) != declared:
        raise ValueError(f"chunk decompresses to {'more' if len(out) > declared else len(out)} bytes, "
                         f"it declares {declared}")
    return out


def _chunk_spans(data: bytes) -> list[tuple[int, int, int]]:
    """``(opcode, start, end)`` of every record of a decompressed chunk (framing checked first)."""
    spans = []
    off, n, head = 0, len(data), REC_HEAD.unpack_from
    while off < n:
        if off + 9 > n:
            raise ValueError("chunk ends inside a record header")
        op, ln = head(data, off)
        off += 9
        end = off + ln
        if end > n:
            raise ValueError("chunk ends inside a record")
        if op == OP_MESSAGE and ln < 22:
            raise ValueError("message record shorter than its header")
        spans.append((op, off, end))
        off = end
    return spans


class RecordStream:
    """The records of an MCAP stream in file order, chunks expanded: iterate for ``(opcode, buffer, start, end)``.

    The record body is ``buffer[start:end]``; the records inside a chunk come
    from its decompressed buffer (the chunk record itself is not yielded), after
    the chunk's size budget, CRC and framing were checked.  The iteration stops
    after the footer (the summary section is skipped).  :attr:`pos` is the
    offset of the top-level record being read, :attr:`op` its opcode.

    Raises (while iterating)
    ------------------------
    RecordingError
        Not an MCAP file (bad magic), a data-section CRC mismatch.
    Truncated
        After the complete records, when the stream ends early.
    Exception
        Any error of an unreadable record (the caller says where: :attr:`pos`).
    """

    def __init__(self, f: IO[bytes], size: int, limits: Limits = Limits()) -> None:
        self._f = f
        self.size = size
        self.limits = limits
        self.pos = 0
        self.op = 0

    def __iter__(self) -> Iterator[tuple[int, Any, int, int]]:
        f, size, limits = self._f, self.size, self.limits
        if f.read(8) != MAGIC:
            raise RecordingError("not an MCAP file (bad magic)")
        crc = zlib.crc32(MAGIC)
        self.pos, in_summary = 8, False
        while True:
            head = f.read(9)
            if len(head) < 9:
                raise Truncated(("the file ends after a complete record" if not head else
                                 "the file ends inside a record header") + " (the summary section is missing)")
            op, ln = REC_HEAD.unpack(head)
            self.op = op
            if self.pos + 9 + ln > size:
                raise Truncated(f"the file ends inside a {_OP_NAMES.get(op, 'record')} of {ln} bytes"
                                " (the summary section is missing)")
            body = f.read(ln)
            if op == OP_FOOTER:
                if f.read(8) != MAGIC:
                    raise Truncated("the closing magic is missing")
                yield op, body, 0, ln
                return
            if op == OP_DATA_END:
                want = _parse(DataEnd, body).data_section_crc
                if want and want != crc:
                    raise RecordingError("data section CRC mismatch: the file is corrupt")
                in_summary = True
            elif in_summary:
                pass  # schemas and channels repeated, statistics, indexes: already known
            elif op == OP_CHUNK:
                chunk = _parse(Chunk, body)
                data = _decompress(chunk, limits)
                if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                    raise ValueError("chunk CRC mismatch")
                for sop, a, b in _chunk_spans(data):
                    yield sop, data, a, b
            else:
                yield op, body, 0, ln
            if not in_summary:
                crc = zlib.crc32(body, zlib.crc32(head, crc))
            self.pos += 9 + ln


def iter_records(f: IO[bytes], size: int, limits: Limits = Limits()) -> Iterator[tuple[int, Any, int, int]]:
    """The records of an MCAP stream in file order (see :class:`RecordStream`).

    Examples
    --------
    >>> import os, tempfile
    >>> from online_wiener.mcap_io import Recorder
    >>> path = os.path.join(tempfile.mkdtemp(), "r.mcap")
    >>> with Recorder(path, metadata={}) as rec:
    ...     rec.write_sample("p", "u", 0, 0, 0.5)
    >>> with open(path, "rb") as f:
    ...     ops = [op for op, *_ in iter_records(f, os.path.getsize(path))]
    >>> ops[0] == OP_HEADER, ops.count(OP_MESSAGE), ops[-1] == OP_FOOTER
    (True, 1, True)
    """
    return iter(RecordStream(f, size, limits))


# ---------------------------------------------------------------- results
@dataclass
class PlantData:
    """The aligned samples and the recorded estimates of one plant.

    ``seq``, ``t``, ``u`` and ``y`` are ordered by ``seq`` and hold only the
    pairs that passed the policy of the module docstring; ``counts`` holds the
    counters of that policy; ``estimates`` the recorded estimate messages
    (decoded dicts) in file order; ``segment_starts`` the index of the first
    sample after each gap (a replay restarts its lag buffers there).
    """

    plant: str
    seq: np.ndarray
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    estimates: list[dict[str, Any]]
    counts: dict[str, int]
    segment_starts: list[int] = field(default_factory=list)
    #: the operator's controls accepted by the service (``<prefix>/<plant>/control``), in file order
    controls: list[dict[str, Any]] = field(default_factory=list)

    @property
    def n(self) -> int:
        """Number of aligned samples."""
        return int(self.seq.size)

    def problems(self) -> list[str]:
        """One line per non-zero counter of the alignment policy."""
        return [f"plant {self.plant!r}: {v} {k.replace('_', ' ')}" for k, v in self.counts.items() if v]


@dataclass
class Recording:
    """What :func:`read_recording` found in a file.

    ``invalid_channels`` counts the u/y/estimate channels ignored because their
    topic does not name one plant (a wildcard or reserved character).
    """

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
    invalid_channels: int = 0

    def plant(self, name: str | None = None) -> PlantData:
        """The data of plant ``name``; with ``None``, the only plant of the recording."""
        if name is None:
            if len(self.plants) != 1:
                raise RecordingError(f"{self.path}: holds plants {shorten_list(sorted(self.plants))}; "
                                     "choose one (--plant)")
            return next(iter(self.plants.values()))
        try:
            return self.plants[name]
        except KeyError:
            raise RecordingError(f"{self.path}: no plant {shorten(str(name))} "
                                 f"(plants: {shorten_list(sorted(self.plants))})") from None

    @property
    def foreign(self) -> bool:
        """Whether the file has no ``online-wiener`` metadata record."""
        return self.metadata is None

    def meta_json(self, key: str, default: Any = None) -> Any:
        """A JSON-encoded metadata value, decoded (``default`` when absent)."""
        if self.metadata is None or key not in self.metadata:
            return default
        try:
            return parse_json(self.metadata[key])
        except DataError:
            raise RecordingError(f"{self.path}: metadata {shorten(key)} is not valid JSON") from None


# ----------------------------------------------------------------- reader
def _schema_ok(kind: str, schema: Any, channel: Any) -> None:
    """Raise RecordingError unless the channel carries our JSON sample/estimate schema."""
    expected_name = CHANNEL_SCHEMAS[kind][0]
    name = shorten(str(getattr(schema, "name", "") or "(none)"))
    where = f"channel {shorten(channel.topic, 80)}"
    if channel.message_encoding != MESSAGE_ENCODING or schema is None or schema.encoding != SCHEMA_ENCODING:
        enc = "none" if schema is None else (schema.encoding or "none")
        raise RecordingError(
            f"{where}: unknown schema {name} (schema encoding {shorten(enc, 20)}, message encoding "
            f"{shorten(channel.message_encoding or 'none', 20)}); expected {expected_name} (jsonschema/json)")
    if schema.name == expected_name:
        return
    try:
        doc = parse_json(bytes(schema.data))
        props = doc.get("properties", {})
        ok = isinstance(props, dict) and all(p in props for p in SCHEMA_REQUIRED[kind])
    except (DataError, AttributeError):
        ok = False
    if not ok:
        raise RecordingError(f"{where}: unknown schema {name}: expected {expected_name} "
                             f"or a JSON schema with properties {', '.join(SCHEMA_REQUIRED[kind])}")


class RecordingReader:
    """The samples, estimates and metadata of an MCAP recording, read in file order.

    Parameters
    ----------
    path : str or path-like
        The MCAP file.
    limits : Limits
        Budgets (decompressed chunk size, channels, metadata).

    Construction reads the file (:func:`iter_records`); :meth:`recording`
    validates and aligns the samples of the selected plants.
    """

    def __init__(self, path: str | os.PathLike[str], limits: Limits = Limits()) -> None:
        self.path = os.fspath(path)
        self.limits = limits
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, tuple[str, str, str]] = {}  # id -> (prefix, plant, kind)
        self._seen: set[int] = set()
        self._lists: dict[int, list[bytes] | None] = {}
        self.messages: dict[tuple[str, str], list[bytes]] = {}
        self.metadata: dict[str, str] | None = None
        self.library = ""
        self.footer = False
        self.stopped_at: str | None = None
        self.message_count = 0
        self.invalid_channels = 0
        try:
            size = os.path.getsize(self.path)
            f = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: {exc.strerror or exc}") from None
        with f:
            self._read(f, size)

    def _read(self, f: IO[bytes], size: int) -> None:
        stream = RecordStream(f, size, self.limits)
        try:
            self._consume(stream)
        except RecordingError as exc:
            raise RecordingError(f"{self.path}: {exc}") from None
        except Truncated as stop:
            if not self.library:
                raise RecordingError(f"{self.path}: not a complete MCAP file (it ends inside its header record)") \
                    from None
            self.stopped_at = f"byte {stream.pos} of {size}: {stop.where}"
        except Exception as exc:  # struct.error, zstd/lz4 errors, CRC mismatch, bad UTF-8, MemoryError...
            if not self.library:
                raise RecordingError(f"{self.path}: not an MCAP file ({exc.__class__.__name__})") from None
            self.stopped_at = (f"byte {stream.pos} of {size}: unreadable {_OP_NAMES.get(stream.op, 'record')} "
                               f"({exc.__class__.__name__}: {str(exc)[:80]})")
        if not self.library:
            raise RecordingError(f"{self.path}: not an MCAP file (no header record)")

    def _consume(self, records: Iterator[tuple[int, Any, int, int]]) -> None:
        msg_head = MSG_HEAD.unpack_from
        lists = self._lists
        first = True
        for op, buf, a, b in records:
            if first and op != OP_HEADER:
                raise RecordingError("not an MCAP file (no header record)")
            first = False
            if op == OP_MESSAGE:
                cid, _s, _lt, _pt = msg_head(buf, a)
                self.message_count += 1
                lst = lists.get(cid, False)
                if lst is False:
                    lst = self._target(cid)
                if lst is not None:
                    lst.append(buf[a + 22 : b])
            elif op == OP_HEADER:
                self.library = _parse(Header, buf[a:b]).library or "(unnamed)"
            elif op == OP_SCHEMA:
                sc = _parse(Schema, buf[a:b])
                self.schemas.setdefault(sc.id, sc)
            elif op == OP_CHANNEL:
                self._channel(_parse(Channel, buf[a:b]))
            elif op == OP_METADATA:
                if b - a > self.limits.max_metadata:
                    raise Truncated(f"metadata record of {b - a} bytes exceeds {self.limits.max_metadata}")
                md = _parse(Metadata, buf[a:b])
                if md.name == METADATA_NAME and self.metadata is None:
                    self.metadata = dict(md.metadata)
            elif op == OP_FOOTER:
                self.footer = True

    def _channel(self, ch: Any) -> None:
        if ch.id in self._seen:
            return
        if len(self._seen) >= self.limits.max_channels:
            raise Truncated(f"more than {self.limits.max_channels} channels")
        self._seen.add(ch.id)
        m = _TOPIC_RE.match(ch.topic)
        if not m:
            return
        md = self.metadata
        if md is not None and "prefix" in md and m.group("prefix") != md["prefix"]:
            return
        if plant_problem(m.group("plant")) is not None:
            self.invalid_channels += 1
            return
        kind = m.group("kind")
        _schema_ok(kind, self.schemas.get(ch.schema_id), ch)
        self.channels[ch.id] = (m.group("prefix"), m.group("plant"), kind)

    def _target(self, cid: int) -> list[bytes] | None:
        """The payload list of channel ``cid`` (None: a channel of another prefix/topic)."""
        info = self.channels.get(cid)
        if info is None:
            if cid not in self._seen:
                raise ValueError(f"message on unknown channel id {cid}")
            self._lists[cid] = None
            return None
        lst = self._lists[cid] = self.messages.setdefault((info[1], info[2]), [])
        return lst

    # ------------------------------------------------------------- results
    @property
    def truncated(self) -> bool:
        """Whether the reading stopped before the footer."""
        return not self.footer or self.stopped_at is not None

    def plant_kinds(self) -> dict[str, set[str]]:
        """The channel kinds of each plant."""
        out: dict[str, set[str]] = {}
        for _prefix, plant, kind in self.channels.values():
            out.setdefault(plant, set()).add(kind)
        return out

    def configuration(self) -> tuple[tuple[int, int, int] | None, dict[str, Any] | None, str | None]:
        """``(orders, options, prefix)`` of the metadata (``None`` when absent)."""
        md = self.metadata
        if md is None:
            return None, None, None
        orders = options = None
        try:
            if "orders" in md:
                orders = check_orders(parse_json(md["orders"]))
            if "options" in md:
                options = parse_json(md["options"])
                if not isinstance(options, dict):
                    raise DataError("the options are not an object")
        except DataError as exc:
            raise RecordingError(f"{self.path}: invalid online-wiener metadata (orders/options): {exc}") from None
        return orders, options, md.get("prefix")

    def recording(self, plant: str | None = None, start: float | None = None,
                  end: float | None = None) -> Recording:
        """The :class:`Recording` of the selected plants (all, or ``plant``) and time range."""
        for name, v in (("start", start), ("end", end)):
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise DataError(f"--{name} must be a finite number of seconds, got {v!r}")
        orders, options, prefix = self.configuration()
        kinds = self.plant_kinds()
        names = sorted(kinds)
        if plant is not None:
            if plant not in kinds:
                raise RecordingError(f"{self.path}: no plant {shorten(str(plant))} (plants: {shorten_list(names)})")
            names = [plant]
        if not names:
            why = f" (the file is incomplete: it stops at {self.stopped_at})" if self.truncated else ""
            raise RecordingError(f"{self.path}: no <prefix>/<plant>/u and /y channels{why}")
        for name in names:
            for k in ("u", "y"):
                if k not in kinds[name]:
                    raise RecordingError(f"{self.path}: plant {shorten(name)} has no {k} channel "
                                         f"({prefix or '<prefix>'}/{name}/{k})")
        decoded = {name: self._samples(name) for name in names}
        lo = hi = None
        if start is not None or end is not None:
            # seconds from the first sample time t of the selected plants
            t0 = min((s[1] for _c, us, ys in decoded.values() for lst in (us, ys) for s in lst), default=0)
            lo = None if start is None else t0 + int(round(start * 1e9))
            hi = None if end is None else t0 + int(round(end * 1e9))
        plants = {name: self._plant(name, *decoded[name], lo, hi) for name in names}
        truncated = self.truncated
        return Recording(path=self.path, plants=plants, metadata=self.metadata, orders=orders, options=options,
                         prefix=prefix, truncated=truncated, stopped_at=self.stopped_at if truncated else None,
                         library=self.library, message_count=self.message_count,
                         invalid_channels=self.invalid_channels)

    def _samples(self, name: str) -> tuple[dict[str, int], list[tuple[int, int, float]], list[tuple[int, int, float]]]:
        counts = {"invalid": 0, "nonfinite": 0}
        out = []
        for kind in ("u", "y"):
            lst = []
            for payload in self.messages.get((name, kind), []):
                try:
                    m = parse_payload(payload, batch=False, null="non-finite", max_bytes=1 << 62)
                except PayloadError as exc:
                    counts["nonfinite" if exc.reason == "non-finite" else "invalid"] += 1
                    continue
                lst.append((m.seq, m.t, m.values[0]))
            out.append(lst)
        return counts, out[0], out[1]

    def _plant(self, name: str, counts: dict[str, int], us: list[tuple[int, int, float]],
               ys: list[tuple[int, int, float]], lo: int | None, hi: int | None) -> PlantData:
        al = Aligner(window=None, max_wait=math.inf)
        a = -(1 << 63) if lo is None else lo
        b = 1 << 63 if hi is None else hi
        for kind, lst in (("u", us), ("y", ys)):
            push = al.push
            for s, t, v in lst:
                if a <= t < b:
                    push(kind, s, t, v, 0.0)
        events = al.finish()
        pairs = [e for e in events if type(e) is tuple]
        n = len(pairs)
        starts: list[int] = []
        k = 0
        for e in events:
            if type(e) is tuple:
                k += 1
            elif k > 0:
                starts.append(k)
        seq = np.fromiter((p[0] for p in pairs), dtype=np.int64, count=n)
        t = np.fromiter((p[3] for p in pairs), dtype=np.int64, count=n)
        u = np.fromiter((p[2] for p in pairs), dtype=float, count=n)
        y = np.fromiter((p[4] for p in pairs), dtype=float, count=n)
        counts.update({c: getattr(al, c) for c in COUNTERS})
        counts["invalid_estimates"] = 0
        estimates: list[dict[str, Any]] = []
        for payload in self.messages.get((name, "estimate"), []):
            try:
                m = parse_json(payload)
                ok = isinstance(m, dict) and type(m.get("seq")) is int and type(m.get("t", 0)) is int
            except DataError:
                ok = False
            if not ok:
                counts["invalid_estimates"] += 1
                continue
            tt = m.get("t")
            if tt is not None and ((lo is not None and tt < lo) or (hi is not None and tt >= hi)):
                continue
            estimates.append(m)
        controls: list[dict[str, Any]] = []
        for payload in self.messages.get((name, "control"), []):
            try:
                m = parse_json(payload)
                cmd = parse_control(encode({k: v for k, v in m.items() if k not in ("seq", "t")}))
                if type(m.get("seq")) is not int or m["seq"] < 0:
                    raise DataError("bad seq")
            except (DataError, AttributeError):
                raise RecordingError(f"plant {shorten(name)}: a control message that is not one") from None
            controls.append({"seq": m["seq"], **cmd})
        return PlantData(plant=name, seq=seq, t=t, u=u, y=y, estimates=estimates, counts=counts,
                         segment_starts=starts, controls=controls)


def read_recording(
    path: str | os.PathLike[str],
    *,
    plant: str | None = None,
    start: float | None = None,
    end: float | None = None,
    limits: Limits = Limits(),
) -> Recording:
    """Read an MCAP recording of samples and estimates in file order.

    The file is read sequentially, record by record (never through the
    summary section, which a killed writer never wrote); the records are
    decoded with the parsers of the ``mcap`` package, chunk CRCs and the data
    section CRC are checked.  Reading stops at the footer, or at the first
    record that is incomplete (the file was cut) or unreadable (corrupt, or
    over a budget of ``limits``): what came before it is kept, and
    ``truncated``/``stopped_at`` say where it stopped.  A chunk is used whole
    or not at all.

    Parameters
    ----------
    path : str or path-like
        The MCAP file.
    plant : str, optional
        Keep only this plant (RecordingError if it is not in the file).
    start, end : float, optional
        Keep the samples and estimates with sample time ``t`` in ``[start,
        end)``, in seconds from the first sample time of the recording.
    limits : Limits
        Budgets of the reader.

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
    return RecordingReader(path, limits).recording(plant, start, end)
