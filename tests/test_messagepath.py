"""Message paths: parsing (Foxglove syntax), extraction from decoded messages, one-line errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from google.protobuf import wrappers_pb2
from rosbags.typesys import Stores, get_typestore

from online_wiener.errors import DataError
from online_wiener.messagepath import MessagePath, field_names, format_fields, numeric_leaves


@pytest.mark.parametrize("text, topic, fields", [
    ("/plant/cmd.data", "/plant/cmd", ("data",)),
    ("/plant/state.point.x", "/plant/state", ("point", "x")),
    ("/joint_states.position[1]", "/joint_states", ("position", 1)),
    ("/joint_states.position[-1]", "/joint_states", ("position", -1)),
    ("lab/rig1/io.meas.y", "lab/rig1/io", ("meas", "y")),
    ('"/odd.topic".value', "/odd.topic", ("value",)),
    ('"a\\"b[c]".v[ 2 ].w', 'a"b[c]', ("v", 2, "w")),
    ("/bare", "/bare", ()),
    ("  /x.a_1  ", "/x", ("a_1",)),
])
def test_parse(text, topic, fields):
    p = MessagePath.parse(text)
    assert (p.topic, p.fields) == (topic, fields)
    assert MessagePath.parse(str(p)) == p  # printed form parses back


@pytest.mark.parametrize("text, reason", [
    ("", "empty"),
    ('"/open.value', "unterminated quoted topic"),
    ("/a.b[0:2]", "slices and filters"),
    ("/a.b{c==1}", "filters"),
    ("/a.[0]", "expected a field name"),
    ("/a.b[x]", "expected an integer index"),
    ("/a[0].b", "must be quoted"),
    (".x", "no topic"),
    ("/a.b c", "unexpected"),
])
def test_parse_errors_name_the_path(text, reason):
    with pytest.raises(DataError) as exc:
        MessagePath.parse(text)
    msg = str(exc.value)
    assert reason in msg and "\n" not in msg and repr(text) in msg


def _ros_point_stamped():
    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    return T["geometry_msgs/msg/PointStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=3, nanosec=4), frame_id="base"),
        point=T["geometry_msgs/msg/Point"](x=1.5, y=-2.0, z=0.25))


@dataclasses.dataclass
class _Plain:
    value: float
    items: list


def test_extract_from_dicts_lists_dataclasses_and_protobuf():
    assert MessagePath.parse("/t.a.b[1]").extract({"a": {"b": [1, 2.5]}}) == 2.5
    assert MessagePath.parse("/t.position[-1]").extract({"position": [1.0, 7.0]}) == 7.0
    assert MessagePath.parse("/t").extract(3) == 3.0
    assert MessagePath.parse("/s.point.z").extract(_ros_point_stamped()) == 0.25
    assert MessagePath.parse("/s.header.stamp.nanosec").extract(_ros_point_stamped()) == 4.0
    assert MessagePath.parse("/p.value").extract(wrappers_pb2.DoubleValue(value=0.5)) == 0.5
    assert MessagePath.parse("/p.value").extract(wrappers_pb2.DoubleValue()) == 0.0  # protobuf default
    assert MessagePath.parse("/d.items[0]").extract(_Plain(1.0, [9])) == 9.0
    assert MessagePath.parse("/n.v[1]").extract({"v": np.array([1.0, 4.0])}) == 4.0


@pytest.mark.parametrize("path, msg, reason", [
    ("/t.data", {"dat": 1.0}, "no field 'data' in the message (fields: dat)"),
    ("/t.a.b", {"a": {"c": 1}}, "no field 'b' in .a (fields: c)"),
    ("/t.v[2]", {"v": [1, 2]}, "index [2] out of range (.v has 2 elements)"),
    ("/t.v[0]", {"v": 1.0}, ".v is not a list"),
    ("/t.ok", {"ok": True}, "not a number (a boolean True)"),
    ("/t.s", {"s": "1.5"}, "not a number (a string '1.5')"),
    ("/t.n", {"n": None}, "not a number (null)"),
    ("/t.v", {"v": [1.0]}, "a list of 1; give an index [i]"),
    ("/t.a", {"a": {"b": 1}}, "a structure; give one of its fields"),
    ("/s.point.w", _ros_point_stamped(), "no field 'w' in .point (fields: x, y, z)"),
    ("/p.val", wrappers_pb2.DoubleValue(value=1.0), "no field 'val' in the message (fields: value)"),
])
def test_extract_errors_are_one_line_naming_the_path(path, msg, reason):
    with pytest.raises(DataError) as exc:
        MessagePath.parse(path).extract(msg)
    text = str(exc.value)
    assert text.startswith(path + ":") and reason in text and "\n" not in text


def test_field_names_and_numeric_leaves():
    assert field_names(_ros_point_stamped()) == ["header", "point"]
    assert field_names(wrappers_pb2.DoubleValue(value=1.0)) == ["value"]
    leaves = [format_fields(f) for f, _ in numeric_leaves(_ros_point_stamped())]
    assert leaves == [".header.stamp.sec", ".header.stamp.nanosec", ".point.x", ".point.y", ".point.z"]
    js = {"time": 1.0, "meas": {"y": 2.0, "name": "x", "flag": False}, "v": list(range(20))}
    leaves = [format_fields(f) for f, _ in numeric_leaves(js, max_items=3)]
    assert leaves == [".time", ".meas.y", ".v[0]", ".v[1]", ".v[2]"]
