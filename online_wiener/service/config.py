"""Configuration of the identifier service: :class:`ServiceConfig`, the JSON5 file, the budgets."""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field, fields
from typing import Any

import zenoh

from ..contract import DEFAULT_PREFIX, MAX_PAYLOAD_BYTES, check_orders, check_pattern, check_prefix, shorten
from ..errors import ConfigError, DataError
from ..recursive import Options
from ..replay import check_delay_range, new_delay_search
from ..foxglove_live import parse_address
from ..rmw_zenoh import domain_id
from ..ros2_msg import estimate_topic
from ..transport import zenoh_config
from .timed import StreamSpec, parse_hold

__all__ = ["ServiceConfig", "load_config_file", "config_from_file", "DEFAULT_ORDERS"]

DEFAULT_ORDERS = (2, 2, 5)

#: Upper bounds of the integer options (beyond them a channel or a buffer could not be allocated).
_INT_LIMITS = {"every": 1 << 20, "queue": 1 << 20, "window": 1 << 22, "max_plants": 1 << 16,
               "max_payload": 64 << 20, "queue_mb": 1 << 16}


@dataclass
class ServiceConfig:
    """Configuration of :class:`~online_wiener.service.IdentifierService`.

    Attributes
    ----------
    prefix : str
        Key prefix (default ``wiener``).
    plants : list of str
        Plant names or key-expression chunks (``*``, ``p1$*``...), one Zenoh
        key chunk each; the service owns ``<prefix>/<plant>/...`` for each.
        A pattern runs one identifier per plant seen.
    orders : (na, nb, r)
        Orders of the identifier (default (2, 2, 5), the paper system).
    every : int
        Publish an estimate every ``every`` samples (default 10).
    options : dict
        :class:`~online_wiener.recursive.OnlineIdentifier` options.
    record : str or None
        Directory of the MCAP recordings (``None``: no recording).
    rotate_mb, rotate_s : float
        Start a new recording file after this many MB or seconds.
    rotate_min_s : float
        Shortest time between two rotations (default 5 s): a source that
        restarts its numbering more often is not recorded until the next
        rotation (counted in ``unrecorded``).
    queue : int
        Capacity (messages) of each receive channel (one per stream and plant pattern).
    queue_mb : float
        Memory budget (MiB) of the two receive channels (u and y) of each
        plant pattern (default 8704: 4096 messages of the largest size in
        each): a channel holds at most ``queue_mb / (2 max_message)``
        messages (see :attr:`queue_bytes`).
    window : int
        Reorder window (samples) of the u/y alignment.
    max_wait : float
        Seconds a missing sample may hold back later ones before it counts as lost.
    max_plants : int
        Largest number of plants one service identifies (more are refused and counted).
    plant_idle : float
        Seconds without a message after which a plant is released (its
        identifier, buffers, publisher and token; default 3600).
    max_payload : int
        Largest accepted message (bytes).  Messages up to ``max_payload`` +
        64 KiB (:attr:`max_message`) reach the receive channels (the larger of
        them are counted as ``oversized``); Zenoh drops larger ones at the link
        (``transport/link/rx/max_message_size``) before they take any memory
        of the service.
    zenoh : dict
        Zenoh configuration passthrough (mode, endpoints, TLS, access control...).
    mode, connect, listen
        Override the Zenoh mode and endpoints (see :func:`~online_wiener.transport.zenoh_config`).
    metadata : dict
        Extra entries of the recordings' ``online-wiener`` metadata (e.g. ``truth``).
    u, y : str or None
        Live streams of other programs (:mod:`.timed`): ``ros2:/topic.field`` or
        ``KEYEXPR.field``; both or neither.  They need one plant name and ``period``.
    period : float or None
        Grid period in seconds of the streams paired by time.
    ros_domain : int or None
        ROS 2 domain id (default ``ROS_DOMAIN_ID``, else 0).
    msg_files : list of str
        ``.msg`` definitions of custom ROS 2 types (``<package>/msg/<Type>.msg``).
    hold : str or float
        The oldest command in force: ``auto``, ``inf`` or seconds (:mod:`.timed`).
    ros2_out : bool
        Publish every estimate also as a ROS 2 ``WienerEstimate`` on ``/<plant>/wiener_estimate``.
    foxglove : str or None
        ``HOST:PORT`` of a Foxglove WebSocket server with the plants' channels (``None``: off).
    delay_search : [lo, hi] or None
        The online delay search (``--delay auto LO HI``): one candidate per delay ``lo..hi`` next to
        each plant's identifier (:class:`~online_wiener.online.delay_search.DelaySearch`); the
        identifier runs with the ``delay`` option (default ``lo``), which is the delay reported first.
    zenoh_cfg : list of str
        ``KEY:VALUE`` Zenoh settings applied last (``--cfg``, as the zenoh examples:
        ``config.insert_json5(KEY, VALUE)``).
    """

    prefix: str = DEFAULT_PREFIX
    plants: list[str] = field(default_factory=lambda: ["*"])
    orders: tuple[int, int, int] = DEFAULT_ORDERS
    every: int = 10
    options: dict[str, Any] = field(default_factory=dict)
    record: str | None = None
    rotate_mb: float = 256.0
    rotate_s: float = 3600.0
    rotate_min_s: float = 5.0
    queue: int = 65536
    queue_mb: float = 8704.0
    window: int = 16384
    max_wait: float = 0.5
    max_plants: int = 1024
    plant_idle: float = 3600.0
    max_payload: int = MAX_PAYLOAD_BYTES
    zenoh: dict[str, Any] = field(default_factory=dict)
    mode: str | None = None
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)
    u: str | None = None
    y: str | None = None
    period: float | None = None
    ros_domain: int | None = None
    msg_files: list[str] = field(default_factory=list)
    hold: Any = "auto"
    ros2_out: bool = False
    foxglove: str | None = None
    zenoh_cfg: list[str] = field(default_factory=list)
    delay_search: list[int] | None = None

    #: keys of the ``service`` section of a configuration file
    FILE_KEYS = ("prefix", "plants", "plant", "orders", "every", "record", "rotate_mb", "rotate_s", "rotate_min_s",
                 "queue", "queue_mb", "window", "max_wait", "max_plants", "plant_idle", "max_payload",
                 "u", "y", "period", "ros_domain", "msg_files", "hold", "ros2_out", "foxglove",
                 "delay_search")

    def validate(self) -> "ServiceConfig":
        """Check every field; raise :class:`ConfigError` with one line otherwise; return self."""
        try:
            check_prefix(self.prefix)
            if isinstance(self.plants, str):
                self.plants = [self.plants]
            if not isinstance(self.plants, list):
                raise DataError(f"invalid plant (a {type(self.plants).__name__}): a name, a pattern or a list of them")
            if not self.plants:
                raise DataError("no plant given (use a name or '*')")
            for p in self.plants:
                check_pattern(p)
            self.orders = check_orders(list(self.orders) if isinstance(self.orders, tuple) else self.orders)
        except DataError as exc:
            raise ConfigError(str(exc)) from None
        if len(self.plants) > 64:
            raise ConfigError(f"at most 64 plant patterns, got {len(self.plants)}")
        for name, top in _INT_LIMITS.items():
            v = getattr(self, name)
            if name == "queue_mb":
                continue
            if type(v) is not int or not 1 <= v <= top:
                raise ConfigError(f"{name} must be an integer in 1..{top}, got {shorten(str(v), 30)}")
        for name in ("rotate_mb", "rotate_s", "rotate_min_s", "max_wait", "plant_idle", "queue_mb"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0 \
                    or (v == 0 and name not in ("max_wait", "rotate_min_s")) or v > 1e12:
                raise ConfigError(f"{name} must be a finite number > 0, got {shorten(str(v), 30)}")
        if self.record is not None and (not isinstance(self.record, str) or not self.record):
            raise ConfigError(f"record must be a directory name, got {shorten(str(self.record), 30)}")
        if not isinstance(self.options, dict):
            raise ConfigError("identifier options must be an object")
        if not isinstance(self.zenoh, dict):
            raise ConfigError("the zenoh section must be an object")
        Options.from_dict(self.options)  # raises ConfigError for a bad option
        if self.delay_search is not None:
            lo, _ = check_delay_range(self.delay_search)
            self.delay_search = list(check_delay_range(self.delay_search))
            self.options = {**self.options, "delay": self.options.get("delay", lo)}
            new_delay_search(self.orders, self.delay_search, self.options)  # a start outside the range
        self._validate_interop()
        if not isinstance(self.zenoh_cfg, list) or not all(isinstance(c, str) for c in self.zenoh_cfg):
            raise ConfigError("--cfg takes KEY:VALUE strings")
        self.zenoh_config()  # raises ConfigError for a bad zenoh section or --cfg
        return self

    @property
    def timed(self) -> bool:
        """Whether the service takes u and y from two live streams paired by time (``--u``/``--y``)."""
        return self.u is not None

    @property
    def domain(self) -> int:
        """The ROS 2 domain id (``ros_domain``, else ``ROS_DOMAIN_ID``, else 0)."""
        return domain_id(self.ros_domain)

    def _validate_interop(self) -> None:
        if (self.u is None) != (self.y is None):
            raise ConfigError("--u and --y go together (give both streams or neither)")
        self.hold = parse_hold(self.hold)
        if not isinstance(self.msg_files, list) or not all(isinstance(m, str) for m in self.msg_files):
            raise ConfigError("msg_files must be a list of .msg file names")
        self.domain  # noqa: B018  (raises ConfigError for a bad domain)
        if self.foxglove is not None:
            parse_address(self.foxglove)
        if self.ros2_out:
            for p in self.plants:
                if not any(c in p for c in "*$"):
                    try:
                        estimate_topic(p)
                    except DataError as exc:
                        raise ConfigError(f"--ros2-out: {exc}") from None
        if not self.timed:
            if self.period is not None:
                raise ConfigError("--period is for streams paired by time (--u, --y)")
            return
        if len(self.plants) != 1 or any(c in self.plants[0] for c in "*$"):
            raise ConfigError("--u/--y need one plant name (--plant NAME) for the output keys")
        if self.period is None:
            raise ConfigError("--u/--y need the grid period (--period S)")
        if (not isinstance(self.period, (int, float)) or isinstance(self.period, bool)
                or not math.isfinite(self.period) or not 1e-9 < self.period <= 1e6):
            raise ConfigError(f"--period must be a number of seconds in (1e-9, 1e6], got {shorten(str(self.period), 30)}")
        for spec in (self.u, self.y):
            StreamSpec.parse(spec, self.domain)

    @property
    def max_message(self) -> int:
        """The largest message the service's Zenoh session receives (bytes)."""
        return self.max_payload + (64 << 10)

    @property
    def capacity(self) -> int:
        """Messages each receive channel holds: ``queue``, within the ``queue_mb`` budget."""
        fit = int(self.queue_mb * (1 << 20)) // (2 * self.max_message)
        return max(1, min(self.queue, fit))

    @property
    def queue_bytes(self) -> int:
        """The most the receive channels can hold: channels x capacity x largest message (bytes)."""
        return 2 * len(self.plants) * self.capacity * self.max_message

    def zenoh_config(self) -> Any:
        """The :class:`zenoh.Config` of the service (safe defaults, see ``transport.zenoh_config``).

        Unless the ``zenoh`` section sets it, ``transport/link/rx/max_message_size``
        is :attr:`max_message`: a larger message is dropped by Zenoh before it
        takes any memory of the service.
        """
        base = copy.deepcopy(self.zenoh)
        try:
            rx = base.setdefault("transport", {}).setdefault("link", {}).setdefault("rx", {})
            rx.setdefault("max_message_size", self.max_message)
        except AttributeError:  # not an object: zenoh_config reports it
            pass
        zc = zenoh_config(base, mode=self.mode, connect=self.connect or None, listen=self.listen or None)
        for item in self.zenoh_cfg:
            k, sep, value = item.partition(":")
            if not sep or not k.strip():
                raise ConfigError(f"--cfg {shorten(item, 60)}: expected KEY:VALUE, e.g. 'mode:\"peer\"'")
            try:
                zc.insert_json5(k.strip(), value)
            except Exception as exc:
                raise ConfigError(f"--cfg {shorten(item, 60)}: {' '.join(str(exc).split())[:120]}") from None
        return zc


_MAX_NESTING = 64
#: The sections of a service configuration file; in a plain Zenoh configuration file, ours are in OUR_SECTION.
SECTIONS = ("zenoh", "service", "identifier")
OUR_SECTION = "online_wiener"


def _nesting(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` outside strings and comments of a JSON5 text.

    Examples
    --------
    >>> _nesting('{a: [1, {b: "[[["}], c: 2}')
    3
    """
    depth = top = 0
    quote = ""
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if quote:
            if c == "\\":
                i += 1
            elif c == quote:
                quote = ""
        elif c in "\"'":
            quote = c
        elif c == "/" and text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif c == "/" and text.startswith("/*", i):
            j = text.find("*/", i + 2)
            i = n if j < 0 else j + 1
        elif c in "[{":
            depth += 1
            top = max(top, depth)
        elif c in "]}":
            depth -= 1
        i += 1
    return top


def load_config_file(path: str) -> dict[str, Any]:
    """Read a JSON5 service configuration file into ``{"zenoh", "service", "identifier"}`` dicts.

    The file is an object with up to three sections::

        {
          zenoh: { mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] } },
          service: { prefix: "wiener", plant: "*", orders: [2, 2, 5], every: 10,
                     record: "recordings/live", rotate_mb: 256, rotate_s: 3600 },
          identifier: { forgetting: 1.0, iv_start: 200 },
        }

    ``zenoh`` is passed to Zenoh as it is (any Zenoh configuration key).  The
    file is parsed with Zenoh's own JSON5 parser.
    """
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read(16 << 20)
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    if _nesting(text) > _MAX_NESTING:  # Zenoh's JSON5 parser overflows its stack on deep nesting
        raise ConfigError(f"{path}: invalid JSON5 (nested more than {_MAX_NESTING} levels)")
    head = "{plugins: {online_wiener: "
    try:
        # Zenoh's parser keeps any JSON under "plugins": use it as the JSON5 reader.
        doc = json.loads(zenoh.Config.from_json5(head + text + "\n}}").get_json("plugins/online_wiener"))
    except RecursionError:
        raise ConfigError(f"{path}: invalid JSON5 (nested too deeply)") from None
    except Exception as exc:
        msg = str(exc)
        where = ""
        for line in msg.splitlines():
            line = line.strip()
            if line.startswith("-->"):
                try:
                    ln, col = (int(v) for v in line[3:].strip().split(":"))
                    where = f" at line {ln}, column {col - len(head) if ln == 1 else col}"
                except ValueError:
                    pass
        detail = [s.strip(" =")[:200] for s in msg.splitlines() if s.strip().startswith("=")]
        raise ConfigError(f"{path}: invalid JSON5{where}" + (f": {detail[0]}" if detail else "")) from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: the configuration must be a JSON5 object")
    if not set(doc) <= set(SECTIONS):  # a plain Zenoh configuration, our options in its online_wiener section
        ours = doc.pop(OUR_SECTION, None) or {}
        if not isinstance(ours, dict):
            raise ConfigError(f"{path}: section {OUR_SECTION!r} must be an object")
        unknown = sorted(set(ours) - {"service", "identifier"})
        if unknown:
            raise ConfigError(f"{path}: unknown section(s) {shorten(', '.join(unknown), 80)} in {OUR_SECTION} "
                              "(expected service, identifier)")
        try:
            zenoh.Config.from_json5(json.dumps(doc))
        except Exception as exc:
            unknown = sorted(set(doc) - set(SECTIONS))
            raise ConfigError(f"{path}: unknown section(s) {shorten(', '.join(unknown), 80)} (expected zenoh, service, "
                              f"identifier), and not a Zenoh configuration either: "
                              f"{' '.join(str(exc).split())[:160]}") from None
        doc = {"zenoh": doc, **ours}
    out = {k: doc.get(k) or {} for k in SECTIONS}
    for k, v in out.items():
        if not isinstance(v, dict):
            raise ConfigError(f"{path}: section {k!r} must be an object")
    bad = sorted(set(out["service"]) - set(ServiceConfig.FILE_KEYS))
    if bad:
        raise ConfigError(f"{path}: unknown service option(s) {shorten(', '.join(bad), 80)}")
    return out


def config_from_file(path: str | None, service_path: str | None = None, **overrides: Any) -> ServiceConfig:
    """A validated :class:`ServiceConfig` from a file (optional), a service file (optional) and overrides.

    ``path`` is a service configuration file (sections ``zenoh``, ``service``,
    ``identifier``) or a plain Zenoh configuration with our sections under
    ``online_wiener``; ``service_path`` a file with the ``service`` and
    ``identifier`` sections, over those of ``path``.  Overrides ``None`` are not given.
    """
    cfg = ServiceConfig()
    for i, p in enumerate((path, service_path)):
        if p is None:
            continue
        doc = load_config_file(p)
        if i == 1 and doc["zenoh"]:
            raise ConfigError(f"{p}: a service configuration file has the sections service and identifier only")
        svc = dict(doc["service"])
        if "plant" in svc:
            svc["plants"] = svc.pop("plant")
        for k, v in svc.items():
            setattr(cfg, k, v)
        cfg.options = {**cfg.options, **doc["identifier"]}
        if i == 0:
            cfg.zenoh = dict(doc["zenoh"])
    names = {f.name for f in fields(ServiceConfig)}
    for k, v in overrides.items():
        if k not in names:
            raise ConfigError(f"unknown service option {k!r}")
        if v is None:
            continue
        if k == "options":
            cfg.options = {**cfg.options, **v}
        else:
            setattr(cfg, k, v)
    return cfg.validate()
