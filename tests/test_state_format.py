"""Persistence across state formats, and the golden recordings of the refinement and Kalman modes.

``tests/data/state_v1_*.json`` were written by ``OnlineIdentifier.state_dict`` in the first
state format (no ``"version"`` key of the state itself, commit 5b9867b), after 1234 samples of
``generate(paper_system(), 3000, 0.025, seed=21)`` with orders (2, 2, 3) and the options in
``SETS`` (the first format's defaults had no refinement: ``refine=None`` is explicit in them).
A restored identifier must continue exactly like a fresh one that saw every sample on the
arithmetic that wrote the states (the numpy reference, ``reference_kernel``, on the numeric
platform of ``tests/data/state_platform.json``, where they were checked: the reference's solves go
through BLAS, whose kernel for another CPU gives other last bits), and within the replay
tolerance on the compiled kernels and on other platforms; the state of
the refinement of that time (damped steps after each block, its iterate reported) continues with
the present one (converged maximisers): the same statistics, so the same estimate a few blocks
after the cut, within the replay tolerance.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from online_wiener import cli
from online_wiener.comparison import DEFAULT_RTOL, tolerant_difference
from online_wiener.errors import ConfigError
from online_wiener.mcap_io import read_recording
from online_wiener.numeric_platform import KEYS, numeric_platform, same_platform
from online_wiener.recursive import OnlineIdentifier
from online_wiener.systems import generate, paper_system

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
#: the options of the first-format states (blocks of 50 rows, the default of then)
SETS = {
    "default": {"refine": None, "aux_every": 50},
    "ml": {"refine": "ml", "forgetting": 0.999, "aux_every": 50},
    "kalman": {"mode": "kalman", "drift": 1e-9, "noise_var": 1e-3, "refine": None, "aux_every": 50},
    "paper_instruments": {"instruments": "paper", "aux_every": 37, "refine": None},
}
CUT = 1234
#: the numeric platform of the states' numpy arithmetic (the kernel key aside: the reference is numpy's)
STATE_PLATFORM = json.loads((DATA / "state_platform.json").read_text())
REFERENCE_HERE = all(STATE_PLATFORM[k] == numeric_platform()[k] for k in KEYS if k != "kernel")


@pytest.fixture(scope="module")
def data():
    return generate(paper_system(), 3000, 0.025, seed=21)


@pytest.fixture(params=["reference", "compiled"])
def kernel(request):
    """``"reference"``: the numpy reference that wrote the states (bit-identical continuation on
    their platform, ``REFERENCE_HERE``); ``"compiled"``: the kernel in use (the same recursion
    within the replay tolerance)."""
    if request.param == "reference":
        request.getfixturevalue("reference_kernel")
    return request.param


def _close_theta(a, b):
    """Stage I of two estimates within the replay tolerance, on the scale of the comparison rule:
    the larger of the value and its standard error."""
    scale = np.maximum(np.abs(b.theta), b.se_theta)
    return bool(np.all(np.abs(a.theta - b.theta) <= DEFAULT_RTOL * scale))


def _same(a, b, exact):
    if exact:
        return a == b
    return tolerant_difference(a, b, DEFAULT_RTOL) is None


@pytest.mark.parametrize("name", sorted(SETS))
def test_first_format_state_loads_and_continues_bit_identically(name, data, kernel):
    state = json.loads((DATA / f"state_v1_{name}.json").read_text())
    assert state["format"] == "online-wiener/OnlineIdentifier/1" and state["version"] == "0.1.0"
    restored = OnlineIdentifier.from_state_dict(state)
    assert restored.options == OnlineIdentifier(2, 2, 3, **SETS[name]).options

    fresh = OnlineIdentifier(2, 2, 3, **SETS[name])
    fresh.update_many(data.u[:CUT], data.y[:CUT])
    same = kernel == "reference" and REFERENCE_HERE
    exact = name != "ml"
    if exact:
        assert _same(restored.estimate().to_dict(), fresh.estimate().to_dict(), same)
    stages = set()
    for i, (u, y) in enumerate(zip(data.u[CUT:], data.y[CUT:])):
        a, b = restored.update(u, y), fresh.update(u, y)
        if same:
            assert a.theta.tolist() == b.theta.tolist()  # Stage I is the same recursion
        else:
            assert _close_theta(a, b), i
        if exact:
            assert _same(a.to_dict(), b.to_dict(), same), i
        elif i >= 300:  # a few blocks after the cut both report the maximiser of the same statistics
            # (the restored iterate is far from it: its steps, two samples each, take five blocks)
            assert tolerant_difference(a.to_dict(), b.to_dict(), DEFAULT_RTOL) is None, i
        stages.add(a.stage)
    # the state is past warming, in the stage its options lead to
    assert {"default": "iv", "ml": "ml", "kalman": "ls", "paper_instruments": "iv"}[name] in stages
    assert "warming" not in stages


@pytest.mark.parametrize("name", ["default", "ml"])
def test_restored_first_format_state_saves_in_the_current_format_and_round_trips(name, data):
    restored = OnlineIdentifier.from_state_dict(json.loads((DATA / f"state_v1_{name}.json").read_text()))
    again = OnlineIdentifier.from_state_dict(json.loads(json.dumps(restored.state_dict(), allow_nan=False)))
    for u, y in zip(data.u[CUT:CUT + 600], data.y[CUT:CUT + 600]):
        assert restored.update(u, y).to_dict() == again.update(u, y).to_dict()


def test_current_format_is_version_2_with_one_entry_per_component(data):
    ident = OnlineIdentifier(2, 2, 3, refine="ml")
    ident.update_many(data.u[:700], data.y[:700])
    state = ident.state_dict()
    assert state["format"] == "online-wiener/OnlineIdentifier" and state["version"] == 2
    assert {"counters", "lags", "aux", "rows", "stage1", "residual", "stage2", "refiner"} <= set(state)
    assert OnlineIdentifier(2, 2, 3, refine=None).state_dict()["refiner"] is None


def test_unknown_version_and_damaged_first_format_are_config_errors():
    state = json.loads((DATA / "state_v1_default.json").read_text())
    current = OnlineIdentifier.from_state_dict(state).state_dict()
    damaged = dict(state, lists={**state["lists"], "ul": [0.0]})
    for bad in ({**current, "version": 3}, {**current, "version": "2"}, damaged,
                {k: v for k, v in state.items() if k != "arrays"}):
        with pytest.raises(ConfigError):
            OnlineIdentifier.from_state_dict(json.loads(json.dumps(bad)))


@pytest.mark.parametrize("name,stage", [("paper_ml.mcap", "ml"), ("paper_kalman.mcap", "ls")])
def test_golden_recording_of_a_mode_replays_bit_for_bit_on_its_platform(name, stage, capsys):
    """Byte for byte where the recording was made, within the replay tolerance elsewhere."""
    path = ROOT / "recordings" / name
    assert path.stat().st_size < 2_000_000
    rec = read_recording(path)
    d = rec.plant("paper")
    assert d.n == 20000 and len(d.estimates) == 1000
    assert d.estimates[-1]["stage"] == stage
    rc = cli.main(["replay", str(path), "--compare"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    here = same_platform(rec.meta_json("platform"), numeric_platform())
    assert f"compared 1000 recorded estimates: {'all equal' if here else 'all within the tolerance'}" in out


@pytest.mark.parametrize("name", ["default", "ml"])
def test_version_2_state_of_the_unspread_refinement_loads_and_continues(name, data, kernel):
    """``tests/data/state_v2_*.json``: version 2 states written at commit aa7f105 (before the
    ``delay`` option and the convergent refinement), orders (2, 2, 5), after 1234 samples of the
    same data; "default" then meant ``refine=None``."""
    state = json.loads((DATA / f"state_v2_{name}.json").read_text())
    assert state["version"] == 2 and "delay" not in state["options"]
    restored = OnlineIdentifier.from_state_dict(state)
    opts = {"refine": None if name == "default" else "ml", "aux_every": 50}  # the block length of then
    assert restored.options == OnlineIdentifier(2, 2, 5, **opts).options and restored.delay == 1
    fresh = OnlineIdentifier(2, 2, 5, **opts)
    fresh.update_many(data.u[:CUT], data.y[:CUT])
    same = kernel == "reference" and REFERENCE_HERE
    for i, (u, y) in enumerate(zip(data.u[CUT:], data.y[CUT:])):
        a, b = restored.update(u, y), fresh.update(u, y)
        if same:
            assert a.theta.tolist() == b.theta.tolist()
        else:
            assert _close_theta(a, b), i
        if name == "default":
            assert _same(a.to_dict(), b.to_dict(), same), i
        elif i >= 200:  # the refinement of that time reported its iterate; a few blocks later both publish maximisers
            assert a.stage == "ml" and tolerant_difference(a.to_dict(), b.to_dict(), DEFAULT_RTOL) is None, i
