"""The online exact-likelihood refinement (``OnlineIdentifier(..., refine="ml")``)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from online_wiener import OnlineIdentifier, mse_index
from online_wiener.batch import equation_error, identify
from online_wiener.comparison import DEFAULT_RTOL, field_scale, tolerant_difference
from online_wiener.errors import ConfigError
from online_wiener.likelihood import stats_loglik, stats_newton
from online_wiener.mcap_io import read_recording
from online_wiener.recursive import Options
from online_wiener.systems import generate, paper_system

TRUTH = paper_system()
#: blocks of 50 rows: the tests that name the samples of a phase found them with this block length
BLOCK50 = {"aux_every": 50}


@pytest.fixture(scope="module")
def data_025():
    return generate(TRUTH, 20000, 0.025, seed=11)


def _refined(d, **opts):
    ident = OnlineIdentifier(2, 2, 5, refine="ml", **opts)
    return ident, ident.update_many(d.u, d.y)


def test_noise_free_data_recover_the_truth():
    # Without noise the profile likelihood is unbounded at the truth (sum e^2 -> 0), so
    # the damped steps approach it without reaching it exactly: 1e-4 after 6000 samples.
    d = generate(TRUTH, 6000, 0.0, seed=2)
    _, est = _refined(d)
    assert est.stage == "ml"
    assert np.max(np.abs(est.model.gamma - TRUTH.gamma)) < 1e-4
    assert np.max(np.abs(est.model.a - TRUTH.a)) < 1e-4
    assert np.max(np.abs(est.model.b - TRUTH.b)) < 1e-4


def test_refinement_beats_two_stage_iv_and_nears_batch_ml(data_025):
    d = data_025
    _, est = _refined(d)
    plain = OnlineIdentifier(2, 2, 5, refine=None).update_many(d.u, d.y)
    batch_2siv = identify(d.u, d.y, 2, 2, 5, method="2siv")
    ml = mse_index(est.model, TRUTH)
    assert ml < mse_index(plain.model, TRUTH) / 5
    assert ml < mse_index(batch_2siv.model, TRUTH) / 5
    try:
        batch_ml = identify(d.u, d.y, 2, 2, 5, method="ml")
    except Exception:  # batch ML not available: the comparison with 2SIV stands alone
        return
    # the online refinement maximises the same likelihood on sufficient statistics
    assert ml < 10 * mse_index(batch_ml.model, TRUTH) + 1e-6


def test_refined_model_is_monotone_on_the_data_and_stable(data_025):
    d = data_025
    ident = OnlineIdentifier(2, 2, 5, refine="ml")
    for k in range(0, d.u.size, 2000):
        est = ident.update_many(d.u[k : k + 2000], d.y[k : k + 2000])
        if est.stage == "ml":
            assert np.all(est.model.g_prime(d.y[: k + 2000]) > 0)
            assert np.all(np.abs(np.roots(np.r_[1.0, est.model.a])) < 1)
    assert est.stage == "ml"


def test_refinement_converges_where_two_stage_iv_fails():
    d = generate(TRUTH, 40000, 0.05, seed=3)
    _, est = _refined(d)
    assert est.stage == "ml"
    assert mse_index(est.model, TRUTH) < 1e-3
    e = equation_error(est.model, d.u, d.y)
    assert abs(np.std(e) / 0.05 - 1) < 0.05  # the residual is the white noise


def test_standard_errors_are_consistent_with_the_errors(data_025):
    _, est = _refined(data_025)
    se = est.se_gamma
    assert se[1] == 0.0 and np.all(se[[0, 2, 3, 4, 5]] > 0)
    z = np.delete((est.model.gamma - TRUTH.gamma) / np.where(se > 0, se, 1.0), 1)
    assert np.all(np.abs(z) < 6)


def test_paths_and_state_round_trip_are_bit_identical():
    d = generate(TRUTH, 3000, 0.02, seed=5)
    a = OnlineIdentifier(2, 2, 5, refine="ml", aux_every=20)
    for ui, yi in zip(d.u, d.y):
        ea = a.update(ui, yi)
    b = OnlineIdentifier(2, 2, 5, refine="ml", aux_every=20)
    b.update_many(d.u[:1234], d.y[:1234])
    c = OnlineIdentifier.from_state_dict(json.loads(json.dumps(b.state_dict(), allow_nan=False)))
    ec = c.update_many(d.u[1234:], d.y[1234:])
    assert ea.stage == "ml"
    assert ea.to_dict() == ec.to_dict()
    assert json.dumps(a.state_dict()) == json.dumps(c.state_dict())


def _round_trip(ident: OnlineIdentifier) -> OnlineIdentifier:
    return OnlineIdentifier.from_state_dict(json.loads(json.dumps(ident.state_dict(), allow_nan=False)))


def _state_after_a_round_trip_at(n: int, u: np.ndarray, y: np.ndarray) -> str:
    """The final state (JSON) of the default refined identifier on ``u, y`` with its state saved
    and restored after sample ``n`` (blocks of 50 rows, :data:`BLOCK50`)."""
    part = OnlineIdentifier(2, 2, 5, refine="ml", **BLOCK50)
    part.update_many(u[:n], y[:n])
    restored = _round_trip(part)
    restored.update_many(u[n:], y[n:])
    return json.dumps(restored.state_dict(), allow_nan=False)


def test_state_round_trip_in_every_phase_is_bit_identical():
    """A state saved on any sample around the first refined block (the fold, the points, the
    candidate starts, directions, line searches with a halving) and around a restart block
    continues exactly like the run that was not saved."""
    d = generate(TRUTH, 3000, 0.02, seed=5)
    u_all, y_all = d.u[:1500], d.y[:1500]
    whole = OnlineIdentifier(2, 2, 5, refine="ml", **BLOCK50)
    phases = {}
    for i, (u, y) in enumerate(zip(u_all, y_all)):
        whole.update(u, y)
        ref = whole._refiner
        phases[i + 1] = (ref.phase if ref.pending else None, ref._line is not None and ref._line[4] > 0)
    cuts = [n for n in range(395, 445)] + [n for n in range(1348, 1362)]
    seen = {phases[n][0] for n in cuts}
    assert {"points", "candidates", "solve", "search", None} <= seen
    assert any(phases[n][1] for n in cuts)  # a line search that halved its step
    want = json.dumps(whole.state_dict(), allow_nan=False)
    for n in cuts:
        assert _state_after_a_round_trip_at(n, u_all, y_all) == want, n


def test_iterations_not_converged_at_the_publication_go_on_and_publish_at_the_next_block():
    """Iterations from a far start that have not converged ``MAX_STEPS`` samples after their
    block keep one phase per sample until the next block's statistics, which publish their
    maximiser (converged by then): the first publication falls on that fixed sample, not when
    the iterations happen to converge; a state saved in those samples continues exactly."""
    d = generate(TRUTH, 3000, 0.025, seed=2)
    u_all, y_all = d.u[:800], d.y[:800]
    whole = OnlineIdentifier(2, 2, 5)
    ref = whole._refiner
    late, taken, first = [], {}, None
    for i, (u, y) in enumerate(zip(u_all, y_all)):
        before = ref.blocks
        whole.update(u, y)
        if ref.blocks != before:
            taken[ref.blocks] = i + 1
        if ref.pending and ref.steps > ref.MAX_STEPS and ref.status == "iterating":
            late.append(i + 1)
        if first is None and ref.reported is not None:
            first = (i + 1, ref.blocks)
    assert late and late[0] == taken[1] + ref.MAX_STEPS + 1  # block 1's iterations go on past the publication
    assert first is not None and first[0] == taken[first[1]] and first[0] > late[0]  # published at a block's statistics
    assert whole.estimate().stage == "ml"
    want = json.dumps(whole.state_dict(), allow_nan=False)
    for n in (late[0] - 1, late[0], late[0] + 7, first[0] - 1, first[0]):
        part = OnlineIdentifier(2, 2, 5)
        part.update_many(u_all[:n], y_all[:n])
        restored = _round_trip(part)
        restored.update_many(u_all[n:], y_all[n:])
        assert json.dumps(restored.state_dict(), allow_nan=False) == want, n
    # and in runs of samples that end inside the late phases (the compiled path counts them)
    runs = OnlineIdentifier(2, 2, 5)
    for a, b in zip([0, 300, late[0] - 3, late[0] + 11, first[0] - 2], [300, late[0] - 3, late[0] + 11, first[0] - 2, 800]):
        runs.update_many(u_all[a:b], y_all[a:b])
    assert json.dumps(runs.state_dict(), allow_nan=False) == want


def test_pull_towards_identity_is_spread_over_samples_and_round_trips():
    """New data where the iterate's ``g' <= 0`` (here on the third refined block): the bisection
    towards ``g(y) = y`` takes ``BISECT_PER_SAMPLE`` steps per sample, the scaled iterate is
    valid, and a state saved on any of those samples continues exactly."""
    d = generate(TRUTH, 30000, 0.01, seed=2)
    u_all, y_all = d.u[:700], d.y[:700]
    whole = OnlineIdentifier(2, 2, 5, refine="ml", **BLOCK50)
    ref = whole._refiner
    done = {}
    for i, (u, y) in enumerate(zip(u_all, y_all)):
        whole.update(u, y)
        if ref.pending and ref.phase == "identity":
            done[i + 1] = ref._toward[3]
    per, total = ref.BISECT_PER_SAMPLE, ref.BISECT_STEPS
    start = 457  # the block's statistics are taken two samples after the block, the steps follow
    first = range(start, start + -(-total // per) + 1)  # its bisection samples, then its likelihood's
    assert min(done) == start and start - 1 not in done and first[-1] + 1 not in done
    assert [done[n] for n in first] == [min(total, per * j) for j in range(len(first))]
    want = json.dumps(whole.state_dict(), allow_nan=False)
    for n in range(start - 2, start + 12):
        assert _state_after_a_round_trip_at(n, u_all, y_all) == want, n


def test_blocks_shorter_than_the_phases_publish_nothing_and_leave_stage_two_as_it_is():
    """``aux_every = 6``: each block drops the previous block's unfinished phases (here the
    candidate starts and the first steps); no iterations converge within a block, so nothing is
    published and the estimate is the two-stage IV one, as without the refinement."""
    d = generate(TRUTH, 3000, 0.02, seed=5)
    ml = OnlineIdentifier(2, 2, 5, refine="ml", aux_every=6)
    iv = OnlineIdentifier(2, 2, 5, refine=None, aux_every=6)
    for u, y in zip(d.u, d.y):
        a, b = ml.update(u, y), iv.update(u, y)
        assert a.stage == b.stage != "ml"
        assert a.to_dict() == b.to_dict()
    assert b.stage == "iv" and ml._refiner.blocks > 400 and ml._refiner.reported is None
    restored = _round_trip(ml)
    assert restored.update_many(d.u[:500], d.y[:500]).to_dict() == ml.update_many(d.u[:500], d.y[:500]).to_dict()


def test_state_written_before_the_phases_continues_identically():
    """A refinement state without the phase entries (written before them) takes the phase its
    ``steps`` imply: the points on the sample after the fold, a direction on the others."""
    d = generate(TRUTH, 1200, 0.02, seed=5)
    whole = OnlineIdentifier(2, 2, 5, refine="ml")
    whole.update_many(d.u, d.y)
    want = whole.estimate().to_dict()
    cuts = {}
    part = OnlineIdentifier(2, 2, 5, refine="ml")
    for n in range(600, 700):
        part.update(d.u[n - 1], d.y[n - 1]) if n > 600 else part.update_many(d.u[:n], d.y[:n])
        ref = part._refiner
        if ref.pending and ref.steps == 0:
            cuts.setdefault("fold", n)
        elif ref.pending and ref.phase == "solve" and ref.steps > 2 and ref.status == "iterating":
            cuts.setdefault("solve", n)
    assert set(cuts) == {"fold", "solve"}
    for n in cuts.values():
        part = OnlineIdentifier(2, 2, 5, refine="ml")
        part.update_many(d.u[:n], d.y[:n])
        state = json.loads(json.dumps(part.state_dict(), allow_nan=False))
        for key in ("phase", "candidates", "choice", "line"):
            del state["refiner"][key]
        restored = OnlineIdentifier.from_state_dict(state)
        assert restored.update_many(d.u[n:], d.y[n:]).to_dict() == want


def test_damaged_refinement_phase_is_a_config_error():
    d = generate(TRUTH, 460, 0.02, seed=5)
    ident = OnlineIdentifier(2, 2, 5, refine="ml")
    ident.update_many(d.u, d.y)
    state = json.loads(json.dumps(ident.state_dict(), allow_nan=False))
    for change in ({"phase": "stepping"}, {"phase": "search", "line": None}, {"phase": "candidates", "candidates": []},
                   {"candidates": [[0.0]]}):
        bad = json.loads(json.dumps(state))
        bad["refiner"].update(change)
        with pytest.raises(ConfigError):
            OnlineIdentifier.from_state_dict(bad)


def test_freeze_reset_and_bad_samples_with_refinement():
    d = generate(TRUTH, 3000, 0.02, seed=6)
    ident = OnlineIdentifier(2, 2, 5, refine="ml")
    before = ident.update_many(d.u[:2500], d.y[:2500])
    assert before.stage == "ml"
    ident.freeze()
    frozen = ident.estimate().to_dict()
    ident.update_many(d.u[2500:], d.y[2500:])
    after = ident.estimate().to_dict()
    assert after.pop("error") != frozen.pop("error")  # still predicting
    assert after == frozen  # but not adapting
    ident.unfreeze()
    prev = ident.estimate().to_dict()
    ident.update(float("nan"), 0.0)
    now = ident.estimate().to_dict()
    assert now.pop("rejected") == prev.pop("rejected") + 1
    assert now == prev
    ident.reset()
    fresh = OnlineIdentifier(2, 2, 5, refine="ml")
    assert ident.update_many(d.u, d.y).to_dict() == fresh.update_many(d.u, d.y).to_dict()


# ------------------------------------------------------ last-bit robustness
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["paper_sigma0025.mcap", "parameter_change.mcap", "paper_ml.mcap"])
def test_default_recordings_move_continuously_with_last_bit_changes_of_the_data(name, ulp_perturbed_estimates):
    """A 1-ulp change of every input moves every refined estimate by far less than the replay
    tolerance (measured: below 5e-9 of the field's scale; the old damped steps moved it by up
    to 5 %): the tolerant comparison across platforms holds for the default options."""
    path = ROOT / "recordings" / name
    rec = read_recording(path)
    assert rec.options["refine"] == "ml" and Options().refine == "ml"
    recorded = rec.plant().estimates
    replayed = ulp_perturbed_estimates(path)
    assert sum(m["stage"] == "ml" for m in recorded) > 900
    worst = 0.0
    for m in recorded:
        e = replayed[m["seq"]]
        assert tolerant_difference(m, e, DEFAULT_RTOL) is None, m["seq"]
        if m["stage"] == "ml":
            for k in ("a", "b", "gamma", "se_a", "se_b", "se_gamma"):
                for i, (x, z) in enumerate(zip(m[k], e[k])):
                    worst = max(worst, abs(x - z) / field_scale(f"{k}[{i}]", m, e))
    assert 0.0 < worst < 2e-6  # the perturbation is real, its effect far below the tolerance


def test_newton_hessian_of_the_statistics_matches_finite_differences():
    """``stats_newton``'s exact negative Hessian (and gradient) against central differences of
    ``stats_loglik`` on the statistics of a real run, away from the maximum."""
    d = generate(TRUTH, 5000, 0.025, seed=3)
    ident = OnlineIdentifier(2, 2, 5)
    ident.update_many(d.u, d.y)
    ref = ident._refiner
    Yp, n = ref.hist.points(5)
    phi = ref.phi + 0.001
    grad, H, Hn = stats_newton(phi, ref.S, ref.Nw, Yp, n, 2, 2, 5)

    def f(p):
        return stats_loglik(p, ref.S, ref.Nw, Yp, n, 2, 2, 5)

    P, h = phi.size, 1e-5
    E = np.eye(P) * h
    g_num = np.array([(f(phi + E[i]) - f(phi - E[i])) / (2 * h) for i in range(P)])
    H_num = np.array([[-(f(phi + E[i] + E[j]) - f(phi + E[i] - E[j]) - f(phi - E[i] + E[j]) + f(phi - E[i] - E[j]))
                       / (4 * h * h) for j in range(P)] for i in range(P)])
    scale = np.max(np.abs(Hn))
    assert np.max(np.abs(g_num - grad)) < 1e-4 * np.max(np.abs(grad))
    assert np.max(np.abs(H_num - Hn)) < 1e-3 * scale
    assert np.max(np.abs(H_num - H)) > 1e-2 * scale  # the scoring metric is not the Hessian here


def test_a_histogram_of_the_former_4096_bins_loads_as_the_1024_bins_of_the_same_data(monkeypatch):
    """States written with 4096 bins: merged four by four on loading, they are the histogram that
    1024 bins of four times the width give on the same data; other sizes are refused."""
    from online_wiener.online.refiner import OutputHistogram

    rng = np.random.default_rng(4)
    blocks = [rng.normal(size=50) * (1 + k) for k in range(6)]  # widening data: bins merge
    now = OutputHistogram()
    for Y in blocks:
        now.add(Y, 0.99, 0.99 ** np.arange(49, -1, -1.0))
    monkeypatch.setattr(OutputHistogram, "BINS", 4096)
    old = OutputHistogram()
    for Y in blocks:
        old.add(Y, 0.99, 0.99 ** np.arange(49, -1, -1.0))
    state = json.loads(json.dumps(old.state_dict()))
    monkeypatch.setattr(OutputHistogram, "BINS", 1024)
    loaded = OutputHistogram.from_state_dict(state)
    assert loaded.delta == now.delta and loaded.origin == now.origin
    assert np.allclose(loaded.n, now.n, rtol=1e-12, atol=1e-12) and np.allclose(loaded.s, now.s, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):
        OutputHistogram.from_state_dict({**state, "n": state["n"][:2048], "s": state["s"][:2048]})


def test_idle_steps_are_counted_at_once_as_one_by_one():  # (and advance, as the compiled path runs them)
    """Once a block's iterations have ended, the steps until the publication only count samples:
    ``skip(k)`` is ``k`` calls of ``step()`` (the compiled path takes those samples without
    calling it); more than the idle steps is refused."""
    d = generate(TRUTH, 3000, 0.02, seed=7)
    ident = OnlineIdentifier(2, 2, 5)
    ident.update_many(d.u[:1500], d.y[:1500])
    ref = ident._refiner
    while ref.idle() == 0:
        ident.update(d.u[ident.estimate().n], d.y[ident.estimate().n])
    k = ref.idle()
    assert k == ref.MAX_STEPS - 1 - ref.steps and ref.pending and ref.status != "iterating"
    one, many = copy.deepcopy(ref), copy.deepcopy(ref)
    for _ in range(k):
        one.step()
    many.skip(k)
    assert json.dumps(one.state_dict()) == json.dumps(many.state_dict()) and many.idle() == 0
    with pytest.raises(ValueError):
        copy.deepcopy(ref).skip(k + 1)
    # advance: the steps of k samples while pending, none after the publication ends it; also
    # one sample at a time (the plain samples' call), through the idle ones to the publication
    stepped, advanced, single = copy.deepcopy(ref), copy.deepcopy(ref), copy.deepcopy(ref)
    for i in range(k + 10):
        if stepped.pending:
            stepped.step()
        single.advance(1)
        assert single.steps == stepped.steps and single.pending == stepped.pending, i
    advanced.advance(k + 10)
    assert not advanced.pending and advanced.reported is not None
    assert json.dumps(stepped.state_dict()) == json.dumps(advanced.state_dict()) == json.dumps(single.state_dict())


def test_iterations_start_on_a_geometric_schedule_of_the_block_count():
    """Every block's statistics are taken; iterations start on every block while the statistics
    hold fewer than ``2 / GAIN`` blocks, then on the multiples of the largest power of two not
    above ``GAIN`` of the blocks they hold: so the published maximiser is that of at least
    ``1 - GAIN`` of the blocks published, and a state saved on a block that started nothing
    continues exactly."""
    d = generate(TRUTH, 30000, 0.025, seed=3)
    ident = OnlineIdentifier(2, 2, 5)
    ref = ident._refiner
    starts, cut_state = [], None
    for i in range(d.u.size):
        before = ref.blocks
        ident.update(d.u[i], d.y[i])
        if ref.blocks != before:
            if ref.pending and ref.steps == 0:
                starts.append(ref.blocks)
            elif cut_state is None and ref.blocks > 100:
                cut_state = (i + 1, json.dumps(ident.state_dict(), allow_nan=False))
    assert ref.status == "converged"
    # the expected schedule, from the block count alone (no forgetting)
    want = []
    for k in range(starts[0], ref.blocks + 1):
        held = int(k * ref.GAIN + 1e-9)
        period = 1 << (held.bit_length() - 1) if held > 1 else 1
        if k % period == 0:
            want.append(k)
    assert starts == want
    assert starts[:10] == list(range(starts[0], starts[0] + 10)) and len(starts) < ref.blocks / 3
    est = ident.estimate()
    assert est.stage == "ml" and est._refined.Nw >= (1 - ref.GAIN) * ref.Nw - ident.options["aux_every"]
    # a state saved on a block that started nothing continues bit-identically
    n, saved = cut_state
    restored = OnlineIdentifier.from_state_dict(json.loads(saved))
    restored.update_many(d.u[n:], d.y[n:])
    assert json.dumps(restored.state_dict(), allow_nan=False) == json.dumps(ident.state_dict(), allow_nan=False)
