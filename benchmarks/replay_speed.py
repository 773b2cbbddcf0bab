"""Replay speed against the bare online identifier, in one run.

    .venv/bin/python benchmarks/replay_speed.py [--samples 100000] [--every 10]

1. Records a simulated paper-system run (``--samples`` u/y pairs, no estimates)
   to ``benchmarks/out/replay_speed.mcap``.
2. **bare update**: ``OnlineIdentifier.update(u_i, y_i)`` in a loop over the same
   arrays (an Estimate is built after every sample), and **bare update_many**
   (the whole arrays in one call: the identifier alone, nothing else).
3. **replay**: :func:`online_wiener.replay.replay` end to end -- read and
   validate the MCAP file, align u/y, run the identifier, write an estimate
   every ``--every`` samples to ``benchmarks/out/replay_speed_est.mcap``; and
   the same with the u/y samples copied to the output as well.

Prints samples/s of each, by wall-clock time and by the CPU time of this
process (``time.process_time``; steadier on a shared machine), and the ratio
replay / bare update (target >= 0.8, judged on CPU time).  Exit code 0 if the
target is met and every path gives the same final estimate, 1 otherwise.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from online_wiener.mcap_io import read_recording, write_simulation  # noqa: E402
from online_wiener.recursive import OnlineIdentifier  # noqa: E402
from online_wiener.replay import replay  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402

TARGET = 0.8


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ns = ap.parse_args(argv)
    out = os.path.join(HERE, "out")
    os.makedirs(out, exist_ok=True)
    rec_path = os.path.join(out, "replay_speed.mcap")
    est_path = os.path.join(out, "replay_speed_est.mcap")
    n = ns.samples

    d = generate(paper_system(), n, 0.025, seed=ns.seed)
    write_simulation(rec_path, d, with_estimates=False, seed=ns.seed, system="paper",
                     options=OnlineIdentifier(2, 2, 5).options)
    size = os.path.getsize(rec_path)
    u, y = d.u.tolist(), d.y.tolist()

    def timed(fn):
        w0, c0 = time.perf_counter(), time.process_time()
        value = fn()
        return value, time.perf_counter() - w0, time.process_time() - c0

    rd, t_read, c_read = timed(lambda: read_recording(rec_path))
    assert rd.plant().n == n

    def bare_update():
        ident = OnlineIdentifier(2, 2, 5)
        est = None
        for ui, yi in zip(u, y):
            est = ident.update(ui, yi)
        return est.to_dict()

    bare_final, t_bare, c_bare = timed(bare_update)
    many_final, t_many, c_many = timed(lambda: OnlineIdentifier(2, 2, 5).update_many(d.u, d.y).to_dict())
    res, t_replay, c_replay = timed(lambda: replay(rec_path, every=ns.every, output=est_path, output_samples=False))
    res_full, t_full, c_full = timed(lambda: replay(rec_path, every=ns.every, output=est_path + ".full.mcap",
                                                    output_samples=True))

    same = res.final.to_dict() == bare_final == many_final == res_full.final.to_dict()
    rows = [("bare update", t_bare, c_bare), ("bare update_many", t_many, c_many),
            ("replay (estimates)", t_replay, c_replay), ("replay (estimates + u/y)", t_full, c_full)]
    print(f"recording: {n} samples, {size / 1e6:.2f} MB; read + align alone {n / t_read:,.0f} samples/s wall, "
          f"{n / c_read:,.0f} samples/s CPU")
    print(f"{'':<26} {'wall':>12} {'CPU':>12}   (samples/s)")
    for k, tw, tc in rows:
        print(f"{k:<26} {n / tw:>12,.0f} {n / tc:>12,.0f}")
    ratio = c_bare / c_replay
    print(f"replay / bare update      {t_bare / t_replay:.2f} wall, {ratio:.2f} CPU   (target >= {TARGET})")
    print(f"replay / bare update_many {t_many / t_replay:.2f} wall, {c_many / c_replay:.2f} CPU")
    print(f"estimates written: {res.emitted}; final estimates identical on all paths: {same}")
    return 0 if (ratio >= TARGET and same) else 1


if __name__ == "__main__":
    sys.exit(main())
