"""Exact likelihood, its scores, the Cramér-Rao bound and the batch ML estimator."""

from __future__ import annotations

import json

import numpy as np
import pytest

from online_wiener import batch
from online_wiener import likelihood as L
from online_wiener.bounds import crb
from online_wiener.cli import main
from online_wiener.data import write_csv
from online_wiener.errors import DataError, EstimationError, ModelError
from online_wiener.model import WienerModel, mse_index
from online_wiener.systems import generate, paper_system

PAPER = paper_system()
#: A second system with other orders (na=1, nb=3, r=3); g' = 1 + 0.6 y + 0.6 y^2 > 0 on R.
OTHER = WienerModel(a=[-0.7], b=[0.5, 0.3, -0.2], gamma=[0.1, 1.0, 0.3, 0.2])


def _fd_gradient(model: WienerModel, u, y, sigma) -> np.ndarray:
    p = L.pack(model)
    na, nb, r = model.orders
    out = np.empty(p.size)
    for k in range(p.size):
        h = 1e-6 * max(1.0, abs(p[k]))
        hi, lo = p.copy(), p.copy()
        hi[k] += h
        lo[k] -= h
        out[k] = (L.loglik(L.unpack(hi, na, nb, r), u, y, sigma)
                  - L.loglik(L.unpack(lo, na, nb, r), u, y, sigma)) / (2 * h)
    return out


# ----------------------------------------------------------------- likelihood
@pytest.mark.parametrize("sigma", [None, 0.03])
@pytest.mark.parametrize("which", ["paper", "other"])
def test_gradient_matches_central_differences(which, sigma):
    truth = PAPER if which == "paper" else OTHER
    d = generate(truth, 3000, 0.03, seed=5)
    # away from the optimum, so every component of the gradient is large
    p = L.pack(truth) * (1.0 + 0.02 * np.cos(np.arange(L.pack(truth).size)))
    model = L.unpack(p, *truth.orders)
    assert float(np.min(model.g_prime(d.y))) > 0
    g = L.gradient(model, d.u, d.y, sigma)
    fd = _fd_gradient(model, d.u, d.y, sigma)
    assert np.all(np.abs(g) > 1.0)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * float(np.abs(g).max()))


def test_scores_sum_to_gradient_and_have_zero_mean_at_the_truth():
    d = generate(PAPER, 20000, 0.02, seed=3)
    s = L.scores(PAPER, d.u, d.y, 0.02, with_sigma=True)
    np.testing.assert_allclose(s[:, :-1].sum(axis=0), L.gradient(PAPER, d.u, d.y, 0.02), rtol=1e-10)
    # at the truth each score has mean zero: the sum is O(sqrt(n)) times its spread
    z = s.sum(axis=0) / (s.std(axis=0) * np.sqrt(s.shape[0]))
    assert np.all(np.abs(z) < 5)


def test_loglik_is_the_change_of_variables_density():
    d = generate(OTHER, 500, 0.1, seed=0)
    e = batch.equation_error(OTHER, d.u, d.y)
    direct = float(np.sum(-e**2 / (2 * 0.01) - np.log(0.1) - 0.5 * np.log(2 * np.pi)
                          + np.log(OTHER.g_prime(d.y[3:]))))
    assert L.loglik(OTHER, d.u, d.y, 0.1) == pytest.approx(direct, rel=1e-12)
    s2 = float(np.mean(e**2))
    assert L.loglik(OTHER, d.u, d.y) == pytest.approx(L.loglik(OTHER, d.u, d.y, np.sqrt(s2)), rel=1e-12)


# ------------------------------------------------------------------------ ML
@pytest.mark.parametrize("start", ["ls", "auto"])
def test_noise_free_recovery(start):
    d = generate(PAPER, 5000, 0.0, seed=2)
    res = L.ml(d.u, d.y, 2, 2, 5, start=start)
    assert res.method == "ml" and res.extra["converged"]
    for est, true in ((res.model.a, PAPER.a), (res.model.b, PAPER.b), (res.model.gamma, PAPER.gamma)):
        np.testing.assert_allclose(est, true, rtol=0, atol=1e-8)


def test_noise_free_recovery_other_orders():
    d = generate(OTHER, 3000, 0.0, seed=1)
    res = L.ml(d.u, d.y, 1, 3, 3, start="ls")
    assert res.extra["converged"]
    np.testing.assert_allclose(L.pack(res.model), L.pack(OTHER), rtol=0, atol=1e-8)


def _assert_increasing(model: WienerModel, y: np.ndarray) -> None:
    grid = np.linspace(float(y.min()), float(y.max()), 200001)
    assert float(np.min(model.g_prime(grid))) > 0
    assert float(np.min(model.g_prime(y))) > 0
    assert model.is_monotone(float(y.min()), float(y.max()))


@pytest.mark.parametrize("sigma", [0.01, 0.05])
def test_monotonicity_never_violated(sigma):
    d = generate(PAPER, 20000, sigma, seed=4)
    res = L.ml(d.u, d.y, 2, 2, 5, start="ls")
    trace = np.array(res.extra["min_gprime"])
    assert trace.size == res.iterations + 1 and res.iterations >= 5
    assert np.all(trace > 0)
    # the constraint is active for this system (the truth touches g' = 0 at y = 1) ...
    assert len(res.extra["touching_points"]) >= 1
    # ... yet the estimate is increasing on the whole data range, hence invertible there
    _assert_increasing(res.model, d.y)
    assert np.all(np.isfinite(res.model.f(res.model.linear_output(d.u[:200]), clip=False)))


def test_ml_converges_where_2siv_fails():
    d = generate(PAPER, 20000, 0.05, seed=2)
    r2 = batch.two_stage_iv(d.u, d.y, 2, 2, 5)
    assert r2.stability_actions > 0 and mse_index(r2.model, PAPER) > 1.0  # 2SIV is far off
    res = L.ml(d.u, d.y, 2, 2, 5)
    assert res.extra["start"] == "ls" and "2siv" in res.extra["start_reason"]
    assert res.extra["converged"]
    assert res.stability_actions == r2.stability_actions
    assert mse_index(res.model, PAPER) < 1e-4
    _assert_increasing(res.model, d.y)
    se = res.extra["se"]
    assert np.all(np.array(se["a"]) > 0) and se["gamma"][1] == 0.0
    assert res.sigma2 == pytest.approx(0.05**2, rel=0.05)


def test_ml_other_orders_noisy():
    d = generate(OTHER, 20000, 0.05, seed=8)
    res = batch.identify(d.u, d.y, 1, 3, 3, method="ml")
    assert res.extra["converged"] and res.model.orders == (1, 3, 3)
    z = (L.pack(res.model) - L.pack(OTHER)) / np.concatenate(
        (res.extra["se"]["a"], res.extra["se"]["b"], [res.extra["se"]["gamma"][0]], res.extra["se"]["gamma"][2:]))
    assert np.all(np.abs(z) < 5)  # errors are of the size of the reported standard errors


# ------------------------------------------------------------------------ CRB
def test_crb_shape_and_positivity():
    d = generate(PAPER, 5000, 0.05, seed=1)
    b = crb(PAPER, d.u, d.y, 0.05)
    assert b.cov.shape == (9, 9) and b.names[4] == "gamma0"
    np.testing.assert_allclose(b.cov, b.cov.T, rtol=1e-10, atol=0)
    assert np.all(np.linalg.eigvalsh(b.cov) > 0) and np.all(b.std > 0)
    assert b.std_gamma.shape == (6,) and b.std_gamma[1] == 0.0
    assert b.index == pytest.approx(float(np.mean(b.std_gamma[[0, 2, 3, 4, 5]] ** 2)))
    known = crb(PAPER, d.u, d.y, 0.05, sigma_known=True)
    assert np.all(known.std <= b.std * (1 + 1e-12))  # knowing sigma cannot hurt
    json.dumps(b.to_dict(), allow_nan=False)


@pytest.mark.integration
def test_crb_matches_independent_figures():
    # independently measured CRB of the index (53) for the paper's experiment, N = 1e5
    for sigma, ref in ((0.01, 3.7e-7), (0.025, 1.6e-6), (0.05, 7.6e-6)):
        d = generate(PAPER, 100000, sigma, seed=0)
        assert crb(PAPER, d.u, d.y, sigma).index == pytest.approx(ref, rel=0.05)


def test_ml_is_efficient_but_ls_is_not():
    ml_idx, ls_idx, bound = [], [], []
    for seed in range(6):
        d = generate(PAPER, 20000, 0.025, seed=seed)
        res = L.ml(d.u, d.y, 2, 2, 5, start="ls")
        assert res.extra["converged"]
        ml_idx.append(mse_index(res.model, PAPER))
        ls_idx.append(mse_index(batch.ls(d.u, d.y, 2, 2, 5).model, PAPER))
        bound.append(crb(PAPER, d.u, d.y, 0.025).index)
    # measured: ML about 0.3x the bound (the constraint adds information), LS about 2000x
    assert np.mean(ml_idx) < 2.0 * np.mean(bound)
    assert np.mean(ls_idx) > 100.0 * np.mean(bound)


# --------------------------------------------------------------- bad inputs
def test_bad_inputs_raise():
    d = generate(PAPER, 2000, 0.02, seed=0)
    y = d.y.copy()
    y[10] = np.nan
    with pytest.raises(DataError):
        L.ml(d.u, y, 2, 2, 5)
    with pytest.raises(DataError):
        L.ml(d.u[:15], d.y[:15], 2, 2, 5)
    with pytest.raises(DataError):
        L.ml(d.u, d.y[:-1], 2, 2, 5)
    with pytest.raises(DataError):
        L.ml(d.u, d.y, 2, 2, 5, start="bogus")
    with pytest.raises(DataError):
        L.ml(d.u, d.y, 2, 2, 5, tol=-1.0)
    with pytest.raises(DataError):
        L.ml(d.u, d.y, 0, 2, 5)
    with pytest.raises(DataError):
        crb(PAPER, d.u, y, 0.02)
    with pytest.raises(DataError):
        crb(PAPER, d.u, d.y, 0.0)
    with pytest.raises(DataError):
        L.loglik(PAPER, d.u[:5], d.y[:5])
    bent = WienerModel(a=PAPER.a, b=PAPER.b, gamma=[0.0, 1.0, -2.0])  # g' < 0 for y > 1/4
    with pytest.raises(ModelError):
        L.loglik(bent, d.u, d.y)
    with pytest.raises(DataError):
        L.ml(d.u, d.y, 2, 2, 2, start=bent)


def test_singular_information_raises():
    d = generate(PAPER, 2000, 0.02, seed=0)
    with pytest.raises(EstimationError):
        L.ml(np.zeros_like(d.u), d.y, 2, 2, 5, start="ls")
    with pytest.raises(EstimationError, match="singular"):
        crb(PAPER, np.zeros_like(d.u), d.y, 0.02)


# ---------------------------------------------------------------------- CLI
def test_cli_identify_ml_json(tmp_path, capsys):
    d = generate(PAPER, 4000, 0.02, seed=6)
    path = tmp_path / "run.csv"
    write_csv(path, d.u, d.y)
    assert "ml" in batch.METHODS
    assert main(["identify", str(path), "--orders", "2", "2", "5", "--method", "ml", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "ml" and out["converged"] is True
    assert out["iterations"] >= 1 and isinstance(out["loglik"], float)
    assert len(out["se"]["a"]) == 2 and len(out["se"]["gamma"]) == 6
    assert main(["identify", str(path), "--orders", "2", "2", "5", "--method", "ml"]) == 0
    assert "loglik" in capsys.readouterr().out
