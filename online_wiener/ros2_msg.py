"""ROS 2 message definitions without a ROS install: ``.msg`` files, RIHS01 type hashes, CDR.

Three things a ROS 2 peer needs to accept a message:

* the **definition**: a ``.msg`` file, parsed by :func:`parse_msg` into
  :class:`Field` rows (constants and default values are read over: they are not
  part of the wire format nor of the type hash);
* the **type hash** ``RIHS01_<sha256>`` of REP 2011 (:func:`type_hash`): the
  SHA-256 of the type description (the type's fields and, sorted by name, the
  descriptions of every type it references), written as JSON with the separators
  ``", "`` and ``": "`` and without default values, as ``rosidl`` hashes it;
  rmw_zenoh puts it in the key of every topic (:mod:`online_wiener.rmw_zenoh`);
* the **payload**: plain CDR (XCDR1), little-endian, after the 4-byte
  encapsulation header ``00 01 00 00`` (:func:`encode_cdr`).  Every value is
  aligned to its size (at most 8) counted from the end of the header; a string is
  a ``uint32`` length including the terminating NUL, the UTF-8 bytes and the NUL;
  a sequence is a ``uint32`` count and its elements; a fixed array has no count.

The estimate as a ROS 2 message is :data:`WIENER_ESTIMATE`
(``online_wiener/msg/WienerEstimate.msg``, shipped with the package), encoded by
:func:`estimate_cdr` from the estimate message of the Zenoh/MCAP contract
(:func:`online_wiener.mcap_io.estimate_message`).

Examples
--------
>>> defs = parse_msg("std_msgs/msg/Float64", "float64 data")
>>> type_hash("std_msgs/msg/Float64", defs)
'RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a'
>>> encode_cdr("std_msgs/msg/Float64", {"data": 1.5}, defs).hex()
'00010000000000000000f83f'
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import struct
from dataclasses import dataclass
from importlib import resources
from typing import Any, Mapping, Sequence

from .errors import DataError

__all__ = [
    "MsgDefinitionError",
    "Field",
    "parse_msg",
    "type_hash",
    "encode_cdr",
    "CDR_HEADER",
    "TIME",
    "TIME_MSG",
    "WIENER_ESTIMATE",
    "WIENER_ESTIMATE_MSG",
    "WIENER_ESTIMATE_DEFINITIONS",
    "WIENER_ESTIMATE_HASH",
    "estimate_topic",
    "estimate_cdr",
]

#: Encapsulation header of plain CDR, little-endian (representation id CDR_LE, options 0).
CDR_HEADER = b"\x00\x01\x00\x00"


class MsgDefinitionError(DataError):
    """A ``.msg`` definition that cannot be parsed, or a type that is not defined."""


# name: (type id of type_description_interfaces/msg/FieldType, struct code, size)
_PRIMITIVES: dict[str, tuple[int, str, int]] = {
    "int8": (2, "b", 1), "uint8": (3, "B", 1), "char": (3, "B", 1),  # .msg char is uint8 in IDL
    "int16": (4, "h", 2), "uint16": (5, "H", 2), "int32": (6, "i", 4), "uint32": (7, "I", 4),
    "int64": (8, "q", 8), "uint64": (9, "Q", 8), "float32": (10, "f", 4), "float64": (11, "d", 8),
    "bool": (15, "?", 1), "byte": (16, "B", 1),
}
_STRING_IDS = {"string": (17, 21), "wstring": (18, 22)}  # (unbounded, bounded)
_NESTED_ID = 1
_ARRAY_OFFSET = {None: 0, "fixed": 48, "bounded": 96, "unbounded": 144}

_TYPE_RE = re.compile(r"^(?P<base>[A-Za-z][A-Za-z0-9_/]*?)(?:<=(?P<strcap>\d+))?"
                      r"(?:\[(?P<bounded><=)?(?P<size>\d*)\])?$")
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True, slots=True)
class Field:
    """One field of a message definition.

    ``base`` is a primitive name (``float64``, ``string``...) or the full name of
    a nested type (``pkg/msg/Type``); ``array`` is ``None``, ``"fixed"``,
    ``"bounded"`` or ``"unbounded"``, with ``capacity`` its size or bound (0 when
    unbounded); ``string_capacity`` the bound of a bounded string (0 otherwise).
    """

    name: str
    base: str
    array: str | None = None
    capacity: int = 0
    string_capacity: int = 0


def _full_name(base: str, package: str) -> str:
    parts = base.split("/")
    if len(parts) == 1:
        return f"{package}/msg/{base}"
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and parts[1] == "msg":
        return base
    raise MsgDefinitionError(f"invalid type name {base!r}")


def _package(type_name: str) -> str:
    parts = type_name.split("/")
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise MsgDefinitionError(f"invalid message type name {type_name!r} (expected pkg/msg/Type)")
    return parts[0]


def parse_msg(type_name: str, text: str) -> dict[str, tuple[Field, ...]]:
    """Parse the ``.msg`` definition of ``type_name`` (``pkg/msg/Type``).

    Returns ``{type_name: fields}``; merge the results of several files into one
    mapping of definitions for :func:`type_hash` and :func:`encode_cdr`.  A bare
    nested type name refers to the same package, ``pkg/Type`` to ``pkg/msg/Type``.
    A definition without fields gets the single ``uint8
    structure_needs_at_least_one_member`` that ROS 2 adds.

    Raises
    ------
    MsgDefinitionError
        With the line number, for a line that is not a field or a constant.

    Examples
    --------
    >>> parse_msg("geometry_msgs/msg/PointStamped", "std_msgs/Header header\\nPoint point")
    ... # doctest: +NORMALIZE_WHITESPACE
    {'geometry_msgs/msg/PointStamped': (Field(name='header', base='std_msgs/msg/Header', array=None,
      capacity=0, string_capacity=0), Field(name='point', base='geometry_msgs/msg/Point', array=None,
      capacity=0, string_capacity=0))}
    """
    package = _package(type_name)
    fields: list[Field] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 1)
        if len(parts) < 2:
            raise MsgDefinitionError(f"{type_name} line {lineno}: expected 'type name', got {raw.strip()!r}")
        typ, rest = parts
        name = re.split(r"[\s=]", rest, maxsplit=1)[0]
        if "=" in rest and rest.split("=", 1)[0].strip().upper() == rest.split("=", 1)[0].strip():
            continue  # a constant: not a field
        m = _TYPE_RE.match(typ)
        if m is None or not _NAME_RE.match(name):
            raise MsgDefinitionError(f"{type_name} line {lineno}: invalid field {raw.strip()!r}")
        base, strcap, bounded, size = m["base"], m["strcap"], m["bounded"], m["size"]
        if strcap is not None and base not in _STRING_IDS:
            raise MsgDefinitionError(f"{type_name} line {lineno}: only strings take a bound: {raw.strip()!r}")
        if base not in _PRIMITIVES and base not in _STRING_IDS:
            try:
                base = _full_name(base, package)
            except MsgDefinitionError as exc:
                raise MsgDefinitionError(f"{type_name} line {lineno}: {exc}") from None
        if m.group(0).endswith("]"):
            if bounded and not size:
                raise MsgDefinitionError(f"{type_name} line {lineno}: bounded array without a bound")
            array = "bounded" if bounded else ("fixed" if size else "unbounded")
        else:
            array = None
        fields.append(Field(name, base, array, int(size or 0), int(strcap or 0)))
    if not fields:
        fields.append(Field("structure_needs_at_least_one_member", "uint8"))
    return {type_name: tuple(fields)}


# ------------------------------------------------------------------ type hash
def _type_id(f: Field) -> int:
    if f.base in _PRIMITIVES:
        tid = _PRIMITIVES[f.base][0]
    elif f.base in _STRING_IDS:
        tid = _STRING_IDS[f.base][1 if f.string_capacity else 0]
    else:
        tid = _NESTED_ID
    return tid + _ARRAY_OFFSET[f.array]


def _description(type_name: str, definitions: Mapping[str, Sequence[Field]]) -> dict[str, Any]:
    if type_name not in definitions:
        raise MsgDefinitionError(f"no definition of {type_name}")
    return {
        "type_name": type_name,
        "fields": [
            {"name": f.name, "type": {
                "type_id": _type_id(f), "capacity": f.capacity, "string_capacity": f.string_capacity,
                "nested_type_name": "" if f.base in _PRIMITIVES or f.base in _STRING_IDS else f.base}}
            for f in definitions[type_name]
        ],
    }


def _referenced(type_name: str, definitions: Mapping[str, Sequence[Field]], seen: set[str]) -> None:
    for f in definitions.get(type_name, ()):
        if f.base not in _PRIMITIVES and f.base not in _STRING_IDS and f.base not in seen:
            seen.add(f.base)
            _referenced(f.base, definitions, seen)


def type_hash(type_name: str, definitions: Mapping[str, Sequence[Field]]) -> str:
    """The REP 2011 type hash ``RIHS01_<64 hex digits>`` of ``type_name``.

    ``definitions`` must hold ``type_name`` and every type it references
    (directly or not).

    Raises
    ------
    MsgDefinitionError
        When a referenced type has no definition.
    """
    refs: set[str] = set()
    _referenced(type_name, definitions, refs)
    hashable = {
        "type_description": _description(type_name, definitions),
        "referenced_type_descriptions": [_description(t, definitions) for t in sorted(refs)],
    }
    text = json.dumps(hashable, ensure_ascii=True, allow_nan=False, separators=(", ", ": "))
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


# ------------------------------------------------------------------------ CDR
class _Writer:
    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray()

    def align(self, size: int) -> None:
        pad = -len(self.buf) % (size if size < 8 else 8)
        if pad:
            self.buf += bytes(pad)

    def pack(self, code: str, size: int, *values: Any) -> None:
        buf = self.buf
        pad = -len(buf) % (size if size < 8 else 8)
        if pad:
            buf += bytes(pad)
        buf += struct.pack("<%d%s" % (len(values), code), *values)

    def string(self, s: Any, bound: int, where: str) -> None:
        if not isinstance(s, str):
            raise DataError(f"{where} must be a string, got {type(s).__name__}")
        data = s.encode("utf-8")
        if bound and len(s) > bound:
            raise DataError(f"{where} is longer than its bound {bound}")
        self.pack("I", 4, len(data) + 1)
        self.buf += data + b"\x00"


def _value(w: _Writer, base: str, f: Field, v: Any, defs: Mapping[str, Sequence[Field]], where: str) -> None:
    if base in _PRIMITIVES:
        _, code, size = _PRIMITIVES[base]
        try:
            w.pack(code, size, v)
        except struct.error as exc:
            raise DataError(f"{where}: {exc}") from None
    elif base in _STRING_IDS:
        if base == "wstring":
            raise DataError(f"{where}: wstring is not supported")
        w.string(v, f.string_capacity, where)
    else:
        _struct(w, base, v, defs, where)


def _struct(w: _Writer, type_name: str, value: Mapping[str, Any], defs: Mapping[str, Sequence[Field]],
            where: str) -> None:
    if type_name not in defs:
        raise MsgDefinitionError(f"no definition of {type_name}")
    if type(value) is not dict and not isinstance(value, Mapping):
        raise DataError(f"{where or type_name} must be a mapping of fields, got {type(value).__name__}")
    for f in defs[type_name]:
        at = f"{where}.{f.name}" if where else f.name
        if f.name not in value:
            if f.name == "structure_needs_at_least_one_member":
                w.pack("B", 1, 0)
                continue
            raise DataError(f"missing field {at}")
        v = value[f.name]
        if f.array is None:
            _value(w, f.base, f, v, defs, at)
            continue
        if type(v) is not list and (isinstance(v, (str, bytes, Mapping)) or not hasattr(v, "__len__")):
            raise DataError(f"{at} must be a sequence")
        n = len(v)
        if f.array == "fixed" and n != f.capacity:
            raise DataError(f"{at} must have {f.capacity} elements, got {n}")
        if f.array == "bounded" and n > f.capacity:
            raise DataError(f"{at} has {n} elements, more than its bound {f.capacity}")
        if f.array != "fixed":
            w.pack("I", 4, n)
        if f.base in _PRIMITIVES and n:
            _, code, size = _PRIMITIVES[f.base]
            try:
                w.pack(code, size, *v)
            except struct.error as exc:
                raise DataError(f"{at}: {exc}") from None
        else:
            for k, item in enumerate(v):
                _value(w, f.base, f, item, defs, f"{at}[{k}]")


def encode_cdr(type_name: str, value: Mapping[str, Any], definitions: Mapping[str, Sequence[Field]]) -> bytes:
    """``value`` (a mapping of field names, nested types as mappings) as a CDR message.

    Raises
    ------
    DataError
        For a missing field, a value of the wrong type or out of range, or an
        array of the wrong length; :class:`MsgDefinitionError` for an undefined type.
    """
    w = _Writer()
    _struct(w, type_name, value, definitions, "")
    return CDR_HEADER + bytes(w.buf)


# ---------------------------------------------------------- the estimate type
#: builtin_interfaces/msg/Time (the stamp of every ROS 2 header).
TIME = "builtin_interfaces/msg/Time"
TIME_MSG = "int32 sec\nuint32 nanosec\n"
#: The ROS 2 type of the estimate.
WIENER_ESTIMATE = "online_wiener_msgs/msg/WienerEstimate"
#: Text of ``online_wiener/msg/WienerEstimate.msg``.
WIENER_ESTIMATE_MSG = resources.files("online_wiener").joinpath("msg/WienerEstimate.msg").read_text("utf-8")
WIENER_ESTIMATE_DEFINITIONS: dict[str, tuple[Field, ...]] = {
    **parse_msg(WIENER_ESTIMATE, WIENER_ESTIMATE_MSG), **parse_msg(TIME, TIME_MSG)}
#: RIHS01 type hash of :data:`WIENER_ESTIMATE`.
WIENER_ESTIMATE_HASH = type_hash(WIENER_ESTIMATE, WIENER_ESTIMATE_DEFINITIONS)

_NS = 1_000_000_000
_ROS_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def estimate_topic(plant: str) -> str:
    """The ROS 2 topic of a plant's estimates: ``/<plant>/wiener_estimate``.

    Raises
    ------
    DataError
        When ``plant`` is not a ROS 2 name token (letters, digits and ``_``, not
        starting with a digit): a plant ``line-1`` has no ROS 2 topic.

    Examples
    --------
    >>> estimate_topic("line1")
    '/line1/wiener_estimate'
    """
    if not isinstance(plant, str) or not _ROS_TOKEN.match(plant):
        raise DataError(f"plant name {plant!r} is not a ROS 2 name (letters, digits, _; not starting with a digit)")
    return f"/{plant}/wiener_estimate"


def _float(v: Any) -> float:
    return math.nan if v is None else float(v)


def _delay_search_fields(msg: Mapping[str, Any]) -> dict[str, Any]:
    """The ``delay_*`` fields of an estimate message (the online delay search) as ``WienerEstimate`` fields."""
    leader = msg.get("delay_leader")
    loglik = msg.get("delay_loglik") or {}
    cands = sorted(int(k) for k in loglik)
    return {"delay_leader": -1 if leader is None else int(leader), "delay_candidates": cands,
            "delay_loglik": [_float(loglik[str(k)]) for k in cands],
            "delay_converged": [int(v) for v in msg.get("delay_converged") or ()],
            **{k: int(msg.get(k) or 0) for k in ("delay_streak", "delay_switches", "delay_evaluations")}}


def estimate_cdr(msg: Mapping[str, Any]) -> bytes:
    """The estimate message of the Zenoh/MCAP contract as a CDR ``WienerEstimate``.

    ``msg`` has the keys of :func:`online_wiener.mcap_io.estimate_message`
    (``seq``, ``t`` in ns, ``n``, ``stage``, ``delay``, ``a``, ``b``, ``gamma``, ``sigma2``,
    ``error``, ``se_*``, counters, the ``delay_*`` fields of the delay search; missing
    counters and standard errors count as 0 and empty, a missing delay as 1, a missing
    ``delay_leader`` as -1).  ``stamp`` is ``t`` split into seconds and nanoseconds; a
    ``None`` (non-finite) number becomes NaN.

    Raises
    ------
    DataError
        For a missing required key, a negative count or a time beyond the
        ``int32`` seconds of ``builtin_interfaces/Time`` (year 2038).

    Examples
    --------
    >>> len(estimate_cdr({"seq": 9, "t": 1_500_000_000, "n": 10, "stage": "ls",
    ...                   "a": [0.5], "b": [1.0], "gamma": [0.0, 1.0]}))
    188
    """
    try:
        t = int(msg["t"])
        value = {
            "stamp": {"sec": t // _NS, "nanosec": t % _NS},
            "seq": int(msg["seq"]), "n": int(msg["n"]), "stage": str(msg["stage"]),
            "delay": int(msg.get("delay", 1)),
            **{k: [_float(x) for x in (msg.get(k) or ())] for k in ("a", "b", "gamma", "se_a", "se_b", "se_gamma")},
            "sigma2": _float(msg.get("sigma2")), "error": _float(msg.get("error")),
            **{k: int(msg.get(k) or 0) for k in ("rejected", "projections", "resets")},
            **_delay_search_fields(msg),
        }
        for k in ("a", "b", "gamma"):
            if k not in msg:
                raise KeyError(k)
    except KeyError as exc:
        raise DataError(f"estimate message without {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise DataError(f"estimate message with a bad value: {exc}") from None
    return encode_cdr(WIENER_ESTIMATE, value, WIENER_ESTIMATE_DEFINITIONS)
