"""Runs of consecutive samples (Aligner.push_runs) give what push gives on their samples.

The reference is the per-sample policy: every sample of a take pushed with Aligner.push,
u and y alternately (u sample j, then y sample j), as the service took them before runs.
Both aligners see the same randomized streams -- batches and singles, duplicates, reorders,
partial overlaps, lost messages, jumps, restarts of the numbering, window overflows -- and
must give the same events (a PairRun standing for its pairs) and the same counters after
every take, every pop and at the end.
"""

from __future__ import annotations

import math
import random
from itertools import zip_longest

import numpy as np
import pytest

from online_wiener.alignment import Aligner, Gap, PairRun
from online_wiener.contract import Message


def push_samples(al: Aligner, ums, yms, now: float) -> int:
    """The per-sample reference: the samples of the u and y messages pushed alternately."""
    su = [(m.seq + k, m.t + k * m.dt, v) for m in ums for k, v in enumerate(m.values)]
    sy = [(m.seq + k, m.t + k * m.dt, v) for m in yms for k, v in enumerate(m.values)]
    kept = 0
    for a, b in zip_longest(su, sy):
        if a is not None:
            kept += al.push("u", *a, now=now)
        if b is not None:
            kept += al.push("y", *b, now=now)
    return kept


def flat(events):
    """Events with each PairRun written as its pairs (Python numbers), checked on the way."""
    out = []
    for e in events:
        if type(e) is PairRun:
            n = len(e)
            assert n > 0 and e.tu.dtype == np.int64 and e.ty.dtype == np.int64
            assert e.u.dtype == np.float64 and e.y.dtype == np.float64
            assert len(e.tu) == len(e.ty) == len(e.y) == n
            assert e.seqs().tolist() == list(range(e.seq, e.seq + n))
            out += [("pair", *p) for p in e.pairs()]
        elif type(e) is Gap:
            out.append(e)
        else:
            assert type(e) is tuple
            s, tu, u, ty, y = e
            out.append(("pair", s, tu, float(u), ty, float(y)))
    return out


def state(al: Aligner):
    return {**al.stats(), "next_seq": al.next_seq}


def message(seq: int, n: int, kind: str, dt: int = 10) -> Message:
    """A message of n samples from seq: t and values follow from seq and the stream (to check pairing)."""
    off = 1 if kind == "y" else 0
    return Message(seq, seq * dt + off, dt, tuple(seq + k + (0.5 if kind == "y" else 0.0) for k in range(n)))


def scenario(rng: random.Random, steps: int):
    """A list of takes ``(u messages, y messages, dt seconds, action)``: a source that sends u and y
    for the same ``seq`` ranges, with faults on each stream (rates differ from scenario to scenario)."""
    rate = rng.choice([0.1, 0.5, 2.0])
    seq = rng.randrange(0, 50)
    sent: dict[str, list[Message]] = {"u": [], "y": []}
    held: dict[str, list[Message]] = {"u": [], "y": []}  # delayed to the next take
    takes = []

    def fault(p: float) -> bool:
        return rng.random() < p * rate

    for _ in range(steps):
        msgs: dict[str, list[Message]] = {"u": held["u"], "y": held["y"]}
        held = {"u": [], "y": []}
        for _ in range(rng.choice([0, 1, 1, 2, 3, 5])):
            n = rng.choice([1, 1, 2, 3, 7, 16, 40, 100])
            if fault(0.01):  # the source restarts its numbering
                seq = rng.randrange(0, 3)
            elif fault(0.02):  # a jump ahead on both streams
                seq += rng.choice([1, 5, 30, 200, 5000])
            for kind in ("u", "y"):
                if fault(0.03):  # lost
                    continue
                ms = [message(seq, n, kind)]
                if fault(0.03) and n > 1:  # the same samples in two messages
                    k = rng.randrange(1, n)
                    ms = [message(seq, k, kind), message(seq + k, n - k, kind)]
                if fault(0.03):  # a partial overlap with the samples before
                    d = rng.randrange(1, 5)
                    ms = [message(max(0, seq - d), n + min(d, seq), kind)]
                if fault(0.03) and sent[kind]:  # a duplicate of an earlier message
                    ms.append(rng.choice(sent[kind][-6:]))
                sent[kind] += ms
                (held if fault(0.05) else msgs)[kind].extend(ms)  # delayed: this stream lags a take
            seq += n
        for kind in ("u", "y"):
            if len(msgs[kind]) > 1 and fault(0.05):  # reordered
                i = rng.randrange(len(msgs[kind]) - 1)
                msgs[kind][i], msgs[kind][i + 1] = msgs[kind][i + 1], msgs[kind][i]
        r = rng.random()
        action = "finish" if r < 0.01 else "single" if r < 0.01 + 0.05 * rate else "pop"
        takes.append((msgs["u"], msgs["y"], rng.choice([0.0, 0.0, 0.01, 0.2, 0.6]), action))
    return takes


def drive(seed: int, window: int | None, max_wait: float) -> tuple[int, int]:
    """One scenario through both aligners, compared after every step; (pairs, pairs in runs)."""
    rng = random.Random(seed * 1009 + (window or 0))
    ref, fast = Aligner(window, max_wait), Aligner(window, max_wait)
    now = 0.0
    in_runs = 0
    for k, (ums, yms, dt, action) in enumerate(scenario(rng, 250)):
        now += dt
        assert push_samples(ref, ums, yms, now) == fast.push_runs(ums, yms, now), k
        assert state(ref) == state(fast), k
        if action == "single":  # a single-sample message through push (the runs go sample by sample)
            kind = rng.choice("uy")
            m = message(max(0, (ref.next_seq or 0) + rng.randrange(-3, 8)), 1, kind)
            assert ref.push(kind, m.seq, m.t, m.values[0], now) == fast.push(kind, m.seq, m.t, m.values[0], now)
        if action == "finish":
            a, b = ref.finish(), fast.finish()
        else:
            a, b = ref.pop(now), fast.pop(now)
        in_runs += sum(len(e) for e in b if type(e) is PairRun)
        assert flat(a) == flat(b), k
        assert state(ref) == state(fast), k
    assert flat(ref.finish()) == flat(fast.finish())
    assert state(ref) == state(fast)
    return fast.pairs, in_runs


@pytest.mark.parametrize("window,max_wait", [(None, math.inf), (None, 0.5), (1, 0.0), (3, 0.5), (8, 0.0),
                                             (64, 0.5), (64, math.inf), (4096, 0.5)])
def test_runs_give_the_events_and_counters_of_the_samples(window, max_wait):
    pairs = in_runs = 0
    for seed in range(12):
        p, r = drive(seed, window, max_wait)
        pairs += p
        in_runs += r
    assert in_runs > pairs // 4  # the run path was taken for many of them


@pytest.mark.parametrize("window", [None, 1, 7, 100, 4096])
@pytest.mark.parametrize("lead", [0, 3, 99, 5000])
def test_long_aligned_runs_against_the_window(window, lead):
    # batches longer than the window, u ahead of y by `lead`: pairs decided as push decides them
    rng = random.Random(lead)
    ref, fast = Aligner(window, 0.5), Aligner(window, 0.5)
    nu, ny = lead, 0
    ums0 = [message(0, lead, "u")] if lead else []
    assert push_samples(ref, ums0, [], 0.0) == fast.push_runs(ums0, [], 0.0)
    in_runs = 0
    for _ in range(12):
        n = rng.choice([1, 50, 3000, 9000])
        ums, yms = [message(nu, n, "u")], [message(ny, n + rng.choice([0, 0, 5]), "y")]
        nu += n
        ny += len(yms[0].values)
        assert push_samples(ref, ums, yms, 0.0) == fast.push_runs(ums, yms, 0.0)
        assert state(ref) == state(fast)
        a, b = ref.pop(0.0), fast.pop(0.0)
        in_runs += sum(len(e) for e in b if type(e) is PairRun)
        assert flat(a) == flat(b)
        assert state(ref) == state(fast)
    assert flat(ref.finish()) == flat(fast.finish())
    assert state(ref) == state(fast)
    assert in_runs > 0 or (window is not None and lead >= window)  # else no pair at all
    assert fast.pairs > 0 or (window is not None and lead >= window)


def test_one_stream_alone_past_the_window_is_one_gap():
    al = Aligner(window=10, max_wait=0.5)
    assert al.push_run("u", 0, 0, 1, [float(s) for s in range(1000)], now=0.0) == 1000
    # what push decides: everything below 1000 - 10 + 1 is skipped (one gap, unpaired), 10 are left
    assert al.stats() == {"duplicates": 0, "out_of_order": 0, "late": 0, "unpaired": 990, "gaps": 1,
                          "gap_samples": 990, "restarts": 0, "pairs": 0, "pending": 10}
    assert al.pop(now=0.0) == [Gap(0, 990)]
    al.push_run("y", 990, 5, 1, [-1.0] * 10, now=0.0)
    run, = al.pop(now=0.0)
    assert run.pairs() == [(990 + k, 990 + k, 990.0 + k, 5 + k, -1.0) for k in range(10)]


def test_a_run_of_a_bad_kind_is_a_data_error():
    from online_wiener.errors import DataError

    with pytest.raises(DataError):
        Aligner().push_run("x", 0, 0, 1, [0.0], now=0.0)


def test_runs_of_float64_arrays():
    ref, fast = Aligner(16, 0.5), Aligner(16, 0.5)
    rng = np.random.default_rng(1)
    for s in range(0, 200, 40):
        ums, yms = [Message(s, s, 1, rng.standard_normal(40))], [Message(s, s, 1, rng.standard_normal(40))]
        assert push_samples(ref, ums, yms, 0.0) == fast.push_runs(ums, yms, 0.0) == 80
        a, b = ref.pop(0.0), fast.pop(0.0)
        assert flat(a) == flat(b) and type(b[0]) is PairRun
    assert state(ref) == state(fast)


def test_runs_of_values_that_are_not_floats_go_sample_by_sample():
    ref, fast = Aligner(64, 0.5), Aligner(64, 0.5)
    ums, yms = [Message(0, 0, 1, (1, 2, 3))], [Message(0, 0, 1, (0.5, True, "x"))]
    assert push_samples(ref, ums, yms, 0.0) == fast.push_runs(ums, yms, 0.0) == 6
    a, b = ref.pop(0.0), fast.pop(0.0)
    assert a == b == [(0, 0, 1, 0, 0.5), (1, 1, 2, 1, True), (2, 2, 3, 2, "x")]


def test_runs_that_do_not_fit_int64_or_floats_go_sample_by_sample():
    # t past 2^63 or values that are not floats: the per-sample path, with its own events
    ref, fast = Aligner(64, 0.5), Aligner(64, 0.5)
    big = (1 << 63) - 5
    for al in (ref, fast):
        al.push("u", 0, big, 1.0, 0.0), al.push("y", 0, big, 2.0, 0.0)
    ums, yms = [Message(1, big, 3, (1.0, 2.0, 3.0))], [Message(1, big, 3, (4.0, 5.0, 6.0))]
    assert push_samples(ref, ums, yms, 0.0) == fast.push_runs(ums, yms, 0.0) == 6
    a, b = ref.pop(0.0), fast.pop(0.0)
    assert flat(a) == flat(b) and all(type(e) is tuple for e in b)
    assert b[-1] == (3, big + 6, 3.0, big + 6, 6.0)
