"""Input delay nk: simulation against a direct loop, the shift, recovery by every batch method, the CRB."""

from __future__ import annotations

import json

import numpy as np
import pytest

from online_wiener import WienerModel
from online_wiener.batch import METHODS, equation_error, identify
from online_wiener.bounds import crb
from online_wiener.delay import shift
from online_wiener.errors import DataError, ModelError
from online_wiener.likelihood import loglik, ml
from online_wiener.systems import generate, paper_system

#: A second system: na = 1, nb = 3, r = 3, g' = 1 + 0.3 y + 0.6 y^2 > 0 everywhere.
OTHER = WienerModel(a=[-0.7], b=[0.5, 0.3, -0.2], gamma=[0.1, 1.0, 0.15, 0.2])


def direct_linear_output(a, b, nk, u, eps):
    """``A(q) v_i = sum_m b_m u_{i-nk-m+1} + eps_i`` from rest, one sample at a time."""
    v = []
    for i in range(len(u)):
        acc = eps[i]
        for m, bm in enumerate(b, start=1):
            k = i - nk - m + 1
            if k >= 0:
                acc += bm * u[k]
        for m, am in enumerate(a, start=1):
            if i - m >= 0:
                acc -= am * v[i - m]
        v.append(acc)
    return np.array(v)


def direct_equation_error(model, nk, u, y, start):
    g = model.g(np.asarray(y))
    out = []
    for i in range(start, len(y)):
        e = g[i] + sum(am * g[i - m] for m, am in enumerate(model.a, start=1))
        e -= sum(bm * u[i - nk - m + 1] for m, bm in enumerate(model.b, start=1))
        out.append(e)
    return np.array(out)


# ------------------------------------------------------------------ the model
@pytest.mark.parametrize("nk", [0, 1, 2, 5])
@pytest.mark.parametrize("truth", [paper_system(), OTHER], ids=["paper", "other"])
def test_simulation_with_delay_equals_a_direct_loop(truth, nk):
    d = generate(truth, 400, 0.02, seed=nk, delay=nk)
    v = direct_linear_output(truth.a, truth.b, nk, d.u.tolist(), d.eps.tolist())
    np.testing.assert_allclose(d.v, v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(truth.g(d.y), v, rtol=0, atol=1e-9)  # y = f(v)
    assert d.model.delay == nk and d.model.with_delay(1) == truth


@pytest.mark.parametrize("nk", [0, 3])
def test_prediction_with_delay_uses_the_delayed_inputs(nk):
    truth = OTHER.with_delay(nk)
    d = generate(truth, 300, 0.05, seed=2)
    yhat = truth.predict(d.u, d.y)
    g = truth.g(d.y)
    for i in range(truth.n_start, 300):
        v = -sum(am * g[i - m] for m, am in enumerate(truth.a, start=1))
        v += sum(bm * d.u[i - nk - m + 1] for m, bm in enumerate(truth.b, start=1))
        assert truth.g(yhat[i]) == pytest.approx(v, abs=1e-9)


def test_delay_zero_output_depends_on_the_same_sample_input():
    m = WienerModel(a=[-0.5], b=[2.0], gamma=[0.0, 1.0], delay=0)
    u = np.zeros(5)
    u[2] = 1.0
    np.testing.assert_allclose(m.simulate(u), [0, 0, 2.0, 1.0, 0.5])
    np.testing.assert_allclose(m.with_delay(2).simulate(u), [0, 0, 0, 0, 2.0])


def test_delay_longer_than_the_record_simulates_no_input():
    m = WienerModel(a=[-0.5], b=[1.0, 1.0], gamma=[0.0, 1.0], delay=7)
    np.testing.assert_array_equal(m.simulate(np.ones(5)), np.zeros(5))


def test_json_carries_the_delay_and_old_json_means_one():
    m = OTHER.with_delay(4)
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    assert d["delay"] == 4 and WienerModel.from_dict(d) == m
    old = {k: v for k, v in d.items() if k != "delay"}
    assert WienerModel.from_dict(old).delay == 1
    assert m != OTHER and hash(m) != hash(OTHER) and "delay=4" in repr(m)


@pytest.mark.parametrize("bad", [-1, 1.5, "2", True, float("nan"), None])
def test_bad_delay_is_a_model_error(bad):
    with pytest.raises(ModelError, match="delay"):
        WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0], delay=bad)


# ------------------------------------------------------------------ the shift
@pytest.mark.parametrize("nk", [0, 1, 2, 5])
def test_paper_model_on_shifted_data_has_the_direct_equation_error(nk):
    truth = paper_system().with_delay(nk)
    d = generate(truth, 500, 0.03, seed=11)
    us, ys = shift(d.u, d.y, nk)
    # the paper's nk = 1 model on the shifted data, computed directly
    e1 = direct_equation_error(paper_system(), 1, us, ys, 2)
    # y'_j = y_{j + nk - 1} for nk >= 1, y_j for nk = 0
    first = 2 + max(nk - 1, 0)
    e = direct_equation_error(truth, nk, d.u, d.y, first)
    np.testing.assert_allclose(e1, e[: e1.size], rtol=0, atol=1e-12)
    assert e1.size == e.size - (1 if nk == 0 else 0)
    np.testing.assert_allclose(e, d.eps[first:], atol=1e-9)  # white: the noise itself
    np.testing.assert_allclose(equation_error(truth, d.u, d.y, start=first), e, rtol=0, atol=1e-12)


def test_shift_keeps_only_measured_pairs():
    u, y = np.arange(4.0), np.arange(4.0) + 10
    assert [a.tolist() for a in shift(u, y, 1)] == [u.tolist(), y.tolist()]
    assert [a.tolist() for a in shift(u, y, 9)] == [[], []]
    with pytest.raises(DataError):
        shift(u, y[:3], 2)
    with pytest.raises(DataError):
        shift(u, y, -1)


# ----------------------------------------------------------------- recovery
@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("nk", [0, 2, 5])
@pytest.mark.parametrize("truth", [paper_system(), OTHER], ids=["paper", "other"])
def test_noise_free_recovery_with_delay(truth, nk, method):
    d = generate(truth, 3000, 0.0, seed=20 + nk, delay=nk)
    res = identify(d.u, d.y, *truth.orders, method=method, delay=nk)
    assert res.model.delay == nk and res.model.orders == truth.orders
    for got, want in ((res.model.a, truth.a), (res.model.b, truth.b), (res.model.gamma, truth.gamma)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-7)
    assert res.sigma2 < 1e-18  # rounding


@pytest.mark.parametrize("method", ["ls", "ml"])
def test_a_wrong_delay_does_not_recover(method):
    d = generate(OTHER, 3000, 0.0, seed=3, delay=3)
    res = identify(d.u, d.y, *OTHER.orders, method=method, delay=2)
    assert res.sigma2 > 1e-4
    assert np.max(np.abs(res.model.b - OTHER.b)) > 0.05


def test_default_delay_is_the_papers_bit_for_bit():
    d = generate(paper_system(), 2000, 0.02, seed=4)
    for method in METHODS:
        a = identify(d.u, d.y, 2, 2, 5, method=method)
        b = identify(d.u, d.y, 2, 2, 5, method=method, delay=1)
        assert a.model == b.model and a.model.delay == 1


def test_ml_start_model_must_have_the_delay():
    d = generate(OTHER, 2000, 0.02, seed=5, delay=2)
    with pytest.raises(DataError, match="delay"):
        ml(d.u, d.y, 1, 3, 3, delay=2, start=OTHER)
    res = ml(d.u, d.y, 1, 3, 3, delay=2, start=OTHER.with_delay(2))
    assert res.extra["start"] == "model" and res.model.delay == 2


@pytest.mark.parametrize("bad", [-1, 0.5, "x"])
def test_bad_delay_in_identify_is_a_data_error(bad):
    d = generate(OTHER, 500, 0.02, seed=5)
    with pytest.raises(DataError, match="delay"):
        identify(d.u, d.y, 1, 3, 3, method="ls", delay=bad)


def test_delay_leaving_too_few_samples_is_a_data_error():
    d = generate(OTHER, 40, 0.02, seed=5)
    with pytest.raises(DataError, match="samples"):
        identify(d.u, d.y, 1, 3, 3, method="2siv", delay=30)


# ---------------------------------------------------------------------- CRB
def test_crb_with_delay_against_a_direct_information():
    """I = J^T J / sigma^2 + H^T H - (2/n) (sum h)(sum h)^T with de_i/dp of the direct model by differences."""
    nk, sigma = 3, 0.05
    truth = OTHER.with_delay(nk)
    d = generate(truth, 3000, sigma, seed=8)
    start = truth.n_start  # = max(na, nb) + nk - 1 for nb >= na: the same samples as the shift
    p0 = np.concatenate((truth.a, truth.b, truth.gamma[:1], truth.gamma[2:]))

    def model_of(p):
        return WienerModel(a=p[:1], b=p[1:4], gamma=np.concatenate((p[4:5], [1.0], p[5:])), delay=nk)

    J = np.empty((d.y.size - start, p0.size))
    for k in range(p0.size):
        h = np.zeros(p0.size)
        h[k] = 1e-4
        J[:, k] = (direct_equation_error(model_of(p0 + h), nk, d.u, d.y, start)
                   - direct_equation_error(model_of(p0 - h), nk, d.u, d.y, start)) / 2e-4
    y = d.y[start:]
    gp = truth.g_prime(y)
    H = np.zeros_like(J)
    for j in range(2, truth.r + 1):
        H[:, 4 + j - 1] = j * y ** (j - 1) / gp
    n = y.size
    hs = H.sum(axis=0)
    info = J.T @ J / sigma**2 + H.T @ H - (2.0 / n) * np.outer(hs, hs)
    b = crb(truth, d.u, d.y, sigma)
    assert b.delay == nk and b.n_samples == n and b.to_dict()["delay"] == nk
    np.testing.assert_allclose(b.info, info, rtol=1e-6)
    np.testing.assert_allclose(b.cov, np.linalg.inv(info), rtol=1e-5)


def test_loglik_with_delay_against_a_direct_density():
    nk, sigma = 0, 0.05
    truth = OTHER.with_delay(nk)
    d = generate(truth, 1000, sigma, seed=9)
    # the shift for nk = 0 uses y_3 .. y_{N-2}
    e = direct_equation_error(truth, nk, d.u, d.y, 3)[:-1]
    y = d.y[3:-1]
    want = float(np.sum(-e**2 / (2 * sigma**2) - np.log(sigma) - 0.5 * np.log(2 * np.pi)
                        + np.log(truth.g_prime(y))))
    assert loglik(truth, d.u, d.y, sigma) == pytest.approx(want, rel=1e-12)


def test_ml_with_delay_three_is_near_the_crb_on_small_data():
    """Cheap version of benchmarks/delay_efficiency.py: 40 data sets of N = 4000, sigma 0.1."""
    truth = OTHER.with_delay(3)
    err2, bound = [], []
    for seed in range(40):
        d = generate(truth, 4000, 0.1, seed=100 + seed)
        res = ml(d.u, d.y, *truth.orders, delay=3)
        p = np.concatenate((res.model.a, res.model.b, res.model.gamma[:1], res.model.gamma[2:]))
        p0 = np.concatenate((truth.a, truth.b, truth.gamma[:1], truth.gamma[2:]))
        err2.append((p - p0) ** 2)
        bound.append(np.diag(crb(truth, d.u, d.y, 0.1).cov))
    ratio = np.mean(err2, axis=0) / np.mean(bound, axis=0)
    assert np.all(ratio < 2.5), ratio  # 40 samples of a variance: loose per parameter
    assert np.mean(ratio) < 1.5, ratio


# ---------------------------------------------------------------------- CLI
def test_cli_simulate_and_identify_with_delay(tmp_path, capsys):
    from online_wiener import cli
    from online_wiener.data import read_csv

    path = tmp_path / "d.csv"
    assert cli.main(["simulate", "--samples", "3000", "--sigma", "0", "--seed", "3", "--delay", "5",
                     "--output", str(path)]) == 0
    u, y = read_csv(path)
    d = generate(paper_system(), 3000, 0.0, seed=3, delay=5)
    np.testing.assert_array_equal(u, d.u)
    np.testing.assert_array_equal(y, d.y)
    capsys.readouterr()
    for method in sorted(METHODS):
        out = tmp_path / f"{method}.json"
        assert cli.main(["identify", str(path), "--orders", "2", "2", "5", "--method", method, "--delay", "5",
                         "--json", "--output", str(out)]) == 0
        printed = json.loads(capsys.readouterr().out)
        written = json.loads(out.read_text())
        assert printed["delay"] == 5 and written["delay"] == 5 and printed["method"] == method
        np.testing.assert_allclose(written["b"], paper_system().b, atol=1e-7)


@pytest.mark.parametrize("argv", [
    ["simulate", "--delay", "-1", "--output", "OUT.csv"],
    ["identify", "DATA", "--orders", "2", "2", "5", "--delay", "-3"],
    ["identify", "DATA", "--orders", "2", "2", "5", "--delay", "2.5"],
    ["identify", "DATA", "--orders", "2", "2", "5", "--delay", "900"],
])
def test_cli_bad_delay_is_one_line(tmp_path, capsys, argv):
    from online_wiener import cli
    from online_wiener.data import write_csv

    d = generate(paper_system(), 300, 0.02, seed=1)
    data = tmp_path / "d.csv"
    write_csv(data, d.u, d.y)
    argv = [str(data) if a == "DATA" else str(tmp_path / a) if a.startswith("OUT") else a for a in argv]
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "OUT.mcap").exists()


def test_a_delayed_recording_replays_and_the_online_identifier_finds_its_b(tmp_path, capsys):
    """simulate --delay to MCAP records online estimates with the delay; replay reproduces them."""
    from online_wiener import cli
    from online_wiener.mcap_io import read_recording

    rec = tmp_path / "d2.mcap"
    assert cli.main(["simulate", "--delay", "2", "--samples", "6000", "--sigma", "0", "--seed", "4",
                     "--with-estimates", "--output", str(rec)]) == 0
    r = read_recording(rec)
    assert r.options["delay"] == 2 and r.meta_json("truth")[0]["model"]["delay"] == 2
    last = r.plant().estimates[-1]
    assert last["delay"] == 2
    np.testing.assert_allclose(last["b"], paper_system().b, atol=1e-3)  # a wrong delay is off by 0.3
    capsys.readouterr()
    assert cli.main(["replay", str(rec), "--compare"]) == 0
    assert "all equal" in capsys.readouterr().out
    csv = tmp_path / "d2.csv"
    assert cli.main(["simulate", "--delay", "2", "--samples", "6000", "--sigma", "0", "--seed", "4",
                     "--output", str(csv)]) == 0
    capsys.readouterr()
    assert cli.main(["identify", str(csv), "--orders", "2", "2", "5", "--delay", "2", "--online", "--json"]) == 0
    est = json.loads(capsys.readouterr().out)
    assert est["delay"] == 2
    np.testing.assert_allclose(est["b"], paper_system().b, atol=1e-3)
