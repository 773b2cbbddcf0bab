"""Running a service until SIGINT/SIGTERM (``online-wiener serve``)."""

from __future__ import annotations

import gc
import json
import signal
import threading
import time
from typing import Any, Callable

from ..contract import key
from .config import ServiceConfig
from .identifier import IdentifierService
from .standby import StandbyService

__all__ = ["serve"]


def serve(config: ServiceConfig, *, stop: threading.Event | None = None,
          log: Callable[[str], None] | None = None, standby: bool = False) -> int:
    """Run the service until SIGINT/SIGTERM (or ``stop`` is set); return the exit code 0.

    With ``standby``, a :class:`~online_wiener.service.standby.StandbyService`.
    Signal handlers are installed only when called from the main thread.
    """
    stop = stop or threading.Event()
    svc = (StandbyService if standby else IdentifierService)(config, log=log)
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        def on_signal(signum: int, frame: Any) -> None:
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, on_signal)
    started = stopped = False
    try:
        svc.start()
        started = True
        # what the process holds now (modules, the compiled kernels, the sessions) lives as long as
        # it: out of the collector's generations, so that its full passes see only what the run
        # makes (at 10 kHz with an estimate every sample, a full pass over the ~170,000 objects of
        # the start took 55-101 ms in each run, a burst of samples queued behind it)
        gc.collect()
        gc.freeze()
        eps = config.zenoh_config()
        svc.log(f"ready: plants {', '.join(key(config.prefix, p, 'u', pattern=True)[:-1] + '{u,y}' for p in config.plants)}, "
                f"orders {' '.join(map(str, config.orders))}, estimate every {config.every}; "
                f"mode {json.loads(eps.get_json('mode'))}, connect {eps.get_json('connect/endpoints')}, "
                f"listen {eps.get_json('listen/endpoints')}")
        while not stop.wait(0.2):
            pass
        t0 = time.monotonic()
        stopped = True
        svc.stop()
        total = sum(p.fed for p in svc._plants.values())
        svc.log(f"stopped in {time.monotonic() - t0:.2f} s: {len(svc._plants)} plant(s), {total} samples"
                + (f", {svc._shutdown_dropped} samples and {svc._shutdown_unread} received messages left "
                   "unprocessed at the shutdown deadline" if svc._shutdown_dropped or svc._shutdown_unread else "")
                + (f", recordings: {', '.join(svc.recordings)}" if svc.recordings else ""))
    finally:
        if started and not stopped:
            svc.stop()
        for sig, h in old.items():
            signal.signal(sig, h)
    return 0
