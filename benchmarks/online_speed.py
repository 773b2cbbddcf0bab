#!/usr/bin/env python
"""Cost per sample of the online identifier against one filterpy Kalman update (issue 14 targets).

    .venv/bin/python benchmarks/online_speed.py [--samples 20000] [--block 500] [--many 100000]
        [--loop-samples 4000] [--service SECONDS] [--refine ml|none] [--repeats 3]

In one run, on the paper system (na = 2, nb = 2, r = 5: 17 Stage I parameters), sigma = 0.025,
with the default options (the exact-likelihood refinement) unless ``--refine none``:

1. **update + read**: what a controller does every sample, ``est = ident.update(u_i, y_i)``
   then ``est.model.gamma``, timed with ``time.perf_counter_ns`` around the pair, after a
   warm-up of 3000 samples (stage ``ml``); **update** alone the same way.
2. **filterpy**: one ``filterpy.kalman.KalmanFilter.update`` (``dim_x = 17``, ``dim_z = 1``,
   ``H`` = the Stage I regressor (23) of the sample) on the same data: its median is the
   unit of the target rows (its mean on a shared machine includes other processes'
   preemptions).  The three are interleaved in blocks of ``--block`` calls so that the load of
   the shared machine affects them alike.  Then the machine's own interruptions: the gaps a
   loop that only reads the clock sees in 0.5 s (any timed call they land in includes them),
   and the cost of a call right after 1 ms and 10 ms of that loop, for filterpy and for update +
   read: the state the host's other work takes from a process over time (the first call of each
   interleaved block comes after the other two kinds' blocks).  The interleaved calls are timed
   ``--repeats`` times (3 by default) from the same state (identifiers restored from one
   ``state_dict``, a copy of the filter): the table and the target rows pool every repeat, and
   a line gives each call's least time over the repeats, the same work each time while the
   host's interruptions land on one repeat or another, so that the code's own p99.9 is told
   from the host's; with the number of gaps longer than the target that the update + read
   calls take at the measured rate, against the calls p99.9 lets be slower.
3. **update_many** over ``--many`` samples from a fresh identifier, three runs (median), each
   between two blocks of ``--block`` filterpy updates: the unit of its target row is the median
   of those updates, timed beside it (the machine's speed can change between the interleaved
   timing and these runs).
4. The **1 kHz control loop** of ``examples/adaptive_linearization.py`` (paced at 1 kHz, the
   two-stage options ``iv=True`` so that the default refinement runs inside the loop): the
   histogram of the identifier's time per sample (``update`` plus, on a refresh, the read of
   ``est.model.gamma``) and the counts of calls over 100 us and over 1 ms.
5. With ``--service S``: ``benchmarks/service_load.py --every 1 --phases 10k,batch --seconds S``
   in a subprocess (router, service, publisher, probe on loopback); its table is printed.

The target rows are printed side by side: update + read mean and p99.9 over one filterpy
update (targets <= 0.25x and <= 2x), update_many per sample over one filterpy update
(<= 0.1x), and the service rows when run.  Exit code 0 when the three identifier targets are
met, 1 otherwise.
"""

from __future__ import annotations

import os

import _blas  # noqa: F401  (one BLAS thread per process; before numpy)

import argparse  # noqa: E402
import copy  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "examples"))

import numpy as np  # noqa: E402
from filterpy.kalman import KalmanFilter  # noqa: E402

from online_wiener.recursive import OnlineIdentifier  # noqa: E402
from online_wiener.regressors import n_params, stage1_regressors, start_index  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402

NA, NB, NR = 2, 2, 5
WARMUP = 3000
TARGETS = {"mean": 0.25, "p99.9": 2.0, "many": 0.1}
EDGES_US = [0, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, float("inf")]


def _us(ns: list[int] | np.ndarray) -> np.ndarray:
    return np.asarray(ns, dtype=float) / 1000.0


def _histogram(us: np.ndarray) -> list[str]:
    counts, _ = np.histogram(us, bins=EDGES_US)
    out = []
    for lo, hi, c in zip(EDGES_US[:-1], EDGES_US[1:], counts):
        label = f"{lo:g}-{hi:g} us" if hi != float("inf") else f">= {lo:g} us"
        bar = "#" * int(round(50 * c / max(1, us.size))) if c else ""
        out.append(f"  {label:>14} {c:8d}  {bar}")
    return out


def clock_gaps(seconds: float = 0.5, floor_us: float = 5.0) -> np.ndarray:
    """The gaps (us) of at least ``floor_us`` that a loop doing nothing but read the clock sees
    over ``seconds``: the machine's own interruptions (timer ticks, other processes, a
    hypervisor), which land in any timed call as well."""
    clock = time.perf_counter_ns
    floor = int(floor_us * 1000)
    gaps = []
    last = clock()
    end = last + int(seconds * 1e9)
    while last < end:
        now = clock()
        if now - last >= floor:
            gaps.append(now - last)
        last = now
    return _us(gaps)


def after_pause(call, pause_s: float, reps: int = 25) -> float:
    """Median time (us) of ``call()`` right after ``pause_s`` seconds of a loop that only reads the
    clock: the process does nothing else meanwhile, so what the pause costs the call is the state
    (caches, predictors) that the host's other work takes from it over that time."""
    clock = time.perf_counter_ns
    out = []
    for _ in range(reps):
        end = clock() + int(pause_s * 1e9)
        while clock() < end:
            pass
        s = clock()
        call()
        out.append(clock() - s)
    return float(np.median(_us(out)))


def _filterpy_ns(kf: KalmanFilter, H_rows: list[np.ndarray], z_rows: list[np.ndarray], lo: int, hi: int) -> list[int]:
    """The times (ns) of filterpy's updates on the benchmark's rows ``lo`` to ``hi``."""
    clock = time.perf_counter_ns
    out = []
    for j in range(lo, hi):
        H, z = H_rows[j], z_rows[j]
        s = clock()
        kf.update(z, H=H)
        out.append(clock() - s)
    return out


def filterpy_block(kf: KalmanFilter, H_rows: list[np.ndarray], z_rows: list[np.ndarray], n: int) -> np.ndarray:
    """The times (us) of ``n`` filterpy updates on the benchmark's rows (from the first)."""
    return _us(_filterpy_ns(kf, H_rows, z_rows, 0, min(n, len(H_rows))))


def interleaved(ident: OnlineIdentifier, ident_read: OnlineIdentifier, kf: KalmanFilter, u: list[float],
                y: list[float], H_rows: list[np.ndarray], z_rows: list[np.ndarray], samples: int,
                block: int) -> tuple[dict[str, list[int]], set[str]]:
    """The times (ns) of ``samples`` calls of each kind from sample ``WARMUP``, interleaved in
    blocks of ``block``: ``ident.update``, ``ident_read.update`` then ``est.model.gamma``, and
    ``kf.update``; and the stages the read estimates were at (one per block)."""
    lat: dict[str, list[int]] = {"update": [], "update + read": [], "filterpy": []}
    clock = time.perf_counter_ns
    stages = set()
    k = 0
    while k < samples:
        kk = min(samples, k + block)
        rec = lat["update"]
        for i in range(WARMUP + k, WARMUP + kk):
            ui, yi = u[i], y[i]
            s = clock()
            ident.update(ui, yi)
            rec.append(clock() - s)
        rec = lat["update + read"]
        for i in range(WARMUP + k, WARMUP + kk):
            ui, yi = u[i], y[i]
            s = clock()
            est = ident_read.update(ui, yi)
            _ = est.model.gamma
            rec.append(clock() - s)
        stages.add(est.stage)
        lat["filterpy"].extend(_filterpy_ns(kf, H_rows, z_rows, k, kk))
        k = kk
    return lat, stages


def control_loop(samples: int, seed: int) -> np.ndarray:
    """Per-sample identifier time (us) of the example's loop paced at 1 kHz."""
    import adaptive_linearization as ex

    per = max(1, (samples - 2000) // len(ex.DEFAULT_SETPOINTS))
    res = ex.run(warmup=2000, samples_per_setpoint=per, rate=1000.0, iv=True, seed=seed)
    print(f"control loop: {res.samples} samples at 1 kHz, {res.overruns} overruns, final stage {res.stage}, "
          f"IAE ratio {res.ratio:.2f}")
    return _us(res.call_ns)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000, help="timed calls of each kind (default 20000)")
    ap.add_argument("--block", type=int, default=500, help="calls per interleaved block (default 500)")
    ap.add_argument("--many", type=int, default=100_000, help="samples of the update_many runs (default 1e5)")
    ap.add_argument("--loop-samples", type=int, default=4000, help="samples of the 1 kHz loop (0: skip)")
    ap.add_argument("--service", type=float, default=0.0, metavar="SECONDS",
                    help="also run the service phases for this many seconds each (default: skip)")
    ap.add_argument("--refine", choices=["ml", "none"], default="ml", help="identifier refinement (default ml)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="times the interleaved calls are timed, from the same state (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="data seed (default 0)")
    ns = ap.parse_args(argv)
    if ns.samples < 1 or ns.block < 1 or ns.many < 1 or ns.repeats < 1:
        ap.error("--samples, --block, --many and --repeats must be >= 1")
    opts = {"refine": None if ns.refine == "none" else "ml"}

    d = generate(paper_system(), max(WARMUP + 2 * ns.samples, ns.many), 0.025, seed=ns.seed)
    u, y = d.u.tolist(), d.y.tolist()
    p = n_params(NA, NB, NR)
    X, t = stage1_regressors(d.u, d.y, NA, NB, NR)
    n0 = start_index(NA, NB)

    ident = OnlineIdentifier(NA, NB, NR, **opts)
    ident.update_many(d.u[:WARMUP], d.y[:WARMUP])
    ident_read = OnlineIdentifier(NA, NB, NR, **opts)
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

    lat: dict[str, list[int]] = {"update": [], "update + read": [], "filterpy": []}
    print(f"online_speed: refine={opts['refine']}, {ns.samples} timed calls of each kind in blocks of {ns.block}, "
          f"{ns.repeats} repeat(s), Python {platform.python_version()}, numpy {np.__version__}, load average "
          f"{os.getloadavg()[0]:.1f}", flush=True)
    warm, warm_kf = ident.state_dict(), copy.deepcopy(kf)
    runs, stages = [], set()
    for rep in range(ns.repeats):
        if rep:  # the same calls again, from the same state (a restored identifier takes the same steps)
            ident, ident_read = OnlineIdentifier.from_state_dict(warm), OnlineIdentifier.from_state_dict(warm)
            kf = copy.deepcopy(warm_kf)
        run, got = interleaved(ident, ident_read, kf, u, y, H_rows, z_rows, ns.samples, ns.block)
        runs.append(run)
        stages |= got
        for name in lat:
            lat[name].extend(run[name])
    print()
    print(f"{'per call':>15} {'median us':>10} {'mean us':>8} {'p99 us':>8} {'p99.9 us':>9} {'max us':>8}")
    res = {}
    for name, vals in lat.items():
        a = _us(vals)
        res[name] = {"median": float(np.median(a)), "mean": float(a.mean()), "p99": float(np.percentile(a, 99)),
                     "p99.9": float(np.percentile(a, 99.9)), "max": float(a.max())}
        r = res[name]
        print(f"{name:>15} {r['median']:10.1f} {r['mean']:8.1f} {r['p99']:8.1f} {r['p99.9']:9.1f} {r['max']:8.1f}")
    print(f"(identifier stage during the timing: {', '.join(sorted(stages))})")
    if ns.repeats > 1:
        own = {name: _us(np.min([r[name] for r in runs], axis=0)) for name in ("update + read", "filterpy")}
        own_unit = float(np.median(own["filterpy"]))
        # each call's least time over the repeats: the same work each time, while the host's
        # interruptions land on one repeat or another
        print(f"each call's least time of {ns.repeats} repeats (the host's interruptions removed): update + read "
              f"median {np.median(own['update + read']):.1f} us, p99.9 {np.percentile(own['update + read'], 99.9):.1f}"
              f" us = {np.percentile(own['update + read'], 99.9) / own_unit:.2f}x filterpy's median "
              f"{own_unit:.1f} us (whose own p99.9 is {np.percentile(own['filterpy'], 99.9) / own_unit:.2f}x it; "
              f"in all calls {res['filterpy']['p99.9'] / res['filterpy']['median']:.2f}x)")
    gaps, kf_med = clock_gaps(), res["filterpy"]["median"]
    print(f"machine: {gaps.size / 0.5:.0f} gaps/s of >= 5 us in a loop that only reads the clock (median "
          f"{np.median(gaps) if gaps.size else 0.0:.1f} us), {np.sum(gaps > 2 * kf_med) / 0.5:.0f}/s longer on "
          f"their own than the p99.9 target (2 filterpy medians)")
    busy = float(np.sum(lat["update + read"])) / 1e9
    print(f"  at that rate the update + read calls ({busy * 1e3:.0f} ms in all) take about "
          f"{np.sum(gaps > 2 * kf_med) / 0.5 * busy:.0f} such gaps, against the "
          f"{len(lat['update + read']) // 1000} calls that p99.9 lets be slower than the target")

    nxt = iter(range(WARMUP + ns.samples, WARMUP + 2 * ns.samples))

    def read_next() -> None:
        i = next(nxt)
        _ = ident_read.update(u[i], y[i]).model.gamma

    pauses = [(ms, after_pause(lambda: kf.update(z_rows[0], H=H_rows[0]), ms / 1e3), after_pause(read_next, ms / 1e3))
              for ms in (1, 10)]
    print(f"after a pause of a loop that only reads the clock, median of 25 calls (the first call of each "
          f"interleaved block follows one of about {ns.block * (kf_med + 2 * res['update']['median']) / 1e3:.0f} ms):")
    for ms, a, b in pauses:
        print(f"  {ms:3d} ms: one filterpy update {a:6.1f} us ({a / kf_med:4.1f}x its median), update + read {b:6.1f} us")

    many, many_kf = [], []
    for _rep in range(3):
        # each run beside a block of filterpy updates before and after it: the machine's speed
        # changes from one second to the next, and the ratio is of calls timed together
        many_kf.extend(filterpy_block(kf, H_rows, z_rows, ns.block))
        fresh = OnlineIdentifier(NA, NB, NR, **opts)
        w0 = time.perf_counter()
        est = fresh.update_many(d.u[: ns.many], d.y[: ns.many])
        many.append((time.perf_counter() - w0) / ns.many * 1e6)
        many_kf.extend(filterpy_block(kf, H_rows, z_rows, ns.block))
    many_us, many_unit = float(np.median(many)), float(np.median(many_kf))
    print(f"update_many: {ns.many} samples, median of 3 runs {many_us:.2f} us per sample "
          f"({1e6 / many_us:,.0f} samples/s), final stage {est.stage}; filterpy update beside these runs: "
          f"median {many_unit:.1f} us")

    # the unit: the median filterpy update (its mean on this shared machine includes the
    # preemptions of other processes, which the percentiles of every row include anyway)
    kf_unit = res["filterpy"]["median"]
    rows = [
        ("update + read est.model, mean / one filterpy KF update", res["update + read"]["mean"] / kf_unit,
         TARGETS["mean"]),
        ("same, p99.9 / one filterpy KF update", res["update + read"]["p99.9"] / kf_unit, TARGETS["p99.9"]),
        ("update_many, per sample / one filterpy KF update beside it", many_us / many_unit, TARGETS["many"]),
    ]
    loop = None
    if ns.loop_samples > 0:
        print()
        loop = control_loop(ns.loop_samples, ns.seed)
    print()
    print(f"targets (one filterpy KF update = {kf_unit:.1f} us, its median in the interleaved timing, mean "
          f"{res['filterpy']['mean']:.1f} us; beside update_many {many_unit:.1f} us)")
    print(f"{'figure':<58} {'measured':>9} {'target':>8}")
    ok = True
    for name, value, target in rows:
        met = value <= target
        ok &= met
        print(f"{name:<58} {value:8.2f}x {'<= ' + format(target, 'g') + 'x':>8}  {'met' if met else 'NOT met'}")
    if loop is not None:
        print()
        print(f"1 kHz control loop (examples/adaptive_linearization.py): identifier time per sample, "
              f"median {np.median(loop):.1f} us, p99.9 {np.percentile(loop, 99.9):.1f} us, max {loop.max():.1f} us")
        for line in _histogram(loop):
            print(line)
        print(f"  calls over 100 us: {int((loop > 100).sum())}, over 1 ms: {int((loop > 1000).sum())} "
              f"(of {loop.size})")
    if ns.service > 0:
        print()
        print("service (benchmarks/service_load.py --every 1 --phases 10k,batch):", flush=True)
        proc = subprocess.run([sys.executable, os.path.join(HERE, "service_load.py"), "--every", "1",
                               "--phases", "10k,batch", "--seconds", f"{ns.service:g}"],
                              capture_output=True, text=True, timeout=60 + 10 * ns.service)
        print(proc.stdout.rstrip())
        if proc.returncode != 0:
            print(proc.stderr.rstrip()[-2000:])
    print()
    print(f"load average now {os.getloadavg()[0]:.1f}; identifier targets: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
