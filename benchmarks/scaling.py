"""Scaling on Zenoh: two identifier services behind one router share 20 plants by key expression.

Topology (all loopback, multicast scouting off): one Zenoh router
(subprocess); service A (``serve --plant 'plant-0$*'``: plants plant-00..09)
and service B (``serve --plant 'plant-1$*'``: plant-10..19), both clients of
the router, in their own processes; this process publishes ``--samples``
samples per plant (batch messages) for the 20 plants plus one plant that no
service owns, and subscribes to ``wiener/*/estimate``.

Checks that every plant is identified exactly once: one status reply per
plant (from the expected service), one liveliness token per plant, ``n`` equal
to the samples published, exactly ``samples / K`` estimates per plant (no
plant estimated twice), and nothing for the unowned plant.

Run: ``.venv/bin/python benchmarks/scaling.py [--samples 2000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import zenoh  # noqa: E402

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

from _procs import cpu_seconds, start_router, stop_proc  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000, help="samples per plant (default 2000)")
    ap.add_argument("--every", type=int, default=50, help="estimate every K samples (default 50)")
    ap.add_argument("--batch", type=int, default=100, help="samples per message (default 100)")
    ap.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for all plants (default 180)")
    ns = ap.parse_args(argv)
    if ns.samples % ns.every or ns.samples % ns.batch:
        ap.error("--samples must be a multiple of --every and of --batch")
    plants = [f"plant-{i:02d}" for i in range(20)]
    owners = {"A": "plant-0$*", "B": "plant-1$*"}
    ep = loopback_endpoint(free_port())
    router = start_router(ep)
    procs: dict[str, subprocess.Popen] = {}
    sess = None
    ents = []
    rc = 1
    try:
        for name, expr in owners.items():
            procs[name] = subprocess.Popen(
                [sys.executable, "-m", "online_wiener.cli", "serve", "--connect", ep, "--plant", expr,
                 "--every", str(ns.every)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        pid_owner = {p.pid: name for name, p in procs.items()}
        sess = open_session(zenoh_config(connect=[ep]))
        counts: dict[str, int] = {}
        lock = threading.Lock()

        def on_est(sample):
            plant = str(sample.key_expr).split("/")[1]
            with lock:
                counts[plant] = counts.get(plant, 0) + 1

        ents.append(sess.declare_subscriber("wiener/*/estimate", on_est))
        block = zenoh.CongestionControl.BLOCK
        pubs = {}
        for p in plants + ["other-1"]:
            pubs[p] = (sess.declare_publisher(f"wiener/{p}/u", congestion_control=block),
                       sess.declare_publisher(f"wiener/{p}/y", congestion_control=block))
            ents += list(pubs[p])
        if not wait_matching([x for p in plants for x in pubs[p]], 60.0):
            raise RuntimeError("the services did not subscribe to every plant within 60 s")
        data = {p: generate(paper_system(), ns.samples, 0.025, seed=k) for k, p in enumerate(plants + ["other-1"])}
        cpu0 = {n: cpu_seconds(p.pid) for n, p in procs.items()}
        t0 = time.monotonic()
        for k in range(0, ns.samples, ns.batch):
            for p in plants + ["other-1"]:
                d = data[p]
                pubs[p][0].put(batch_payload(k, k * 1000, 1000, d.u[k:k + ns.batch]))
                pubs[p][1].put(batch_payload(k, k * 1000, 1000, d.y[k:k + ns.batch]))
        t_pub = time.monotonic() - t0

        def statuses():
            out: dict[str, list[dict]] = {}
            for rep in sess.get("wiener/*/status", timeout=5.0):
                if rep.ok is not None:
                    st = json.loads(rep.ok.payload.to_bytes())
                    out.setdefault(st["plant"], []).append(st)
            return out

        deadline = time.monotonic() + ns.timeout
        while True:
            sts = statuses()
            if all(p in sts and sts[p][0]["n"] == ns.samples for p in plants):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"not every plant reached n={ns.samples} within {ns.timeout} s")
            time.sleep(0.2)
        elapsed = time.monotonic() - t0
        cpu = {n: cpu_seconds(p.pid) - cpu0[n] for n, p in procs.items()}
        want = ns.samples // ns.every
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            with lock:
                if all(counts.get(p, 0) >= want for p in plants):
                    break
            time.sleep(0.05)
        alive = sorted(str(r.ok.key_expr).split("/")[1] for r in sess.liveliness().get("wiener/*/alive", timeout=3.0)
                       if r.ok is not None)
        sts = statuses()
        with lock:
            est_counts = dict(counts)
        print(f"scaling: 2 services behind 1 router, {len(plants)} plants x {ns.samples} samples "
              f"(batches of {ns.batch}), estimate every {ns.every}")
        print(f"{'plant':<10} {'owner':>5} {'expected':>8} {'replies':>7} {'n':>6} {'estimates':>9} {'stage':>6}")
        problems = []
        for i, p in enumerate(plants):
            exp = "A" if i < 10 else "B"
            reps = sts.get(p, [])
            owner = ",".join(pid_owner.get(r["pid"], "?") for r in reps)
            n = reps[0]["n"] if reps else 0
            stage = reps[0]["stage"] if reps else "-"
            ne = est_counts.get(p, 0)
            print(f"{p:<10} {owner:>5} {exp:>8} {len(reps):>7} {n:>6} {ne:>9} {stage:>6}")
            if len(reps) != 1 or owner != exp or n != ns.samples or ne != want:
                problems.append(p)
        if alive != plants:
            problems.append(f"liveliness tokens {alive}")
        if "other-1" in sts or est_counts.get("other-1"):
            problems.append("the unowned plant other-1 was identified")
        total = len(plants) * ns.samples
        print(f"published {total} samples in {t_pub:.2f} s; all identified after {elapsed:.2f} s "
              f"({total / elapsed:.0f} samples/s over both services)")
        for n, p in procs.items():
            print(f"service {n} ({owners[n]}, pid {p.pid}): CPU {cpu[n]:.2f} s = {100 * cpu[n] / elapsed:.0f} % "
                  f"of one core over {elapsed:.2f} s")
        print(f"liveliness tokens: {len(alive)} (one per plant); unowned plant other-1: "
              f"{'identified (WRONG)' if 'other-1' in sts else 'not identified'}")
        print("every plant identified exactly once" if not problems else f"PROBLEMS: {problems}")
        rc = 0 if not problems else 1
    finally:
        close_session(sess, ents)
        for p in procs.values():
            stop_proc(p)
        stop_proc(router)
    return rc


if __name__ == "__main__":
    sys.exit(main())
