#!/usr/bin/env python
"""Per-sample latency of the online identifier against one filterpy Kalman update.

    .venv/bin/python benchmarks/online_speed.py [--samples 20000] [--block 500] [--many 100000]

In one run, on the paper system (na = 2, nb = 2, r = 5: 17 Stage I parameters),
sigma = 0.025:

1. **update**: ``OnlineIdentifier.update(u_i, y_i)`` with the default options, after a
   warm-up of 1000 samples (so it runs Stage I LS and IV and Stage II), timed with
   ``time.perf_counter_ns`` around each call.  ``update`` returns an
   :class:`~online_wiener.recursive.Estimate` whose solves happen when it is read, so
   **update + read** also times ``update`` followed by reading ``est.model`` and
   ``est.se_theta`` (what a caller that uses every estimate pays).
2. **filterpy**: one ``filterpy.kalman.KalmanFilter.update`` (``dim_x = 17``,
   ``dim_z = 1``, ``H`` = the Stage I regressor (23) of the sample, a different one for
   every call) on the same data.

The three are interleaved in blocks of ``--block`` calls (update, update + read,
filterpy, update, ...) so that the load of the shared machine affects them alike.  For
each: median, p99 and mean of the per-call wall times, and the CPU time per call
(``time.process_time`` over each block, divided by its calls).  The ratio update /
filterpy is given on the medians and on CPU time (target <= 1.0).

3. **update_many** over ``--many`` samples (1e5) from a fresh identifier, three times:
   samples/s by wall-clock and by CPU time (target >= 50 000 samples/s).

Exit code 0 when both targets are met (median ratio and CPU ratio <= 1.0, update_many
>= 50 000 samples/s on CPU time), 1 otherwise.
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
from filterpy.kalman import KalmanFilter  # noqa: E402

from online_wiener.recursive import OnlineIdentifier  # noqa: E402
from online_wiener.regressors import n_params, stage1_regressors, start_index  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402

NA, NB, NR = 2, 2, 5
WARMUP = 1000
TARGET_RATIO = 1.0
TARGET_RATE = 50_000.0


def _stats(ns: list[int]) -> tuple[float, float, float]:
    a = np.asarray(ns, dtype=float) / 1000.0  # microseconds
    return float(np.median(a)), float(np.percentile(a, 99)), float(a.mean())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000, help="timed calls of each kind (default 20000)")
    ap.add_argument("--block", type=int, default=500, help="calls per interleaved block (default 500)")
    ap.add_argument("--many", type=int, default=100_000, help="samples of the update_many runs (default 1e5)")
    ap.add_argument("--seed", type=int, default=0, help="data seed (default 0)")
    ns = ap.parse_args(argv)
    if ns.samples < 1 or ns.block < 1 or ns.many < 1:
        ap.error("--samples, --block and --many must be >= 1")

    m = paper_system()
    n_total = WARMUP + 2 * ns.samples
    d = generate(m, max(n_total, ns.many), 0.025, seed=ns.seed)
    u, y = d.u.tolist(), d.y.tolist()
    p = n_params(NA, NB, NR)
    X, t = stage1_regressors(d.u, d.y, NA, NB, NR)
    n0 = start_index(NA, NB)

    # identifiers in steady state (past warming, LS and the start of IV)
    ident = OnlineIdentifier(NA, NB, NR)
    ident.update_many(d.u[:WARMUP], d.y[:WARMUP])
    ident_read = OnlineIdentifier(NA, NB, NR)
    ident_read.update_many(d.u[:WARMUP], d.y[:WARMUP])
    kf = KalmanFilter(dim_x=p, dim_z=1)
    kf.x = np.zeros((p, 1))
    kf.P = np.eye(p) * 1e4
    kf.F = np.eye(p)
    kf.Q = np.zeros((p, p))
    kf.R = np.array([[1.0]])
    H_rows = [X[i - n0][None, :].copy() for i in range(WARMUP, WARMUP + ns.samples)]
    z_rows = [np.array([[t[i - n0]]]) for i in range(WARMUP, WARMUP + ns.samples)]
    for i in range(200):  # a filter that has seen data, like the identifier
        kf.update(np.array([[t[i]]]), H=X[i][None, :])

    lat = {"update": [], "update + read": [], "filterpy": []}
    cpu = {k: 0.0 for k in lat}
    clock = time.perf_counter_ns
    pclock = time.process_time
    stage_seen = set()
    k = 0
    print(f"online_speed: {ns.samples} timed calls of each kind in blocks of {ns.block}, Python "
          f"{platform.python_version()}, numpy {np.__version__}, load average {os.getloadavg()[0]:.1f}", flush=True)
    while k < ns.samples:
        kk = min(ns.samples, k + ns.block)
        # update
        rec = lat["update"]
        c0 = pclock()
        for i in range(WARMUP + k, WARMUP + kk):
            ui, yi = u[i], y[i]
            s = clock()
            ident.update(ui, yi)
            rec.append(clock() - s)
        cpu["update"] += pclock() - c0
        # update + read of the estimate
        rec = lat["update + read"]
        c0 = pclock()
        for i in range(WARMUP + k, WARMUP + kk):
            ui, yi = u[i], y[i]
            s = clock()
            est = ident_read.update(ui, yi)
            _ = est.model, est.se_theta
            rec.append(clock() - s)
        stage_seen.add(est.stage)
        cpu["update + read"] += pclock() - c0
        # filterpy
        rec = lat["filterpy"]
        c0 = pclock()
        for j in range(k, kk):
            H, z = H_rows[j], z_rows[j]
            s = clock()
            kf.update(z, H=H)
            rec.append(clock() - s)
        cpu["filterpy"] += pclock() - c0
        k = kk

    print()
    print(f"{'per call':>15} {'median us':>10} {'p99 us':>8} {'mean us':>8} {'CPU us':>7}")
    res = {}
    for name, ns_list in lat.items():
        med, p99, mean = _stats(ns_list)
        c = cpu[name] / len(ns_list) * 1e6
        res[name] = (med, p99, mean, c)
        print(f"{name:>15} {med:10.1f} {p99:8.1f} {mean:8.1f} {c:7.1f}")
    print(f"(identifier stage during the timing: {', '.join(sorted(stage_seen))}; "
          f"filterpy P trace {float(np.trace(kf.P)):.3g})")
    r_med = res["update"][0] / res["filterpy"][0]
    r_cpu = res["update"][3] / res["filterpy"][3]
    r_med_read = res["update + read"][0] / res["filterpy"][0]
    r_cpu_read = res["update + read"][3] / res["filterpy"][3]
    print()
    print(f"ratio update / filterpy update: {r_med:.2f} (medians), {r_cpu:.2f} (CPU time)   target <= {TARGET_RATIO}")
    print(f"ratio update + read / filterpy update: {r_med_read:.2f} (medians), {r_cpu_read:.2f} (CPU time)")

    print()
    rates = []
    for rep in range(3):
        fresh = OnlineIdentifier(NA, NB, NR)
        uu, yy = d.u[: ns.many], d.y[: ns.many]
        w0, c0 = time.perf_counter(), pclock()
        est = fresh.update_many(uu, yy)
        w, c = time.perf_counter() - w0, pclock() - c0
        rates.append((ns.many / w, ns.many / c))
        print(f"update_many {ns.many} samples, run {rep + 1}: {w:.3f} s wall ({ns.many / w:,.0f} samples/s), "
              f"{c:.3f} s CPU ({ns.many / c:,.0f} samples/s); final stage {est.stage}")
    best_cpu = max(r[1] for r in rates)
    med_cpu = float(np.median([r[1] for r in rates]))
    print(f"update_many: median {med_cpu:,.0f} samples/s (CPU time), best {best_cpu:,.0f}   target >= {TARGET_RATE:,.0f}")
    ok = r_med <= TARGET_RATIO and r_cpu <= TARGET_RATIO and med_cpu >= TARGET_RATE
    print()
    print(f"load average now {os.getloadavg()[0]:.1f}; targets: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
