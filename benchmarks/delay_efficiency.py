#!/usr/bin/env python
"""Batch ML with an input delay nk = 3 against the Cramér-Rao bound generalised to the delay.

Protocol: two systems with delay ``nk = 3``: the paper's (49)-(51) (noise std
0.025) and ``S4`` of :func:`online_wiener.systems.selection_systems` (``na = 3,
nb = 2, r = 3``, noise std 0.05); uniform input on [-1, 1], ``--samples``
samples (40,000) per data set, ``--seeds`` data sets (40), data set ``k`` with
seed ``--seed + k``.  Per data set: :func:`online_wiener.likelihood.ml` with
``delay=3`` (default options) and the bound :func:`online_wiener.bounds.crb` of
the true model (with its delay) on the same data, ``sigma`` unknown.

Prints, per system, the mean squared error of every parameter over the data
sets divided by the mean bound of its variance, and the same ratio for the MSE
index (53).  Target (issue 13): ratios within 1.5.  The paper's ``g'`` vanishes
at ``y = 1``: the monotonicity constraint is active at the truth and the
constrained estimate can go below the bound (see ``online_wiener.bounds``).

``python benchmarks/delay_efficiency.py`` (about 10 s on 2 cores).
"""

from __future__ import annotations

import _blas  # noqa: F401  (one BLAS thread per process; before numpy)

import argparse  # noqa: E402
import multiprocessing as mp  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from online_wiener import mse_index  # noqa: E402
from online_wiener.bounds import crb  # noqa: E402
from online_wiener.likelihood import ml, pack, parameter_names  # noqa: E402
from online_wiener.systems import generate, paper_system, selection_systems  # noqa: E402

DELAY = 3
SYSTEMS = {"paper": (paper_system, 0.025), "S4": (lambda: selection_systems()["S4"], 0.05)}


def one(job: tuple[str, int, int]) -> dict:
    name, seed, n = job
    make, sigma = SYSTEMS[name]
    truth = make().with_delay(DELAY)
    d = generate(truth, n, sigma, seed=seed)
    t0 = time.perf_counter()
    res = ml(d.u, d.y, *truth.orders, delay=DELAY)
    sec = time.perf_counter() - t0
    b = crb(truth, d.u, d.y, sigma)
    return {"system": name, "seed": seed, "err2": ((pack(res.model) - pack(truth)) ** 2).tolist(),
            "var": np.diag(b.cov).tolist(), "index": mse_index(res.model, truth), "crb_index": b.index,
            "converged": bool(res.extra["converged"]), "delay": res.model.delay, "seconds": sec}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=40, help="data sets per system (default 40)")
    ap.add_argument("--seed", type=int, default=0, help="seed of data set 0 (default 0)")
    ap.add_argument("--samples", type=int, default=40000, help="N per data set (default 40000)")
    ap.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    args = ap.parse_args()
    jobs = [(name, args.seed + k, args.samples) for name in SYSTEMS for k in range(args.seeds)]
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        out = pool.map(one, jobs)
    print(f"batch ML with delay {DELAY}, N = {args.samples}, {args.seeds} data sets per system; "
          "ratio = mean squared error / mean CRB variance")
    for name, (make, sigma) in SYSTEMS.items():
        rows = [r for r in out if r["system"] == name]
        truth = make()
        names = parameter_names(*truth.orders)
        ratio = np.mean([r["err2"] for r in rows], axis=0) / np.mean([r["var"] for r in rows], axis=0)
        idx = np.mean([r["index"] for r in rows]) / np.mean([r["crb_index"] for r in rows])
        bad = sum(not r["converged"] or r["delay"] != DELAY for r in rows)
        print(f"\n{name} (na, nb, r) = {truth.orders}, sigma {sigma}: {len(rows)} fits, {bad} not converged; "
              f"mean {np.mean([r['seconds'] for r in rows]):.2f} s per fit")
        print("  " + "  ".join(f"{k}: {v:.2f}" for k, v in zip(names, ratio)))
        print(f"  max over the parameters {ratio.max():.2f}; MSE index (53) {idx:.2f} x its bound "
              f"(mean index {np.mean([r['index'] for r in rows]):.3g}, "
              f"mean bound {np.mean([r['crb_index'] for r in rows]):.3g})")


if __name__ == "__main__":
    main()
