"""The ``online-wiener`` command line.

Every :class:`~online_wiener.errors.OnlineWienerError` (and a bad argument) ends
the program with exit code 2 and a one-line message on stderr, never a
traceback.  Each sub-command is one ``_cmd_*`` function; its arguments are
declared in :func:`build_parser`.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Callable, Sequence

import numpy as np

from . import __version__
from .batch import DEFAULT_STAGE2_INSTRUMENTS, METHODS, identify, min_samples
from .comparison import DEFAULT_RTOL
from .data import read_csv, write_csv
from .errors import DataError, OnlineWienerError
from .mcap_io import jsonable
from .numeric_platform import describe
from .systems import SYSTEMS, generate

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


# ----------------------------------------------------------------- simulate
def _cmd_simulate(ns: argparse.Namespace) -> int:
    model = SYSTEMS[ns.system]()
    if ns.samples < 1:
        raise DataError("--samples must be >= 1")
    if not (ns.sigma >= 0 and np.isfinite(ns.sigma)):
        raise DataError("--sigma must be a finite number >= 0")
    d = generate(model, ns.samples, ns.sigma, seed=ns.seed)
    if str(ns.output).endswith(".mcap"):
        from .mcap_io import closing_on_signals, write_simulation

        with closing_on_signals():  # SIGTERM/SIGINT close the writer: a complete file with a summary
            write_simulation(ns.output, d, with_estimates=ns.with_estimates, seed=ns.seed, system=ns.system)
    else:
        if ns.with_estimates:
            raise DataError("--with-estimates needs an .mcap output")
        write_csv(ns.output, d.u, d.y)
    print(f"wrote {ns.samples} samples of system {ns.system!r} (sigma {ns.sigma}) to {ns.output}")
    return 0


# ----------------------------------------------------------------- identify
def _cmd_identify(ns: argparse.Namespace) -> int:
    na, nb, r = _orders(ns)
    u, y = read_csv(ns.file, min_samples=1 if ns.online else min_samples(na, nb, r))
    if ns.online:
        return _identify_online(ns, u, y, (na, nb, r))
    opts: dict[str, Any] = {}
    if ns.method in ("iv", "oviv", "2siv"):
        opts["iterations"] = ns.iterations
    if ns.method == "2siv":
        opts["instruments"] = ns.instruments
    if ns.method == "ml":  # the 2SIV start of the likelihood maximisation
        opts["iv_iterations"] = ns.iterations
        opts["instruments"] = ns.instruments
    res = identify(u, y, na, nb, r, method=ns.method, **opts)
    if ns.json:
        print(dumps({**res.model.to_dict(), "method": res.method, **res.diagnostics()}))
    else:
        m = res.model
        print(f"method {res.method}  orders na={na} nb={nb} r={r}  samples {u.size}")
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


def _identify_online(ns: argparse.Namespace, u: np.ndarray, y: np.ndarray, orders: tuple[int, int, int]) -> int:
    from .recursive import OnlineIdentifier

    ident = OnlineIdentifier(*orders, **_online_options(ns))
    trace = open(ns.trace, "w", encoding="utf-8") if ns.trace else None
    try:
        est = None
        if trace is not None:
            trace.write(_trace_header(orders))
        for ui, yi in zip(u.tolist(), y.tolist()):
            est = ident.update(ui, yi)
            if trace is not None:
                trace.write(_trace_row(est))
    finally:
        if trace is not None:
            trace.close()
    assert est is not None
    if ns.json:
        print(dumps({**est.to_dict(), "online": True}))
    else:
        m = est.model
        print(f"online  orders na={orders[0]} nb={orders[1]} r={orders[2]}  samples {est.n}  stage {est.stage}")
        print("a     = " + " ".join(f"{v: .6f}" for v in m.a))
        print("b     = " + " ".join(f"{v: .6f}" for v in m.b))
        print("gamma = " + " ".join(f"{v: .6f}" for v in m.gamma))
        print(f"sigma2 {est.sigma2:.4g}  rejected {est.rejected}")
    return 0


def _online_options(ns: argparse.Namespace) -> dict[str, Any]:
    """``--forgetting`` and ``--refine`` (of identify, replay and serve) as identifier options."""
    opts: dict[str, Any] = {}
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
    import os

    from .errors import ConfigError

    if ns.rate is not None or ns.connect is not None:
        if ns.rate is None or ns.connect is None:
            raise ConfigError("--rate and --connect go together (re-publish the recording live)")
        if not (ns.rate > 0 and np.isfinite(ns.rate)):
            raise ConfigError("--rate must be a finite number > 0")
        try:
            from .transport import republish  # type: ignore[attr-defined]
        except ImportError:
            raise ConfigError("live re-publishing (--rate/--connect) is not available in this build") from None
        return int(republish(ns.recording, rate=ns.rate, connect=ns.connect, plant=ns.plant, prefix=ns.prefix) or 0)

    from .mcap_io import closing_on_signals, read_recording
    from .replay import default_progress_stream, replay

    orders = _orders(ns) if ns.orders is not None else None
    options = {**_option_pairs(ns.option), **_online_options(ns)}
    if ns.every is not None and ns.every < 1:
        raise DataError("--every must be >= 1")
    if ns.output is not None and os.path.abspath(ns.output) == os.path.abspath(ns.recording):
        raise DataError("--output must differ from the recording")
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
        print(dumps({**res.final.to_dict(), "online": True}))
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
    from .report import make_report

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
def _cmd_serve(ns: argparse.Namespace) -> int:
    from services.identifier import config_from_file, serve

    opts = {**_option_pairs(ns.option), **_online_options(ns)}
    cfg = config_from_file(
        ns.config, prefix=ns.prefix, plants=ns.plant, orders=_orders(ns) if ns.orders is not None else None,
        every=ns.every, record=ns.record, rotate_mb=ns.rotate_mb, rotate_s=ns.rotate_s, queue=ns.queue,
        window=ns.window, max_wait=ns.max_wait, mode=ns.mode, connect=ns.connect, listen=ns.listen,
        options=opts or None)
    return serve(cfg)


def _cmd_plant(ns: argparse.Namespace) -> int:
    from services.plant import PlantPublisher

    pl = PlantPublisher(system=ns.system, rate=ns.rate, batch=ns.batch, samples=ns.samples, duration=ns.duration,
                        sigma=ns.sigma, seed=ns.seed, name=ns.name, prefix=ns.prefix, mode=ns.mode,
                        connect=ns.connect, listen=ns.listen, wait=ns.wait, start_seq=ns.start_seq)
    print(f"plant {ns.name!r}: simulating {pl.samples} samples of system {ns.system!r}...", file=sys.stderr)
    import signal
    import threading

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
    from .demo import run_demo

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
                    help="JSON5 file with sections zenoh (passed to Zenoh), service and identifier")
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
    sv.add_argument("--window", type=int, default=None, help="reorder window in samples (default 16384)")
    sv.add_argument("--max-wait", type=float, default=None,
                    help="seconds a missing sample may hold back later ones before it is a gap (default 0.5)")
    sv.add_argument("--forgetting", type=float, default=None, help="identifier forgetting factor lambda")
    sv.add_argument("--refine", choices=["none", "ml"], default=None,
                    help="ml (default): exact-likelihood refinement of the online estimate; none: the paper's 2SIV")
    sv.add_argument("--option", action="append", metavar="KEY=VALUE",
                    help="identifier option (VALUE is JSON, e.g. --option iv_start=300); repeatable")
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
    s.add_argument("--with-estimates", action="store_true", help="MCAP only: also record the online estimates")
    s.set_defaults(func=_cmd_simulate)

    i = sub.add_parser("identify", help="identify a model from a u,y CSV file",
                       description="Identify a polynomial Wiener model from a CSV file with columns u,y.")
    i.add_argument("file", help="CSV file with a header containing u and y")
    i.add_argument("--orders", nargs=3, type=int, metavar=("NA", "NB", "R"), required=True,
                   help="orders of A, B and of the inverse polynomial g")
    i.add_argument("--method", choices=sorted(METHODS), default="2siv", help="batch method (default 2siv)")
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
    i.set_defaults(func=_cmd_identify)
    _add_recording_commands(sub)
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
