"""WienerModel: validation, the nonlinearity and its inverse, stability, JSON, MSE index (53)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from online_wiener import WienerModel, mse_index
from online_wiener.errors import ModelError, NotMonotoneError, OutOfRangeError
from online_wiener.model import is_stable, stabilize
from online_wiener.systems import paper_system

PAPER_A = [-1.6253, 0.6592]
PAPER_B = [0.3631, -0.3160]


def smooth_model(**kw) -> WienerModel:
    """g(y) = 0.1 + y + 0.2 y^2 + 0.1 y^3: g'(y) >= 0.86 everywhere (well conditioned inverse)."""
    return WienerModel(a=[-0.5], b=[1.0], gamma=[0.1, 1.0, 0.2, 0.1], **kw)


def hump_model(**kw) -> WienerModel:
    """g(y) = y - y^2: increasing below 1/2, decreasing above."""
    return WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0, -1.0], **kw)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        (dict(a=[], b=[1.0], gamma=[0.0, 1.0]), "na must be >= 1"),
        (dict(a=[0.5], b=[], gamma=[0.0, 1.0]), "nb must be >= 1"),
        (dict(a=[0.5], b=[1.0], gamma=[0.0]), "r must be >= 1"),
        (dict(a=[0.5], b=[1.0], gamma=[]), "r must be >= 1"),
        (dict(a=[0.5], b=[1.0], gamma=[0.0, 0.9]), "gamma[1] must be 1"),
        (dict(a=[0.5], b=[1.0], gamma=[0.0, 1.0 + 1e-15]), "gamma[1] must be 1"),
        (dict(a=[float("nan")], b=[1.0], gamma=[0.0, 1.0]), "a contains a non-finite"),
        (dict(a=[0.5], b=[float("inf")], gamma=[0.0, 1.0]), "b contains a non-finite"),
        (dict(a=[0.5], b=[1.0], gamma=[0.0, 1.0, float("-inf")]), "gamma contains a non-finite"),
        (dict(a=["x"], b=[1.0], gamma=[0.0, 1.0]), "a must be a sequence of numbers"),
        (dict(a=[0.5], b=[1.0], gamma=[0.0, 1.0], y_range=(1.0, 0.0)), "y_range"),
        (dict(a=[0.5], b=[1.0], gamma=[0.0, 1.0], y_range=(float("nan"), 1.0)), "y_range"),
    ],
)
def test_invalid_model_raises_model_error(kwargs, fragment):
    with pytest.raises(ModelError) as info:
        WienerModel(**kwargs)
    assert fragment in str(info.value)


def test_error_hierarchy():
    assert issubclass(NotMonotoneError, ModelError)
    assert issubclass(OutOfRangeError, ModelError)
    assert issubclass(ModelError, ValueError)


def test_model_is_immutable():
    m = paper_system()
    with pytest.raises(ValueError):
        m.a[0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.a = np.zeros(2)  # type: ignore[misc]
    src = [-0.5]
    m2 = WienerModel(a=src, b=[1.0], gamma=[0.0, 1.0])
    src[0] = 0.7
    assert m2.a.tolist() == [-0.5]


def test_orders_and_paper_system():
    m = paper_system()
    assert m.orders == (2, 2, 5)
    assert (m.na, m.nb, m.r) == (2, 2, 5)
    assert m.a.tolist() == PAPER_A
    assert m.b.tolist() == PAPER_B  # (49), not Table 1's misprint 0.3168
    # (51) is 0.2 (y - 1)^5
    y = np.linspace(-1.0, 3.0, 41)
    np.testing.assert_allclose(m.g(y), 0.2 * (y - 1.0) ** 5, atol=1e-13)
    np.testing.assert_allclose(m.g_prime(y), (y - 1.0) ** 4, atol=1e-12)


# ------------------------------------------------------------------ JSON
@pytest.mark.parametrize(
    "model",
    [
        paper_system(),
        WienerModel(a=[-1.7, 1.05, -0.225], b=[0.08, -0.02], gamma=[0.05, 1.0, 0.3, -0.2], y_range=(-0.85, 1.85)),
        WienerModel(a=[0.1 + 1e-17], b=[np.pi], gamma=[1.0 / 3.0, 1.0]),
    ],
)
def test_json_round_trip_is_exact(model):
    text = json.dumps(model.to_dict(), allow_nan=False)
    d = json.loads(text)
    assert d["na"] == model.na and d["nb"] == model.nb and d["r"] == model.r
    assert len(d["a"]) == model.na and len(d["b"]) == model.nb and len(d["gamma"]) == model.r + 1
    back = WienerModel.from_dict(d)
    assert back == model
    assert back.a.tobytes() == model.a.tobytes()
    assert back.gamma.tobytes() == model.gamma.tobytes()
    assert back.y_range == model.y_range
    assert hash(back) == hash(model)


def test_json_shape_of_the_paper_system():
    d = paper_system().to_dict()
    assert d == {"na": 2, "nb": 2, "r": 5, "delay": 1, "a": PAPER_A, "b": PAPER_B,
                 "gamma": [-0.2, 1.0, -2.0, 2.0, -1.0, 0.2]}


def test_from_dict_accepts_extra_keys_and_checks_orders():
    d = {**paper_system().to_dict(), "method": "2siv", "sigma2": 1e-4}
    assert WienerModel.from_dict(d) == paper_system()
    with pytest.raises(ModelError, match="na=3"):
        WienerModel.from_dict({**paper_system().to_dict(), "na": 3})
    with pytest.raises(ModelError, match="'gamma'"):
        WienerModel.from_dict({"a": [0.5], "b": [1.0]})
    with pytest.raises(ModelError, match="gamma\\[1\\]"):
        WienerModel.from_dict({"a": [0.5], "b": [1.0], "gamma": [0.0, 2.0]})
    with pytest.raises(ModelError):
        WienerModel.from_dict({"a": [None], "b": [1.0], "gamma": [0.0, 1.0]})


def test_equality_is_by_value():
    assert paper_system() == paper_system()
    assert paper_system() != WienerModel(a=PAPER_A, b=PAPER_B, gamma=[-0.2, 1.0, -2.0, 2.0, -1.0, 0.21])
    assert smooth_model() != smooth_model(y_range=(-1.0, 1.0))


# ------------------------------------------------------------------ f = g^-1
def test_f_inverts_g_well_conditioned():
    m = smooth_model()
    y = np.linspace(-3.0, 3.0, 2001)
    back = m.f(m.g(y))
    # |g'| >= 0.86 here, so the only error is the rounding of g: a few 1e-16 * |g|.
    np.testing.assert_allclose(back, y, rtol=0, atol=1e-13)
    v = np.linspace(float(m.g(-3.0)), float(m.g(3.0)), 2001)
    np.testing.assert_allclose(m.g(m.f(v)), v, rtol=0, atol=1e-13)


def test_f_inverts_the_paper_g_on_the_data_interval():
    m = paper_system()
    y = np.linspace(-0.5, 2.5, 3001)
    back = m.f(m.g(y))
    # g' = (y - 1)^4 vanishes at 1: away from it f(g(y)) == y to rounding ...
    far = np.abs(y - 1.0) > 0.2
    np.testing.assert_allclose(back[far], y[far], rtol=0, atol=1e-12)
    # ... and near it the result is as good as g can be evaluated (|dg| ~ 1e-16 => |dy| ~ 2.6e-4).
    np.testing.assert_allclose(back, y, rtol=0, atol=1e-3)
    np.testing.assert_allclose(m.g(back), m.g(y), rtol=0, atol=1e-14)
    # and g(f(v)) == v everywhere: f is exact in the direction it is used for simulation.
    v = np.linspace(-1.5, 1.5, 3001)
    np.testing.assert_allclose(m.g(m.f(v)), v, rtol=0, atol=1e-14)
    # the explicit inverse (50), y = (5 v)^(1/5) + 1, except at v = 0 where g, evaluated from
    # its monomial coefficients, is only known to ~1e-16 and f(0) is any y with |y - 1| < 1e-3
    explicit = np.sign(v) * np.abs(5 * v) ** 0.2 + 1.0
    off = np.abs(v) > 1e-9
    np.testing.assert_allclose(m.f(v[off]), explicit[off], rtol=0, atol=1e-8)
    assert abs(float(m.f(0.0)) - 1.0) < 1e-3


def test_f_on_a_decreasing_branch_and_scalars():
    m = hump_model(y_range=(0.6, 3.0))  # g decreasing on [0.6, 3]
    y = np.linspace(0.6, 3.0, 101)
    np.testing.assert_allclose(m.f(m.g(y)), y, rtol=0, atol=1e-12)
    s = m.f(float(m.g(2.0)))
    assert np.ndim(s) == 0 and abs(float(s) - 2.0) < 1e-12
    inc = hump_model(y_range=(-2.0, 0.4))
    np.testing.assert_allclose(inc.f(inc.g(y - 2.6)), y - 2.6, rtol=0, atol=1e-12)


@pytest.mark.parametrize("make", [paper_system, smooth_model, lambda: hump_model(y_range=(0.6, 3.0)),
                                  lambda: hump_model(y_range=(-0.5, 0.4))])
def test_f_of_a_few_values_is_the_vectorised_bisection(make):
    """Up to eight values are inverted one by one in Python floats (a simulator's sample):
    the bits of the vectorised bisection of the same values among many, with ``clip`` and a
    cap on the halvings too."""
    m = make()
    rng = np.random.default_rng(5)
    lo, hi = m.y_range if m.y_range is not None else (-3.0, 3.0)
    vals = m.g(rng.uniform(lo, hi, 40))
    vals[:3] = m.g(np.array([lo, hi, 0.5 * (lo + hi)]))
    many = m.f(np.concatenate((vals, vals)))  # more than eight: the vectorised loop
    for k in (1, 2, 5, 8):
        for i in range(0, 40, k):
            few = vals[i:i + k]
            assert m.f(few).tolist() == many[i:i + few.size].tolist()
    assert m.f(float(vals[7])) == many[7] and np.ndim(m.f(float(vals[7]))) == 0
    assert m.f(vals[:4], iterations=20).tolist() == m.f(np.concatenate((vals[:4], vals)), iterations=20)[:4].tolist()
    if m.y_range is not None:
        wide = np.concatenate((vals[:3], [vals.max() + 1.0, vals.min() - 1.0]))
        assert m.f(wide, clip=True).tolist() == m.f(np.concatenate((wide, vals)), clip=True)[:5].tolist()


def test_f_keeps_the_shape():
    m = smooth_model()
    v = np.linspace(-1, 1, 12).reshape(3, 4)
    assert m.f(v).shape == (3, 4)


def test_is_monotone():
    h = hump_model()
    assert h.is_monotone(-1.0, 0.4)
    assert h.is_monotone(0.6, 2.0)  # strictly decreasing counts
    assert not h.is_monotone(-1.0, 1.0)
    assert not h.is_monotone(0.4, 0.6)
    # the paper's g has g' = (y - 1)^4 with a 4-fold root: still strictly monotone
    assert paper_system().is_monotone(-10.0, 10.0)
    # a cubic with a pair of close real critical points
    c = WienerModel(a=[-0.5], b=[1.0], gamma=[0.0, 1.0, 0.0, -1.0 / 3.0])  # g' = 1 - y^2
    assert c.is_monotone(-0.99, 0.99)
    assert not c.is_monotone(-0.5, 1.01)
    assert not c.is_monotone(-1.01, 0.5)
    with pytest.raises(ModelError):
        h.is_monotone(1.0, 1.0)


def test_f_raises_not_monotone():
    h = hump_model()
    # no y_range: the smallest bracket [-1, 1] already contains the maximum of g
    with pytest.raises(NotMonotoneError, match="y_range"):
        h.f(0.1)
    with pytest.raises(NotMonotoneError):
        hump_model(y_range=(-1.0, 1.0)).f(0.1)
    with pytest.raises(NotMonotoneError):
        hump_model(y_range=(-1.0, 1.0)).f(0.1, clip=True)


def test_f_raises_out_of_range_and_clips():
    m = hump_model(y_range=(-0.5, 0.4))  # g([-0.5, 0.4]) = [-0.75, 0.24]
    with pytest.raises(OutOfRangeError, match="0.3"):
        m.f(0.3)
    with pytest.raises(OutOfRangeError):
        m.f([0.0, -0.8])
    with pytest.raises(OutOfRangeError, match="non-finite"):
        m.f([0.0, float("nan")])
    with pytest.raises(OutOfRangeError, match="non-finite"):
        m.f(float("inf"), clip=True)
    got = m.f([0.3, -0.8, 0.0, float(m.g(0.25))], clip=True)
    np.testing.assert_allclose(got, [0.4, -0.5, 0.0, 0.25], rtol=0, atol=1e-12)
    # the ends of the interval themselves are inside
    np.testing.assert_allclose(m.f([m.g(-0.5), m.g(0.4)]), [-0.5, 0.4], atol=1e-12)


def test_f_without_y_range_grows_the_bracket():
    m = smooth_model()
    y = np.array([-40.0, 37.5, 100.0])
    np.testing.assert_allclose(m.f(m.g(y)), y, rtol=1e-14)


# ------------------------------------------------------------------ stability
def test_is_stable():
    assert is_stable(PAPER_A)
    assert is_stable([0.9])
    assert not is_stable([-1.0])
    assert not is_stable([-2.1, 1.0])
    assert not is_stable([0.0, -1.0])  # roots +-1 on the circle
    assert not is_stable([float("nan"), 0.1])
    a3 = np.real(np.poly([0.5, 0.6 + 0.3j, 0.6 - 0.3j]))[1:]
    assert is_stable(a3)
    assert not is_stable(np.real(np.poly([0.5, 1.01, 0.2]))[1:])
    assert is_stable([-1.6, 0.64], rho=0.81) and not is_stable([-1.6, 0.64], rho=0.79)


def test_stabilize_reflects_unstable_roots():
    a, changed = stabilize([-2.5, 1.0])  # roots 2 and 0.5
    assert changed and is_stable(a)
    np.testing.assert_allclose(np.sort(np.abs(np.roots(np.r_[1.0, a]))), [0.5, 0.5], atol=1e-12)
    # reflection keeps the shape of |A(e^jw)|: the ratio is constant over frequency
    w = np.linspace(0.01, np.pi, 50)
    z = np.exp(-1j * w)
    ratio = np.abs(1 + a[0] * z + a[1] * z**2) / np.abs(1 - 2.5 * z + z**2)
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-10)


@pytest.mark.parametrize(
    "a",
    [
        [-2.0, 1.0],  # double root on the unit circle
        [1.2],
        list(np.real(np.poly([0.5, 1.3, -0.2]))[1:]),
        list(np.real(np.poly([0.9, 1.1 + 0.5j, 1.1 - 0.5j]))[1:]),
    ],
)
def test_stabilize_makes_unstable_stable(a):
    assert not is_stable(a)
    new, changed = stabilize(a, rho=0.999)
    assert changed
    assert new.shape == np.shape(a)
    assert np.all(np.isfinite(new))
    assert is_stable(new)
    # all roots at radius <= rho, up to the conditioning of a double root (~sqrt(eps))
    assert np.max(np.abs(np.roots(np.r_[1.0, new]))) <= 0.999 + 1e-6


def test_stabilize_leaves_stable_alone_and_handles_nan():
    a, changed = stabilize(PAPER_A)
    assert not changed and a.tolist() == PAPER_A
    z, changed = stabilize([float("nan"), 0.2])
    assert changed and z.tolist() == [0.0, 0.0]


# ------------------------------------------------------------------ dynamics
def test_linear_output_matches_difference_equation():
    m = paper_system()
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, 300)
    e = 0.01 * rng.standard_normal(300)
    v = m.linear_output(u, e)
    ref = np.zeros(300)
    for i in range(300):
        acc = e[i]
        for k, ak in enumerate(PAPER_A, start=1):
            acc -= ak * (ref[i - k] if i - k >= 0 else 0.0)
        for k, bk in enumerate(PAPER_B, start=1):
            acc += bk * (u[i - k] if i - k >= 0 else 0.0)
        ref[i] = acc
    np.testing.assert_allclose(v, ref, rtol=0, atol=1e-14)
    np.testing.assert_allclose(m.g(m.simulate(u, e)), v, atol=1e-13)


def test_linear_output_refuses_unstable_a():
    m = WienerModel(a=[-2.5, 1.0], b=[1.0], gamma=[0.0, 1.0])
    with pytest.raises(ModelError, match="unstable"):
        m.linear_output(np.ones(10))
    with pytest.raises(ModelError, match="unstable"):
        m.simulate(np.ones(10))


def test_predict_is_exact_on_noise_free_data():
    m = WienerModel(a=[-1.2, 0.5], b=[0.4, 0.2], gamma=[0.1, 1.0, 0.2, 0.1])
    u = np.random.default_rng(0).uniform(-1, 1, 500)
    y = m.simulate(u)
    np.testing.assert_allclose(m.predict(u, y), y, rtol=0, atol=1e-12)
    # a wrong model predicts worse
    wrong = WienerModel(a=[-1.1, 0.5], b=[0.4, 0.2], gamma=[0.1, 1.0, 0.2, 0.1])
    assert np.max(np.abs(wrong.predict(u, y) - y)) > 1e-3
    with pytest.raises(ModelError):
        m.predict(u, y[:-1])


# ------------------------------------------------------------------ MSE (53)
def test_mse_index_is_eq_53():
    t = paper_system()
    g = t.gamma.copy()
    g[[0, 2, 3, 4, 5]] += [0.1, -0.2, 0.0, 0.3, -0.4]
    e = WienerModel(a=[0.0, 0.0], b=[1.0, 1.0], gamma=g)  # the linear part does not enter (53)
    expect = (0.1**2 + 0.2**2 + 0.0 + 0.3**2 + 0.4**2) / 5.0
    assert mse_index(e, t) == pytest.approx(expect, rel=1e-12)
    assert mse_index(t, t) == 0.0
    with pytest.raises(ModelError):
        mse_index(smooth_model(), t)
