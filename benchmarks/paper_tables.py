#!/usr/bin/env python
"""The paper's simulation study (Section 5, Tables 1-3, Figs. 2-4) with the batch estimators.

Protocol (Janczak & Korbicz 2019, Section 5): the system (49)-(52), uniform input on
[-1, 1], ``--runs`` data sets (50) of ``--samples`` samples (1e5) at every noise level
``sigma`` in ``--sigmas`` (0.01, 0.025, 0.05; ``sigma`` is the standard deviation of the
white ``eps_i`` entering before the nonlinearity, see docs/paper-notes.md), the MSE index (53).
Estimators: LS (24), OVIV (37)-(38), 2SIV (39)-(48) with the paper's Stage II
instruments (44) built from ``s~`` (41), and 2SIV with instruments built from the
simulated linear output ``s^ = B/A u`` (34).

Data set ``k`` uses the seed ``--seed + k`` at every noise level (same input, same
normalised noise, scaled by ``sigma``).  OVIV and both 2SIV variants share one Stage I
per data set (see :func:`estimate_all`), which halves the run time.

A run of a method has *diverged* when at least one of:

* ``projection``: an auxiliary model ``B/A`` had an unstable ``A`` and had to be
  projected into the unit circle before it could be simulated
  (``BatchResult.stability_actions > 0``; never for LS, which simulates nothing);
* ``failed``: the estimator raised, or the index is not finite;
* ``index>1``: the MSE index (53) exceeds 1.

The statistics (mean, median, variance) are over every run with a finite index; the
``median*`` column is over the runs that did not diverge.

Run ``python benchmarks/paper_tables.py --help`` for the options.  Figures (PNG) and
the per-run results (JSON) go to ``--out`` (default ``benchmarks/out/``).
"""

from __future__ import annotations

import os

import _blas  # noqa: F401  (one BLAS thread per process; before numpy)

import argparse  # noqa: E402
import multiprocessing as mp  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from online_wiener import batch as B  # noqa: E402
from online_wiener.cli import dumps  # noqa: E402
from online_wiener.model import WienerModel, is_stable, mse_index  # noqa: E402
from online_wiener.regressors import theta_from_model  # noqa: E402
from online_wiener.systems import generate, paper_system  # noqa: E402

NA, NB, R = 2, 2, 5

#: The methods compared, in table order.
METHODS = ["LS", "OVIV", "2SIV(paper)", "2SIV(s^)"]
_INSTRUMENTS = {"2SIV(paper)": "paper", "2SIV(s^)": "simulated"}

#: Median MSE index of an independent implementation of the same protocol (12-20 seeds).
REFERENCE_MEDIAN = {
    0.01: {"LS": 7.1e-4, "OVIV": 3.2e-5, "2SIV(paper)": 4.9e-5, "2SIV(s^)": 6.7e-6},
    0.025: {"LS": 2.3e-2, "OVIV": 6.4e-4, "2SIV(paper)": 2.8e-4, "2SIV(s^)": 1.3e-4},
}

#: The paper's Table 3 (noise level ambiguous; not consistent with Table 2: docs/paper-notes.md).
PAPER_TABLE3 = {"LS": (1.21, 4.41e-5), "OVIV": (1.37e-3, 3.44e-6), "2SIV(paper)": (2.49e-4, 7.00e-8)}

#: The paper's Table 1 (b_1 and alpha_00 are not printed; its "b_2 true 0.3168" is a misprint).
PAPER_TABLE1 = {
    "b2": (0.2294, 0.3160),
    "a1": (-1.4469, -1.6276),
    "a2": (0.5441, 0.6615),
    "alpha2,0": (-1.5129, -1.9940), "alpha2,1": (2.4444, 3.2374), "alpha2,2": (-0.9867, -1.3098),
    "alpha3,0": (1.1838, 1.9981), "alpha3,1": (-2.0777, -3.2467), "alpha3,2": (0.8843, 1.3165),
    "alpha4,0": (-0.5500, -1.0010), "alpha4,1": (0.9709, 1.6284), "alpha4,2": (-0.4153, -0.6619),
    "alpha5,0": (0.1146, 0.2004), "alpha5,1": (-0.1966, -0.3261), "alpha5,2": (0.0826, 0.1326),
}

#: The paper's Table 2: gamma_0, gamma_2..gamma_5 for LS, OVIV, 2SIV.
PAPER_TABLE2 = {
    "LS": (-0.1151, -1.5129, 1.1838, -0.5500, 0.1146),
    "OVIV": (-0.2139, -1.9893, 1.9951, -1.0007, 0.20004),
    "2SIV": (-0.1994, -1.9986, 1.9998, -1.0009, 0.2003),
}


# ---------------------------------------------------------------- one data set
def estimate_all(u: np.ndarray, y: np.ndarray) -> dict[str, tuple[WienerModel | None, int, str | None, float]]:
    """Every method on one data set: ``name -> (model, projections, error, seconds)``.

    OVIV and both 2SIV variants share one Stage I (IV (34)-(36), 3 iterations from LS,
    stability guard): ``batch.oviv`` runs it, and Stage II is ``batch.stage2`` on its
    linear part, which is exactly what ``batch.two_stage_iv`` does (checked bit for bit
    on the Table 1-2 data set).  A 2SIV run's time includes the Stage I time.
    """
    out: dict[str, tuple[WienerModel | None, int, str | None, float]] = {}
    t0 = time.perf_counter()
    try:
        ls = B.ls(u, y, NA, NB, R)
        out["LS"] = (ls.model, ls.stability_actions, None, time.perf_counter() - t0)
    except Exception as exc:  # a failed run is counted, not fatal
        out["LS"] = (None, 0, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)
    t0 = time.perf_counter()
    try:
        ov = B.oviv(u, y, NA, NB, R)
    except Exception as exc:
        err = f"{type(exc).__name__}: {exc}"
        for name in METHODS[1:]:
            out[name] = (None, 0, err, time.perf_counter() - t0)
        return out
    t_stage1 = time.perf_counter() - t0
    out["OVIV"] = (ov.model, ov.stability_actions, None, t_stage1)
    for name, inst in _INSTRUMENTS.items():
        t0 = time.perf_counter()
        try:
            theta2, _, projected = B.stage2(u, y, ov.model.a, ov.model.b, R, instruments=inst)
            model = WienerModel(a=ov.model.a, b=ov.model.b, gamma=np.concatenate(([theta2[0], 1.0], theta2[1:])))
            out[name] = (model, ov.stability_actions + int(projected), None, t_stage1 + time.perf_counter() - t0)
        except Exception as exc:
            out[name] = (None, ov.stability_actions, f"{type(exc).__name__}: {exc}", t_stage1 + time.perf_counter() - t0)
    return out


def run_one(task: tuple[float, int, int]) -> dict[str, Any]:
    """Generate data set ``seed`` at noise level ``sigma`` and run every method on it."""
    sigma, seed, n = task
    truth = paper_system()
    d = generate(truth, n, sigma, seed=seed)
    out: dict[str, Any] = {"sigma": sigma, "seed": seed, "methods": {}}
    with np.errstate(all="ignore"):
        est = estimate_all(d.u, d.y)
    for name, (model, projections, error, seconds) in est.items():
        idx = mse_index(model, truth) if model is not None else float("nan")
        out["methods"][name] = {
            "index": idx, "projections": int(projections), "error": error, "seconds": seconds,
            "a_stable": bool(model is not None and is_stable(model.a)),
            "gamma": model.gamma.tolist() if model is not None else None,
        }
    return out


def divergence(rec: dict[str, Any]) -> dict[str, bool]:
    idx = rec["index"]
    failed = rec["error"] is not None or not np.isfinite(idx)
    return {
        "projection": rec["projections"] > 0,
        "failed": failed,
        "index>1": (not failed) and idx > 1.0,
    }


# ---------------------------------------------------------------- formatting
def fmt(x: float | None, spec: str = ".2e") -> str:
    if x is None or not np.isfinite(x):
        return "-"
    return format(x, spec)


def table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "| " + " | ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))) + " |"  # noqa: E731
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


def summarise(results: list[dict[str, Any]], sigmas: list[float]) -> dict[float, dict[str, dict[str, Any]]]:
    summary: dict[float, dict[str, dict[str, Any]]] = {}
    for s in sigmas:
        runs = sorted((r for r in results if r["sigma"] == s), key=lambda r: r["seed"])
        summary[s] = {}
        for name in METHODS:
            recs = [r["methods"][name] for r in runs]
            idx = np.array([rec["index"] for rec in recs], dtype=float)
            causes = [divergence(rec) for rec in recs]
            div = np.array([any(c.values()) for c in causes])
            fin = idx[np.isfinite(idx)]
            ok = idx[~div]
            summary[s][name] = {
                "runs": len(recs),
                "finite": int(fin.size),
                "mean": float(np.mean(fin)) if fin.size else None,
                "median": float(np.median(fin)) if fin.size else None,
                "var": float(np.var(fin, ddof=1)) if fin.size > 1 else None,
                "median_ok": float(np.median(ok)) if ok.size else None,
                "n_ok": int(ok.size),
                "diverged": int(div.sum()),
                "projection": sum(c["projection"] for c in causes),
                "failed": sum(c["failed"] for c in causes),
                "index>1": sum(c["index>1"] for c in causes),
                "a_unstable": sum(1 for rec in recs if rec["error"] is None and not rec["a_stable"]),
                "seconds": float(np.mean([rec["seconds"] for rec in recs])),
                "indices": idx.tolist(),
                "errors": sorted({rec["error"] for rec in recs if rec["error"]}),
            }
    return summary


def print_summary(summary: dict[float, dict[str, dict[str, Any]]]) -> None:
    for s, per in summary.items():
        print(f"\n### MSE index (53), sigma = {s}, {next(iter(per.values()))['runs']} data sets\n")
        header = ["method", "mean", "median", "variance", "median*", "n*", "diverged",
                  "projection", "failed", "index>1", "A unstable", "ref. median", "s/run"]
        rows = []
        for name, st in per.items():
            ref = REFERENCE_MEDIAN.get(s, {}).get(name)
            rows.append([name, fmt(st["mean"]), fmt(st["median"]), fmt(st["var"]), fmt(st["median_ok"]),
                         str(st["n_ok"]), str(st["diverged"]), str(st["projection"]), str(st["failed"]),
                         str(st["index>1"]), str(st["a_unstable"]), fmt(ref), f"{st['seconds']:.2f}"])
        print(table(header, rows))
        for name, st in per.items():
            for err in st["errors"]:
                print(f"  {name} raised: {err}")


# ---------------------------------------------------------------- single run tables
def single_run_tables(sigma: float, seed: int, n: int) -> dict[str, Any]:
    truth = paper_system()
    d = generate(truth, n, sigma, seed=seed)
    res = {
        "LS": B.ls(d.u, d.y, NA, NB, R),
        "IV": B.iv(d.u, d.y, NA, NB, R),
        "OVIV": B.oviv(d.u, d.y, NA, NB, R),
        "2SIV(paper)": B.two_stage_iv(d.u, d.y, NA, NB, R, instruments="paper"),
        "2SIV(s^)": B.two_stage_iv(d.u, d.y, NA, NB, R, instruments="simulated"),
    }
    shared = estimate_all(d.u, d.y)
    same = all(shared[k][0] == res[k].model and shared[k][1] == res[k].stability_actions
               for k in ("LS", "OVIV", "2SIV(paper)", "2SIV(s^)"))
    if not same:
        raise SystemExit("shared Stage I does not reproduce batch.two_stage_iv: the benchmark is invalid")
    d05 = generate(truth, n, 0.05, seed=seed)
    ls05 = B.ls(d05.u, d05.y, NA, NB, R)
    theta0 = theta_from_model(truth.a, truth.b, truth.gamma)
    names = ["a1", "a2", "b1", "b2", "alpha0,0"] + [f"alpha{j},{m}" for j in range(2, R + 1) for m in range(NA + 1)]

    print(f"\n### Table 1: transformed model (18), one data set (seed {seed}, N = {n}, sigma = {sigma})\n")
    print("docs/paper-notes.md notes that the paper's LS column is matched best by sigma about 0.045-0.05;")
    print(f"this table uses sigma = {sigma} for LS and IV (3 iterations) and adds LS at sigma = 0.05 (same seed).\n")
    rows = []
    for k, nm in enumerate(names):
        p = PAPER_TABLE1.get(nm, (None, None))
        rows.append([nm, f"{theta0[k]:.4f}", f"{res['LS'].theta[k]:.4f}", f"{res['IV'].theta[k]:.4f}",
                     f"{ls05.theta[k]:.4f}", fmt(p[0], ".4f"), fmt(p[1], ".4f")])
    print(table(["parameter", "true", f"LS {sigma}", f"IV {sigma}", "LS 0.05", "paper LS", "paper IV"], rows))
    print("\nThe paper's row 'b2' (true value printed as 0.3168, estimates positive) is shown against b2;")
    print("(49) gives b2 = -0.3160 (docs/paper-notes.md).  The paper prints no b1 and no alpha0,0.")
    print(f"IV auxiliary projections: {res['IV'].stability_actions}; MSE index (53) of LS at sigma 0.05: "
          f"{mse_index(ls05.model, truth):.3g}")

    print(f"\n### Table 2: inverse nonlinearity, same data set (sigma = {sigma})\n")
    gnames = ["gamma0", "gamma2", "gamma3", "gamma4", "gamma5"]
    keep = [0, 2, 3, 4, 5]
    rows = []
    for i, (gn, j) in enumerate(zip(gnames, keep)):
        rows.append([gn, f"{truth.gamma[j]:.4f}"] + [f"{res[m].model.gamma[j]:.4f}" for m in ("LS", "OVIV", "2SIV(paper)", "2SIV(s^)")]
                    + [f"{PAPER_TABLE2[m][i]:.4f}" for m in ("LS", "OVIV", "2SIV")])
    rows.append(["MSE (53)", "0"] + [f"{mse_index(res[m].model, truth):.2e}" for m in ("LS", "OVIV", "2SIV(paper)", "2SIV(s^)")]
                + [f"{mse_index(WienerModel(a=truth.a, b=truth.b, gamma=[PAPER_TABLE2[m][0], 1.0, *PAPER_TABLE2[m][1:]]), truth):.2e}"
                   for m in ("LS", "OVIV", "2SIV")])
    print(table(["parameter", "true", "LS", "OVIV", "2SIV(paper)", "2SIV(s^)", "paper LS", "paper OVIV", "paper 2SIV"], rows))
    print("\n(estimates from batch.ls/oviv/two_stage_iv; the shared-Stage-I path used for the 50-run "
          "tables reproduces them bit for bit)")
    return {"data": d, "results": res, "ls05": ls05}


# ---------------------------------------------------------------- figures
def figures(out: str, single: dict[str, Any], summary: dict[float, dict[str, dict[str, Any]]], sigma: float) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = paper_system()
    d = single["data"]
    res = single["results"]
    y = np.linspace(float(d.y.min()), float(d.y.max()), 400)
    paths = []

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    ax.plot(y, truth.g(y), "k-", lw=2.5, label="$f_0^{-1}(y)$")
    ax.plot(y, res["LS"].model.g(y), "--", label="LS")
    ax.plot(y, res["2SIV(paper)"].model.g(y), ":", lw=2, label="2SIV (paper instruments)")
    ax.plot(y, res["2SIV(s^)"].model.g(y), "-.", label="2SIV ($\\hat s$ instruments)")
    ax.set_xlabel("$y$")
    ax.set_ylabel("$f^{-1}(y)$")
    ax.set_title(f"Fig. 2: inverse nonlinearity and estimates ($\\sigma$ = {sigma})")
    ax.legend()
    ax.grid(alpha=0.3)
    paths.append(os.path.join(out, "fig2_inverse_nonlinearity.png"))
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 6.0), sharex=True)
    ax1.plot(y, res["LS"].model.g(y) - truth.g(y), label="LS")
    ax1.set_ylabel("error")
    ax1.legend()
    ax1.grid(alpha=0.3)
    for name, style in (("OVIV", "-"), ("2SIV(paper)", ":"), ("2SIV(s^)", "-.")):
        ax2.plot(y, res[name].model.g(y) - truth.g(y), style, label=name)
    ax2.set_xlabel("$y$")
    ax2.set_ylabel("error")
    ax2.legend()
    ax2.grid(alpha=0.3)
    ax1.set_title(f"Fig. 3: estimation error of $f_0^{{-1}}(y)$ ($\\sigma$ = {sigma})")
    paths.append(os.path.join(out, "fig3_estimation_error.png"))
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(len(summary), 1, figsize=(6.4, 2.8 * len(summary)), squeeze=False)
    for ax, (s, per) in zip(axes[:, 0], summary.items()):
        for name, marker in zip(per, "osd^"):
            idx = np.array(per[name]["indices"], dtype=float)
            trial = np.arange(1, idx.size + 1)
            ax.semilogy(trial, np.where(np.isfinite(idx), idx, np.nan), marker + "-", ms=3, lw=0.8, label=name)
        ax.set_ylabel("MSE (53)")
        ax.set_title(f"$\\sigma$ = {s}")
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=8, ncol=2)
    axes[-1, 0].set_xlabel("trial number")
    fig.suptitle("Fig. 4: MSE vs. the trial number")
    paths.append(os.path.join(out, "fig4_mse_vs_trial.png"))
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


# ---------------------------------------------------------------- decision
def decision(summary: dict[float, dict[str, dict[str, Any]]]) -> str:
    lines = []
    verdicts = []
    for s, per in summary.items():
        p, q = per["2SIV(paper)"], per["2SIV(s^)"]
        if p["n_ok"] < p["runs"] / 2 or q["n_ok"] < q["runs"] / 2:
            lines.append(f"sigma {s}: no verdict (most runs diverged: paper {p['diverged']}, s^ {q['diverged']})")
            continue
        better = q["median_ok"] < p["median_ok"] and q["mean"] < p["mean"]
        verdicts.append(better)
        lines.append(f"sigma {s}: median* s^ {q['median_ok']:.2e} vs paper {p['median_ok']:.2e} "
                     f"(ratio {p['median_ok'] / q['median_ok']:.1f}), mean {q['mean']:.2e} vs {p['mean']:.2e}: "
                     f"{'s^ better' if better else 'paper not worse'}")
    keep = bool(verdicts) and all(verdicts)
    lines.append(f"=> DEFAULT_STAGE2_INSTRUMENTS = {B.DEFAULT_STAGE2_INSTRUMENTS!r}: "
                 + ("'simulated' is supported" if keep else "'simulated' is NOT supported by these runs"))
    return "\n".join(lines)


# ---------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=50, help="data sets per noise level (default 50)")
    ap.add_argument("--samples", type=int, default=100_000, help="samples per data set (default 1e5)")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.01, 0.025, 0.05], help="noise std levels")
    ap.add_argument("--seed", type=int, default=0, help="seed of data set 0 (data set k uses seed + k)")
    ap.add_argument("--table-sigma", type=float, default=0.025, help="noise level of Tables 1-2 and Figs. 2-3")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "out"),
                    help="output directory for PNG figures and JSON results (default benchmarks/out/)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ns = ap.parse_args(argv)
    if ns.runs < 1 or ns.samples < B.min_samples(NA, NB, R) or ns.jobs < 1:
        ap.error("--runs and --jobs must be >= 1 and --samples large enough for the orders")
    os.makedirs(ns.out, exist_ok=True)

    t_start = time.perf_counter()
    print("# Paper tables: two-stage IV for polynomial Wiener systems (Janczak & Korbicz 2019)\n")
    print(f"system (49)-(51), orders na={NA} nb={NB} r={R}; {ns.runs} data sets x N = {ns.samples} "
          f"at sigma in {ns.sigmas}; seeds {ns.seed}..{ns.seed + ns.runs - 1}; {ns.jobs} worker(s)")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"default Stage II instruments in batch.py: {B.DEFAULT_STAGE2_INSTRUMENTS!r}")
    print("diverged = projection (an auxiliary A had to be stabilised before simulation) or failed "
          "(raised / non-finite) or index>1; statistics over finite runs, median* and n* over the "
          "runs that did not diverge; 'A unstable' (not a divergence cause) counts returned models "
          "whose A is unstable")

    single = single_run_tables(ns.table_sigma, ns.seed, ns.samples)

    tasks = [(s, ns.seed + k, ns.samples) for s in ns.sigmas for k in range(ns.runs)]
    t0 = time.perf_counter()
    if ns.jobs == 1:
        results = [run_one(t) for t in tasks]
    else:
        with mp.get_context("fork").Pool(ns.jobs) as pool:
            results = list(pool.imap_unordered(run_one, tasks, chunksize=1))
    t_runs = time.perf_counter() - t0
    summary = summarise(results, ns.sigmas)
    print_summary(summary)

    print("\nThe paper's Table 3 (mean, variance; docs/paper-notes.md: not consistent with its Table 2): "
          + "; ".join(f"{k} {m:.3g}, {v:.3g}" for k, (m, v) in PAPER_TABLE3.items()))

    print("\n### Stage II instruments\n")
    print(decision(summary))

    paths = figures(ns.out, single, summary, ns.table_sigma)
    json_path = os.path.join(ns.out, "paper_tables.json")
    with open(json_path, "w", encoding="utf-8") as fh:
        fh.write(dumps({"args": vars(ns), "summary": {str(s): v for s, v in summary.items()}}, indent=1))
    total = time.perf_counter() - t_start
    print(f"\nfigures: {', '.join(os.path.relpath(p) for p in paths)}; results: {os.path.relpath(json_path)}")
    print(f"wall time: {total:.1f} s total, {t_runs:.1f} s for the {len(tasks)} data sets "
          f"({ns.jobs} worker(s))")
    return 0


if __name__ == "__main__":
    sys.exit(main())
