#!/usr/bin/env python
"""Cost per sample of the online delay search (``DelaySearch``) for K = 1..6 candidates,
against one ``OnlineIdentifier`` on the same data.

    .venv/bin/python benchmarks/delay_search_speed.py [--samples 20000] [--runs 3] [--max-k 6]
        [--delay 3] [--sigma 0.025]

On the paper system (na = 2, nb = 2, r = 5) with the input delay ``--delay``, for each K the
search covers the delays ``lo..lo + K - 1`` around the true one (``lo = max(0, delay - K // 2)``),
starting from ``lo`` (a wrong start unless K = 1).  Measured, median of ``--runs`` runs from a
fresh object each:

* **many**: ``update_many`` over all samples, per sample;
* **update**: ``update(u, y)`` per call (``time.perf_counter_ns`` around each), its mean, p50,
  p99 and max: the samples just after each block carry one phase of each candidate's Newton
  iterations (the max also takes the machine's scheduling: another process's time slice is
  4 ms, and the first calls load the compiled kernels);
* the same two for one ``OnlineIdentifier(2, 2, 5, delay=delay)`` with the default options
  (the exact-likelihood refinement), the unit of the ratio columns: the search with K
  candidates against the one identifier a fixed delay needs (K identifiers would cost K).

It also prints the delay found and the number of switches (the search must end on the true
delay with one switch from a wrong start).  Exit code 0 when every K ends on the true delay.
"""

from __future__ import annotations

import os

import _blas  # noqa: F401  (one BLAS thread per process; before numpy)

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402

from online_wiener.online.delay_search import DelaySearch  # noqa: E402
from online_wiener.recursive import OnlineIdentifier  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402

NA, NB, NR = 2, 2, 5


def _many(make, u: np.ndarray, y: np.ndarray) -> float:
    obj = make()
    t0 = time.perf_counter_ns()
    obj.update_many(u, y)
    return (time.perf_counter_ns() - t0) / u.size / 1e3


def _each(make, u: list[float], y: list[float]) -> tuple[np.ndarray, object]:
    obj = make()
    out = np.empty(len(u))
    clock = time.perf_counter_ns
    for i, (ui, yi) in enumerate(zip(u, y)):
        t0 = clock()
        obj.update(ui, yi)
        out[i] = clock() - t0
    return out / 1e3, obj


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--max-k", type=int, default=6)
    ap.add_argument("--delay", type=int, default=3)
    ap.add_argument("--sigma", type=float, default=0.025)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    d = generate(paper_system(), args.samples, args.sigma, seed=args.seed, delay=args.delay)
    ul, yl = d.u.tolist(), d.y.tolist()
    print(f"# paper system, delay {args.delay}, N = {args.samples}, sigma = {args.sigma}, "
          f"median of {args.runs} runs; {platform.machine()} {platform.python_version()} numpy {np.__version__}")

    def ident() -> OnlineIdentifier:
        return OnlineIdentifier(NA, NB, NR, delay=args.delay)

    def row(name: str, make) -> tuple[float, float, object]:
        many = float(np.median([_many(make, d.u, d.y) for _ in range(args.runs)]))
        runs = [_each(make, ul, yl) for _ in range(args.runs)]
        t = runs[int(np.argsort([r[0].mean() for r in runs])[len(runs) // 2])][0]
        mean = float(t.mean())
        print(f"{name:<28} {many:9.1f} {mean:9.1f} {np.percentile(t, 50):8.1f} {np.percentile(t, 99):8.1f} "
              f"{t.max():9.0f}", end="")
        return many, mean, runs[-1][1]

    print(f"{'':<28} {'many us':>9} {'update us':>9} {'p50':>8} {'p99':>8} {'max':>9}   many/ident update/ident  delay switches")
    base_many, base_mean, _ = row("OnlineIdentifier (1 delay)", ident)
    print()
    ok = True
    for K in range(1, args.max_k + 1):
        lo = max(0, args.delay - K // 2)
        hi = lo + K - 1

        def make(lo: int = lo, hi: int = hi) -> DelaySearch:
            return DelaySearch(NA, NB, NR, lo, hi, start=lo)

        many, mean, obj = row(f"DelaySearch K={K} ({lo}..{hi})", make)
        c = obj.choice()
        ok &= c.delay == args.delay
        print(f"   {many / base_many:8.2f} {mean / base_mean:11.2f}  {c.delay:5d} {c.switches:8d}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
