"""``online-wiener demo``: router, simulated plant and identifier service in one command.

With nothing else installed or running, :func:`run_demo`

1. opens an embedded Zenoh router on a free loopback port (``tcp/127.0.0.1:PORT``,
   multicast scouting and gossip off);
2. starts the identifier service (:class:`online_wiener.service.IdentifierService`,
   with the exact-likelihood refinement ``refine="ml"``)
   and the simulated plant (:class:`online_wiener.service.PlantPublisher`, the paper
   system (49)-(51) with uniform input and noise (52)) as threads, each with its
   own Zenoh session connected to that router;
3. subscribes to ``wiener/<plant>/estimate`` and shows the live convergence in
   the terminal: the estimates of ``a``, ``b`` and ``gamma`` against the truth,
   the MSE index (53) and the samples per second;
4. stops after ``duration`` seconds (or on Ctrl-C / SIGTERM): the plant stops,
   the service publishes its last estimate and finalises its MCAP recording,
   every session is closed;
5. writes the report PNGs of the recording (:func:`online_wiener.report.make_report`)
   and prints where everything is.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

from .contract import key
from .errors import ConfigError
from .model import WienerModel, mse_index
from .recursive import OnlineIdentifier
from .report import make_report
from .service import IdentifierService, PlantPublisher, config_from_file
from .systems import SYSTEMS
from .transport import close_session, free_port, loopback_endpoint, open_router, open_session, zenoh_config

__all__ = ["run_demo", "DemoResult"]


@dataclass
class DemoResult:
    """What the demo left behind."""

    output: str
    recordings: list[str]
    report: list[str]
    samples: int
    final: dict[str, Any] | None
    mse: float | None
    interrupted: bool
    notes: list[str] = field(default_factory=list)


def _fmt_row(label: str, vals: list[float | None]) -> str:
    return f"{label:<6}" + "".join(f"{v: 9.4f}" if v is not None else f"{'-':>9}" for v in vals)


def _params(d: dict[str, Any]) -> list[float | None]:
    g = list(d.get("gamma") or [])
    return list(d.get("a") or []) + list(d.get("b") or []) + ([g[0]] + g[2:] if g else [])


class _Screen:
    """Live view: redraws in place on a terminal, prints a line every 2 s otherwise."""

    def __init__(self, stream: IO[str], truth: WienerModel) -> None:
        self.stream = stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.truth = truth
        self.lines = 0
        self.last_line = 0.0
        t = truth
        self.header = "      " + "".join(f"{n:>9}" for n in (
            [f"a{i + 1}" for i in range(t.na)] + [f"b{i + 1}" for i in range(t.nb)]
            + ["g0"] + [f"g{j}" for j in range(2, t.r + 1)]))
        self.true_row = _fmt_row("true", _params(t.to_dict()))

    def show(self, elapsed: float, samples: int, rate: float, est: dict[str, Any] | None,
             mse: float | None, final: bool = False) -> None:
        stage = est.get("stage", "-") if est else "-"
        n = est.get("n", 0) if est else 0
        head = (f"t {elapsed:6.1f} s   samples {samples:7d}   {rate:7.0f} samples/s   "
                f"stage {stage:<7}  n {n:7d}   MSE index {mse:.3e}" if mse is not None else
                f"t {elapsed:6.1f} s   samples {samples:7d}   {rate:7.0f} samples/s   stage {stage:<7}  n {n:7d}")
        if self.tty:
            rows = [head, self.header, self.true_row, _fmt_row("est", _params(est)) if est else "est   (waiting)"]
            out = ("\x1b[%dF" % self.lines if self.lines else "") + "".join(r + "\x1b[K\n" for r in rows)
            self.stream.write(out)
            self.stream.flush()
            self.lines = len(rows)
        elif final or time.monotonic() - self.last_line >= 2.0:
            self.last_line = time.monotonic()
            self.stream.write(head + "\n")
            self.stream.flush()


def run_demo(*, duration: float = 20.0, output: str = "demo-output", rate: float = 1000.0,
             sigma: float = 0.025, seed: int = 0, every: int = 10, plant: str = "paper",
             system: str = "paper", stream: IO[str] | None = None,
             stop: threading.Event | None = None) -> DemoResult:
    """Run the demo (see the module docstring); return what it produced.

    One procedure on purpose, although over 100 lines: it is the demo's script, read top to
    bottom (router, service, plant, live view; then everything stopped in reverse order in one
    ``finally``), and splitting it would scatter that one lifetime over several functions.

    Parameters
    ----------
    duration : float
        Seconds of plant data (the demo stops by itself after them).
    output : str
        Directory for the MCAP recording and the report PNGs (created).
    rate : float
        Samples per second of the simulated plant.
    sigma, seed : float, int
        Noise standard deviation and seed of the simulation.
    every : int
        Estimate publication period K (samples).
    stream : text stream
        Where to draw the live view (default stdout).
    stop : threading.Event, optional
        Set to stop early (the demo also stops on SIGINT/SIGTERM in the main thread).
    """
    if not (duration > 0 and np.isfinite(duration)):
        raise ConfigError(f"--duration must be a positive number, got {duration!r}")
    if not (rate > 0 and np.isfinite(rate)):
        raise ConfigError(f"--rate must be a positive number, got {rate!r}")
    if system not in SYSTEMS:
        raise ConfigError(f"unknown system {system!r}")
    stream = stream or sys.stdout
    stop = stop or threading.Event()
    try:
        os.makedirs(output, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--output {output}: {exc.strerror or exc}") from None
    truth = SYSTEMS[system]()
    orders = truth.orders
    options = {"refine": "ml"}
    OnlineIdentifier(*orders, **options)  # fail early on an unusable configuration

    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: stop.set())
    router = svc = mon = sub = None
    plant_thread = None
    interrupted = False
    notes: list[str] = []
    latest: list[bytes] = []
    n_samples = int(round(duration * rate))
    try:
        ep = loopback_endpoint(free_port())
        router = open_router(ep)
        cfg = config_from_file(
            None, connect=[ep], plants=[plant], orders=orders, every=every, record=output,
            options=options,
            metadata={"system": system, "sigma": sigma, "seed": seed, "rate_hz": rate,
                      "truth": [{"seq": 0, "model": truth.to_dict()}]})
        svc = IdentifierService(cfg, log=lambda s: None)
        svc.start()
        mon = open_session(zenoh_config(connect=[ep]))
        sub = mon.declare_subscriber(key(cfg.prefix, plant, "estimate"),
                                     lambda s: latest.append(s.payload.to_bytes()) if len(latest) < 4096 else None)
        pl = PlantPublisher(system=system, rate=rate, samples=n_samples, sigma=sigma, seed=seed,
                            name=plant, connect=[ep], wait=5.0)
        stream.write(f"online-wiener demo: router on {ep}; plant {plant!r} ({system} system, sigma {sigma}) "
                     f"at {rate:g} samples/s for {duration:g} s; identifier orders {orders}\n")
        stream.write("simulating the plant...\n")
        stream.flush()
        pl.dataset()  # precompute before the clock starts
        result: dict[str, Any] = {}
        plant_thread = threading.Thread(target=lambda: result.update(stats=pl.run(stop)), name="demo-plant",
                                        daemon=True)
        t0 = time.monotonic()
        plant_thread.start()
        screen = _Screen(stream, truth)
        est: dict[str, Any] | None = None
        mse = None
        hist: list[tuple[float, int]] = [(t0, 0)]
        while plant_thread.is_alive() and not stop.is_set():
            stop.wait(0.25)
            if latest:
                raw = latest[-1]
                latest.clear()
                try:
                    est = json.loads(raw)
                    mse = mse_index(WienerModel.from_dict({"a": est["a"], "b": est["b"], "gamma": est["gamma"]}),
                                    truth)
                except Exception:
                    pass
            now = time.monotonic()
            hist.append((now, pl.published))
            old_t, old_n = next((h for h in hist if now - h[0] <= 2.0), hist[0])
            r_ = (pl.published - old_n) / (now - old_t) if now > old_t else 0.0
            screen.show(now - t0, pl.published, r_, est, mse)
        interrupted = stop.is_set() and pl.published < n_samples
        stop.set()
        plant_thread.join(timeout=5.0)
    finally:
        if svc is not None:
            svc.stop()
        close_session(mon, [sub])
        close_session(router)
        for sig, h in old.items():
            signal.signal(sig, h)

    final = None
    data = svc.final_estimates.get(plant) if svc is not None else None
    if data is not None:
        final = json.loads(data)
        mse = mse_index(WienerModel.from_dict({"a": final["a"], "b": final["b"], "gamma": final["gamma"]}), truth)
        screen.show(time.monotonic() - t0, pl.published, 0.0, final, mse, final=True)
    report: list[str] = []
    recs = svc.recordings if svc is not None else []
    if recs and final is not None:
        try:
            report = make_report(recs[-1], output, plant=plant)
        except Exception as exc:  # the demo still leaves its recording
            notes.append(f"report not written: {exc}")
    else:
        notes.append("no estimate was produced (stopped too early?)")
    return DemoResult(output=os.path.abspath(output), recordings=recs, report=report, samples=pl.published,
                      final=final, mse=mse if final is not None else None, interrupted=interrupted, notes=notes)
