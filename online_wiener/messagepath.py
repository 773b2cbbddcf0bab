"""Foxglove message paths: ``/topic.field.sub[i]``, parsed and applied to decoded messages.

A message path names a topic and a numeric field inside its messages, in the
syntax of Foxglove's plots:

* the topic comes first and ends at the first ``.`` (``/plant/state.point.x``:
  topic ``/plant/state``, fields ``point``, ``x``); a topic that contains a
  ``.`` or a ``[`` is written in double quotes (``"/odd.topic".value``, with
  ``\\"`` and ``\\\\`` escapes inside the quotes);
* each field is ``.name``; ``[i]`` indexes a list (``/joint_states.position[1]``;
  a negative index counts from the end, as in Foxglove);
* a path without fields names the message itself (a JSON message that is a bare
  number).

Filters (``{field==value}``) and slices (``[0:2]``) of the full Foxglove syntax
select several values and are refused: u and y are one number per message.

:meth:`MessagePath.extract` reads the field from a decoded message: a ``dict``
(JSON), a list, or an object with attributes (the dataclasses of ``rosbags`` and
``mcap-ros2-support``, protobuf messages).  The value must be an ``int`` or a
``float`` (``bool`` and strings are not numbers).  Every failure is a
:class:`~online_wiener.errors.DataError` of one line naming the path and the
reason.

Examples
--------
>>> p = MessagePath.parse("/joint_states.position[1]")
>>> p.topic, p.fields
('/joint_states', ('position', 1))
>>> p.extract({"position": [0.5, 2.0]})
2.0
>>> MessagePath.parse('"/odd.topic".value').topic
'/odd.topic'
>>> MessagePath.parse("/plant/cmd.data").extract({"dat": 1.0})
Traceback (most recent call last):
...
online_wiener.errors.DataError: /plant/cmd.data: no field 'data' in the message (fields: dat)
"""

from __future__ import annotations

import dataclasses
import numbers
import re
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from .errors import DataError

__all__ = ["MessagePath", "field_names", "numeric_leaves", "format_fields"]

_MISSING = object()
_SCALARS = (int, float, complex, str, bytes, np.generic)  # concrete types: a cheap isinstance
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_INDEX = re.compile(r"\[\s*(-?[0-9]+)\s*\]")


def format_fields(fields: tuple[str | int, ...]) -> str:
    """The field part of a path: ``('point', 'x')`` -> ``.point.x``, ``('position', 1)`` -> ``.position[1]``."""
    return "".join(f"[{f}]" if isinstance(f, int) else f".{f}" for f in fields)


def _quote_topic(topic: str) -> str:
    if topic and not any(c in topic for c in '.["\\ '):
        return topic
    return '"' + topic.replace("\\", "\\\\").replace('"', '\\"') + '"'


@dataclass(frozen=True, slots=True)
class MessagePath:
    """A parsed message path: the topic and the fields (names and list indices) inside the message."""

    topic: str
    fields: tuple[str | int, ...]

    @classmethod
    def parse(cls, text: str) -> "MessagePath":
        """Parse ``text``; a :class:`DataError` naming the path and the position of a syntax error.

        Examples
        --------
        >>> MessagePath.parse("lab/rig1/io.meas.y")
        MessagePath(topic='lab/rig1/io', fields=('meas', 'y'))
        >>> MessagePath.parse("/a.b[0:2]")
        Traceback (most recent call last):
        ...
        online_wiener.errors.DataError: message path '/a.b[0:2]': at character 5: slices and filters select several values; give one index [i]
        """
        if not isinstance(text, str) or not text.strip():
            raise DataError(f"message path {text!r}: empty (expected /topic.field, e.g. /plant/cmd.data)")
        s = text.strip()

        def fail(pos: int, why: str) -> DataError:
            return DataError(f"message path {text!r}: at character {pos + 1}: {why}")

        if s.startswith('"'):
            out, i = [], 1
            while i < len(s) and s[i] != '"':
                if s[i] == "\\" and i + 1 < len(s):
                    i += 1
                out.append(s[i])
                i += 1
            if i >= len(s):
                raise fail(0, "unterminated quoted topic")
            topic, i = "".join(out), i + 1
        else:
            ends = [j for j in (s.find("."), s.find("[")) if j >= 0]
            i = min(ends) if ends else len(s)
            topic = s[:i]
            if i < len(s) and s[i] == "[":
                raise fail(i, "a topic containing '[' must be quoted (\"topic\".field)")
            if "{" in topic or '"' in topic:
                raise fail(0, "a topic with quotes or braces must be quoted as a whole")
        if not topic:
            raise fail(0, "no topic")
        fields: list[str | int] = []
        while i < len(s):
            if s[i] == ".":
                m = _NAME.match(s, i + 1)
                if not m:
                    raise fail(i + 1, "expected a field name after '.'")
                fields.append(m.group(0))
                i = m.end()
            elif s[i] == "[":
                m = _INDEX.match(s, i)
                if not m:
                    close = s.find("]", i)
                    if close > 0 and ":" in s[i:close]:
                        raise fail(i, "slices and filters select several values; give one index [i]")
                    raise fail(i, "expected an integer index [i]")
                fields.append(int(m.group(1)))
                i = m.end()
            elif s[i] == "{":
                raise fail(i, "filters ({field==value}) are not supported; give one field")
            else:
                raise fail(i, f"unexpected {s[i]!r} (expected '.field' or '[index]')")
        return cls(topic, tuple(fields))

    def __str__(self) -> str:
        return _quote_topic(self.topic) + format_fields(self.fields)

    def get(self, msg: Any) -> Any:
        """The value at the path inside ``msg`` (any type); DataError when a field or index is missing."""
        cur = msg
        for depth, f in enumerate(self.fields):
            if type(f) is int:
                if isinstance(cur, (str, bytes, dict)) or not hasattr(cur, "__len__") or not hasattr(cur, "__getitem__"):
                    raise DataError(f"{self}: {self._where(depth)} is not a list (cannot index [{f}])")
                n = len(cur)
                if not -n <= f < n:
                    raise DataError(f"{self}: index [{f}] out of range ({self._where(depth)} has {n} elements)")
                cur = cur[f]
            elif type(cur) is dict:
                if f not in cur:
                    raise DataError(f"{self}: no field {f!r} in {self._where(depth)} "
                                    f"(fields: {', '.join(map(str, cur)) or 'none'})")
                cur = cur[f]
            else:
                nxt = getattr(cur, f, _MISSING)  # the common case first: a field of a message object
                if nxt is _MISSING or callable(nxt) or isinstance(cur, _SCALARS):
                    names = field_names(cur)
                    if names is None or f not in names:
                        have = ", ".join(names) if names else "none"
                        raise DataError(f"{self}: no field {f!r} in {self._where(depth)} (fields: {have})")
                    nxt = getattr(cur, f)
                cur = nxt
        return cur

    def _where(self, depth: int) -> str:
        return format_fields(self.fields[:depth]) or "the message"

    def extract(self, msg: Any) -> float:
        """The number at the path as a float (it may be NaN or infinite; the caller counts those).

        A ``bool``, a string, a list or a structure at the path is a DataError.
        """
        v = self.get(msg)
        t = type(v)
        if t is float:
            return v
        if t is int:
            return float(v)
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise DataError(f"{self}: not a number ({_describe(v)})")
        return float(v)


def _describe(v: Any) -> str:
    if isinstance(v, bool):
        return f"a boolean {v!r}"
    if isinstance(v, (str, bytes)):
        return f"a string {v[:20]!r}"
    if v is None:
        return "null"
    if isinstance(v, dict) or field_names(v):
        return "a structure; give one of its fields"
    if hasattr(v, "__len__"):
        return f"a list of {len(v)}; give an index [i]"
    return type(v).__name__


def field_names(obj: Any) -> list[str] | None:
    """The field names of a decoded message object (dict keys, dataclass or protobuf fields), or None.

    Examples
    --------
    >>> field_names({"a": 1, "b": 2})
    ['a', 'b']
    >>> field_names(3.0) is None
    True
    """
    if isinstance(obj, dict):
        return [str(k) for k in obj]
    if isinstance(obj, (str, bytes, numbers.Number)) or obj is None:
        return None
    desc = getattr(obj, "DESCRIPTOR", None)
    if desc is not None and hasattr(desc, "fields"):  # protobuf message
        return [f.name for f in desc.fields]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [f.name for f in dataclasses.fields(obj) if not f.name.startswith("__")]
    slots = getattr(type(obj), "__slots__", None)
    if slots:
        return [s for s in ([slots] if isinstance(slots, str) else slots) if not s.startswith("_")]
    d = getattr(obj, "__dict__", None)
    if isinstance(d, dict) and d:
        return [k for k in d if not k.startswith("_")]
    return None


def numeric_leaves(msg: Any, *, max_items: int = 8, max_leaves: int = 200) -> Iterator[tuple[tuple[str | int, ...], float]]:
    """The numeric leaves of a decoded message: ``(fields, value)`` in field order.

    Lists show their first ``max_items`` elements; strings, bytes and booleans
    are not numeric.  At most ``max_leaves`` leaves.

    Examples
    --------
    >>> [format_fields(f) for f, _ in numeric_leaves({"t": 1.5, "meas": {"y": 2, "ok": True}, "v": [1.0, 2.0]})]
    ['.t', '.meas.y', '.v[0]', '.v[1]']
    """
    count = 0

    def walk(v: Any, prefix: tuple[str | int, ...]) -> Iterator[tuple[tuple[str | int, ...], float]]:
        nonlocal count
        if count >= max_leaves:
            return
        if isinstance(v, bool) or isinstance(v, (str, bytes, bytearray)) or v is None:
            return
        if isinstance(v, numbers.Real):
            count += 1
            yield prefix, float(v)
            return
        if isinstance(v, dict):
            for k, x in v.items():
                yield from walk(x, prefix + (str(k),))
            return
        names = field_names(v)
        if names:
            for k in names:
                yield from walk(getattr(v, k), prefix + (k,))
            return
        if hasattr(v, "__len__") and hasattr(v, "__getitem__"):
            for i in range(min(len(v), max_items)):
                yield from walk(v[i], prefix + (i,))

    yield from walk(msg, ())

