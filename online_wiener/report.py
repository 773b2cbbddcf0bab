"""PNG report of a recording: parameter trajectories, inverse nonlinearity, residuals.

:func:`make_report` writes three figures (matplotlib, Agg backend, no display
needed):

``parameters.png``
    the estimates of ``a_1..a_na``, ``b_1..b_nb``, ``gamma_0`` and
    ``gamma_2..gamma_r`` against the sample index ``seq`` with bands of +-2
    standard errors, and the true values (dashed) when the recording names
    them (metadata ``truth``, written by ``simulate``; or ``system: paper``).
``nonlinearity.png``
    the estimated inverse nonlinearity ``g`` (12) over the output range,
    against the data: the points ``(y_i, v^_i)`` with ``v^ = B^/A^ u`` the
    noise-free linear output of the final estimate, so that ``v_i = g(y_i) -
    eps_i/A`` scatters around ``g``; the true ``g`` when known.
``residuals.png``
    the equation error ``e_i = A^(q) g^(y_i) - B^(q) u_i`` of the final model
    over time and its histogram (white with variance ``sigma^2`` at the truth).

The estimates are the recorded ones; a recording without estimates is first
replayed (:func:`~online_wiener.replay.replay`).
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np

from matplotlib.figure import Figure

from .batch import equation_error
from .contract import check_orders, parse_json
from .errors import DataError, ModelError
from .mcap_reader import PlantData, Recording, read_recording
from .model import WienerModel, stabilize
from .replay import replay
from .systems import paper_system

__all__ = ["make_report", "truth_segments"]

_MAX_POINTS = 6000


def truth_segments(rec: Recording) -> list[tuple[int, WienerModel]]:
    """The true system(s) named by a recording: ``[(first_seq, model), ...]`` (empty if unknown).

    From the ``truth`` metadata (a JSON list of ``{"seq", "model"}``), else the
    paper system (49)-(51) when the metadata says ``system: paper``.
    """
    md = rec.metadata or {}
    if "truth" in md:
        try:
            raw = parse_json(md["truth"])
            return [(int(d["seq"]), WienerModel.from_dict(d["model"])) for d in raw]
        except (ValueError, TypeError, KeyError, AttributeError, OverflowError, ModelError):
            return []
    if md.get("system") == "paper":
        return [(0, paper_system())]
    return []


def _series(estimates: list[dict[str, Any]], key: str, idx: int) -> tuple[np.ndarray, np.ndarray]:
    def num(m: dict[str, Any], k: str) -> float:
        v = m.get(k)
        try:
            x = v[idx] if isinstance(v, list) else None
            return float(x) if x is not None else np.nan
        except (IndexError, TypeError, ValueError):
            return np.nan

    val = np.array([num(m, key) for m in estimates])
    se = np.array([num(m, "se_" + key) for m in estimates])
    return val, se


def _limits(values: np.ndarray, truths: Sequence[float]) -> tuple[float, float] | None:
    """Robust y-limits: ignore the first 10 % (warming transients) and outliers."""
    v = values[int(0.1 * values.size):]
    v = v[np.isfinite(v)]
    pts = list(truths)
    if v.size:
        lo, hi = np.percentile(v, [1, 99])
        pts += [float(lo), float(hi)]
    if not pts:
        return None
    lo, hi = min(pts), max(pts)
    pad = 0.25 * (hi - lo) if hi > lo else max(0.1, 0.1 * abs(hi))
    return lo - pad, hi + pad


def _truth_step(truth: list[tuple[int, WienerModel]], key: str, idx: int,
                x_end: float) -> tuple[list[float], list[float]]:
    xs: list[float] = []
    ys: list[float] = []
    for k, (s, m) in enumerate(truth):
        stop = truth[k + 1][0] if k + 1 < len(truth) else x_end
        val = float(getattr(m, key)[idx])
        xs += [s, stop]
        ys += [val, val]
    return xs, ys


def _plot_parameters(path: str, estimates: list[dict[str, Any]], orders: tuple[int, int, int],
                     truth: list[tuple[int, WienerModel]], title: str) -> None:
    na, nb, r = orders
    params = [("a", i, f"$a_{{{i + 1}}}$") for i in range(na)] + [("b", i, f"$b_{{{i + 1}}}$") for i in range(nb)]
    params += [("gamma", j, f"$\\gamma_{{{j}}}$") for j in range(r + 1) if j != 1]
    seq = np.array([m.get("seq", k) for k, m in enumerate(estimates)], dtype=float)
    ncol = 3
    nrow = -(-len(params) // ncol)
    fig = Figure(figsize=(4.2 * ncol, 2.6 * nrow))
    axes = fig.subplots(nrow, ncol, sharex=True, squeeze=False)
    x_end = float(seq[-1]) if seq.size else 1.0
    for ax, (key, idx, label) in zip(axes.flat, params):
        val, se = _series(estimates, key, idx)
        ax.plot(seq, val, lw=1.0, color="C0", label="estimate")
        band = np.isfinite(se)
        ax.fill_between(seq, val - 2 * se, val + 2 * se, where=band, color="C0", alpha=0.25, lw=0,
                        label="$\\pm 2$ s.e.")
        tvals: list[float] = []
        if truth:
            xs, ys = _truth_step(truth, key, idx, x_end)
            ax.plot(xs, ys, "--", color="C3", lw=1.2, label="true")
            tvals = ys
        lim = _limits(val, tvals)
        if lim is not None:
            ax.set_ylim(*lim)
        ax.set_title(label)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(params):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("sample seq")
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _final_model(estimates: list[dict[str, Any]]) -> WienerModel:
    """The model of the last estimate message, with its input delay (recordings without one: 1)."""
    m = estimates[-1]
    try:
        return WienerModel(a=m["a"], b=m["b"], gamma=m["gamma"], delay=m.get("delay", 1))
    except (KeyError, TypeError, ModelError) as exc:
        raise DataError(f"the final estimate is not a usable model: {exc}") from None


def _thin(n: int) -> np.ndarray:
    step = max(1, n // _MAX_POINTS)
    return np.arange(0, n, step)


def _plot_nonlinearity(path: str, pdata: PlantData, model: WienerModel,
                       truth: list[tuple[int, WienerModel]], title: str) -> None:
    a_stable, projected = stabilize(model.a)
    lin = WienerModel(a=a_stable, b=model.b, gamma=model.gamma, delay=model.delay)
    v_hat = lin.linear_output(pdata.u)
    y = pdata.y
    k = _thin(y.size)
    lo, hi = float(np.min(y)), float(np.max(y))
    grid = np.linspace(lo, hi, 400)
    fig = Figure(figsize=(6.4, 4.6))
    ax = fig.subplots()
    ax.scatter(y[k], v_hat[k], s=3, alpha=0.3, color="C0",
               label="data: $(y_i, \\hat v_i)$, $\\hat v = \\hat B/\\hat A\\, u$" + (" (A projected)" if projected else ""))
    ax.plot(grid, model.g(grid), color="C1", lw=2, label="estimated $\\hat g(y)$")
    if truth:
        ax.plot(grid, truth[-1][1].g(grid), "--", color="C3", lw=1.5, label="true $g(y)$")
    ax.set_xlabel("output $y$")
    ax.set_ylabel("$v = g(y)$")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title.replace(": ", "\n", 1), fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _plot_residuals(path: str, pdata: PlantData, model: WienerModel, sigma2: float | None, title: str) -> None:
    e = equation_error(model, pdata.u, pdata.y)
    seq = pdata.seq[pdata.seq.size - e.size:]
    k = _thin(e.size)
    fig = Figure(figsize=(11, 3.8))
    ax1, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2.2, 1]})
    ax1.plot(seq[k], e[k], lw=0.5, color="C0")
    ax1.set_xlabel("sample seq")
    ax1.set_ylabel("$e_i = \\hat A\\, \\hat g(y_i) - \\hat B\\, u_i$")
    ax1.grid(alpha=0.3)
    ax1.set_title("equation error of the final model")
    ax2.hist(e, bins=60, density=True, color="C0", alpha=0.7, label="residuals")
    sd = float(np.sqrt(np.mean(e ** 2))) if e.size else 0.0
    if sd > 0:
        x = np.linspace(float(e.min()), float(e.max()), 200)
        ax2.plot(x, np.exp(-0.5 * (x / sd) ** 2) / (sd * np.sqrt(2 * np.pi)), color="C3",
                 label=f"N(0, {sd:.3g}$^2$)")
    ax2.set_xlabel("$e_i$")
    ax2.legend(fontsize=8)
    ax2.set_title("histogram" + (f" ($\\hat\\sigma^2$ = {sigma2:.3g})" if sigma2 is not None else ""))
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def make_report(
    source: str | os.PathLike[str] | Recording,
    output_dir: str | os.PathLike[str],
    *,
    plant: str | None = None,
    orders: Sequence[int] | None = None,
) -> list[str]:
    """Write ``parameters.png``, ``nonlinearity.png`` and ``residuals.png`` to ``output_dir``.

    Returns the paths written.  ``orders`` is needed only for a recording with
    neither estimates nor recorded orders.

    Examples
    --------
    >>> import os, tempfile
    >>> from online_wiener.systems import generate, paper_system
    >>> from online_wiener.mcap_io import write_simulation
    >>> d = tempfile.mkdtemp()
    >>> _ = write_simulation(os.path.join(d, "run.mcap"), generate(paper_system(), 400, 0.025, seed=0),
    ...                      with_estimates=True, seed=0, system="paper")
    >>> [os.path.basename(p) for p in make_report(os.path.join(d, "run.mcap"), os.path.join(d, "rep"))]
    ['parameters.png', 'nonlinearity.png', 'residuals.png']
    """
    rec = source if isinstance(source, Recording) else read_recording(source, plant=plant)
    pdata = rec.plant(plant)
    estimates = pdata.estimates
    if not estimates:
        estimates = replay(rec, plant=pdata.plant, orders=orders, collect=True).messages
    estimates = sorted(estimates, key=lambda m: m["seq"])
    last = estimates[-1]
    try:
        est_orders = check_orders([len(last["a"]), len(last["b"]), len(last["gamma"]) - 1],
                                  "the orders of the recorded estimates")
    except (KeyError, TypeError):
        raise DataError("the recorded estimates have no a/b/gamma arrays") from None
    truth = [(s, m) for s, m in truth_segments(rec) if m.orders == est_orders]
    os.makedirs(output_dir, exist_ok=True)
    name = os.path.basename(rec.path)
    title = f"{name}: plant {pdata.plant}, {pdata.n} samples, orders {est_orders}"
    model = _final_model(estimates)
    out = [os.path.join(os.fspath(output_dir), f) for f in ("parameters.png", "nonlinearity.png", "residuals.png")]
    try:
        _plot_parameters(out[0], estimates, est_orders, truth, title)
        _plot_nonlinearity(out[1], pdata, model, truth, title)
        s2 = last.get("sigma2")
        _plot_residuals(out[2], pdata, model, float(s2) if isinstance(s2, (int, float)) else None, title)
    except (TypeError, KeyError, IndexError, OverflowError) as exc:  # estimates of another shape or type
        raise DataError(f"the recorded estimates cannot be plotted ({exc.__class__.__name__})") from None
    return out
