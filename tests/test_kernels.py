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
from online_wiener.likelihood import point_powers, stats_information, stats_loglik, stats_newton
from online_wiener.linalg import solve_psd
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
    ident = OnlineIdentifier(NA, NB, NR, aux_every=50)  # the samples below are those of blocks of 50
    # the block ending at sample 2052 is due (the statistics hold fewer than 40 blocks: every
    # block starts iterations, from the maximiser of the block before)
    ident.update_many(d.u[:2052], d.y[:2052])
    ident.update_many(d.u[2052:2055], d.y[2052:2055])  # its folds, the statistics and their preparation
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


def test_compiled_and_reference_refinements_agree_on_a_short_run():
    """Two identifiers on the same 5000 samples, one refining with the compiled kernels and one
    with the numpy reference: the same stage on every sample, and refined estimates within
    1e-6 of their standard errors (measured: 1e-8), the standard errors within 1e-8 relative
    (measured: 3e-10)."""
    d = generate(paper_system(), 5000, 0.025, seed=7)
    fast, ref = OnlineIdentifier(NA, NB, NR), OnlineIdentifier(NA, NB, NR)
    ref._refiner._compiled = None
    assert fast._refiner._compiled is not None
    refined = 0
    for u, y in zip(d.u, d.y):
        a, b = fast.update(u, y), ref.update(u, y)
        assert a.stage == b.stage
        if a.stage != "ml":
            continue
        refined += 1
        for key, se in (("a", "se_a"), ("b", "se_b"), ("gamma", "se_gamma")):
            s = getattr(b, se)
            assert np.all(np.abs(getattr(a, key) - getattr(b, key)) <= 1e-6 * s)
            assert np.all(np.abs(getattr(a, se) - s) <= 1e-8 * s)
    assert refined > 4000


def test_compiled_pull_towards_identity_follows_the_reference():
    """The bisection that scales ``gamma_2..r`` towards ``g(y) = y`` where new data fall at
    ``g' <= 0`` (sample 457 of these data), compiled and with the reference, from the same
    state: the same phases and a scaled iterate within 1e-9 (the validity tests of the two
    differ at the boundary by the rounding of ``g'``); it is valid, the unscaled one is not."""
    d = generate(paper_system(), 30000, 0.01, seed=2)
    ident = OnlineIdentifier(NA, NB, NR, aux_every=50)  # sample 457 is that of blocks of 50
    ident.update_many(d.u[:457], d.y[:457])
    fast = ident._refiner
    assert fast.phase == "identity" and fast._toward[3] == 0
    ref = copy.deepcopy(fast)
    ref._compiled = None
    start = fast._toward[0]
    while fast.phase == "identity":
        fast.step()
        ref.step()
        assert (fast.phase, fast.status) == (ref.phase, ref.status)
    assert fast.status == "iterating" and fast.phase == "solve"
    np.testing.assert_allclose(fast.phi, ref.phi, rtol=1e-9, atol=1e-12)
    k = NA + NB + 1
    scale = fast.phi[k:] / start[k:]
    assert np.allclose(scale, scale[0]) and 0.0 < scale[0] < 1.0
    assert fast.loglik(fast.phi) is not None and fast.loglik(start) is None


def test_compiled_points_match_the_reference_bit_for_bit():
    d = generate(paper_system(), 4000, 0.025, seed=3)
    ident = OnlineIdentifier(NA, NB, NR)
    ident.update_many(d.u, d.y)
    hist = ident._refiner.hist
    hist._pts = None
    want = hist.points(NR)
    hist._pts = None
    got = hist.points(NR, kernels.compiled())
    assert all(np.array_equal(g, w) for g, w in zip(got, want))
    assert got[0].shape[0] == int((hist.n > 0).sum()) + hist.GRID


def test_compiled_fold_matches_the_reference():
    """The statistics fold of a block: ``S`` within rounding of the numpy products, the
    histogram counts and sums to the bit (the same sums as numpy.bincount), outputs outside
    the bins reported, with or without weights."""
    d = generate(paper_system(), 4000, 0.025, seed=3)
    ident = OnlineIdentifier(NA, NB, NR)
    ident.update_many(d.u, d.y)
    ref = copy.deepcopy(ident._refiner)
    ref._compiled = None
    X, Y = ident._rows.X[:40].copy(), d.y[3000:3040].copy()
    k = kernels.compiled()
    for w in (None, 0.999 ** np.arange(40.0)[::-1]):
        h = ref.hist
        wt = np.ones(Y.size) if w is None else w
        S, Nw, inside, hn, hs = k.fold(X, Y, wt, 0.9, ref.S, ref.Nw, h.n, h.s, h.origin, h.delta, NA, NB, NR)
        V = ref._statistic_rows(X, Y)
        want_S = 0.9 * ref.S + (V * wt[:, None]).T @ V
        assert np.max(np.abs(S - want_S)) <= 1e-13 * np.max(np.abs(want_S))
        assert Nw == pytest.approx(0.9 * ref.Nw + wt.sum(), rel=1e-15)
        assert inside
        want = copy.deepcopy(h)
        want.add(Y, 0.9, w)
        assert np.array_equal(hn, want.n) and np.array_equal(hs, want.s)
    far = Y + 1e3 * h.delta * h.BINS
    assert not k.fold(X, far, wt, 0.9, ref.S, ref.Nw, h.n, h.s, h.origin, h.delta, NA, NB, NR)[2]


def test_fold_from_the_block_sums_is_the_fold_of_the_rows():
    """The statistics fold from a block's weighted sums (``X^T X``, ``X^T Y``, ``Y^T Y`` the
    per-sample path kept): without forgetting the bits of the fold of the rows (each entry the
    same products summed over the rows in order), with forgetting (the sums' recursive weights)
    within rounding of it; the histogram the same."""
    from online_wiener.online import rowkernels

    d = generate(paper_system(), 4000, 0.025, seed=3)
    ident = OnlineIdentifier(NA, NB, NR)
    ident.update_many(d.u, d.y)
    ref = ident._refiner
    m = 40
    probe = OnlineIdentifier(NA, NB, NR, aux_every=m, iv_start=0)
    for u, y in zip(d.u, d.y):  # to the end of the first block of the IV phase: its rows and sums, kept
        probe.update(u, y)
        dfr = probe._deferred
        if dfr is not None and dfr.Z is not None:
            break
    assert dfr.sums is not None and dfr.Y.size == m
    X, Y, sums = dfr.X, dfr.Y, dfr.sums
    k = kernels.compiled()
    h = ref.hist
    off = rowkernels.sum_offsets(X.shape[1], dfr.Q2.shape[1], NR)
    assert (sums.XY, sums.YY) == off[1:3]
    wt = np.ones(m)
    got = k.fold_sums(sums.acc, sums.XY, sums.YY, X.shape[1], Y, wt, 0.9, ref.S, ref.Nw, h.n, h.s, h.origin, h.delta,
                      NA, NB, NR)
    want = k.fold(X, Y, wt, 0.9, ref.S, ref.Nw, h.n, h.s, h.origin, h.delta, NA, NB, NR)
    assert np.array_equal(got[0], want[0]) and got[1] == want[1] and got[2] == want[2]
    assert np.array_equal(got[3], want[3]) and np.array_equal(got[4], want[4])
    # with forgetting: the sums of the same rows with lambda = 0.99, against the fold's weights
    lam = 0.99
    acc = probe._rows.sums_of(X, dfr.Z, Y, dfr.Q2, dfr.Z2, m, lam, True).acc
    wt = lam ** np.arange(m - 1, -1, -1.0)
    got = k.fold_sums(acc, sums.XY, sums.YY, X.shape[1], Y, wt, lam**m, ref.S, ref.Nw, h.n, h.s, h.origin, h.delta,
                      NA, NB, NR)
    want = k.fold(X, Y, wt, lam**m, ref.S, ref.Nw, h.n, h.s, h.origin, h.delta, NA, NB, NR)
    assert np.max(np.abs(got[0] - want[0])) <= 1e-13 * np.max(np.abs(want[0]))
    assert got[1] == pytest.approx(want[1], rel=1e-14)
    assert np.array_equal(got[3], want[3]) and np.array_equal(got[4], want[4])


@pytest.mark.parametrize("r", [2, 3, 4, 5])
def test_register_paths_give_the_bits_of_the_general_loops(r):
    """For ``r <= 5`` the log-Jacobian's gradient and information (:func:`kernels._kappa_sums`)
    and the step's cut (:func:`kernels._cut`) keep their coefficients in registers and the
    missing powers as zeros; they give the bits of the general loops: ``_kappa_n`` with
    ``_row_sums`` and ``_cross_sums``, and the cut's sums of ``y^(j-1)`` times ``j gamma_j``
    over ``j`` in order (written out here), on points where the cut is due and where it is not."""
    fns = kernels.compile_functions((kernels._jg, kernels._kappa_n, kernels._row_sums, kernels._cross_sums,
                                     kernels._kappa_sums, kernels._cut))
    rng = np.random.default_rng(r)
    na, nb = 2, 1
    Yp = point_powers(np.linspace(-1.3, 1.1, 301), r)
    n = rng.uniform(0.5, 3.0, Yp.shape[0])
    phi = np.concatenate((rng.uniform(-0.2, 0.2, na + nb + 1), 0.05 * rng.standard_normal(r - 1)))
    gam = np.concatenate(([phi[na + nb]], [1.0], phi[na + nb + 1 :]))
    g, H = fns["_kappa_sums"](gam, Yp, n, r)
    kappa, kn = fns["_kappa_n"](gam, Yp, n, r)
    assert np.array_equal(g, fns["_row_sums"](kn)) and np.array_equal(H, fns["_cross_sums"](kn, kappa))
    k = na + nb + 1
    cuts = []
    direction = rng.standard_normal(phi.size)
    for scale in (1e-3, 1e3, -1e3):  # no cut; a cut one way or the other (g' falls at a point)
        step = scale * direction
        cg = [(j + 2) * phi[k + j] for j in range(r - 1)]
        cs = [(j + 2) * step[k + j] for j in range(r - 1)]
        t_max = np.inf
        for i in range(Yp.shape[0]):
            gp = dgp = 0.0
            for j in range(r - 1):
                gp += Yp[i, j + 1] * cg[j]
                dgp += Yp[i, j + 1] * cs[j]
            if dgp < 0.0:
                t_max = min(t_max, (gp + 1.0) / -dgp)
        cut = t_max < 1.0 / 0.9
        got, trusted = fns["_cut"](phi, step, True, 0.9, Yp, na, nb, r)
        assert trusted is not cut
        assert np.array_equal(got, (0.9 * t_max) * step if cut else step)
        cuts.append(cut)
    assert not cuts[0] and any(cuts[1:])


def test_compiled_cholesky_solve_and_its_pivot_test():
    """The equilibrated Cholesky solve against numpy's on a positive definite matrix with
    scales from 1e-6 to 1e6; rejected: an indefinite matrix, a zero diagonal, an equilibrated
    pivot below the tolerance; the rejected ones are also rejected by the reference's
    eigenvalue test (the pivot test accepts all it accepts)."""
    from online_wiener.online.refiner import _newton_step  # noqa: PLC0415 - the reference of the test

    fns = kernels.compile_functions((kernels._cholesky, kernels._cholesky_solve))
    chol, solve = fns["_cholesky"], fns["_cholesky_solve"]
    rng = np.random.default_rng(1)
    Q = np.linalg.qr(rng.standard_normal((9, 9)))[0]
    D = np.diag(10.0 ** np.linspace(-6, 6, 9))
    A = D @ (Q @ np.diag(np.linspace(0.1, 3.0, 9)) @ Q.T) @ D
    b = rng.standard_normal(9)
    ok, L, d = chol(A, 1e-10)
    assert ok
    x = solve(L, d, b)
    want = np.linalg.solve(A, b)
    assert np.max(np.abs((x - want) * np.diag(D))) <= 1e-12 * np.max(np.abs(want * np.diag(D)))
    np.testing.assert_allclose(x, _newton_step(A, b), rtol=1e-9)
    indefinite = A.copy()
    indefinite[4, 4] = -indefinite[4, 4]
    zero = A.copy()
    zero[2, 2] = 0.0
    near = np.array([[1.0, 1.0 - 1e-12], [1.0 - 1e-12, 1.0]])  # pivot 2e-12
    for bad in (indefinite, zero, near):
        assert not chol(bad, 1e-10)[0]
        assert _newton_step(bad, np.ones(bad.shape[0])) is None


def test_compiled_minimum_norm_solve_matches_the_reference():
    """The direction's last resort (neither matrix passes the pivot test): the equilibrated
    eigen-solve by Jacobi rotations against ``linalg.solve_psd`` (numpy's ``eigh``) on
    positive semi-definite matrices of rank 9, 7 and 5 with scales from 1e-4 to 1e4: the same
    minimum-norm solution to 1e-12 of its largest entry."""
    psd = kernels.compile_functions((kernels._psd_solve,))["_psd_solve"]
    rng = np.random.default_rng(2)
    for rank in (9, 7, 5):
        Q = np.linalg.qr(rng.standard_normal((9, 9)))[0]
        w = np.concatenate((rng.uniform(0.1, 3.0, rank), np.zeros(9 - rank)))
        D = np.diag(10.0 ** rng.uniform(-4, 4, 9))
        M = D @ (Q * w) @ Q.T @ D
        b = rng.standard_normal(9)
        want = solve_psd(M, b)
        assert np.max(np.abs(psd(M, b) - want)) <= 1e-12 * np.max(np.abs(want))


def test_compiled_standard_errors_match_the_inverse_of_the_information(refiner_state):
    d = generate(paper_system(), 4000, 0.025, seed=3)
    ident = OnlineIdentifier(NA, NB, NR)
    ident.update_many(d.u, d.y)
    ref = ident._refiner
    from online_wiener.online.refiner import OutputHistogram  # noqa: PLC0415

    ybar, n = OutputHistogram.means(ref.hist.n, ref.hist.s)
    R = stats_information(ref.phi, ref.S, ref.Nw, point_powers(ybar, NR), n, NA, NB, NR)
    want = np.sqrt(np.abs(np.diagonal(np.linalg.inv(R))))
    ok, se = kernels.compiled().information_se(ref.phi, ref.S, ref.Nw, ref.hist.n, ref.hist.s, NA, NB, NR)
    assert ok
    np.testing.assert_allclose(se, want, rtol=1e-8)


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
