"""validate: fits and correlation tests against an independent computation; the CLI command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from online_wiener import WienerModel, cli
from online_wiener.data import write_csv
from online_wiener.systems import generate
from online_wiener.validation import chi2_99, fit_percent, validate

#: g' = 1 + 0.3 y + 0.6 y^2 > 0: g is invertible on the whole line.
TRUTH = WienerModel(a=[-0.7], b=[0.5, 0.3, -0.2], gamma=[0.1, 1.0, 0.15, 0.2], delay=2)


def invert(v):
    """The real root of g(y) = v for TRUTH's cubic g, by numpy.roots (not the model's bisection)."""
    g = TRUTH.gamma
    out = []
    for vi in v:
        roots = np.roots([g[3], g[2], g[1], g[0] - vi])
        out.append(float(roots[np.argmin(np.abs(roots.imag))].real))
    return np.array(out)


def direct(u, y, a, b, nk):
    """Noise-free v of a simulation from rest and the one-step v^ from measured g(y), sample by sample."""
    g = TRUTH.g(y)
    v_sim, v_pred = [], []
    for i in range(len(u)):
        s = p = 0.0
        for m, bm in enumerate(b, start=1):
            k = i - nk - m + 1
            if k >= 0:
                s += bm * u[k]
                p += bm * u[k]
        for m, am in enumerate(a, start=1):
            if i - m >= 0:
                s -= am * v_sim[i - m]
                p -= am * g[i - m]
        v_sim.append(s)
        v_pred.append(p)
    return np.array(v_sim), np.array(v_pred)


@pytest.fixture(scope="module")
def data():
    return generate(TRUTH, 3000, 0.1, seed=4)


def test_fits_against_an_independent_simulation(data):
    v = validate(TRUTH, data.u, data.y)
    vs, vp = direct(data.u, data.y, TRUTH.a, TRUTH.b, 2)
    ys, yp = invert(vs), invert(vp)
    y = data.y
    want = 100 * (1 - np.sqrt(np.sum((y - ys) ** 2)) / np.sqrt(np.sum((y - y.mean()) ** 2)))
    n0 = 4  # max(na, nb + nk - 1)
    yy = y[n0:]
    want1 = 100 * (1 - np.sqrt(np.sum((yy - yp[n0:]) ** 2)) / np.sqrt(np.sum((yy - yy.mean()) ** 2)))
    assert v.fit == pytest.approx(want, abs=1e-8)
    assert v.fit_1step == pytest.approx(want1, abs=1e-8)
    assert 0 < v.fit < v.fit_1step < 100
    assert v.simulation_error is None and v.n == 3000


def test_correlations_against_numpy(data):
    v = validate(TRUTH, data.u, data.y)
    e = data.eps[4:] - data.eps[4:].mean()  # at the truth the residuals are the noise
    full = np.correlate(e, e, "full")[e.size - 1:] / (e @ e)
    np.testing.assert_allclose(v.autocorr, full[1:26], atol=1e-9)
    u = data.u[4:] - data.u[4:].mean()
    c = np.correlate(e, u, "full") / np.sqrt((e @ e) * (u @ u))  # c[n-1+k] = sum_i e_{i+k} u_i
    np.testing.assert_allclose(v.crosscorr, c[e.size - 1 - 25: e.size + 25], atol=1e-9)
    assert v.band == pytest.approx(2.5758293 / np.sqrt(e.size))
    assert v.q_auto == pytest.approx(e.size * np.sum(full[1:26] ** 2), rel=1e-9)
    assert v.white and v.independent


def test_wrong_delay_fails_the_tests(data):
    wrong = validate(TRUTH.with_delay(1), data.u, data.y)
    right = validate(TRUTH, data.u, data.y)
    assert wrong.fit < right.fit - 20
    assert not wrong.white and not wrong.independent
    assert 2 in wrong.cross_outside or 1 in wrong.cross_outside  # the missing lag shows


def test_unstable_model_has_no_fit_but_residual_tests(data):
    bad = WienerModel(a=[-1.2], b=TRUTH.b, gamma=TRUTH.gamma, delay=2)
    v = validate(bad, data.u, data.y)
    assert v.fit is None and v.fit_1step is None and "unstable" in v.simulation_error
    assert v.autocorr.size == 25
    json.dumps(v.to_dict(), allow_nan=False)


def test_g_not_monotone_beyond_the_data_is_inverted_on_the_data_interval():
    m = WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0, 0.3], delay=0)  # g' = 1 + 0.6 y > 0 for y > -5/3
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 1, 2000)
    vv = m.linear_output(u, rng.standard_normal(2000) * 0.05)
    y = np.array([(-1 + np.sqrt(1 + 1.2 * x)) / 0.6 for x in vv])  # the root with g' > 0
    v = validate(m, u, y)
    assert v.simulation_error is None and v.fit > 80


def test_fit_percent_and_chi2_quantile():
    assert fit_percent([1.0, 1.0], [1.0, 2.0]) is None
    assert fit_percent([0.0, 2.0], [1.0, 1.0]) == pytest.approx(0.0)
    # chi-square quantiles (tables): 25 -> 44.314, 51 -> 77.386
    assert chi2_99(25) == pytest.approx(44.314, abs=0.05)
    assert chi2_99(51) == pytest.approx(77.386, abs=0.08)


def test_too_few_samples_is_a_data_error():
    from online_wiener.errors import DataError

    with pytest.raises(DataError, match="at least"):
        validate(TRUTH, np.zeros(40), np.zeros(40))


# ---------------------------------------------------------------------- CLI
def test_cli_validate_json_and_plot(tmp_path, data, capsys):
    model = tmp_path / "m.json"
    model.write_text(json.dumps(TRUTH.to_dict()))
    csv = tmp_path / "d.csv"
    write_csv(csv, data.u, data.y)
    rc = cli.main(["validate", str(model), str(csv), "--json", "--plot", str(tmp_path / "png")])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    v = validate(TRUTH, data.u, data.y)
    assert out["fit"] == pytest.approx(v.fit) and out["fit_1step"] == pytest.approx(v.fit_1step)
    assert out["model"]["delay"] == 2 and out["whiteness"]["white"] is True
    assert out["whiteness"]["lags"] == 25 and len(out["crosscorr"]["values"]) == 51
    png = tmp_path / "png" / "validation.png"
    assert out["plot"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc = cli.main(["validate", str(model), str(csv)])
    text = capsys.readouterr().out
    assert rc == 0 and "fit_1step" in text and "white" in text


def test_identify_output_then_validate(tmp_path, data, capsys):
    csv = tmp_path / "d.csv"
    write_csv(csv, data.u, data.y)
    model = tmp_path / "m.json"
    assert cli.main(["identify", str(csv), "--orders", "1", "3", "3", "--method", "ml", "--delay", "2",
                     "--output", str(model)]) == 0
    written = json.loads(model.read_text())
    assert written["delay"] == 2 and WienerModel.from_dict(written).orders == (1, 3, 3)
    capsys.readouterr()
    assert cli.main(["validate", str(model), str(csv), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["fit"] > 50


@pytest.mark.parametrize("content", ["not json", "[1, 2]", '{"a": [0.5]}', '{"a": [-0.5], "b": [1], "gamma": [0, 1], "delay": -1}'])
def test_cli_validate_bad_model_is_one_line(tmp_path, data, capsys, content):
    model = tmp_path / "m.json"
    model.write_text(content)
    csv = tmp_path / "d.csv"
    write_csv(csv, data.u[:200], data.y[:200])
    rc = cli.main(["validate", str(model), str(csv)])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_constant_input_and_exact_model_have_stated_results():
    m = WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0], delay=1)
    u = np.ones(200)
    y = m.simulate(u)  # noise-free: the residuals vanish
    v = validate(m, u, y)
    assert v.q_cross == 0.0 and np.all(v.crosscorr == 0.0)  # nothing to correlate with a constant
    assert np.all(np.abs(v.autocorr) <= 1.0) and v.fit == pytest.approx(100.0)


def test_cli_validate_reads_recordings_and_message_paths_like_identify(tmp_path, capsys):
    """DATA may be an online-wiener recording, or any MCAP file with --u/--y: the same samples, the same fit."""
    from online_wiener.mcap_io import write_simulation
    from online_wiener.systems import paper_system

    d = generate(paper_system(), 3000, 0.01, seed=5)
    rec, csv, mj = tmp_path / "r.mcap", tmp_path / "r.csv", tmp_path / "m.json"
    write_simulation(rec, d, with_estimates=False, seed=5, system="paper")
    write_csv(csv, d.u, d.y)
    mj.write_text(json.dumps(paper_system().to_dict()))
    got = []
    for args in ([str(csv)], [str(rec)], [str(rec), "--u", "wiener/paper/u.value", "--y", "wiener/paper/y.value"]):
        assert cli.main(["validate", str(mj), *args, "--json"]) == 0
        got.append(json.loads(capsys.readouterr().out))
    assert got[0]["n"] == got[1]["n"] == got[2]["n"] == 3000
    assert got[0]["fit"] == got[1]["fit"] == got[2]["fit"]
    assert got[2]["resampling"]["gaps"] == 0
