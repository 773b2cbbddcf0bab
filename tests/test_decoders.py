"""Decoders by encoding, and the CDR fast path checked against rosbags field by field."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from mcap.records import Schema
from mcap_ros2._dynamic import serialize_dynamic
from rosbags.typesys import Stores, get_typestore

from online_wiener.decoders import DecoderSet, FastPathMiss, cdr_fast_reader, ros_types
from online_wiener.errors import DataError
from online_wiener.messagepath import MessagePath

SEP = "=" * 80
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
POINT_STAMPED = "\n".join(["std_msgs/Header header\ngeometry_msgs/Point point", SEP, HEADER + SEP, TIME + SEP,
                           "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"])
JOINT_STATE = "\n".join(["std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                         "float64[] effort", SEP, HEADER + SEP, TIME])
# a layout with every kind the fast path skips: bytes, strings, fixed arrays, sequences of small numbers
MIXED = ("uint8 flag\nstring label\nint16[3] small\nuint8[] blob\nfloat32 gain\nint64 count\n"
         "float64[2] pair\nstring[] tags\nfloat64 last\n")


def _schema(name, text, sid=1):
    return Schema(id=sid, name=name, encoding="ros2msg", data=text.encode())


def _cases(rng):
    for _i in range(200):
        fid = "x" * int(rng.integers(0, 9))
        stamp = {"sec": int(rng.integers(0, 2**31 - 1)), "nanosec": int(rng.integers(0, 10**9))}
        yield ("geometry_msgs/msg/PointStamped", POINT_STAMPED,
               {"header": {"stamp": stamp, "frame_id": fid},
                "point": {"x": float(rng.normal()), "y": float(rng.normal()), "z": float(rng.normal())}},
               [("point", "x"), ("point", "z"), ("header", "stamp", "sec"), ("header", "stamp", "nanosec")])
        k = int(rng.integers(1, 5))
        yield ("sensor_msgs/msg/JointState", JOINT_STATE,
               {"header": {"stamp": stamp, "frame_id": fid}, "name": ["j" * int(rng.integers(0, 5))] * k,
                "position": rng.normal(size=k).tolist(), "velocity": rng.normal(size=int(rng.integers(0, 3))).tolist(),
                "effort": rng.normal(size=k).tolist()},
               [("position", 0), ("position", -1), ("effort", k - 1)])
        yield ("lab_msgs/msg/Mixed", MIXED,
               {"flag": int(rng.integers(0, 255)), "label": "l" * int(rng.integers(0, 7)),
                "small": rng.integers(-100, 100, 3).tolist(), "blob": rng.integers(0, 255, int(rng.integers(0, 6))).tolist(),
                "gain": float(np.float32(rng.normal())), "count": int(rng.integers(-10**12, 10**12)),
                "pair": rng.normal(size=2).tolist(), "tags": ["t"] * int(rng.integers(0, 3)), "last": float(rng.normal())},
               [("small", 2), ("gain",), ("count",), ("pair", 1), ("last",), ("flag",)])


def test_fast_path_equals_rosbags_on_random_messages():
    """Messages written by mcap-ros2-support's serialiser, read by the fast path and by rosbags."""
    rng = np.random.default_rng(0)
    store = get_typestore(Stores.EMPTY)
    decoders = DecoderSet()
    checked = 0
    for name, text, msg, leaves in _cases(rng):
        data = serialize_dynamic(name, text)[name](msg)
        typename = ros_types(store, name, text)
        fast = cdr_fast_reader(store, typename, leaves)
        assert fast is not None, name
        general = decoders.decoder_for(_schema(name, text), "cdr")(data)
        want = tuple(MessagePath("", leaf).extract(general) for leaf in leaves)
        assert fast(data) == want
        checked += 1
    assert checked == 600


def test_fast_path_hands_what_it_cannot_read_to_the_general_decoder():
    store = get_typestore(Stores.EMPTY)
    name = ros_types(store, "sensor_msgs/msg/JointState", JOINT_STATE)
    read = cdr_fast_reader(store, name, [("position", 3)])
    data = serialize_dynamic("sensor_msgs/msg/JointState", JOINT_STATE)["sensor_msgs/msg/JointState"](
        {"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": ""}, "name": [], "position": [1.0],
         "velocity": [], "effort": []})
    with pytest.raises(FastPathMiss):
        read(data)  # index beyond the sequence
    with pytest.raises(FastPathMiss):
        read(data[:10])  # cut short
    with pytest.raises(FastPathMiss):
        read(b"\x00\x00" + data[2:])  # big-endian CDR
    assert cdr_fast_reader(store, name, [("header", "frame_id")]) is None  # a string is no number
    assert cdr_fast_reader(store, name, [("header", "nope")]) is None


def test_json_and_protobuf_and_unsupported():
    d = DecoderSet()
    assert d.decoder_for(None, "json")(b'{"a": 1}') == {"a": 1}
    assert d.decoder_for(Schema(id=1, name="x", encoding="jsonschema", data=b"{}"), "json")(b"[1]") == [1]
    with pytest.raises(DataError, match="topic '/f': unsupported encoding .schema encoding flatbuffer"):
        d.decoder_for(Schema(id=2, name="x", encoding="flatbuffer", data=b""), "flatbuffer", "/f")
    for text, why in [("float64[ x\n", "cannot parse the message definition"),
                      ("unknown_pkg/Thing t\n", "uses unknown_pkg/msg/Thing without defining it")]:
        with pytest.raises(DataError, match=why) as exc:
            d.decoder_for(_schema("bad_msgs/msg/Bad", text, sid=3), "cdr", "/bad")
        assert "\n" not in str(exc.value) and str(exc.value).startswith("topic '/bad': ")


def test_ros1_messages_decode_through_rosbags():
    """ROS 1 (ros1msg/ros1) comes with rosbags: a std_msgs/Float64 and a PointStamped (ROS 1 header)."""
    ros1 = get_typestore(Stores.ROS1_NOETIC)
    T = ros1.types
    msg = T["geometry_msgs/msg/PointStamped"](
        header=T["std_msgs/msg/Header"](seq=3, stamp=T["builtin_interfaces/msg/Time"](sec=5, nanosec=6), frame_id="f"),
        point=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0))
    data = bytes(ros1.serialize_ros1(msg, "geometry_msgs/msg/PointStamped"))
    text = "\n".join(["Header header\nPoint point", SEP,
                      "MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id", SEP,
                      "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"])
    schema = Schema(id=1, name="geometry_msgs/PointStamped", encoding="ros1msg", data=text.encode())
    out = DecoderSet().decoder_for(schema, "ros1")(data)
    assert MessagePath.parse("/p.point.y").extract(out) == 2.0
    assert (out.header.stamp.sec, out.header.stamp.nanosec) == (5, 6)
    assert json.dumps(struct.unpack("<d", data[-16:-8])) == "[2.0]"  # the bytes hold what was written


def test_fast_path_reads_in_place_and_never_past_the_record():
    store = get_typestore(Stores.EMPTY)
    name = ros_types(store, "geometry_msgs/msg/PointStamped", POINT_STAMPED)
    read = cdr_fast_reader(store, name, [("point", "z")])
    data = serialize_dynamic(name, POINT_STAMPED)[name](
        {"header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "abc"}, "point": {"x": 1.0, "y": 2.0, "z": 3.0}})
    buf = b"\x07" * 13 + data + b"\x00" * 64  # the message inside a chunk, other records after it
    assert read(buf, 13, 13 + len(data)) == (3.0,)
    with pytest.raises(FastPathMiss):
        read(buf, 13, 13 + len(data) - 8)  # a record cut short: z would be read from the next record
