"""Batch estimators LS (24), IV (34)-(36), OVIV (37)-(38) and 2SIV (39)-(48)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from online_wiener import WienerModel, mse_index
from online_wiener import batch as B
from online_wiener import regressors as R
from online_wiener.errors import DataError, EstimationError
from online_wiener.model import is_stable
from online_wiener.systems import generate, paper_system

#: (method, options) for every estimator variant.
VARIANTS = [
    ("ls", {}),
    ("iv", {}),
    ("oviv", {}),
    ("2siv", {"instruments": "paper"}),
    ("2siv", {"instruments": "simulated"}),
]
VARIANT_IDS = ["ls", "iv", "oviv", "2siv-paper", "2siv-simulated"]
#: The moment-based estimators (other methods registered in METHODS are tested elsewhere).
IV_FAMILY = ["ls", "iv", "oviv", "2siv"]


def third_order_system() -> WienerModel:
    """na=3, nb=2, r=3: poles 0.5 and 0.6 +- 0.3j; g' = 1 + 0.6 y - 0.6 y^2 > 0 on (-0.88, 1.88) only."""
    return WienerModel(
        a=[-1.7, 1.05, -0.225], b=[0.08, -0.02], gamma=[0.05, 1.0, 0.3, -0.2], y_range=(-0.85, 1.85)
    )


SYSTEMS = {"paper": (paper_system, 4000), "na3-nb2-r3": (third_order_system, 4000)}


@pytest.fixture(scope="module")
def noise_free():
    out = {}
    for name, (make, n) in SYSTEMS.items():
        m = make()
        out[name] = (m, generate(m, n, 0.0, seed=11))
    return out


# --------------------------------------------------------------- regressors
@pytest.mark.parametrize("name", list(SYSTEMS))
def test_true_theta_fits_noise_free_data_exactly(noise_free, name):
    """(23) with the constant -1 and power j of docs/paper-notes.md, and (27)-(29): y_i = x_i^T theta_0."""
    m, d = noise_free[name]
    X, t = R.stage1_regressors(d.u, d.y, m.na, m.nb, m.r)
    theta0 = R.theta_from_model(m.a, m.b, m.gamma)
    assert X.shape == (d.u.size - max(m.na, m.nb), R.n_params(m.na, m.nb, m.r))
    np.testing.assert_allclose(X @ theta0, t, rtol=0, atol=1e-12)


def test_third_order_system_is_monotone_only_on_the_data_range(noise_free):
    m, d = noise_free["na3-nb2-r3"]
    assert is_stable(m.a)
    lo, hi = float(d.y.min()), float(d.y.max())
    assert hi - lo > 0.8  # the data explore the nonlinearity
    assert m.is_monotone(lo, hi)
    assert not m.is_monotone(-1.0, 2.0)


# --------------------------------------------------------------- noise free
@pytest.mark.parametrize("name", list(SYSTEMS))
@pytest.mark.parametrize("method, opts", VARIANTS, ids=VARIANT_IDS)
def test_noise_free_data_give_the_true_parameters(noise_free, name, method, opts):
    m, d = noise_free[name]
    res = B.identify(d.u, d.y, m.na, m.nb, m.r, method=method, **opts)
    assert res.method == method
    assert res.model.orders == m.orders
    np.testing.assert_allclose(res.model.a, m.a, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.model.b, m.b, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.model.gamma, m.gamma, rtol=0, atol=1e-8)
    np.testing.assert_allclose(res.theta, R.theta_from_model(m.a, m.b, m.gamma), rtol=0, atol=1e-8)
    assert res.sigma2 < 1e-18
    assert res.stable and res.aux_stable and res.stability_actions == 0
    assert res.iterations == (0 if method == "ls" else 3)
    assert np.isfinite(res.cond) and res.cond >= 1.0
    if method == "2siv":
        assert res.extra["instruments"] == opts["instruments"]
        np.testing.assert_allclose(res.extra["theta2"], np.delete(m.gamma, 1), rtol=0, atol=1e-8)


# --------------------------------------------------------------- r = 1: ARX
def _arx_design(sig: np.ndarray, u: np.ndarray, na: int, nb: int, const: float) -> np.ndarray:
    n0 = max(na, nb)
    rows = []
    for i in range(n0, u.size):
        rows.append([-sig[i - m] for m in range(1, na + 1)] + [u[i - m] for m in range(1, nb + 1)] + [const])
    return np.array(rows)


def _simulate_ba(a: np.ndarray, b: np.ndarray, u: np.ndarray) -> np.ndarray:
    s = np.zeros(u.size)
    for i in range(u.size):
        acc = 0.0
        for m, bm in enumerate(b, start=1):
            if i - m >= 0:
                acc += bm * u[i - m]
        for m, am in enumerate(a, start=1):
            if i - m >= 0:
                acc -= am * s[i - m]
        s[i] = acc
    return s


@pytest.fixture(scope="module")
def arx_case():
    truth = WienerModel(a=[-1.2, 0.5], b=[0.7, 0.3], gamma=[0.3, 1.0])
    d = generate(truth, 1500, 0.2, seed=5)
    na, nb = 2, 2
    X = _arx_design(d.y, d.u, na, nb, -1.0)
    t = d.y[max(na, nb):]
    theta_ls = np.linalg.lstsq(X, t, rcond=None)[0]
    theta_iv = theta_ls
    for _ in range(3):  # plain IV, instruments from the previous estimate's simulated output
        s = _simulate_ba(theta_iv[:na], theta_iv[na : na + nb], d.u)
        Z = _arx_design(s, d.u, na, nb, 1.0)
        theta_iv = np.linalg.solve(Z.T @ X, Z.T @ t)
    return truth, d, theta_ls, theta_iv


@pytest.mark.parametrize("method, opts", VARIANTS, ids=VARIANT_IDS)
def test_r1_reduces_to_arx(arx_case, method, opts):
    truth, d, theta_ls, theta_iv = arx_case
    # LS and IV differ on these noisy data, so the comparison below tells them apart
    assert np.max(np.abs(theta_ls - theta_iv)) > 1e-4
    ref = theta_ls if method == "ls" else theta_iv
    res = B.identify(d.u, d.y, 2, 2, 1, method=method, **opts)
    np.testing.assert_allclose(res.theta, ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.model.a, ref[:2], rtol=0, atol=1e-10)
    np.testing.assert_allclose(res.model.b, ref[2:4], rtol=0, atol=1e-10)
    # (19)/(38): gamma_0 = alpha_00 / (1 + sum a); Stage II with r = 1 gives the same value
    np.testing.assert_allclose(res.model.gamma, [ref[4] / (1.0 + ref[0] + ref[1]), 1.0], rtol=0, atol=1e-10)
    # and the estimate is close to the truth (ARX with white equation error: both consistent)
    np.testing.assert_allclose(res.model.a, truth.a, atol=0.05)


# --------------------------------------------------------------- noisy data
@pytest.fixture(scope="module")
def noisy_indices():
    """Median MSE index (53) of every variant over 3 data sets, N = 2e4, sigma = 0.025."""
    truth = paper_system()
    out = {vid: [] for vid in VARIANT_IDS}
    for seed in range(3):
        d = generate(truth, 20000, 0.025, seed=seed)
        for vid, (method, opts) in zip(VARIANT_IDS, VARIANTS):
            res = B.identify(d.u, d.y, 2, 2, 5, method=method, **opts)
            out[vid].append(mse_index(res.model, truth))
    return {k: float(np.median(v)) for k, v in out.items()}


def test_ls_is_biased_at_sigma_0025(noisy_indices):
    # LS is inconsistent (31)-(33): about 2e-2 whatever the data set.
    assert 5e-3 < noisy_indices["ls"] < 0.1


@pytest.mark.parametrize("vid", ["2siv-paper", "2siv-simulated"])
def test_two_stage_iv_beats_ls_clearly_at_n_2e4(noisy_indices, vid):
    assert noisy_indices[vid] < noisy_indices["ls"] / 10.0


@pytest.mark.parametrize("vid", ["iv", "oviv"])
def test_one_stage_iv_beats_ls_at_n_2e4(noisy_indices, vid):
    # The one-stage IV estimate of the 17 transformed parameters is still noisy at N = 2e4
    # (weak instruments s^ ** j); it wins on the median, and clearly at N = 1e5 (next test).
    assert noisy_indices[vid] < noisy_indices["ls"]


def _iv_gamma(theta: np.ndarray) -> np.ndarray:
    """gamma read off the m = 0 entries (20) and (38), as ``batch.iv`` does (checked below)."""
    return np.r_[theta[4] / (1.0 + theta[0] + theta[1]), 1.0, theta[5::3]]


def test_one_stage_iv_beats_ls_clearly_at_n_1e5():
    truth = paper_system()
    for seed in (0, 1):
        d = generate(truth, 100000, 0.025, seed=seed)
        ls_idx = mse_index(B.ls(d.u, d.y, 2, 2, 5).model, truth)
        ov = B.oviv(d.u, d.y, 2, 2, 5)  # its Stage I is batch.iv's
        iv_model = WienerModel(a=ov.model.a, b=ov.model.b, gamma=_iv_gamma(ov.theta))
        assert mse_index(iv_model, truth) < ls_idx / 10.0
        assert mse_index(ov.model, truth) < ls_idx / 10.0


def test_iv_and_oviv_read_gamma_from_the_same_stage1():
    """IV takes gamma_j = alpha_j0 (20); OVIV solves (37) over m = 0..na by least squares."""
    d = generate(paper_system(), 5000, 0.025, seed=4)
    iv = B.iv(d.u, d.y, 2, 2, 5)
    ov = B.oviv(d.u, d.y, 2, 2, 5)
    np.testing.assert_array_equal(iv.theta, ov.theta)
    theta = ov.theta
    a = theta[:2]
    c = np.r_[1.0, a]
    alpha = theta[5:].reshape(4, 3)  # rows j = 2..5, columns m = 0..2
    g0 = theta[4] / (1.0 + a.sum())  # (38)
    np.testing.assert_allclose(iv.model.gamma, np.r_[g0, 1.0, alpha[:, 0]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(iv.model.gamma, _iv_gamma(theta), rtol=0, atol=1e-12)
    lsq = np.array([np.linalg.lstsq(c[:, None], row, rcond=None)[0][0] for row in alpha])
    np.testing.assert_allclose(ov.model.gamma, np.r_[g0, 1.0, lsq], rtol=0, atol=1e-12)
    assert np.max(np.abs(iv.model.gamma - ov.model.gamma)) > 1e-4


def test_equation_error_at_the_truth_is_the_noise():
    truth = paper_system()
    d = generate(truth, 3000, 0.05, seed=2)
    e = B.equation_error(truth, d.u, d.y)
    np.testing.assert_allclose(e, d.eps[2:], rtol=0, atol=1e-12)


def test_stage2_variants_differ_on_noisy_data():
    truth = paper_system()
    d = generate(truth, 5000, 0.025, seed=1)
    p = B.two_stage_iv(d.u, d.y, 2, 2, 5, instruments="paper")
    s = B.two_stage_iv(d.u, d.y, 2, 2, 5, instruments="simulated")
    np.testing.assert_array_equal(p.theta, s.theta)  # same Stage I
    assert np.max(np.abs(p.model.gamma - s.model.gamma)) > 1e-6
    assert B.two_stage_iv(d.u, d.y, 2, 2, 5).extra["instruments"] == B.DEFAULT_STAGE2_INSTRUMENTS


# --------------------------------------------------------------- stability guard
def _first_iv_step(u, y, na, nb, r):
    """LS, simulate its B/A (refusing an unstable one), one IV solve: computed here, not by batch."""
    X, t = R.stage1_regressors(u, y, na, nb, r)
    theta = np.linalg.lstsq(X, t, rcond=None)[0]
    assert is_stable(theta[:na]), "the LS auxiliary model itself should be stable"
    s = _simulate_ba(theta[:na], theta[na : na + nb], u)
    Z = R.stage1_instruments(u, s, na, nb, r)
    return np.linalg.solve(Z.T @ X, Z.T @ t)


def test_unstable_iv_step_is_projected_and_never_overflows():
    truth = paper_system()
    d = generate(truth, 20000, 0.05, seed=0)
    theta1 = _first_iv_step(d.u, d.y, 2, 2, 5)
    assert not is_stable(theta1[:2]), "precondition: the first IV step gives an unstable A"
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        results = [B.identify(d.u, d.y, 2, 2, 5, method=m, **o) for m, o in VARIANTS[1:]]
    for res in results:
        assert res.stability_actions > 0
        assert not res.aux_stable
        assert np.all(np.isfinite(res.theta))
        assert np.isfinite(res.sigma2) and np.isfinite(res.cond)
        json.dumps(res.diagnostics(), allow_nan=False)
    # the Stage I estimate is the same whatever the Stage II instruments
    np.testing.assert_array_equal(results[-1].theta, results[-2].theta)


# --------------------------------------------------------------- errors
@pytest.fixture(scope="module")
def small():
    d = generate(paper_system(), 400, 0.01, seed=0)
    return d.u, d.y


@pytest.mark.parametrize("method", IV_FAMILY)
def test_bad_inputs_raise_data_error(small, method):
    u, y = small
    need = B.min_samples(2, 2, 5)
    assert need == 2 + R.n_params(2, 2, 5)
    with pytest.raises(DataError, match=f"at least {need} samples"):
        B.identify(u[: need - 1], y[: need - 1], 2, 2, 5, method=method)
    B.identify(u[:need], y[:need], 2, 2, 5, method=method)  # exactly enough is accepted
    with pytest.raises(DataError, match="differ in length"):
        B.identify(u, y[:-1], 2, 2, 5, method=method)
    yy = y.copy()
    yy[7] = np.nan
    with pytest.raises(DataError, match="finite"):
        B.identify(u, yy, 2, 2, 5, method=method)
    for orders in [(0, 2, 5), (2, 0, 5), (2, 2, 0), (2, 2, 1.5)]:
        with pytest.raises(DataError):
            B.identify(u, y, *orders, method=method)
    with pytest.raises(DataError, match="overflow"):
        B.identify(u, y * 1e40, 2, 2, 5, method=method)
    with pytest.raises(DataError, match="overflow"):
        B.identify(u * 1e200, y, 2, 2, 5, method=method)


@pytest.mark.parametrize("method", ["iv", "oviv", "2siv"])
def test_iterations_must_be_positive(small, method):
    u, y = small
    for bad in (0, -1):
        with pytest.raises(DataError, match="iterations"):
            B.identify(u, y, 2, 2, 5, method=method, iterations=bad)
    assert B.identify(u, y, 2, 2, 5, method=method, iterations=1).iterations == 1


def test_unknown_method_and_instruments(small):
    u, y = small
    with pytest.raises(DataError, match="unknown method"):
        B.identify(u, y, 2, 2, 5, method="ml2")
    with pytest.raises(DataError, match="instruments"):
        B.identify(u, y, 2, 2, 5, method="2siv", instruments="measured")


@pytest.mark.parametrize("method", IV_FAMILY)
def test_non_exciting_input_raises_estimation_error(method):
    u = np.zeros(200)
    y = np.full(200, 1.0)
    with pytest.raises(EstimationError, match="singular"):
        B.identify(u, y, 2, 2, 5, method=method)


def test_diagnostics_are_json(small):
    u, y = small
    res = B.two_stage_iv(u, y, 2, 2, 5)
    d = res.diagnostics()
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    for key in ("theta", "sigma2", "cond", "aux_stable", "stability_actions", "iterations", "stable", "theta2"):
        assert key in back
    assert len(back["theta"]) == R.n_params(2, 2, 5)
    assert back["iterations"] == 3
