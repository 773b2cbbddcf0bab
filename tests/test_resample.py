"""The streaming resampler against a brute-force reading of its convention, and its counters."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from online_wiener.errors import DataError
from online_wiener.resample import PeriodEstimate, Resampler, hold_limit, median_period

T = 1_000_000  # 1 ms in ns


def _reference(ut, uv, yt, yv, period, max_hold=None):
    """The convention of online_wiener.resample, sample by sample, from the whole (clean, sorted) streams."""
    lo, hi = period // 2, period - period // 2
    t0 = min(t for t in yt if t >= ut[0])
    out, k, restart, emitted = [], 0, False, 0
    while t0 + k * period - lo <= yt[-1]:
        tk = t0 + k * period
        cand = [i for i, t in enumerate(yt) if tk - lo <= t < tk + hi]
        best = min(cand, key=lambda i: (abs(yt[i] - tk), i)) if cand else None
        at = tk if best is None else yt[best]  # u: the command in force when the measurement was taken
        j = max((i for i, t in enumerate(ut) if t <= at), default=None)
        ok = best is not None and j is not None and (max_hold is None or at - ut[j] <= max_hold)
        if ok:
            out.append((k, tk, uv[j], yv[best], restart and emitted > 0))
            emitted += 1
            restart = False
        else:
            restart = True
        k += 1
    return out


def _streams(rng, n, loss=0.02, jitter=0.1, u_phase=-0.3):
    base = 10**12
    ut, uv, yt, yv = [], [], [], []
    for i in range(n):
        if rng.random() > loss:
            ut.append(base + i * T + int(u_phase * T) + int(rng.normal(0, jitter * T / 3)))
            uv.append(float(rng.uniform(-1, 1)))
        if rng.random() > loss:
            yt.append(base + i * T + int(rng.normal(0, jitter * T / 3)))
            yv.append(float(rng.normal()))
    return ut, uv, yt, yv


def _run(res, ut, uv, yt, yv, rng=None):
    """Push both streams, interleaved at random (each in order), then close; every grid sample."""
    iu = iy = 0
    while iu < len(ut) or iy < len(yt):
        take_u = iy >= len(yt) or (iu < len(ut) and (rng.random() < 0.5 if rng is not None else ut[iu] <= yt[iy]))
        if take_u:
            res.push_u(ut[iu], uv[iu])
            iu += 1
        else:
            res.push_y(yt[iy], yv[iy])
            iy += 1
    res.close()
    return [tuple(s) for s in res.drain()]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_the_convention_in_any_push_order(seed):
    rng = np.random.default_rng(seed)
    ut, uv, yt, yv = _streams(rng, 600)
    want = _reference(ut, uv, yt, yv, T)
    got_time_order = _run(Resampler(T), ut, uv, yt, yv)
    got_random_order = _run(Resampler(T, max_pending=10_000), ut, uv, yt, yv, rng)
    assert got_time_order == want
    assert got_random_order == want


def test_max_hold_makes_a_lost_command_a_gap():
    rng = np.random.default_rng(5)
    ut, uv, yt, yv = _streams(rng, 500, loss=0.03)
    hold = hold_limit(ut, min(t for t in yt if t >= ut[0]), T)
    assert hold == pytest.approx(0.8 * T, abs=0.05 * T)  # the commands come 0.3 T before the grid
    res = Resampler(T, max_hold=hold)
    got = _run(res, ut, uv, yt, yv)
    assert got == _reference(ut, uv, yt, yv, T, max_hold=hold)
    assert res.counts["u_stale"] > 0


def test_counters_duplicates_order_nonfinite_extra_and_gaps():
    res = Resampler(10)
    for t, v in [(0, 1.0), (0, 9.0), (-5, 9.0), (10, math.nan), (12, 2.0), (13, 3.0), (30, 4.0)]:
        res.push_u(t, v)
    for t, v in [(-3, 0.0), (0, 0.5), (0, 0.7), (2, 0.6), (11, 0.8), (31, math.inf), (40, 1.0)]:
        res.push_y(t, v)
    res.close()
    got = [(s.t, s.u, s.y, s.restart) for s in res.drain()]
    # grid 0, 10, 20, 30, 40: y 0.5 (0 nearer than 2: 2 is extra), 0.8, gap, gap (inf dropped), 1.0
    assert got == [(0, 1.0, 0.5, False), (10, 1.0, 0.8, False), (40, 4.0, 1.0, True)]
    c = res.counts
    assert (c["u_duplicates"], c["u_out_of_order"], c["u_nonfinite"]) == (1, 1, 1)
    assert (c["y_duplicates"], c["y_nonfinite"], c["y_before_u"], c["y_extra"]) == (1, 1, 1, 1)
    assert (c["gaps"], c["gap_samples"], c["samples"]) == (1, 2, 3)
    assert c["u_superseded"] == 2  # 12 (replaced by 13) and 13 (by 30) were never used: gaps at 20, 30


def test_the_off_by_one_command_just_after_the_measurement():
    """u_i stamped just after y_i is in force from grid instant i + 1: the pairs are (u_{i-1}, y_i)."""
    n = 50
    u = np.arange(n, dtype=float)
    res = Resampler(T)
    for i in range(n):
        res.push_y(i * T, 100.0 + i)
        res.push_u(i * T + T // 20, u[i])
    res.close()
    s = list(res.drain())
    assert len(s) == n - 1 and all(x.u == x.y - 101.0 for x in s)  # (u_{i-1}, y_i)
    # the first measurement precedes every command: it is dropped; after it, u lags by one sample
    assert res.counts["y_before_u"] == 1
    assert [(x.u, x.y) for x in s[:3]] == [(0.0, 101.0), (1.0, 102.0), (2.0, 103.0)]


def test_interpolation_is_exact_on_a_straight_line_and_gaps_beyond_one_period():
    res = Resampler(10, interpolate=True)
    res.push_u(0, 1.0)
    for t in [0, 7, 16, 29, 60]:
        res.push_y(t, 2.0 * t + 1.0)
    res.close()
    got = [(s.t, s.y, s.restart) for s in res.drain()]
    # 10 between 7 and 16, 20 between 16 and 29; 30 between 29 and 60 but 60 is 30 away: a gap; 40, 50 too; 60 exact
    assert got == [(0, 1.0, False), (10, 21.0, False), (20, 41.0, False), (60, 121.0, True)]
    assert res.counts["interpolated"] == 2 and res.counts["gap_samples"] == 3


def test_state_dict_round_trip_continues_identically():
    rng = np.random.default_rng(3)
    ut, uv, yt, yv = _streams(rng, 300)
    whole = _run(Resampler(T), ut, uv, yt, yv)
    a = Resampler(T)
    first = []
    for t, v in zip(ut[:150], uv[:150]):
        a.push_u(t, v)
    for t, v in zip(yt[:140], yv[:140]):
        a.push_y(t, v)
    first += [tuple(s) for s in a.drain()]
    b = Resampler.from_state_dict(json.loads(json.dumps(a.state_dict())))
    rest = _run(b, ut[150:], uv[150:], yt[140:], yv[140:])
    assert first + rest == whole


def test_bounded_memory_a_stream_too_far_ahead_is_an_error():
    res = Resampler(10, max_pending=100)
    res.push_u(0, 1.0)
    with pytest.raises(DataError, match="y runs more than 100 samples ahead"):
        for i in range(200):
            res.push_y(i * 10, 0.0)  # u never advances past t_0: nothing can be decided


def test_period_estimate_with_loss_and_jitter_over_a_long_span():
    rng = np.random.default_rng(7)
    n = 200_000
    t = 5 * 10**15 + np.arange(n) * 1_000_003 + rng.normal(0, 60_000, n).astype(np.int64)
    t = t[rng.random(n) > 0.01]
    est = PeriodEstimate(first=4096)
    for v in t[: n // 2].tolist():
        est.push(v)
    est = PeriodEstimate.from_state_dict(json.loads(json.dumps(est.state_dict())))
    for v in t[n // 2 :].tolist():
        est.push(v)
    assert abs(est.result() - 1_000_003) <= 2
    assert median_period(t[:5000]) == pytest.approx(1_000_003, abs=100)
    with pytest.raises(DataError, match="fewer than two"):
        median_period([5, 5])


def test_bad_period():
    with pytest.raises(DataError, match="at least 2 ns"):
        Resampler(1)


def test_resampler_end_u_lets_y_go_on():
    res = Resampler(10, max_pending=50)
    res.push_u(0, 1.0)
    res.end_u()
    for i in range(200):  # would exceed max_pending if u were still awaited
        res.push_y(i * 10, float(i))
    res.close()
    got = list(res.drain())
    assert len(got) == 200 and all(s.u == 1.0 for s in got)


def test_timed_aligner_bounded_wait_holds_the_silent_stream_and_counts_late_samples():
    from online_wiener.alignment import Gap
    from online_wiener.service.timed import TimedAligner

    al = TimedAligner(10, max_wait=0.5, hold="inf")
    for k in range(10):  # u at 10k - 3, y at 10k; y goes silent after k = 4
        al.push("u", 10 * k - 3 + 10, float(k), now=0.0)
        if k <= 4:
            al.push("y", 10 * k + 10, 0.1 * k, now=0.0)
    got = al.pop(now=0.1)
    assert [p[0] for p in got] == [0, 1, 2, 3]  # the instant of the last y waits for y past it
    assert al.waits == {"u": 0, "y": 0}
    got = al.pop(now=0.6)  # y silent for max_wait: y known up to the latest command
    assert al.waits["y"] == 1
    pairs = [p for p in got if type(p) is not Gap]
    assert [p[0] for p in pairs] == [4] and pairs[0][2] == 4.0 and pairs[0][4] == 0.4
    al.push("y", 60, 0.5, now=0.7)  # its instant was decided: late
    assert al.late == 1 and al.status()["late"] == {"u": 0, "y": 1}
    al.push("y", 110, 1.0, now=0.8)
    al.push("u", 107 + 10, 10.0, now=0.8)
    al.push("y", 120, 1.1, now=0.8)
    got = al.pop(now=0.8, force=True)
    gaps = [p for p in got if type(p) is Gap]
    assert len(gaps) == 1 and al.gaps == 1 and al.counts["gap_samples"] == 5  # instants 5..9 had no y
    assert [p[0] for p in got if type(p) is not Gap] == [10, 11]
