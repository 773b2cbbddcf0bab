"""The online delay search: shared statistic, candidates' maximisers, switching rule, state."""

import json
from pathlib import Path

import numpy as np
import pytest

from online_wiener import kernels
from online_wiener.batch import identify
from online_wiener.errors import ConfigError, DataError
from online_wiener.likelihood import point_powers, stats_loglik
from online_wiener.model import WienerModel
from online_wiener.linalg import solve_psd
from online_wiener.online.delay_search import DelaySearch, _sample_kernels
from online_wiener.parametrisation import pack
from online_wiener.systems import generate, paper_system

NA, NB, R = 2, 2, 5


def _per_sample_delays(search: DelaySearch, u: np.ndarray, y: np.ndarray) -> list[int]:
    return [search.update(float(ui), float(yi)).delay for ui, yi in zip(u, y)]


def _rows(u: np.ndarray, y: np.ndarray, na: int, r: int, inputs: list[int], first: int, count: int) -> np.ndarray:
    """``v_i`` (powers of ``y_{i-k}``, k = 0..na, j = 0..r; then ``u_{i-m}`` for m in inputs) for
    ``i = first .. first + count - 1``, built from the arrays directly."""
    i = np.arange(first, first + count)
    cols = [y[i - k] ** j for k in range(na + 1) for j in range(r + 1)]
    cols += [u[i - m] for m in inputs]
    return np.column_stack(cols)


def test_the_statistic_is_the_sum_of_the_extended_rows_and_a_candidate_block_its_own_statistic() -> None:
    d = generate(paper_system(), 1234, 0.025, seed=4, delay=2)
    lo, hi = 1, 4
    s = DelaySearch(NA, NB, R, lo, hi, block=50)
    s.update_many(d.u, d.y)
    n0 = max(NA, hi + NB - 1)
    rows = (d.u.size - n0) // 50 * 50  # rows of the completed blocks
    V = _rows(d.u, d.y, NA, R, list(range(lo, hi + NB)), n0, rows)
    np.testing.assert_allclose(s.S, V.T @ V, rtol=1e-11, atol=1e-9)
    assert s.Nw == rows
    # candidate nk: the statistic of the rows built with its own inputs only
    nk = 3
    Vk = _rows(d.u, d.y, NA, R, [nk, nk + 1], n0, rows)
    P = (NA + 1) * (R + 1)
    idx = np.concatenate((np.arange(P), P + nk - lo + np.arange(NB)))
    Sk = s.S[np.ix_(idx, idx)]
    np.testing.assert_allclose(Sk, Vk.T @ Vk, rtol=1e-11, atol=1e-9)
    p = pack(paper_system())
    Yp = point_powers(d.y[n0 : n0 + rows], R)
    ones = np.ones(rows)
    direct = stats_loglik(p, Vk.T @ Vk, rows, Yp, ones, NA, NB, R)
    e = Vk @ np.concatenate((np.outer([1.0, *p[:NA]], [p[NA + NB], 1.0, *p[NA + NB + 1 :]]).ravel(), -p[NA : NA + NB]))
    gp = 1 + sum(j * p[NA + NB + j - 1] * d.y[n0 : n0 + rows] ** (j - 1) for j in range(2, R + 1))
    assert direct == pytest.approx(-0.5 * rows * np.log(e @ e / rows) + np.log(gp).sum(), rel=1e-10)


@pytest.mark.parametrize("nk", [0, 2, 5])
def test_settles_on_the_true_delay_from_a_wrong_start_and_switches_once(nk: int) -> None:
    d = generate(paper_system(), 6000, 0.025, seed=nk + 10, delay=nk)
    s = DelaySearch(NA, NB, R, 0, 6, start=1)
    delays = _per_sample_delays(s, d.u, d.y)
    c = s.choice()
    assert c.delay == nk and c.leader == nk and c.switches == 1
    changes = [i for i in range(1, len(delays)) if delays[i] != delays[i - 1]]
    assert len(changes) == 1 and delays[0] == 1 and delays[-1] == nk
    # the switch comes CONFIRM evaluations after the first in which the true delay led by the margin
    assert changes[0] < 1000
    assert c.model is not None and c.model.delay == nk
    lls = dict(c.loglik)
    assert all(lls[k] is not None and lls[nk] - lls[k] > 100 for k in lls if k != nk)


def test_a_correct_start_never_switches() -> None:
    d = generate(paper_system(), 5000, 0.025, seed=21, delay=3)
    s = DelaySearch(NA, NB, R, 1, 5, start=3)
    assert set(_per_sample_delays(s, d.u, d.y)) == {3}
    assert s.choice().switches == 0 and s.choice().evaluations > 40


def test_two_equally_good_delays_do_not_flap() -> None:
    # b = (0.5, 0): delay 2 with b = (0.5, 0) and delay 1 with b = (0, 0.5) are the same model
    true = WienerModel(a=[-1.2, 0.4], b=[0.5, 0.0], gamma=[0.0, 1.0, 0.0, 0.1], delay=2)
    d = generate(true, 8000, 0.05, seed=5)
    s = DelaySearch(2, 2, 3, 0, 3, start=2)
    leaders, gaps = [], []
    for i in range(0, d.u.size, 100):
        c = s.update_many(d.u[i : i + 100], d.y[i : i + 100])
        ll = dict(c.loglik)
        if ll[1] is not None and ll[2] is not None:
            leaders.append(c.leader)
            gaps.append(ll[1] - ll[2])
    assert s.choice().delay == 2 and s.choice().switches == 0
    # the two stay within the margin while the leadership changes: a rule without it would flap
    assert max(abs(g) for g in gaps) < DelaySearch.MARGIN
    assert 1 in leaders and 2 in leaders


def test_the_maximiser_of_the_reported_delay_is_batch_ml_on_the_same_rows() -> None:
    d = generate(paper_system(), 8000, 0.025, seed=3, delay=2)
    s = DelaySearch(NA, NB, R, 0, 4, start=0)
    c = s.update_many(d.u, d.y)
    assert c.delay == 2 and c.model is not None
    n0 = max(NA, 4 + NB - 1)
    rows = (c.evaluations) * 100  # the statistics of the last evaluation: every block but the last
    first = n0 - max(NA, NB + 2 - 1)  # batch rows start max(na, nb + nk - 1) samples in
    res = identify(d.u[first : n0 + rows], d.y[first : n0 + rows], NA, NB, R, method="ml", delay=2)
    se = res.diagnostics()["se"]
    se_p = np.concatenate((se["a"], se["b"], se["gamma"][:1], se["gamma"][2:]))
    # the only difference: log g' summed over the histogram's bins instead of the samples
    assert np.all(np.abs(pack(c.model) - pack(res.model)) < 0.1 * se_p)
    assert c.se is not None and c.sigma2 is not None
    np.testing.assert_allclose(c.se, se_p, rtol=0.02)
    assert c.sigma2 == pytest.approx(res.sigma2, rel=1e-3)
    f = c.estimate_fields()
    assert f["delay"] == 2 and f["a"] == c.model.a.tolist() and f["se_gamma"][1] == 0.0
    assert f["se_b"] == list(c.se[NA : NA + NB]) and f["delay_loglik"] == c.to_dict()["delay_loglik"]


def test_state_round_trip_continues_bit_identically_and_splits_do_not_matter() -> None:
    d = generate(paper_system(), 4000, 0.025, seed=7, delay=4)
    a = DelaySearch(NA, NB, R, 2, 6, start=2, forgetting=0.9995)
    a.update_many(d.u[:2345], d.y[:2345])  # mid-block, candidates mid-iteration
    st = json.loads(json.dumps(a.state_dict(), allow_nan=False))
    b = DelaySearch.from_state_dict(st)
    assert b.state_dict() == a.state_dict()
    ca = a.update_many(d.u[2345:], d.y[2345:])
    cb = None
    for ui, yi in zip(d.u[2345:], d.y[2345:]):
        cb = b.update(float(ui), float(yi))
    assert ca is not None and cb is not None
    assert ca.to_dict() == cb.to_dict() and a.state_dict() == b.state_dict()
    json.dumps(ca.to_dict(), allow_nan=False)
    assert ca.delay == 4


def test_rejected_samples_are_counted_and_restart_the_rows() -> None:
    d = generate(paper_system(), 700, 0.025, seed=1, delay=1)
    s = DelaySearch(NA, NB, R, 0, 3, block=50)
    s.update_many(d.u[:300], d.y[:300])
    before = s.state_dict()
    c = s.update(float("nan"), 0.1)
    assert c.rejected == 1 and c.n == 300
    for bad in (("x", 0.1), (0.1, True), (1e200, 0.0), (0.0, 1e40)):
        s.update(*bad)
    assert s.choice().rejected == 5
    after = s.state_dict()
    assert after["S"] == before["S"] and after["rows"] == before["rows"]
    m = after["rows"]["m"]
    n0 = max(NA, 3 + NB - 1)
    s.update_many(d.u[300 : 300 + n0], d.y[300 : 300 + n0])
    assert s.state_dict()["rows"]["m"] == m  # the lags refill first
    s.update(float(d.u[300 + n0]), float(d.y[300 + n0]))
    assert s.state_dict()["rows"]["m"] == m + 1
    s.restart_lags()
    s.update_many(d.u[400 : 400 + n0], d.y[400 : 400 + n0])
    assert s.state_dict()["rows"]["m"] == m + 1
    mixed = s.update_many([0.1, "x", None, 0.2], [0.1, 0.2, 0.3, True])
    assert mixed is not None and mixed.rejected == 8 and mixed.n == 300 + n0 + 1 + n0 + 1
    with pytest.raises(DataError):
        s.update_many([1.0, 2.0], [1.0])
    assert s.update_many([], []) is None


@pytest.mark.parametrize("kwargs", [dict(lo=2, hi=1), dict(lo=-1, hi=2), dict(lo=0, hi=2, start=3),
                                    dict(lo=0, hi=2, forgetting=0.0), dict(lo=0, hi=2, block=0),
                                    dict(lo=0.5, hi=2), dict(lo=0, hi=True)])
def test_bad_options_are_config_errors(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        DelaySearch(NA, NB, R, **kwargs)


def test_a_bad_state_is_a_config_error() -> None:
    s = DelaySearch(NA, NB, R, 0, 2)
    st = s.state_dict()
    for broken in ({**st, "format": "x"}, {**st, "candidates": st["candidates"][:1]},
                   {**st, "counters": {**st["counters"], "delay": 7}}, {**st, "S": [[0.0]]}, {}):
        with pytest.raises(ConfigError):
            DelaySearch.from_state_dict(broken)


def test_the_choice_before_any_evaluation_and_its_json() -> None:
    s = DelaySearch(NA, NB, R, 2, 4, start=3)
    c = s.update(0.1, 0.2)
    d = c.to_dict()
    assert d == {"n": 1, "delay": 3, "delay_leader": None, "delay_loglik": {"2": None, "3": None, "4": None},
                 "delay_converged": [], "delay_streak": 0, "delay_switches": 0, "delay_evaluations": 0,
                 "rejected": 0, "model": None}
    data = generate(paper_system(), 1500, 0.025, seed=2, delay=3)
    d = s.update_many(data.u, data.y).to_dict()
    json.dumps(d, allow_nan=False)
    assert d["delay"] == 3 and d["delay_leader"] == 3 and d["model"]["delay"] == 3
    assert d["delay_converged"] == [2, 3, 4] and all(isinstance(v, float) for v in d["delay_loglik"].values())
    assert set(DelaySearch(NA, NB, R, 2, 4).choice().estimate_fields()) == {
        "delay", "delay_leader", "delay_loglik", "delay_converged", "delay_streak", "delay_switches",
        "delay_evaluations"}


# ------------------------------------------------- the phases, the two paths, the state formats
DATA = Path(__file__).parent / "data"


@pytest.fixture(params=["compiled", "reference"])
def kernel(request):
    """Both arithmetic paths: the compiled kernels (numba) and the numpy reference."""
    if request.param == "reference":
        request.getfixturevalue("reference_kernel")
    elif kernels.name() == "numpy":
        pytest.skip("numba is not installed (or ONLINE_WIENER_KERNEL=numpy)")
    return request.param


def _stream(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    d = generate(paper_system(), n, 0.025, seed=seed, delay=3)
    u, y = d.u.copy(), d.y.copy()
    u[777] = np.nan  # a rejected sample in the middle of a block: the rows restart
    y[1500] = np.inf
    return u, y


def test_every_split_and_every_restored_state_continue_bit_identically(kernel) -> None:
    u, y = _stream(2600, 8)
    ref = DelaySearch(NA, NB, R, 1, 4, start=1, forgetting=0.9995, block=60)
    ref.update_many(u, y)
    assert ref.choice().delay == 3 and ref.choice().rejected == 2
    # one sample at a time, with a state round trip (through JSON) after every sample in two windows that
    # start at a block's end (the first, the 20th: least-squares starts): every kind of phase is cut
    s = DelaySearch(NA, NB, R, 1, 4, start=1, forgetting=0.9995, block=60)
    phases = set()
    for i, (ui, yi) in enumerate(zip(u.tolist(), y.tolist())):
        s.update(ui, yi)
        if 60 <= i < 140 or 1200 <= i < 1260:
            phases.update(c["phase"] for c in s.state_dict()["candidates"])
            s = DelaySearch.from_state_dict(json.loads(json.dumps(s.state_dict(), allow_nan=False)))
    assert {"base", "start", "trial", "solve", "search", "view", "done"} <= phases
    assert s.state_dict() == ref.state_dict()
    assert s.choice().to_dict() == ref.choice().to_dict() and s.choice().se == ref.choice().se
    # runs of random lengths
    rng = np.random.default_rng(3)
    t = DelaySearch(NA, NB, R, 1, 4, start=1, forgetting=0.9995, block=60)
    i = 0
    while i < u.size:
        k = int(rng.integers(1, 250))
        t.update_many(u[i : i + k], y[i : i + k])
        i += k
    assert t.state_dict() == ref.state_dict()
    assert t.choice().to_dict() == ref.choice().to_dict() and t.choice().sigma2 == ref.choice().sigma2


def test_the_compiled_path_agrees_with_the_reference_within_rounding(monkeypatch) -> None:
    if kernels.name() == "numpy":
        pytest.skip("numba is not installed (or ONLINE_WIENER_KERNEL=numpy)")
    d = generate(paper_system(), 5000, 0.025, seed=12, delay=2)
    fast = DelaySearch(NA, NB, R, 0, 4, start=0)
    monkeypatch.setattr(kernels, "name", lambda: "numpy")
    slow = DelaySearch(NA, NB, R, 0, 4, start=0)
    assert fast._k is not None and slow._k is None
    for i in range(0, d.u.size, 100):
        a = fast.update_many(d.u[i : i + 100], d.y[i : i + 100])
        b = slow.update_many(d.u[i : i + 100], d.y[i : i + 100])
        assert (a.delay, a.leader, a.switches, a.streak) == (b.delay, b.leader, b.switches, b.streak), i
        # a wrong delay's maximum is often on the boundary g' = 0, where its steps depend on the last bits (which
        # of the Hessian and the information is taken): its iterations may converge in a block on one path only
        if i >= 300:
            assert 2 in a.converged and 2 in b.converged, i
        for (nk, la), (_, lb) in zip(a.loglik, b.loglik):
            assert (la is None) == (lb is None), (i, nk)
            if nk in a.converged and nk in b.converged:  # a maximum (an unconverged iterate depends on its path)
                # the statistics agree to rounding; w^T S w cancels their leading digits
                assert la == pytest.approx(lb, rel=1e-9, abs=1e-6), (i, nk)
        if a.model is not None:
            # the maximisers of statistics equal to rounding, each converged to a decrement of 1e-10
            assert np.all(np.abs(pack(a.model) - pack(b.model)) < 1e-4 * np.asarray(b.se)), i
            np.testing.assert_allclose(a.se, b.se, rtol=1e-6)
            assert a.sigma2 == pytest.approx(b.sigma2, rel=1e-9)
    np.testing.assert_allclose(fast.S, slow.S, rtol=1e-12, atol=1e-12 * np.abs(slow.S).max())
    assert fast.hist.n.tolist() == slow.hist.n.tolist() and fast.Nw == slow.Nw
    assert fast.choice().delay == 2 and fast.choice().switches == 1


def test_no_sample_carries_more_than_one_phase_of_each_candidate(kernel, monkeypatch) -> None:
    d = generate(paper_system(), 1500, 0.025, seed=5, delay=2)
    s = DelaySearch(NA, NB, R, 0, 4, start=0)
    ran: list[int] = []
    phase = s._phase
    monkeypatch.setattr(s, "_phase", lambda c: (ran.append(c.nk), phase(c)))
    per_sample = []
    for ui, yi in zip(d.u.tolist(), d.y.tolist()):
        ran.clear()
        s.update(ui, yi)
        per_sample.append(len(ran))
        assert len(set(ran)) == len(ran)
    assert max(per_sample) == 5 and sum(per_sample) > 5 * 100  # the iterations ran, spread over the samples
    assert s.choice().delay == 2


def test_a_state_of_the_first_format_loads_and_continues_like_a_fresh_search(kernel) -> None:
    # tests/data/delay_search_v1.json: DelaySearch(2, 2, 5, 1, 4, start=1).state_dict() of the first
    # format (a whole Newton step of each candidate per sample), after 1208 samples of
    # generate(paper_system(), 3000, 0.025, seed=21, delay=3): three samples after a block, every
    # candidate iterating
    state = json.loads((DATA / "delay_search_v1.json").read_text())
    assert state["version"] == 1 and {c["status"] for c in state["candidates"]} == {"iterating"}
    restored = DelaySearch.from_state_dict(state)
    assert [c["phase"] for c in restored.state_dict()["candidates"]] == ["solve"] * 4
    assert restored.state_dict()["version"] == 2
    d = generate(paper_system(), 3000, 0.025, seed=21, delay=3)
    fresh = DelaySearch(2, 2, 5, 1, 4, start=1)
    fresh.update_many(d.u[:1208], d.y[:1208])
    np.testing.assert_allclose(restored.S, fresh.S, rtol=1e-12, atol=1e-12 * np.abs(fresh.S).max())
    a, b = restored.choice(), fresh.choice()
    for i in range(1208, 3100, 100):
        assert (a.n, a.delay, a.leader, a.switches, a.evaluations, a.converged) == (
            b.n, b.delay, b.leader, b.switches, b.evaluations, b.converged), i
        for (nk, la), (_, lb) in zip(a.loglik, b.loglik):
            assert nk not in a.converged or la == pytest.approx(lb, rel=1e-9, abs=1e-6), i
        assert np.all(np.abs(pack(a.model) - pack(b.model)) < 1e-4 * np.asarray(b.se)), i
        a = restored.update_many(d.u[i : i + 100], d.y[i : i + 100])
        b = fresh.update_many(d.u[i : i + 100], d.y[i : i + 100])
    again = DelaySearch.from_state_dict(json.loads(json.dumps(restored.state_dict(), allow_nan=False)))
    assert again.state_dict() == restored.state_dict()


def test_a_state_with_a_phase_but_not_its_state_is_a_config_error() -> None:
    d = generate(paper_system(), 400, 0.025, seed=2, delay=2)
    s = DelaySearch(NA, NB, R, 1, 3)
    s.update_many(d.u, d.y)
    st = s.state_dict()
    for change in ({"phase": "search", "line": None}, {"phase": "trial", "trials": []}, {"phase": "jump"}):
        broken = {**st, "candidates": [{**st["candidates"][0], **change}] + st["candidates"][1:]}
        with pytest.raises(ConfigError):
            DelaySearch.from_state_dict(broken)
    with pytest.raises(ConfigError):
        DelaySearch.from_state_dict({**st, "version": 3})


def test_the_compiled_least_squares_start_solves_as_the_reference() -> None:
    if kernels.name() == "numpy":
        pytest.skip("numba is not installed (or ONLINE_WIENER_KERNEL=numpy)")
    d = generate(paper_system(), 2000, 0.025, seed=6, delay=2)
    s = DelaySearch(NA, NB, R, 1, 3)
    s.update_many(d.u, d.y)
    S = s._sub(s._cands[1])
    reg = np.array([0, 2, 3, 4, 5, 7, 8, 9, 10, 11, 13, 14, 15, 16, 17, 18, 19])
    ls_solve = _sample_kernels()[3]
    want = solve_psd(S[np.ix_(reg, reg)], S[reg, 1])
    np.testing.assert_allclose(ls_solve(S, reg, 1), want, rtol=1e-6, atol=1e-9 * np.abs(want).max())
    # a singular system (a regressor twice): the minimum-norm solution
    twice = np.concatenate((reg, reg[-1:]))
    want = solve_psd(S[np.ix_(twice, twice)], S[twice, 1])
    got = ls_solve(S, twice, 1)
    assert got[-1] == pytest.approx(got[-2], rel=1e-6)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9 * np.abs(want).max())


def test_no_kernel_of_the_search_is_compiled_after_its_first_construction():
    """The first DelaySearch of a process brings every kernel its samples reach into it (a
    short search at construction): no later sample of any option set waits for numba."""
    pytest.importorskip("numba")
    if kernels.name() == "numpy":
        pytest.skip("the numpy reference has no kernels")
    DelaySearch(2, 2, 5, lo=1, hi=3)

    def signatures():
        disp = {**{f"refinement.{n}": d for n, d in kernels.compiled()._asdict().items()},
                **{f"search.{i}": d for i, d in enumerate(_sample_kernels())}}
        return {name: tuple(d.signatures) for name, d in disp.items()}

    before = signatures()
    d = generate(paper_system(), 2500, 0.025, seed=5, delay=2)
    u, y = d.u.copy(), d.y.copy()
    y[700] = np.nan  # a rejected sample restarts the lags
    for opts in ({}, {"forgetting": 0.995}, {"block": 37}):
        search = DelaySearch(2, 2, 5, lo=0, hi=4, **opts)
        search.update_many(u[:1500], y[:1500])
        for a, b in zip(u[1500:1700], y[1500:1700]):
            search.update(a, b)
        search = DelaySearch.from_state_dict(json.loads(json.dumps(search.state_dict())))
        search.update_many(u[1700:], y[1700:])
    assert signatures() == before
