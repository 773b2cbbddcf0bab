"""The control-loop example: adaptive linearisation with the online ``g`` beats the plain PI."""

from __future__ import annotations

import importlib.util
import io
import sys
import time
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pytest

from online_wiener.systems import paper_system

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "adaptive_linearization.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("adaptive_linearization", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def result(example):
    # shortened run (600 warm-up samples, 100 per setpoint), seeded: deterministic
    return example.run(warmup=600, samples_per_setpoint=100, seed=0)


def test_linearised_loop_tracks_clearly_better(example, result):
    """IAE over the evaluation setpoint sequence: linearised PI well below the plain PI.

    Measured: ratio 0.44 for seed 0 with this shortened run (0.39 .. 0.44 over seeds 0-9),
    0.34 with the example's defaults.
    """
    assert result.samples == 600 + 100 * len(example.DEFAULT_SETPOINTS)
    assert result.switched_at is not None and result.switched_at < result.samples // 2
    assert result.ratio < 0.6, (result.iae_linearised, result.iae_baseline)
    # better at the setpoints where the plain PI is far off (its effective gain there is
    # 3x the tuned one: it oscillates), never clearly worse at any setpoint
    per = {sp: (lin, base) for sp, lin, base in result.iae_per_setpoint}
    for sp in (0.5, 0.6, 1.4):
        assert per[sp][0] < 0.5 * per[sp][1], (sp, per[sp])
    for sp, (lin, base) in per.items():
        assert lin < 1.5 * base + 1.0, (sp, lin, base)
    # the g it used is close to the true g0 on the output range
    assert result.g_error < 0.02
    assert result.stage == "ls"


def test_without_adaptation_both_loops_are_identical(example):
    """The comparison is fair: same plant, noise, dither and gains; only the map differs."""
    res = example.run(warmup=100, samples_per_setpoint=40, setpoints=(0.4, 1.5), adapt=False, seed=3)
    assert res.switched_at is None
    assert np.array_equal(res.y[:, 0], res.y[:, 1])
    assert res.iae_linearised == res.iae_baseline


def test_run_is_deterministic(example):
    kw = dict(warmup=250, samples_per_setpoint=30, setpoints=(0.3, 1.6), seed=5)
    r1, r2 = example.run(**kw), example.run(**kw)
    assert np.array_equal(r1.y, r2.y) and r1.iae_linearised == r2.iae_linearised
    assert r1.switched_at == r2.switched_at


def test_plant_matches_the_batch_simulation(example):
    """The sample-by-sample plant equals WienerModel.simulate on the same input and noise."""
    m = paper_system()
    sigma, n = 0.01, 200
    plant = example.WienerPlant(m, sigma, seed=7, lanes=1)
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, n)
    y = np.array([plant.step([ui])[0] for ui in u])
    eps = np.random.default_rng(7).standard_normal(n) * sigma
    # the plant's y_i uses u_{i-1}, ...: the same as simulate() on the input sequence.
    # f inverts g by bisection; where g is flat (g0' = (y - 1)^4) y is only determined to
    # the rounding of g, so compare g(y) with v tightly and y itself loosely
    v = m.linear_output(u, eps)
    assert np.allclose(m.g(y), v, rtol=0, atol=1e-14)
    assert np.allclose(y, m.simulate(u, eps), rtol=0, atol=1e-6)


def test_pi_saturates_without_windup(example):
    pi = example.PI(1.0, 0.5, lo=-1.0, hi=1.0)
    assert [pi(10.0) for _ in range(5)] == [1.0] * 5
    assert pi.integral == 0.0  # held while saturated
    assert pi(-0.1) == pytest.approx(-0.15)


def test_main_prints_the_comparison(example):
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = example.main(["--warmup", "50", "--samples-per-setpoint", "5", "--seed", "1"])
    out = buf.getvalue()
    assert rc == 0
    assert "ratio" in out and "IAE linearised" in out and out.count("\n") >= 12


def test_rate_paces_the_loop(example):
    t0 = time.perf_counter()
    res = example.run(warmup=0, samples_per_setpoint=10, setpoints=(1.5, 0.5), rate=100.0, adapt=False)
    assert res.samples == 20
    assert time.perf_counter() - t0 >= 19 / 100.0
    assert res.elapsed >= 19 / 100.0


def test_bad_arguments_exit_2(example, capsys):
    for argv in (["--rate", "0"], ["--samples-per-setpoint", "0"], ["--warmup", "x"]):
        with pytest.raises(SystemExit) as exc:
            example.main(argv)
        assert exc.value.code == 2
    capsys.readouterr()
