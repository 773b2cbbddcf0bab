"""Load benchmark of the Zenoh identifier service (``online-wiener serve``).

Phases (each ``--seconds`` long, default 30): single-sample messages at 1, 5
and 10 kHz, and batch messages (``--batch`` samples each, default 100) at
100 000 samples/s (``batch``) and at 200 000 samples/s (``batch200k``, the target of a
batched service).  Topology: a Zenoh router (subprocess), the service
(subprocess, client of the router, a fresh process per phase), this process
(client) publishing u/y with congestion control BLOCK, and a probe process
(client) subscribing to the estimates.  All on loopback, multicast scouting off.

Measured per phase:

* **lost**: samples published minus samples the service aligned and fed to
  the identifier (``pairs`` in its status) once its backlog has drained (at
  most ``--drain`` seconds); ``gap_samples`` is the part the service counted
  as missing (its receive channels drop their oldest message when full);
* **latency**: from the publication of ``y_i`` (this process's clock, just
  before ``put``) to the arrival at the probe of the estimate that includes sample
  ``i``.  The service publishes an estimate every K samples: K = 10 (``--every``, the
  service's default) for the single-sample phases (the latency of every K-th
  sample, the one that triggers an estimate, is measured; with K = 1 that of
  every sample), K = batch for
  the batch phase (an estimate per batch; the latency is that of the batch's
  last sample, published with the batch).  Estimates that arrive after the
  phase (backlog drain) are included, so a service that falls behind shows
  its queueing delay;
* **CPU** of the service process (utime + stime from ``/proc/<pid>/stat``)
  during the phase, in % of one core.

With ``--baseline`` each single-sample phase is run a second time against a
bare echo process in place of the service (the same receive path,
:class:`online_wiener.transport.Inbox`, and a parse of each ``y``, but no
identifier): the share of the latency that is transport and scheduling.

Run: ``.venv/bin/python benchmarks/service_load.py [--seconds 30] [--every K] [--phases 1k,5k,10k,batch,batch200k]
[--record DIR] [--baseline]`` (the recording files of a phase are removed after it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import zenoh  # noqa: E402

from online_wiener.mcap_io import sample_payload  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402
from online_wiener.transport import (  # noqa: E402
    batch_payload,
    close_session,
    free_port,
    loopback_endpoint,
    open_session,
    wait_matching,
    zenoh_config,
)


from _procs import cpu_seconds, host_steal_seconds, start_router, stop_proc  # noqa: E402

#: The receiving end of the latency: a process of its own that only subscribes to the estimates and
#: takes the arrival time in the callback (in the publishing process the callback would wait for
#: the interpreter lock held by the publishing loop, and that wait would be measured).  It writes
#: ``[[arrival ns, seq], ...]`` to the file argv[3] when its stdin closes.  argv: endpoint, key, file.
PROBE_PROGRAM = r"""
import json, sys, time
from online_wiener.transport import close_session, open_session, zenoh_config
ep, key, out = sys.argv[1:4]
got = []
s = open_session(zenoh_config(connect=[ep]))
sub = s.declare_subscriber(key, lambda sample: got.append((time.time_ns(), sample.payload.to_bytes())))
print("up", flush=True)
sys.stdin.read()
close_session(s, [sub])
with open(out, "w") as f:
    json.dump([(t, json.loads(p)["seq"]) for t, p in got], f)
"""

#: ``--baseline``: a bare echo in place of the service (same receive path, no identifier): it parses
#: each ``y`` message and publishes ``{"seq": s}`` for every K-th, and answers ``status`` with the
#: counters this script reads.  argv: endpoint, plant, K.
ECHO_PROGRAM = r"""
import json, signal, sys, time
import zenoh
from online_wiener.transport import Inbox, close_session, open_session, parse_payload, zenoh_config
ep, plant, every = sys.argv[1], sys.argv[2], int(sys.argv[3])
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
s = open_session(zenoh_config(connect=[ep]))
inbox = Inbox(s, "wiener", [plant], 65536)
pub = s.declare_publisher(f"wiener/{plant}/estimate")
qs = s.declare_queryable(f"wiener/{plant}/status", zenoh.handlers.FifoChannel(64))
st = {"pairs": 0, "pending": 0, "gap_samples": 0, "seq": None, "rate_hz": 0.0}
idle = time.monotonic()
while not stop:
    items = inbox.take(512)
    for _, kind, data in items:
        if kind == "y":
            seq = parse_payload(data).seq
            st["pairs"] += 1
            if (seq + 1) % every == 0:
                pub.put(json.dumps({"seq": seq}))
                st["seq"] = seq
    q = qs.try_recv()
    if q is not None:
        q.reply(q.key_expr, json.dumps(st))
        q.drop()
    now = time.monotonic()
    if items:
        idle = now
    else:
        inbox.wait(now - idle)
inbox.undeclare()
close_session(s, [qs, pub])
"""


def status(session, plant: str) -> dict | None:
    for rep in session.get(f"wiener/{plant}/status", timeout=3.0):
        if rep.ok is not None:
            return json.loads(rep.ok.payload.to_bytes())
    return None


def run_phase(ep: str, label: str, rate: float, batch: int, every: int, seconds: float, data, queue: int,
              drain: float, router_pid: int, record: str | None = None, echo: bool = False) -> dict:
    plant = f"bench-{label}{'-echo' if echo else ''}"
    if record:
        os.makedirs(record, exist_ok=True)
        record = tempfile.mkdtemp(prefix=f"{label}-", dir=record)
    log = open(os.path.join(os.environ.get("TMPDIR", "/tmp"), f"service_load_{label}.log"), "wb")
    if echo:
        cmd = [sys.executable, "-c", ECHO_PROGRAM, ep, plant, str(every)]
    else:
        cmd = [sys.executable, "-m", "online_wiener.cli", "serve", "--connect", ep, "--plant", plant,
               "--every", str(every), "--queue", str(queue), *(["--record", record] if record else [])]
    probe_out = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"service_load_{label}_{os.getpid()}.json")
    probe = subprocess.Popen([sys.executable, "-c", PROBE_PROGRAM, ep, f"wiener/{plant}/estimate", probe_out],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    if probe.stdout.readline().strip() != "up":
        stop_proc(probe)
        raise RuntimeError("the estimate probe did not start")
    svc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    sess = open_session(zenoh_config(connect=[ep]))
    ents = []
    got: list[tuple[int, int]] = []
    try:
        block = zenoh.CongestionControl.BLOCK
        pu = sess.declare_publisher(f"wiener/{plant}/u", congestion_control=block)
        py = sess.declare_publisher(f"wiener/{plant}/y", congestion_control=block)
        ents += [pu, py]
        if not wait_matching([pu, py], 30.0):
            raise RuntimeError("the service did not subscribe within 30 s")
        deadline = time.monotonic() + 30.0
        while status(sess, plant) is None:  # the service is up once it answers its status
            if time.monotonic() > deadline:
                raise RuntimeError("the service did not answer its status within 30 s")
        n_total = int(round(rate * seconds))
        pub_ns = np.zeros(n_total, dtype=np.int64)
        u, y = data.u.tolist(), data.y.tolist()
        nd = len(u)
        period = 1.0 / rate
        dt_ns = int(round(1e9 / rate))
        cpu0 = cpu_seconds(svc.pid)
        others0 = cpu_seconds(router_pid), cpu_seconds(os.getpid())
        steal0 = host_steal_seconds()
        t0 = time.monotonic()
        t0_ns = time.time_ns()
        i = 0
        behind = 0.0
        while i < n_total:
            j = min(i + batch, n_total)
            due = t0 + (j - 1) * period
            while True:
                ahead = due - time.monotonic()
                if ahead <= 2e-4:
                    break
                time.sleep(ahead if ahead < 0.02 else 0.01)
            behind = max(behind, time.monotonic() - due)
            t = t0_ns + i * dt_ns
            if batch == 1:
                k = i % nd
                pu.put(sample_payload(i, t, u[k]))
                pub_ns[i] = time.time_ns()
                py.put(sample_payload(i, t, y[k]))
            else:
                ks = [(s % nd) for s in range(i, j)]
                pu.put(batch_payload(i, t, dt_ns, [u[k] for k in ks]))
                pub_ns[i:j] = time.time_ns()
                py.put(batch_payload(i, t, dt_ns, [y[k] for k in ks]))
            i = j
        wall = time.monotonic() - t0
        cpu = cpu_seconds(svc.pid) - cpu0
        router_cpu = cpu_seconds(router_pid) - others0[0]
        pub_cpu = cpu_seconds(os.getpid()) - others0[1]
        steal = host_steal_seconds() - steal0
        st_end = status(sess, plant) or {}
        # drain: wait until every published pair is processed, or no progress for 5 s, or --drain
        end = time.monotonic() + drain
        last, last_change = -1, time.monotonic()
        st = st_end
        while time.monotonic() < end:
            st = status(sess, plant) or st
            done = st.get("pairs", 0) + st.get("gap_samples", 0)
            if done >= n_total and st.get("pending", 0) == 0:
                break
            if done != last:
                last, last_change = done, time.monotonic()
            elif time.monotonic() - last_change > 5.0:
                break
            time.sleep(0.2)
        time.sleep(1.0)  # the last estimates in flight
        probe.stdin.close()
        probe.wait(timeout=30)
        with open(probe_out) as f:
            got = [tuple(x) for x in json.load(f)]
    finally:
        close_session(sess, ents)
        stop_proc(svc)
        stop_proc(probe)
        if os.path.exists(probe_out):
            os.remove(probe_out)
        log.close()
        rec_mb = 0.0
        if record:
            rec_mb = sum(os.path.getsize(os.path.join(record, f)) for f in os.listdir(record)) / 1e6
            shutil.rmtree(record, ignore_errors=True)
    lat, late = [], []
    for rns, s in got:
        if 0 <= s < n_total and pub_ns[s]:
            lat.append(rns - pub_ns[s])
            if s >= rate:  # the samples after the first second
                late.append(rns - pub_ns[s])
    lat = np.array(lat, dtype=float) / 1e6
    late = np.array(late, dtype=float) / 1e6
    return {
        "phase": label + (" echo" if echo else ""), "rate": rate, "batch": batch, "every": every, "published": n_total,
        "achieved_rate": n_total / wall, "behind_ms": behind * 1e3,
        "processed_in_phase": st_end.get("pairs", 0), "processed": st.get("pairs", 0),
        "lost": n_total - st.get("pairs", 0), "gap_samples": st.get("gap_samples", 0),
        "rejected": st.get("rejected", 0), "estimates": len(got),
        "lat_p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "lat_p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "lat_max": float(lat.max()) if lat.size else float("nan"),
        "lat_p99_late": float(np.percentile(late, 99)) if late.size else float("nan"),
        "cpu_pct": 100.0 * cpu / wall, "service_rate": st_end.get("rate_hz", 0.0),
        "router_cpu_pct": 100.0 * router_cpu / wall, "pub_cpu_pct": 100.0 * pub_cpu / wall, "rec_mb": rec_mb,
        "steal_ms": 1e3 * steal,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="seconds per phase (default 30)")
    ap.add_argument("--batch", type=int, default=100, help="samples per batch message (default 100)")
    ap.add_argument("--queue", type=int, default=65536, help="capacity of each service receive channel in messages")
    ap.add_argument("--drain", type=float, default=60.0, help="max seconds to wait for the backlog (default 60)")
    ap.add_argument("--phases", default="1k,5k,10k,batch", help="comma list of 1k,5k,10k,batch,batch200k")
    ap.add_argument("--record", metavar="DIR", default=None,
                    help="run the service with --record DIR (MCAP recording of every sample and estimate)")
    ap.add_argument("--every", type=int, default=10,
                    help="K of the single-sample phases (default 10, the service's default; "
                         "1: an estimate, and a latency, per sample)")
    ap.add_argument("--baseline", action="store_true",
                    help="after each single-sample phase, the same phase against a bare echo process "
                         "(same receive path, no identifier): the transport's share of the latency")
    ns = ap.parse_args(argv)
    k1 = ns.every
    phases = {"1k": (1000.0, 1, k1), "5k": (5000.0, 1, k1), "10k": (10000.0, 1, k1),
              "batch": (100000.0, ns.batch, ns.batch), "batch200k": (200000.0, ns.batch, ns.batch)}
    todo = [p.strip() for p in ns.phases.split(",") if p.strip()]
    for p in todo:
        if p not in phases:
            ap.error(f"unknown phase {p!r}")
    data = generate(paper_system(), 200_000, 0.025, seed=0)  # cycled for longer phases
    ep = loopback_endpoint(free_port())
    router = start_router(ep)
    rows = []
    try:
        for p in todo:
            rate, batch, every = phases[p]
            print(f"phase {p}: {rate:.0f} samples/s, {batch} sample(s)/message, estimate every {every}, "
                  f"{ns.seconds:g} s ...", flush=True)
            rows.append(run_phase(ep, p, rate, batch, every, ns.seconds, data, ns.queue, ns.drain, router.pid,
                                  ns.record))
            if ns.baseline and batch == 1:
                print(f"phase {p} against the bare echo ...", flush=True)
                rows.append(run_phase(ep, p, rate, batch, every, ns.seconds, data, ns.queue, ns.drain, router.pid,
                                      echo=True))
    finally:
        stop_proc(router)
    print()
    print(f"service load, {ns.seconds:g} s per phase, router + service + publisher on one host "
          f"({os.cpu_count()} cores), loopback; recording: {ns.record or 'off'}")
    hdr = (f"{'phase':<9} {'rate/s':>8} {'batch':>5} {'K':>4} {'published':>10} {'processed':>10} {'lost':>8} "
           f"{'gapped':>7} {'estimates':>9} {'p50 ms':>9} {'p99 ms':>9} {'1s+ p99':>8} {'max ms':>9} {'cpu %':>6} "
           f"{'svc/s':>8} {'router%':>7} {'pub%':>5} {'steal ms':>8}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['phase']:<9} {r['achieved_rate']:8.0f} {r['batch']:5d} {r['every']:4d} {r['published']:10d} "
              f"{r['processed']:10d} {r['lost']:8d} {r['gap_samples']:7d} {r['estimates']:9d} "
              f"{r['lat_p50']:9.2f} {r['lat_p99']:9.2f} {r['lat_p99_late']:8.2f} {r['lat_max']:9.1f} {r['cpu_pct']:6.0f} "
              f"{r['service_rate']:8.0f} {r['router_cpu_pct']:7.0f} {r['pub_cpu_pct']:5.0f} {r['steal_ms']:8.0f}")
    print()
    print("lost = published - processed after the drain; gapped = samples the service counted as missing "
          "(gap_samples: dropped by its full receive channels, or never received)")
    print("latency = y publication -> arrival at the probe process of the estimate including that sample, "
          "measured for the sample that triggers each estimate (K=1: every sample; K>1: every K-th; "
          "batch: last sample of each batch); 1s+ p99 = the p99 of the samples after the phase's first second "
          "(the start: the identifier's early stages cost the most per estimate)")
    print("svc/s = samples/s the service fed to the identifier (status rate_hz, last 5 s of the phase)")
    if ns.record:
        print("recorded: " + ", ".join(f"{r['phase']} {r['rec_mb']:.1f} MB" for r in rows))
    print(f"cpu % / router% / pub% = CPU of the service (or echo), the router and this publishing process, in % of one "
          f"core (the host has {os.cpu_count()})")
    print("steal ms = CPU time the hypervisor took from the machine's CPUs during the phase (/proc/stat, the CPUs' "
          "sum: a stop of the whole machine for 100 ms counts 100 ms per CPU), in which every sample in flight waits "
          "(see host_freezes.py)")
    if ns.baseline:
        print("echo = the same phase against a bare echo process (no identifier; svc/s not reported)")
    ok10 = [r for r in rows if r["phase"] == "10k"]
    if ok10:
        r = ok10[0]
        print(f"target 10 kHz: lost {r['lost']} (target 0), p99 {r['lat_p99']:.2f} ms (target <= 5 ms): "
              f"{'met' if r['lost'] == 0 and r['lat_p99'] <= 5.0 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
