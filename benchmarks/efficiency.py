#!/usr/bin/env python
"""Efficiency of the exact-likelihood estimators against the Cramér-Rao bound.

Protocol: the paper's system (49)-(52), uniform input on [-1, 1], ``--samples``
samples (1e5) per data set, ``--seeds`` data sets (20) at each noise level
``sigma`` in ``--sigmas`` (0.01, 0.025, 0.05; the standard deviation of the
white ``eps_i`` entering before the nonlinearity).  Data set ``k`` uses the seed
``--seed + k`` at every noise level.  Orders na = 2, nb = 2, r = 5; the MSE
index (53).

Per data set: LS (24), 2SIV (39)-(48), the batch ML estimate
(:func:`online_wiener.likelihood.ml`, default options: 2SIV start with the LS
fallback), the online identifier with its default options (the exact-likelihood
refinement; final estimate after the last sample; skipped with ``--no-online``), and the
Cramér-Rao bound for the same data (:func:`online_wiener.bounds.crb`, ``sigma`` unknown): of
the index and of every parameter.

Besides the index, the **full parameter vector** ``p = (a, b, gamma_0, gamma_2..r)``: per
method and parameter, the mean squared error over the data sets divided by the mean CRB
variance of that parameter (``MSE / CRB`` per parameter, and its largest value).

A run *fails* when the estimator raises, gives a non-finite index, or (ML) does
not report convergence or returns a ``g`` that is not increasing on the data
range, or (online) ends in a stage other than ``ml`` (a fallback) or with an unstable ``A``.
Statistics are over the runs that did not fail.

Targets (issues 6 and 14): batch ML mean index <= 1.5 x mean CRB, online final
<= 2 x mean CRB and every parameter's MSE <= 2 x its CRB, zero failures at every noise level.

Run ``python benchmarks/efficiency.py --help`` for the options; per-run results
(JSON) go to ``--out``.
"""

from __future__ import annotations

import os

import _blas  # noqa: F401  (one BLAS thread per process; before numpy)

import argparse  # noqa: E402
import math  # noqa: E402
import multiprocessing as mp  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from online_wiener import batch as B  # noqa: E402
from online_wiener import likelihood as LK  # noqa: E402
from online_wiener.bounds import crb  # noqa: E402
from online_wiener.cli import dumps  # noqa: E402
from online_wiener.model import is_stable, mse_index  # noqa: E402
from online_wiener.recursive import OnlineIdentifier  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402

NA, NB, R = 2, 2, 5
METHODS = ["LS", "2SIV", "ML", "online ML"]
#: Target ratios of the mean index to the mean CRB.
TARGETS = {"ML": 1.5, "online ML": 2.0}
NA_ONLINE = "n/a (--no-online)"


def _params(model: Any) -> np.ndarray:
    """``p = (a, b, gamma_0, gamma_2..r)``."""
    return np.concatenate((model.a, model.b, [model.gamma[0]], model.gamma[2:]))


def _increasing_on(model: Any, y: np.ndarray) -> bool:
    return bool(model.is_monotone(float(np.min(y)), float(np.max(y))))


def run_one(job: tuple[float, int, int, bool]) -> dict[str, Any]:
    """All estimators and the bound on one data set."""
    sigma, seed, samples, with_online = job
    truth = paper_system()
    d = generate(truth, samples, sigma, seed=seed)
    out: dict[str, Any] = {"sigma": sigma, "seed": seed}

    def record(name: str, fn: Any) -> Any:
        t0 = time.perf_counter()
        try:
            res = fn()
        except Exception as exc:  # counted as a failure, reported by type
            out[name] = {"index": None, "failed": f"{type(exc).__name__}: {exc}"}
            return None
        dt = time.perf_counter() - t0
        out[name] = {"time": dt}
        return res

    p_true = _params(truth)

    def scored(name: str, model: Any) -> None:
        out[name]["index"] = mse_index(model, truth)
        out[name]["sqerr"] = ((_params(model) - p_true) ** 2).tolist()

    res = record("LS", lambda: B.ls(d.u, d.y, NA, NB, R))
    if res is not None:
        scored("LS", res.model)
    res = record("2SIV", lambda: B.two_stage_iv(d.u, d.y, NA, NB, R))
    if res is not None:
        scored("2SIV", res.model)
        out["2SIV"]["projections"] = res.stability_actions
    res = record("ML", lambda: LK.ml(d.u, d.y, NA, NB, R))
    if res is not None:
        x = res.extra
        scored("ML", res.model)
        out["ML"].update(converged=bool(x["converged"]),
                         iterations=res.iterations, start=x["start"], stop=x["stop"],
                         touching=len(x["touching_points"]), monotone=_increasing_on(res.model, d.y))
        if not (x["converged"] and out["ML"]["monotone"]):
            out["ML"]["failed"] = f"converged={x['converged']} monotone={out['ML']['monotone']} ({x['stop']})"
    if with_online:
        def online() -> Any:
            return OnlineIdentifier(NA, NB, R).update_many(d.u, d.y)  # the defaults: refine="ml"

        est = record("online ML", online)
        if est is not None:
            scored("online ML", est.model)
            out["online ML"]["stage"] = est.stage
            if est.stage != "ml" or not is_stable(est.model.a):
                out["online ML"]["failed"] = f"stage {est.stage}, A stable {is_stable(est.model.a)}"
    t0 = time.perf_counter()
    try:
        bound = crb(truth, d.u, d.y, sigma)
        out["CRB"] = {"index": bound.index, "var": (bound.std ** 2).tolist(), "time": time.perf_counter() - t0}
    except Exception as exc:
        out["CRB"] = {"index": None, "failed": f"{type(exc).__name__}: {exc}"}
    for name in METHODS + ["CRB"]:
        if name in out:
            idx = out[name].get("index")
            if idx is None or not math.isfinite(idx):
                out[name]["index"] = None
                out[name].setdefault("failed", "non-finite index")
    return out


def _fmt(x: float | None, spec: str = ".3g") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def _ratio(x: float) -> str:
    return _fmt(x, ".2f") if math.isfinite(x) and abs(x) < 1e5 else _fmt(x, ".3g")


def summarize(runs: list[dict[str, Any]], sigmas: list[float], with_online: bool) -> tuple[str, bool]:
    lines: list[str] = []
    ok = True
    header = f"{'method':<11}{'mean':>11}{'median':>11}{'mean/CRB':>10}{'median/CRB':>12}{'failures':>10}"
    for sigma in sigmas:
        rs = [r for r in runs if r["sigma"] == sigma]
        bound = np.array([r["CRB"]["index"] for r in rs if r["CRB"]["index"] is not None])
        cm, cmed = (float(np.mean(bound)), float(np.median(bound))) if bound.size else (math.nan, math.nan)
        lines.append(f"sigma = {sigma}  ({len(rs)} data sets)")
        lines.append(header)
        for name in METHODS:
            if name == "online ML" and not with_online:
                lines.append(f"{name:<11}{NA_ONLINE:>54}")
                continue
            vals = np.array([r[name]["index"] for r in rs if name in r and "failed" not in r[name]])
            fails = sum(1 for r in rs if name in r and "failed" in r[name])
            mean = float(np.mean(vals)) if vals.size else math.nan
            med = float(np.median(vals)) if vals.size else math.nan
            lines.append(f"{name:<11}{_fmt(mean):>11}{_fmt(med):>11}{_ratio(mean / cm):>10}"
                         f"{_ratio(med / cmed):>12}{fails:>10}")
            if name in TARGETS:
                good = fails == 0 and vals.size > 0 and mean <= TARGETS[name] * cm
                ok &= good
        lines.append(f"{'CRB':<11}{_fmt(cm):>11}{_fmt(cmed):>11}{'':>10}{'':>12}"
                     f"{sum(1 for r in rs if 'failed' in r['CRB']):>10}")
        var = [r["CRB"]["var"] for r in rs if "var" in r["CRB"]]
        if var:
            cvar = np.mean(var, axis=0)
            names = LK.parameter_names(NA, NB, R)
            lines.append("per-parameter MSE / CRB (mean squared error over the data sets / mean CRB variance):")
            lines.append(f"{'method':<11}" + "".join(f"{n:>9}" for n in names) + f"{'max':>9}")
            for name in METHODS:
                errs = [r[name]["sqerr"] for r in rs if name in r and "failed" not in r[name] and "sqerr" in r[name]]
                if not errs:
                    continue
                ratio = np.mean(errs, axis=0) / cvar
                lines.append(f"{name:<11}" + "".join(f"{_ratio(v):>9}" for v in ratio) + f"{_ratio(ratio.max()):>9}")
                if name == "online ML":
                    ok &= bool(ratio.max() <= TARGETS[name])
            lines.append(f"{'CRB std':<11}" + "".join(f"{_fmt(v, '.2g'):>9}" for v in np.sqrt(cvar)))
        ml = [r["ML"] for r in rs if "failed" not in r["ML"]]
        if ml:
            starts = {s: sum(1 for m in ml if m["start"] == s) for s in ("2siv", "ls")}
            lines.append(
                f"ML: start 2siv/ls {starts['2siv']}/{starts['ls']}, monotonicity constraint active in "
                f"{sum(1 for m in ml if m['touching'])}/{len(ml)}, iterations median "
                f"{int(np.median([m['iterations'] for m in ml]))}, time per fit median "
                f"{np.median([m['time'] for m in ml]):.2f} s (2SIV alone "
                f"{np.median([r['2SIV']['time'] for r in rs if 'time' in r['2SIV']]):.2f} s)")
        for name in METHODS:
            for r in rs:
                if name in r and "failed" in r[name]:
                    lines.append(f"  {name} failed on seed {r['seed']}: {r[name]['failed']}")
        lines.append("")
    verdict = []
    for name, k in TARGETS.items():
        if name == "online ML" and not with_online:
            verdict.append(f"online ML <= {k} x CRB: {NA_ONLINE}")
            continue
        res = []
        for sigma in sigmas:
            rs = [r for r in runs if r["sigma"] == sigma]
            cm = float(np.mean([r["CRB"]["index"] for r in rs if r["CRB"]["index"] is not None]))
            vals = [r[name]["index"] for r in rs if "failed" not in r[name]]
            fails = sum(1 for r in rs if "failed" in r[name])
            good = fails == 0 and bool(vals) and float(np.mean(vals)) <= k * cm
            if name == "online ML":
                var = [r["CRB"]["var"] for r in rs if "var" in r["CRB"]]
                errs = [r[name]["sqerr"] for r in rs if "failed" not in r[name]]
                good = good and bool(errs) and float((np.mean(errs, axis=0) / np.mean(var, axis=0)).max()) <= k
            res.append(good)
        extra = " and every parameter's MSE <= {k} x its CRB".format(k=k) if name == "online ML" else ""
        verdict.append(f"{name} mean <= {k} x CRB{extra} and zero failures at every sigma: "
                       f"{'PASS' if all(res) else 'FAIL'}")
    lines.extend(verdict)
    return "\n".join(lines), ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20, help="data sets per noise level (default 20)")
    ap.add_argument("--samples", type=int, default=100_000, help="samples N per data set (default 1e5)")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.01, 0.025, 0.05],
                    help="noise standard deviations (default 0.01 0.025 0.05)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first data set (default 0)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--no-online", action="store_true", help="skip the online refined estimate")
    ap.add_argument("--out", default=os.path.join("benchmarks", "out", "efficiency.json"),
                    help="per-run results (JSON); default benchmarks/out/efficiency.json")
    ns = ap.parse_args(argv)
    if ns.seeds < 1 or ns.samples < 100 or ns.jobs < 1:
        ap.error("--seeds and --jobs must be >= 1, --samples >= 100")
    with_online = not ns.no_online
    jobs = [(s, ns.seed + k, ns.samples, with_online) for s in ns.sigmas for k in range(ns.seeds)]
    print(f"efficiency: paper system, N = {ns.samples}, {ns.seeds} data sets x sigma {ns.sigmas}, "
          f"{ns.jobs} workers, online refine {'on' if with_online else 'off'}")
    sys.stdout.flush()
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(ns.jobs) as pool:
        runs = pool.map(run_one, jobs, chunksize=1)
    elapsed = time.perf_counter() - t0
    text, ok = summarize(runs, ns.sigmas, with_online)
    print(text)
    print(f"elapsed {elapsed:.1f} s")
    os.makedirs(os.path.dirname(os.path.abspath(ns.out)), exist_ok=True)
    with open(ns.out, "w", encoding="utf-8") as fh:
        fh.write(dumps({"samples": ns.samples, "seeds": ns.seeds, "sigmas": ns.sigmas, "runs": runs}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
