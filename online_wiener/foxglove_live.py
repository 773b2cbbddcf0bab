"""Live view in Foxglove: a Foxglove WebSocket server with the channels of each plant.

:class:`FoxgloveLive` runs a WebSocket server of the Foxglove SDK (``foxglove-sdk``)
bound to ``127.0.0.1`` unless told otherwise (:func:`parse_address`: ``HOST:PORT``,
``:PORT`` or ``PORT``; port 0 picks a free port, :attr:`FoxgloveLive.port` tells
which).  Each plant gets four channels, JSON-encoded with the project's JSON
schemas (:mod:`online_wiener.mcap_io`), on the topics of the Zenoh keys with a
leading slash:

======================================  ===========================  ==================
topic                                   schema                       log time
======================================  ===========================  ==================
``/<prefix>/<plant>/u``, ``.../y``      ``online_wiener.Sample``     the sample's ``t``
``/<prefix>/<plant>/estimate``          ``online_wiener.Estimate``   the estimate's ``t``
``/<prefix>/<plant>/model``             ``online_wiener.Model``      the model's ``t``
======================================  ===========================  ==================

The messages are flat (numbers and arrays of numbers), so Foxglove plots message
paths such as ``/wiener/line1/estimate.gamma[2]`` or ``/wiener/line1/y.value``;
a non-finite number is ``null``, as in the recordings.  Log time is the sample
time, so Foxglove's timeline is the plant's clock.

The server has its own :class:`foxglove.Context`: channels of two servers in one
process never mix, and nothing goes to Foxglove's global context.  It never
blocks the caller: a client that reads too slowly loses its oldest messages
(the SDK's per-client backlog).
"""

from __future__ import annotations

import re
from typing import Any, Mapping

import foxglove
from foxglove import Channel, Context, Schema

from .errors import ConfigError, DataError
from .mcap_io import (
    DEFAULT_PREFIX,
    ESTIMATE_SCHEMA,
    ESTIMATE_SCHEMA_NAME,
    MODEL_SCHEMA,
    MODEL_SCHEMA_NAME,
    SAMPLE_SCHEMA,
    SAMPLE_SCHEMA_NAME,
    SCHEMA_ENCODING,
    encode,
    topic,
)

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "CHANNEL_KINDS", "parse_address", "foxglove_topic", "FoxgloveLive"]

DEFAULT_HOST = "127.0.0.1"
#: Foxglove's usual WebSocket port.
DEFAULT_PORT = 8765
_SCHEMAS = {"u": (SAMPLE_SCHEMA_NAME, SAMPLE_SCHEMA), "y": (SAMPLE_SCHEMA_NAME, SAMPLE_SCHEMA),
            "estimate": (ESTIMATE_SCHEMA_NAME, ESTIMATE_SCHEMA), "model": (MODEL_SCHEMA_NAME, MODEL_SCHEMA)}
#: The channels of a plant.
CHANNEL_KINDS = tuple(_SCHEMAS)
_ADDRESS_RE = re.compile(r"^(?:(?P<host>\[[0-9A-Fa-f:.]+\]|[^:\[\]]*):)?(?P<port>\d{1,5})$")


def parse_address(spec: str | None) -> tuple[str, int]:
    """``(host, port)`` from ``HOST:PORT``, ``:PORT`` or ``PORT`` (host 127.0.0.1); ``None`` is the default.

    Raises
    ------
    ConfigError
        For anything else, or a port above 65535.

    Examples
    --------
    >>> parse_address("127.0.0.1:8766"), parse_address(":0"), parse_address("9000"), parse_address(None)
    (('127.0.0.1', 8766), ('127.0.0.1', 0), ('127.0.0.1', 9000), ('127.0.0.1', 8765))
    >>> parse_address("[::1]:8765")
    ('::1', 8765)
    """
    if spec is None:
        return DEFAULT_HOST, DEFAULT_PORT
    m = _ADDRESS_RE.match(str(spec).strip())
    if m is None or int(m["port"]) > 65535:
        raise ConfigError(f"invalid Foxglove address {spec!r} (expected HOST:PORT, e.g. 127.0.0.1:8765)")
    host = (m["host"] or DEFAULT_HOST).strip("[]")
    return host, int(m["port"])


def foxglove_topic(prefix: str, plant: str, kind: str) -> str:
    """The Foxglove topic of ``kind`` (u, y, estimate, model): the Zenoh key with a leading slash.

    Examples
    --------
    >>> foxglove_topic("wiener", "line1", "estimate")
    '/wiener/line1/estimate'
    """
    if kind not in _SCHEMAS:
        raise DataError(f"unknown Foxglove channel {kind!r} (expected one of {', '.join(CHANNEL_KINDS)})")
    topic(prefix, plant, "estimate")  # checks the plant name
    return f"/{prefix}/{plant}/{kind}"


class FoxgloveLive:
    """A Foxglove WebSocket server with u, y, estimate and model channels per plant.

    Parameters
    ----------
    address
        ``HOST:PORT`` (see :func:`parse_address`); default ``127.0.0.1:8765``.
    prefix
        Key prefix of the topics (default ``wiener``).
    name
        Server name shown by Foxglove.

    Raises
    ------
    ConfigError
        When the address is invalid or the server cannot listen on it (port in use...).

    Examples
    --------
    >>> with FoxgloveLive("127.0.0.1:0") as live:
    ...     live.log("line1", "estimate", {"seq": 9, "t": 9000, "n": 10, "stage": "ls",
    ...                                    "a": [0.5], "b": [1.0], "gamma": [0.0, 1.0]})
    ...     live.port > 0, live.topics()
    (True, ['/wiener/line1/estimate'])
    """

    def __init__(self, address: str | None = None, *, prefix: str = DEFAULT_PREFIX,
                 name: str = "online-wiener") -> None:
        self.host, port = parse_address(address)
        self.prefix = prefix
        self._context = Context()
        self._channels: dict[tuple[str, str], Channel] = {}
        self._schemas = {kind: Schema(name=n, encoding=SCHEMA_ENCODING, data=encode(s))
                         for kind, (n, s) in _SCHEMAS.items()}
        try:
            self._server: Any = foxglove.start_server(name=name, host=self.host, port=port, context=self._context)
        except Exception as exc:
            raise ConfigError(f"cannot start the Foxglove server on {self.host}:{port}: "
                              f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
        self.port: int = int(self._server.port)

    def _channel(self, plant: str, kind: str) -> Channel:
        ch = self._channels.get((plant, kind))
        if ch is None:
            if self._server is None:
                raise ConfigError("the Foxglove server is stopped")
            ch = Channel(foxglove_topic(self.prefix, plant, kind), schema=self._schemas[kind],
                         message_encoding="json", context=self._context)
            self._channels[(plant, kind)] = ch
        return ch

    def add_plant(self, plant: str) -> None:
        """Advertise the four channels of ``plant`` now (they are otherwise created by the first :meth:`log`)."""
        for kind in CHANNEL_KINDS:
            self._channel(plant, kind)

    def topics(self) -> list[str]:
        """The topics advertised so far, sorted."""
        return sorted(ch.topic() for ch in self._channels.values())

    def subscribed(self, plant: str, kind: str) -> bool:
        """Whether a client subscribes to the channel (a caller may skip building its messages)."""
        ch = self._channels.get((plant, kind))
        return ch is not None and ch.has_sinks()

    def log(self, plant: str, kind: str, msg: Mapping[str, Any], t: int | None = None) -> None:
        """Send one message of ``kind`` (u, y, estimate, model) of ``plant``.

        ``msg`` is the contract's message (sample, estimate or model JSON); its
        log time is ``t`` if given, else ``msg["t"]`` (the sample time, ns).  The
        message is encoded only while a client subscribes to the channel.

        Raises
        ------
        DataError
            For an unknown kind, a bad plant name or a message without a time.
        ConfigError
            After :meth:`close`.
        """
        ch = self._channel(plant, kind)
        log_time = msg.get("t") if t is None else t
        if type(log_time) is not int or log_time < 0:
            raise DataError(f"a {kind} message for Foxglove needs its sample time t (ns), got {log_time!r}")
        if ch.has_sinks():  # nobody subscribed: nothing to encode
            ch.log(encode(msg), log_time=log_time)

    def log_sample(self, plant: str, kind: str, seq: int, t: int, value: float) -> None:
        """Send the sample ``{"seq", "t", "value"}`` of u or y (resampled) at log time ``t``."""
        if kind not in ("u", "y"):
            raise DataError(f"a sample is u or y, got {kind!r}")
        self.log(plant, kind, {"seq": int(seq), "t": int(t), "value": float(value)})

    def close(self) -> None:
        """Close the channels and stop the server (idempotent)."""
        server, self._server = self._server, None
        channels, self._channels = list(self._channels.values()), {}
        for ch in channels:
            ch.close()
        if server is not None:
            server.stop()

    def __enter__(self) -> "FoxgloveLive":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
