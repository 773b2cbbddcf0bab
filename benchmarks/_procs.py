"""Process helpers shared by the service benchmarks (router, CPU time, the host's steal, clean stop)."""

from __future__ import annotations

import os
import subprocess
import sys

from online_wiener.transport import ROUTER_PROGRAM

CLK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """utime + stime of process ``pid`` in seconds (from ``/proc/<pid>/stat``)."""
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / CLK


def host_steal_seconds() -> float:
    """CPU time the hypervisor has taken from this machine's CPUs, all of them together, in seconds
    (``steal`` in the ``cpu`` line of ``/proc/stat``); 0.0 where it is not available."""
    try:
        with open("/proc/stat") as f:
            return int(f.readline().split()[8]) / CLK
    except (OSError, IndexError, ValueError):
        return 0.0


def start_router(ep: str) -> subprocess.Popen:
    """A Zenoh router process on ``ep`` (loopback, multicast off), once it listens."""
    p = subprocess.Popen([sys.executable, "-c", ROUTER_PROGRAM, ep], stdout=subprocess.PIPE, text=True)
    if p.stdout.readline().strip() != "up":
        stop_proc(p)
        raise RuntimeError("router did not start")
    return p


def stop_proc(p: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """SIGTERM, then SIGKILL after ``timeout``; the exit code."""
    if p.poll() is None:
        p.terminate()
        try:
            return p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=timeout)
    return p.returncode
