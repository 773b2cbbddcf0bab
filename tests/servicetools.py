"""What the service tests share: a wait, ``online-wiener serve`` in a subprocess, and the base of
their Zenoh client sessions (on ``pythonpath``, see pyproject.toml)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import zenoh

from online_wiener.transport import close_session, open_session, zenoh_config

DEADLINE = 60.0  # generous: the machine may be loaded


def wait_until(cond, timeout=DEADLINE, what="condition", interval=0.05):
    end = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


class Service:
    """``online-wiener serve`` in a subprocess; its output goes to ``<name>.log``."""

    def __init__(self, tmp_path, *args, name="svc"):
        self.log_path = tmp_path / f"{name}.log"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "online_wiener.cli", "serve", *args],
                                     stdout=self._log, stderr=subprocess.STDOUT)

    def log(self):
        return self.log_path.read_text(errors="replace")

    def peak_rss_mb(self):
        """Peak resident memory of the service (VmHWM), MB."""
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
        raise AssertionError("no VmHWM")

    def terminate_timed(self, timeout=20.0):
        """SIGTERM; ``(exit code, seconds to exit)``."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout=timeout)
        return rc, time.monotonic() - t0

    def terminate(self, timeout=20.0):
        """SIGTERM; the exit code."""
        return self.terminate_timed(timeout)[0]

    def stop_ok(self):
        """The service is still running; SIGTERM makes it exit with 0. The seconds it took."""
        assert self.proc.poll() is None, self.log()
        rc, secs = self.terminate_timed()
        assert rc == 0, self.log()
        return secs

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._log.close()


class ClientSession:
    """A zenoh-python client session of a test: the entities it declares are undeclared at
    :meth:`close`; the test files add their publishers, subscribers and queries."""

    def __init__(self, ep):
        self.session = open_session(zenoh_config(connect=[ep]))
        self.ents = []
        self._lock = threading.Lock()

    def blocking_publisher(self, keyexpr):
        p = self.session.declare_publisher(keyexpr, congestion_control=zenoh.CongestionControl.BLOCK)
        self.ents.append(p)
        return p

    def wait_for(self, fetch, cond, what, timeout=DEADLINE):
        """Poll ``fetch()`` until ``cond`` holds on its result (``None``: not yet); the result."""
        last = {}

        def check():
            st = fetch()
            if st is not None:
                last["st"] = st
                return cond(st)
            return False

        try:
            wait_until(check, timeout, what)
        except AssertionError:
            raise AssertionError(f"{what}: last status {last.get('st')}") from None
        return last["st"]

    def close(self):
        close_session(self.session, self.ents)
