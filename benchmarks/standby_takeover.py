"""Takeover of a SIGKILLed primary identifier service by a standby (``serve --standby``).

A router, a primary ``online-wiener serve --plant legit`` and a standby
``online-wiener serve --plant legit --standby`` run as processes on loopback; this script
publishes the paper plant at ``--rate`` Hz for ``--seconds`` s, SIGKILLs the primary half way
and measures: the time from the SIGKILL to the standby's liveliness token (takeover), to its
first estimate, the samples lost (the last estimate's ``n`` against the samples published) and
the last estimate against an uninterrupted ``OnlineIdentifier`` over the same samples.

    .venv/bin/python benchmarks/standby_takeover.py --rate 1000 --seconds 8
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import zenoh  # noqa: E402

from online_wiener.contract import encode, estimate_message, sample_payload  # noqa: E402
from online_wiener.recursive import OnlineIdentifier  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402
from online_wiener.transport import close_session, free_port, loopback_endpoint, open_session, wait_matching, zenoh_config  # noqa: E402

from _procs import start_router, stop_proc  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=8.0)
    ns = ap.parse_args()
    n = int(ns.rate * ns.seconds)
    d = generate(paper_system(), n, 0.025, seed=5)
    ep = loopback_endpoint(free_port())
    router = start_router(ep)
    base = [sys.executable, "-m", "online_wiener.cli", "serve", "--connect", ep, "--plant", "legit"]
    primary = subprocess.Popen(base, stderr=subprocess.DEVNULL)
    standby = subprocess.Popen(base + ["--standby"], stderr=subprocess.PIPE, text=True)
    s = open_session(zenoh_config(connect=[ep]))
    events: list[tuple[str, float, object]] = []
    lock = threading.Lock()

    def on_alive(smp):
        with lock:
            events.append(("alive-" + str(smp.kind).split(".")[-1].lower(), time.monotonic(), None))

    def on_est(smp):
        with lock:
            events.append(("estimate", time.monotonic(), smp.payload.to_bytes()))

    ents = [s.liveliness().declare_subscriber("wiener/legit/alive", on_alive, history=True),
            s.declare_subscriber("wiener/legit/estimate", on_est)]
    block = zenoh.CongestionControl.BLOCK
    pu = s.declare_publisher("wiener/legit/u", congestion_control=block)
    py = s.declare_publisher("wiener/legit/y", congestion_control=block)
    try:
        wait_matching([pu, py], 30)
        time.sleep(2.0)  # both services subscribed (the publisher matches on the first)
        t0 = time.monotonic()
        killed_at = None
        for i in range(n):
            due = t0 + i / ns.rate
            while time.monotonic() < due:
                time.sleep(0.0002)
            t = 1_000_000_000 + i * 1_000_000
            pu.put(sample_payload(i, t, d.u[i]))
            py.put(sample_payload(i, t, d.y[i]))
            if killed_at is None and i == n // 2:
                primary.send_signal(signal.SIGKILL)
                killed_at = time.monotonic()
        time.sleep(2.0)
        with lock:
            evs = list(events)
        puts = [t for k, t, _ in evs if k == "alive-put" and t > killed_at]
        dels = [t for k, t, _ in evs if k == "alive-delete" and t > killed_at]
        ests = [(t, json.loads(p)) for k, t, p in evs if k == "estimate"]
        after = [t for t, m in ests if t > (puts[0] if puts else float("inf"))]
        last_bytes = [p for k, _, p in evs if k == "estimate"][-1]
        last = json.loads(last_bytes)
        ident = OnlineIdentifier(2, 2, 5)
        want = encode(estimate_message(ident.update_many(d.u[:n], d.y[:n]), n - 1, 1_000_000_000 + (n - 1) * 1_000_000))
        print(f"samples published {n} at {ns.rate:g} Hz; primary SIGKILLed at sample {n // 2}")
        print(f"token of the primary gone after {1e3 * (dels[0] - killed_at):.0f} ms" if dels else "no delete seen")
        print(f"takeover (standby's token) after {1e3 * (puts[0] - killed_at):.0f} ms" if puts else "NO TAKEOVER")
        if after:
            print(f"first estimate of the standby after {1e3 * (after[0] - killed_at):.0f} ms")
        print(f"last estimate n {last['n']} (samples lost {n - last['n']}), seq {last['seq']}; "
              f"equal to the uninterrupted run bit for bit: {last_bytes == want}")
    finally:
        close_session(s, ents + [pu, py])
        stop_proc(primary)
        stop_proc(standby)
        err = standby.stderr.read() if standby.stderr else ""
        print("standby log: " + " | ".join(line for line in err.splitlines() if "took over" in line or "error" in line))
        stop_proc(router)
    return 0


if __name__ == "__main__":
    sys.exit(main())
