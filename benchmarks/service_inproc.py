"""The identification service's own per-sample cost, in this process, without Zenoh.

The worker's path of :class:`online_wiener.service.IdentifierService` -- ``_ingest``
(parse, alignment), ``_process`` (events, pending pairs) and ``_feed`` (the identifier,
the recording) -- is driven with the payloads the load benchmark publishes
(``benchmarks/service_load.py``): u and y batch messages of ``--batch`` samples, taken
``--take`` messages at a time in turns (as :class:`online_wiener.transport.Inbox` gives
them), an estimate every ``--every`` samples (default: one per batch).  No session is
opened: the plant's estimate publisher is a sink that keeps the last payload.

Printed: microseconds per sample of the whole step, of the part spent in the identifier's
``update_many`` (timed around the service's calls), and their difference (the service's own
work); with ``--profile``, the functions that take the most time (cProfile).

Run: ``.venv/bin/python benchmarks/service_inproc.py [--samples 400000] [--batch 100]
[--take 512] [--every K] [--record DIR] [--profile]``
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import shutil
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from online_wiener.alignment import Aligner  # noqa: E402
from online_wiener.contract import batch_payload, sample_payload  # noqa: E402
from online_wiener.recursive import OnlineIdentifier  # noqa: E402
from online_wiener.service.config import ServiceConfig  # noqa: E402
from online_wiener.service.identifier import IdentifierService  # noqa: E402
from online_wiener.service.plant import PlantState  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402


class _Sink:
    """Takes the estimates a plant publishes (the place of its Zenoh publisher)."""

    def __init__(self) -> None:
        self.count = 0
        self.last = b""

    def put(self, data: bytes) -> None:
        self.count += 1
        self.last = data


def takes(n: int, batch: int, take: int, seed: int = 0) -> list[list[tuple[str, str, bytes]]]:
    """The inbox's takes of ``n`` samples sent in u/y messages of ``batch`` samples (u, y in turns)."""
    data = generate(paper_system(), n, 0.025, seed=seed)
    u, y = data.u.tolist(), data.y.tolist()
    dt = 5000
    items = []
    for a in range(0, n, batch):
        b = min(n, a + batch)
        if batch == 1:
            items.append(("p", "u", sample_payload(a, a * dt, u[a])))
            items.append(("p", "y", sample_payload(a, a * dt, y[a])))
        else:
            items.append(("p", "u", batch_payload(a, a * dt, dt, u[a:b])))
            items.append(("p", "y", batch_payload(a, a * dt, dt, y[a:b])))
    return [items[k : k + take] for k in range(0, len(items), take)]


def run(groups, every: int, record: str | None) -> tuple[float, float, IdentifierService]:
    """Seconds of the worker's steps over ``groups``, of them in the identifier's ``update_many``
    (or ``update``), and the service (its plant fed)."""
    cfg = ServiceConfig(plants=["p"], every=every, record=record)
    svc = IdentifierService(cfg, log=lambda s: None)
    if record is not None:
        svc.recording.open(resume=None)
    ps = PlantState("p", OnlineIdentifier(*cfg.orders, **cfg.options), Aligner(cfg.window, cfg.max_wait), 0.0)
    ps.pub = _Sink()
    spent = [0.0]

    def timed(inner):  # the identifier's share of the step, timed where the service calls it
        def call(u, y):
            t = time.perf_counter()
            try:
                return inner(u, y)
            finally:
                spent[0] += time.perf_counter() - t
        return call

    # update_many for the pairs of an estimate, update when it is one pair (K = 1)
    ps.ident.update_many = timed(ps.ident.update_many)
    ps.ident.update = timed(ps.ident.update)
    svc._plants["p"] = ps
    svc._last_tick = 1e18  # no tick: the periodic work is not per sample
    t0 = time.perf_counter()
    for items in groups:
        svc._step(items, 0.0)
    svc._process(ps, 0.0, force=True)
    svc._feed(ps, publish=True)
    dt = time.perf_counter() - t0
    svc.recording.close()
    return dt, spent[0], svc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=400_000)
    ap.add_argument("--batch", type=int, default=100, help="samples per message (default 100)")
    ap.add_argument("--take", type=int, default=512, help="messages per take of the inbox (default 512)")
    ap.add_argument("--every", type=int, default=None, help="estimate every K samples (default: --batch)")
    ap.add_argument("--record", metavar="DIR", default=None, help="record to a temporary directory under DIR")
    ap.add_argument("--profile", action="store_true", help="print the cProfile of the service's run")
    ap.add_argument("--sort", default="tottime", help="cProfile order of --profile (default tottime)")
    ap.add_argument("--top", type=int, default=25, help="functions printed by --profile (default 25)")
    ns = ap.parse_args(argv)
    every = ns.every or ns.batch
    groups = takes(ns.samples, ns.batch, ns.take)
    record = tempfile.mkdtemp(dir=ns.record) if ns.record else None
    try:
        OnlineIdentifier(2, 2, 5).update_many([0.0] * 10, [0.0] * 10)  # compile the kernels
        if ns.profile:
            prof = cProfile.Profile()
            prof.enable()
        wall, inside, svc = run(groups, every, record)
        if ns.profile:
            prof.disable()
        ps = svc._plants["p"]
    finally:
        if record is not None:
            shutil.rmtree(record, ignore_errors=True)
    n = ns.samples
    print(f"{n} samples, {ns.batch} per message, {ns.take} messages per take, an estimate every {every}, "
          f"recording {'on' if record else 'off'}")
    print(f"service step     {1e6 * wall / n:7.3f} us/sample  ({n / wall:9.0f} samples/s)  fed {ps.fed}, "
          f"estimates {ps.estimates}")
    print(f"in the identifier {1e6 * inside / n:7.3f} us/sample")
    print(f"service's own    {1e6 * (wall - inside) / n:7.3f} us/sample  (the rest: parse, alignment, "
          f"queues, recording, estimates)")
    if ns.profile:
        pstats.Stats(prof).sort_stats(ns.sort).print_stats(ns.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
