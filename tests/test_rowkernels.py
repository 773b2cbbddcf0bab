"""The compiled per-sample path (online_wiener.online.rowkernels) and the compiled block folds
(online_wiener.online.sums) against the numpy reference."""

from __future__ import annotations

import copy
import dataclasses
import json

import numpy as np
import pytest

from online_wiener.comparison import DEFAULT_RTOL, tolerant_difference
from online_wiener.contract import encode, estimate_message, estimate_payload
from online_wiener.online import readout, rowkernels
from online_wiener.linalg import STAGE2_MAX_COND
from online_wiener.online.lags import AuxiliaryModel, BlockRows, LagBuffers
from online_wiener.online.stage2 import compiled_point
from online_wiener.online.sums import _combine, _decayed, _residual, _solve, block_weights, compiled_folds
from online_wiener.recursive import OnlineIdentifier
from online_wiener.systems import generate, paper_system

numba = pytest.importorskip("numba")

UMAX, YLIM = 1e150, 1e30


def _reference_rows(na, nb, r, nk, K, us, ys, a, b, iv_on):
    """Rows and lags of the reference loop (LagBuffers, AuxiliaryModel.output, BlockRows.build)."""
    lags, aux, rows = LagBuffers(na, nb, nk), AuxiliaryModel(na, nb, 0.999, nk), BlockRows(na, nb, r, K, nk)
    aux.seed(np.array(a), np.array(b), True)
    n0 = max(na, nb + nk - 1)
    for u, y in zip(us, ys):
        if not (abs(u) <= UMAX and abs(y) <= YLIM):
            lags.restart()
            continue
        s = aux.output(lags, u)
        if lags.fill >= n0 and rows.m < K:
            rows.build(lags.oldest_first(), [y], [u], [s], "xzq" if iv_on else "x", aux.a if iv_on else None)
        lags.push(y, u, s)
    return lags, rows


def _kernel_rows(na, nb, r, nk, K, us, ys, a, b, iv_on):
    take = rowkernels.compiled()[0]
    lags, aux, rows = LagBuffers(na, nb, nk), AuxiliaryModel(na, nb, 0.999, nk), BlockRows(na, nb, r, K, nk)
    aux.seed(np.array(a), np.array(b), True)
    dims = np.array([na, nb, r, nk, max(na, nb + nk - 1), K, rows.Q2.shape[1], 0], dtype=np.int64)
    lims = np.array([1.0, UMAX, YLIM])
    th = np.zeros(rows.p)
    i = 0
    while i < us.size:
        i, ev, lags.fill, rows.m, *_ = take(us, ys, i, False, False, False, lags.fill, rows.m, 0, iv_on, True, rows.buf,
                                            lags.v, aux.ab, th, th, dims, lims)
        if ev == rowkernels.BLOCK:  # the reference fills one block; stop writing rows as it does
            rest = us[i:].copy(), ys[i:].copy()
            for u, y in zip(*rest):  # the lags go on
                if not (abs(u) <= UMAX and abs(y) <= YLIM):
                    lags.restart()
                    continue
                s = aux.output(lags, u)
                lags.push(y, u, s)
            break
    return lags, rows


@pytest.mark.parametrize("na,nb,r,nk", [(2, 2, 5, 1), (1, 1, 2, 0), (3, 2, 3, 3), (2, 3, 4, 0), (1, 4, 2, 2)])
@pytest.mark.parametrize("iv_on", [False, True])
def test_compiled_rows_are_the_reference_rows_to_the_bit(na, nb, r, nk, iv_on):
    rng = np.random.default_rng(na * 100 + nb * 10 + r + nk)
    n, K = 120, 60
    us, ys = rng.normal(size=n), rng.normal(size=n) * 3.0
    us[17], ys[40] = np.nan, np.inf  # rejections restart the lags
    a = [0.3 / (m + 1) for m in range(na)]
    b = [1.0 + 0.1 * m for m in range(nb)]
    ref_lags, ref = _reference_rows(na, nb, r, nk, K, us, ys, a, b, iv_on)
    got_lags, got = _kernel_rows(na, nb, r, nk, K, us, ys, a, b, iv_on)
    assert got.m == ref.m > 0 and got_lags.fill == ref_lags.fill
    assert got_lags.v.tobytes() == ref_lags.v.tobytes()
    parts = ("X", "Y", "Z", "Q2", "Z2") if iv_on else ("X", "Y")
    for name in parts:
        assert getattr(got, name)[: ref.m].tobytes() == getattr(ref, name)[: ref.m].tobytes(), name


def test_block_sums_kept_row_by_row_agree_with_the_numpy_reference():
    """The rows' weighted sums of the compiled path (rowkernels._accumulate) against the weighted
    products of the reference fold, for a full and a partial block, with and without forgetting."""
    na, nb, r, nk, K = 2, 2, 5, 1, 50
    rng = np.random.default_rng(8)
    _, reacc = rowkernels.compiled()[0], rowkernels.compiled()[2]
    rows = BlockRows(na, nb, r, K, nk)
    m = 37
    for name in ("X", "Z", "Q2", "Z2"):
        getattr(rows, name)[:m] = rng.normal(size=(m, getattr(rows, name).shape[1]))
    rows.Y[:m] = rng.normal(size=m)
    X, Z, Y, Q2, Z2 = (getattr(rows, n)[:m] for n in ("X", "Z", "Y", "Q2", "Z2"))
    for lam in (1.0, 0.97):
        reacc(rows.acc, rows.ck, rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, m, lam, True)
        bs = rows.sums()
        _, w = block_weights(lam, m)
        w = np.ones(m) if w is None else w
        p, q2 = rows.p, Q2.shape[1]
        want = {"XX": (X * w[:, None]).T @ X, "XY": (X * w[:, None]).T @ Y, "ZX": (Z * w[:, None]).T @ X,
                "ZY": (Z * w[:, None]).T @ Y, "ZZ": (Z * w[:, None]).T @ Z, "Z2Q2": (Z2 * w[:, None]).T @ Q2,
                "Z2Z2": (Z2 * w[:, None]).T @ Z2}
        shapes = {"XX": (p, p), "XY": (p,), "ZX": (p, p), "ZY": (p,), "ZZ": (p, p), "Z2Q2": (r, q2), "Z2Z2": (r, r)}
        for key, ref in want.items():
            o = getattr(bs, key)
            got = bs.acc[o : o + ref.size].reshape(shapes[key])
            assert np.allclose(got, ref, rtol=1e-12, atol=1e-12), (lam, key)
    reacc(rows.acc, rows.ck, rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, m, 1.0, False)  # before the IV phase: LS only
    assert not rows.acc[rows.sums().ZX :].any()


def test_block_weights_are_the_c_librarys_powers_in_a_new_array_each_call():
    """The weights of a block's rows with forgetting are Python's float powers (the C library's
    ``pow``: the same bits on any x86-64 CPU), not numpy's array power, whose kernel numpy picks
    by the CPU (its AVX-512 one rounds some powers differently); the cached powers stay unchanged
    when a caller writes into what it got."""
    for lam, m in ((0.999, 100), (0.97, 37), (0.5, 1)):
        decay, w = block_weights(lam, m)
        assert decay == lam**m and w.dtype == np.float64
        assert w.tolist() == [lam**k for k in range(m - 1, -1, -1)]
        w[:] = -1.0
        assert block_weights(lam, m)[1].tolist() == [lam**k for k in range(m - 1, -1, -1)]
    assert block_weights(1.0, 50) == (1.0, None)


def test_compiled_block_steps_agree_with_the_numpy_reference():
    rng = np.random.default_rng(5)
    m, p = 50, 17
    X, Z, Y = rng.normal(size=(m, p)), rng.normal(size=(m, p)), rng.normal(size=m)
    G = X.T @ X + np.eye(p)
    h, G0, theta = rng.normal(size=p), np.eye(p) * 1e-4, rng.normal(size=p)
    T, t = Z.T @ X, Z.T @ Y
    acc = np.concatenate((T.ravel(), t))
    for decay in (1.0, 0.9):
        Gk, hk = _combine(G, h, G0, theta, acc, 0, p * p, decay, False)
        assert np.allclose(Gk, decay * G + (1 - decay) * G0 + T, rtol=1e-14, atol=1e-14)
        assert np.allclose(hk, decay * h + (1 - decay) * (G0 @ theta) + t, rtol=1e-13, atol=1e-13)
        Gs, _ = _combine(G, h, G0, theta, acc, 0, p * p, decay, True)
        assert np.array_equal(Gs, Gs.T) and np.allclose(Gs, 0.5 * (Gk + Gk.T), rtol=1e-14, atol=1e-14)
        assert np.allclose(_decayed(G, acc, 0, decay), decay * G + T, rtol=1e-14, atol=1e-14)
    res = Y - X @ theta
    wsum, rss = _residual(X, Y, theta, np.empty(0))
    assert wsum == m and rss == pytest.approx(float(res @ res), rel=1e-12)
    w = 0.99 ** np.arange(m - 1, -1, -1.0)
    assert _residual(X, Y, theta, w)[1] == pytest.approx(float((w * res) @ res), rel=1e-12)
    x, ok = _solve(G, h)
    assert ok and np.allclose(x, np.linalg.solve(G, h), rtol=1e-10, atol=1e-12)
    for singular in (np.zeros((3, 3)), np.array([[1.0, 2.0], [2.0, 4.0]]), np.full((2, 2), np.nan)):
        assert not _solve(singular, np.ones(singular.shape[0]))[1]
    k = compiled_folds()
    assert k is not None
    Gn, hn, xn, okn, fin = k["ls_step"](G, h, G0, theta, np.concatenate(((X.T @ X).ravel(), X.T @ Y)), 0, p * p, 1.0)
    assert okn and fin and np.allclose(xn, np.linalg.solve(Gn, hn), rtol=1e-10, atol=1e-12)
    assert not k["ls_step"](G * np.inf, h, G0, theta, acc, 0, p * p, 1.0)[4]  # non-finite sums are reported
    # the compiled loops compute the bits of the same loops interpreted (no FMA contraction)
    for name, loops, args in (("combine", _combine, (G, h, G0, theta, acc, 0, p * p, 0.9, True)),
                              ("solve", _solve, (G, h)), ("residual", _residual, (X, Y, theta, w)),
                              ("decayed", _decayed, (G, acc, 0, 0.9))):
        got, want = k[name](*args), loops(*args)
        for g_, w_ in zip(got if isinstance(got, tuple) else (got,), want if isinstance(want, tuple) else (want,)):
            assert np.asarray(g_).tobytes() == np.asarray(w_).tobytes(), name


OPTION_SETS = {
    "default": {},
    "paper_iv": {"refine": None},
    "forgetting": {"forgetting": 0.998, "refine": None},
    "delay0": {"delay": 0},
    "delay3": {"delay": 3, "refine": None},
}


@pytest.fixture(scope="module")
def paper_data():
    d = generate(paper_system(), 6000, 0.025, seed=11)
    u, y = d.u.copy(), d.y.copy()
    y[1000], u[2500], y[4100] = np.nan, np.inf, 1e300  # rejected samples
    return u, y


@pytest.mark.parametrize("name", sorted(OPTION_SETS))
def test_compiled_identifier_agrees_with_the_reference_within_the_replay_tolerance(name, paper_data, request):
    u, y = paper_data
    opts = OPTION_SETS[name]
    fast = OnlineIdentifier(2, 2, 5, **opts)
    assert fast._fast
    fast_est = [fast.update_many(u[i : i + 500], y[i : i + 500]).to_dict() for i in range(0, u.size, 500)]
    request.getfixturevalue("reference_kernel")
    ref = OnlineIdentifier(2, 2, 5, **opts)
    assert not ref._fast
    ref_est = [ref.update_many(u[i : i + 500], y[i : i + 500]).to_dict() for i in range(0, u.size, 500)]
    assert fast_est[-1]["rejected"] == 3
    for i, (a, b) in enumerate(zip(fast_est, ref_est)):
        assert a["n"] == b["n"] and a["rejected"] == b["rejected"], i
        if i >= 4:  # past the start of IV and of the refinement (whose first publication may come a block apart)
            assert a["stage"] == b["stage"], i
            assert tolerant_difference(a, b, DEFAULT_RTOL) is None, (i, tolerant_difference(a, b, DEFAULT_RTOL))


@pytest.mark.parametrize("path", ["compiled", "reference"])
def test_update_update_many_and_a_restored_state_give_the_same_bits_on_either_path(path, paper_data, request):
    if path == "reference":
        request.getfixturevalue("reference_kernel")
    u, y = paper_data[0][:3200], paper_data[1][:3200]
    one = OnlineIdentifier(2, 2, 5)
    assert one._fast == (path == "compiled")
    by_one = [one.update(a, b).to_dict() for a, b in zip(u, y)]
    rng = np.random.default_rng(2)
    cuts = np.sort(rng.choice(np.arange(1, u.size), 60, replace=False))
    many = OnlineIdentifier(2, 2, 5)
    last = 0
    for c in [*cuts, u.size]:
        est = many.update_many(u[last:c], y[last:c])
        assert est.to_dict() == by_one[c - 1], c
        if c in cuts[::10]:  # a state round trip mid-stream
            many = OnlineIdentifier.from_state_dict(json.loads(json.dumps(many.state_dict())))
        last = c
    assert by_one[-1]["stage"] == "ml"


def test_estimate_payload_is_the_encoded_estimate_message_of_every_stage(paper_data):
    """The service's and the recorder's estimate bytes (model fields encoded once per published
    maximiser) are those of ``encode(estimate_message(...))``, for every stage and non-finite values."""
    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5)
    keys, stages = set(), set()
    for i in range(0, 4200, 7):
        est = ident.update_many(u[i : i + 7], y[i : i + 7])
        assert estimate_payload(est, i, 1000 * i) == encode(estimate_message(est, i, 1000 * i)), i
        stages.add(est.stage)
        if est.model_key is not None:
            keys.add(id(est.model_key))
    assert stages == {"warming", "ls", "iv", "ml"} and len(keys) > 10
    # non-finite per-sample fields become null
    odd = dataclasses.replace(est, sigma2=float("nan"), error=float("-inf"))
    assert est.stage == "ml" and b'"sigma2":null' in estimate_payload(odd, 1, 2)
    assert estimate_payload(odd, 1, 2) == encode(estimate_message(odd, 1, 2))
    # one published maximiser, samples one by one: the shared fields follow the counters (a
    # rejected sample, the block's sigma2) where they change
    for i in range(4200, 4400):
        est = ident.update(float("nan"), 0.0) if i % 37 == 0 else ident.update(u[i], y[i])
        assert estimate_payload(est, i, 1000 * i) == encode(estimate_message(est, i, 1000 * i)), i
    assert est.rejected > 0


def _signatures():
    from online_wiener import kernels
    from online_wiener.online.sums import _compiled_folds

    disp = {**{f"refinement.{n}": d for n, d in kernels.compiled()._asdict().items()},
            **{f"rows.{i}": d for i, d in enumerate(rowkernels.compiled())},
            **{f"sums.{n}": d for n, d in _compiled_folds().items()},
            "readout": readout._compiled()}
    return {name: tuple(d.signatures) for name, d in disp.items()}


def test_no_kernel_is_compiled_after_the_warm_up(paper_data):
    """Every kernel a sample can reach is in the process once an identifier exists
    (rowkernels.warm_up): no sample of any option set waits for a compilation."""
    OnlineIdentifier(2, 2, 5)
    before = _signatures()
    u, y = paper_data
    for opts in ({}, {"delay": 0}, {"delay": 3, "forgetting": 0.995}, {"aux_every": 37}, {"refine": None}):
        ident = OnlineIdentifier(2, 2, 5, **opts)
        ident.update_many(u[:2500], y[:2500])
        for a, b in zip(u[2500:2700], y[2500:2700]):
            ident.update(a, b)
        ident.set_option("forgetting", 0.999)
        ident.update_many(u[2700:3000], y[2700:3000])
        ident = OnlineIdentifier.from_state_dict(json.loads(json.dumps(ident.state_dict())))
        ident.freeze()
        ident.update_many(u[3000:3100], y[3000:3100])
        ident.unfreeze()
        ident.update_many(u[3100:4500], y[3100:4500])
    assert _signatures() == before
    # one specialisation of each kernel the identifier calls, but those another kernel's calls with
    # literal arguments add when the kernels were compiled in this process (none read from the cache)
    assert all(len([sig for sig in s if not any(isinstance(t, numba.types.Literal) for t in sig)]) == 1
               for name, s in before.items() if not name.startswith("sums.")), before


def test_the_refinements_stage_ii_start_is_the_snapshots_model_without_its_standard_errors(paper_data):
    from online_wiener.online.stage2 import Stage2View

    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5, refine=None)
    for stop in (450, 1310, 2777, 5003):
        est = ident.update_many(u[ident.estimate().n : stop], y[ident.estimate().n : stop])
        m = est.model
        want = np.concatenate((m.a, m.b, [m.gamma[0]], m.gamma[2:]))
        scale = np.concatenate((est.se_a, est.se_b, [est.se_gamma[0]], est.se_gamma[2:]))
        assert est.stage in ("ls", "iv")
        assert np.all(np.abs(est._point() - want) <= 1e-6 * scale), stop
    # a singular Stage II system gives no gamma (the snapshot then reads gamma off theta, (20)/(38))
    view = Stage2View(np.zeros((5, 20)), np.zeros((5, 5)), None, None, 1.0)
    assert view.point(np.ones(17), 2, 2, 5) is None and view.solve(np.ones(17), 1.0, 2, 2, 5) is None


_BITS_RUN = """
import hashlib, json, sys
from online_wiener import OnlineIdentifier, kernels
from online_wiener.systems import generate, paper_system
d = generate(paper_system(), 3000, 0.025, seed=1)
ident, seen = OnlineIdentifier(2, 2, 5), []
for i in range(0, 3000, 7):
    seen.append(ident.update_many(d.u[i:i + 7], d.y[i:i + 7]).to_dict())
text = json.dumps([seen, ident.state_dict()], allow_nan=False)
print(kernels.name().replace(" ", "-"), seen[-1]["stage"], hashlib.sha256(text.encode()).hexdigest())
"""


def test_compiled_path_gives_the_same_bits_for_the_generic_target_as_for_this_cpu(tmp_path):
    """The compiled kernels use no BLAS, no FMA contraction and fixed-order sums, so their code
    for the baseline of the architecture (``NUMBA_CPU_NAME=generic``: on x86-64 SSE2, no FMA,
    no AVX) gives the bits of the code for this CPU's extensions (AVX-512 and FMA where present):
    every estimate and the final state of a run through the refinement, hashed in two processes
    (the generic one compiles into a cache of its own, about 20 s).  The libm of ``log`` and ``exp`` and the
    numba/LLVM version are the same in both: what the test does not cover."""
    import os
    import subprocess
    import sys

    runs = {}
    for name in ("host", "generic"):
        env = {k: v for k, v in os.environ.items() if k not in ("ONLINE_WIENER_KERNEL", "NUMBA_CPU_NAME")}
        if name == "generic":
            env.update(NUMBA_CPU_NAME="generic", NUMBA_CACHE_DIR=str(tmp_path))
        out = subprocess.run([sys.executable, "-c", _BITS_RUN], env=env, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        runs[name] = out.stdout.split()
    assert runs["host"][0].startswith("numba") and runs["host"][1] == "ml"
    assert runs["generic"] == runs["host"]


def _completed_iv_block(ident, u, y):
    """Feed samples until one completes a block whose IV and Stage II folds are due."""
    for i in range(u.size):
        ident.update(u[i], y[i])
        dfr = ident._deferred
        if (dfr is not None and dfr.phase == 0 and dfr.Z is not None and dfr.Z2 is not None
                and ident.estimate().stage == "iv"):
            return i + 1
    raise AssertionError("no IV block")


@pytest.mark.parametrize("lam", [1.0, 0.995])
def test_a_snapshot_of_the_compiled_path_adds_a_due_block_as_its_block_step_does(paper_data, lam):
    """On the compiled path a snapshot adds the rows not yet folded as their weighted sums, by
    the block steps' own compiled combination: after a block's last sample its estimate is the one
    the block steps solve on the next two samples (the IV fold, then the Stage II fold), to the
    bit: ``theta`` the IV fold's solve, the covariances, Stage II's ``gamma`` and the model."""
    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5, refine=None, forgetting=lam)
    start = 1100
    for _ in range(20):  # a block whose IV estimate stays in use after its fold (stage "iv" throughout)
        start += _completed_iv_block(ident, u[start:], y[start:])
        est = ident.estimate()
        assert ident._rows.m == 0 and est._reader is not None
        twin = copy.deepcopy(ident)
        twin._run_deferred(once=True)  # the IV fold of the next sample
        assert twin._deferred is not None and twin._deferred.Z2 is not None
        mid = twin.estimate()  # between the two: the Stage II fold still added
        twin._run_deferred(once=True)  # the Stage II fold of the one after
        assert twin._deferred is None
        after = twin.estimate()
        if est.stage == mid.stage == after.stage == "iv":
            break
    assert after.stage == "iv"
    assert est.theta.tobytes() == twin._stage1.iv.theta.tobytes()
    for other in (mid, after):
        assert est.theta.tobytes() == other.theta.tobytes()
        assert est._theta_cov[1].tobytes() == other._theta_cov[1].tobytes()  # the covariance over sigma2
        assert est._read_full.d2.tobytes() == other._read_full.d2.tobytes()
        for f in ("a", "b", "gamma"):
            assert getattr(est.model, f).tobytes() == getattr(other.model, f).tobytes()


def test_unrefined_plain_samples_read_without_a_folded_block(paper_data):
    """``refine=None``: the sample after the IV fold folds the block into the Stage II sums (the
    snapshots before it add the block's sums to them), and the plain samples after it read the
    Stage II sums with the unfinished block's rows only, not the folded block again: the same
    values as an estimate made in full, one combination fewer per read."""
    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5, refine=None)
    n = _completed_iv_block(ident, u[1100:], y[1100:]) + 1100
    ident.update(u[n], y[n])  # the IV fold
    assert ident._deferred is not None and ident._deferred.phase == 1 and ident._deferred.Z2 is not None
    before = ident.update(u[n + 1], y[n + 1])  # the Stage II fold
    assert ident._deferred is None
    assert before._reader[3] is None  # the unfinished block's rows only
    for i in range(n + 2, n + 6):
        est = ident.update(u[i], y[i])
        full = ident.estimate()
        assert est._reader[3] is None
        assert est.to_dict() == full.to_dict()


@pytest.mark.parametrize("kernel", ["compiled", "reference"])
def test_a_snapshots_values_are_those_of_its_model_and_its_message(paper_data, kernel, request):
    """``theta``, ``a``, ``b``, ``gamma``, ``model`` and the message's values of a Stage I/II
    snapshot are one solve's (the model is read without the standard errors, the message with
    them), on both paths and in either order of reading."""
    if kernel == "reference":
        request.getfixturevalue("reference_kernel")
    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5, refine=None)
    ident.update_many(u[:1137], y[:1137])
    assert ident._rows.m > 0
    first, second = ident.estimate(), ident.estimate()
    model = first.model  # values first, then the standard errors
    msg = first.to_dict()
    msg2 = second.to_dict()  # standard errors first
    model2 = second.model
    assert first.stage == "iv" and msg == msg2
    for m in (model, model2):
        assert m.a.tolist() == msg["a"] == first.a.tolist() and m.b.tolist() == msg["b"]
        assert m.gamma.tolist() == msg["gamma"] == first.gamma.tolist()
    assert first.theta.tolist() == first._theta_point.tolist()


def test_a_snapshot_reads_the_same_after_the_forgetting_factor_changes(paper_data):
    """``set_option("forgetting")`` makes the compiled path's block sums anew (those of the
    unfinished block, in place, and of a block whose folds are due): a snapshot taken before,
    read only after, reads what a copy made before reads (it holds the sums of its time, never
    changed in place)."""
    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5, refine=None)
    n = _completed_iv_block(ident, u[1100:], y[1100:]) + 1100
    due = ident.estimate()  # the due block's folds pending
    due_copy = copy.deepcopy(due)
    ident.set_option("forgetting", 0.995)
    ident.update_many(u[n : n + 10], y[n : n + 10])
    mid = ident.estimate()  # ten rows of an unfinished block
    mid_copy = copy.deepcopy(mid)
    ident.set_option("forgetting", 0.99)
    ident.update_many(u[n + 10 : n + 20], y[n + 10 : n + 20])
    assert due.to_dict() == due_copy.to_dict() and mid.to_dict() == mid_copy.to_dict()
    assert due.to_dict() != mid.to_dict()


def test_rows_after_a_change_of_forgetting_are_summed_with_the_new_factor(paper_data):
    """After ``set_option("forgetting")`` every row of the block, those before the change and
    those after (by ``update``, the plain way included), is in the block's sums with the new
    factor: the sums are those of the rows made anew with it, to the bit."""
    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5)
    ident.update_many(u[:3010], y[:3010])
    rows = ident._rows
    for k, lam in enumerate((0.995, 0.99)):
        ident.set_option("forgetting", lam)
        for i in range(3010 + 20 * k, 3030 + 20 * k):
            ident.update(float(u[i]), float(y[i]))
        want = np.zeros_like(rows.acc)
        rowkernels.compiled()[2](want, np.empty((0, 0)), rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, rows.m, lam,
                                 ident._iv_on)
        assert rows.m > 20 and rows.acc.tobytes() == want.tobytes()


def test_compiled_covariances_are_the_inverses_within_rounding():
    """The compiled Stage I covariance (sums._inverse_diag: diag(G^-1) for LS, diag(G^-1 S G^-T)
    for IV) and Stage II's (stage2._point: diag(M^-1 S2 M^-T)) against numpy's inverse, on
    badly conditioned sums of the paper's regressors; a singular or non-finite G gives no
    covariance."""
    k = compiled_folds()
    rng = np.random.default_rng(5)
    for trial in range(20):
        p = 3 + trial % 15
        X = rng.normal(size=(200, p)) * np.logspace(0, 3, p)  # condition numbers to 1e6 and more
        Z = X + 0.1 * rng.normal(size=X.shape)
        G, S = Z.T @ X, Z.T @ Z
        Ginv = np.linalg.inv(G)
        for SS, want in ((np.empty((0, 0)), np.diagonal(Ginv)), (S, np.diagonal(Ginv @ S @ Ginv.T))):
            d, ok = k["inverse_diag"](G, SS)
            assert ok
            np.testing.assert_allclose(d, want, rtol=1e-7)
    G = np.ones((4, 4))
    assert not k["inverse_diag"](G, np.empty((0, 0)))[1]  # singular
    G = np.eye(4)
    G[1, 2] = np.nan
    assert not k["inverse_diag"](G, np.empty((0, 0)))[1]
    na, nb, r = 2, 2, 5
    q2 = r * (na + 1) + na + nb + 1
    Z2, Q2 = rng.normal(size=(300, r)), rng.normal(size=(300, q2))
    Q2[:, : r * (na + 1)] += np.repeat(Z2, na + 1, axis=1)
    G2, S2 = Z2.T @ Q2, Z2.T @ Z2
    theta = rng.normal(size=17) * 0.3
    theta2, ok, d = compiled_point()(G2, S2, theta, na, nb, r, STAGE2_MAX_COND)
    c = np.array([1.0, *theta[:na]])
    Minv = np.linalg.inv(G2[:, : r * (na + 1)].reshape(r, r, na + 1) @ c)
    assert ok
    np.testing.assert_allclose(d, np.diagonal(Minv @ S2 @ Minv.T), rtol=1e-9)


@pytest.mark.parametrize("lam", [1.0, 0.97])
def test_block_sums_from_their_copies_are_those_from_zero(lam):
    """A snapshot's sums of the first ``m`` rows (BlockRows.sums_of from the copies the rows'
    accumulation keeps every CHECKPOINT rows) are the sums made from zero, to the bit, for every
    ``m``; and the copies the per-sample path keeps are those a remake from zero keeps."""
    na, nb, r = 2, 2, 5
    d = generate(paper_system(), 600, 0.025, seed=4)
    ident = OnlineIdentifier(na, nb, r, forgetting=lam, iv_start=50, iv_settle=50)
    ident.update_many(d.u[:402], d.y[:402])  # the IV phase on, a block starts
    rows = ident._rows
    seen = 0
    for i in range(402, 452):
        ident.update(float(d.u[i]), float(d.y[i]))
        m = rows.m
        if m == 0 or m == rows.size - 1:  # not into the next block: its buffers are others
            break
        got = rows.sums_of(rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, m, lam, True, rows.ck).acc
        want = rows.sums_of(rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, m, lam, True).acc
        live = rows.sums(rows.acc.copy()).acc  # the live sums made whole (kept on and above the diagonal)
        assert got.tobytes() == want.tobytes() == live.tobytes(), m
        seen = max(seen, m)
    assert seen >= 2 * rowkernels.CHECKPOINT
    ck = rows.ck.copy()
    fresh = np.zeros_like(rows.ck)
    rowkernels.compiled()[2](np.zeros_like(rows.acc), fresh, rows.X, rows.Z, rows.Y, rows.Q2, rows.Z2, seen, lam, True)
    used = seen // rowkernels.CHECKPOINT
    assert fresh[:used].tobytes() == ck[:used].tobytes()


@pytest.mark.parametrize("lam", [1.0, 0.97])
def test_block_sums_made_whole_are_the_full_products_summed_row_by_row(lam):
    """The per-sample path keeps X^T X and Z^T Z on and above the diagonal; the block's sums
    (BlockRows.sums, at the block step) are whole: every entry, below the diagonal too, has
    the bits of ``T <- lambda T + v v^T`` over the rows in order, and the matrices are exactly
    symmetric."""
    d = generate(paper_system(), 600, 0.025, seed=2)
    ident = OnlineIdentifier(2, 2, 5, forgetting=lam, iv_start=50, iv_settle=50)
    for u, y in zip(d.u, d.y):  # to a block step of the IV phase: its rows and the sums it folds
        ident.update(float(u), float(y))
        dfr = ident._deferred
        if dfr is not None and dfr.Z is not None and ident._n > 300:
            break
    X, Z, sums = dfr.X, dfr.Z, dfr.sums
    p = X.shape[1]
    for rows_of, off in ((X, sums.XX), (Z, sums.ZZ)):
        want = np.zeros((p, p))
        for v in rows_of:
            want = lam * want + np.outer(v, v) if lam != 1.0 else want + np.outer(v, v)
        got = sums.acc[off : off + p * p].reshape(p, p)
        assert np.array_equal(got, got.T)
        assert got.tobytes() == want.tobytes()


def _composed(est):
    """``(theta, d, gamma, d2)`` of a compiled-path snapshot composed in Python from the block steps'
    compiled kernels, one call each, as the snapshot's views combined them before its one compiled
    read (readout.read): the sums of the unfinished block's rows made again from their copies, the
    due block's and then those added to the information sums, the LU solve and its covariance,
    then Stage II."""
    k = compiled_folds()
    sums_at, mirror = rowkernels.compiled()[4], rowkernels.compiled()[6]
    (G, h, Szz, fallback), G0, iv, dfr, buf, K, lam, iv_rows, stage2 = est._reader
    na, nb, r = est._orders
    p, q2 = G.shape[0], r * (na + 1) + na + nb + 1
    X, Z, Y, Q2, Z2, _, ck = rowkernels.block_views(buf, K, p, q2, r)
    o = rowkernels.sum_offsets(p, q2, r)
    pending = []
    if dfr is not None and dfr.sums is not None:
        pending.append((dfr.sums.acc, lam ** dfr.Y.size, iv and dfr.Z is not None, dfr.Z2 is not None))
    if est._m:
        cur = np.empty(o[8])
        sums_at(cur, ck, X, Z, Y, Q2, Z2, est._m, lam, iv_rows)
        mirror(cur, p, q2, r)
        pending.append((cur, lam**est._m, True, True))
    sym = Szz is None
    for acc, decay, one, _ in pending:
        if one:
            G, h = k["combine"](G, h, G0, fallback, acc, o[0] if sym else o[3], o[1] if sym else o[4], decay, sym)
            Szz = Szz if sym else k["decayed"](Szz, acc, o[5], decay)
    x, ok = k["solve"](G, h)
    theta, d = (x if ok else fallback), np.full(p, np.inf)
    if ok:
        dd, ok_d = k["inverse_diag"](G, np.empty((0, 0)) if sym else Szz)
        d = dd if ok_d else d
    gamma = d2 = None
    if stage2 is not None:
        G2, S2 = stage2
        for acc, decay, _, two in pending:
            if two:
                G2, S2 = k["decayed"](G2, acc, o[6], decay), k["decayed"](S2, acc, o[7], decay)
        t2, ok2, dg = compiled_point()(G2, S2, theta, na, nb, r, STAGE2_MAX_COND)
        if ok2:
            gamma, d2 = [t2[0], 1.0, *t2[1:].tolist()], dg
    return theta, d, gamma, d2


def _unread(est):
    """A copy of the snapshot ``est`` with nothing read yet."""
    return est._of({k: v for k, v in est.__dict__.items() if not k.startswith("_") or k in (
        "_orders", "_views", "_m", "_refined", "_reader")}, est.n, est.error, est._m)


@pytest.mark.parametrize("opts", [{"refine": None}, {"refine": None, "forgetting": 0.995}, {"delay": 3, "refine": None},
                                  {}, {"aux_every": 37, "refine": None}])
def test_the_one_compiled_read_is_the_block_steps_kernels_composed(paper_data, opts):
    """A Stage I/II snapshot of the compiled path is read in one compiled call (readout.read):
    ``theta``, its covariance, Stage II's ``gamma`` and its covariance are those of the block
    steps' kernels composed one call at a time (:func:`_composed`), to the bit, on every kind of
    sample (a block completed, its folds due, an unfinished block, rejected samples, the LS and IV
    stages); the model, the message, the values and the refinement's starting point are one
    read's, in either order of reading."""
    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5, **opts)
    stages, due = set(), 0
    for i in range(1500):
        est = ident.update(u[i], y[i])
        if est._refined is not None or est.stage == "warming":
            continue
        assert est._reader is not None and est._views is None
        if i % 3 and ident._deferred is None:
            continue
        due += ident._deferred is not None
        stages.add(est.stage)
        theta, d, gamma, d2 = _composed(est)
        got = _unread(est)._read_full
        assert got.theta.tobytes() == theta.tobytes() and got.d.tobytes() == d.tobytes()
        assert got.gamma == gamma and (d2 is None) == (got.d2 is None)
        assert d2 is None or got.d2.tobytes() == d2.tobytes()
        point = _unread(est)._read_point
        assert point.theta.tobytes() == theta.tobytes() and point.gamma == gamma
        first, second = _unread(est), _unread(est)
        model, msg = first.model, first.to_dict()  # the values first, then the message
        msg2, model2 = second.to_dict(), second.model
        assert msg == msg2 and model.gamma.tobytes() == model2.gamma.tobytes()
        assert model.a.tolist() == msg["a"] == first.a.tolist() and model.b.tolist() == msg["b"]
        assert model.gamma.tolist() == msg["gamma"] == first.gamma.tolist()
        assert first._point().tobytes() == second._point().tobytes()
        assert first.theta.tobytes() == theta.tobytes()
        if gamma is not None:
            assert model.gamma.tolist() == gamma and model.a.tolist() == theta[:2].tolist()
    assert stages >= {"ls"} and due > 0


def test_the_one_compiled_read_without_a_solvable_stage_ii_reads_gamma_off_theta():
    """No excitation (the input and output are zero): the Stage II system (48) is singular, and
    ``gamma`` is read off ``theta`` by (20)/(38), as the composed kernels and the views do."""
    from online_wiener.parametrisation import gamma_direct

    ident = OnlineIdentifier(2, 2, 5, refine=None, iv_start=50, iv_settle=50)
    n = 0
    for _ in range(400):
        est = ident.update(0.0, 0.0)
        if est.stage != "warming" and est._reader is not None and est._reader[-1] is not None:
            n += 1
            theta, d, gamma, _ = _composed(est)
            assert gamma is None and est._read_point.gamma is None
            assert est.theta.tobytes() == theta.tobytes() and est._theta_cov[1].tobytes() == d.tobytes()
            assert est.model.gamma.tolist() == gamma_direct(theta, 2, 2, 5)[0].tolist() == est.to_dict()["gamma"]
    assert n > 100


def test_a_snapshot_read_late_or_from_another_thread_reads_what_it_held(paper_data):
    """A snapshot of the compiled path holds the block's buffer, which the identifier goes on
    writing (the rows after the snapshot's, the copies of the sums of later rows): read only
    after later samples (across block boundaries and the block steps' folds), or by another
    thread while samples are taken, it reads what a copy of it read at once reads."""
    import queue
    import threading

    u, y = paper_data
    ident = OnlineIdentifier(2, 2, 5, refine=None)
    ident.update_many(u[:1100], y[:1100])
    snaps, want = [], []
    for i in range(1100, 1400):
        est = ident.update(u[i], y[i])
        snaps.append(est)
        want.append(_unread(est).to_dict())  # read at once
    assert {s.stage for s in snaps} >= {"iv"} and len({s._reader[4].ctypes.data for s in snaps}) >= 3
    assert [s.to_dict() for s in snaps] == want  # read 300 samples later
    todo: queue.Queue = queue.Queue()
    got: list = []

    def reader():
        while (est := todo.get()) is not None:
            got.append((est.n, est.to_dict(), est.model.gamma.tolist()))

    th = threading.Thread(target=reader)
    th.start()
    made = {}
    try:
        for i in range(1400, 1700):
            est = ident.update(u[i], y[i])
            made[est.n] = _unread(est)  # a copy of its fields before the other thread reads (and caches) any
            todo.put(est)
            made[est.n] = made[est.n].to_dict()
    finally:
        todo.put(None)
        th.join(timeout=60)
    assert not th.is_alive() and len(got) == 300
    for n, msg, gamma in got:
        assert msg == made[n] and gamma == msg["gamma"]
