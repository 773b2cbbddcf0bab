"""Recordings written by other programs' writers (mcap-ros2-support, plain mcap JSON, mcap-protobuf-support, CSV):
read, resampled, identified, replayed and inspected, against the data they were written from."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.writer import Writer as McapWriter
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.writer import Writer as Ros2Writer

from online_wiener.batch import identify
from online_wiener.cli import main
from online_wiener.foreign import read_csv_series, read_mcap_series
from online_wiener.inspection import inspect_mcap
from online_wiener.mcap_io import read_recording, write_simulation
from online_wiener.segments import identify_segments
from online_wiener.systems import generate, paper_system

T = 10_000_000  # 10 ms
T0 = 1_700_000_000 * 10**9
SEP = "=" * 80
POINT_STAMPED = "\n".join(["std_msgs/Header header\ngeometry_msgs/Point point", SEP,
                           "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id", SEP,
                           "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec", SEP,
                           "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"])


def _jitter(rng, n, frac):
    return np.clip(rng.normal(0, frac * T / 2.5, n), -frac * T, frac * T).astype(np.int64)


def write_ros2_bag(path, d, seed=0, loss=0.002, dup=0.003):
    """A ROS 2 bag as rosbag2 writes it: Float64 commands (no stamp, 0.3 T before each measurement instant) on
    /plant/cmd, PointStamped measurements (stamped, logged 1-3 ms later) on /plant/state, a 1 Hz String topic;
    jittered stamps, lost and duplicated messages.  Returns what was lost and duplicated."""
    rng = np.random.default_rng(seed)
    n = d.u.size
    tu = T0 + np.arange(n) * T - 3 * T // 10 + _jitter(rng, n, 0.05)
    ty = T0 + np.arange(n) * T + _jitter(rng, n, 0.05)
    lost_u, lost_y = rng.random(n) < loss, rng.random(n) < loss
    dup_u, dup_y = (rng.random(n) < dup) & ~lost_u, (rng.random(n) < dup) & ~lost_y
    events = []
    for i in range(n):
        for _ in range(0 if lost_u[i] else 1 + int(dup_u[i])):
            events.append((int(tu[i]), 0, i))
        for _ in range(0 if lost_y[i] else 1 + int(dup_y[i])):
            events.append((int(ty[i]) + int(rng.integers(1, 3)) * 1_000_000, 1, i))
    for s in range(int(n * T / 1e9)):
        events.append((T0 + s * 10**9 + 123, 2, s))
    events.sort()
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        s_cmd = w.register_msgdef("std_msgs/msg/Float64", "float64 data\n")
        s_state = w.register_msgdef("geometry_msgs/msg/PointStamped", POINT_STAMPED)
        s_str = w.register_msgdef("std_msgs/msg/String", "string data\n")
        for log_time, kind, i in events:
            if kind == 0:
                w.write_message("/plant/cmd", s_cmd, {"data": float(d.u[i])}, log_time=log_time)
            elif kind == 1:
                st = int(ty[i])
                w.write_message("/plant/state", s_state, {
                    "header": {"stamp": {"sec": st // 10**9, "nanosec": st % 10**9}, "frame_id": "plant"},
                    "point": {"x": float(d.y[i]), "y": 0.0, "z": -1.0}}, log_time=log_time)
            else:
                w.write_message("/diagnostics", s_str, {"data": "ok"}, log_time=log_time)
        w.finish()
    return {"lost_u": lost_u, "lost_y": lost_y, "dup_u": int(dup_u.sum()), "dup_y": int(dup_y.sum())}


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    d = generate(paper_system(), 20000, 0.025, seed=11)
    path = str(tmp_path_factory.mktemp("ros2") / "plant.mcap")
    info = write_ros2_bag(path, d)
    return path, d, info


def _cli(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_ros2_bag_resampled_to_the_samples_it_was_written_from(bag):
    path, d, info = bag
    s = read_mcap_series(path, "/plant/cmd.data", "/plant/state.point.x")
    kept = ~(info["lost_u"] | info["lost_y"])
    assert s.period == pytest.approx(T, rel=1e-5)
    assert s.time_from == {"u": "log time", "y": "header.stamp"}
    i = s.k + int(np.flatnonzero(kept)[0])  # grid index k is sample i - i0
    assert np.array_equal(i, np.flatnonzero(kept))  # exactly the samples with both messages
    assert np.array_equal(s.u, d.u[i]) and np.array_equal(s.y, d.y[i])
    c = s.counts
    assert c["y_duplicates"] == info["dup_y"] and c["u_duplicates"] == info["dup_u"]
    assert c["gap_samples"] == int((~kept[i[0]:]).sum())
    assert c["u_stale"] == int((info["lost_u"] & ~info["lost_y"])[i[0]:].sum())
    assert s.segment_starts == [j for j in range(1, s.n) if i[j] != i[j - 1] + 1]
    assert s.messages == {"u": int((~info["lost_u"]).sum()) + info["dup_u"],
                          "y": int((~info["lost_y"]).sum()) + info["dup_y"]}


@pytest.mark.parametrize("seed", [None, 20, 23])
def test_ml_from_the_bag_is_within_2x_of_ml_on_the_clean_arrays(bag, tmp_path, seed):
    path, d, _ = bag
    if seed is not None:  # more bags: the estimate on the boundary of g' >= 0 (the paper's g' has a double root)
        d = generate(paper_system(), 20000, 0.025, seed=seed)
        path = str(tmp_path / "seed.mcap")
        write_ros2_bag(path, d, seed=seed)
    truth = paper_system()
    s = read_mcap_series(path, "/plant/cmd.data", "/plant/state.point.x")

    def error(m):
        return float(np.linalg.norm(np.r_[m.a - truth.a, m.b - truth.b, m.gamma - truth.gamma]))

    clean = identify(d.u, d.y, 2, 2, 5, method="ml")
    from_bag = identify_segments(s.u, s.y, s.segment_starts, 2, 2, 5, method="ml")
    assert len(s.segment_starts) > 10 and from_bag.extra["converged"]
    assert error(from_bag.model) <= 2 * error(clean.model)
    joined = identify(s.u, s.y, 2, 2, 5, method="ml")  # what ignoring the gaps would give
    assert error(from_bag.model) < error(joined.model)


def test_cli_identify_and_replay_a_ros2_bag(bag, capsys, tmp_path):
    path, d, _ = bag
    rc, out, err = _cli(capsys, "identify", path, "--u", "/plant/cmd.data", "--y", "/plant/state.point.x",
                        "--orders", "2", "2", "5", "--json")
    assert rc == 0, err
    doc = json.loads(out)
    s = read_mcap_series(path, "/plant/cmd.data", "/plant/state.point.x")
    want = identify_segments(s.u, s.y, s.segment_starts, 2, 2, 5, method="2siv")
    assert doc["a"] == want.model.a.tolist() and doc["gamma"] == want.model.gamma.tolist()
    assert doc["resampling"]["samples"] == s.n and doc["resampling"]["gaps"] == s.counts["gaps"]
    assert doc["resampling"]["period_from"] == "median interval of y"

    rc, out, err = _cli(capsys, "identify", path, "--u", "/plant/cmd.data", "--y", "/plant/state.point.x",
                        "--orders", "2", "2", "5", "--period", "0.01")
    assert rc == 0, err
    assert "at period 0.01 s (given)" in out and f"{s.n} samples, {s.counts['gaps']} gaps" in out
    assert f"note: 2siv runs on the {len(s.segment_starts) + 1} gap-free segments joined" in out

    est = str(tmp_path / "est.mcap")
    rc, out, err = _cli(capsys, "replay", path, "--u", "/plant/cmd.data", "--y", "/plant/state.point.x",
                        "--orders", "2", "2", "5", "--json", "--output", est)
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["n"] == s.n and doc["resampling"]["samples"] == s.n
    rec = read_recording(est)
    pd = rec.plant("plant")
    assert np.array_equal(pd.u, s.u) and np.array_equal(pd.y, s.y) and np.array_equal(pd.seq, s.k)
    assert pd.segment_starts == s.segment_starts  # the replay restarted the lags at the same gaps
    assert pd.estimates[-1]["n"] == s.n


def test_inspect_a_ros2_bag(bag, capsys):
    path, _, info = bag
    doc = inspect_mcap(path)
    topics = {t["topic"]: t for t in doc["topics"]}
    assert set(topics) == {"/plant/cmd", "/plant/state", "/diagnostics"}
    st = topics["/plant/state"]
    assert st["schema"] == "geometry_msgs/msg/PointStamped" and st["message_encoding"] == "cdr"
    assert st["messages"] == int((~info["lost_y"]).sum()) + info["dup_y"]
    assert st["time"] == "header.stamp" and topics["/plant/cmd"]["time"] == "log time"
    assert "/plant/state.point.x" in st["fields"] and topics["/plant/cmd"]["fields"] == ["/plant/cmd.data"]
    assert topics["/diagnostics"]["fields"] == []
    assert st["rate_hz"] == pytest.approx(100, rel=0.01)
    lag = {(g["after"], g["topic"]): g for g in doc["lags"]}
    assert lag[("/plant/cmd", "/plant/state")]["periods"] == pytest.approx(0.3, abs=0.03)
    rc, out, err = _cli(capsys, "inspect", path)
    assert rc == 0 and "/plant/state.point.x" in out and "/plant/state after /plant/cmd" in out
    rc, out, _ = _cli(capsys, "inspect", path, "--json")
    assert rc == 0 and json.loads(out)["messages"] == doc["messages"]


# ------------------------------------------------------------------- JSON
def write_json_log(path, d, seed=1):
    """A lab logger's JSON (plain mcap writer): u and y in one message with a float-second time and other
    names; a temperature topic; a topic ending in /u with a schema nobody can decode."""
    rng = np.random.default_rng(seed)
    n = d.u.size
    t = T0 / 1e9 + (np.arange(n) * T + _jitter(rng, n, 0.1)) / 1e9
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="", library="lab-logger 2.1")
        sid = w.register_schema("lab.Io", "jsonschema", json.dumps({"type": "object"}).encode())
        io = w.register_channel("lab/rig1/io", "json", sid)
        temp = w.register_channel("lab/rig1/temperature", "json", 0)
        bad = w.register_channel("lab/rig1/u", "flatbuffer", w.register_schema("Rig.U", "flatbuffer", b"\x01\x02"))
        for i in range(n):
            log = int(t[i] * 1e9) + 500_000
            w.add_message(io, log_time=log, publish_time=log, data=json.dumps(
                {"time": float(t[i]), "cmd": {"u": float(d.u[i])}, "meas": {"y": float(d.y[i])}, "ok": True}).encode())
            if i % 10 == 0:
                w.add_message(temp, log_time=log, publish_time=log, data=json.dumps({"celsius": 21.5}).encode())
                w.add_message(bad, log_time=log, publish_time=log, data=b"\x00\xff")
        w.finish()


def test_json_lab_log_with_float_second_times_and_an_undecodable_topic(tmp_path, capsys):
    d = generate(paper_system(), 3000, 0.02, seed=4)
    path = str(tmp_path / "lab.mcap")
    write_json_log(path, d)
    s = read_mcap_series(path, "lab/rig1/io.cmd.u", "lab/rig1/io.meas.y", time="time")
    assert np.array_equal(s.u, d.u) and np.array_equal(s.y, d.y) and not s.segment_starts
    assert s.time_from == {"u": "field time", "y": "field time"}
    rc, out, err = _cli(capsys, "identify", path, "--u", "lab/rig1/io.cmd.u", "--y", "lab/rig1/io.meas.y",
                        "--time", "time", "--orders", "2", "2", "5", "--json")
    assert rc == 0, err
    want = identify(d.u, d.y, 2, 2, 5, method="2siv")
    assert json.loads(out)["b"] == want.model.b.tolist()
    doc = inspect_mcap(path)
    topics = {t["topic"]: t for t in doc["topics"]}
    assert "unsupported encoding" in topics["lab/rig1/u"]["error"] and topics["lab/rig1/u"]["messages"] == 300
    assert topics["lab/rig1/io"]["fields"] == ["lab/rig1/io.time", "lab/rig1/io.cmd.u", "lab/rig1/io.meas.y"]
    assert topics["lab/rig1/temperature"]["schema_encoding"] == ""
    rc, out, _ = _cli(capsys, "inspect", path)
    assert rc == 0 and "not decodable" in out
    rc, _, err = _cli(capsys, "identify", path, "--u", "lab/rig1/u.value", "--y", "lab/rig1/io.meas.y",
                      "--orders", "2", "2", "5")
    assert rc == 2 and "topic 'lab/rig1/u': unsupported encoding" in err and err.count("\n") == 1


# --------------------------------------------------------------- protobuf
def _protobuf_classes():
    fd = descriptor_pb2.FileDescriptorProto(name="rig.proto", package="rig", syntax="proto3",
                                            dependency=["google/protobuf/timestamp.proto"])
    h = fd.message_type.add(name="Header")
    h.field.add(name="stamp", number=1, type=11, type_name=".google.protobuf.Timestamp", label=1)
    m = fd.message_type.add(name="Measurement")
    m.field.add(name="header", number=1, type=11, type_name=".rig.Header", label=1)
    m.field.add(name="position", number=2, type=1, label=3)  # repeated double
    c = fd.message_type.add(name="Command")
    c.field.add(name="effort", number=1, type=1, label=1)
    pool = descriptor_pool.DescriptorPool()
    from google.protobuf import timestamp_pb2

    tfd = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(tfd)
    pool.Add(tfd)
    pool.Add(fd)
    return (message_factory.GetMessageClass(pool.FindMessageTypeByName("rig.Measurement")),
            message_factory.GetMessageClass(pool.FindMessageTypeByName("rig.Command")))


def test_protobuf_recording(tmp_path, capsys):
    Measurement, Command = _protobuf_classes()
    d = generate(paper_system(), 2000, 0.02, seed=5)
    rng = np.random.default_rng(2)
    path = str(tmp_path / "rig.mcap")
    with open(path, "wb") as f:
        w = ProtobufWriter(f)
        for i in range(d.u.size):
            tc = T0 + i * T - T // 4
            w.write_message("/rig/command", Command(effort=float(d.u[i])), log_time=tc, publish_time=tc)
            ty = T0 + i * T + int(rng.integers(-T // 20, T // 20))
            m = Measurement(position=[0.0, float(d.y[i])])
            m.header.stamp.seconds, m.header.stamp.nanos = ty // 10**9, ty % 10**9
            w.write_message("/rig/measurement", m, log_time=ty + 2_000_000, publish_time=ty + 2_000_000)
        w.finish()
    s = read_mcap_series(path, "/rig/command.effort", "/rig/measurement.position[1]")
    assert s.time_from == {"u": "log time", "y": "header.stamp"}
    assert np.array_equal(s.u, d.u) and np.array_equal(s.y, d.y)
    doc = inspect_mcap(path)
    topics = {t["topic"]: t for t in doc["topics"]}
    assert topics["/rig/measurement"]["schema"] == "rig.Measurement"
    assert "/rig/measurement.position[1]" in topics["/rig/measurement"]["fields"]
    assert topics["/rig/measurement"]["time"] == "header.stamp"
    rc, out, err = _cli(capsys, "identify", path, "--u", "/rig/command.effort", "--y", "/rig/measurement.position[1]",
                        "--orders", "2", "2", "5", "--method", "ls", "--json")
    assert rc == 0, err
    assert json.loads(out)["a"] == identify(d.u, d.y, 2, 2, 5, method="ls").model.a.tolist()


# -------------------------------------------------------------------- CSV
def test_csv_with_other_column_names_and_an_irregular_time(tmp_path, capsys):
    d = generate(paper_system(), 2500, 0.02, seed=6)
    rng = np.random.default_rng(3)
    path = str(tmp_path / "run.csv")
    rows = []
    for i in range(d.u.size):
        rows.append((T0 / 1e9 + (i * T - 0.3 * T) / 1e9, repr(float(d.u[i])), "", "cmd"))
        rows.append((T0 / 1e9 + (i * T + rng.uniform(-0.1, 0.1) * T) / 1e9, "", repr(float(d.y[i])), "meas"))
    with open(path, "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["t", "cmd", "meas", "note"])
        for r in rows:
            wr.writerow([repr(r[0]), r[1], r[2], r[3]])
    s = read_csv_series(path, "cmd", "meas", "t")
    assert np.array_equal(s.u, d.u) and np.array_equal(s.y, d.y)
    rc, out, err = _cli(capsys, "identify", path, "--u", "cmd", "--y", "meas", "--time", "t", "--orders", "2", "2", "5",
                        "--json")
    assert rc == 0, err
    assert json.loads(out)["gamma"] == identify(d.u, d.y, 2, 2, 5).model.gamma.tolist()
    rc, out, err = _cli(capsys, "identify", path, "--u", "cmd", "--y", "meas", "--orders", "2", "2", "5")
    assert rc == 2 and "needs its time column (--time COLUMN)" in err


# ------------------------------------------------------------------ errors
@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    d = generate(paper_system(), 300, 0.02, seed=7)
    path = str(tmp_path_factory.mktemp("small") / "small.mcap")
    write_ros2_bag(path, d, loss=0.0, dup=0.0)
    return path


@pytest.mark.parametrize("u, y, extra, reason", [
    ("/plant/cmdx.data", "/plant/state.point.x", [], "/plant/cmdx.data: no topic '/plant/cmdx' in "),
    ("/plant/cmd.value", "/plant/state.point.x", [], "/plant/cmd.value: no field 'value' in the message (fields: data)"),
    ("/plant/cmd.data", "/plant/state.header.frame_id", [], "/plant/state.header.frame_id: not a number (a string"),
    ("/plant/cmd.data", "/diagnostics.data", [], "/diagnostics.data: not a number (a string 'ok')"),
    ("/plant/cmd.data", "/plant/cmd.data", ["--time", "header"], "/plant/cmd.data: the message has no header.stamp"),
    ("/plant/cmd.data", "/plant/state.point.x", ["--orders", "30", "30", "9"], "fewer than the 339 samples the orders need"),
    ("/plant/cmd.data[", "/plant/state.point.x", [], "message path '/plant/cmd.data[': at character 16"),
    ("/plant/cmd.data", "/plant/state.point.x", ["--period", "-1"], "--period must be a finite number of seconds > 0"),
    ("/plant/cmd.data", "/plant/state.point.x", ["--hold", "soon"], "--hold must be auto, inf or a number"),
])
def test_errors_are_one_line_naming_the_path_exit_2(small_bag, capsys, u, y, extra, reason):
    orders = [] if "--orders" in extra else ["--orders", "2", "2", "5"]
    rc, out, err = _cli(capsys, "identify", small_bag, "--u", u, "--y", y, *orders, *extra)
    assert rc == 2 and reason in err and err.count("\n") == 1 and "Traceback" not in err


def test_no_overlap_in_time(tmp_path, capsys):
    path = str(tmp_path / "apart.mcap")
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        cu = w.register_channel("/u", "json", 0)
        cy = w.register_channel("/y", "json", 0)
        for i in range(100):
            w.add_message(cy, log_time=T0 + i * T, publish_time=T0, data=b'{"v": 1.0}')
        for i in range(100):
            w.add_message(cu, log_time=T0 + (200 + i) * T, publish_time=T0, data=b'{"v": 1.0}')
        w.finish()
    rc, _, err = _cli(capsys, "identify", path, "--u", "/u.v", "--y", "/y.v", "--orders", "2", "2", "5")
    assert rc == 2 and "no overlap in time: no /y.v at or after the first /u.v" in err


def test_own_recordings_without_u_y_work_as_before(tmp_path, capsys):
    d = generate(paper_system(), 1500, 0.02, seed=8)
    path = str(tmp_path / "own.mcap")
    write_simulation(path, d, with_estimates=False, seed=8, system="paper")
    rc, out, err = _cli(capsys, "identify", path, "--orders", "2", "2", "5", "--json")
    assert rc == 0, err
    assert json.loads(out)["a"] == identify(d.u, d.y, 2, 2, 5).model.a.tolist()
    rc, out, err = _cli(capsys, "replay", path, "--orders", "2", "2", "5", "--json")
    assert rc == 0 and "resampling" not in json.loads(out)
    rc, out, err = _cli(capsys, "replay", path, "--u", "wiener/paper/u.value", "--y", "wiener/paper/y.value",
                        "--orders", "2", "2", "5", "--json")
    assert rc == 0, err  # our own topics read as a foreign recording: the same samples (t is the sample time)
    assert json.loads(out)["n"] == d.u.size


def test_identify_online_restarts_the_lags_at_the_gaps(bag, capsys):
    from online_wiener.recursive import OnlineIdentifier

    path, _, _ = bag
    s = read_mcap_series(path, "/plant/cmd.data", "/plant/state.point.x")
    ident = OnlineIdentifier(2, 2, 5)
    pos = 0
    for b in s.segment_starts + [s.n]:
        if pos:
            ident.restart_lags()
        ident.update_many(s.u[pos:b], s.y[pos:b])
        pos = b
    rc, out, err = _cli(capsys, "identify", path, "--u", "/plant/cmd.data", "--y", "/plant/state.point.x",
                        "--orders", "2", "2", "5", "--online", "--json")
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["n"] == s.n and doc["a"] == ident.estimate().model.a.tolist()


def test_unreadable_messages_after_the_first_are_counted_and_a_cut_file_reads_what_is_complete(tmp_path, capsys):
    path = str(tmp_path / "log.mcap")
    with open(path, "wb") as f:
        w = McapWriter(f, chunk_size=2048)
        w.start()
        c = w.register_channel("/io", "json", 0)
        for i in range(400):
            data = json.dumps({"t": i * 0.01, "u": (i % 7) / 7.0, "y": np.sin(i / 5.0)}).encode()
            if i == 50:
                data = b"{not json"
            if i == 60:
                data = b'{"t": 0.6, "u": 1.0}'  # no y
            w.add_message(c, log_time=T0 + i * T, publish_time=T0 + i * T, data=data)
        w.finish()
    s = read_mcap_series(path, "/io.u", "/io.y", time="t")
    assert s.counts["u_unreadable"] == 2 and s.counts["y_unreadable"] == 2  # one topic: both streams skip them
    assert s.n == 398 and s.counts["gaps"] == 2
    cut = str(tmp_path / "cut.mcap")
    with open(path, "rb") as f:
        data = f.read()
    with open(cut, "wb") as f:
        f.write(data[: len(data) // 2])
    s2 = read_mcap_series(cut, "/io.u", "/io.y", time="t", period=T)
    assert s2.truncated is not None and 0 < s2.n < s.n
    assert np.array_equal(s2.y, s.y[: s2.n])
    rc, out, err = _cli(capsys, "identify", cut, "--u", "/io.u", "--y", "/io.y", "--time", "t", "--period", "0.01",
                        "--orders", "1", "1", "2", "--method", "ls")
    assert rc == 0 and "is incomplete" in out
    rc, out, err = _cli(capsys, "identify", path, "--u", "/io.u", "--y", "/io.y", "--time", "t", "--interpolate",
                        "--orders", "1", "1", "2", "--method", "ls", "--json")
    assert rc == 0, err
    r = json.loads(out)["resampling"]
    # y interpolated where it was lost, but the command of those messages is lost too: gaps (u_stale)
    assert (r["interpolated"], r["u_stale"], r["gaps"], r["samples"]) == (2, 2, 2, 398)


def test_interpolation_fills_between_jittered_measurements(bag):
    path, _, _ = bag
    s = read_mcap_series(path, "/plant/cmd.data", "/plant/state.point.x", interpolate=True)
    assert s.counts["interpolated"] > 0.9 * s.n


def test_unchunked_file(tmp_path):
    """Messages outside chunks (a writer without chunking) are read like chunked ones."""
    d = generate(paper_system(), 500, 0.02, seed=9)
    path = str(tmp_path / "flat.mcap")
    with open(path, "wb") as f:
        w = McapWriter(f, use_chunking=False)
        w.start()
        cu = w.register_channel("/a/cmd", "json", 0)
        cy = w.register_channel("/a/meas", "json", 0)
        for i in range(d.u.size):
            t = T0 + i * T
            w.add_message(cu, log_time=t - T // 3, publish_time=t, data=json.dumps({"v": float(d.u[i])}).encode())
            w.add_message(cy, log_time=t, publish_time=t, data=json.dumps({"v": float(d.y[i])}).encode())
        w.finish()
    s = read_mcap_series(path, "/a/cmd.v", "/a/meas.v")
    assert np.array_equal(s.u, d.u) and np.array_equal(s.y, d.y)
    assert inspect_mcap(path)["messages"] == 1000


def test_replay_and_inspect_errors(small_bag, tmp_path, capsys):
    rc, _, err = _cli(capsys, "replay", small_bag, "--u", "/plant/cmd.data", "--y", "/plant/state.point.x")
    assert rc == 2 and "give the orders (--orders NA NB R)" in err
    rc, _, err = _cli(capsys, "replay", small_bag, "--u", "/plant/cmd.data", "--y", "/plant/state.point.x",
                      "--orders", "2", "2", "5", "--compare")
    assert rc == 2 and "--compare, --start and --end apply to online-wiener recordings" in err
    rc, _, err = _cli(capsys, "replay", small_bag, "--u", "/plant/cmd.data", "--orders", "2", "2", "5")
    assert rc == 2 and "give both --u and --y" in err
    bad = tmp_path / "x.mcap"
    bad.write_text("t,u,y\n")
    rc, _, err = _cli(capsys, "inspect", str(bad))
    assert rc == 2 and "not an MCAP file" in err and err.count("\n") == 1


def test_time_publish_and_log(tmp_path):
    d = generate(paper_system(), 400, 0.02, seed=10)
    path = str(tmp_path / "pub.mcap")
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        c = w.register_channel("/io", "json", 0)
        for i in range(d.u.size):
            t = T0 + i * T
            w.add_message(c, log_time=t + 4_000_000 + (i % 3) * 1_000_000, publish_time=t,
                          data=json.dumps({"u": float(d.u[i]), "y": float(d.y[i])}).encode())
        w.finish()
    pub = read_mcap_series(path, "/io.u", "/io.y", time="publish")
    log = read_mcap_series(path, "/io.u", "/io.y")  # auto: no header, so the log time
    assert pub.period == T and pub.t[0] == T0 and pub.time_from["y"] == "publish"
    assert log.time_from["y"] == "log time" and log.t[0] == T0 + 4_000_000
    assert np.array_equal(pub.y, d.y) and np.array_equal(log.y, d.y)


def test_ros1_recording(tmp_path):
    """ros1msg/ros1 channels (as mcap's ROS 1 bag conversion writes them), serialised by rosbags."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = get_typestore(Stores.ROS1_NOETIC)
    Ty = ros1.types
    d = generate(paper_system(), 600, 0.02, seed=12)
    header = "MSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id"
    point = "\n".join(["Header header\nPoint point", SEP, header, SEP, "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"])
    path = str(tmp_path / "ros1.mcap")
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start(profile="ros1")
        s_cmd = w.register_schema("std_msgs/Float64", "ros1msg", b"float64 data\n")
        s_pt = w.register_schema("geometry_msgs/PointStamped", "ros1msg", point.encode())
        c_cmd = w.register_channel("/cmd", "ros1", s_cmd)
        c_pt = w.register_channel("/state", "ros1", s_pt)
        for i in range(d.u.size):
            t = T0 + i * T
            cmd = Ty["std_msgs/msg/Float64"](data=float(d.u[i]))
            w.add_message(c_cmd, log_time=t - T // 4, publish_time=t - T // 4,
                          data=bytes(ros1.serialize_ros1(cmd, "std_msgs/msg/Float64")))
            msg = Ty["geometry_msgs/msg/PointStamped"](
                header=Ty["std_msgs/msg/Header"](seq=i, stamp=Ty["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9),
                                                 frame_id="f"),
                point=Ty["geometry_msgs/msg/Point"](x=float(d.y[i]), y=0.0, z=0.0))
            w.add_message(c_pt, log_time=t + 3_000_000, publish_time=t + 3_000_000,
                          data=bytes(ros1.serialize_ros1(msg, "geometry_msgs/msg/PointStamped")))
        w.finish()
    s = read_mcap_series(path, "/cmd.data", "/state.point.x")
    assert s.time_from == {"u": "log time", "y": "header.stamp"} and s.t[0] == T0
    assert np.array_equal(s.u, d.u) and np.array_equal(s.y, d.y)
    topics = {t["topic"]: t for t in inspect_mcap(path)["topics"]}
    assert topics["/state"]["time"] == "header.stamp" and "/state.point.x" in topics["/state"]["fields"]


def test_the_off_by_one_seen_by_inspect_and_fixed_by_u_offset(tmp_path, capsys):
    """Commands published 0.05 T after the measurement they answer: grid sample i gets u_{i-1} unless shifted."""
    d = generate(paper_system(), 4000, 0.02, seed=13)
    path = str(tmp_path / "loop.mcap")
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        s_cmd = w.register_msgdef("std_msgs/msg/Float64", "float64 data\n")
        s_state = w.register_msgdef("geometry_msgs/msg/PointStamped", POINT_STAMPED)
        for i in range(d.u.size):
            t = T0 + i * T
            w.write_message("/plant/state", s_state, {
                "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": ""},
                "point": {"x": float(d.y[i]), "y": 0.0, "z": 0.0}}, log_time=t)
            w.write_message("/plant/cmd", s_cmd, {"data": float(d.u[i])}, log_time=t + T // 20)
        w.finish()
    lag = {(g["after"], g["topic"]): g for g in inspect_mcap(path)["lags"]}
    assert lag[("/plant/state", "/plant/cmd")]["periods"] == pytest.approx(0.05, abs=0.005)
    s = read_mcap_series(path, "/plant/cmd.data", "/plant/state.point.x")
    assert np.array_equal(s.u, d.u[s.k]) and np.array_equal(s.y, d.y[s.k + 1])  # (u_{i-1}, y_i)
    rc, out, err = _cli(capsys, "identify", path, "--u", "/plant/cmd.data", "--y", "/plant/state.point.x",
                        "--u-offset", "-0.005", "--orders", "2", "2", "5", "--json")
    assert rc == 0, err
    assert json.loads(out)["b"] == identify(d.u, d.y, 2, 2, 5).model.b.tolist()  # (u_i, y_i): the clean pairs


def test_a_command_topic_that_ends_early_does_not_hold_the_measurements_back(tmp_path):
    """70,000 measurements after the last command: more than the resampler may keep pending, so the
    reader must tell it (from the summary's message counts) that the commands have ended."""
    path = str(tmp_path / "long.mcap")
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        cu = w.register_channel("/cmd", "json", 0)
        cy = w.register_channel("/meas", "json", 0)
        for i in range(72_000):
            t = T0 + i * 1_000_000
            if i < 2000:
                w.add_message(cu, log_time=t - 300_000, publish_time=t, data=b'{"v": %d}' % (i % 5))
            w.add_message(cy, log_time=t, publish_time=t, data=b'{"v": 0.5}')
        w.finish()
    s = read_mcap_series(path, "/cmd.v", "/meas.v")
    assert s.n == 2000 and s.counts["u_stale"] == 70_000  # a periodic command stream that stopped: gaps
    held = read_mcap_series(path, "/cmd.v", "/meas.v", hold=None)
    assert held.n == 72_000 and np.all(held.u[2000:] == 1999 % 5)  # held for ever

