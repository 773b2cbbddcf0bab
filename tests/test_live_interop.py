"""Live interop on real Zenoh sessions: ROS 2 streams in (rmw_zenoh), ROS 2 and Foxglove out.

A publisher behaves like rmw_zenoh (``Ros2Publisher``: keys with type hashes, CDR payloads
serialised by rosbags, attachments, liveliness tokens): a ``std_msgs/msg/Float64`` command
without stamp (timed by the attachment's source timestamp) and a
``geometry_msgs/msg/PointStamped`` measurement with ``header.stamp``, both jittered, one
command lost.  ``online-wiener serve --u ros2:... --y ros2:...`` runs in a subprocess; the
test checks the live estimates against batch ML on the clean arrays, the recording with
``replay --compare``, the ROS 2 estimates with rosbags' decoder and the Foxglove channel
with a WebSocket client.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from online_wiener.batch import identify
from online_wiener.mcap_io import read_recording
from online_wiener.model import WienerModel
from online_wiener.rmw_zenoh import Ros2Publisher, decode_attachment, parse_topic_key, subscription_key
from online_wiener.ros2_msg import WIENER_ESTIMATE, WIENER_ESTIMATE_HASH, WIENER_ESTIMATE_MSG
from online_wiener.service import config_from_file
from online_wiener.systems import generate, paper_system
from online_wiener.transport import free_port, wait_matching
from online_wiener.errors import ConfigError


N = 20_000
PERIOD_NS = 1_000_000  # 1 kHz sample clock (the stamps; publishing is as fast as the service takes it)
T0 = 1_765_000_000_000_000_000
LOST = 7000  # the command of this sample is never published
BATCH = 250  # pairs published before waiting for the service to have received them
DEADLINE = 60.0
# the type hashes ROS 2 (Jazzy) gives these standard messages
FLOAT64_HASH = "RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a"
POINT_STAMPED_HASH = "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897"


def _ros_store():
    """rosbags' type store: the standard messages (an independent CDR codec)."""
    return get_typestore(Stores.LATEST)


def _publish(session, data, store, status, rng):
    """Publish u as Float64 (no stamp) and y as PointStamped (stamped), jittered, command LOST lost."""
    Float64 = store.types["std_msgs/msg/Float64"]
    PointStamped = store.types["geometry_msgs/msg/PointStamped"]
    Header, Time, Point = (store.types[n] for n in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time",
                                                    "geometry_msgs/msg/Point"))
    ju = rng.uniform(-0.1, 0.1, N) * PERIOD_NS
    jy = rng.uniform(-0.1, 0.1, N) * PERIOD_NS
    # BLOCK (rmw_zenoh's choice for a keep-all history): on a loaded machine nothing is lost but LOST
    block = zenoh.CongestionControl.BLOCK
    with Ros2Publisher(session, 0, "/plant/cmd", "std_msgs/msg/Float64", FLOAT64_HASH,
                       node="plant", congestion_control=block) as pu, \
            Ros2Publisher(session, 0, "/plant/state", "geometry_msgs/msg/PointStamped",
                          POINT_STAMPED_HASH, node="plant", congestion_control=block) as py:
        assert wait_matching([pu.publisher, py.publisher], DEADLINE), "the service did not subscribe"
        sent = 0
        for a in range(0, N, BATCH):
            for i in range(a, min(N, a + BATCH)):
                tu = T0 + i * PERIOD_NS - int(0.3 * PERIOD_NS) + int(ju[i])   # in force before y_i is measured
                ty = T0 + i * PERIOD_NS + int(jy[i])
                if i != LOST:
                    pu.put(store.serialize_cdr(Float64(data=float(data.u[i])), "std_msgs/msg/Float64"), tu)
                    sent += 1
                msg = PointStamped(header=Header(stamp=Time(sec=ty // 10**9, nanosec=ty % 10**9), frame_id="plant"),
                                   point=Point(x=float(data.y[i]), y=0.0, z=0.0))
                py.put(store.serialize_cdr(msg, "geometry_msgs/msg/PointStamped"))  # attachment: now, not used
            want_u, want_y = sent, min(N, a + BATCH)
            status(lambda s, wu=want_u, wy=want_y: s["messages"]["u"] >= wu and s["messages"]["y"] >= wy,
                   f"messages up to {a}")
    return sent


def _params(model):
    return np.concatenate([model.a, model.b, model.gamma])


@pytest.mark.integration
def test_ros2_streams_in_ros2_and_foxglove_out_replay_equal(router, tmp_path, foxglove_client, serve_tools):
    Service, Client, wait_until = serve_tools.Service, serve_tools.Client, serve_tools.wait_until
    foxglove_read, strict_json = foxglove_client
    data = generate(paper_system(), N, sigma=0.025, seed=11)
    recdir = tmp_path / "rec"
    fox_port = free_port()
    svc = Service(tmp_path, "--connect", router, "--plant", "line1", "--u", "ros2:/plant/cmd.data",
                  "--y", "ros2:/plant/state.point.x", "--period", "0.001", "--every", "50", "--refine", "ml",
                  "--record", str(recdir), "--ros2-out", "--foxglove", str(fox_port), "--max-wait", "5")
    cl = Client(router)
    store = _ros_store()
    store.register(get_types_from_msg(WIENER_ESTIMATE_MSG, WIENER_ESTIMATE))
    ros_out, ros_lock = [], threading.Lock()

    def on_ros(sample):
        with ros_lock:
            ros_out.append((str(sample.key_expr), sample.payload.to_bytes(),
                            None if sample.attachment is None else sample.attachment.to_bytes()))

    cl.ents.append(cl.session.declare_subscriber(subscription_key(0, "/line1/wiener_estimate"), on_ros))
    cl.subscribe_estimates("line1")
    fox: dict = {}
    try:
        # the Foxglove viewer, connected while the samples flow
        wait_until(lambda: "ready" in svc.log(), what="service ready")

        def viewer():
            try:
                fox["result"] = asyncio.run(foxglove_read(fox_port, "/wiener/line1/estimate", 20))
            except BaseException as exc:  # reported below
                fox["error"] = exc

        th = threading.Thread(target=viewer, daemon=True)
        th.start()
        wait_until(lambda: cl.status("line1"), what="status")
        sent = _publish(cl.session, data, store,
                        lambda cond, what: cl.wait_status("line1", cond, what), np.random.default_rng(5))
        th.join(timeout=DEADLINE)
        st = cl.wait_status("line1", lambda s: s["time_pairing"]["samples"] >= N - 2, "grid samples")
        tokens = [str(r.ok.key_expr) for r in cl.session.liveliness().get("@ros2_lv/0/**", timeout=3.0) if r.ok]
        rc = svc.terminate()
        assert rc == 0, svc.log()
        wait_until(lambda: any(json.loads(m)["n"] >= N - 10 for m in cl.got()), what="last estimate")
    finally:
        cl.close()
        svc.kill()
    assert sent == N - 1
    tp = st["time_pairing"]
    assert st["messages"] == {"u": N - 1, "y": N} and st["rejected"] == 0
    assert (st["gaps"], st["gap_samples"], st["late"], st["duplicates"]) == (1, 1, 0, 0)  # the grid's counters
    assert tp["time_sources"]["u"]["attachment"] == N - 1 and tp["time_sources"]["y"]["header"] == N
    assert tp["gap_samples"] == 1 and tp["gaps"] == 1 and tp["u_stale"] == 1  # the lost command
    assert tp["max_hold_ns"] is not None
    # ---- live estimate vs batch ML on the clean arrays
    live = [json.loads(m) for m in cl.got()]
    final = max(live, key=lambda m: m["n"])
    truth = paper_system()
    ml = identify(data.u, data.y, 2, 2, 5, method="ml").model
    live_model = WienerModel(np.array(final["a"]), np.array(final["b"]), np.array(final["gamma"]))
    err_live = np.linalg.norm(_params(live_model) - _params(truth))
    err_ml = np.linalg.norm(_params(ml) - _params(truth))
    print(f"parameter error norm: live {err_live:.3e}, batch ML {err_ml:.3e}, ratio {err_live / err_ml:.3f}")
    assert err_live <= 2 * err_ml, (err_live, err_ml)
    # ---- the recording: resampled u/y, seq = grid index; replay --compare all equal
    files = sorted(recdir.glob("*.mcap"))
    assert len(files) == 1
    rec = read_recording(str(files[0]), plant="line1")
    pd = rec.plant("line1")
    assert pd.n == N - 1 and list(pd.seq[LOST - 1:LOST + 1]) == [LOST - 1, LOST + 1]
    assert rec.meta_json("streams") == {"u": "ros2:/plant/cmd.data", "y": "ros2:/plant/state.point.x",
                                        "period_ns": PERIOD_NS, "hold": "auto", "ros_domain": 0}
    np.testing.assert_array_equal(pd.u[:LOST], data.u[:LOST])
    np.testing.assert_array_equal(pd.y, np.delete(data.y, LOST))
    p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "replay", str(files[0]), "--compare"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    # ---- ROS 2 out: what an unpinned subscriber received, decoded by rosbags
    assert ros_out, "no ROS 2 estimate"
    by_seq = {m["seq"]: m for m in live}
    for k, payload, att in ros_out:
        tk = parse_topic_key(k)
        assert (tk.topic, tk.type_name, tk.type_hash) == ("/line1/wiener_estimate", WIENER_ESTIMATE,
                                                          WIENER_ESTIMATE_HASH)
        assert att is not None and decode_attachment(att).sequence_number >= 1
        m = store.deserialize_cdr(payload, WIENER_ESTIMATE)
        j = by_seq[m.seq]
        assert m.n == j["n"] and m.stage == j["stage"] and m.stamp.sec * 10**9 + m.stamp.nanosec == j["t"]
        for f in ("a", "b", "gamma"):
            np.testing.assert_array_equal(getattr(m, f), np.array(j[f], dtype=float))
    assert [decode_attachment(a).sequence_number for _, _, a in ros_out] == list(range(1, len(ros_out) + 1))
    assert any("/MP/" in t and "%line1%wiener_estimate" in t for t in tokens), tokens
    # ---- Foxglove: plottable estimates, log time = sample time
    assert "error" not in fox, fox.get("error")
    channels, frames = fox["result"]
    assert {f"/wiener/line1/{k}" for k in ("u", "y", "estimate", "model")} <= set(channels)
    assert len(frames) == 20
    for log_time, payload in frames:
        msg = strict_json(payload)
        assert log_time == msg["t"] and msg["t"] == by_seq[msg["seq"]]["t"]
        assert len(msg["gamma"]) == 6


def test_interop_options_are_checked(tmp_path):
    ok = dict(plants=["line1"], u="ros2:/plant/cmd.data", y="ros2:/plant/state.point.x", period=0.001)
    assert config_from_file(None, **ok).timed
    for bad, needle in [({"y": None}, "go together"), ({"period": None}, "period"), ({"plants": ["*"]}, "one plant"),
                        ({"u": "ros2:/plant/cmd"}, "no field"), ({"u": "ros2:plant//x.data"}, "ros2"),
                        ({"hold": "sometimes"}, "hold"), ({"ros_domain": 999}, "domain"),
                        ({"period": -1.0}, "period"), ({"foxglove": "a:b:1"}, "Foxglove")]:
        with pytest.raises(ConfigError, match=needle):
            config_from_file(None, **{**ok, **bad})
    with pytest.raises(ConfigError, match="ROS 2 name"):
        config_from_file(None, plants=["line-1"], ros2_out=True)
    p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "serve", "--u", "ros2:/a.data"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


MEAS_MSG = "std_msgs/Header header\nfloat64[] values\n"


@pytest.mark.integration
def test_json_command_and_custom_ros2_type_from_a_msg_file(router, tmp_path, serve_tools):
    """u: JSON with any field names (stamped); y: a custom ROS 2 type given by --msg-file; bad messages counted."""
    n, period = 3000, 1_000_000
    data = generate(paper_system(), n, sigma=0.025, seed=4)
    msg_file = tmp_path / "lab_msgs" / "msg" / "Meas.msg"
    msg_file.parent.mkdir(parents=True)
    msg_file.write_text(MEAS_MSG)
    store = _ros_store()
    store.register(get_types_from_msg(MEAS_MSG, "lab_msgs/msg/Meas"))
    Meas, Header, Time = (store.types[k] for k in ("lab_msgs/msg/Meas", "std_msgs/msg/Header",
                                                   "builtin_interfaces/msg/Time"))
    recdir = tmp_path / "rec"
    svc = serve_tools.Service(tmp_path, "--connect", router, "--plant", "rig1", "--u", "lab/rig1/io.cmd.u",
                              "--y", "ros2:/lab/meas.values[1]", "--msg-file", str(msg_file), "--period", "0.001",
                              "--hold", "inf", "--record", str(recdir), "--every", "100", "--ros-domain", "3")
    cl = serve_tools.Client(router)
    try:
        pu = cl.publisher("lab/rig1/io")
        with Ros2Publisher(cl.session, 3, "/lab/meas", "lab_msgs/msg/Meas", "RIHS01_" + "0" * 64,
                           congestion_control=zenoh.CongestionControl.BLOCK) as py, \
                Ros2Publisher(cl.session, 3, "/lab/meas", "other_msgs/msg/Unknown", "RIHS01_" + "1" * 64) as other:
            assert wait_matching([pu, py.publisher], DEADLINE)
            pu.put(b"not json")
            pu.put(json.dumps({"cmd": {"v": 1.0}}).encode())  # no field cmd.u
            other.put(b"\x00\x01\x00\x00" + bytes(8))  # a type the service has no definition of
            for a in range(0, n, BATCH):
                for i in range(a, min(n, a + BATCH)):
                    t = T0 + i * period
                    tu = t - period // 3
                    pu.put(json.dumps({"header": {"stamp": {"sec": tu // 10**9, "nanosec": tu % 10**9}},
                                       "cmd": {"u": float(data.u[i])}}).encode())
                    m = Meas(header=Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id=""),
                             values=np.array([0.0, float(data.y[i])]))
                    py.put(store.serialize_cdr(m, "lab_msgs/msg/Meas"))
                k = min(n, a + BATCH)
                cl.wait_status("rig1", lambda s, k=k: s["messages"]["u"] >= k and s["messages"]["y"] >= k, f"up to {k}")
        st = cl.wait_status("rig1", lambda s: s["time_pairing"]["samples"] >= n - 1, "grid samples")
        assert svc.terminate() == 0, svc.log()
    finally:
        cl.close()
        svc.kill()
    assert st["rejected_reasons"] == {"not_json": 1, "u_field": 1, "unknown_type": 1}, st["rejected_reasons"]
    tp = st["time_pairing"]
    assert tp["time_sources"]["u"]["header"] == n and tp["time_sources"]["y"]["header"] == n
    assert tp["gap_samples"] == 0 and tp["max_hold_ns"] is None
    pd = read_recording(str(sorted(recdir.glob("*.mcap"))[0]), plant="rig1").plant("rig1")
    assert pd.n == n and list(pd.seq) == list(range(n))
    np.testing.assert_array_equal(pd.u, data.u)
    np.testing.assert_array_equal(pd.y, data.y)
    np.testing.assert_array_equal(pd.t, T0 + np.arange(n) * period)
    p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "replay", str(sorted(recdir.glob("*.mcap"))[0]),
                        "--compare"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
