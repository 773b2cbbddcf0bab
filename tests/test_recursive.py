"""The recursive identifier (issue 3): exactness against the batch solutions and filterpy,
persistence, bad samples, freeze/reset, tracking, anti-windup, options and the online CLI.

Every comparison is against an independent computation (batch formulas built here from
``online_wiener.regressors``, a filterpy KalmanFilter run here, a second identifier fed
differently), never against stored numbers.

These tests are about the recursion of the paper's estimator, so the identifiers here are made
with ``refine=None`` (:func:`paper_identifier`); the default exact-likelihood refinement has its
own tests (``tests/test_refine.py``), and the identity tests below run it too.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import pickle
import subprocess
import sys

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from online_wiener import Estimate, OnlineIdentifier, WienerModel
from online_wiener import batch as B
from online_wiener import cli
from online_wiener import regressors as R
from online_wiener.data import read_csv, write_csv
from online_wiener.errors import ConfigError
from online_wiener.online import rowkernels
from online_wiener.systems import generate, generate_with_change, paper_system

NA, NB, NR = 2, 2, 5
TRUE = paper_system()
COUNTERS = ("rejected", "projections", "resets")


@pytest.fixture(scope="module")
def data():
    return generate(TRUE, 4000, 0.01, seed=11)


def paper_identifier(*orders, **opts) -> OnlineIdentifier:
    """The paper's two-stage IV estimator (``refine=None`` unless ``opts`` says otherwise)."""
    return OnlineIdentifier(*orders, **{"refine": None, **opts})


def rel(x: np.ndarray, ref: np.ndarray) -> float:
    """Largest deviation relative to the largest reference entry."""
    return float(np.max(np.abs(np.asarray(x) - ref)) / np.max(np.abs(ref)))


def same(e1: Estimate, e2: Estimate, skip: tuple[str, ...] = ()) -> bool:
    """Bit-identical estimates: every ``to_dict`` field (except ``skip``) and ``theta``."""
    d1, d2 = e1.to_dict(), e2.to_dict()
    for k in skip:
        d1.pop(k), d2.pop(k)
    return d1 == d2 and e1.theta.tobytes() == e2.theta.tobytes() and e1.stage == e2.stage


def jump_data(n: int, sigma: float, seed: int, a_new, at: int | None = None):
    """Paper system whose ``a_1, a_2`` change to ``a_new`` at sample ``at`` (default n/2)."""
    d = generate_with_change(TRUE, n, sigma, seed, at=n // 2 if at is None else at, a_after=a_new)
    return d.u, d.y


# --------------------------------------------------------------- exactness
def test_stage1_iv_with_held_instruments_equals_batch_iv():
    """lambda = 1, p0 = 1e12, instruments from the true B/A held fixed: recursive Stage I IV
    after N samples equals the batch IV solution (36) with the same instruments."""
    n = 5000
    d = generate(TRUE, n, 0.01, seed=1)
    ident = paper_identifier(NA, NB, NR, p0=1e12, iv_start=0, iv_settle=0)
    ident.set_auxiliary(TRUE.a, TRUE.b, hold=True)
    est = ident.update_many(d.u, d.y)
    assert est.n == n and est.stage == "iv"
    s_hat = WienerModel(a=TRUE.a, b=TRUE.b, gamma=[0.0, 1.0]).linear_output(d.u)  # (34) from rest
    Z = R.stage1_instruments(d.u, s_hat, NA, NB, NR)
    X, t = R.stage1_regressors(d.u, d.y, NA, NB, NR)
    theta_iv = np.linalg.solve(Z.T @ X, Z.T @ t)  # (36)
    assert np.max(np.abs(est.theta - theta_iv) / np.abs(theta_iv)) < 1e-6
    # and it is really IV: the LS solution on the same data is far from it
    theta_ls = B.ls(d.u, d.y, NA, NB, NR).theta
    assert rel(theta_ls, theta_iv) > 1e-3
    # a mid-block estimate is exact as well (the unfinished block is included)
    ident2 = paper_identifier(NA, NB, NR, p0=1e12, iv_start=0, iv_settle=0)
    ident2.set_auxiliary(TRUE.a, TRUE.b, hold=True)
    est2 = ident2.update_many(d.u[:n - 3], d.y[:n - 3])
    Z2 = R.stage1_instruments(d.u[:n - 3], s_hat[:n - 3], NA, NB, NR)
    X2, t2 = R.stage1_regressors(d.u[:n - 3], d.y[:n - 3], NA, NB, NR)
    theta2 = np.linalg.solve(Z2.T @ X2, Z2.T @ t2)
    assert np.max(np.abs(est2.theta - theta2) / np.abs(theta2)) < 1e-6


def test_online_stage2_on_noise_free_data_gives_the_true_gamma():
    """The corrected sign of (45)-(48) (docs/paper-notes.md): with the printed sign the
    online Stage II would return -theta_2, i.e. gamma_0 and gamma_2..r negated."""
    d = generate(TRUE, 4000, 0.0, seed=3)
    ident = paper_identifier(NA, NB, NR, p0=1e12, iv_start=0, iv_settle=0)
    ident.set_auxiliary(TRUE.a, TRUE.b, hold=True)
    est = ident.update_many(d.u, d.y)
    assert est.stage == "iv"
    np.testing.assert_allclose(est.gamma, TRUE.gamma, rtol=0, atol=1e-8)
    np.testing.assert_allclose(est.a, TRUE.a, rtol=0, atol=1e-8)


def test_recursive_ls_equals_batch_ls(data):
    n = 3000
    ident = paper_identifier(NA, NB, NR, p0=1e12, iv_start=10**9)
    est = ident.update_many(data.u[:n], data.y[:n])
    assert est.stage == "ls" and est.n == n
    ref = B.ls(data.u[:n], data.y[:n], NA, NB, NR)
    assert np.max(np.abs(est.theta - ref.theta) / np.abs(ref.theta)) < 1e-6
    assert np.array_equal(est.model.gamma, est.gamma)
    assert np.allclose(est.model.gamma, ref.model.gamma, rtol=1e-6, atol=0)


def _filterpy_ls(X: np.ndarray, t: np.ndarray, p0: float, noise_var: float = 1.0) -> np.ndarray:
    p = X.shape[1]
    kf = KalmanFilter(dim_x=p, dim_z=1)
    kf.x = np.zeros((p, 1))
    kf.P = np.eye(p) * p0
    kf.F = np.eye(p)
    kf.Q = np.zeros((p, p))
    kf.R = np.array([[noise_var]])
    for x, y in zip(X, t):
        kf.predict()
        kf.update(np.array([[y]]), H=x[None, :])
    return kf.x[:, 0].copy()


def test_ls_recursion_equals_filterpy_kalman_filter():
    """F = I, Q = 0, R = 1, P0 = p0 I, x0 = 0: the Kalman filter is recursive LS with the
    prior information P0^-1, i.e. the same estimate as the information-form sums.

    p0 = 1 and N = 1000 keep the comparison meaningful at 1e-9: filterpy propagates the
    covariance P itself (P <- (I - K H) P (I - K H)^T + K R K^T), whose rounding error
    grows with p0 times the condition number of the transformed regression (~1e4 here,
    ~1e7 on longer records); with p0 = 1e4 its own error reaches ~1e-9 and more with N.
    Measured here: the two agree to ~1e-11 with these settings.
    """
    n, p0 = 1000, 1.0
    d = generate(TRUE, n, 0.01, seed=2)
    X, t = R.stage1_regressors(d.u, d.y, NA, NB, NR)
    x_kf = _filterpy_ls(X, t, p0)
    ident = paper_identifier(NA, NB, NR, p0=p0, iv_start=10**9)
    est = ident.update_many(d.u, d.y)
    assert est.stage == "ls"
    assert rel(est.theta, x_kf) < 1e-9
    # the same regression solved with a different prior is measurably different (the
    # comparison can detect a wrong prior)
    assert rel(paper_identifier(NA, NB, NR, p0=0.01, iv_start=10**9).update_many(d.u, d.y).theta, x_kf) > 1e-6
    # mode="kalman" with Q = 0, R = 1 is the same filter
    kal = paper_identifier(NA, NB, NR, p0=p0, mode="kalman", drift=0.0, noise_var=1.0).update_many(d.u, d.y)
    assert rel(kal.theta, x_kf) < 1e-9


# ------------------------------------------------------------- persistence
ROUND_TRIP_OPTIONS = [
    {},
    {"forgetting": 0.995},
    {"instruments": "paper"},
    {"mode": "kalman", "drift": 1e-8, "noise_var": 1e-4},
]


@pytest.mark.parametrize("opts", ROUND_TRIP_OPTIONS, ids=["default", "forgetting", "paper", "kalman"])
def test_state_dict_round_trip_continues_bit_identically(data, opts):
    n = 1500
    u, y = data.u[:n], data.y[:n]
    checkpoints = [9, 10, 211, 399, 400, 401, 777, 1234, n]
    ref = paper_identifier(NA, NB, NR, **opts)
    ref_est, ref_state, k0 = {}, None, 0
    for k in checkpoints:
        ref_est[k] = ref.update_many(u[k0:k], y[k0:k])
        k0 = k
    ref_state = json.dumps(ref.state_dict(), allow_nan=False)
    assert ref_est[n].stage == ("ls" if opts.get("mode") == "kalman" else "iv")
    # split at a block boundary, mid-block, while warming, around the start of IV
    for split in (3, 9, 205, 404, 999):
        ident = paper_identifier(NA, NB, NR, **opts)
        ident.update_many(u[:split], y[:split])
        text = json.dumps(ident.state_dict(), allow_nan=False)
        restored = OnlineIdentifier.from_state_dict(json.loads(text))
        assert restored.options == ident.options
        assert same(restored.estimate(), ident.estimate())
        k0 = split
        for k in checkpoints:
            if k <= split:
                continue
            est = restored.update_many(u[k0:k], y[k0:k])
            k0 = k
            assert same(est, ref_est[k]), (split, k)
        assert json.dumps(restored.state_dict(), allow_nan=False) == ref_state, split


def test_from_state_dict_rejects_garbage(data):
    ident = paper_identifier(NA, NB, NR)
    ident.update_many(data.u[:50], data.y[:50])
    good = ident.state_dict()
    for bad in ({}, {**good, "format": "something else"}, {**good, "orders": [2, 2, 4]}):
        with pytest.raises(ConfigError):
            OnlineIdentifier.from_state_dict(json.loads(json.dumps(bad)))


@pytest.mark.parametrize("opts, orders", [({}, (NA, NB, NR)), ({"forgetting": 0.99}, (NA, NB, NR)),
                                          ({}, (1, 1, 1)), ({}, (1, 3, 2)), ({}, (3, 1, 3))],
                         ids=["default", "forgetting", "1-1-1", "1-3-2", "3-1-3"])
def test_update_and_update_many_are_bit_identical(data, opts, orders):
    n = 1200
    u, y = data.u[:n], data.y[:n]
    one = paper_identifier(*orders, **opts)
    per_sample = [one.update(ui, yi) for ui, yi in zip(u.tolist(), y.tolist())]
    assert any(e.stage == "iv" for e in per_sample)  # the Stage II rows are exercised too
    rng = np.random.default_rng(5)
    for _ in range(3):
        many = paper_identifier(*orders, **opts)
        k = 0
        while k < n:
            step = int(rng.integers(1, 60))
            est = many.update_many(u[k:k + step], y[k:k + step])
            k = min(n, k + step)
            assert est.n == k
            assert same(est, per_sample[k - 1]), k
        assert many.update_many([], []) is None
        assert same(many.estimate(), per_sample[-1])
        assert many.state_dict() == one.state_dict()
    # lists, numpy scalars and arrays give the same as floats
    lst = paper_identifier(*orders, **opts)
    assert same(lst.update_many(list(u), list(y)), per_sample[-1])


# ------------------------------------------------------------- bad samples
BAD_SAMPLES = [
    (float("nan"), 0.5),
    (0.1, float("nan")),
    (float("inf"), 0.5),
    (0.1, -float("inf")),
    (None, 0.5),
    (0.1, None),
    ("abc", 0.5),
    (0.1, "not a number"),
    (0.1, 1e100),  # finite, but y^5 overflows
    ([0.1], 0.5),
]


@pytest.mark.parametrize("opts", [{"instruments": "paper"}, {"mode": "kalman", "drift": 1e-8},
                                  {"mode": "kalman", "instruments": "paper"}, {"refine": "ml", "aux_every": 23}],
                         ids=["paper", "kalman", "kalman-paper", "ml"])
def test_update_and_update_many_are_bit_identical_in_every_mode(data, opts):
    """The per-row work (Kalman steps, the paper's Stage II instruments) sees the same rows
    and estimates whether the samples come one by one or in runs; a frozen stretch, a
    rejected sample and a lag restart included."""
    n = 1400
    u, y = data.u[:n].copy(), data.y[:n].copy()
    u[600] = np.nan
    one = paper_identifier(NA, NB, NR, **opts)
    many = paper_identifier(NA, NB, NR, **opts)
    cuts = [0, 1, 7, 250, 401, 599, 610, 900, 1000, 1111, n]
    for a, b in zip(cuts[:-1], cuts[1:]):
        if a == 900:
            one.freeze(), many.freeze()
        if a == 1000:
            one.unfreeze(), many.unfreeze()
            one.restart_lags(), many.restart_lags()
        for ui, yi in zip(u[a:b].tolist(), y[a:b].tolist()):
            e1 = one.update(ui, yi)
        e2 = many.update_many(u[a:b], y[a:b])
        assert same(e1, e2), b
    assert one.state_dict() == many.state_dict()
    assert e2.rejected == 1 and e2.stage == ("ls" if opts.get("mode") == "kalman" else
                                             "ml" if opts.get("refine") else "iv")


def test_bad_samples_are_rejected_state_untouched_and_lags_restart(data):
    u, y = data.u.tolist(), data.y.tolist()
    ident = paper_identifier(NA, NB, NR)
    ref = paper_identifier(NA, NB, NR)  # sees restart_lags() instead of each bad sample
    k = 0
    positions = [3, 17, 233, 234, 235, 450, 455, 800, 801, 1003]  # warming, LS, consecutive, IV
    for bad, pos in zip(BAD_SAMPLES, positions):
        ident.update_many(u[k:pos], y[k:pos])
        ref.update_many(u[k:pos], y[k:pos])
        k = pos
        before = ident.estimate()
        after = ident.update(*bad)
        assert after.rejected == before.rejected + 1, bad
        assert after.n == before.n
        assert same(after, before, skip=COUNTERS), bad
        assert math.isfinite(after.error) and np.all(np.isfinite(after.theta))
        ref.restart_lags()
        assert same(ident.estimate(), ref.estimate(), skip=("rejected",))
    for k1 in range(k + 100, 1600, 100):
        e1 = ident.update_many(u[k:k1], y[k:k1])
        e2 = ref.update_many(u[k:k1], y[k:k1])
        k = k1
        assert same(e1, e2, skip=("rejected",)), k1
    assert e1.rejected == len(BAD_SAMPLES) and e2.rejected == 0
    assert e1.stage == "iv"
    # the restart really matters: an identifier that just skipped the bad samples without
    # restarting its lag buffers would use rows mixing samples across the gap
    skip = paper_identifier(NA, NB, NR)
    skip.update_many(data.u[:k], data.y[:k])
    assert not same(skip.estimate(), e2, skip=("rejected",))


def test_update_many_rejects_bad_samples_like_update(data):
    """update_many must be bit-identical to update on each pair, also for bad samples."""
    u = [float(v) for v in data.u[:300]]
    y = [float(v) for v in data.y[:300]]
    u[100], y[150], u[200] = float("nan"), None, float("inf")
    one = paper_identifier(NA, NB, NR)
    for ui, yi in zip(u, y):
        e1 = one.update(ui, yi)
    e2 = paper_identifier(NA, NB, NR).update_many(u, y)
    assert e1.rejected == 3 and same(e1, e2)
    u[250] = "abc"  # a non-numeric string: rejected and counted, not an exception
    one = paper_identifier(NA, NB, NR)
    for ui, yi in zip(u, y):
        e1 = one.update(ui, yi)
    e2 = paper_identifier(NA, NB, NR).update_many(u, y)
    assert e1.rejected == 4 and same(e1, e2)


@pytest.mark.parametrize("bad", ["0.5", b"0.5", True], ids=["str", "bytes", "bool"])
def test_string_and_bool_samples_are_rejected(data, bad):
    """A sample must be a number: a numeric string, bytes or a bool is a malformed sample
    (what a broken publisher sends), rejected and counted like any other."""
    ident = paper_identifier(NA, NB, NR)
    ident.update_many(data.u[:100], data.y[:100])
    assert ident.update(bad, 0.5).rejected == 1
    assert ident.update(0.1, bad).rejected == 2


def test_estimate_never_contains_nan(data):
    rng = np.random.default_rng(9)
    u = data.u[:2500].astype(object)
    y = data.y[:2500].astype(object)
    bad = rng.random(u.size) < 0.05
    for i in np.flatnonzero(bad):
        (u if rng.random() < 0.5 else y)[i] = [float("nan"), float("inf"), -float("inf"), None][int(rng.integers(4))]
    ident = paper_identifier(NA, NB, NR, forgetting=0.999)
    stages = set()
    for i, (ui, yi) in enumerate(zip(u, y)):
        est = ident.update(ui, yi)
        stages.add(est.stage)
        if i % 25 == 0 or i == u.size - 1:
            for arr in (est.theta, est.model.a, est.model.b, est.model.gamma, est.se_a, est.se_b, est.se_gamma):
                assert not np.any(np.isnan(arr)), i
            assert math.isfinite(est.error) and math.isfinite(est.sigma2)
            json.dumps(est.to_dict(), allow_nan=False)
    assert est.rejected == int(bad.sum())
    assert stages == {"warming", "ls", "iv"}
    assert np.abs(est.model.a - TRUE.a).max() < 0.2


# ----------------------------------------------------------- freeze, reset
def test_freeze_predicts_without_adapting(data):
    u, y = data.u.tolist(), data.y.tolist()
    ident = paper_identifier(NA, NB, NR)
    pre = ident.update_many(u[:605], y[:605])  # IV stage, mid-block
    assert pre.stage == "iv"
    ident.freeze()
    assert ident.frozen
    # freezing may complete the pending block (sigma2 is a per-block statistic), the
    # estimate itself does not change
    before = ident.estimate()
    assert np.allclose(before.theta, pre.theta, rtol=1e-9, atol=0) and before.n == pre.n
    errors = []
    for i in range(605, 805):
        est = ident.update(u[i], y[i])
        assert est.n == before.n and est.frozen
        assert same(est, before, skip=("error",))
        errors.append(est.error)
    # the prediction error is still computed: it changes with every sample and is of the
    # size of the equation error (sigma = 0.01 before the nonlinearity)
    assert len(set(errors)) == len(errors) and 0 < np.std(errors) < 0.05
    ident.unfreeze()
    assert not ident.frozen
    after = ident.update_many(u[805:1005], y[805:1005])
    assert after.n == before.n + 200 and not after.frozen
    assert not np.array_equal(after.theta, before.theta)


def test_frozen_samples_are_left_out_and_errors_use_the_frozen_estimate(data):
    """LS stage, p0 = 1e12, one-sample blocks: after freeze/unfreeze the estimate is batch LS
    on exactly the rows seen while not frozen, and each frozen error is y_i - x_i^T theta."""
    n, f0, f1 = 1000, 400, 650
    u, y = data.u[:n], data.y[:n]
    ident = paper_identifier(NA, NB, NR, p0=1e12, iv_start=10**9, aux_every=1)
    frozen_est = ident.update_many(u[:f0], y[:f0])
    ident.freeze()
    errors = np.array([ident.update(ui, yi).error for ui, yi in zip(u[f0:f1].tolist(), y[f0:f1].tolist())])
    ident.unfreeze()
    est = ident.update_many(u[f1:], y[f1:])
    X, t = R.stage1_regressors(u, y, NA, NB, NR)
    i = np.arange(R.start_index(NA, NB), n)  # sample index of each row
    pred = t[(i >= f0) & (i < f1)] - X[(i >= f0) & (i < f1)] @ frozen_est.theta
    # (the two solves of the same sums differ by rounding: ~1e-10 here, the errors are ~1e-2)
    assert np.allclose(errors, pred, rtol=0, atol=1e-8)
    keep = (i < f0) | (i >= f1)
    ref = np.linalg.lstsq(X[keep], t[keep], rcond=None)[0]
    assert np.max(np.abs(est.theta - ref) / np.abs(ref)) < 1e-6
    everything = np.linalg.lstsq(X, t, rcond=None)[0]
    assert rel(everything, ref) > 1e-4  # the frozen rows would have made a difference
    assert est.n == n - (f1 - f0)


def test_reset_returns_to_a_fresh_state(data):
    u, y = data.u, data.y
    opts = {"forgetting": 0.998, "instruments": "paper"}
    ident = paper_identifier(NA, NB, NR, **opts)
    ident.update_many(u[:700], y[:700])
    ident.update(float("nan"), 0.0)
    ident.freeze()
    ident.reset()
    assert not ident.frozen and ident.options == paper_identifier(NA, NB, NR, **opts).options
    fresh = paper_identifier(NA, NB, NR, **opts)
    e0 = ident.estimate()
    assert e0.n == 0 and e0.rejected == 0 and e0.stage == "warming"
    assert same(e0, fresh.estimate())
    assert same(ident.update_many(u[700:1500], y[700:1500]), fresh.update_many(u[700:1500], y[700:1500]))
    assert ident.state_dict() == fresh.state_dict()


# --------------------------------------------------------------- tracking
A_NEW = np.array([-1.3, 0.4])  # stable (poles 0.8, 0.5), a jump of (0.33, -0.26)
TRACK_TOL = 0.05


def test_parameter_jump_is_tracked_with_forgetting():
    n = 20000
    u, y = jump_data(n, 0.01, seed=0, a_new=A_NEW)
    before = {}
    final = {}
    for lam in (0.999, 1.0):
        ident = paper_identifier(NA, NB, NR, forgetting=lam)
        before[lam] = ident.update_many(u[: n // 2], y[: n // 2])
        final[lam] = ident.update_many(u[n // 2 :], y[n // 2 :])
        assert np.all(np.isfinite(final[lam].theta))
    assert final[0.999].stage == "iv"
    # both were converged on the old system
    for lam in (0.999, 1.0):
        assert np.abs(before[lam].model.a - TRUE.a).max() < 0.1
    # measured: 0.021 (lambda 0.999) and 0.106 (lambda 1)
    assert np.abs(final[0.999].model.a - A_NEW).max() < TRACK_TOL
    assert np.abs(final[1.0].model.a - A_NEW).max() > 1.5 * TRACK_TOL


def test_parameter_jump_is_tracked_in_kalman_mode():
    """Random-walk Kalman mode: drift Q = 1e-7 per sample with R = 1e-4 (~ sigma^2 of the
    equation error) tracks the jump; without drift (Q = 0) it does not."""
    n = 10000
    u, y = jump_data(n, 0.01, seed=1, a_new=A_NEW)
    dev = {}
    for q in (1e-7, 0.0):
        ident = paper_identifier(NA, NB, NR, mode="kalman", drift=q, noise_var=1e-4)
        est = ident.update_many(u, y)
        assert est.stage == "ls" and np.all(np.isfinite(est.theta))
        dev[q] = float(np.abs(est.model.a - A_NEW).max())
    # measured: 0.001 (drift) and 0.086 (no drift)
    assert dev[1e-7] < TRACK_TOL
    assert dev[0.0] > 1.5 * TRACK_TOL


# ------------------------------------------------------------ anti-windup
def _poor_excitation(sigma: float = 0.01, seed: int = 0, n=(3000, 5000, 4000)):
    rng = np.random.default_rng(seed)
    u = np.concatenate([rng.uniform(-1, 1, n[0]), np.full(n[1], 0.3), rng.uniform(-1, 1, n[2])])
    eps = rng.standard_normal(u.size) * sigma
    return u, np.asarray(TRUE.simulate(u, eps)), n


def test_anti_windup_keeps_the_covariance_bounded():
    """forgetting 0.99 and a constant input for 5000 samples (50 memory lengths): the estimate
    stays finite, the LS covariance diag(G^-1) = se_theta^2 / sigma2 stays below the prior p0
    (the documented anti-windup guarantee) and the identifier recovers afterwards."""
    p0 = 1e4
    u, y, (n1, n2, n3) = _poor_excitation()
    ident = paper_identifier(NA, NB, NR, forgetting=0.99, p0=p0, iv_start=10**9)
    worst = 0.0
    for k in range(0, u.size, 100):
        est = ident.update_many(u[k:k + 100], y[k:k + 100])
        assert np.all(np.isfinite(est.theta)) and np.all(np.isfinite(est.se_theta)), k
        if est.sigma2 > 0:
            worst = max(worst, float(np.max(est.se_theta**2 / est.sigma2)))
    assert worst <= p0 * (1 + 1e-9), f"covariance diagonal reached {worst:.3g} > p0 = {p0:g}"
    assert np.abs(est.model.a - TRUE.a).max() < 0.1


def test_poor_excitation_default_options_stay_finite_and_recover():
    u, y, (n1, n2, n3) = _poor_excitation()
    ident = paper_identifier(NA, NB, NR, forgetting=0.99)
    for k in range(0, u.size, 100):
        est = ident.update_many(u[k:k + 100], y[k:k + 100])
        assert np.all(np.isfinite(est.theta)) and np.all(np.isfinite(est.model.gamma)), k
        assert np.all(np.isfinite(est.se_theta)), k
        json.dumps(est.to_dict(), allow_nan=False)
    assert est.resets == 0
    assert np.abs(est.model.a - TRUE.a).max() < 0.1


# ---------------------------------------------------------------- options
@pytest.mark.parametrize(
    "kwargs",
    [
        {"bogus": 1},
        {"forgetting": 0},
        {"forgetting": 0.0},
        {"forgetting": 1.01},
        {"forgetting": -0.5},
        {"forgetting": float("nan")},
        {"p0": [1.0, 2.0]},
        {"p0": np.eye(3).tolist()},
        {"p0": "big"},
        {"p0": -1.0},
        {"p0": 0.0},
        {"p0": float("inf")},
        {"p0": (-np.eye(17)).tolist()},
        {"p0": (np.eye(17) + np.triu(np.ones((17, 17)), 1)).tolist()},  # not symmetric
        {"instruments": "magic"},
        {"instruments": None},
        {"mode": "lms"},
        {"aux_every": 0},
        {"iv_start": -1},
        {"rho": 1.0},
        {"noise_var": 0.0},
        {"drift": [1.0, 2.0], "mode": "kalman"},
    ],
)
def test_bad_options_raise_config_error(kwargs):
    with pytest.raises(ConfigError):
        paper_identifier(NA, NB, NR, **kwargs)


@pytest.mark.parametrize("orders", [(0, 2, 5), (2, 0, 5), (2, 2, 0), (-1, 2, 5), (2.5, 2, 5), (2, 2, True)])
def test_bad_orders_raise_config_error(orders):
    with pytest.raises(ConfigError):
        paper_identifier(*orders)


def test_good_options_accepted_and_json():
    p = R.n_params(NA, NB, NR)
    for p0 in (1e3, [1e3] * p, (np.eye(p) * 5.0).tolist()):
        ident = paper_identifier(NA, NB, NR, p0=p0, forgetting=0.99, instruments="paper")
        opts = json.loads(json.dumps(ident.options, allow_nan=False))
        assert opts["forgetting"] == 0.99 and opts["instruments"] == "paper"
        assert paper_identifier(NA, NB, NR, **opts).options == ident.options


# --------------------------------------------------------------- Estimate
def test_estimate_is_immutable_and_json(data):
    ident = paper_identifier(NA, NB, NR)
    warm = ident.update_many(data.u[:5], data.y[:5])
    est = ident.update_many(data.u[5:800], data.y[5:800])
    for name in ("n", "stage", "error", "sigma2", "rejected", "theta", "model"):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(est, name, 0)
    # returned arrays are copies or read-only: the snapshot cannot be changed through them
    getters = {
        "theta": lambda: est.theta, "se_theta": lambda: est.se_theta, "a": lambda: est.a, "b": lambda: est.b,
        "gamma": lambda: est.gamma, "se_a": lambda: est.se_a, "se_gamma": lambda: est.se_gamma,
        "model.a": lambda: est.model.a, "model.gamma": lambda: est.model.gamma,
    }
    before = {k: g().copy() for k, g in getters.items()}
    for g in getters.values():
        arr = g()
        try:
            arr[0] = 123.0
        except ValueError:  # read-only is fine too
            pass
    for k, g in getters.items():
        assert np.array_equal(g(), before[k]), k
    # a later update does not change an earlier snapshot
    snap = est.to_dict()
    ident.update_many(data.u[800:900], data.y[800:900])
    assert est.to_dict() == snap
    for e in (warm, est):
        d = e.to_dict()
        assert set(d) == {"n", "stage", "delay", "a", "b", "gamma", "sigma2", "error", "se_a", "se_b", "se_gamma",
                          "rejected", "projections", "resets"}
        assert d["delay"] == 1 and e.delay == 1
        text = json.dumps(d, allow_nan=False)
        assert json.loads(text) == d
    assert est.to_dict()["a"] == est.model.a.tolist() and est.to_dict()["n"] == 800


# -------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def csv_file(tmp_path_factory):
    d = generate(TRUE, 1500, 0.01, seed=21)
    path = tmp_path_factory.mktemp("online") / "run.csv"
    write_csv(path, d.u, d.y)
    return path


def test_cli_identify_online_json_and_trace(csv_file, tmp_path, capsys):
    trace = tmp_path / "trace.csv"
    rc = cli.main(["identify", str(csv_file), "--orders", "2", "2", "5", "--online", "--refine", "none", "--trace",
                   str(trace), "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    doc = json.loads(out)
    assert doc["online"] is True
    u, y = read_csv(csv_file)
    ref = paper_identifier(NA, NB, NR).update_many(u, y)
    assert {k: v for k, v in doc.items() if k != "online"} == json.loads(json.dumps(ref.to_dict()))
    lines = trace.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["n", "stage"] and "a1" in header and "gamma5" in header and "error" in header
    rows = [dict(zip(header, line.split(","))) for line in lines[1:]]
    assert len(rows) == u.size
    assert [int(r["n"]) for r in rows] == list(range(1, u.size + 1))
    assert all(len(line.split(",")) == len(header) for line in lines[1:])
    assert float(rows[-1]["a1"]) == ref.model.a[0] and rows[-1]["stage"] == ref.stage
    assert {r["stage"] for r in rows} == {"warming", "ls", "iv"}


def test_cli_identify_online_text_and_forgetting(csv_file, capsys):
    rc = cli.main(["identify", str(csv_file), "--orders", "2", "2", "5", "--online", "--forgetting", "0.999",
                   "--refine", "none"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert out.startswith("online") and "samples 1500" in out and "gamma" in out
    u, y = read_csv(csv_file)
    ref = paper_identifier(NA, NB, NR, forgetting=0.999).update_many(u, y)
    assert " ".join(f"{v: .6f}" for v in ref.model.a) in out


def test_cli_identify_online_bad_forgetting_is_a_one_line_error(csv_file, capsys):
    rc = cli.main(["identify", str(csv_file), "--orders", "2", "2", "5", "--online", "--forgetting", "1.5"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "forgetting" in err


def test_console_script_online(csv_file, tmp_path):
    trace = tmp_path / "t.csv"
    proc = subprocess.run(
        [sys.executable, "-m", "online_wiener.cli", "identify", str(csv_file), "--orders", "2", "2", "5",
         "--online", "--json", "--trace", str(trace)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["online"] is True
    assert len(trace.read_text().splitlines()) == 1501


def test_refined_snapshots_share_one_model_equal_to_their_coefficients(data):
    """In stage ``ml`` the model of a snapshot is made once per published maximiser: the
    snapshots between two publications give the same object, equal to a model built from
    their own ``a``, ``b``, ``gamma`` and delay."""
    ident = OnlineIdentifier(NA, NB, NR)  # the default: the refinement
    ident.update_many(data.u[:3000], data.y[:3000])
    models, views = [], []  # both kept alive: the ids of freed objects are reused
    for u, y in zip(data.u[3000:3200], data.y[3000:3200]):
        est = ident.update(u, y)
        assert est.stage == "ml"
        m = est.model
        ref = WienerModel(a=est.a, b=est.b, gamma=est.gamma, delay=est.delay)
        assert m.a.tolist() == ref.a.tolist() and m.b.tolist() == ref.b.tolist()
        assert m.gamma.tolist() == ref.gamma.tolist() and m.delay == ref.delay == 1
        assert not m.a.flags.writeable and not m.gamma.flags.writeable
        models.append(m)
        views.append(est._refined)
    # one object per published view, several views over 200 samples (a publication per block)
    assert 2 <= len({id(m) for m in models}) == len({id(v) for v in views})


def test_snapshots_hold_every_field_of_the_estimate_dataclass(data):
    """The identifier builds its snapshots without the dataclass constructor: every field is
    set, the snapshot stays frozen, and ``dataclasses.replace`` and ``repr`` work on it."""
    ident = OnlineIdentifier(NA, NB, NR)
    est = ident.update_many(data.u[:700], data.y[:700])
    names = {f.name for f in dataclasses.fields(Estimate)}
    assert names <= set(vars(est))
    with pytest.raises(dataclasses.FrozenInstanceError):
        est.n = 3  # type: ignore[misc]
    again = dataclasses.replace(est)
    assert same(again, est) and repr(again) == repr(est)


@pytest.mark.skipif(not rowkernels.available(), reason="the plain samples are the compiled path's")
@pytest.mark.parametrize("refine, block", [("ml", 50), (None, 50), ("ml", 2)])
def test_plain_samples_give_the_snapshot_made_in_full(data, refine, block):
    """On a plain sample (the stage settled, no block step due but phase 1 of the block step, the
    Stage II fold and the refinement's statistics, which it runs after its row) ``update`` makes one compiled call
    and the snapshot from the fields kept since the sample before: it gives the bits of
    ``update_many`` on the one sample (which never takes that way), the snapshot made in full
    (every ``to_dict`` field, ``theta``, the stage, the rows it includes, the model), through
    block steps, refinement phases, a rejected sample, a lag restart, a change of
    ``forgetting``, a freeze and a seeded auxiliary model.  With blocks of 2 rows the sample
    of the refinement's statistics completes the next block (the plain call falls back)."""
    both = [OnlineIdentifier(NA, NB, NR, refine=refine, aux_every=block) for _ in range(2)]
    for ident in both:
        ident.update_many(data.u[:3000], data.y[:3000])
    events = {3110: lambda i: i.update(math.nan, 0.0), 3200: lambda i: i.restart_lags(),
              3300: lambda i: i.set_auxiliary([-1.2, 0.4], [1.0, 0.5]), 3400: lambda i: i.freeze(),
              3450: lambda i: i.unfreeze(), 3800: lambda i: i.set_option("forgetting", 0.999)}
    ident, ref = both
    names = {f.name for f in dataclasses.fields(Estimate)}
    plain, due = 0, sorted(events)
    for i in range(3000, 4000):
        if due and i >= due[0] and (ident._plain is not None or ident.frozen):  # on a plain sample
            events[due[0]](ident)
            events[due.pop(0)](ref)
        plain += ident._plain is not None
        u, y = float(data.u[i]), float(data.y[i])
        est, want = ident.update(u, y), ref.update_many([u], [y])
        full = ident._snapshot(est._refined is not None)
        assert same(est, want) and same(est, full) and est.n == want.n, i
        assert est._m == full._m == ident._rows.m and names <= set(vars(est)), i
        assert (est.model.a.tolist(), est.model.gamma.tolist()) == (want.model.a.tolist(), want.model.gamma.tolist())
    assert plain > (150 if block == 50 else 300) and not due  # the refinement's phases and the freeze take the others


def _block_end(k: int) -> int:
    """Samples taken when the ``k``-th block (50 rows, from the sample ``max(na, nb)`` on) completes."""
    return max(NA, NB) + 50 * k


@pytest.mark.parametrize("opts", [{}, {"forgetting": 0.995}, {"instruments": "paper"}],
                         ids=["default", "forgetting", "paper"])
def test_split_block_step_round_trips_and_splits_bit_identically(data, opts):
    """The second half of a block step runs on the sample after the block, the refinement's
    preparation on the next one: a state saved between (or a call of ``update_many`` ending
    there) continues bit-identically, and per-sample ``update`` gives the same bits."""
    n = 3400
    u, y = data.u[:n], data.y[:n]
    ident = OnlineIdentifier(NA, NB, NR, **opts)  # the default: with the refinement
    full = [ident.update(ui, yi) for ui, yi in zip(u, y)]
    assert full[-1].stage == "ml"
    e = _block_end(60)
    for split in (_block_end(1), _block_end(1) + 1, e - 1, e, e + 1, e + 2):
        a = OnlineIdentifier(NA, NB, NR, **opts)
        a.update_many(u[:split], y[:split])
        b = OnlineIdentifier.from_state_dict(json.loads(json.dumps(a.state_dict(), allow_nan=False)))
        assert same(b.estimate(), full[split - 1]) and same(a.estimate(), full[split - 1]), split
        for k in (split + 1, split + 2, split + 45, n):
            ea, eb = a.update_many(u[split:k], y[split:k]), b.update_many(u[split:k], y[split:k])
            assert same(ea, full[k - 1]) and same(eb, full[k - 1]), (split, k)
            split = k


def test_snapshot_after_a_block_includes_the_block_before_its_iv_fold(data):
    """Right after the sample that completes a block the IV sums have not taken it yet (that is
    done on the next sample); the snapshot adds its rows, so it includes the same samples as
    the estimate after the fold: both agree to rounding."""
    ident = paper_identifier(NA, NB, NR)
    e = _block_end(40)
    est = ident.update_many(data.u[:e], data.y[:e])
    assert est.stage == "iv" and ident._deferred is not None and ident._deferred.Z is not None
    folded = OnlineIdentifier.from_state_dict(ident.state_dict())
    folded.freeze()  # finishes the block step without taking a sample
    assert folded._deferred is None
    after = folded.estimate()
    assert after.n == est.n and after.stage == "iv"
    np.testing.assert_allclose(after.theta, est.theta, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(after.model.gamma, est.model.gamma, rtol=1e-9, atol=1e-12)
    # and the fold did change the IV sums: the deferred rows were not in them before
    assert not np.array_equal(folded._stage1.iv.G, ident._stage1.iv.G)


def test_copies_and_pickles_continue_bit_identically(data):
    """``copy.copy``, ``copy.deepcopy`` and ``pickle`` of an identifier (mid-block, stage ``ml``,
    plain samples under way) go through its state: each copy continues with the bits of the
    original, estimates and state."""
    ident = OnlineIdentifier(NA, NB, NR)
    ident.update_many(data.u[:2990], data.y[:2990])
    for ui, yi in zip(data.u[2990:3020], data.y[2990:3020]):
        ident.update(ui, yi)
    copies = [copy.copy(ident), copy.deepcopy(ident), pickle.loads(pickle.dumps(ident))]
    for ui, yi in zip(data.u[3020:3400], data.y[3020:3400]):
        want = ident.update(ui, yi)
        for c in copies:
            assert same(c.update(ui, yi), want)
    assert want.stage == "ml"
    assert all(json.dumps(c.state_dict()) == json.dumps(ident.state_dict()) for c in copies)
