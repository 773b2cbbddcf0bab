"""Coverage-guided fuzzing (atheris/libFuzzer) of the payload parser, the aligner and the MCAP reader.

Each target runs in a child process for a bounded time (``--seconds``, default 60 per target)
and stops by itself; the script prints the executions per second, the coverage reached and
the findings (an input that raises anything but the documented error, or breaks an
invariant, is written to ``benchmarks/out/fuzz-<target>-crash-*``).

    .venv/bin/pip install atheris
    .venv/bin/python benchmarks/fuzz_inputs.py --seconds 60
    .venv/bin/python benchmarks/fuzz_inputs.py --target reader --seconds 600

Targets:

* ``parser`` -- :func:`online_wiener.contract.parse_payload` on arbitrary bytes: a Message or a
  PayloadError with a known reason, one line, never another exception;
* ``aligner`` -- :class:`online_wiener.alignment.Aligner` driven by the bytes (pushes of u/y
  samples, pops, forced pops; windows 1..64): every push is kept, a duplicate or late, every
  kept sample ends paired or unpaired, pairs come out in ``seq`` order, the buffer stays within
  ``2 window``;
* ``reader`` -- :func:`online_wiener.mcap_io.read_recording` on a valid small recording with
  bytes overwritten and cut by the input: a Recording or a one-line RecordingError.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "out")


def _seed_recording() -> bytes:
    from online_wiener.mcap_io import Recorder, make_metadata

    path = os.path.join(tempfile.mkdtemp(), "seed.mcap")
    with Recorder(path, metadata=make_metadata((1, 1, 2), {}), chunk_size=256) as rec:
        for s in range(40):
            rec.write_sample("p", "u", s, s * 1000, 0.01 * s)
            rec.write_sample("p", "y", s, s * 1000, -0.01 * s)
        rec.write_estimate("p", {"n": 40, "stage": "ls", "a": [0.1], "b": [0.2], "gamma": [0.0, 1.0, 0.1]}, 39, 39000)
    with open(path, "rb") as f:
        return f.read()


def target_parser(data: bytes) -> None:
    from online_wiener.contract import Message, PayloadError, parse_payload

    try:
        m = parse_payload(data)
    except PayloadError as exc:
        assert exc.reason in {"oversized", "not-json", "not-object", "missing", "type", "non-finite", "range"}
        assert "\n" not in str(exc) and len(str(exc)) < 200
        return
    assert isinstance(m, Message) and 0 <= m.seq < 1 << 63 and 0 <= m.t < 1 << 63 and m.values


def target_aligner(data: bytes) -> None:
    from online_wiener.alignment import Aligner

    if len(data) < 2:
        return
    window = 1 + data[0] % 64
    al = Aligner(window=window, max_wait=0.01 * (data[1] % 4))
    kept = pushes = 0
    last = -1
    now = 0.0
    for k in range(2, len(data) - 1, 2):
        op, arg = data[k], data[k + 1]
        now += 0.005
        if op % 8 == 7:
            events = al.pop(now, force=op % 16 == 15)
        else:
            pushes += 1
            seq = arg + 256 * (op >> 5)
            kept += al.push("u" if op % 2 else "y", seq, 0, 0.0, now)
            events = []
        for e in events:
            if type(e) is tuple:
                if al.restarts == 0:
                    assert e[0] > last
                last = e[0]
        assert al.pending <= 2 * window
    al.finish()
    assert kept + al.duplicates + al.late == pushes
    assert kept == 2 * al.pairs + al.unpaired


_SEED: bytes | None = None


def target_reader(data: bytes) -> None:
    from online_wiener.errors import RecordingError
    from online_wiener.mcap_io import read_recording

    global _SEED
    if _SEED is None:
        _SEED = _seed_recording()
    raw = bytearray(_SEED)
    # the input: a cut position, then (position, byte) pairs overwriting the recording
    if len(data) >= 2:
        cut = int.from_bytes(data[:2], "little") % (len(raw) + 1)
        for k in range(2, len(data) - 2, 3):
            raw[int.from_bytes(data[k:k + 2], "little") % len(raw)] = data[k + 2]
        raw = raw[:cut]
    path = os.path.join(tempfile.gettempdir(), f"fuzz-reader-{os.getpid()}.mcap")
    with open(path, "wb") as f:
        f.write(raw)
    try:
        rec = read_recording(path)
    except RecordingError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 600
        return
    for d in rec.plants.values():
        assert all(v >= 0 for v in d.counts.values())


TARGETS = {"parser": target_parser, "aligner": target_aligner, "reader": target_reader}


def _child(name: str, seconds: int) -> None:
    import atheris

    with atheris.instrument_imports():
        import online_wiener.alignment  # noqa: F401
        import online_wiener.contract  # noqa: F401
        import online_wiener.mcap_reader  # noqa: F401
    fn = TARGETS[name]
    os.makedirs(OUT, exist_ok=True)
    atheris.Setup([sys.argv[0], f"-max_total_time={seconds}", f"-artifact_prefix={OUT}/fuzz-{name}-",
                   "-print_final_stats=1", "-rss_limit_mb=2048", "-max_len=4096"], fn)
    atheris.Fuzz()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=int, default=60, help="fuzzing time per target (default 60)")
    ap.add_argument("--target", choices=sorted(TARGETS), action="append", help="target (default: all)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ns = ap.parse_args()
    if ns.child:
        _child(ns.child, ns.seconds)
        return 0
    for name in ns.target or list(TARGETS):
        p = subprocess.run([sys.executable, __file__, "--child", name, "--seconds", str(ns.seconds)],
                           capture_output=True, text=True, timeout=ns.seconds + 120)
        err = p.stderr
        runs = re.findall(r"stat::number_of_executed_units:\s*(\d+)", err)
        speed = re.findall(r"stat::average_exec_per_sec:\s*(\d+)", err)
        cov = re.findall(r"cov: (\d+)", err)
        crash = re.findall(r"(Test unit written to \S+)", err)
        print(f"{name:8s} executions {runs[-1] if runs else '?':>9s}  exec/s {speed[-1] if speed else '?':>7s}  "
              f"coverage {cov[-1] if cov else '?':>5s}  findings {len(crash)}"
              + ("" if p.returncode == 0 else f"  (exit {p.returncode})"))
        for c in crash:
            print(f"  {c}")
        if p.returncode != 0 and not crash:
            print("\n".join(err.splitlines()[-15:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
