"""A recording writer that runs until the test that started it stops it.

    python tests/writer_child.py PATH READY_SAMPLES READY_BYTES CYCLE

Writes the paper system's samples (``generate(paper_system(), CYCLE, 0.025, seed=3)``, sample
``i`` holding the values of sample ``i % CYCLE``) to ``PATH`` through :class:`Recorder` inside
:func:`closing_on_signals`, as ``online-wiener simulate`` does, and never stops by itself before
its deadline: the test decides when it ends (SIGTERM, SIGKILL).  Once it has written
``READY_SAMPLES`` samples and ``PATH`` holds at least ``READY_BYTES`` on disk it prints ``ready`` on
stdout, and goes on writing.  A writer still running after ``DEADLINE_S`` exits with code 3, so a test that forgets it
cannot leave it behind.
"""

from __future__ import annotations

import os
import sys
import time

from online_wiener.mcap_io import Recorder, closing_on_signals, make_metadata
from online_wiener.systems import generate, paper_system

DEADLINE_S = 120.0
FLUSH_S = 0.2


def main(path: str, ready_samples: int, ready_bytes: int, cycle: int) -> int:
    data = generate(paper_system(), cycle, 0.025, seed=3)
    u, y = data.u.tolist(), data.y.tolist()
    t_end = time.monotonic() + DEADLINE_S
    ready = False
    with closing_on_signals(), Recorder(path, metadata=make_metadata((2, 2, 5), {}, system="paper"),
                                        flush_interval=FLUSH_S) as rec:
        i = 0
        while time.monotonic() < t_end:
            t = i * 1_000_000
            rec.write_sample("paper", "u", i, t, u[i % cycle], log_time=t)
            rec.write_sample("paper", "y", i, t, y[i % cycle], log_time=t)
            i += 1
            if not ready and i >= ready_samples and os.path.getsize(path) >= ready_bytes:
                print("ready", flush=True)
                ready = True
    return 3


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])))
