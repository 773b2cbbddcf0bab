"""The message contract shared by the Zenoh service and the MCAP recordings.

One home for every fact of the contract:

* the key prefix default (:data:`DEFAULT_PREFIX`) and the keys
  ``<prefix>/<plant>/<kind>`` (:func:`key`, the one builder; it validates the
  prefix, the plant name and the kind);
* what a plant name is (:func:`check_plant`): one Zenoh key chunk of at most
  :data:`MAX_NAME` characters without ``/``, the wildcards ``*`` and ``$*``,
  the reserved ``?`` ``#`` ``$``, a leading ``@`` (verbatim chunks), white
  space or control characters.  Names received from the network or read
  from a file are checked with the same function; a plant *pattern* of the
  service (:func:`check_pattern`) may also be ``*`` or hold ``$*``;
* the JSON schemas of a sample and an estimate (:data:`SAMPLE_SCHEMA`,
  :data:`ESTIMATE_SCHEMA`) and their names;
* the sample validator (:func:`parse_payload`), used by the live service and
  by the recording reader: total (every input gives a :class:`Message` or a
  :class:`PayloadError` with a ``reason``; nothing else escapes, whatever the
  size, the nesting or the digits of the numbers);
* the encoders of the messages (:func:`sample_payload`, :func:`batch_payload`,
  :func:`estimate_message`, :func:`encode`, :func:`jsonable`).

``seq`` pairs ``u_i`` with ``y_i`` (sample ``i`` of the system (1)); the
estimate at ``seq = i`` includes the samples up to and including ``i``.
JSON never carries NaN/Infinity: a non-finite number is written as ``null``.
"""

from __future__ import annotations

import json
import math
import re
from collections import OrderedDict
from typing import Any, Iterable, Mapping, NamedTuple, Sequence

import numpy as np

from .errors import DataError
from .recursive import Estimate
from .regressors import n_params

__all__ = [
    "DEFAULT_PREFIX",
    "KINDS",
    "SAMPLE_KINDS",
    "MAX_NAME",
    "MAX_PAYLOAD_BYTES",
    "MAX_BATCH",
    "SAMPLE_SCHEMA",
    "ESTIMATE_SCHEMA",
    "SAMPLE_SCHEMA_NAME",
    "ESTIMATE_SCHEMA_NAME",
    "MODEL_SCHEMA",
    "MODEL_SCHEMA_NAME",
    "CONTROL_SCHEMA",
    "CONTROL_SCHEMA_NAME",
    "CONTROL_COMMANDS",
    "parse_control",
    "SCHEMA_ENCODING",
    "CHANNEL_SCHEMAS",
    "SCHEMA_REQUIRED",
    "KEY_KINDS",
    "MESSAGE_ENCODING",
    "CANONICAL_SAMPLE",
    "PayloadError",
    "Message",
    "check_prefix",
    "check_plant",
    "plant_problem",
    "check_pattern",
    "key",
    "topic",
    "parse_payload",
    "sample_payload",
    "sample_payloads",
    "batch_payload",
    "estimate_message",
    "encode",
    "jsonable",
    "shorten",
    "shorten_list",
    "check_orders",
    "MAX_PARAMS",
    "parse_json",
]

#: Key prefix of every key and topic unless configured otherwise.
DEFAULT_PREFIX = "wiener"
#: Largest accepted sample payload (bytes); larger messages are rejected unread.
MAX_PAYLOAD_BYTES = 1 << 20
#: Largest accepted number of values in one batch message.
MAX_BATCH = 65536
#: Largest number of Stage I parameters of the orders a recording, a configuration or the command line may
#: ask for (the identifier's matrices are MAX_PARAMS^2 numbers: 2 MB).
MAX_PARAMS = 512
#: Longest plant name (characters).
MAX_NAME = 128
#: The streams of a plant.
SAMPLE_KINDS = ("u", "y")
#: Keys of a plant: samples, estimates, queryables and the liveliness token.
KEY_KINDS = ("u", "y", "estimate", "model", "status", "alive", "resume", "control")
#: The operator's commands (``<prefix>/<plant>/control`` queries).
CONTROL_COMMANDS = ("reset", "freeze", "unfreeze", "set")

_INT64 = 1 << 63

SAMPLE_SCHEMA_NAME = "online_wiener.Sample"
ESTIMATE_SCHEMA_NAME = "online_wiener.Estimate"
MODEL_SCHEMA_NAME = "online_wiener.Model"
CONTROL_SCHEMA_NAME = "online_wiener.Control"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
#: The MCAP channels of a plant.
KINDS = ("u", "y", "estimate", "control")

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
        "delay": {"type": "integer", "minimum": 0,
                  "description": "input delay nk: B(q) = b_1 q^-nk + ... + b_nb q^-(nk+nb-1)"},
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
        "delay_leader": {"type": ["integer", "null"], "minimum": 0,
                         "description": "online delay search (serve --delay auto LO HI): the candidate delay with "
                         "the largest log-likelihood at the last evaluation; with the search, delay is the reported "
                         "delay and a, b, gamma, sigma2, se_a, se_b, se_gamma are its model once it has one"},
        "delay_loglik": {"type": "object", "additionalProperties": _num_or_null,
                         "description": "delay search: log-likelihood of each candidate delay (keys: the delays) "
                         "at the last evaluation; " + _NULLABLE},
        "delay_converged": {"type": "array", "items": {"type": "integer", "minimum": 0},
                            "description": "delay search: the delays whose iterations had converged"},
        "delay_streak": {"type": "integer", "minimum": 0,
                         "description": "delay search: consecutive evaluations the leader beat the reported delay "
                         "by more than the margin"},
        "delay_switches": {"type": "integer", "minimum": 0, "description": "delay search: changes of the reported delay"},
        "delay_evaluations": {"type": "integer", "minimum": 0, "description": "delay search: evaluations made"},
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

#: An operator's control accepted by the service, recorded so that a replay applies it at the same place.
CONTROL_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": CONTROL_SCHEMA_NAME,
    "description": "A control accepted on <prefix>/<plant>/control; it applies before the first sample with "
    "seq at or after this seq.",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "minimum": 0, "description": "the next sample: the control applies before it"},
        "t": {"type": "integer", "minimum": 0, "description": "sample time of the last sample before it, ns"},
        "command": {"type": "string", "enum": list(CONTROL_COMMANDS), "description": "the command"},
        "option": {"type": ["string", "null"], "description": "the option of a set command"},
        "value": {"description": "the value of a set command (JSON)"},
    },
    "required": ["seq", "t", "command"],
}

#: Schema name and schema of each channel kind.
CHANNEL_SCHEMAS = {"u": (SAMPLE_SCHEMA_NAME, SAMPLE_SCHEMA), "y": (SAMPLE_SCHEMA_NAME, SAMPLE_SCHEMA),
                   "estimate": (ESTIMATE_SCHEMA_NAME, ESTIMATE_SCHEMA),
                   "control": (CONTROL_SCHEMA_NAME, CONTROL_SCHEMA)}
#: Fields a foreign JSON schema must declare to be accepted for a channel.
SCHEMA_REQUIRED = {"u": ("seq", "t", "value"), "y": ("seq", "t", "value"), "estimate": ("seq", "a", "b", "gamma"),
                   "control": ("seq", "command")}


def parse_control(data: bytes | None) -> dict[str, Any]:
    """A control query's payload ``{"command", "option", "value"}``; DataError with the reason otherwise.

    Examples
    --------
    >>> parse_control(b'{"command": "set", "option": "forgetting", "value": 0.99}')
    {'command': 'set', 'option': 'forgetting', 'value': 0.99}
    >>> parse_control(b'{"command": "stop"}')
    Traceback (most recent call last):
    ...
    online_wiener.errors.DataError: unknown command 'stop' (expected reset, freeze, unfreeze, set)
    """
    if not data:
        raise DataError('a control needs a JSON payload {"command": ...}')
    if len(data) > 4096:
        raise DataError("a control payload has at most 4096 bytes")
    doc = parse_json(data)
    if not isinstance(doc, dict) or not isinstance(doc.get("command"), str):
        raise DataError('a control is a JSON object {"command": "reset"|"freeze"|"unfreeze"|"set", ...}')
    extra = sorted(set(doc) - {"command", "option", "value"})
    if extra:
        raise DataError(f"unknown control field(s) {shorten(', '.join(extra), 60)}")
    cmd = doc["command"]
    if cmd not in CONTROL_COMMANDS:
        raise DataError(f"unknown command {shorten(cmd, 30)} (expected {', '.join(CONTROL_COMMANDS)})")
    if cmd == "set":
        if not isinstance(doc.get("option"), str) or "value" not in doc:
            raise DataError('set needs "option" and "value"')
        return {"command": cmd, "option": doc["option"], "value": doc["value"]}
    if "option" in doc or "value" in doc:
        raise DataError(f"{cmd} takes no option or value")
    return {"command": cmd}



# ---------------------------------------------------------------------- names
def shorten(text: str, limit: int = 40) -> str:
    """``repr(text)``, cut to about ``limit`` characters (error messages never echo a whole input).

    Examples
    --------
    >>> shorten("a" * 100, 10)
    "'aaaaaaaaaa...' (100 chars)"
    >>> shorten("line1")
    "'line1'"
    """
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}...' ({len(text)} chars)".replace("'...'", "...'", 1)


def shorten_list(names: Sequence[str], limit: int = 10) -> str:
    """``a, b, c`` for at most ``limit`` names (each shortened), then ``and N more``.

    Examples
    --------
    >>> shorten_list([f"p{i}" for i in range(13)], 3)
    "'p0', 'p1', 'p2' and 10 more"
    >>> shorten_list([])
    'none'
    """
    if not names:
        return "none"
    head = ", ".join(shorten(str(n)) for n in names[:limit])
    return head + (f" and {len(names) - limit} more" if len(names) > limit else "")


def check_orders(orders: Any, what: str = "orders") -> tuple[int, int, int]:
    """``(na, nb, r)`` from a list or tuple of exactly three integers ``>= 1`` (not booleans, not a string).

    The orders are bounded: at most :data:`MAX_PARAMS` Stage I parameters.

    Examples
    --------
    >>> check_orders([2, 2, 5])
    (2, 2, 5)
    >>> check_orders("225")
    Traceback (most recent call last):
    ...
    online_wiener.errors.DataError: orders must be three integers >= 1, got a str
    """
    if not isinstance(orders, (list, tuple)) or len(orders) != 3 or \
            not all(type(v) is int and v >= 1 for v in orders):
        shown = (f"a {type(orders).__name__}" if not isinstance(orders, (list, tuple))
                 else shorten(str(list(orders))))
        raise DataError(f"{what} must be three integers >= 1, got {shown}")
    na, nb, r = orders
    if max(na, nb, r) > MAX_PARAMS or n_params(na, nb, r) > MAX_PARAMS:
        raise DataError(f"{what} {na} {nb} {r} ask for more than {MAX_PARAMS} parameters")
    return na, nb, r


def parse_json(text: str | bytes | bytearray | memoryview) -> Any:
    """``json.loads`` that is total: a :class:`DataError` for anything that is not JSON.

    Deep nesting, numbers with thousands of digits, NaN/Infinity and bad
    UTF-8 are errors (never a ``RecursionError`` or a ``ValueError`` of
    another kind).

    Examples
    --------
    >>> parse_json(b'{"a": [1, 2]}')
    {'a': [1, 2]}
    >>> parse_json("[" * 100000)
    Traceback (most recent call last):
    ...
    online_wiener.errors.DataError: not JSON (RecursionError)
    """
    try:
        if not isinstance(text, str):
            text = bytes(text).decode("utf-8")
        return _decode_strict(text)
    except PayloadError:
        raise DataError("not JSON (NaN/Infinity)") from None
    except (ValueError, RecursionError, MemoryError, OverflowError) as exc:
        raise DataError(f"not JSON ({exc.__class__.__name__})") from None


_BAD_CHARS = re.compile(r"[/*$?#\s\x00-\x1f\x7f]")


def plant_problem(name: Any) -> str | None:
    """Why ``name`` is not a plant name (one key chunk), or ``None`` when it is one.

    Examples
    --------
    >>> plant_problem("line1"), plant_problem("*"), plant_problem("a/b")
    (None, 'wildcard or reserved character', 'wildcard or reserved character')
    """
    if type(name) is not str:
        return f"not a string ({type(name).__name__})"
    if not name:
        return "empty"
    if len(name) > MAX_NAME:
        return f"longer than {MAX_NAME} characters"
    if _BAD_CHARS.search(name) is not None:
        return "wildcard or reserved character"
    if name[0] == "@":
        return "a leading @ (verbatim chunk)"
    return None


def check_plant(name: Any, what: str = "plant name") -> str:
    """``name`` if it is a plant name (see the module docstring), else :class:`DataError` (one line).

    Examples
    --------
    >>> check_plant("line1")
    'line1'
    >>> check_plant("x$*")
    Traceback (most recent call last):
    ...
    online_wiener.errors.DataError: invalid plant name 'x$*': wildcard or reserved character (one key chunk without / * $ ? # or spaces)
    """
    why = plant_problem(name)
    if why is not None:
        shown = shorten(name) if isinstance(name, str) else type(name).__name__
        raise DataError(f"invalid {what} {shown}: {why} (one key chunk without / * $ ? # or spaces)")
    return name


def check_pattern(pattern: Any) -> str:
    """A plant pattern of the service: a plant name, ``*``, or a chunk with ``$*`` (``line1-$*``).

    ``**`` (several chunks), ``/``, ``?``, ``#`` and a ``$`` not followed by
    ``*`` are refused with a :class:`DataError`.

    Examples
    --------
    >>> check_pattern("*"), check_pattern("line1-$*"), check_pattern("p1")
    ('*', 'line1-$*', 'p1')
    """
    if type(pattern) is not str or not pattern or len(pattern) > MAX_NAME:
        shown = shorten(pattern) if isinstance(pattern, str) else type(pattern).__name__
        raise DataError(f"invalid plant {shown}: one key chunk, a name or a pattern like '*' or 'line1-$*'")
    if pattern == "*":
        return pattern
    if "**" in pattern or "*" in pattern.replace("$*", ""):
        raise DataError(f"invalid plant {shorten(pattern)}: '**' spans several key chunks; use '*' or '$*'")
    why = plant_problem(pattern.replace("$*", ""))
    if why is not None and pattern.replace("$*", ""):
        raise DataError(f"invalid plant {shorten(pattern)}: {why} (one key chunk; wildcards '*' and '$*' only)")
    return pattern


def check_prefix(prefix: Any) -> str:
    """A key prefix: non-empty chunks without wildcards or reserved characters, no leading/trailing ``/``.

    Examples
    --------
    >>> check_prefix("plant/line1")
    'plant/line1'
    """
    if type(prefix) is not str or not prefix or any(plant_problem(c) for c in prefix.split("/")):
        shown = shorten(prefix) if isinstance(prefix, str) else type(prefix).__name__
        raise DataError(f"invalid prefix {shown} (non-empty key chunks without wildcards, no leading/trailing /)")
    return prefix


def key(prefix: str, plant: str, kind: str, *, pattern: bool = False) -> str:
    """The key ``<prefix>/<plant>/<kind>``, validated: the one key builder.

    ``plant`` must be a plant name (:func:`check_plant`), or a pattern
    (:func:`check_pattern`) with ``pattern=True`` (subscriptions and
    queryables); ``kind`` one of ``u``, ``y``, ``estimate``, ``model``,
    ``status``, ``alive``, ``resume``.

    Examples
    --------
    >>> key("wiener", "paper", "estimate")
    'wiener/paper/estimate'
    >>> key("wiener", "*", "u", pattern=True)
    'wiener/*/u'
    >>> key("wiener", "*", "u")
    Traceback (most recent call last):
    ...
    online_wiener.errors.DataError: invalid plant name '*': wildcard or reserved character (one key chunk without / * $ ? # or spaces)
    """
    if kind not in KEY_KINDS:
        raise DataError(f"unknown key kind {shorten(str(kind))} (expected one of {', '.join(KEY_KINDS)})")
    check_prefix(prefix)
    if pattern:
        check_pattern(plant)
    else:
        check_plant(plant)
    return f"{prefix}/{plant}/{kind}"


def topic(prefix: str, plant: str, kind: str) -> str:
    """The MCAP topic (= Zenoh key) of ``kind`` ('u', 'y' or 'estimate') of ``plant``.

    Examples
    --------
    >>> topic("wiener", "paper", "estimate")
    'wiener/paper/estimate'
    """
    if kind not in KINDS:
        raise DataError(f"unknown channel kind {shorten(str(kind))} (expected one of {', '.join(KINDS)})")
    return key(prefix, plant, kind)


# ------------------------------------------------------------------- payloads
class PayloadError(DataError):
    """A sample payload that does not follow the contract.

    ``reason`` is one of ``"oversized"``, ``"not-json"``, ``"not-object"``,
    ``"missing"``, ``"type"``, ``"non-finite"``, ``"range"``.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class Message(NamedTuple):
    """A parsed sample message: ``len(values)`` samples from ``seq`` on, ``dt`` ns apart."""

    seq: int
    t: int
    dt: int
    values: tuple[float, ...]

    def samples(self) -> Iterable[tuple[int, int, float]]:
        """``(seq, t, value)`` of every sample of the message."""
        s, t, dt = self.seq, self.t, self.dt
        return ((s + k, t + k * dt, v) for k, v in enumerate(self.values))


def _bad_constant(name: str) -> float:
    raise PayloadError("non-finite", f"non-finite number {name} (JSON has no NaN/Infinity)")


_decode = json.JSONDecoder(parse_constant=_bad_constant).decode
_decode_strict = _decode
#: A sample message exactly as :func:`sample_payload` writes it (sorted keys, no
#: spaces); groups ``seq``, ``t``, ``value``.  The digits are bounded (at most 19
#: for the integers), so that ``int()``/``float()`` of the groups give what
#: ``json`` gives and never fail; anything else goes through ``json``.
CANONICAL_SAMPLE = re.compile(rb'\{"seq":(0|[1-9][0-9]{0,18}),"t":(-?(?:0|[1-9][0-9]{0,18})),"value":('
                              rb'-?(?:0|[1-9][0-9]{0,39})(?:\.[0-9]{1,40})?(?:[eE][+-]?[0-9]{1,4})?)\}')
_canonical = CANONICAL_SAMPLE.fullmatch
_FLOAT = {float}


def _int_field(d: Mapping[str, Any], name: str, lo: int) -> int:
    if name not in d:
        raise PayloadError("missing", f"missing field {name!r}")
    v = d[name]
    if type(v) is not int:
        raise PayloadError("type", f"field {name!r} must be an integer, got {type(v).__name__}")
    if not (lo <= v < _INT64):
        raise PayloadError("range", f"field {name!r} out of range (0 <= {name} < 2^63)")
    return v


def _number(v: Any, name: str, null: str) -> float:
    tv = type(v)
    if tv is float:
        if not math.isfinite(v):
            raise PayloadError("non-finite", f"{name} is not finite")
        return v
    if tv is int:
        try:
            return float(v)
        except OverflowError:
            raise PayloadError("non-finite", f"{name} overflows a double") from None
    if v is None:
        raise PayloadError(null, f"{name} is null")
    raise PayloadError("type", f"{name} must be a number, got {tv.__name__}")


def parse_payload(data: bytes | bytearray | memoryview | str, *, max_bytes: int = MAX_PAYLOAD_BYTES,
                  max_values: int = MAX_BATCH, batch: bool = True, null: str = "type") -> Message:
    """Parse and validate one sample message (single or batch): the one sample validator.

    ``seq`` must be an integer in ``[0, 2^63)``, ``t`` an integer in ``[0,
    2^63)`` (ns), ``value`` a finite number; a batch (``batch=True``) has an
    integer ``dt >= 0`` and a non-empty list ``values`` of at most
    ``max_values`` finite numbers.  Booleans are not numbers.  Unknown fields
    are ignored.  A ``null`` value is rejected with reason ``null`` (``"type"``
    on the live streams, ``"non-finite"`` in a recording, whose schema says
    that ``null`` stands for a non-finite value).

    The function is total: any input gives a :class:`Message` or a
    :class:`PayloadError` (deep nesting, numbers with thousands of digits and
    invalid UTF-8 included).

    Raises
    ------
    PayloadError
        With ``reason`` naming the violation.

    Examples
    --------
    >>> parse_payload(b'{"seq": 4, "t": 1000, "value": 0.5}')
    Message(seq=4, t=1000, dt=0, values=(0.5,))
    >>> list(parse_payload(b'{"seq": 0, "t": 0, "dt": 10, "values": [1, 2.5]}').samples())
    [(0, 0, 1.0), (1, 10, 2.5)]
    >>> parse_payload(b'{"seq": 1, "t": 0, "value": NaN}')
    Traceback (most recent call last):
    ...
    online_wiener.contract.PayloadError: non-finite number NaN (JSON has no NaN/Infinity)
    """
    if len(data) > max_bytes:
        raise PayloadError("oversized", f"payload of {len(data)} bytes exceeds {max_bytes}")
    g = _canonical(data) if type(data) is bytes else None
    if g is not None:  # fast path: a valid single-sample message as sample_payload writes it
        seq, t, v = int(g[1]), int(g[2]), float(g[3])
        if seq < _INT64 and 0 <= t < _INT64 and v - v == 0.0:
            return Message(seq, t, 0, (v,))
    try:
        text = data if isinstance(data, str) else bytes(data).decode("utf-8")
        d = _decode(text)
    except PayloadError:
        raise
    except (ValueError, UnicodeDecodeError, RecursionError, MemoryError, OverflowError) as exc:
        raise PayloadError("not-json", f"not JSON: {str(exc)[:60]}") from None
    if type(d) is dict and "values" not in d:  # fast path of a valid single-sample message
        seq, t, v = d.get("seq"), d.get("t"), d.get("value")  # type: ignore[assignment]  # checked next
        if (type(seq) is int and type(t) is int and type(v) is float and 0 <= seq < _INT64
                and 0 <= t < _INT64 and v - v == 0.0):
            return Message(seq, t, 0, (v,))
    if not isinstance(d, dict):
        raise PayloadError("not-object", f"a sample message is a JSON object, got {type(d).__name__}")
    seq = _int_field(d, "seq", 0)
    t = _int_field(d, "t", 0)
    if "values" in d and batch:
        if "value" in d:
            raise PayloadError("type", "a message has either 'value' or 'values', not both")
        dt = _int_field(d, "dt", 0)
        vals = d["values"]
        if type(vals) is not list:
            raise PayloadError("type", f"field 'values' must be a list, got {type(vals).__name__}")
        if not vals:
            raise PayloadError("range", "field 'values' is empty")
        if len(vals) > max_values:
            raise PayloadError("oversized", f"batch of {len(vals)} values exceeds {max_values}")
        if seq + len(vals) > _INT64 or t + len(vals) * dt >= _INT64:
            raise PayloadError("range", "batch runs past the 64-bit seq/t range")
        if set(map(type, vals)) == _FLOAT and math.isfinite(sum(vals)):  # floats, all finite (else the sum
            return Message(seq, t, dt, tuple(vals))                        # is not): no check one by one
        out = []
        for k, v in enumerate(vals):
            out.append(_number(v, f"values[{k}]", null))
        return Message(seq, t, dt, tuple(out))
    if "value" not in d:
        raise PayloadError("missing", "missing field 'value'" + (" (or 'values' for a batch)" if batch else ""))
    return Message(seq, t, 0, (_number(d["value"], "value", null),))


def batch_payload(seq: int, t: int, dt: int, values: Sequence[float]) -> bytes:
    """Encode a batch message (floats in shortest round-trip form).

    Examples
    --------
    >>> batch_payload(10, 0, 1000, [0.5, -1.0])
    b'{"seq":10,"t":0,"dt":1000,"values":[0.5,-1.0]}'
    """
    vals = ",".join(repr(float(v)) for v in values)
    return f'{{"seq":{int(seq)},"t":{int(t)},"dt":{int(dt)},"values":[{vals}]}}'.encode()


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
    v = float(value)  # the format of sample_payloads, for one sample without its loop (publishers)
    if v - v == 0.0:  # finite
        return f'{{"seq":{int(seq)},"t":{int(t)},"value":{v!r}}}'.encode()
    return f'{{"seq":{int(seq)},"t":{int(t)},"value":null}}'.encode()


def sample_payloads(seq: Sequence[int], t: Sequence[int], values: Sequence[float]) -> list[bytes]:
    """:func:`sample_payload` of each ``(seq[k], t[k], values[k])`` (``seq`` and ``t`` ints), in
    one loop: 0.65-0.74 us a sample, against 0.9-0.95 us for :func:`sample_payload` on each
    (a recording writes two per pair).  The two spell one format; the tests check that they
    agree on every kind of value.

    Examples
    --------
    >>> sample_payloads([1, 2], [10, 20], [0.5, float("nan")])
    [b'{"seq":1,"t":10,"value":0.5}', b'{"seq":2,"t":20,"value":null}']
    """
    return [f'{{"seq":{s},"t":{ts},"value":{v!r}}}'.encode() if v - v == 0.0 else  # finite
            f'{{"seq":{s},"t":{ts},"value":null}}'.encode() for s, ts, v in zip(seq, t, map(float, values))]


#: the encoded shared fields of recent published maximisers (id of Estimate.model_key -> ((key,
#: counters), the message's chunks between n, error, seq and t))
_MODEL_FIELDS = ("a", "b", "gamma", "se_a", "se_b", "se_gamma")
_FRAGMENTS: "OrderedDict[int, tuple[tuple[object, tuple[Any, ...]], tuple[str, ...]]]" = OrderedDict()
_FRAGMENTS_MAX = 256


def _json_number(x: float) -> str:
    return repr(x) if math.isfinite(x) else "null"


def estimate_payload(estimate: Any, seq: int, t: int) -> bytes:
    """``encode(estimate_message(estimate, seq, t))``, the same bytes, with the fields of an
    :class:`~online_wiener.recursive.Estimate` that one published maximiser
    (:attr:`~online_wiener.recursive.Estimate.model_key`) and its counters share encoded once:
    what a publisher of every sample's estimate pays per message is then ``n``, ``error``,
    ``seq`` and ``t``.

    Examples
    --------
    >>> from online_wiener.recursive import OnlineIdentifier
    >>> est = OnlineIdentifier(1, 1, 2).update(0.5, 0.1)
    >>> estimate_payload(est, 7, 7000) == encode(estimate_message(est, 7, 7000))
    True
    """
    key = estimate.model_key if isinstance(estimate, Estimate) else None
    if key is None:
        return encode(estimate_message(estimate, seq, t))
    e = estimate
    # the fields every estimate of one published maximiser with the same counters shares, encoded
    # once: a publisher of every sample's estimate then pays for n, error, seq and t
    same = (e.delay, e.projections, e.rejected, e.resets, e.sigma2, e.stage)
    cached = _FRAGMENTS.get(id(key))
    if cached is None or cached[0][0] is not key or cached[0][1] != same:
        d = e.to_dict()
        f = {k: _ENCODER.encode(d[k]) for k in _MODEL_FIELDS}
        chunks = (f'{{"a":{f["a"]},"b":{f["b"]},"delay":{int(e.delay)},"error":',
                  f',"gamma":{f["gamma"]},"n":',
                  f',"projections":{int(e.projections)},"rejected":{int(e.rejected)},"resets":{int(e.resets)},'
                  f'"se_a":{f["se_a"]},"se_b":{f["se_b"]},"se_gamma":{f["se_gamma"]},"seq":',
                  f',"sigma2":{_json_number(e.sigma2)},"stage":{_ENCODER.encode(e.stage)},"t":')
        cached = ((key, same), chunks)
        _FRAGMENTS[id(key)] = cached
        if len(_FRAGMENTS) > _FRAGMENTS_MAX:
            _FRAGMENTS.popitem(last=False)
    c = cached[1]
    return f'{c[0]}{_json_number(e.error)}{c[1]}{int(e.n)}{c[2]}{int(seq)}{c[3]}{int(t)}}}'.encode()


def estimate_message(estimate: Any, seq: int, t: int, search: Any = None) -> dict[str, Any]:
    """The estimate message: ``{"seq": seq, "t": t}`` plus ``estimate.to_dict()``.

    ``estimate`` is an ``Estimate`` (anything with ``to_dict()``) or a mapping of
    the same fields; ``seq`` and ``t`` given here take precedence.  The values
    are cleaned (non-finite -> ``None``, numpy -> plain Python).  ``search``, a
    :class:`~online_wiener.online.delay_search.DelayChoice` (``serve --delay auto``),
    merges its :meth:`~online_wiener.online.delay_search.DelayChoice.estimate_fields`
    over the estimate's: the reported delay, its model once it has one, the ``delay_*`` fields.

    Examples
    --------
    >>> m = estimate_message({"n": 10, "stage": "ls", "a": [0.1], "b": [0.2], "gamma": [0.0, 1.0],
    ...                       "sigma2": float("nan")}, seq=9, t=9000000)
    >>> m["seq"], m["n"], m["sigma2"]
    (9, 10, None)
    """
    if isinstance(estimate, Estimate):
        msg = estimate.to_dict()  # plain JSON values already (None for non-finite)
    else:
        msg = jsonable(estimate.to_dict() if hasattr(estimate, "to_dict") else dict(estimate))
    if search is not None:
        msg.update(jsonable(search.estimate_fields()))
    msg["seq"] = int(seq)
    msg["t"] = int(t)
    return msg
