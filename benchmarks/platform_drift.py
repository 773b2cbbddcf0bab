"""How far numeric-platform differences travel through the estimator, along a whole replay.

    .venv/bin/python benchmarks/platform_drift.py [--recordings R1.mcap R2.mcap ...] [--json]

Each committed recording is replayed in subprocesses on emulated numeric platforms of this
machine: OpenBLAS forced to other kernels (``OPENBLAS_CORETYPE``) and numpy's SIMD dispatch
narrowed (``NPY_DISABLE_CPU_FEATURES``), the two sources of kernel-to-kernel differences, and the
refinement's numpy reference in place of its compiled kernels (``ONLINE_WIENER_KERNEL=numpy``,
:mod:`online_wiener.kernels`: a machine without numba).  Every
replayed estimate is compared field by field with the recorded one, and the script prints, per
platform, recording and field group, the largest difference

* relative to the field's magnitude, ``|d| / |x|``, and
* in the units of the comparison rule, ``|d| / scale`` with the scale of
  :func:`online_wiener.comparison.field_scale` (magnitude, or the standard error where larger),

for the early estimates (``seq < 1000``: few samples, badly conditioned sums) and the late ones.
The tolerance of :mod:`online_wiener.comparison` is chosen from these figures.

This script sets ``OPENBLAS_CORETYPE`` in its child processes only, to reproduce another
machine's kernels here; nothing in the test suite or in CI does.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from typing import Any


from online_wiener.comparison import field_scale
from online_wiener.mcap_io import read_recording

HERE = os.path.dirname(os.path.abspath(__file__))
RECORDINGS = sorted(
    os.path.join(HERE, "..", "recordings", f)
    for f in os.listdir(os.path.join(HERE, "..", "recordings")) if f.endswith(".mcap"))

_NO_AVX512 = "X86_V4 AVX512_ICL AVX512_SPR"
_NO_AVX2 = "X86_V3 " + _NO_AVX512
PLATFORMS: dict[str, dict[str, str]] = {
    "native": {},
    "blas Haswell": {"OPENBLAS_CORETYPE": "Haswell"},
    "AVX2 machine (blas Haswell, numpy without AVX-512)": {
        "OPENBLAS_CORETYPE": "Haswell", "NPY_DISABLE_CPU_FEATURES": _NO_AVX512},
    "blas SkylakeX, numpy without AVX-512": {"NPY_DISABLE_CPU_FEATURES": _NO_AVX512},
    "AVX machine (blas Sandybridge, numpy without AVX2)": {
        "OPENBLAS_CORETYPE": "Sandybridge", "NPY_DISABLE_CPU_FEATURES": _NO_AVX2},
    "SSE machine (blas Nehalem, numpy without AVX2)": {
        "OPENBLAS_CORETYPE": "Nehalem", "NPY_DISABLE_CPU_FEATURES": _NO_AVX2},
    # the refinement's numpy reference instead of the compiled kernels (a machine without numba)
    "numpy kernel (no numba)": {"ONLINE_WIENER_KERNEL": "numpy"},
    "numpy kernel, SSE machine": {
        "ONLINE_WIENER_KERNEL": "numpy", "OPENBLAS_CORETYPE": "Nehalem", "NPY_DISABLE_CPU_FEATURES": _NO_AVX2},
}

_CHILD = """
import json, sys
from online_wiener.mcap_io import read_recording
from online_wiener.numeric_platform import numeric_platform
from online_wiener.replay import replay
rec = read_recording(sys.argv[1])
every = rec.meta_json("every", 10)
res = replay(rec, every=every, collect=True)
json.dump({"platform": numeric_platform(), "messages": res.messages}, sys.stdout)
"""


def replay_on(path: str, env_extra: dict[str, str]) -> dict[str, Any]:
    """Replay ``path`` in a child process with ``env_extra``; its platform and estimate messages."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES", "ONLINE_WIENER_KERNEL")}
    env.update(env_extra)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    out = subprocess.run([sys.executable, "-c", _CHILD, path], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def _group(field: str) -> str:
    return field if field in ("sigma2", "error") else field.split("[")[0]


def drift(recorded: list[dict[str, Any]], replayed: list[dict[str, Any]], early: int = 1000) -> dict[str, Any]:
    """Largest differences per field group, early and late, plus any exact (integer/string) mismatch."""
    by_seq = {m["seq"]: m for m in replayed}
    out: dict[str, dict[str, list[float]]] = {}
    discrete: list[str] = []
    equal = True
    for rec in recorded:
        rep = by_seq.get(rec["seq"])
        if rep is None:
            discrete.append(f"seq {rec['seq']}: not replayed")
            continue
        phase = "early" if rec["seq"] < early else "late"
        for key, rv in rec.items():
            pv = rep.get(key)
            rvs, pvs = (rv, pv) if isinstance(rv, list) else ([rv], [pv])
            for i, (a, b) in enumerate(zip(rvs, pvs)):
                name = f"{key}[{i}]" if isinstance(rv, list) else key
                if isinstance(a, float) and isinstance(b, float):
                    d = abs(a - b)
                    equal &= d == 0
                    rel = d / abs(a) if a != 0 else (0.0 if d == 0 else float("inf"))
                    scaled = d / field_scale(name, rec, rep)
                    slot = out.setdefault(_group(name), {}).setdefault(phase, [0.0, 0.0])
                    slot[0] = max(slot[0], rel)
                    slot[1] = max(slot[1], scaled)
                elif a != b:
                    equal = False
                    discrete.append(f"seq {rec['seq']}: {name} {a!r} -> {b!r}")
    return {"fields": out, "discrete": discrete, "equal": equal}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recordings", nargs="+", default=RECORDINGS)
    ap.add_argument("--json", action="store_true")
    ns = ap.parse_args(argv)
    report: dict[str, Any] = {}
    worst = {"early": 0.0, "late": 0.0}
    for path in ns.recordings:
        recorded = read_recording(path).plant().estimates
        name = os.path.basename(path)
        for label, env in PLATFORMS.items():
            got = replay_on(path, env)
            d = drift(recorded, got["messages"])
            d["blas"] = got["platform"]["blas"]
            d["simd"] = got["platform"]["simd"]
            report.setdefault(name, {})[label] = d
            for g in d["fields"].values():
                for phase, (_, scaled) in g.items():
                    worst[phase] = max(worst[phase], scaled)
            if not ns.json:
                state = "all equal" if d["equal"] else "differs"
                print(f"{name} | {label} | blas {d['blas']} | simd {d['simd']} | {state}")
                for grp, phases in sorted(d["fields"].items()):
                    cells = "  ".join(f"{ph}: rel {v[0]:.1e} scaled {v[1]:.1e}" for ph, v in sorted(phases.items()))
                    print(f"    {grp:9s} {cells}")
                for line in d["discrete"][:5]:
                    print(f"    discrete: {line}")
    if ns.json:
        json.dump({"platforms": report, "worst_scaled": worst}, sys.stdout, indent=1)
        print()
    else:
        print(f"largest scaled difference over every platform and recording: early {worst['early']:.2e}, "
              f"late {worst['late']:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
