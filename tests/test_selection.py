"""select: recovery of orders and delay, the scores against independent computations, parallel = serial, CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from online_wiener import cli
from online_wiener.data import write_csv
from online_wiener.errors import DataError
from online_wiener.selection import select
from online_wiener.systems import generate, selection_systems

SYSTEMS = selection_systems()


def around(truth, nk_lo=None):
    """A small grid containing the truth with a neighbour on each side."""
    return dict(na=(max(1, truth.na - 1), truth.na + 1), nb=(max(1, truth.nb - 1), truth.nb + 1),
                r=(max(1, truth.r - 1), truth.r + 1), delay=(max(0, truth.delay - 1), truth.delay + 1))


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_select_recovers_orders_and_delay(name):
    truth = SYSTEMS[name]
    d = generate(truth, 3000, 0.05, seed=77)
    s = select(d.u, d.y, workers=1, **around(truth))
    b = s.best
    assert (b.na, b.nb, b.r, b.delay) == (truth.na, truth.nb, truth.r, truth.delay), s.table()
    assert s.candidates[1].bic > b.bic
    assert b.model.delay == truth.delay and b.converged


def test_scores_against_an_independent_likelihood_and_fit():
    truth = SYSTEMS["S1"]
    d = generate(truth, 3000, 0.05, seed=3)
    s = select(d.u, d.y, na=(1, 1), nb=(2, 2), r=(3, 3), delay=(0, 1), workers=1)
    assert s.n_estimation == 2000 and s.n_validation == 1000
    i0, i1 = s.window
    assert (i0, i1) == (2, 1999)  # max(na, nb) + max(nk_hi - 1, 0), N_est - 1
    for c in s.candidates:
        m = c.model
        g = m.g(d.y)
        e = np.array([g[i] + m.a[0] * g[i - 1] - sum(bm * d.u[i - m.delay - k + 1] for k, bm in enumerate(m.b, 1))
                      for i in range(i0, i1)])
        s2 = np.mean(e**2)
        want = -0.5 * e.size * (math.log(2 * math.pi * s2) + 1) + np.sum(np.log(m.g_prime(d.y[i0:i1])))
        assert c.loglik == pytest.approx(want, rel=1e-10)
        assert c.bic == pytest.approx(-2 * want + 7 * math.log(e.size), rel=1e-10)  # k = 1 + 2 + 3 + 1
        assert c.aic == pytest.approx(-2 * want + 14, rel=1e-10)
        y_sim = m.simulate(d.u)  # the model's own bisection, to the last bit
        yv = d.y[2000:]
        fit = 100 * (1 - np.linalg.norm(yv - y_sim[2000:]) / np.linalg.norm(yv - yv.mean()))
        assert c.fit == pytest.approx(fit, abs=1e-8)
    assert s.best.delay == 0


def test_larger_r_never_has_a_lower_likelihood():
    truth = SYSTEMS["S2"]
    d = generate(truth, 3000, 0.05, seed=5)
    s = select(d.u, d.y, na=(2, 2), nb=(1, 1), r=(1, 4), delay=(3, 3), workers=1)
    ll = {c.r: c.loglik for c in s.candidates}
    assert all(ll[r + 1] >= ll[r] - 1e-6 for r in (1, 2, 3)), ll


def test_parallel_equals_serial():
    truth = SYSTEMS["S4"]
    d = generate(truth, 2000, 0.05, seed=9)
    grid = dict(na=(2, 3), nb=(1, 2), r=(3, 3), delay=(1, 2))
    one = select(d.u, d.y, workers=1, **grid)
    two = select(d.u, d.y, workers=2, **grid)
    strip = lambda s: [{k: v for k, v in c.to_dict().items() if k != "seconds"} for c in s.candidates]  # noqa: E731
    assert strip(one) == strip(two)
    assert two.workers == 2


@pytest.mark.parametrize("criterion", ["aic", "fit"])
def test_other_criteria_rank_by_their_score(criterion):
    truth = SYSTEMS["S1"]
    d = generate(truth, 2000, 0.05, seed=1)
    s = select(d.u, d.y, na=(1, 2), nb=(1, 2), r=(3, 3), delay=(0, 1), workers=1, criterion=criterion)
    keys = [c.score(criterion) for c in s.candidates]
    assert keys == sorted(keys) and s.criterion == criterion


def test_unfittable_candidates_are_listed_last():
    truth = SYSTEMS["S1"]
    d = generate(truth, 26, 0.05, seed=1)  # 13 samples for estimation: r = 6 needs 14
    s = select(d.u, d.y, na=(1, 1), nb=(1, 1), r=(4, 6), delay=(1, 1), workers=1, fraction=0.5)
    errs = [c.error is not None for c in s.candidates]
    assert errs == [False, False, True] and "samples" in s.candidates[-1].error
    json.dumps(s.to_dict(), allow_nan=False)


@pytest.mark.parametrize("kw, msg", [
    (dict(na=(2, 1)), "above"), (dict(nb=(0, 1)), ">= 1"), (dict(r=(-1, 2)), ">= 1"),
    (dict(delay=(-1, 0)), ">= 0"), (dict(delay=(0, 10**6)), "more than"), (dict(delay=(10**6, 10**6)), "too short"),
    (dict(criterion="mdl"), "criterion"), (dict(fraction=1.0), "fraction"), (dict(workers=0), "workers"),
    (dict(na=(1.5, 2)), "integers"),
])
def test_bad_ranges_are_data_errors(kw, msg):
    d = generate(SYSTEMS["S1"], 500, 0.05, seed=1)
    args = dict(na=(1, 1), nb=(1, 1), r=(1, 1), delay=(0, 0), workers=1)
    args.update(kw)
    with pytest.raises(DataError, match=msg):
        select(d.u, d.y, **args)


# ---------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def csv(tmp_path_factory):
    d = generate(SYSTEMS["S1"], 3000, 0.05, seed=2)
    path = tmp_path_factory.mktemp("sel") / "d.csv"
    write_csv(path, d.u, d.y)
    return path


def test_cli_select_json(csv, capsys):
    rc = cli.main(["select", str(csv), "--na", "1", "2", "--nb", "2", "2", "--r", "2", "3", "--delay", "0", "1",
                   "--json", "--workers", "1"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert {k: out["best"][k] for k in ("na", "nb", "r", "delay")} == {"na": 1, "nb": 2, "r": 3, "delay": 0}
    assert len(out["candidates"]) == 8 and out["candidates"][0] == out["best"]
    assert out["best"]["model"]["delay"] == 0 and out["criterion"] == "bic"


def test_cli_select_table(csv, capsys):
    rc = cli.main(["select", str(csv), "--na", "1", "1", "--nb", "2", "2", "--r", "3", "3", "--delay", "0", "1",
                   "--workers", "1"])
    out = capsys.readouterr().out
    assert rc == 0 and "BIC" in out and "best by BIC: na=1 nb=2 r=3 delay=0" in out


@pytest.mark.parametrize("ranges", [
    ["--na", "2", "1"], ["--na", "-1", "2"], ["--nb", "0", "0"], ["--delay", "-2", "-1"], ["--r", "1", "x"],
    ["--delay", "3"], ["--r", "0", "99999"],
])
def test_cli_select_odd_ranges_are_one_line(csv, capsys, ranges):
    argv = {"--na": ["1", "1"], "--nb": ["1", "1"], "--r": ["1", "1"], "--delay": ["0", "0"]}
    argv[ranges[0]] = ranges[1:]
    flat = [x for k, v in argv.items() for x in (k, *v)]
    rc = cli.main(["select", str(csv), *flat])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_main_script_not_a_file_runs_in_this_process(monkeypatch):
    """A main script read from stdin cannot be re-imported by spawned workers: select fits here instead."""
    import sys

    from online_wiener import selection

    monkeypatch.setattr(sys.modules["__main__"], "__file__", "<stdin>", raising=False)
    assert not selection._spawnable()
    d = generate(SYSTEMS["S1"], 1500, 0.05, seed=4)
    grid = dict(na=(1, 1), nb=(2, 2), r=(3, 3), delay=(0, 1))
    two = select(d.u, d.y, workers=2, **grid)
    one = select(d.u, d.y, workers=1, **grid)
    assert [c.model for c in two.candidates] == [c.model for c in one.candidates]
