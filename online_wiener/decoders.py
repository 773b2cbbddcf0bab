"""Decoding MCAP messages by their schema and message encoding, without a ROS install.

:func:`decoder_for` returns a function ``bytes -> message`` for one channel:

==================  ==================  ==============================================
schema encoding     message encoding    decoder
==================  ==================  ==============================================
``jsonschema``/none ``json``            :func:`json.loads` (dicts and lists)
``ros2msg``         ``cdr``             ``rosbags`` (types built from the schema text)
``ros1msg``         ``ros1``            ``rosbags`` (ROS 1 serialisation)
``protobuf``        ``protobuf``        ``mcap-protobuf-support``
==================  ==================  ==============================================

``rosbags`` decodes the ROS 2 messages of the benchmark about twice as fast as
``mcap-ros2-support`` (``PointStamped`` and ``Float64``: 470,000 against
230,000 messages/s on the development machine), so it is the general CDR
decoder.  Anything else (``ros2idl``, ``flatbuffer``, ``cbor``...) is a
:class:`~online_wiener.errors.DataError`, raised only for a channel that was
selected: an unselected channel is never decoded.

:func:`cdr_fast_reader` is the fast path of the common fixed-layout ROS 2
messages: for a few numeric fields of a ``ros2msg`` type it generates a
function that reads exactly those fields with :func:`struct.unpack_from` from
the little-endian CDR bytes (skipping strings and short sequences on the way),
without building the message.  It returns ``None`` for layouts it does not
handle (then the general decoder is used), and its function raises
:class:`FastPathMiss` for a message it cannot read (big-endian, too short, an
index beyond a sequence), which the caller hands to the general decoder.  The
tests check it against ``rosbags`` field by field.
"""

from __future__ import annotations

import json
import struct
from typing import Any, Callable, Sequence

from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import TypesysError

from .errors import DataError

__all__ = ["DecoderSet", "decoder_for", "cdr_fast_reader", "FastPathMiss", "ros_types", "ros_name"]

Decoder = Callable[[bytes], Any]

_SEPARATOR = "=" * 80


class FastPathMiss(Exception):
    """The fast CDR reader cannot read this message; decode it with the general decoder."""


def _split_definitions(name: str, text: str) -> list[tuple[str, str]]:
    """``[(type name, definition)]`` of a concatenated ROS message definition (main type first)."""
    out = []
    parts = [p for p in text.replace("\r\n", "\n").split(_SEPARATOR)]
    out.append((name, parts[0]))
    for part in parts[1:]:
        part = part.lstrip("\n")
        first, _, body = part.partition("\n")
        if not first.startswith("MSG:"):
            continue
        dep = first[4:].strip()
        out.append((dep, body))
    return out


def ros_name(name: str) -> str:
    """``pkg/Name`` -> ``pkg/msg/Name`` (the form rosbags keys its types by)."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def ros_types(store: Any, schema_name: str, text: str) -> str:
    """Register the types of a ``ros2msg``/``ros1msg`` schema in a rosbags typestore; the main type's name."""
    main = ros_name(schema_name)
    for name, body in reversed(_split_definitions(main, text)):
        name = ros_name(name)
        if name in store.fielddefs:
            continue
        try:
            store.register(get_types_from_msg(body, name))
        except TypesysError as exc:
            raise DataError(f"schema {schema_name!r}: cannot parse the message definition of {name} "
                            f"({_one_line(exc)})") from None
    if main not in store.fielddefs:
        raise DataError(f"schema {schema_name!r}: the message definition does not define {main}")
    todo, seen = [main], set()
    while todo:  # every referenced type must be defined (rosbags would fail on the first message)
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in store.fielddefs:
            raise DataError(f"schema {schema_name!r}: the message definition uses {name} without defining it")
        for _, (node, desc) in store.fielddefs[name][1]:
            if node == _NAME:
                todo.append(desc)
            elif node in (_ARRAY, _SEQUENCE) and desc[0][0] == _NAME:
                todo.append(desc[0][1])
    return main


def _one_line(exc: BaseException, limit: int = 200) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _Ros:
    """One rosbags typestore per file (schemas of one file never conflict)."""

    def __init__(self) -> None:
        self.store = get_typestore(Stores.EMPTY)

    def decoder(self, schema: Any, ros1: bool) -> Decoder:
        name = ros_types(self.store, schema.name, bytes(schema.data).decode("utf-8", "replace"))
        fn = self.store.deserialize_ros1 if ros1 else self.store.deserialize_cdr
        return lambda data: fn(data, name)


class DecoderSet:
    """Decoders of the channels of one file, built on demand (a typestore shared by its ROS channels)."""

    def __init__(self) -> None:
        self._ros: _Ros | None = None
        self._protobuf: Any = None

    def ros(self) -> _Ros:
        if self._ros is None:
            self._ros = _Ros()
        return self._ros

    def decoder_for(self, schema: Any | None, message_encoding: str, topic: str = "") -> Decoder:
        """The decoder of a channel with ``schema`` (an ``mcap.records.Schema`` or None) and ``message_encoding``.

        Raises
        ------
        DataError
            The encoding is not supported, or the schema cannot be parsed.
        """
        enc = (message_encoding or "").lower()
        senc = "" if schema is None else (schema.encoding or "").lower()
        where = f"topic {topic!r}: " if topic else ""
        if enc == "json" and senc in ("", "jsonschema"):
            return json.loads
        try:
            if enc == "cdr" and senc == "ros2msg":
                return self.ros().decoder(schema, ros1=False)
            if enc == "ros1" and senc == "ros1msg":
                return self.ros().decoder(schema, ros1=True)
            if enc == "protobuf" and senc == "protobuf":
                if self._protobuf is None:
                    self._protobuf = ProtobufDecoderFactory()
                fn = self._protobuf.decoder_for(message_encoding, schema)
                if fn is None:
                    raise DataError(f"{where}protobuf schema {schema.name!r} cannot be decoded")
                return fn
        except DataError as exc:
            raise DataError(f"{where}{exc}") from None
        except Exception as exc:  # a third-party parser failing on a malformed schema
            raise DataError(f"{where}schema {getattr(schema, 'name', '')!r} ({senc}) cannot be parsed: "
                            f"{type(exc).__name__}: {_one_line(exc)}") from None
        raise DataError(f"{where}unsupported encoding (schema encoding {senc or 'none'}, message encoding "
                        f"{enc or 'none'}); supported: json, ros2msg/cdr, ros1msg/ros1, protobuf")


def decoder_for(schema: Any | None, message_encoding: str, topic: str = "") -> Decoder:
    """The decoder of one channel (see :class:`DecoderSet` to share the ROS types of a file)."""
    return DecoderSet().decoder_for(schema, message_encoding, topic)


# ---------------------------------------------------------------- fast path
_PRIM = {"bool": ("?", 1), "byte": ("B", 1), "char": ("B", 1), "int8": ("b", 1), "uint8": ("B", 1),
         "int16": ("h", 2), "uint16": ("H", 2), "int32": ("i", 4), "uint32": ("I", 4),
         "int64": ("q", 8), "uint64": ("Q", 8), "float32": ("f", 4), "float64": ("d", 8)}
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4


class _Unsupported(Exception):
    pass


class _Gen:
    """Generates straight-line code reading some leaves of a CDR message (origin after the 4-byte header)."""

    def __init__(self, store: Any) -> None:
        self.store = store
        self.lines: list[str] = []
        self.const: int | None = 4  # the position when known at generation time, else in variable p
        self.outs: dict[tuple, str] = {}
        self.n = 0

    def align(self, a: int) -> None:
        if a <= 1:
            return
        if self.const is not None:
            self.const += (4 - self.const) % a
        else:
            self.lines.append(f"p += (o + 4 - p) % {a}")

    def pos(self) -> str:
        """The position (absolute: the message starts at ``o`` in ``b``)."""
        return f"o + {self.const}" if self.const is not None else "p"

    def read(self, fmt: str, size: int, at: str) -> str:
        """A variable holding the number of format ``fmt`` at ``at``; the extent read so far in ``x``."""
        v = self.var()
        self.lines.append(f"{v} = _S['{fmt}'](b, {at})[0]")
        self.lines.append(f"x = {at} + {size}")
        return v

    def dynamic(self) -> None:
        """From here on the position is in the variable ``p``."""
        if self.const is not None:
            self.lines.append(f"p = o + {self.const}")
            self.const = None

    def advance(self, expr: str | int) -> None:
        if self.const is not None and isinstance(expr, int):
            self.const += expr
            return
        self.dynamic()
        self.lines.append(f"p += {expr}")

    def var(self) -> str:
        self.n += 1
        return f"v{self.n}"

    def strings(self, length: int | None) -> None:
        """Skip a sequence (``length`` None) or an array of strings."""
        if length is None:
            self.align(4)
            cnt = self.var()
            self.lines.append(f"{cnt} = _u32(b, {self.pos()})[0]")
            self.advance(4)
        else:
            cnt = str(length)
        self.dynamic()
        self.lines.append(f"for _ in range({cnt}):")
        self.lines.append("    p += (o + 4 - p) % 4")
        self.lines.append("    p += 4 + _u32(b, p)[0]")

    def struct(self, typename: str, need: dict, prefix: tuple, finish: bool) -> None:
        fields = self.store.fielddefs[typename][1]
        names = [f[0] for f in fields]
        if not finish:
            wanted = [i for i, nm in enumerate(names) if nm in need]
            last = max(wanted) if wanted else -1
            fields = fields[: last + 1]
        for k, (fname, (node, desc)) in enumerate(fields):
            sub = need.get(fname)
            more = finish or k < len(fields) - 1
            self.field(node, desc, sub, prefix + (fname,), more)
        unknown = [f for f in need if f not in names]
        if unknown:
            raise _Unsupported(f"no field {unknown[0]}")

    def field(self, node: int, desc: Any, need: Any, path: tuple, more: bool) -> None:
        if node == _BASE:
            tname = desc[0]
            if tname in ("string", "wstring"):
                if need is not None:
                    raise _Unsupported("a string leaf")
                self.align(4)
                n = self.var()
                self.lines.append(f"{n} = _u32(b, {self.pos()})[0]")
                self.advance(f"4 + {n}")
                return
            fmt, size = _PRIM[tname]
            self.align(size)
            if need is not None:
                if need is not True:
                    raise _Unsupported("a field inside a number")
                self.outs[path] = self.read(fmt, size, self.pos())
            self.advance(size)
        elif node == _NAME:
            if need is True:
                raise _Unsupported("a structure leaf")
            self.struct(desc, need or {}, path, more)
        elif node in (_ARRAY, _SEQUENCE):
            (enode, edesc), length = desc
            if enode == _BASE and edesc[0] in ("string", "wstring") and need is None:
                self.strings(None if node == _SEQUENCE else length)
                return
            if enode != _BASE or edesc[0] not in _PRIM:
                raise _Unsupported("an array of structures")
            fmt, size = _PRIM[edesc[0]]
            idx = {} if need is None else need
            if idx is True or any(not isinstance(i, int) for i in idx):
                raise _Unsupported("an array leaf without index")
            if node == _ARRAY:
                self.align(size)
                for i in idx:
                    j = i + length if i < 0 else i
                    if not 0 <= j < length:
                        raise _Unsupported("index out of range")
                    self.outs[path + (i,)] = self.read(fmt, size, f"{self.pos()} + {j * size}")
                self.advance(length * size)
            else:
                self.align(4)
                cnt = self.var()
                self.lines.append(f"{cnt} = _u32(b, {self.pos()})[0]")
                self.advance(4)
                self.dynamic()
                if size > 1:  # CDR aligns the elements only when there are some
                    self.lines.append(f"if {cnt}: p += (o + 4 - p) % {size}")
                for i in idx:
                    j = self.var()
                    self.lines.append(f"{j} = {i} + {cnt} if {i} < 0 else {i}")
                    self.lines.append(f"if not 0 <= {j} < {cnt}: raise FastPathMiss")
                    self.outs[path + (i,)] = self.read(fmt, size, f"p + {j} * {size}")
                if more:
                    self.advance(f"{cnt} * {size}")
        else:  # pragma: no cover - rosbags has no other node types
            raise _Unsupported(f"node type {node}")


def cdr_fast_reader(store: Any, typename: str, leaves: Sequence[tuple[str | int, ...]]) -> Callable[[bytes], tuple] | None:
    """A function ``read(b, o=0, e=len(b)) -> tuple`` of the numeric ``leaves`` of a CDR message, or None.

    The message is ``b[o:e]`` (read in place: no copy of the message is made).
    ``store`` is a rosbags typestore holding ``typename`` (see :func:`ros_types`).
    The function raises :class:`FastPathMiss` for a message it cannot read
    (big-endian, a read beyond ``e``, an index beyond a sequence).

    Examples
    --------
    >>> from rosbags.typesys import Stores, get_typestore
    >>> store = get_typestore(Stores.EMPTY)
    >>> name = ros_types(store, "std_msgs/msg/Float64", "float64 data\\n")
    >>> read = cdr_fast_reader(store, name, [("data",)])
    >>> read(b"\\x00\\x01\\x00\\x00" + struct.pack("<d", 2.5))
    (2.5,)
    """
    need: dict = {}
    for leaf in leaves:
        if not leaf:
            return None
        node = need
        for f in leaf[:-1]:
            nxt = node.setdefault(f, {})
            if nxt is True:
                return None
            node = nxt
        if leaf and isinstance(node.get(leaf[-1]), dict):
            return None
        node[leaf[-1]] = True
    gen = _Gen(store)
    try:
        gen.struct(typename, need, (), False)
    except (_Unsupported, KeyError):
        return None
    body = ["def read(b, o=0, e=-1):", "    if e < 0: e = len(b)", "    if b[o + 1] != 1: raise FastPathMiss",
            "    try:"]
    body += [f"        {ln}" for ln in gen.lines]
    body.append("        if x > e: raise FastPathMiss")
    body.append(f"        return ({', '.join(gen.outs[tuple(l)] for l in leaves)},)")
    body.append("    except (struct.error, IndexError):")
    body.append("        raise FastPathMiss from None")
    env = {"_S": {f: struct.Struct("<" + f).unpack_from for f, _ in _PRIM.values()},
           "_u32": struct.Struct("<I").unpack_from, "FastPathMiss": FastPathMiss, "struct": struct}
    exec("\n".join(body), env)  # the generated code reads fixed offsets; no input reaches it
    return env["read"]

