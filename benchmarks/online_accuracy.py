#!/usr/bin/env python
"""Accuracy of the recursive identifier against the batch 2SIV, and tracking of a jump.

    .venv/bin/python benchmarks/online_accuracy.py [--seeds 20] [--samples 100000]

Part 1 (the paper's protocol, Section 5): the system (49)-(52), uniform input on [-1, 1],
``--samples`` samples (1e5), ``--seeds`` data sets (20; data set ``k`` uses seed
``--seed + k`` at every noise level) for ``sigma`` in ``--sigmas`` (0.01, 0.025, 0.05;
the standard deviation of the white ``eps_i`` before the nonlinearity).  On the same data:

* **online**: ``OnlineIdentifier(2, 2, 5)`` with the default options, all samples through
  ``update_many``; the final estimate;
* **batch**: ``batch.identify(u, y, 2, 2, 5)`` (2SIV with the default options).

The MSE index (53) of each.  A run has **diverged** when at least one of:

* ``exception``: the estimator raised;
* ``non-finite``: the estimate or its index is not finite;
* ``unstable A``: the final linear part ``A`` is unstable;
* ``index>1``: the index exceeds 1.

Printed per noise level and method: the median index over all runs (a run without a
finite index counts as +inf), the mean over the runs with a finite index, the divergence
count per cause, and the median over seeds of the per-seed ratio online / batch (seeds
where both indices are finite).  For the online runs, the stage reached at the end and
the auxiliary-model projections.  Targets: online median within 2x of the batch median;
no online run diverged.

Part 2 (tracking): the paper system whose ``(a_1, a_2)`` jump from (-1.6253, 0.6592) to
``--jump-a`` (-1.3, 0.4; poles 0.8, 0.5) at ``N/2``, ``sigma = --jump-sigma`` (0.01),
``--jump-seeds`` data sets (5), identifier with ``forgetting = 0.999`` (and ``1`` for
contrast).  The estimate is read every 10 samples (a checkpoint).  **Samples to
re-converge** into a band: the number of samples from the jump to the first checkpoint
from which the estimate stays within the band for the rest of the run, the band being
``max(|a_1 - a_1new|, |a_2 - a_2new|) <= b`` for each ``b`` in ``--band`` (0.1 and 0.05).
A run that is outside the band at its last checkpoint has not re-converged.  Also printed:
the share of the checkpoints of the second half after the jump that are inside the band.

Runs are spread over ``--jobs`` worker processes (2).  Exit code 0 when the targets are
met, 1 otherwise.
"""

from __future__ import annotations

import os

import _blas  # noqa: F401  (one BLAS thread per process; before numpy)

import argparse  # noqa: E402
import math  # noqa: E402
import multiprocessing as mp  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from typing import Any  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402

from online_wiener import batch as B  # noqa: E402
from online_wiener.model import is_stable, mse_index  # noqa: E402
from online_wiener.recursive import OnlineIdentifier  # noqa: E402
from online_wiener.systems import generate, generate_with_change, paper_system  # noqa: E402

NA, NB, NR = 2, 2, 5
CAUSES = ("exception", "non-finite", "unstable A", "index>1")
CHECK_EVERY = 10


def _judge(model: Any) -> tuple[float, list[str]]:
    """Index (53) and the divergence causes of a final model."""
    truth = paper_system()
    causes = []
    arrays = (model.a, model.b, model.gamma)
    if not all(np.all(np.isfinite(x)) for x in arrays):
        return math.inf, ["non-finite"]
    idx = float(mse_index(model, truth))
    if not math.isfinite(idx):
        causes.append("non-finite")
    if not is_stable(model.a):
        causes.append("unstable A")
    if math.isfinite(idx) and idx > 1.0:
        causes.append("index>1")
    return (idx if math.isfinite(idx) else math.inf), causes


def accuracy_run(task: tuple[float, int, int]) -> dict[str, Any]:
    """One data set: the online identifier and the batch 2SIV on the same samples."""
    sigma, seed, n = task
    d = generate(paper_system(), n, sigma, seed=seed)
    out: dict[str, Any] = {"sigma": sigma, "seed": seed}
    t0 = time.process_time()
    try:
        ident = OnlineIdentifier(NA, NB, NR)
        est = ident.update_many(d.u, d.y)
        idx, causes = _judge(est.model)
        out["online"] = {"index": idx, "causes": causes, "stage": est.stage, "projections": est.projections,
                         "resets": est.resets}
    except Exception as exc:  # noqa: BLE001 - a benchmark records every failure
        out["online"] = {"index": math.inf, "causes": ["exception"], "stage": "-", "projections": 0,
                         "resets": 0, "error": f"{type(exc).__name__}: {exc}"}
    out["online"]["cpu"] = time.process_time() - t0
    t0 = time.process_time()
    try:
        res = B.identify(d.u, d.y, NA, NB, NR)
        idx, causes = _judge(res.model)
        out["batch"] = {"index": idx, "causes": causes, "projections": res.stability_actions}
    except Exception as exc:  # noqa: BLE001
        out["batch"] = {"index": math.inf, "causes": ["exception"], "projections": 0,
                        "error": f"{type(exc).__name__}: {exc}"}
    out["batch"]["cpu"] = time.process_time() - t0
    return out


def _reconverge(dev: np.ndarray, band: float) -> int | None:
    """Samples from the jump to the first checkpoint from which ``dev <= band`` holds to the end."""
    outside = np.flatnonzero(dev > band)
    if outside.size == 0:
        return CHECK_EVERY  # inside from the first checkpoint on
    if outside[-1] == dev.size - 1:
        return None
    return int((outside[-1] + 2) * CHECK_EVERY)


def jump_run(task: tuple[int, int, float, tuple[float, float], float, tuple[float, ...]]) -> dict[str, Any]:
    """One jump data set with one forgetting factor: a-estimates at every checkpoint after the jump."""
    seed, n, sigma, a_new, lam, bands = task
    at = n // 2
    d = generate_with_change(paper_system(), n, sigma, seed, at=at, a_after=a_new)  # (a_1, a_2) -> a_new at `at`
    u, y = d.u, d.y
    ident = OnlineIdentifier(NA, NB, NR, forgetting=lam)
    ident.update_many(u[:at], y[:at])
    dev = []
    stages = Counter()
    for k in range(at, n, CHECK_EVERY):
        est = ident.update_many(u[k : k + CHECK_EVERY], y[k : k + CHECK_EVERY])
        a = est.model.a
        dev.append(float(np.max(np.abs(a - np.asarray(a_new)))) if np.all(np.isfinite(a)) else math.inf)
        stages[est.stage] += 1
    dev_arr = np.asarray(dev)
    half = dev_arr[dev_arr.size // 2 :]
    return {"seed": seed, "lambda": lam, "final_a": est.model.a.tolist(), "final_dev": float(dev_arr[-1]),
            "reconverge": {b: _reconverge(dev_arr, b) for b in bands},
            "inside": {b: float(np.mean(half <= b)) for b in bands}, "stages": dict(stages)}


def _fmt(x: float) -> str:
    return "inf" if not math.isfinite(x) else f"{x:.3g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="data sets per noise level (default 20)")
    ap.add_argument("--samples", type=int, default=100_000, help="samples per data set N (default 1e5)")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.01, 0.025, 0.05], help="noise levels")
    ap.add_argument("--seed", type=int, default=0, help="seed of data set 0 (default 0)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--jump-seeds", type=int, default=5, help="data sets of the jump test (default 5; 0 skips it)")
    ap.add_argument("--jump-sigma", type=float, default=0.01, help="noise level of the jump test (default 0.01)")
    ap.add_argument("--jump-a", type=float, nargs=2, default=[-1.3, 0.4], metavar=("A1", "A2"),
                    help="(a_1, a_2) after the jump (default -1.3 0.4)")
    ap.add_argument("--band", type=float, nargs="+", default=[0.1, 0.05],
                    help="re-convergence bands on max |a - a_new| (default 0.1 0.05)")
    ns = ap.parse_args(argv)
    if ns.seeds < 1 or ns.samples < 1000 or ns.jobs < 1:
        ap.error("need --seeds >= 1, --samples >= 1000, --jobs >= 1")

    wall0 = time.perf_counter()
    tasks = [(s, ns.seed + k, ns.samples) for s in ns.sigmas for k in range(ns.seeds)]
    a_new = (float(ns.jump_a[0]), float(ns.jump_a[1]))
    bands = tuple(float(b) for b in ns.band)
    jtasks = [(ns.seed + 1000 + k, ns.samples, ns.jump_sigma, a_new, lam, bands)
              for k in range(ns.jump_seeds) for lam in (0.999, 1.0)]
    print(f"online_accuracy: N = {ns.samples}, {ns.seeds} seeds x sigma {ns.sigmas}, {ns.jobs} workers, "
          f"load average {os.getloadavg()[0]:.1f}", flush=True)
    with mp.get_context("spawn").Pool(ns.jobs) as pool:
        jres_async = pool.map_async(jump_run, jtasks) if jtasks else None
        results = pool.map(accuracy_run, tasks, chunksize=1)
        jres = jres_async.get() if jres_async is not None else []
    wall = time.perf_counter() - wall0
    child = resource.getrusage(resource.RUSAGE_CHILDREN)

    ok = True
    print()
    print("Part 1: final MSE index (53), online (default options) vs batch 2SIV, same data")
    head = (f"{'sigma':>6} {'method':>7} {'median':>9} {'mean':>9} {'diverged':>8}  "
            + "  ".join(f"{c:>10}" for c in CAUSES) + f"  {'ratio med':>9}  notes")
    print(head)
    print("-" * len(head))
    for s in ns.sigmas:
        rows = [r for r in results if r["sigma"] == s]
        ratios = [r["online"]["index"] / r["batch"]["index"] for r in rows
                  if math.isfinite(r["online"]["index"]) and math.isfinite(r["batch"]["index"]) and r["batch"]["index"] > 0]
        med = {}
        for meth in ("online", "batch"):
            idx = np.array([r[meth]["index"] for r in rows])
            fin = idx[np.isfinite(idx)]
            med[meth] = float(np.median(idx))
            mean = float(np.mean(fin)) if fin.size else math.inf
            counts = Counter(c for r in rows for c in r[meth]["causes"])
            ndiv = sum(1 for r in rows if r[meth]["causes"])
            if meth == "online":
                stages = Counter(r["online"]["stage"] for r in rows)
                notes = ("stage " + ", ".join(f"{k} {v}" for k, v in sorted(stages.items()))
                         + f"; runs with projections {sum(1 for r in rows if r['online']['projections'])}"
                         + f"; resets {sum(r['online']['resets'] for r in rows)}")
                rtxt = f"{np.median(ratios):9.3g}" if ratios else f"{'-':>9}"
            else:
                notes = f"runs with projections {sum(1 for r in rows if r['batch']['projections'])}"
                rtxt = f"{'':>9}"
            errs = [r[meth].get("error") for r in rows if r[meth].get("error")]
            if errs:
                notes += f"; first exception: {errs[0]}"
            print(f"{s:6.3f} {meth:>7} {_fmt(med[meth]):>9} {_fmt(mean):>9} {ndiv:8d}  "
                  + "  ".join(f"{counts.get(c, 0):10d}" for c in CAUSES) + f"  {rtxt}  {notes}")
            if meth == "online" and ndiv:
                ok = False
        within = math.isfinite(med["online"]) and (med["online"] <= 2.0 * med["batch"] or not math.isfinite(med["batch"]))
        ok = ok and within
        print(f"{'':6} target online median <= 2 x batch median: "
              f"{'met' if within else 'NOT met'} ({_fmt(med['online'])} vs {_fmt(2.0 * med['batch'])})")
    cpu_online = sum(r["online"]["cpu"] for r in results)
    cpu_batch = sum(r["batch"]["cpu"] for r in results)
    print(f"CPU time: online {cpu_online:.1f} s ({len(results) * ns.samples / max(cpu_online, 1e-9):,.0f} samples/s), "
          f"batch {cpu_batch:.1f} s")

    if jres:
        print()
        print(f"Part 2: jump of (a_1, a_2) to {a_new} at N/2 = {ns.samples // 2}, sigma {ns.jump_sigma}; "
              f"estimate checked every {CHECK_EVERY} samples; band: max|a - a_new| <= b")
        cols = "".join(f" {'re-conv. b=' + format(b, 'g'):>17} {'inside':>6}" for b in bands)
        print(f"{'seed':>6} {'lambda':>7}{cols} {'final a':>18} {'final dev':>9}  stages after the jump")
        for r in sorted(jres, key=lambda r: (r["lambda"], r["seed"])):
            cells = ""
            for b in bands:
                rc = r["reconverge"][b]
                cells += f" {(str(rc) + ' samples') if rc is not None else 'never':>17} {100 * r['inside'][b]:5.0f}%"
            fa = "[" + ", ".join(f"{v:.4f}" for v in r["final_a"]) + "]"
            st = ", ".join(f"{k} {v}" for k, v in sorted(r["stages"].items()))
            print(f"{r['seed']:6d} {r['lambda']:7.3f}{cells} {fa:>18} {r['final_dev']:9.4f}  {st}")
        print("('inside': share of the checkpoints of the second half after the jump within the band)")
        for lam in (0.999, 1.0):
            for b in bands:
                rr = [r["reconverge"][b] for r in jres if r["lambda"] == lam]
                done = [v for v in rr if v is not None]
                print(f"lambda {lam}, band {b:g}: re-converged {len(done)}/{len(rr)}"
                      + (f", median {int(np.median(done))} samples, max {max(done)}" if done else ""))
    print()
    print(f"wall time {wall:.1f} s; CPU time of the workers {child.ru_utime + child.ru_stime:.1f} s; "
          f"load average now {os.getloadavg()[0]:.1f}")
    print("targets: " + ("met" if ok else "NOT met"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
