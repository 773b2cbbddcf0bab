"""Make the committed recordings with the tool itself (see recordings/README.md).

    .venv/bin/python recordings/make_recordings.py [--check]

``paper_sigma0025.mcap``
    the paper system (49)-(51), sigma 0.025, 20 000 samples, seed 0, with the
    online estimates (default options: the exact-likelihood refinement) after every
    20th sample.
``parameter_change.mcap``
    the paper system whose ``a_1, a_2`` change at sample 10 000 from
    ``(-1.6253, 0.6592)`` to ``(-1.5, 0.5339)`` (same static gain ``B(1)/A(1)``,
    poles 0.919 and 0.581 instead of 0.847 and 0.778), b and g unchanged, sigma 0.025,
    20 000 samples, seed 1; estimates with forgetting factor lambda = 0.999 after
    every 20th sample (the refinement on by default).  The linear block keeps its state
    across the change.
``paper_ml.mcap``
    the paper system, sigma 0.025, 20 000 samples, seed 2, with the estimates of
    the exact-likelihood refinement (``refine="ml"``) after every 20th sample.
``paper_kalman.mcap``
    the paper system, sigma 0.025, 20 000 samples, seed 3, with the estimates of
    the Kalman mode (``mode="kalman"``, ``drift=1e-10``, ``noise_var=1e-3``, ``p0=1``,
    ``refine=None``: the Kalman estimate itself) after every 20th sample.  The prior
    covariance 1 (not the default 1e4): the covariance-form filter amplifies rounding by
    about ``p0 / noise_var`` early on (docs/replay-tolerance.md).

With ``--check`` the files are written to a temporary directory and their content
(metadata but the writer's numeric platform, every sample and every encoded estimate)
is compared with the committed ones: byte for byte when the committed files were made
on this numeric platform, else the estimates within the replay tolerance
(:mod:`online_wiener.comparison`).  The content depends only on the inputs (``log_time`` is the sample time);
the byte layout does not quite: the writer also closes a chunk once a second.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile


from online_wiener.comparison import choose_rule
from online_wiener.mcap_io import read_recording, write_simulation
from online_wiener.numeric_platform import numeric_platform
from online_wiener.systems import Dataset, generate, generate_with_change, paper_system

HERE = os.path.dirname(os.path.abspath(__file__))
N = 20_000
SIGMA = 0.025
EVERY = 20
CHANGE_AT = N // 2
A_AFTER = (-1.5, 0.5339)
ML_OPTIONS = {"refine": "ml"}
KALMAN_OPTIONS = {"mode": "kalman", "drift": 1e-10, "noise_var": 1e-3, "p0": 1.0, "refine": None}


def parameter_change_dataset(seed: int = 1) -> Dataset:
    """The paper system with ``A`` switching to ``A_AFTER`` at ``CHANGE_AT``, its state carried through."""
    return generate_with_change(paper_system(), N, SIGMA, seed, at=CHANGE_AT, a_after=A_AFTER)


def make(outdir: str) -> list[str]:
    """Write the four recordings into ``outdir``; return their paths."""
    os.makedirs(outdir, exist_ok=True)
    paper = os.path.join(outdir, "paper_sigma0025.mcap")
    write_simulation(paper, generate(paper_system(), N, SIGMA, seed=0), with_estimates=True, seed=0,
                     system="paper", every=EVERY)
    change = os.path.join(outdir, "parameter_change.mcap")
    data = parameter_change_dataset(seed=1)
    write_simulation(change, data, with_estimates=True, seed=1,
                     system="paper-parameter-change", every=EVERY, options={"forgetting": 0.999},
                     truth=[(0, paper_system()), (CHANGE_AT, data.model)],
                     extra_metadata={"change_at": CHANGE_AT,
                                     "generator": "recordings/make_recordings.py"})
    ml = os.path.join(outdir, "paper_ml.mcap")
    write_simulation(ml, generate(paper_system(), N, SIGMA, seed=2), with_estimates=True, seed=2,
                     system="paper", every=EVERY, options=ML_OPTIONS)
    kalman = os.path.join(outdir, "paper_kalman.mcap")
    write_simulation(kalman, generate(paper_system(), N, SIGMA, seed=3), with_estimates=True, seed=3,
                     system="paper", every=EVERY, options=KALMAN_OPTIONS)
    return [paper, change, ml, kalman]


def _content(path: str) -> tuple:
    """What a recording says: metadata (but the writer's platform), samples and encoded estimates per plant."""
    rec = read_recording(path)
    plants = tuple(
        (name, p.seq.tolist(), p.u.tolist(), p.y.tolist(), [repr(e) for e in p.estimates])
        for name, p in sorted(rec.plants.items())
    )
    return tuple(sorted((k, v) for k, v in rec.metadata.items() if k != "platform")), plants


def _same(made: str, committed: str) -> str:
    """``identical``, ``within the tolerance ...`` (the committed file is from another platform) or ``DIFFERENT``."""
    if _content(made) == _content(committed):
        return "identical"
    a, b = read_recording(made), read_recording(committed)
    rule = choose_rule(b.meta_json("platform"), numeric_platform())
    if rule.exact or _content(made)[0] != _content(committed)[0]:
        return "DIFFERENT"
    for name, p in a.plants.items():
        q = b.plants.get(name)
        if q is None or p.seq.tolist() != q.seq.tolist() or p.u.tolist() != q.u.tolist() or \
                p.y.tolist() != q.y.tolist() or len(p.estimates) != len(q.estimates):
            return "DIFFERENT"
        if any(rule.difference(e, f) is not None for e, f in zip(q.estimates, p.estimates)):
            return "DIFFERENT"
    return f"within the tolerance {rule.rtol:g} ({rule.reason})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="regenerate in a temporary directory and compare")
    ns = ap.parse_args(argv)
    if ns.check:
        with tempfile.TemporaryDirectory() as tmp:
            ok = True
            for path in make(tmp):
                name = os.path.basename(path)
                verdict = _same(path, os.path.join(HERE, name))
                print(f"{name}: {verdict}")
                ok &= verdict != "DIFFERENT"
            return 0 if ok else 1
    for path in make(HERE):
        print(f"wrote {path} ({os.path.getsize(path) / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
