"""Identify from a ROS 2 bag: messages/s read, decoded and resampled, peak memory at two file sizes.

    .venv/bin/python benchmarks/foreign_speed.py [--messages 1000000] [--small 250000]

1. Writes ROS 2 bags (rosbag2's layout: ``std_msgs/msg/Float64`` on
   ``/plant/cmd`` without stamp, ``geometry_msgs/msg/PointStamped`` on
   ``/plant/state`` with stamps, CDR little-endian, zstd chunks) of the paper
   system with jittered stamps, 0.1 % lost and 0.1 % duplicated messages, of
   ``--small`` and ``--messages`` messages (half each topic) into a temporary
   directory.  The CDR bytes are packed with ``struct`` for speed; the script
   checks that they equal what mcap-ros2-support's serialiser writes.
2. Decoder comparison on the first 100,000 messages: mcap-ros2-support and
   rosbags (the general decoder), and the fast path (:func:`online_wiener.decoders.cdr_fast_reader`).
3. In a fresh process per case (peak RSS: ``VmHWM`` of ``/proc/self/status``,
   which starts afresh at ``exec``; ``ru_maxrss`` would carry the parent's):
   ``read_mcap_series`` on each file, streaming (a sink that consumes the grid
   samples; memory bounded), collecting (the arrays ``identify`` uses), with
   the fast path and with the general decoder only (``cdr_fast_reader``
   patched to decline); default period (two passes: the median period, then
   the resampling) and ``--period`` given (one pass).
4. ``online-wiener identify BAG --u /plant/cmd.data --y /plant/state.point.x
   --orders 2 2 5 --json`` end to end (2SIV), wall time.

Target: >= 200,000 messages/s decoded and resampled (messages in the file /
time of the whole read, both passes), judged on the CPU time of the process
(``time.process_time``: steadier than wall time on the shared machine; both
are printed), peak memory of the streaming read not growing with the file (the
larger file within 10 % + 10 MB of the smaller one).  Exit code 0 when both
hold for the default (fast path, median period: two passes) streaming read.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import struct
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

T = 1_000_000  # 1 kHz
T0 = 1_700_000_000 * 10**9
SEP = "=" * 80
POINT_STAMPED = "\n".join(["std_msgs/Header header\ngeometry_msgs/Point point", SEP,
                           "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id", SEP,
                           "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec", SEP,
                           "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"])
FRAME = b"base_link\x00"


def cdr_float64(v: float) -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<d", v)


def cdr_point_stamped(sec: int, nsec: int, x: float) -> bytes:
    head = b"\x00\x01\x00\x00" + struct.pack("<iII", sec, nsec, len(FRAME)) + FRAME
    pad = (-(len(head) - 4)) % 8
    return head + b"\x00" * pad + struct.pack("<ddd", x, 0.0, 0.0)


def write_bag(path: str, messages: int, seed: int = 0) -> None:
    from mcap.writer import CompressionType, Writer

    from online_wiener.systems import generate, paper_system

    n = messages // 2
    d = generate(paper_system(), n, 0.025, seed=seed)
    rng = np.random.default_rng(seed)
    tu = T0 + np.arange(n) * T - 3 * T // 10 + rng.integers(-T // 20, T // 20, n)
    ty = T0 + np.arange(n) * T + rng.integers(-T // 20, T // 20, n)
    lost = rng.random((2, n)) < 0.001
    dup = rng.random((2, n)) < 0.001
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=1 << 20)
        w.start(profile="ros2", library="benchmarks/foreign_speed.py")
        s_cmd = w.register_schema("std_msgs/msg/Float64", "ros2msg", b"float64 data\n")
        s_state = w.register_schema("geometry_msgs/msg/PointStamped", "ros2msg", POINT_STAMPED.encode())
        c_cmd = w.register_channel("/plant/cmd", "cdr", s_cmd)
        c_state = w.register_channel("/plant/state", "cdr", s_state)
        u, y = d.u.tolist(), d.y.tolist()
        tul, tyl = tu.tolist(), ty.tolist()
        for i in range(n):
            for _ in range(0 if lost[0, i] else 1 + int(dup[0, i])):
                w.add_message(c_cmd, log_time=tul[i], publish_time=tul[i], data=cdr_float64(u[i]))
            t = tyl[i]
            for _ in range(0 if lost[1, i] else 1 + int(dup[1, i])):
                w.add_message(c_state, log_time=t + 200_000, publish_time=t + 200_000,
                              data=cdr_point_stamped(t // 10**9, t % 10**9, y[i]))
        w.finish()


def check_bytes() -> None:
    """The struct-packed CDR equals mcap-ros2-support's serialiser."""
    from mcap_ros2._dynamic import serialize_dynamic

    f64 = serialize_dynamic("std_msgs/msg/Float64", "float64 data\n")["std_msgs/msg/Float64"]
    ps = serialize_dynamic("geometry_msgs/msg/PointStamped", POINT_STAMPED)["geometry_msgs/msg/PointStamped"]
    assert f64({"data": 0.25}) == cdr_float64(0.25)
    want = ps({"header": {"stamp": {"sec": 5, "nanosec": 6}, "frame_id": "base_link"},
               "point": {"x": 1.5, "y": 0.0, "z": 0.0}})
    assert want == cdr_point_stamped(5, 6, 1.5), (want, cdr_point_stamped(5, 6, 1.5))


def decoder_comparison(path: str, count: int = 100_000) -> dict[str, float]:
    from mcap_ros2.decoder import DecoderFactory

    from online_wiener.decoders import DecoderSet, cdr_fast_reader, ros_name
    from online_wiener.mcap_scan import McapScan

    scan = McapScan(path)
    raw = []
    for ch, _lt, _pt, data in scan.messages():
        raw.append((ch, data))
        if len(raw) >= count:
            break
    out: dict[str, float] = {}
    factory = DecoderFactory()
    t0 = time.perf_counter()
    for ch, data in raw:
        factory.decoder_for(ch.message_encoding, scan.schemas[ch.schema_id])(data)
    out["mcap-ros2-support"] = len(raw) / (time.perf_counter() - t0)
    ds = DecoderSet()
    decs = {cid: ds.decoder_for(scan.schemas[ch.schema_id], "cdr") for cid, ch in scan.channels.items()}
    t0 = time.perf_counter()
    for ch, data in raw:
        decs[ch.id](data)
    out["rosbags"] = len(raw) / (time.perf_counter() - t0)
    store = ds.ros().store
    leaves = {"/plant/cmd": [("data",)], "/plant/state": [("point", "x"), ("header", "stamp", "sec"),
                                                           ("header", "stamp", "nanosec")]}
    fast = {cid: cdr_fast_reader(store, ros_name(scan.schemas[ch.schema_id].name), leaves[ch.topic])
            for cid, ch in scan.channels.items()}
    t0 = time.perf_counter()
    for ch, data in raw:
        fast[ch.id](data)
    out["fast path"] = len(raw) / (time.perf_counter() - t0)
    return out


def _case(path: str, mode: str, fast: bool, period: bool) -> dict[str, float]:
    """One read in this process (run in a child): wall time, messages, samples, peak RSS."""
    import online_wiener.foreign as foreign

    if not fast:
        foreign.cdr_fast_reader = lambda *a, **k: None  # the general decoder (rosbags) only
    taken = [0]

    def sink(res):
        for _ in res.drain():
            taken[0] += 1

    t0 = time.perf_counter()
    c0 = time.process_time()
    s = foreign.read_mcap_series(path, "/plant/cmd.data", "/plant/state.point.x",
                                 period=T if period else None, sink=sink if mode == "stream" else None)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    msgs = s.messages["u"] + s.messages["y"]
    return {"wall": wall, "cpu": cpu, "messages": msgs, "samples": s.counts["samples"],
            "taken": taken[0] if mode == "stream" else s.n, "rss_mb": peak_rss_mb(),
            "gaps": s.counts["gaps"], "period_ns": s.period}


def run_case(path: str, mode: str, fast: bool, period: bool) -> dict[str, float]:
    code = (f"import json, sys; sys.path.insert(0, {ROOT!r}); sys.path.insert(0, {HERE!r}); "
            f"import foreign_speed as b; print(json.dumps(b._case({path!r}, {mode!r}, {fast!r}, {period!r})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def peak_rss_mb() -> float:
    """This process's peak resident set (MB)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def baseline_rss() -> float:
    code = (f"import sys; sys.path.insert(0, {ROOT!r}); sys.path.insert(0, {HERE!r}); import online_wiener.foreign, "
            "rosbags.typesys, foreign_speed as b; print(b.peak_rss_mb())")
    return float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--small", type=int, default=250_000)
    ns = ap.parse_args(argv)
    check_bytes()
    with tempfile.TemporaryDirectory(prefix="foreign_speed_") as tmp:
        paths = {}
        for n in (ns.small, ns.messages):
            p = os.path.join(tmp, f"bag_{n}.mcap")
            t0 = time.perf_counter()
            write_bag(p, n)
            paths[n] = p
            print(f"wrote {p}: {n:,} messages, {os.path.getsize(p) / 1e6:.1f} MB in {time.perf_counter() - t0:.1f} s")
        print("decoders, first 100,000 messages (messages/s):")
        for name, rate in decoder_comparison(paths[ns.messages]).items():
            print(f"  {name:<18} {rate:>12,.0f}")
        print(f"baseline RSS after imports: {baseline_rss():.1f} MB")
        print(f"{'file':>10} {'read':<9} {'decoder':<8} {'period':<8} {'msgs/s wall':>12} {'msgs/s cpu':>11} "
              f"{'peak RSS MB':>11} {'samples':>9} {'gaps':>5}")
        results = {}
        for fast in (True, False):
            for period in (False, True):
                for mode in ("stream", "collect"):
                    for n in (ns.small, ns.messages):
                        r = run_case(paths[n], mode, fast, period)
                        results[(n, mode, fast, period)] = r
                        print(f"{n:>10,} {mode:<9} {'fast' if fast else 'rosbags':<8} "
                              f"{'given' if period else 'median':<8} {r['messages'] / r['wall']:>12,.0f} "
                              f"{r['messages'] / r['cpu']:>11,.0f} {r['rss_mb']:>11.1f} {r['samples']:>9,} "
                              f"{r['gaps']:>5}")
        cmd = [sys.executable, "-m", "online_wiener.cli", "identify", paths[ns.messages], "--u", "/plant/cmd.data",
               "--y", "/plant/state.point.x", "--orders", "2", "2", "5", "--json"]
        t0 = time.perf_counter()
        out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        wall = time.perf_counter() - t0
        doc = json.loads(out.stdout) if out.returncode == 0 else {}
        print(f"online-wiener identify (2SIV) on {ns.messages:,} messages: exit {out.returncode}, {wall:.1f} s wall, "
              f"a = {doc.get('a')}")
    big, small = results[(ns.messages, "stream", True, False)], results[(ns.small, "stream", True, False)]
    rate = big["messages"] / big["cpu"]
    flat = big["rss_mb"] <= 1.1 * small["rss_mb"] + 10
    ok = rate >= 200_000 and flat and big["taken"] == big["samples"]
    print(f"target: >= 200,000 messages/s of CPU time (streaming, fast path, median period): {rate:,.0f} "
          f"{'met' if rate >= 200_000 else 'NOT met'}; peak RSS {small['rss_mb']:.1f} MB at {ns.small:,} and "
          f"{big['rss_mb']:.1f} MB at {ns.messages:,} messages: {'flat' if flat else 'GROWS'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
