"""The compiled kernels of the refinement (online_wiener.kernels) against the numpy reference
(online_wiener.likelihood), the choice of the kernel and its record in the numeric platform."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from online_wiener import kernels
from online_wiener.comparison import DEFAULT_RTOL
from online_wiener.likelihood import point_powers, stats_loglik, stats_newton
from online_wiener.numeric_platform import numeric_platform
from online_wiener.recursive import OnlineIdentifier
from online_wiener.systems import generate, paper_system

pytest.importorskip("numba")

NA, NB, NR = 2, 2, 5


@pytest.fixture(scope="module")
def refiner_state():
    """Statistics and histogram points of a refinement after 4000 samples."""
    d = generate(paper_system(), 4000, 0.025, seed=3)
    ident = OnlineIdentifier(NA, NB, NR)
    ident.update_many(d.u, d.y)
    ref = ident._refiner
    ybar, n = ref.hist.points(NR)
    return ref.phi.copy(), ref.S, ref.Nw, ybar, n


def _points(rng, phi):
    """The iterate, and points around it at distances from 1e-6 to 1e-2."""
    yield phi
    for scale in (1e-6, 1e-5, 1e-4, 1e-3, 1e-2):
        yield phi + scale * rng.standard_normal(phi.size)


def test_compiled_newton_quantities_agree_with_the_reference(refiner_state):
    phi, S, Nw, ybar, n = refiner_state
    k = kernels.compiled()
    ll, newton = k.loglik, k.newton
    rng = np.random.default_rng(0)
    for p in _points(rng, phi):
        ref_grad, ref_H, ref_Hn = stats_newton(p, S, Nw, ybar, n, NA, NB, NR)
        grad, H, Hn = newton(p, S, Nw, ybar, n, NA, NB, NR)
        # H and Hn: relative to their largest entry; grad: the score is near zero at the
        # maximiser, so against the scale of its terms (the information times a step of 1e-9)
        for got, want in ((H, ref_H), (Hn, ref_Hn)):
            assert np.max(np.abs(got - want)) <= 1e-8 * np.max(np.abs(want))
        assert np.max(np.abs(grad - ref_grad)) <= 1e-9 * np.max(np.abs(ref_H))
        want = stats_loglik(p, S, Nw, ybar, n, NA, NB, NR)
        got = ll(p, S, Nw, ybar, n, NA, NB, NR)
        if want is None:  # g' <= 0 at a point
            assert np.isnan(got)
        else:
            assert abs(got - want) <= 1e-12 * abs(want) + 1e-6


def test_compiled_loglik_is_nan_where_the_reference_is_none(refiner_state):
    phi, S, Nw, ybar, n = refiner_state
    ll = kernels.compiled().loglik
    bad = phi.copy()
    bad[NA + NB + 1] = -1e3  # gamma_2 so large that g' < 0 at some data point
    assert stats_loglik(bad, S, Nw, ybar, n, NA, NB, NR) is None
    assert np.isnan(ll(bad, S, Nw, ybar, n, NA, NB, NR))
    zero = np.zeros_like(S)  # w^T S w = 0
    assert stats_loglik(phi, zero, Nw, ybar, n, NA, NB, NR) is None
    assert np.isnan(ll(phi, zero, Nw, ybar, n, NA, NB, NR))


def test_compiled_kernels_are_exact_on_a_hand_computed_case():
    """na = nb = 1, r = 2, one point: every entry follows from the formulas by hand."""
    na, nb, r = 1, 1, 2
    p = np.array([-0.5, 2.0, 0.1, 0.3])  # a1, b1, gamma_0, gamma_2
    D = (na + 1) * (r + 1) + nb
    S = np.eye(D)
    Yp = point_powers(np.array([1.0]), r)  # [1, 1]
    n = np.array([2.0])
    ll, newton = kernels.compiled().loglik, kernels.compiled().newton
    w = np.array([0.1, 1.0, 0.3, -0.05, -0.5, -0.15, -2.0])  # w_of, see its docstring
    Q = float(w @ w)
    gp = 1.0 + 2 * 0.3  # g'(1)
    assert ll(p, S, 7.0, Yp, n, na, nb, r) == pytest.approx(-3.5 * np.log(Q / 7.0) + 2.0 * np.log(gp), rel=1e-15)
    grad, H, Hn = newton(p, S, 7.0, Yp, n, na, nb, r)
    ref = stats_newton(p, S, 7.0, Yp, n, na, nb, r)
    for got, want in zip((grad, H, Hn), ref):
        np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)


def test_compiled_newton_steps_follow_the_reference_steps():
    """The refinement's Newton steps (gradient, Hessian, the compiled Cholesky solve against the
    reference's eigen-solve, the step cut at the monotonicity boundary, halvings), phase by
    phase with the compiled kernels and with the numpy reference from the same states: the same
    phases, decrements and iterates, to rounding."""
    d = generate(paper_system(), 3000, 0.025, seed=4)
    ident = OnlineIdentifier(NA, NB, NR)
    ident.update_many(d.u[:2952], d.y[:2952])  # the block ending at sample 2952 is due
    ident.update_many(d.u[2952:2954], d.y[2952:2954])  # its fold and its preparation
    fast = ident._refiner
    assert fast._compiled is not None and fast.pending and fast.steps == 1
    ref = copy.deepcopy(fast)
    ref._compiled = None
    start = fast.phi.copy()
    far = start.copy()
    far[NA + NB + 1 :] *= 0.3  # a start far from the maximum: steps cut at the boundary
    for phi0, phases in ((far, 16), (start, 30)):
        for r in (fast, ref):
            r.phi, r._accepted, r._cands, r._line = phi0.copy(), None, [], None
            r.steps, r.status, r.phase = 0, "iterating", "solve"
        for _ in range(phases):
            fast.step()
            ref.step()
            assert (fast.phase, fast.status) == (ref.phase, ref.status)
            if ref.status == "failed":
                break
            np.testing.assert_allclose(fast.phi, ref.phi, rtol=1e-8, atol=1e-10)
            if ref._line is not None:
                d_fast, d_ref = fast._line[2], ref._line[2]
                assert abs(d_fast - d_ref) <= 1e-6 * abs(d_ref) + 1e-12
                # the step against its largest entry (the solves' rounding, amplified by the
                # condition of the Hessian, reaches its small entries) and, near the maximum,
                # the iterates' tolerance (the score there is rounding)
                assert np.max(np.abs(fast._line[0] - ref._line[0])) <= 1e-6 * np.max(np.abs(ref._line[0])) + 1e-10
        if phi0 is far:
            assert not np.array_equal(far, ref.phi)
    assert ref.status == fast.status == "converged"  # from the iterate, within 30 phases


def _run(kernel: str, code: str) -> dict:
    env = {**os.environ, kernels.ENV: kernel}
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True,
                         timeout=120).stdout
    return json.loads(out)


_IDENTIFY = """
import json
from online_wiener import kernels
from online_wiener.numeric_platform import numeric_platform
from online_wiener.recursive import OnlineIdentifier
from online_wiener.systems import generate, paper_system
d = generate(paper_system(), 6000, 0.025, seed=5)
ident = OnlineIdentifier(2, 2, 5)
out = []
for k in range(0, 6000, 500):
    out.append(ident.update_many(d.u[k:k + 500], d.y[k:k + 500]).to_dict())
print(json.dumps({"kernel": kernels.name(), "platform": numeric_platform()["kernel"], "estimates": out}))
"""


def test_the_kernel_is_chosen_automatically_recorded_and_within_the_replay_tolerance():
    """With numba the compiled kernel is used and named in the numeric platform; with
    ONLINE_WIENER_KERNEL=numpy the reference; the estimates of the two agree within the
    replay tolerance (relative to the standard error, as the comparison rule scales them)."""
    here = numeric_platform()["kernel"]
    assert here == kernels.name()
    fast, ref = _run("", _IDENTIFY), _run("numpy", _IDENTIFY)
    assert fast["kernel"] == fast["platform"] and fast["kernel"].startswith("numba ")
    assert ref["kernel"] == ref["platform"] == "numpy"
    for a, b in zip(fast["estimates"], ref["estimates"]):
        assert a["stage"] == b["stage"] and a["n"] == b["n"]
        if a["stage"] != "ml":
            continue
        for key, se in (("a", "se_a"), ("b", "se_b"), ("gamma", "se_gamma")):
            for x, y, s in zip(a[key], b[key], b[se]):
                assert abs(x - y) <= DEFAULT_RTOL * max(abs(y), s)
    assert fast["estimates"][-1]["stage"] == "ml"
