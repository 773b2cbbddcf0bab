"""Memory of the identifier service under the attacks of the hostile-input tests, one after another.

A router and ``online-wiener serve --plant '*' --record DIR`` run as processes on loopback; the
script runs each attack beside a legitimate plant ``legit`` (2000 samples per phase) and prints,
after each phase, the service's resident memory (VmRSS) and its peak (VmHWM), and whether
``legit`` lost anything.  Everything is bounded in count and time and stops by itself.

    .venv/bin/python benchmarks/hostile_memory.py
    .venv/bin/python benchmarks/hostile_memory.py --plants 1000 --big-mb 50 --big 40
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import json  # noqa: E402

import zenoh  # noqa: E402

from online_wiener.contract import batch_payload, sample_payload  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402
from online_wiener.transport import (  # noqa: E402
    close_session,
    free_port,
    loopback_endpoint,
    open_session,
    wait_matching,
    zenoh_config,
)

from _procs import start_router, stop_proc  # noqa: E402


def mem(pid: int) -> tuple[float, float]:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0]) / 1024
    return out["VmRSS"], out["VmHWM"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plants", type=int, default=1000, help="attacker plants (default 1000)")
    ap.add_argument("--big", type=int, default=40, help="huge messages (default 40)")
    ap.add_argument("--big-mb", type=int, default=50, help="size of a huge message in MiB (default 50)")
    ns = ap.parse_args()
    ep = loopback_endpoint(free_port())
    router = start_router(ep)
    rec = tempfile.mkdtemp(prefix="hostile-")
    svc = subprocess.Popen([sys.executable, "-m", "online_wiener.cli", "serve", "--connect", ep, "--plant", "*",
                            "--record", rec, "--max-plants", str(ns.plants + 24)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    s = open_session(zenoh_config(connect=[ep]))
    block = zenoh.CongestionControl.BLOCK
    pubs: dict[str, object] = {}

    def pub(k):
        if k not in pubs:
            pubs[k] = s.declare_publisher(k, congestion_control=block)
        return pubs[k]

    d = generate(paper_system(), 2000 * 8, 0.025, seed=3)
    sent = [0]

    def legit():
        pu, py = pub("wiener/legit/u"), pub("wiener/legit/y")
        wait_matching([pu, py], 30)
        a = sent[0]
        for i in range(a, a + 2000):
            pu.put(sample_payload(i, i, d.u[i]))
            py.put(sample_payload(i, i, d.y[i]))
        sent[0] = a + 2000

    def status(plant="legit"):
        for r in s.get(f"wiener/{plant}/status", timeout=5):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        return None

    def settle(what):
        end = time.monotonic() + 120
        while time.monotonic() < end:
            st = status()
            if st is not None and st["fed"] >= sent[0]:
                break
            time.sleep(0.2)
        st = status() or {}
        rss, hwm = mem(svc.pid)
        print(f"{what:44s} RSS {rss:7.1f} MB  peak {hwm:7.1f} MB  legit fed {st.get('fed')}/{sent[0]} "
              f"gaps {st.get('gaps')} plants {st.get('plants')} refused {st.get('refused')}", flush=True)

    def one_sided():
        p = pub("wiener/evil/u")
        wait_matching([p], 30)
        for k in range(8):
            p.put(batch_payload(k * 65536, 0, 1000, [0.5] * 65536))

    def huge_ints():
        p = pub("wiener/evil2/u")
        wait_matching([p], 30)
        for _ in range(500):
            p.put(b'{"seq":' + b"9" * 5000 + b',"t":0,"value":0.5}')

    def wildcards():
        for k in ("wiener/*/u", "wiener/**/y", "wiener/x$*/u"):
            p = pub(k)
            for i in range(200):
                p.put(sample_payload(i, 0, 1e6))

    def rotation_flood():
        pu, py = pub("wiener/flip/u"), pub("wiener/flip/y")
        wait_matching([pu, py], 30)
        for k in range(2000):
            v = (0 if k % 2 else 1_000_000) + k
            pu.put(sample_payload(v, 0, 0.5))
            py.put(sample_payload(v, 0, 0.5))

    def many_plants():
        ps = [(pub(f"wiener/a{i}/u"), pub(f"wiener/a{i}/y")) for i in range(ns.plants)]
        wait_matching([p for pair in ps for p in pair], 60)
        for a, b in ps:
            for k in range(20):
                a.put(sample_payload(k, 0, 0.1 * k))
                b.put(sample_payload(k, 0, 0.1 * k))

    def big_messages():
        p = pub("wiener/evil3/u")
        wait_matching([p], 30)
        big = b'{"seq":0,"t":0,"value":0.5' + b" " * (ns.big_mb << 20) + b"}"
        for _ in range(ns.big):
            p.put(big)

    def query_flood():
        stop = threading.Event()

        def flood():
            while not stop.is_set():
                for _ in s.get("wiener/*/status", timeout=2.0):
                    pass

        ts = [threading.Thread(target=flood, daemon=True) for _ in range(4)]
        for t in ts:
            t.start()
        legit()
        time.sleep(3.0)  # the flood goes on while legit is fed
        stop.set()
        for t in ts:
            t.join()

    try:
        legit()
        settle("baseline (legit alone)")
        for name, attack in [("1. one-sided batches 8 x 65536", one_sided), ("2. 5000-digit seq x 500", huge_ints),
                             ("3. wildcard puts x 600", wildcards), ("4. restart flood x 2000 (recording)",
                                                                    rotation_flood),
                             (f"10. {ns.plants} attacker plants", many_plants),
                             (f"6. {ns.big} messages of {ns.big_mb} MiB", big_messages)]:
            attack()
            legit()
            settle(name)
        query_flood()
        settle("8. wildcard status queries, 4 threads")
        t0 = time.monotonic()
        rc = stop_proc(svc)
        print(f"SIGTERM: exit {rc} in {time.monotonic() - t0:.2f} s; recordings: {len(os.listdir(rec))} files")
    finally:
        close_session(s, pubs.values())
        stop_proc(svc)
        stop_proc(router)
    return 0


if __name__ == "__main__":
    sys.exit(main())
