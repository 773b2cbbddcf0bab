"""rmw_zenoh conventions: keys, attachments and tokens, and a ROS 2 publisher on real Zenoh sessions."""

from __future__ import annotations

import time

import pytest
import zenoh
import zenoh.ext as zext
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from online_wiener import OnlineIdentifier
from online_wiener.errors import ConfigError, OnlineWienerError
from online_wiener.mcap_io import estimate_message
from online_wiener.ros2_msg import WIENER_ESTIMATE, WIENER_ESTIMATE_HASH, WIENER_ESTIMATE_MSG, estimate_cdr, estimate_topic
from online_wiener.systems import generate, paper_system
from online_wiener.rmw_zenoh import (
    ATTACHMENT_SIZE,
    DEFAULT_QOS,
    AttachmentError,
    Ros2KeyError,
    Ros2Publisher,
    TopicKey,
    decode_attachment,
    demangle,
    domain_id,
    encode_attachment,
    entity_gid,
    node_liveliness_key,
    parse_topic_key,
    publisher_liveliness_key,
    received,
    subscription_key,
    subscription_liveliness_key,
    topic_key,
)
from online_wiener.transport import (
    close_session,
    free_port,
    loopback_endpoint,
    open_router,
    open_session,
    wait_matching,
    zenoh_config,
)

# Type hashes as ROS 2 computes them (`ros2 topic info -v`).
FLOAT64 = "std_msgs/msg/Float64"
FLOAT64_HASH = "RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
POINT_STAMPED_HASH = "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897"
STORE = get_typestore(Stores.ROS2_JAZZY)
STORE.register(get_types_from_msg(WIENER_ESTIMATE_MSG, WIENER_ESTIMATE))


# ------------------------------------------------------------------- keys
def test_topic_key_is_the_issue_example():
    assert topic_key(0, "/plant/cmd", FLOAT64, FLOAT64_HASH) == (
        "0/plant/cmd/std_msgs::msg::dds_::Float64_/" + FLOAT64_HASH)
    assert topic_key(12, "chatter", "std_msgs/msg/String", FLOAT64_HASH).startswith(
        "12/chatter/std_msgs::msg::dds_::String_/RIHS01_")


def test_parse_topic_key_round_trips_and_reads_old_hash_chunks():
    key = topic_key(5, "/a/b/c", POINT_STAMPED, POINT_STAMPED_HASH)
    assert parse_topic_key(key) == TopicKey(5, "/a/b/c", POINT_STAMPED, POINT_STAMPED_HASH)
    old = parse_topic_key("0/chatter/std_msgs::msg::dds_::String_/TypeHashNotSupported")
    assert old == TopicKey(0, "/chatter", "std_msgs/msg/String", "TypeHashNotSupported")


@pytest.mark.parametrize("key", ["", "0/chatter", "x/chatter/std_msgs::msg::dds_::String_/H",
                                 "0/chatter/std_msgs/msg/String/H", "0//std_msgs::msg::dds_::String_/H",
                                 "0/chatter/std_msgs::msg::dds_::String/H", "@ros2_lv/0/x/y/z"])
def test_parse_topic_key_rejects_other_keys(key):
    with pytest.raises(Ros2KeyError):
        parse_topic_key(key)


@pytest.mark.parametrize("args", [(0, "", FLOAT64, FLOAT64_HASH), (0, "/a//b", FLOAT64, FLOAT64_HASH),
                                  (0, "/1a", FLOAT64, FLOAT64_HASH), (0, "/a b", FLOAT64, FLOAT64_HASH),
                                  (0, "/a/*", FLOAT64, FLOAT64_HASH), (0, "/a", "std_msgs/Float64", FLOAT64_HASH),
                                  (0, "/a", FLOAT64, "RIHS01_xyz"), (0, "/a", FLOAT64, FLOAT64_HASH.upper())])
def test_topic_key_rejects_bad_names(args):
    with pytest.raises(Ros2KeyError):
        topic_key(*args)


def test_subscription_key_matches_every_hash_and_no_nested_topic():
    other_hash = "RIHS01_" + "1" * 64
    pinned = zenoh.KeyExpr(subscription_key(0, "/plant/cmd", FLOAT64))
    free = zenoh.KeyExpr(subscription_key(0, "/plant/cmd"))
    for h in (FLOAT64_HASH, other_hash):
        key = zenoh.KeyExpr(topic_key(0, "/plant/cmd", FLOAT64, h))
        assert pinned.includes(key) and free.includes(key)
    for key in (topic_key(0, "/plant/cmd/x", FLOAT64, FLOAT64_HASH), topic_key(1, "/plant/cmd", FLOAT64, FLOAT64_HASH),
                topic_key(0, "/plant", FLOAT64, FLOAT64_HASH)):
        assert not free.intersects(zenoh.KeyExpr(key))
    assert not pinned.intersects(zenoh.KeyExpr(topic_key(0, "/plant/cmd", POINT_STAMPED, POINT_STAMPED_HASH)))


def test_domain_id_from_value_environment_or_zero():
    assert domain_id(None, {"ROS_DOMAIN_ID": " 42 "}) == 42
    assert domain_id("0", {"ROS_DOMAIN_ID": "9"}) == 0
    for bad in ("x", -1, 233, "1.5", True):
        with pytest.raises(ConfigError):
            domain_id(bad, {})


# ------------------------------------------------------------- attachment
def test_attachment_is_zenoh_ext_serialisation_of_int64_int64_and_16_bytes():
    gid = bytes(range(0xE0, 0xF0))
    ours = encode_attachment(42, 1_765_000_000_123_456_789, gid)
    ref = zext.z_serialize((zext.Int64(42), zext.Int64(1_765_000_000_123_456_789), gid)).to_bytes()
    assert ours == ref and len(ours) == ATTACHMENT_SIZE == 33
    neg = zext.z_serialize((zext.Int64(-(1 << 63)), zext.Int64((1 << 63) - 1), bytes(16)))
    assert decode_attachment(neg.to_bytes()) == (-(1 << 63), (1 << 63) - 1, bytes(16))
    seq, ts, g = zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], zenoh.ZBytes(ours))
    assert (seq, ts, g) == (42, 1_765_000_000_123_456_789, gid)


def test_bad_attachments_are_one_error():
    good = encode_attachment(1, 2, bytes(16))
    for bad in (b"", good[:-1], good + b"\x00", good[:16] + b"\x0f" + good[17:]):
        with pytest.raises(AttachmentError):
            decode_attachment(bad)
    with pytest.raises(AttachmentError):
        encode_attachment(1, 2, bytes(15))
    with pytest.raises(AttachmentError):
        encode_attachment(1 << 63, 2, bytes(16))
    assert issubclass(AttachmentError, OnlineWienerError)


# ------------------------------------------------------------------ tokens
def test_liveliness_keys_have_rmw_zenohs_chunks():
    node = node_liveliness_key(0, "aabb", 3, "wiener", namespace="/lab/cell")
    assert node.split("/") == ["@ros2_lv", "0", "aabb", "3", "3", "NN", "%", "%lab%cell", "wiener"]
    pub = publisher_liveliness_key(7, "aabb", 3, 4, "wiener", "/line1/wiener_estimate", FLOAT64, FLOAT64_HASH)
    chunks = pub.split("/")
    assert len(chunks) == 13 and chunks[:6] == ["@ros2_lv", "7", "aabb", "3", "4", "MP"]
    assert [demangle(c) for c in chunks[6:10]] == ["/", "/", "wiener", "/line1/wiener_estimate"]
    assert chunks[10:] == ["std_msgs::msg::dds_::Float64_", FLOAT64_HASH, DEFAULT_QOS]
    sub = subscription_liveliness_key(7, "aabb", 3, 5, "wiener", "/plant/y", FLOAT64, FLOAT64_HASH)
    assert sub.split("/")[5] == "MS"
    for bad in ({"node": "a/b"}, {"namespace": "lab"}, {"namespace": "/a//b"}):
        with pytest.raises(Ros2KeyError):
            node_liveliness_key(0, "aabb", 1, **{"node": "n", **bad})


def test_entity_gid_is_xxh3_128_low_half_first():
    # XXH3-128 of the empty input is 0x99aa06d3014798d8_6001c324468d497f (xxHash's test vector).
    assert entity_gid("") == bytes.fromhex("6001c324468d497f")[::-1] + bytes.fromhex("99aa06d3014798d8")[::-1]
    assert entity_gid("a") != entity_gid("b") and len(entity_gid("a")) == 16


# ------------------------------------------------------- real Zenoh sessions
@pytest.fixture
def net():
    """A loopback router, two client sessions (publisher side, subscriber side) and the router's endpoint."""
    ep = loopback_endpoint(free_port())
    router = open_router(ep)
    pub = open_session(zenoh_config(connect=[ep]))
    sub = open_session(zenoh_config(connect=[ep]))
    try:
        yield pub, sub, ep
    finally:
        close_session(sub)
        close_session(pub)
        close_session(router)


def _take(handler, n, timeout=10.0):
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        s = handler.try_recv()
        if s is None:
            time.sleep(0.005)
        else:
            out.append(s)
    return out


def _float64(x):
    return bytes(STORE.serialize_cdr(STORE.types[FLOAT64](x), FLOAT64))


def _point_stamped(sec, nanosec, x, y, z):
    T = STORE.types
    msg = T[POINT_STAMPED](T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](sec, nanosec), "sensor"),
                           T["geometry_msgs/msg/Point"](x, y, z))
    return bytes(STORE.serialize_cdr(msg, POINT_STAMPED))


@pytest.mark.integration
def test_float64_command_reaches_an_unpinned_subscriber_with_attachments(net):
    pub_s, sub_s, ep = net
    sub = sub_s.declare_subscriber(subscription_key(0, "/plant/cmd"), zenoh.handlers.FifoChannel(100))
    try:
        with Ros2Publisher(pub_s, 0, "/plant/cmd", FLOAT64, FLOAT64_HASH) as pub:
            assert wait_matching([pub.publisher], 10.0)
            values = [0.5, -1.25, 3e-7, 0.0, 1e300]
            sent = [pub.put(_float64(v), 1_765_000_000_000_000_000 + k * 1_000_000) for k, v in enumerate(values)]
            assert pub.sequence_number == 6
            got = [received(s) for s in _take(sub.handler, len(values))]
        assert len(got) == len(values)
        for k, (r, v, att) in enumerate(zip(got, values, sent)):
            assert r.key == TopicKey(0, "/plant/cmd", FLOAT64, FLOAT64_HASH)
            assert r.attachment == att == (k + 1, 1_765_000_000_000_000_000 + k * 1_000_000, pub.gid)
            assert STORE.deserialize_cdr(r.payload, FLOAT64).data == v
        assert pub.gid == entity_gid(pub.liveliness_key)
        with pytest.raises(ConfigError):
            pub.put(_float64(1.0))
        # a sample without an attachment (not rmw_zenoh's, but readable), one with a foreign attachment
        pub_s.put(pub.key, _float64(2.0))
        pub_s.put(pub.key, _float64(3.0), attachment=b"seq=1")
        plain, foreign = _take(sub.handler, 2)
        assert received(plain).attachment is None and received(plain).key.topic == "/plant/cmd"
        with pytest.raises(AttachmentError):
            received(foreign)
    finally:
        sub.undeclare()


@pytest.mark.integration
def test_point_stamped_keeps_its_stamp_and_default_timestamps_are_wall_clock(net):
    pub_s, sub_s, ep = net
    sub = sub_s.declare_subscriber(subscription_key(0, "/plant/y", POINT_STAMPED), zenoh.handlers.FifoChannel(100))
    try:
        with Ros2Publisher(pub_s, 0, "/plant/y", POINT_STAMPED, POINT_STAMPED_HASH, node="sensor") as pub:
            assert wait_matching([pub.publisher], 10.0)
            before = time.time_ns()
            pub.put(_point_stamped(1_765_000_000, 250_000_000, 0.1, 0.2, 0.3))
            after = time.time_ns()
            (r,) = [received(s) for s in _take(sub.handler, 1)]
        assert r.key.type_name == POINT_STAMPED and r.key.type_hash == POINT_STAMPED_HASH
        msg = STORE.deserialize_cdr(r.payload, POINT_STAMPED)
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.point.y) == (1_765_000_000, 250_000_000, 0.2)
        assert r.attachment.sequence_number == 1 and before <= r.attachment.source_timestamp <= after
    finally:
        sub.undeclare()


def _tokens(session, timeout=10.0, until=lambda keys: True):
    """Liveliness tokens under @ros2_lv/0 that ``session`` gets, asked again until ``until`` holds or timeout."""
    end = time.monotonic() + timeout
    while True:
        keys = {str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=5.0)
                if r.ok is not None}
        if until(keys) or time.monotonic() > end:
            return keys
        time.sleep(0.01)


@pytest.mark.integration
def test_liveliness_tokens_are_visible_and_gone_after_close(net):
    pub_s, sub_s, ep = net
    # A third client asks: a client's liveliness get can miss tokens when the same session
    # also has a liveliness subscriber (zenoh 1.10, seen on this machine).
    observer = open_session(zenoh_config(connect=[ep]))
    events = sub_s.liveliness().declare_subscriber("@ros2_lv/0/**", zenoh.handlers.FifoChannel(100), history=True)
    try:
        pub = Ros2Publisher(pub_s, 0, "/plant/wiener_estimate", FLOAT64, FLOAT64_HASH)
        put = {str(s.key_expr) for s in _take(events.handler, 2) if s.kind == zenoh.SampleKind.PUT}
        assert put == {pub.liveliness_key, pub.node_liveliness_key}
        both = {pub.liveliness_key, pub.node_liveliness_key}
        assert _tokens(observer, until=lambda keys: both <= keys) >= both
        chunks = pub.liveliness_key.split("/")
        assert chunks[2] == str(pub_s.info.zid()) and chunks[5] == "MP"
        assert demangle(chunks[9]) == "/plant/wiener_estimate" and chunks[11] == FLOAT64_HASH
        pub.close()
        pub.close()  # idempotent
        gone = {str(s.key_expr) for s in _take(events.handler, 2) if s.kind == zenoh.SampleKind.DELETE}
        assert gone == both
        assert not _tokens(observer, until=lambda keys: not keys & both) & both
    finally:
        events.undeclare()
        close_session(observer)


@pytest.mark.integration
def test_estimates_published_as_wiener_estimate_decode_with_rosbags(net):
    pub_s, sub_s, ep = net
    topic = estimate_topic("line1")
    sub = sub_s.declare_subscriber(subscription_key(0, topic, WIENER_ESTIMATE), zenoh.handlers.FifoChannel(100))
    data = generate(paper_system(), 600, sigma=0.025, seed=2)
    ident = OnlineIdentifier(2, 2, 5)
    sent = []
    try:
        with Ros2Publisher(pub_s, 0, topic, WIENER_ESTIMATE, WIENER_ESTIMATE_HASH) as pub:
            assert wait_matching([pub.publisher], 10.0)
            for i, (u, y) in enumerate(zip(data.u, data.y)):
                est = ident.update(u, y)
                if i % 100 == 99:
                    msg = estimate_message(est, seq=i, t=1_765_000_000_000_000_000 + i * 1_000_000)
                    sent.append(msg)
                    pub.put(estimate_cdr(msg), msg["t"])
            got = [received(s) for s in _take(sub.handler, len(sent))]
    finally:
        sub.undeclare()
    assert len(got) == len(sent) == 6
    for k, (r, msg) in enumerate(zip(got, sent)):
        assert r.key == TopicKey(0, "/line1/wiener_estimate", WIENER_ESTIMATE, WIENER_ESTIMATE_HASH)
        assert r.attachment.sequence_number == k + 1 and r.attachment.source_timestamp == msg["t"]
        dec = STORE.deserialize_cdr(r.payload, WIENER_ESTIMATE)
        assert dec.stamp.sec * 1_000_000_000 + dec.stamp.nanosec == msg["t"]
        assert (dec.seq, dec.n, dec.stage) == (msg["seq"], msg["n"], msg["stage"])
        assert list(dec.gamma) == msg["gamma"] and list(dec.se_a) == msg["se_a"]


@pytest.mark.integration
def test_a_closed_session_is_a_config_error_and_bad_names_declare_nothing(net):
    pub_s, sub_s, ep = net
    with pytest.raises(Ros2KeyError):
        Ros2Publisher(pub_s, 0, "/bad topic", FLOAT64, FLOAT64_HASH)
    pub = Ros2Publisher(pub_s, 0, "/x", FLOAT64, FLOAT64_HASH)
    with pytest.raises(AttachmentError):
        pub.put(_float64(1.0), 1 << 63)
    assert pub.sequence_number == 1  # nothing sent, nothing counted
    pub_s.close()
    with pytest.raises(ConfigError, match="cannot publish"):
        pub.put(_float64(1.0))
    pub.close()
    with pytest.raises(ConfigError, match="cannot declare"):
        Ros2Publisher(pub_s, 0, "/x", FLOAT64, FLOAT64_HASH)
