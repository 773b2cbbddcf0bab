"""The ``online-wiener`` command line.

Every :class:`~online_wiener.errors.OnlineWienerError` (and a bad argument) ends
the program with exit code 2 and a one-line message on stderr, never a
traceback.  Each sub-command is one ``_cmd_*`` function; its arguments are
declared in :func:`build_parser`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
from typing import Any, Callable, Sequence

import numpy as np

from . import __version__
from .batch import DEFAULT_STAGE2_INSTRUMENTS, METHODS, min_samples
from .comparison import DEFAULT_RTOL
from .contract import jsonable, shorten
from .data import read_csv, write_csv
from .demo import run_demo
from .errors import ConfigError, DataError, OnlineWienerError
from .foreign_cli import add_inspect_command, add_options, foreign_recording, load_samples
from .mcap_io import closing_on_signals, read_recording, write_simulation
from .model import WienerModel
from .numeric_platform import describe
from .recursive import OnlineIdentifier
from .replay import default_progress_stream, replay
from .report import make_report
from .republish import republish
from .segments import identify_segments
from .selection import select
from .service import PlantPublisher, config_from_file, serve
from .systems import SYSTEMS, generate
from .validation import validate

__all__ = ["main", "build_parser", "dumps"]


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise _UsageError(f"{self.prog}: {message}")


class _UsageError(Exception):
    pass


def dumps(obj: Any, **kw: Any) -> str:
    """``json.dumps`` that never writes NaN/Infinity: non-finite floats become ``null``."""
    return json.dumps(jsonable(obj), allow_nan=False, **kw)


def _orders(ns: argparse.Namespace) -> tuple[int, int, int]:
    na, nb, r = ns.orders
    for name, v in (("NA", na), ("NB", nb), ("R", r)):
        if v < 1:
            raise DataError(f"--orders: {name} must be >= 1, got {v}")
    return na, nb, r


def _same_file(a: str, b: str) -> bool:
    """Whether paths ``a`` and ``b`` name the same file (links resolved)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


# ----------------------------------------------------------------- simulate
def _cmd_simulate(ns: argparse.Namespace) -> int:
    model = SYSTEMS[ns.system]()
    if ns.samples < 1:
        raise DataError("--samples must be >= 1")
    if not (ns.sigma >= 0 and np.isfinite(ns.sigma)):
        raise DataError("--sigma must be a finite number >= 0")
    d = generate(model, ns.samples, ns.sigma, seed=ns.seed, delay=_delay(ns))
    if str(ns.output).endswith(".mcap"):
        with closing_on_signals():  # SIGTERM/SIGINT close the writer: a complete file with a summary
            write_simulation(ns.output, d, with_estimates=ns.with_estimates, seed=ns.seed, system=ns.system,
                             options={"delay": d.model.delay})
    else:
        if ns.with_estimates:
            raise DataError("--with-estimates needs an .mcap output")
        write_csv(ns.output, d.u, d.y)
    print(f"wrote {ns.samples} samples of system {ns.system!r} (sigma {ns.sigma}, delay {d.model.delay}) "
          f"to {ns.output}")
    return 0


def _delay(ns: argparse.Namespace) -> int:
    if ns.delay < 0:
        raise DataError(f"--delay must be >= 0, got {ns.delay}")
    return int(ns.delay)


def _write_model(path: str | None, model: Any) -> None:
    """``--output``: the model JSON (:meth:`~online_wiener.model.WienerModel.to_dict`, with ``delay``)."""
    if path is not None:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(dumps(model.to_dict()) + "\n")


# ----------------------------------------------------------------- identify
def _cmd_identify(ns: argparse.Namespace) -> int:
    na, nb, r = _orders(ns)
    nk = _delay(ns)
    # u, y and where the lag buffers restart (gaps): CSV, an online-wiener recording, or --u/--y resampled
    u, y, starts, more = load_samples(ns, ns.file, 1 if ns.online else min_samples(na, nb, r), read_csv)
    if ns.online:
        return _identify_online(ns, u, y, (na, nb, r), starts, more)
    if nk != 1 and len(starts) > 0:
        raise DataError(f"--delay {nk}: the resampled data have {len(starts)} gaps; a delay other than 1 "
                        "is estimated on gap-free data only")
    opts: dict[str, Any] = {"delay": nk}
    if ns.method in ("iv", "oviv", "2siv"):
        opts["iterations"] = ns.iterations
    if ns.method == "2siv":
        opts["instruments"] = ns.instruments
    if ns.method == "ml":  # the 2SIV start of the likelihood maximisation
        opts["iv_iterations"] = ns.iterations
        opts["instruments"] = ns.instruments
    res = identify_segments(u, y, starts, na, nb, r, method=ns.method, **opts)  # identify() without gaps
    _write_model(ns.output, res.model)
    if ns.json:
        print(dumps({**res.model.to_dict(), "method": res.method, **res.diagnostics(), **more}))
    else:
        m = res.model
        if res.method != "ml" and res.extra.get("joined_segments"):
            print(f"note: {res.method} runs on the {res.extra['joined_segments']} gap-free segments joined (rows "
                  "across a gap mix lags); --method ml and --online respect the gaps")
        print(f"method {res.method}  orders na={na} nb={nb} r={r}  delay {nk}  samples {u.size}")
        print("a     = " + " ".join(f"{v: .6f}" for v in m.a))
        print("b     = " + " ".join(f"{v: .6f}" for v in m.b))
        print("gamma = " + " ".join(f"{v: .6f}" for v in m.gamma))
        print(f"sigma2 {res.sigma2:.4g}  cond {res.cond:.3g}  stable {res.stable}  "
              f"auxiliary projections {res.stability_actions}  iterations {res.iterations}")
        if res.method == "ml":
            x = res.extra
            print(f"loglik {x['loglik']:.6f}  converged {x['converged']} ({x['stop']})  start {x['start']}")
            print("se a     = " + " ".join(f"{v: .2e}" for v in x["se"]["a"]))
            print("se b     = " + " ".join(f"{v: .2e}" for v in x["se"]["b"]))
            print("se gamma = " + " ".join(f"{v: .2e}" for v in x["se"]["gamma"]))
    return 0


def _identify_online(ns: argparse.Namespace, u: np.ndarray, y: np.ndarray, orders: tuple[int, int, int],
                     starts: Sequence[int] = (), more: dict[str, Any] | None = None) -> int:
    ident = OnlineIdentifier(*orders, **_online_options(ns))
    trace = open(ns.trace, "w", encoding="utf-8") if ns.trace else None
    try:
        est = None
        if trace is not None:
            trace.write(_trace_header(orders))
        restart = set(starts)  # after a gap: the lag buffers restart, the estimate is kept
        for i, (ui, yi) in enumerate(zip(u.tolist(), y.tolist())):
            if i in restart:
                ident.restart_lags()
            est = ident.update(ui, yi)
            if trace is not None:
                trace.write(_trace_row(est))
    finally:
        if trace is not None:
            trace.close()
    assert est is not None
    _write_model(ns.output, est.model)
    if ns.json:
        print(dumps({**est.to_dict(), "online": True, **(more or {})}))
    else:
        m = est.model
        print(f"online  orders na={orders[0]} nb={orders[1]} r={orders[2]}  samples {est.n}  stage {est.stage}")
        print("a     = " + " ".join(f"{v: .6f}" for v in m.a))
        print("b     = " + " ".join(f"{v: .6f}" for v in m.b))
        print("gamma = " + " ".join(f"{v: .6f}" for v in m.gamma))
        print(f"sigma2 {est.sigma2:.4g}  rejected {est.rejected}")
    return 0


def _online_options(ns: argparse.Namespace) -> dict[str, Any]:
    """``--forgetting``, ``--refine`` and ``--delay`` (of identify, replay and serve) as identifier options."""
    opts: dict[str, Any] = {}
    if getattr(ns, "delay", None) is not None:
        opts["delay"] = _delay(ns)
    if ns.forgetting is not None:
        opts["forgetting"] = ns.forgetting
    if ns.refine is not None:
        opts["refine"] = None if ns.refine == "none" else ns.refine
    return opts


def _trace_header(orders: tuple[int, int, int]) -> str:
    na, nb, r = orders
    cols = ["n", "stage"] + [f"a{i}" for i in range(1, na + 1)] + [f"b{i}" for i in range(1, nb + 1)]
    cols += [f"gamma{j}" for j in range(r + 1)] + ["error", "sigma2", "rejected"]
    return ",".join(cols) + "\n"


def _trace_row(est: Any) -> str:
    m = est.model
    vals = [str(est.n), est.stage] + [repr(float(v)) for v in (*m.a, *m.b, *m.gamma)]
    vals += [repr(float(est.error)), repr(float(est.sigma2)), str(est.rejected)]
    return ",".join(vals) + "\n"


# ----------------------------------------------------------------- validate
def _read_model(path: str) -> Any:
    """A model JSON file (``identify --output``, ``identify --json`` or a ``model`` query reply)."""
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except OSError as exc:
        raise DataError(f"{path}: cannot open ({exc.strerror})") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise DataError(f"{path}: expected a JSON object with a, b, gamma")
    try:
        return WienerModel.from_dict(doc)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: not a model: {exc}") from None


def _cmd_validate(ns: argparse.Namespace) -> int:
    model = _read_model(ns.model)
    # a u,y CSV, an online-wiener recording, or any MCAP / timed CSV with --u/--y (resampled)
    u, y, starts, more = load_samples(ns, ns.data, 1, read_csv)
    if len(starts) > 0:  # a free-run simulation cannot cross a gap: the longest gap-free segment
        edges = [0, *starts, u.size]
        lo, hi = max(zip(edges[:-1], edges[1:]), key=lambda e: e[1] - e[0])
        if not ns.json:
            print(f"note: the data have {len(starts)} gaps; validating on the longest gap-free segment, "
                  f"samples {lo}..{hi - 1}")
        u, y = u[lo:hi], y[lo:hi]
        more = {**more, "segment": [int(lo), int(hi)]}
    v = validate(model, u, y)
    plot = v.plot(ns.plot) if ns.plot is not None else None
    if ns.json:
        print(dumps({**v.to_dict(), "plot": plot, **more}))
        return 0

    def pct(x: float | None) -> str:
        return "   n/a" if x is None else f"{x:6.2f}"

    m = model
    print(f"model na={m.na} nb={m.nb} r={m.r} delay {m.delay}  data {v.n} samples ({ns.data})")
    print(f"fit        {pct(v.fit)} %  (free-run simulation)")
    print(f"fit_1step  {pct(v.fit_1step)} %  (one-step prediction)")
    if v.simulation_error:
        print(f"simulation not possible: {v.simulation_error}")
    d = v.to_dict()
    w, c = d["whiteness"], d["crosscorr"]
    print(f"residual autocorrelation, lags 1..{w['lags']}, 99 % band +-{v.band:.4f}: outside at {w['outside'] or 'none'}; "
          f"Q = {w['q']:.1f} (99 % limit {w['q_limit']:.1f}): {'white' if v.white else 'NOT white'}")
    print(f"cross-correlation with u, lags {c['lags'][0]}..{c['lags'][-1]}: outside at {c['outside'] or 'none'}; "
          f"Q = {c['q']:.1f} (99 % limit {c['q_limit']:.1f}): {'independent' if v.independent else 'NOT independent'}")
    if plot:
        print(plot)
    return 0


# ------------------------------------------------------------------- select
def _cmd_select(ns: argparse.Namespace) -> int:
    u, y = read_csv(ns.data)
    s = select(u, y, na=ns.na, nb=ns.nb, r=ns.r, delay=ns.delay, criterion=ns.criterion, workers=ns.workers)
    if ns.json:
        print(dumps(s.to_dict()))
        return 0
    b = s.best
    print(f"{len(s.candidates)} candidates fitted by ML on the first {s.n_estimation} samples "
          f"(log-likelihood on samples {s.window[0]}..{s.window[1] - 1}), validated on the last {s.n_validation}; "
          f"{s.workers} worker(s), {s.seconds:.1f} s")
    print(s.table())
    print(f"best by {s.criterion.upper()}: na={b.na} nb={b.nb} r={b.r} delay={b.delay}")
    return 0


# ------------------------------------------------------------ replay/report
def _option_pairs(pairs: Sequence[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in pairs or ():
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise DataError(f"--option expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(text)
        except ValueError:
            out[key] = text
    return out


def _cmd_replay(ns: argparse.Namespace) -> int:
    if ns.rate is not None or ns.connect is not None:
        if ns.u is not None or ns.y is not None:
            raise ConfigError("--rate/--connect re-publish online-wiener recordings, not with --u/--y")
        if ns.rate is None or ns.connect is None:
            raise ConfigError("--rate and --connect go together (re-publish the recording live)")
        if not (ns.rate > 0 and np.isfinite(ns.rate)):
            raise ConfigError("--rate must be a finite number > 0")
        return int(republish(ns.recording, rate=ns.rate, connect=ns.connect, plant=ns.plant, prefix=ns.prefix) or 0)
    for name in ("start", "end"):
        v = getattr(ns, name)
        if v is not None and not math.isfinite(v):
            raise DataError(f"--{name} must be a finite number of seconds, got {v}")
    orders = _orders(ns) if ns.orders is not None else None
    options = {**_option_pairs(ns.option), **_online_options(ns)}
    if ns.every is not None and ns.every < 1:
        raise DataError("--every must be >= 1")
    if ns.output is not None and _same_file(ns.output, ns.recording):
        raise DataError("--output must differ from the recording (it names the same file)")
    rec, more = foreign_recording(ns)  # --u/--y: the file resampled into one plant (None: ours)
    if rec is None:
        rec = read_recording(ns.recording, plant=ns.plant, start=ns.start, end=ns.end)
    if rec.truncated:
        print(f"online-wiener: warning: {ns.recording} is incomplete, read up to {rec.stopped_at}", file=sys.stderr)
    pdata = rec.plant(ns.plant)
    for line in pdata.problems():
        print(f"online-wiener: warning: {line} (see the read policy in online_wiener.mcap_io)", file=sys.stderr)
    if ns.compare and not pdata.estimates:
        raise DataError(f"--compare: {ns.recording} holds no estimates of plant {pdata.plant!r}")
    if (ns.exact or ns.tolerance is not None) and not ns.compare:
        raise DataError("--exact and --tolerance go with --compare")
    if ns.exact and ns.tolerance is not None:
        raise DataError("--exact and --tolerance exclude each other")
    if ns.tolerance is not None and not (0 < ns.tolerance < 1):
        raise DataError("--tolerance must be a number between 0 and 1 (relative to each field's scale)")
    info = sys.stderr if ns.json else sys.stdout
    print(f"recorded on: {describe(rec.meta_json('platform'))}", file=info)
    with closing_on_signals():
        res = replay(rec, plant=pdata.plant, orders=orders, options=options, every=ns.every, output=ns.output,
                     compare=ns.compare, exact=ns.exact, rtol=ns.tolerance, progress=default_progress_stream())
    if res.rule is not None and not res.rule.exact:
        print(f"online-wiener: comparing within {res.rule.rtol:g} of each field's scale, not byte for byte: "
              f"{res.rule.reason}", file=sys.stderr)
    if ns.json:
        final = {k: v for k, v in res.final_message.items() if k not in ("seq", "t")}  # with the delay search's
        print(dumps({**final, "online": True, **more}))
    else:
        na, nb, r = res.orders
        m = res.final.model
        print(f"replayed {res.samples} samples of plant {res.plant!r} (orders na={na} nb={nb} r={r}) "
              f"in {res.seconds:.2f} s ({res.rate:,.0f} samples/s); {res.emitted} estimates")
        print(f"final   n {res.final.n}  stage {res.final.stage}")
        print("a     = " + " ".join(f"{v: .6f}" for v in m.a))
        print("b     = " + " ".join(f"{v: .6f}" for v in m.b))
        print("gamma = " + " ".join(f"{v: .6f}" for v in m.gamma))
        if res.output:
            print(f"wrote {res.emitted} estimates to {res.output}")
    if ns.compare:
        if res.mismatch is not None:
            print(f"online-wiener: replay differs from the recording: {res.mismatch}", file=sys.stderr)
            return 1
        how = "all equal" if res.rule is None or res.rule.exact else f"all within the tolerance {res.rule.rtol:g}"
        print(f"compared {res.compared} recorded estimates: {how}", file=info)
    return 0


def _cmd_report(ns: argparse.Namespace) -> int:
    orders = _orders(ns) if ns.orders is not None else None
    for path in make_report(ns.recording, ns.output, plant=ns.plant, orders=orders):
        print(path)
    return 0


def _add_recording_commands(sub: Any) -> None:
    """The ``replay`` and ``report`` sub-commands."""
    rp = sub.add_parser("replay", help="run the online identifier over an MCAP recording",
                        description="Replay the u/y samples of an MCAP recording through the online identifier "
                                    "(as fast as possible), with the recorded orders and options unless overridden.")
    rp.add_argument("recording", help="MCAP file")
    rp.add_argument("--plant", default=None, help="plant to replay (needed when the recording holds several)")
    rp.add_argument("--orders", nargs=3, type=int, metavar=("NA", "NB", "R"), default=None,
                    help="override the recorded orders (required for a recording made by another tool)")
    rp.add_argument("--option", action="append", metavar="KEY=VALUE",
                    help="override an identifier option (VALUE is JSON, e.g. --option iv_start=300); repeatable")
    rp.add_argument("--forgetting", type=float, default=None, help="override the forgetting factor lambda")
    rp.add_argument("--refine", choices=["none", "ml"], default=None,
                    help="override the recording's refinement: ml (exact likelihood) or none (the paper's 2SIV)")
    rp.add_argument("--delay", type=int, default=None, metavar="NK",
                    help="override the recorded input delay nk (recordings without one: 1)")
    rp.add_argument("--output", default=None, help="write the estimates and the samples to this MCAP file")
    rp.add_argument("--every", type=int, default=None,
                    help="emit an estimate every K samples (default: as recorded, else 10)")
    rp.add_argument("--json", action="store_true", help="print the final estimate as JSON")
    rp.add_argument("--compare", action="store_true",
                    help="compare every replayed estimate with the recorded one; exit 1 at the first difference "
                         "(byte for byte on the recording's numeric platform, else within a tolerance)")
    rp.add_argument("--exact", action="store_true", help="with --compare: byte for byte on any platform")
    rp.add_argument("--tolerance", type=float, default=None, metavar="RTOL",
                    help="with --compare: within RTOL of each field's scale on any platform "
                         f"(default on another platform: {DEFAULT_RTOL:g})")
    rp.add_argument("--start", type=float, default=None, help="start time, seconds from the first sample")
    rp.add_argument("--end", type=float, default=None, help="end time (exclusive), seconds from the first sample")
    rp.add_argument("--rate", type=float, default=None,
                    help="re-publish the u/y samples live at R times real time (with --connect)")
    rp.add_argument("--connect", default=None, metavar="EP",
                    help="Zenoh endpoint to re-publish to, e.g. tcp/127.0.0.1:7447 (with --rate)")
    rp.add_argument("--prefix", default=None, help="key prefix for --rate re-publishing (default: as recorded)")
    add_options(rp)
    rp.set_defaults(func=_cmd_replay)

    rr = sub.add_parser("report", help="PNG plots of a recording's estimates and residuals",
                        description="Plot the parameter trajectories with +-2 standard-error bands, the estimated "
                                    "inverse nonlinearity against the data and the residuals of the final model.")
    rr.add_argument("recording", help="MCAP file")
    rr.add_argument("--output", required=True, help="output directory for the PNG files")
    rr.add_argument("--plant", default=None, help="plant to report on")
    rr.add_argument("--orders", nargs=3, type=int, metavar=("NA", "NB", "R"), default=None,
                    help="orders, for a recording with neither estimates nor recorded orders")
    rr.set_defaults(func=_cmd_report)


# ------------------------------------------------------ serve, plant, demo
def _serve_delay(words: Sequence[str] | None) -> tuple[int | None, list[int] | None]:
    """``serve --delay NK`` or ``--delay auto LO HI``: ``(nk, None)`` or ``(None, [lo, hi])``."""
    if words is None:
        return None, None

    def integer(w: str, what: str) -> int:
        try:
            v = int(w)
        except ValueError:
            raise DataError(f"--delay: {what} must be an integer >= 0, got {shorten(w, 30)!r}") from None
        if v < 0:
            raise DataError(f"--delay: {what} must be an integer >= 0, got {v}")
        return v

    if words[0] == "auto":
        if len(words) != 3:
            raise DataError("--delay auto takes two integers LO HI (the delays searched)")
        lo, hi = integer(words[1], "LO"), integer(words[2], "HI")
        if lo > hi:
            raise DataError(f"--delay auto {lo} {hi}: LO must not exceed HI")
        return None, [lo, hi]
    if len(words) != 1:
        raise DataError("--delay takes NK, or auto LO HI")
    return integer(words[0], "NK"), None


def _cmd_serve(ns: argparse.Namespace) -> int:
    ns.delay, search = _serve_delay(ns.delay)
    opts = {**_option_pairs(ns.option), **_online_options(ns)}
    cfg = config_from_file(
        ns.config, ns.service_config, zenoh_cfg=ns.cfg, prefix=ns.prefix, plants=ns.plant, orders=_orders(ns) if ns.orders is not None else None,
        every=ns.every, record=ns.record, rotate_mb=ns.rotate_mb, rotate_s=ns.rotate_s, queue=ns.queue,
        window=ns.window, max_wait=ns.max_wait, mode=ns.mode, connect=ns.connect, listen=ns.listen,
        queue_mb=ns.queue_mb, plant_idle=ns.plant_idle, max_plants=ns.max_plants, rotate_min_s=ns.rotate_min_s,
        options=opts or None, u=ns.u, y=ns.y, period=ns.period, ros_domain=ns.ros_domain, msg_files=ns.msg_file,
        hold=ns.hold, ros2_out=ns.ros2_out or None, foxglove=ns.foxglove, delay_search=search)
    return serve(cfg, standby=ns.standby)


def _cmd_plant(ns: argparse.Namespace) -> int:
    pl = PlantPublisher(system=ns.system, rate=ns.rate, batch=ns.batch, samples=ns.samples, duration=ns.duration,
                        sigma=ns.sigma, seed=ns.seed, name=ns.name, prefix=ns.prefix, mode=ns.mode,
                        connect=ns.connect, listen=ns.listen, wait=ns.wait, start_seq=ns.start_seq)
    print(f"plant {ns.name!r}: simulating {pl.samples} samples of system {ns.system!r}...", file=sys.stderr)
    stop = threading.Event()
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        stats = pl.run(stop)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
    print(stats.line())
    return 0


def _cmd_demo(ns: argparse.Namespace) -> int:
    res = run_demo(duration=ns.duration, output=ns.output, rate=ns.rate, sigma=ns.sigma, seed=ns.seed,
                   every=ns.every)
    if res.final is not None:
        m = res.final
        print(f"final estimate after {m['n']} samples (stage {m['stage']}), MSE index {res.mse:.3e}:")
        print("a     = " + " ".join(f"{v: .6f}" for v in m["a"]))
        print("b     = " + " ".join(f"{v: .6f}" for v in m["b"]))
        print("gamma = " + " ".join(f"{v: .6f}" for v in m["gamma"]))
    for note in res.notes:
        print(f"online-wiener demo: {note}", file=sys.stderr)
    print(f"output in {res.output}:")
    for path in res.recordings + res.report:
        print(f"  {path}")
    if res.recordings:
        print(f"replay it with: online-wiener replay {res.recordings[-1]} --compare")
    return 130 if res.interrupted else 0


def _add_service_commands(sub: Any) -> None:
    """The ``serve``, ``plant`` and ``demo`` sub-commands (Zenoh)."""
    sv = sub.add_parser("serve", help="run the online identifier as a Zenoh service",
                        description="Identify plants live from <prefix>/<plant>/u and /y; publish "
                                    "<prefix>/<plant>/estimate, answer <prefix>/<plant>/model and /status. "
                                    "Default: client of a router on tcp/127.0.0.1:7447, multicast scouting off.")
    sv.add_argument("--config", default=None, metavar="FILE.json5",
                    help="JSON5 file with sections zenoh (passed to Zenoh), service and identifier; or a plain "
                         "Zenoh configuration file with our sections under online_wiener")
    sv.add_argument("--service-config", default=None, metavar="FILE.json5",
                    help="JSON5 file with the sections service and identifier (over those of --config)")
    sv.add_argument("--cfg", action="append", default=None, metavar="KEY:VALUE",
                    help="Zenoh setting applied last, as config.insert_json5(KEY, VALUE), e.g. 'mode:\"peer\"' "
                         "(repeatable)"),
    sv.add_argument("--connect", action="append", default=None, metavar="EP",
                    help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447")
    sv.add_argument("--listen", action="append", default=None, metavar="EP",
                    help="Zenoh endpoint to listen on (repeatable; makes the service a peer)")
    sv.add_argument("--mode", choices=["client", "peer", "router"], default=None, help="Zenoh mode")
    sv.add_argument("--plant", action="append", default=None, metavar="NAME",
                    help="plant name or key pattern such as '*' or 'line1-$*' (repeatable; default '*')")
    sv.add_argument("--orders", nargs=3, type=int, metavar=("NA", "NB", "R"), default=None,
                    help="identifier orders (default 2 2 5)")
    sv.add_argument("--prefix", default=None, help="key prefix (default wiener)")
    sv.add_argument("--every", type=int, default=None, help="publish an estimate every K samples (default 10)")
    sv.add_argument("--record", default=None, metavar="DIR", help="record u, y and estimates to MCAP files in DIR")
    sv.add_argument("--rotate-mb", type=float, default=None, help="new recording file after this many MB (default 256)")
    sv.add_argument("--rotate-s", type=float, default=None, help="new recording file after this many seconds (default 3600)")
    sv.add_argument("--queue", type=int, default=None, help="capacity of each receive channel in messages (default 65536; when full the oldest message is dropped)")
    sv.add_argument("--standby", action="store_true",
                    help="hold no output while the primary's tokens exist; take its plants over when they vanish")
    sv.add_argument("--rotate-min-s", type=float, default=None,
                    help="shortest time between two rotations in seconds (default 5)")
    sv.add_argument("--queue-mb", type=float, default=None,
                    help="memory budget of all receive channels in MiB (default 1024; bounds --queue)")
    sv.add_argument("--window", type=int, default=None, help="reorder window in samples (default 16384)")
    sv.add_argument("--max-plants", type=int, default=None, help="most plants identified at once (default 1024)")
    sv.add_argument("--plant-idle", type=float, default=None, metavar="S",
                    help="release a plant after S seconds without a message (default 3600)")
    sv.add_argument("--max-wait", type=float, default=None,
                    help="seconds a missing sample may hold back later ones before it is a gap (default 0.5)")
    sv.add_argument("--forgetting", type=float, default=None, help="identifier forgetting factor lambda")
    sv.add_argument("--refine", choices=["none", "ml"], default=None,
                    help="ml (default): exact-likelihood refinement of the online estimate; none: the paper's 2SIV")
    sv.add_argument("--delay", nargs="+", default=None, metavar="NK | auto LO HI",
                    help="input delay nk of the plants (default 1; 0: y_i depends on u_i), or 'auto LO HI': "
                         "the online delay search over nk = LO..HI (reported first: LO)")
    sv.add_argument("--option", action="append", metavar="KEY=VALUE",
                    help="identifier option (VALUE is JSON, e.g. --option iv_start=300); repeatable")
    sv.add_argument("--u", default=None, metavar="SPEC",
                    help="input stream paired by time: ros2:/topic.field (ROS 2 over rmw_zenoh) or KEYEXPR.field (JSON)")
    sv.add_argument("--y", default=None, metavar="SPEC", help="output stream paired by time (as --u)")
    sv.add_argument("--period", type=float, default=None, metavar="S", help="grid period of --u/--y in seconds")
    sv.add_argument("--hold", default=None, metavar="auto|S|inf",
                    help="oldest command in force, in seconds (default auto: from the first commands)")
    sv.add_argument("--ros-domain", type=int, default=None, metavar="N",
                    help="ROS 2 domain id (default ROS_DOMAIN_ID, else 0)")
    sv.add_argument("--msg-file", action="append", default=None, metavar="PATH",
                    help="ROS 2 .msg definition <package>/msg/<Type>.msg of a custom type (repeatable)")
    sv.add_argument("--ros2-out", action="store_true",
                    help="publish every estimate also as a ROS 2 WienerEstimate on /<plant>/wiener_estimate")
    sv.add_argument("--foxglove", default=None, metavar="HOST:PORT",
                    help="Foxglove WebSocket server with the plants' u, y, estimate and model (127.0.0.1 for a port alone)")
    sv.set_defaults(func=_cmd_serve)

    pp = sub.add_parser("plant", help="publish a simulated plant's u/y samples on Zenoh",
                        description="Publish the samples of a simulated reference system on <prefix>/<name>/u and "
                                    "/y at a steady rate; stops after --samples or --duration.")
    pp.add_argument("--system", choices=sorted(SYSTEMS), default="paper", help="reference system (default paper)")
    pp.add_argument("--rate", type=float, required=True, metavar="HZ", help="samples per second")
    pp.add_argument("--batch", type=int, default=1, help="samples per message (default 1)")
    pp.add_argument("--samples", type=int, default=None, help="number of samples")
    pp.add_argument("--duration", type=float, default=None, help="seconds of samples (default 10 unless --samples)")
    pp.add_argument("--sigma", type=float, default=0.025, help="noise std (default 0.025)")
    pp.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    pp.add_argument("--name", default="paper", help="plant name, the key chunk after the prefix (default paper)")
    pp.add_argument("--prefix", default="wiener", help="key prefix (default wiener)")
    pp.add_argument("--connect", action="append", default=None, metavar="EP",
                    help="Zenoh endpoint to connect to (default tcp/127.0.0.1:7447)")
    pp.add_argument("--listen", action="append", default=None, metavar="EP", help="Zenoh endpoint to listen on")
    pp.add_argument("--mode", choices=["client", "peer"], default=None, help="Zenoh mode")
    pp.add_argument("--wait", type=float, default=5.0,
                    help="seconds to wait for a subscriber before publishing (default 5)")
    pp.add_argument("--start-seq", type=int, default=0, help="seq of the first sample (default 0)")
    pp.set_defaults(func=_cmd_plant)

    dm = sub.add_parser("demo", help="router + simulated plant + identifier, live in the terminal",
                        description="Start an embedded Zenoh router on loopback, the simulated paper plant and the "
                                    "identifier service; show the live convergence; leave an MCAP recording and "
                                    "the report PNGs in --output.")
    dm.add_argument("--duration", type=float, default=20.0, help="seconds to run (default 20)")
    dm.add_argument("--output", default="demo-output", help="output directory (default ./demo-output)")
    dm.add_argument("--rate", type=float, default=1000.0, help="plant samples per second (default 1000)")
    dm.add_argument("--sigma", type=float, default=0.025, help="noise std (default 0.025)")
    dm.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    dm.add_argument("--every", type=int, default=10, help="estimate every K samples (default 10)")
    dm.set_defaults(func=_cmd_demo)


# ------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``online-wiener`` (one sub-parser per command)."""
    p = _Parser(prog="online-wiener", description="Online identification of polynomial Wiener systems.")
    p.add_argument("--version", action="version", version=f"online-wiener {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    s = sub.add_parser("simulate", help="simulate a reference system to CSV or MCAP",
                       description="Simulate a reference system with uniform input on [-1, 1].")
    s.add_argument("--system", choices=sorted(SYSTEMS), default="paper", help="reference system (default: paper)")
    s.add_argument("--samples", type=int, default=20000, help="number of samples N (default 20000)")
    s.add_argument("--sigma", type=float, default=0.025, help="std of the white noise before the nonlinearity (default 0.025)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--output", required=True, help="output file: .csv (header u,y) or .mcap")
    s.add_argument("--delay", type=int, default=1, metavar="NK",
                   help="input delay nk: B = b1 q^-nk + ... + b_nb q^-(nk+nb-1) (default 1, the paper's)")
    s.add_argument("--with-estimates", action="store_true", help="MCAP only: also record the online estimates")
    s.set_defaults(func=_cmd_simulate)

    i = sub.add_parser("identify", help="identify a model from a CSV or MCAP file",
                       description="Identify a polynomial Wiener model from a CSV file with columns u,y, an "
                                   "online-wiener recording, or any MCAP/CSV file with --u/--y (resampled).")
    i.add_argument("file", help="CSV file with a header containing u and y, or an MCAP file")
    i.add_argument("--orders", nargs=3, type=int, metavar=("NA", "NB", "R"), required=True,
                   help="orders of A, B and of the inverse polynomial g")
    i.add_argument("--method", choices=sorted(METHODS), default="2siv", help="batch method (default 2siv)")
    i.add_argument("--delay", type=int, default=1, metavar="NK",
                   help="input delay nk: B = b1 q^-nk + ... + b_nb q^-(nk+nb-1); 0 = direct feed-through (default 1)")
    i.add_argument("--output", default=None, metavar="MODEL.json",
                   help="write the model JSON (na, nb, r, delay, a, b, gamma) to this file")
    i.add_argument("--iterations", type=int, default=3, help="IV iterations (default 3)")
    i.add_argument("--instruments", choices=["simulated", "paper"], default=DEFAULT_STAGE2_INSTRUMENTS,
                   help=f"Stage II instruments for 2siv (default {DEFAULT_STAGE2_INSTRUMENTS})")
    i.add_argument("--online", action="store_true", help="run the recursive identifier sample by sample")
    i.add_argument("--forgetting", type=float, default=None, help="online: forgetting factor lambda (default 1)")
    i.add_argument("--refine", choices=["none", "ml"], default=None,
                   help="online: ml (default): exact-likelihood refinement after Stage II has settled; "
                        "none: the paper's two-stage IV")
    i.add_argument("--trace", default=None, help="online: write per-sample estimates to this CSV")
    i.add_argument("--json", action="store_true", help="print the model JSON with diagnostics")
    add_options(i)
    i.set_defaults(func=_cmd_identify)

    v = sub.add_parser("validate", help="fit and residual tests of a model JSON on u,y data",
                       description="Free-run simulation fit, one-step prediction fit (percent, "
                                   "100 (1 - |y - yhat| / |y - mean y|)), residual whiteness (lags 1..25, 99 %% band) "
                                   "and cross-correlation of the residuals with u.")
    v.add_argument("model", help="model JSON (identify --output), with na, nb, r, delay, a, b, gamma")
    v.add_argument("data", help="CSV file with a header containing u and y, an online-wiener recording, or any "
                                "MCAP file or timed CSV with --u/--y")
    v.add_argument("--json", action="store_true", help="print the numbers as JSON")
    v.add_argument("--plot", default=None, metavar="DIR", help="write DIR/validation.png")
    add_options(v)
    v.set_defaults(func=_cmd_validate)

    se = sub.add_parser("select", help="choose orders and delay by batch ML over a grid",
                        description="Fit every (na, nb, r, delay) of the grid by exact-likelihood ML on the first "
                                    "2/3 of the data, rank by BIC (or AIC, or the validation fit), report the "
                                    "simulation and one-step fits on the last 1/3.")
    for name, low in (("na", 1), ("nb", 1), ("r", 1), ("delay", 0)):
        se.add_argument(f"--{name}", nargs=2, type=int, required=True, metavar=("LO", "HI"),
                        help=f"inclusive range of {name} (LO >= {low})")
    se.add_argument("data", help="CSV file with a header containing u and y")
    se.add_argument("--criterion", choices=["bic", "aic", "fit"], default="bic", help="ranking (default bic)")
    se.add_argument("--workers", type=int, default=None, help="processes (default: the available cores)")
    se.add_argument("--json", action="store_true", help='print {"best": {...}, "candidates": [...]} as JSON')
    se.set_defaults(func=_cmd_select)
    _add_recording_commands(sub)
    add_inspect_command(sub)
    _add_service_commands(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``online-wiener`` console script."""
    parser = build_parser()
    try:
        ns = parser.parse_args(argv)
        func: Callable[[argparse.Namespace], int] = ns.func
        return int(func(ns) or 0)
    except _UsageError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except OnlineWienerError as exc:
        print(f"online-wiener: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("online-wiener: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as exc:
        print(f"online-wiener: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
