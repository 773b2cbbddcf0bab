"""The input delay of the online identifier (``OnlineIdentifier(na, nb, r, delay=nk)``).

MATLAB convention ``B(q) = b_1 q^-nk + .. + b_nb q^-(nk+nb-1)``; ``nk = 1`` is the paper.  The
data are simulated here by the difference equation written out with the delay (independent of
the identifier's lag buffers and row builder).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from online_wiener import OnlineIdentifier
from online_wiener.errors import ConfigError
from online_wiener.systems import paper_system

TRUE = paper_system()


def simulate(nk: int, n: int, seed: int, sigma: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``A(q) s_i = B(q) u_i + eps_i`` with ``B`` delayed by ``nk``, ``y_i = f(s_i)``."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, n)
    eps = sigma * rng.standard_normal(n)
    a, b = TRUE.a, TRUE.b
    s = np.zeros(n)
    for i in range(n):
        acc = eps[i]
        for m in range(1, b.size + 1):
            j = i - nk - m + 1
            if j >= 0:
                acc += b[m - 1] * u[j]
        for m in range(1, a.size + 1):
            if i - m >= 0:
                acc -= a[m - 1] * s[i - m]
        s[i] = acc
    return u, TRUE.f(s)


@pytest.fixture(scope="module", params=[0, 2, 5], ids=lambda nk: f"nk={nk}")
def noise_free(request):
    return request.param, simulate(request.param, 6000, seed=1)


def test_noise_free_paper_estimator_recovers_the_truth_with_the_delay(noise_free):
    nk, (u, y) = noise_free
    est = OnlineIdentifier(2, 2, 5, delay=nk, refine=None, p0=1e12, iv_start=0, iv_settle=0).update_many(u, y)
    assert est.stage == "iv" and est.delay == nk and est.to_dict()["delay"] == nk
    for got, want in ((est.a, TRUE.a), (est.b, TRUE.b), (est.gamma, TRUE.gamma)):
        assert np.max(np.abs(got - want)) < 1e-6


def test_noise_free_default_refinement_recovers_the_truth_with_the_delay(noise_free):
    nk, (u, y) = noise_free
    est = OnlineIdentifier(2, 2, 5, delay=nk).update_many(u, y)
    assert est.stage == "ml"
    for got, want in ((est.a, TRUE.a), (est.b, TRUE.b), (est.gamma, TRUE.gamma)):
        assert np.max(np.abs(got - want)) < 1e-4


def test_a_wrong_delay_does_not_fit(noise_free):
    nk, (u, y) = noise_free
    wrong = OnlineIdentifier(2, 2, 5, delay=nk + 1, refine=None).update_many(u, y)
    assert np.max(np.abs(wrong.b - TRUE.b)) > 0.1


@pytest.mark.parametrize("nk", [0, 3])
def test_delay_keeps_update_update_many_and_state_bit_identical(nk):
    u, y = simulate(nk, 1500, seed=4, sigma=0.02)
    one = OnlineIdentifier(2, 2, 3, delay=nk)
    for ui, yi in zip(u[:700].tolist(), y[:700].tolist()):
        e1 = one.update(ui, yi)
    many = OnlineIdentifier(2, 2, 3, delay=nk)
    e2 = many.update_many(u[:333], y[:333])
    e2 = many.update_many(u[333:700], y[333:700])
    assert e1.to_dict() == e2.to_dict()
    state = json.loads(json.dumps(one.state_dict(), allow_nan=False))
    assert state["options"]["delay"] == nk and len(state["lags"]["u"]) == nk + 2 - 1
    restored = OnlineIdentifier.from_state_dict(state)
    assert restored.update_many(u[700:], y[700:]).to_dict() == one.update_many(u[700:], y[700:]).to_dict()


@pytest.mark.parametrize("bad", [-1, 1.5, True, "1", None])
def test_bad_delay_is_a_config_error(bad):
    with pytest.raises(ConfigError):
        OnlineIdentifier(2, 2, 3, delay=bad)
