#!/usr/bin/env python
"""Order and delay selection on hidden systems: the confusion table of ``online_wiener.selection.select``.

Protocol: the four systems of :func:`online_wiener.systems.selection_systems`
(different ``na``, ``nb``, ``r`` and ``nk``; none used to tune anything), uniform
input on [-1, 1], ``--samples`` samples (10,000) and noise std ``--sigma``
(0.05) per data set, ``--seeds`` data sets (20) per system, data set ``k`` with
seed ``--seed + k``.  Each data set goes through ``select`` with the grid
``na 1..3, nb 1..3, r 1..5, delay 0..5`` (270 candidates), the default
criterion (BIC) and 2/3 of the samples for estimation.

Prints, per system, how often the selected ``(na, nb, r, nk)`` is the true one
and every selection made, then the confusion of the delay alone (true against
selected, all systems), and the time per ``select`` call.

Target (issue 13): the true orders and delay for (nearly) every data set.

``python benchmarks/select_confusion.py --seeds 20``; ``--json FILE`` writes
every selection.
"""

from __future__ import annotations

import _blas  # noqa: F401  (one BLAS thread per process; before numpy)

import argparse  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

from online_wiener.selection import select  # noqa: E402
from online_wiener.systems import generate, selection_systems  # noqa: E402

GRID = {"na": (1, 3), "nb": (1, 3), "r": (1, 5), "delay": (0, 5)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="data sets per system (default 20)")
    ap.add_argument("--seed", type=int, default=1000, help="seed of data set 0 (default 1000)")
    ap.add_argument("--samples", type=int, default=10000, help="samples per data set (default 10000)")
    ap.add_argument("--sigma", type=float, default=0.05, help="noise std (default 0.05)")
    ap.add_argument("--workers", type=int, default=None, help="select's processes (default: the cores)")
    ap.add_argument("--json", default=None, help="write every selection to this file")
    args = ap.parse_args()

    systems = selection_systems()
    rows = []
    delays: collections.Counter = collections.Counter()
    seconds = []
    grid_size = 1
    for lo, hi in GRID.values():
        grid_size *= hi - lo + 1
    print(f"grid na {GRID['na']} nb {GRID['nb']} r {GRID['r']} delay {GRID['delay']} ({grid_size} candidates); "
          f"N = {args.samples}, sigma = {args.sigma}, {args.seeds} data sets per system, criterion BIC")
    for name, truth in systems.items():
        want = (truth.na, truth.nb, truth.r, truth.delay)
        picks: collections.Counter = collections.Counter()
        for k in range(args.seeds):
            d = generate(truth, args.samples, args.sigma, seed=args.seed + k)
            t0 = time.perf_counter()
            s = select(d.u, d.y, workers=args.workers, **GRID)
            seconds.append(time.perf_counter() - t0)
            b = s.best
            got = (b.na, b.nb, b.r, b.delay)
            picks[got] += 1
            delays[(truth.delay, b.delay)] += 1
            rows.append({"system": name, "seed": args.seed + k, "true": want, "selected": got,
                         "bic_margin": s.candidates[1].bic - b.bic, "fit": b.fit, "seconds": seconds[-1]})
        right = picks[want]
        print(f"\n{name}: true (na, nb, r, nk) = {want}: {right}/{args.seeds} correct")
        for got, count in picks.most_common():
            mark = "  <- true" if got == want else ""
            print(f"    selected {got}: {count}{mark}")

    true_delays = sorted({t for t, _ in delays})
    picked = sorted({p for _, p in delays} | set(true_delays))
    print("\ndelay: rows true, columns selected")
    print("      " + "".join(f"{p:>5}" for p in picked))
    for t in true_delays:
        print(f"{t:>5} " + "".join(f"{delays[(t, p)]:>5}" for p in picked))
    total = sum(1 for r in rows if tuple(r["true"]) == tuple(r["selected"]))
    print(f"\nall: {total}/{len(rows)} correct; select: mean {sum(seconds) / len(seconds):.1f} s, "
          f"max {max(seconds):.1f} s per data set")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
