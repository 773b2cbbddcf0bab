"""Sequential scan of any MCAP file: schemas, channels and the messages of selected channels.

:class:`McapScan` reads an MCAP file record by record in file order (never
through the summary section, which a killed writer never wrote), decompresses
the chunks (zstd, lz4 when installed, none) and checks their CRCs, and yields
the raw messages of the channels a ``select`` function accepts, decided once per
channel when its record is seen.  Messages of other channels cost a 22-byte
header parse and nothing else; they are still counted per channel
(``counts``).  A file cut short or corrupt stops the scan at the first
incomplete or unreadable record, with ``stopped_at`` saying where.
"""

from __future__ import annotations

import os
import struct
import zlib
from dataclasses import dataclass, field
from io import BytesIO
from typing import Any, Callable, Iterator

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Schema

from .errors import RecordingError
from .mcap_reader import decompress_chunk

__all__ = ["McapScan", "RawMessage"]

_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQII")

RawMessage = tuple[Any, int, int, bytes]  # channel, log_time, publish_time, data
InPlace = tuple[Any, int, int, bytes, int, int]  # channel, log_time, publish_time, buffer, start, end


@dataclass
class McapScan:
    """One pass over an MCAP file (see the module docstring).

    Parameters
    ----------
    path : str or path-like
    select : callable, optional
        ``select(channel) -> bool`` for each channel (``mcap.records.Channel``);
        default: every channel.
    """

    path: str
    select: Callable[[Any], bool] | None = None
    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    stopped_at: str | None = None
    library: str = ""

    def __post_init__(self) -> None:
        self.path = os.fspath(self.path)
        self._wanted: dict[int, Any] = {}

    def _on_record(self, op: int, body: bytes) -> None:
        if op == _OP_SCHEMA:
            s = Schema.read(ReadDataStream(BytesIO(body)))
            self.schemas[s.id] = s
        elif op == _OP_CHANNEL:
            ch = Channel.read(ReadDataStream(BytesIO(body)))
            if ch.id not in self.channels:
                self.channels[ch.id] = ch
                self.counts[ch.id] = 0
                if self.select is None or self.select(ch):
                    self._wanted[ch.id] = ch

    def _records(self, data: bytes, off: int, end: int) -> Iterator[InPlace]:
        """Messages (of wanted channels) among the records in ``data[off:end]``."""
        rec, msg = _REC.unpack_from, _MSG.unpack_from
        wanted, counts = self._wanted, self.counts
        while off + 9 <= end:
            op, n = rec(data, off)
            body = off + 9
            off = body + n
            if off > end:
                raise RecordingError("a record runs past the end of its chunk")
            if op == _OP_MESSAGE:
                cid, _seq, log_time, pub_time = msg(data, body)
                if cid in counts:
                    counts[cid] += 1
                ch = wanted.get(cid)
                if ch is not None:
                    yield ch, log_time, pub_time, data, body + 22, off
            elif op in (_OP_SCHEMA, _OP_CHANNEL):
                self._on_record(op, bytes(data[body:off]))

    def messages(self) -> Iterator[RawMessage]:
        """The messages of the selected channels in file order: ``(channel, log_time, publish_time, data)``."""
        for ch, log_time, pub_time, buf, start, end in self.in_place():
            yield ch, log_time, pub_time, buf[start:end]

    def in_place(self) -> Iterator[InPlace]:
        """As :meth:`messages`, each message as ``buffer[start:end]`` without the copy."""
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: {exc.strerror or exc}") from None
        with f:
            if f.read(8) != _MAGIC:
                raise RecordingError(f"{self.path}: not an MCAP file (bad magic)")
            pos = 8
            while True:
                head = f.read(9)
                if len(head) < 9:
                    self.stopped_at = f"byte {pos}: end of file before the footer"
                    return
                op, n = _REC.unpack(head)
                if op in (_OP_CHUNK, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE) or op == 0x01:
                    body = f.read(n)
                    if len(body) < n:
                        self.stopped_at = f"byte {pos}: record cut short"
                        return
                    if op == 0x01:
                        hs = struct.unpack_from("<I", body, 0)[0]
                        lib_len = struct.unpack_from("<I", body, 4 + hs)[0] if 8 + hs <= len(body) else 0
                        self.library = body[8 + hs : 8 + hs + lib_len].decode("utf-8", "replace")
                    elif op == _OP_CHUNK:
                        try:
                            data = _chunk_records(body)
                        except RecordingError as exc:
                            self.stopped_at = f"byte {pos}: {exc}"
                            return
                        yield from self._records(data, 0, len(data))
                    elif op == _OP_MESSAGE:
                        yield from self._records(head + body, 0, 9 + n)
                    else:
                        self._on_record(op, body)
                elif op == _OP_FOOTER:
                    return
                else:
                    f.seek(n, os.SEEK_CUR)
                pos += 9 + n


def _chunk_records(body: bytes) -> bytes:
    """The decompressed records of a chunk record's body (CRC checked when the writer gave one)."""
    _start, _end, size, crc, clen = _CHUNK.unpack_from(body, 0)
    comp = body[32 : 32 + clen].decode()
    off = 32 + clen
    (rlen,) = struct.unpack_from("<Q", body, off)
    raw = body[off + 8 : off + 8 + rlen]
    try:
        data = decompress_chunk(comp, raw, size)  # the reader's budgets: no chunk bomb
    except ValueError as exc:
        raise RecordingError(str(exc)) from None
    except (zstandard.ZstdError, RuntimeError) as exc:  # corrupt zstd / lz4 data
        raise RecordingError(f"corrupt {comp} chunk ({exc})") from None
    if crc and zlib.crc32(data) != crc:
        raise RecordingError("chunk CRC mismatch")
    return data
