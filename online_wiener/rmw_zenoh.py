"""ROS 2 over Zenoh: the key expressions, attachments and liveliness tokens of rmw_zenoh.

ROS 2 nodes running ``rmw_zenoh_cpp`` publish every message as a Zenoh sample:

**data key** (:func:`topic_key`)
    ``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/RIHS01_<hash>``: the domain id,
    the fully qualified topic name without its leading (and trailing) slash, so a
    nested topic ``/plant/cmd`` keeps its slashes and spans two key chunks
    (``0/plant/cmd/...``), the DDS-style type name and the REP 2011 type hash
    (:mod:`online_wiener.ros2_msg`).  :func:`subscription_key` replaces the hash
    chunk (and the type chunk when the type is not given) by ``*``, so a
    subscriber receives every version of a type; :func:`parse_topic_key` reads a
    received key back.
**payload**
    the CDR-encoded message (4-byte encapsulation header first), no Zenoh encoding.
**attachment** (:func:`encode_attachment`, :func:`decode_attachment`)
    33 bytes in zenoh-ext serialisation: the sequence number (``int64``,
    little-endian; a publisher's first message has 1), the source timestamp
    (``int64`` ns since the Unix epoch, the publisher's system clock), and the
    16-byte publisher gid as a sequence: its length as a LEB128 varint (one byte,
    ``0x10``) and the 16 bytes.
**liveliness tokens** (:func:`node_liveliness_key`, :func:`publisher_liveliness_key`)
    ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>``
    with kind ``NN`` for a node, and for a publisher (``MP``) or a subscription
    (``MS``) ``/<topic>/<type>/<hash>/<qos>`` appended; in the token, names have
    every ``/`` replaced by ``%`` (:func:`mangle`), so ``/plant/cmd`` is
    ``%plant%cmd`` and the root namespace ``/`` is ``%``.  The QoS chunk lists the
    policies that differ from rmw_zenoh's default profile (reliable, volatile,
    keep-last 42, infinite deadline, lifespan and lease); :data:`DEFAULT_QOS` is
    that profile.  The gid of an entity is the XXH3-128 hash of its token key,
    low 64 bits then high 64 bits, little-endian (:func:`entity_gid`).

Read from rmw_zenoh_cpp's ``liveliness_utils.cpp`` (``TopicInfo``, ``Entity``,
``mangle_name``, ``qos_to_keyexpr``), ``attachment_helpers.cpp``
(``AttachmentData::serialize_to_zbytes``), ``rmw_publisher_data.cpp`` (sequence
numbers from 1, ``get_system_time_in_ns``, congestion control ``DROP``),
``rmw_node_data.cpp``, ``type_support_common.cpp`` (``_create_type_name``) and
``qos.cpp`` (the default profile); the attachment's byte layout from zenoh-cpp's
``ext::Serializer`` (an ``int64`` as 8 little-endian bytes, a ``std::array`` as a
sequence: LEB128 length, then the elements), which zenoh-python's
``zenoh.ext.z_serialize`` writes identically.  rmw_zenoh releases built on Zenoh
before 1.0 sent a key/value attachment map instead; :func:`decode_attachment`
refuses it (:class:`AttachmentError`).

:class:`Ros2Publisher` publishes like an rmw_zenoh publisher (node and publisher
tokens, attachments, sequence numbers) on any Zenoh session; the project opens
its sessions with :func:`online_wiener.transport.zenoh_config` (no multicast
scouting, loopback unless configured otherwise).

Examples
--------
>>> topic_key(0, "/plant/cmd", "std_msgs/msg/Float64", "RIHS01_" + "ab" * 32)[:44]
'0/plant/cmd/std_msgs::msg::dds_::Float64_/RI'
>>> subscription_key(0, "/plant/cmd", "std_msgs/msg/Float64")
'0/plant/cmd/std_msgs::msg::dds_::Float64_/*'
>>> parse_topic_key("3/plant/y/geometry_msgs::msg::dds_::PointStamped_/RIHS01_" + "00" * 32)[:3]
(3, '/plant/y', 'geometry_msgs/msg/PointStamped')
>>> decode_attachment(encode_attachment(7, 1_000, bytes(range(16)))).sequence_number
7
"""

from __future__ import annotations

import itertools
import os
import re
import struct
import threading
import time
from typing import Any, Mapping, NamedTuple

import xxhash
import zenoh

from .errors import ConfigError, DataError

__all__ = [
    "ADMIN_SPACE",
    "DEFAULT_QOS",
    "GID_SIZE",
    "ATTACHMENT_SIZE",
    "Ros2KeyError",
    "AttachmentError",
    "TopicKey",
    "Attachment",
    "Received",
    "domain_id",
    "dds_type_name",
    "ros_type_name",
    "topic_key",
    "subscription_key",
    "parse_topic_key",
    "mangle",
    "demangle",
    "encode_attachment",
    "decode_attachment",
    "received",
    "node_liveliness_key",
    "publisher_liveliness_key",
    "subscription_liveliness_key",
    "entity_gid",
    "Ros2Publisher",
]

#: Admin space of rmw_zenoh's liveliness tokens.
ADMIN_SPACE = "@ros2_lv"
#: QoS chunk of a token whose profile is rmw_zenoh's default (reliable, volatile, keep last 42).
DEFAULT_QOS = "::,:,:,:,,"
#: Size of an entity gid (``RMW_GID_STORAGE_SIZE``).
GID_SIZE = 16
#: Size of an rmw_zenoh attachment: two int64, the gid's length byte and the gid.
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE

_ATTACHMENT = struct.Struct(f"<qqB{GID_SIZE}s")
_TOPIC_RE = re.compile(r"^/?[A-Za-z_][A-Za-z0-9_]*(?:/[A-Za-z_][A-Za-z0-9_]*)*/?$")
_ROS_TYPE_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg|srv|action)/([A-Za-z][A-Za-z0-9_]*)$")
_DDS_TYPE_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)::(msg|srv|action)::dds_::([A-Za-z][A-Za-z0-9_]*)_$")
_HASH_RE = re.compile(r"^RIHS01_[0-9a-f]{64}$")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_ids = itertools.count(1)


class Ros2KeyError(DataError):
    """A topic name, type name or key expression that is not rmw_zenoh's."""


class AttachmentError(DataError):
    """An attachment that is not rmw_zenoh's 33-byte (sequence, timestamp, gid) record."""


class TopicKey(NamedTuple):
    """A data key read back: domain id, topic (with its leading slash), ROS type name, type hash."""

    domain: int
    topic: str
    type_name: str
    type_hash: str


class Attachment(NamedTuple):
    """The attachment of a sample: sequence number, source timestamp (ns since the epoch), gid."""

    sequence_number: int
    source_timestamp: int
    gid: bytes


class Received(NamedTuple):
    """A received ROS 2 sample: its key, its attachment (``None`` without one) and the CDR payload."""

    key: TopicKey
    attachment: Attachment | None
    payload: bytes


# ------------------------------------------------------------------ names
def domain_id(value: int | str | None = None, env: Mapping[str, str] = os.environ) -> int:
    """The ROS 2 domain id: ``value``, else ``ROS_DOMAIN_ID``, else 0.

    Raises
    ------
    ConfigError
        For anything but an integer from 0 to 232 (the largest id ROS 2 allows).

    Examples
    --------
    >>> domain_id(None, {"ROS_DOMAIN_ID": "7"}), domain_id(3, {}), domain_id(None, {})
    (7, 3, 0)
    """
    raw = value if value is not None else env.get("ROS_DOMAIN_ID", "").strip() or 0
    try:
        d = int(raw)
    except (TypeError, ValueError):
        raise ConfigError(f"ROS 2 domain id must be an integer, got {raw!r}") from None
    if isinstance(raw, bool) or not 0 <= d <= 232:
        raise ConfigError(f"ROS 2 domain id must be 0..232, got {raw!r}")
    return d


def _topic(topic: str) -> str:
    if not isinstance(topic, str) or not _TOPIC_RE.match(topic) or topic.strip("/") == "":
        raise Ros2KeyError(f"invalid ROS 2 topic name {topic!r} (expected e.g. '/plant/cmd')")
    return topic.strip("/")


def dds_type_name(type_name: str) -> str:
    """``pkg/msg/Type`` as rmw_zenoh writes it in keys: ``pkg::msg::dds_::Type_``.

    Examples
    --------
    >>> dds_type_name("geometry_msgs/msg/PointStamped")
    'geometry_msgs::msg::dds_::PointStamped_'
    """
    m = _ROS_TYPE_RE.match(type_name) if isinstance(type_name, str) else None
    if m is None:
        raise Ros2KeyError(f"invalid ROS 2 type name {type_name!r} (expected pkg/msg/Type)")
    return f"{m[1]}::{m[2]}::dds_::{m[3]}_"


def ros_type_name(dds_name: str) -> str:
    """The inverse of :func:`dds_type_name`.

    Examples
    --------
    >>> ros_type_name("std_msgs::msg::dds_::Float64_")
    'std_msgs/msg/Float64'
    """
    m = _DDS_TYPE_RE.match(dds_name)
    if m is None:
        raise Ros2KeyError(f"not an rmw_zenoh type name: {dds_name!r}")
    return f"{m[1]}/{m[2]}/{m[3]}"


def _hash(type_hash: str) -> str:
    if not isinstance(type_hash, str) or not _HASH_RE.match(type_hash):
        raise Ros2KeyError(f"invalid type hash {type_hash!r} (expected RIHS01_ and 64 hex digits)")
    return type_hash


def topic_key(domain: int, topic: str, type_name: str, type_hash: str) -> str:
    """The data key of ``topic``: ``<domain>/<topic>/<dds type>/<type hash>``."""
    return f"{domain_id(domain)}/{_topic(topic)}/{dds_type_name(type_name)}/{_hash(type_hash)}"


def subscription_key(domain: int, topic: str, type_name: str | None = None) -> str:
    """A key expression for every message on ``topic``, whatever its type hash.

    Without ``type_name`` the type chunk is ``*`` as well.  ``*`` matches exactly
    one chunk, so a topic nested below ``topic`` is not matched.

    Examples
    --------
    >>> subscription_key(0, "/plant/y")
    '0/plant/y/*/*'
    """
    type_chunk = "*" if type_name is None else dds_type_name(type_name)
    return f"{domain_id(domain)}/{_topic(topic)}/{type_chunk}/*"


def parse_topic_key(key: str) -> TopicKey:
    """Read a data key back into (domain, topic, type, hash).

    The hash chunk is returned as it is (rmw_zenoh releases without type hashes
    write ``TypeHashNotSupported`` there).

    Raises
    ------
    Ros2KeyError
        For a key that is not an rmw_zenoh data key.
    """
    chunks = str(key).split("/")
    if len(chunks) < 4 or not chunks[0].isdigit() or not all(chunks):
        raise Ros2KeyError(f"not an rmw_zenoh data key: {key!r}")
    topic = "/" + "/".join(chunks[1:-2])
    _topic(topic)
    return TopicKey(int(chunks[0]), topic, ros_type_name(chunks[-2]), chunks[-1])


def mangle(name: str) -> str:
    """A name as one key chunk of a liveliness token: every ``/`` replaced by ``%``."""
    return name.replace("/", "%")


def demangle(chunk: str) -> str:
    """The inverse of :func:`mangle`."""
    return chunk.replace("%", "/")


# ------------------------------------------------------------- attachments
def encode_attachment(sequence_number: int, source_timestamp: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment: int64 sequence number, int64 timestamp (ns), gid length 16 and the gid.

    Raises
    ------
    AttachmentError
        For a gid that is not 16 bytes or a number outside int64.
    """
    if len(gid) != GID_SIZE:
        raise AttachmentError(f"a gid has {GID_SIZE} bytes, got {len(gid)}")
    try:
        return _ATTACHMENT.pack(sequence_number, source_timestamp, GID_SIZE, bytes(gid))
    except struct.error as exc:
        raise AttachmentError(f"attachment field out of range: {exc}") from None


def decode_attachment(data: bytes | bytearray | memoryview) -> Attachment:
    """Read an rmw_zenoh attachment.

    Raises
    ------
    AttachmentError
        When ``data`` is not 33 bytes or its gid length is not 16.
    """
    if len(data) != ATTACHMENT_SIZE:
        raise AttachmentError(f"an rmw_zenoh attachment has {ATTACHMENT_SIZE} bytes, got {len(data)}")
    seq, ts, n, gid = _ATTACHMENT.unpack(bytes(data))
    if n != GID_SIZE:
        raise AttachmentError(f"attachment gid length {n}, expected {GID_SIZE}")
    return Attachment(seq, ts, gid)


def received(sample: Any) -> Received:
    """Key, attachment and payload of a Zenoh sample published by an rmw_zenoh publisher.

    A sample without an attachment has ``attachment=None``.

    Raises
    ------
    Ros2KeyError, AttachmentError
        For a key or an attachment that is not rmw_zenoh's.
    """
    att = sample.attachment
    return Received(parse_topic_key(str(sample.key_expr)),
                    None if att is None else decode_attachment(att.to_bytes()),
                    sample.payload.to_bytes())


# ------------------------------------------------------ liveliness tokens
def _node_chunks(domain: int, zid: str, node_id: int, entity_id: int, kind: str, node: str,
                 namespace: str, enclave: str) -> str:
    if not _NAME_RE.match(node):
        raise Ros2KeyError(f"invalid ROS 2 node name {node!r}")
    if namespace != "/":
        _topic(namespace)
    if not namespace.startswith("/") or not enclave.startswith("/"):
        raise Ros2KeyError("a namespace and an enclave start with '/'")
    return (f"{ADMIN_SPACE}/{domain_id(domain)}/{zid}/{int(node_id)}/{int(entity_id)}/{kind}/"
            f"{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}")


def node_liveliness_key(domain: int, zid: str, node_id: int, node: str, namespace: str = "/",
                        enclave: str = "/") -> str:
    """The token of a node (its entity id is its node id).

    Examples
    --------
    >>> node_liveliness_key(0, "1f2e", 4, "online_wiener")
    '@ros2_lv/0/1f2e/4/4/NN/%/%/online_wiener'
    """
    return _node_chunks(domain, zid, node_id, node_id, "NN", node, namespace, enclave)


def _endpoint_key(kind: str, domain: int, zid: str, node_id: int, entity_id: int, node: str, topic: str,
                  type_name: str, type_hash: str, namespace: str, enclave: str, qos: str) -> str:
    name = "/" + _topic(topic)
    return (_node_chunks(domain, zid, node_id, entity_id, kind, node, namespace, enclave)
            + f"/{mangle(name)}/{dds_type_name(type_name)}/{_hash(type_hash)}/{qos}")


def publisher_liveliness_key(domain: int, zid: str, node_id: int, entity_id: int, node: str, topic: str,
                             type_name: str, type_hash: str, namespace: str = "/", enclave: str = "/",
                             qos: str = DEFAULT_QOS) -> str:
    """The token of a publisher on ``topic``.

    Examples
    --------
    >>> k = publisher_liveliness_key(0, "1f2e", 4, 5, "online_wiener", "/line1/wiener_estimate",
    ...                              "std_msgs/msg/Float64", "RIHS01_" + "0" * 64)
    >>> k.rsplit("/", 2)[0]
    '@ros2_lv/0/1f2e/4/5/MP/%/%/online_wiener/%line1%wiener_estimate/std_msgs::msg::dds_::Float64_'
    >>> k.rsplit("/", 1)[1]
    '::,:,:,:,,'
    """
    return _endpoint_key("MP", domain, zid, node_id, entity_id, node, topic, type_name, type_hash,
                         namespace, enclave, qos)


def subscription_liveliness_key(domain: int, zid: str, node_id: int, entity_id: int, node: str, topic: str,
                                type_name: str, type_hash: str, namespace: str = "/", enclave: str = "/",
                                qos: str = DEFAULT_QOS) -> str:
    """The token of a subscription on ``topic`` (as :func:`publisher_liveliness_key`, kind ``MS``)."""
    return _endpoint_key("MS", domain, zid, node_id, entity_id, node, topic, type_name, type_hash,
                         namespace, enclave, qos)


def entity_gid(liveliness_key: str) -> bytes:
    """The 16-byte gid rmw_zenoh gives the entity with this token: XXH3-128 of the key, little-endian."""
    return xxhash.xxh3_128(liveliness_key.encode("utf-8")).intdigest().to_bytes(GID_SIZE, "little")


# ---------------------------------------------------------------- publisher
def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class Ros2Publisher:
    """A publisher that ROS 2 nodes on rmw_zenoh see as one of theirs.

    Declares the node token, the publisher token and a Zenoh publisher on
    :func:`topic_key` (reliable, congestion control ``DROP``: rmw_zenoh's choice
    for its default profile).  :meth:`put` sends a CDR payload with the
    attachment (sequence number from 1, source timestamp, the publisher's gid).
    :meth:`close` undeclares everything (tokens first) and leaves the session open.

    Parameters
    ----------
    session
        An open Zenoh session.
    domain, topic, type_name, type_hash
        Where and what: domain id, ``/topic``, ``pkg/msg/Type``, ``RIHS01_...``.
    node, namespace
        The node the publisher belongs to in the ROS 2 graph.
    congestion_control
        ``DROP`` (rmw_zenoh's default profile, keep last) or ``BLOCK`` (what
        rmw_zenoh uses for a keep-all history: a congested link delays messages
        instead of dropping them).

    Attributes
    ----------
    key, liveliness_key, node_liveliness_key
        The data key and the two tokens.
    gid
        The publisher's gid (:func:`entity_gid` of its token), sent in every attachment.
    publisher
        The Zenoh publisher (e.g. for :func:`online_wiener.transport.wait_matching`).

    Raises
    ------
    Ros2KeyError
        For an invalid topic, type or hash (nothing is declared).
    ConfigError
        When Zenoh refuses a declaration (a closed session); what was declared is undeclared.
    """

    def __init__(self, session: Any, domain: int, topic: str, type_name: str, type_hash: str, *,
                 node: str = "online_wiener", namespace: str = "/",
                 congestion_control: Any = zenoh.CongestionControl.DROP) -> None:
        self.key = topic_key(domain, topic, type_name, type_hash)
        zid = str(session.info.zid())
        node_id, entity_id = next(_ids), next(_ids)
        self.node_liveliness_key = node_liveliness_key(domain, zid, node_id, node, namespace)
        self.liveliness_key = publisher_liveliness_key(domain, zid, node_id, entity_id, node, topic, type_name,
                                                       type_hash, namespace)
        self.gid = entity_gid(self.liveliness_key)
        self._lock = threading.Lock()
        self._seq = 1
        self._entities: list[Any] = []
        try:
            self._entities.append(session.liveliness().declare_token(self.node_liveliness_key))
            self.publisher = session.declare_publisher(
                self.key, congestion_control=congestion_control, reliability=zenoh.Reliability.RELIABLE)
            self._entities.append(self.publisher)
            self._entities.append(session.liveliness().declare_token(self.liveliness_key))
        except Exception as exc:
            self.close()
            raise ConfigError(f"cannot declare the ROS 2 publisher on {self.key}: {_first_line(exc)}") from None
        except BaseException:
            self.close()
            raise

    @property
    def sequence_number(self) -> int:
        """The sequence number the next message will carry."""
        return self._seq

    def put(self, cdr: bytes, source_timestamp_ns: int | None = None) -> Attachment:
        """Publish one CDR message; returns the attachment sent with it.

        ``source_timestamp_ns`` defaults to the system clock now (ns since the epoch).

        Raises
        ------
        ConfigError
            After :meth:`close`, or when Zenoh refuses (a closed session).
        AttachmentError
            For a timestamp outside int64.
        """
        with self._lock:
            if not self._entities:
                raise ConfigError(f"publisher on {self.key} is closed")
            ts = time.time_ns() if source_timestamp_ns is None else int(source_timestamp_ns)
            att = Attachment(self._seq, ts, self.gid)
            try:
                self.publisher.put(bytes(cdr), attachment=encode_attachment(*att))
            except zenoh.ZError as exc:
                raise ConfigError(f"cannot publish on {self.key}: {_first_line(exc)}") from None
            self._seq += 1
            return att

    def close(self) -> None:
        """Undeclare the publisher token, the publisher and the node token (idempotent)."""
        with self._lock:
            entities, self._entities = self._entities, []
        for ent in reversed(entities):
            try:
                ent.undeclare()
            except Exception:
                pass

    def __enter__(self) -> "Ros2Publisher":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
