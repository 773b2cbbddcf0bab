"""Command-line glue for recordings of other programs: ``inspect`` and ``--u/--y/--time/--period`` of identify and replay.

:func:`add_options` declares the options, :func:`load_series` turns them into a
resampled :class:`~online_wiener.foreign.Series` (or None: the file is one of
ours, read as before), :func:`add_inspect_command` declares ``inspect``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from typing import Any, Callable

from .errors import DataError
from .foreign import Series, period_ns, read_csv_series, read_mcap_series
from .inspection import format_inspection, inspect_mcap
from .mcap_io import jsonable, read_recording

__all__ = ["add_options", "load_series", "load_samples", "foreign_recording", "is_mcap", "own_recording",
           "add_inspect_command", "plant_name", "print_lines"]

_MAGIC = b"\x89MCAP0\r\n"


def add_options(p: argparse.ArgumentParser) -> None:
    """``--u``, ``--y``, ``--time``, ``--period``, ``--interpolate``, ``--hold``."""
    g = p.add_argument_group("recordings of other programs (see online-wiener inspect)")
    g.add_argument("--u", default=None, metavar="PATH",
                   help="input: MCAP message path (/plant/cmd.data, \"/odd.topic\".value) or CSV column")
    g.add_argument("--y", default=None, metavar="PATH",
                   help="output: MCAP message path (/plant/state.point.x) or CSV column")
    g.add_argument("--time", default=None, metavar="header|log|publish|FIELD",
                   help="time of a message: header.stamp when present, else log time (default); or a field "
                        "such as time (seconds); for a CSV the time column (seconds)")
    g.add_argument("--period", type=float, default=None, metavar="S",
                   help="grid period in seconds (default: the median interval of y, printed)")
    g.add_argument("--interpolate", action="store_true",
                   help="y interpolated linearly at the grid instants (default: the nearest within half a period)")
    g.add_argument("--u-offset", type=float, default=0.0, metavar="S",
                   help="seconds added to every command time (negative: a command published just after the "
                        "measurement it answers is in force at it; see inspect's lags)")
    g.add_argument("--hold", default="auto", metavar="auto|S|inf",
                   help="oldest command still in force, seconds (default auto: a lost command of a periodic "
                        "command stream is a gap; inf: hold for ever)")


def is_mcap(path: str) -> bool:
    """Whether the file starts with the MCAP magic."""
    try:
        with open(path, "rb") as f:
            return f.read(8) == _MAGIC
    except OSError:
        return False


def _hold(text: str) -> int | str | None:
    t = str(text).strip().lower()
    if t == "auto":
        return "auto"
    if t in ("inf", "infinity", "forever"):
        return None
    try:
        v = float(t)
    except ValueError:
        raise DataError(f"--hold must be auto, inf or a number of seconds, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise DataError(f"--hold must be auto, inf or a number of seconds > 0, got {text!r}")
    return round(v * 1e9)


def load_series(ns: argparse.Namespace, path: str) -> Series | None:
    """The resampled series the options ask for, or None for a file of our own contract without ``--u/--y``."""
    foreign = ns.u is not None or ns.y is not None
    mcap = is_mcap(path)
    if not foreign:
        if ns.period is not None or ns.interpolate or ns.u_offset or (ns.time is not None and mcap):
            raise DataError("--period, --interpolate, --u-offset and --time need --u and --y")
        if ns.time is None:
            return None
        ns.u, ns.y = "u", "y"  # a CSV with columns u, y and a time column
    if ns.u is None or ns.y is None:
        raise DataError("give both --u and --y")
    period = None if ns.period is None else period_ns(ns.period)
    hold = _hold(ns.hold)
    if not math.isfinite(ns.u_offset):
        raise DataError(f"--u-offset must be a finite number of seconds, got {ns.u_offset}")
    offset = round(ns.u_offset * 1e9)
    if mcap:
        return read_mcap_series(path, ns.u, ns.y, time=ns.time or "auto", period=period,
                                interpolate=ns.interpolate, hold=hold, u_offset=offset)
    if ns.time is None:
        raise DataError(f"{path}: a CSV with --u/--y needs its time column (--time COLUMN)")
    return read_csv_series(path, ns.u, ns.y, ns.time, period=period, interpolate=ns.interpolate, hold=hold,
                           u_offset=offset)


def own_recording(path: str, need: int) -> tuple[Any, Any, list[int]]:
    """u, y and the segment starts (gaps in ``seq``) of the only plant of an online-wiener recording."""
    rec = read_recording(path)
    pdata = rec.plant(None)
    for line in pdata.problems():
        print(f"online-wiener: warning: {line} (see the read policy in online_wiener.mcap_io)", file=sys.stderr)
    if pdata.n < need:
        raise DataError(f"{path}: {pdata.n} samples of plant {pdata.plant!r}, fewer than the {need} the orders need")
    return pdata.u, pdata.y, list(pdata.segment_starts)


def load_samples(ns: argparse.Namespace, path: str, need: int,
                 read_csv: Callable[..., tuple[Any, Any]]) -> tuple[Any, Any, list[int], dict[str, Any]]:
    """``identify``'s data: ``(u, y, segment starts, extra JSON)`` from ``--u/--y`` (resampled, the decisions
    printed unless ``--json``), an online-wiener recording, or a u,y CSV file (``read_csv``)."""
    series = load_series(ns, path)
    if series is not None:
        series.require(need, "samples the orders need")
        if not ns.json:
            print_lines(series)
        return series.u, series.y, series.segment_starts, {"resampling": series.summary()}
    if is_mcap(path):
        u, y, starts = own_recording(path, need)
        return u, y, starts, {}
    u, y = read_csv(path, min_samples=need)
    return u, y, [], {}


def foreign_recording(ns: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """``replay``'s recording from ``--u/--y``: the file resampled into one plant (``--plant`` or the file
    name) and the extra JSON; ``(None, {})`` for an online-wiener recording."""
    series = load_series(ns, ns.recording)
    if series is None:
        return None, {}
    if ns.compare or ns.start is not None or ns.end is not None:
        raise DataError("--compare, --start and --end apply to online-wiener recordings, not with --u/--y")
    series.require(1, "samples a replay needs")
    if not ns.json:
        print_lines(series)
    return series.recording(plant_name(ns.recording, ns.plant)), {"resampling": series.summary()}


def print_lines(series: Series, stream: Any = None) -> None:
    """The resampling decisions, one line each."""
    for line in series.lines():
        print(line, file=stream or sys.stdout)


def plant_name(path: str, given: str | None) -> str:
    """The plant name of a resampled recording in our contract (one key chunk): ``--plant`` or the file stem."""
    name = given or re.sub(r"[^A-Za-z0-9_-]+", "_", os.path.splitext(os.path.basename(path))[0]).strip("_")
    if not name or "/" in name or any(c in name for c in "*$?#"):
        raise DataError(f"plant name {name!r} is not one key chunk")
    return name


# ---------------------------------------------------------------- inspect
def _cmd_inspect(ns: argparse.Namespace) -> int:
    info = inspect_mcap(ns.file)
    if ns.json:
        print(json.dumps(jsonable(info), allow_nan=False))
    else:
        print(format_inspection(info))
    return 0


def add_inspect_command(sub: Any) -> None:
    """The ``inspect`` sub-command."""
    ip = sub.add_parser("inspect", help="topics, schemas, counts, rates and numeric fields of any MCAP file",
                        description="List what an MCAP file holds: topics, schema names and encodings, message "
                                    "counts, time span and rates, the numeric leaf paths of each topic (what to "
                                    "pass to --u/--y) and the typical lag between topics.")
    ip.add_argument("file", help="MCAP file")
    ip.add_argument("--json", action="store_true", help="print the summary as JSON")
    ip.set_defaults(func=_cmd_inspect)
