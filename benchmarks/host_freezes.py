#!/usr/bin/env python
"""Stops of this machine under load: the gaps that a loop doing nothing but read the clock sees,
first one such loop alone, then one on every CPU (the machine fully busy).

A timed call, a latency or a sample in flight includes any stop of the CPU it runs on.  On a
virtual machine the hypervisor may take the CPUs from it (``steal`` in ``/proc/stat``); on the
2-core machine of the figures in ``benchmarks/README.md`` it stopped the whole machine for
100 ms at a time whenever both CPUs stayed busy, and never with one of them busy.  A service
benchmark whose processes keep the CPUs close to full (``service_load.py`` at 10 kHz, K = 1)
then has latencies of up to 100 ms on such a machine, whatever the service does.

Printed per run: the gaps of at least ``--gap-ms`` (count, the largest) of each loop, and the
steal over the run (all CPUs together).  Each loop is a subprocess pinned to one CPU
(``os.sched_setaffinity``, Linux) that stops by itself after ``--seconds``.

Run: ``.venv/bin/python benchmarks/host_freezes.py [--seconds 10] [--gap-ms 10]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from _procs import host_steal_seconds, stop_proc

#: One loop: argv = cpu, seconds, gap threshold in ms; prints the gaps (ms) as a JSON list.
LOOP_PROGRAM = r"""
import json, os, sys, time
cpu, seconds, gap = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]) / 1e3
os.sched_setaffinity(0, {cpu})
clock = time.perf_counter
last = clock()
end = last + seconds
gaps = []
while last < end:
    now = clock()
    if now - last >= gap:
        gaps.append(round((now - last) * 1e3, 1))
    last = now
print(json.dumps(gaps))
"""


def run(cpus: list[int], seconds: float, gap_ms: float) -> tuple[list[list[float]], float]:
    """The gaps of a loop on each of ``cpus`` run together, and the steal (s) over the run."""
    steal0 = host_steal_seconds()
    procs = [subprocess.Popen([sys.executable, "-c", LOOP_PROGRAM, str(c), str(seconds), str(gap_ms)],
                              stdout=subprocess.PIPE, text=True) for c in cpus]
    out = []
    try:
        for p in procs:
            text, _ = p.communicate(timeout=seconds + 30.0)
            out.append(json.loads(text or "[]"))
    finally:
        for p in procs:
            stop_proc(p)
    return out, host_steal_seconds() - steal0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of each run (default 10)")
    ap.add_argument("--gap-ms", type=float, default=10.0, help="gaps counted, in ms (default 10)")
    ns = ap.parse_args(argv)
    if not (0 < ns.seconds <= 600 and ns.gap_ms > 0):
        ap.error("--seconds must be in (0, 600] and --gap-ms > 0")
    cpus = sorted(os.sched_getaffinity(0))
    print(f"host_freezes: {len(cpus)} CPUs, {ns.seconds:g} s per run, gaps of >= {ns.gap_ms:g} ms of a loop that "
          f"only reads the clock")
    for label, which in (("one CPU busy", cpus[-1:]), (f"all {len(cpus)} CPUs busy", cpus)):
        gaps, steal = run(which, ns.seconds, ns.gap_ms)
        print(f"{label}: steal {steal * 1e3:.0f} ms")
        for cpu, g in zip(which, gaps):
            top = ", ".join(f"{x:g}" for x in sorted(g)[-5:][::-1]) or "-"
            print(f"  CPU {cpu}: {len(g)} gaps, {sum(g):.0f} ms in all; the largest (ms): {top}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
