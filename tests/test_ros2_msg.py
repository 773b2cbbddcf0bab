"""ROS 2 message definitions: type hashes against ROS 2's own, CDR against independent codecs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from online_wiener import OnlineIdentifier
from online_wiener.errors import DataError, OnlineWienerError
from online_wiener.mcap_io import estimate_message
from online_wiener.ros2_msg import (
    TIME,
    TIME_MSG,
    WIENER_ESTIMATE,
    WIENER_ESTIMATE_DEFINITIONS,
    WIENER_ESTIMATE_HASH,
    WIENER_ESTIMATE_MSG,
    Field,
    MsgDefinitionError,
    encode_cdr,
    estimate_cdr,
    estimate_topic,
    parse_msg,
    type_hash,
)
from online_wiener.systems import generate, paper_system

# Definitions as the ROS 2 interface packages have them (comments left out), and the
# hashes ROS 2 publishes for them (`ros2 topic info -v`, rmw_zenoh's keys).
STD = {
    **parse_msg("std_msgs/msg/Float64", "float64 data"),
    **parse_msg("std_msgs/msg/String", "string data"),
    **parse_msg("std_msgs/msg/Empty", ""),
    **parse_msg("std_msgs/msg/Char", "char data"),
    **parse_msg("std_msgs/msg/Header", "builtin_interfaces/Time stamp\nstring frame_id"),
    **parse_msg("geometry_msgs/msg/Point", "float64 x\nfloat64 y\nfloat64 z"),
    **parse_msg("geometry_msgs/msg/PointStamped", "std_msgs/Header header\nPoint point"),
    **parse_msg(TIME, TIME_MSG),
}
ROS2_HASHES = {
    "std_msgs/msg/Float64": "RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "std_msgs/msg/Empty": "RIHS01_20b625256f32d5dbc0d04fee44f43c41e51c70d3502f84b4a08e7a9c26a96312",
    # .msg char is uint8 in ROS 2's IDL (rosbags hashes it as IDL char: a different hash)
    "std_msgs/msg/Char": "RIHS01_3ad2d04dd29ba19d04b16659afa3ccaedd691914b02a64e82e252f2fa6a586a9",
    "geometry_msgs/msg/PointStamped": "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897",
    TIME: "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197",
}


@pytest.fixture(scope="module")
def store():
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(WIENER_ESTIMATE_MSG, WIENER_ESTIMATE))
    return ts


@pytest.mark.parametrize("name", sorted(ROS2_HASHES))
def test_type_hash_of_standard_types_is_ros2s(name):
    assert type_hash(name, STD) == ROS2_HASHES[name]


def _rosbags_definitions(store, name):
    """Our definitions of ``name`` and its dependencies, parsed from the .msg text rosbags writes."""
    text, _ = store.generate_msgdef(name, ros_version=2)
    first, *rest = text.split("=" * 80 + "\n")
    defs = parse_msg(name, first)
    for section in rest:
        head, _, body = section.partition("\n")
        pkg, typ = head.removeprefix("MSG: ").split("/")
        defs.update(parse_msg(f"{pkg}/msg/{typ}", body))
    return defs


def test_every_jazzy_type_hashes_like_rosbags_except_char_fields(store):
    names = sorted(n for n in store.types if n != WIENER_ESTIMATE)
    assert len(names) > 150
    differ = []
    for name in names:
        defs = _rosbags_definitions(store, name)
        if type_hash(name, defs) != store.hash_rihs01(name):
            differ.append(name)
            assert any(f.base == "char" for fields in defs.values() for f in fields), name
    assert "std_msgs/msg/Char" in differ and len(differ) < 10


def test_wiener_estimate_hash_equals_rosbags(store):
    assert WIENER_ESTIMATE_HASH == store.hash_rihs01(WIENER_ESTIMATE)
    assert WIENER_ESTIMATE_HASH.startswith("RIHS01_") and len(WIENER_ESTIMATE_HASH) == 7 + 64


def test_arrays_bounds_and_constants_hash_like_rosbags(store):
    text = ("int32 LIMIT=3\nstring NAME=\"a#b\"\nuint8[4] fixed\nfloat32[<=5] bounded\nstring<=8 short\n"
            "string<=8[2] shorts\nbool[] flags  # comment\nbuiltin_interfaces/Time[] times\nint16 value 7\n")
    name = "test_pkg/msg/Mixed"
    defs = {**parse_msg(name, text), **parse_msg(TIME, TIME_MSG)}
    assert [f.name for f in defs[name]] == ["fixed", "bounded", "short", "shorts", "flags", "times", "value"]
    assert defs[name][0] == Field("fixed", "uint8", "fixed", 4, 0)
    assert defs[name][3] == Field("shorts", "string", "fixed", 2, 8)
    store.register(get_types_from_msg(text, name))
    assert type_hash(name, defs) == store.hash_rihs01(name)
    value = {"fixed": [1, 2, 3, 4], "bounded": [0.5, -1.0], "short": "abc", "shorts": ["x", "yz"],
             "flags": [True, False, True], "times": [{"sec": 1, "nanosec": 2}], "value": -7}
    data = encode_cdr(name, value, defs)
    msg = store.deserialize_cdr(data, name)
    assert list(msg.fixed) == [1, 2, 3, 4] and list(msg.bounded) == [0.5, -1.0]
    assert (msg.short, list(msg.shorts), list(msg.flags)) == ("abc", ["x", "yz"], [True, False, True])
    assert (msg.times[0].sec, msg.times[0].nanosec, msg.value) == (1, 2, -7)


def test_point_stamped_cdr_is_byte_identical_to_rosbags(store):
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types[TIME]
    Point = store.types["geometry_msgs/msg/Point"]
    PS = store.types["geometry_msgs/msg/PointStamped"]
    ref = store.serialize_cdr(PS(Header(Time(12, 345), "base"), Point(1.0, -2.5, 3e-9)), PS.__msgtype__)
    value = {"header": {"stamp": {"sec": 12, "nanosec": 345}, "frame_id": "base"},
             "point": {"x": 1.0, "y": -2.5, "z": 3e-9}}
    assert encode_cdr("geometry_msgs/msg/PointStamped", value, STD) == bytes(ref)


def _live_estimate():
    data = generate(paper_system(), 3000, sigma=0.025, seed=3)
    ident = OnlineIdentifier(2, 2, 5)
    est = ident.update_many(data.u, data.y)
    return estimate_message(est, seq=2999, t=1_765_000_000_123_456_789)


def test_estimate_cdr_decodes_with_rosbags(store):
    msg = _live_estimate()
    dec = store.deserialize_cdr(estimate_cdr(msg), WIENER_ESTIMATE)
    assert (dec.stamp.sec, dec.stamp.nanosec) == (1_765_000_000, 123_456_789)
    assert (dec.seq, dec.n, dec.stage) == (2999, msg["n"], msg["stage"])
    for k in ("a", "b", "gamma", "se_a", "se_b", "se_gamma"):
        assert np.array_equal(np.asarray(getattr(dec, k)), np.array(msg[k], dtype=float)), k
    assert dec.sigma2 == msg["sigma2"] and dec.error == msg["error"]
    assert (dec.rejected, dec.projections, dec.resets) == (msg["rejected"], msg["projections"], msg["resets"])


def test_estimate_cdr_carries_the_delay_search_fields(store):
    from online_wiener.online.delay_search import DelaySearch

    data = generate(paper_system(), 1500, sigma=0.025, seed=3, delay=2)
    ident, search = OnlineIdentifier(2, 2, 5, delay=1), DelaySearch(2, 2, 5, 1, 3, start=1)
    msg = estimate_message(ident.update_many(data.u, data.y), 1499, 1_765_000_000_000_000_000,
                           search.update_many(data.u, data.y))
    dec = store.deserialize_cdr(estimate_cdr(msg), WIENER_ESTIMATE)
    assert (dec.delay, dec.delay_leader, dec.delay_switches) == (msg["delay"], msg["delay_leader"], msg["delay_switches"])
    assert list(dec.delay_candidates) == [1, 2, 3]
    assert list(dec.delay_loglik) == [msg["delay_loglik"][k] for k in ("1", "2", "3")]
    assert list(dec.delay_converged) == msg["delay_converged"]
    assert (dec.delay_streak, dec.delay_evaluations) == (msg["delay_streak"], msg["delay_evaluations"])
    assert list(dec.b) == msg["b"]
    plain = store.deserialize_cdr(estimate_cdr(_live_estimate()), WIENER_ESTIMATE)  # without the search
    assert (plain.delay_leader, list(plain.delay_candidates), plain.delay_switches) == (-1, [], 0)


def test_estimate_cdr_decodes_with_mcap_ros2():
    msg = _live_estimate()
    msg["sigma2"] = None  # a non-finite number: NaN in CDR
    schema = WIENER_ESTIMATE_MSG + "\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\n" + TIME_MSG
    decode = generate_dynamic(WIENER_ESTIMATE, schema)[WIENER_ESTIMATE]
    dec = decode(estimate_cdr(msg))
    assert (dec.stamp.sec, dec.stamp.nanosec, dec.seq, dec.stage) == (1_765_000_000, 123_456_789, 2999, msg["stage"])
    assert list(dec.gamma) == msg["gamma"] and list(dec.se_b) == msg["se_b"]
    assert math.isnan(dec.sigma2)


def test_estimate_cdr_rejects_bad_messages():
    good = {"seq": 1, "t": 0, "n": 2, "stage": "ls", "a": [0.1], "b": [0.2], "gamma": [0.0, 1.0]}
    assert estimate_cdr(good)[:4] == b"\x00\x01\x00\x00"
    for k in ("seq", "t", "n", "stage", "a"):
        with pytest.raises(DataError, match=repr(k)):
            estimate_cdr({key: v for key, v in good.items() if key != k})
    with pytest.raises(DataError):
        estimate_cdr({**good, "t": 1 << 62})  # beyond int32 seconds
    with pytest.raises(DataError):
        estimate_cdr({**good, "seq": -1})
    with pytest.raises(OnlineWienerError):
        estimate_cdr({**good, "a": ["x"]})


def test_encode_cdr_edge_cases():
    defs = {**parse_msg("p/msg/A", "uint8[2] two\nint32[<=1] one\np/B nested"), **parse_msg("p/msg/B", "string s")}
    ok = {"two": [1, 2], "one": [], "nested": {"s": "é"}}
    assert encode_cdr("p/msg/A", ok, defs).hex() == "00010000" + "0102" + "0000" + "00000000" + "03000000" + "c3a900"
    for bad in ({**ok, "two": [1]}, {**ok, "one": [1, 2]}, {**ok, "two": 5}, {**ok, "nested": {"s": 3}},
                {**ok, "two": [1, 300]}, {k: v for k, v in ok.items() if k != "nested"}):
        with pytest.raises(DataError):
            encode_cdr("p/msg/A", bad, defs)
    with pytest.raises(MsgDefinitionError, match="p/msg/C"):
        encode_cdr("p/msg/C", {}, defs)
    with pytest.raises(MsgDefinitionError, match="no definition of p/msg/B"):
        type_hash("p/msg/A", parse_msg("p/msg/A", "B b"))


@pytest.mark.parametrize("text", ["float64", "Float64 X", "float64[<=] x", "int32<=4 x", "a/b/c/d x"])
def test_parse_msg_rejects_bad_lines(text):
    with pytest.raises(MsgDefinitionError, match="line 1"):
        parse_msg("p/msg/T", text)


def test_parse_msg_rejects_bad_type_names():
    with pytest.raises(MsgDefinitionError):
        parse_msg("std_msgs/Float64", "float64 data")


def test_definitions_hold_the_estimate_schema_fields():
    from online_wiener.mcap_io import ESTIMATE_SCHEMA

    names = {f.name for f in WIENER_ESTIMATE_DEFINITIONS[WIENER_ESTIMATE]}
    assert set(ESTIMATE_SCHEMA["properties"]) - {"t"} <= names and "stamp" in names


def test_estimate_topic_needs_a_ros2_name():
    assert estimate_topic("line_1") == "/line_1/wiener_estimate"
    for bad in ("line-1", "1line", "", "a/b", "a.b"):
        with pytest.raises(DataError):
            estimate_topic(bad)
