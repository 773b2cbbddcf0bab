"""Property-based tests (hypothesis) of the payload parser, the aligner, the MCAP reader and the
online identifier's per-sample paths.

Each property is checked against an independent statement of the contract:
the parser against a reference validator written from the README's rules,
the aligner against the pairs and counters that follow from the pushed
samples, the reader against the files it is given (every cut or flipped byte
gives a counted read or a RecordingError, nothing else), the identifier's ``update`` against its
``update_many`` of each sample.
"""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from online_wiener.alignment import Aligner, Gap
from online_wiener.contract import MAX_BATCH, Message, PayloadError, batch_payload, parse_payload, sample_payload
from online_wiener.errors import RecordingError
from online_wiener.mcap_io import Recorder, make_metadata, read_recording
from online_wiener.recursive import OnlineIdentifier
from online_wiener.systems import generate, paper_system

INT64 = 1 << 63
REASONS = {"oversized", "not-json", "not-object", "missing", "type", "non-finite", "range"}

json_scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(1 << 70), max_value=1 << 70),
                         st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=5))
json_values = st.recursive(json_scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c,
                                                                                               max_size=4),
                           max_leaves=12)
fields = st.sampled_from(["seq", "t", "value", "values", "dt", "x"])
objects = st.dictionaries(fields, json_values, max_size=6)
numbers = st.one_of(st.integers(min_value=-(1 << 66), max_value=1 << 66), st.floats(allow_nan=False))


def reference(d):
    """The contract's verdict on a decoded JSON value: a Message, or the reason of the rejection."""
    if not isinstance(d, dict):
        return "not-object"

    def integer(name):
        if name not in d:
            return "missing"
        v = d[name]
        if type(v) is not int:
            return "type"
        return v if 0 <= v < INT64 else "range"

    def number(v):
        if type(v) is float:
            return v if math.isfinite(v) else "non-finite"
        if type(v) is int:
            f = float(v) if abs(v) < 1 << 1000 else math.inf
            return f if math.isfinite(f) else "non-finite"
        return "type"

    seq, t = integer("seq"), integer("t")
    for v in (seq, t):
        if isinstance(v, str):
            return v
    if "values" in d:
        if "value" in d:
            return "type"
        dt = integer("dt")
        if isinstance(dt, str):
            return dt
        vals = d["values"]
        if type(vals) is not list:
            return "type"
        if not vals:
            return "range"
        if len(vals) > MAX_BATCH:
            return "oversized"
        if seq + len(vals) > INT64 or t + len(vals) * dt >= INT64:
            return "range"
        out = [number(v) for v in vals]
        bad = [v for v in out if isinstance(v, str)]
        return bad[0] if bad else Message(seq, t, dt, tuple(out))
    if "value" not in d:
        return "missing"
    v = number(d["value"])
    return v if isinstance(v, str) else Message(seq, t, 0, (v,))


def verdict(data):
    try:
        return parse_payload(data)
    except PayloadError as exc:
        assert exc.reason in REASONS and "\n" not in str(exc) and len(str(exc)) < 200
        return exc.reason


@settings(max_examples=400, deadline=None)
@given(objects)
def test_parser_agrees_with_the_reference_validator(d):
    assert verdict(json.dumps(d).encode()) == reference(d)


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=200))
def test_parser_is_total_on_any_bytes(data):
    out = verdict(data)
    assert isinstance(out, Message) or out in REASONS


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=0, max_value=1 << 70), st.integers(min_value=-(1 << 70), max_value=1 << 70),
       st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(-(1 << 80), 1 << 80)),
       st.integers(min_value=0, max_value=5000))
def test_canonical_fast_path_agrees_with_json(seq, t, value, digits):
    text = f'{{"seq":{seq},"t":{t},"value":{value!r}}}'
    if digits > 4000:  # numbers with thousands of digits
        text = f'{{"seq":{"9" * digits},"t":0,"value":1.0}}'
    assert verdict(text.encode()) == verdict(text)  # bytes take the regex fast path, str never


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 1 << 40), st.integers(0, 1 << 40), st.integers(0, 10 ** 6),
       st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=50))
def test_batches_round_trip(seq, t, dt, values):
    m = parse_payload(batch_payload(seq, t, dt, values))
    assert m == Message(seq, t, dt, tuple(values)) or (m.values == tuple(values) and seq + len(values) <= INT64)


# ------------------------------------------------------------------ aligner
pushes = st.lists(st.tuples(st.sampled_from("uy"), st.integers(0, 60)), max_size=300)


def run_aligner(events, window, max_wait=0.0, chunk=7):
    al = Aligner(window=window, max_wait=max_wait)
    out = []
    kept = 0
    for k, (kind, seq) in enumerate(events):
        if al.push(kind, seq, seq * 10 + (kind == "y"), float(seq) + (0.5 if kind == "y" else 0.0), now=k * 0.01):
            kept += 1
        if k % chunk == 0:
            out += al.pop(now=k * 0.01)
    out += al.finish()
    return al, out, kept


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(pushes, st.sampled_from([None, 1, 3, 8, 1000]), st.sampled_from([0.0, 0.05, math.inf]))
def test_aligner_pairs_and_counters_follow_from_the_pushes(events, window, max_wait):
    al, out, kept = run_aligner(events, window, max_wait)
    pairs = [e for e in out if type(e) is tuple]
    seqs = [p[0] for p in pairs]
    if al.restarts == 0:
        assert seqs == sorted(set(seqs))  # in seq order, each at most once
    for s, tu, uv, ty, yv in pairs:  # u and y of the same seq, with their own times and values
        assert (tu, uv, ty, yv) == (s * 10, float(s), s * 10 + 1, float(s) + 0.5)
        assert ("u", s) in events and ("y", s) in events
    # every push is kept, a duplicate or late; every kept sample is paired or unpaired
    assert kept + al.duplicates + al.late == len(events)
    assert kept == 2 * al.pairs + al.unpaired and al.pending == 0
    assert al.pairs == len(pairs)
    gaps = [e for e in out if type(e) is Gap]
    assert al.gaps <= len(gaps) + al.restarts and al.gap_samples >= sum(g.resume - g.first for g in gaps
                                                                         if not g.restart)
    if window is None and max_wait == math.inf:  # a recording: every seq present on both streams is paired
        both = {s for k, s in events if k == "u"} & {s for k, s in events if k == "y"}
        assert set(seqs) == both


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 10 ** 9), min_size=1, max_size=200), st.sampled_from([1, 16, 256]))
def test_aligner_buffer_stays_within_the_window(seqs, window):
    al = Aligner(window=window, max_wait=0.1)
    for k, s in enumerate(seqs):
        al.push("u", s, 0, 0.0, now=float(k))
        al.pop(now=float(k))
        assert al.pending <= 2 * window


# ------------------------------------------------------------------- reader
@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("prop") / "small.mcap"
    with Recorder(path, metadata=make_metadata((1, 1, 2), {}), chunk_size=512) as rec:
        for s in range(120):
            rec.write_sample("p", "u", s, s * 1000, 0.01 * s)
            rec.write_sample("p", "y", s, s * 1000, -0.01 * s)
    return path.read_bytes()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_reader_is_total_on_cut_and_flipped_files(small_recording, tmp_path, data):
    raw = bytearray(small_recording)
    cut = data.draw(st.integers(0, len(raw)))
    flips = data.draw(st.lists(st.tuples(st.integers(0, len(raw) - 1), st.integers(1, 255)), max_size=4))
    for pos, x in flips:
        raw[pos] ^= x
    p = tmp_path / "mutant.mcap"
    p.write_bytes(bytes(raw[:cut]))
    try:
        rec = read_recording(p)
    except RecordingError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 600
        return
    d = rec.plant()
    assert d.n <= 120 and list(d.seq) == sorted(set(d.seq.tolist()))
    assert all(v >= 0 for v in d.counts.values())
    if rec.truncated:
        assert rec.stopped_at and len(rec.stopped_at) < 400


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from("uy"), st.integers(0, 40), st.sampled_from(["ok", "nan", "junk"])),
                min_size=1, max_size=120))
def test_reader_counts_follow_from_the_file(tmp_path, samples):
    path = tmp_path / "policy.mcap"
    with Recorder(path, metadata=make_metadata((1, 1, 2), {})) as rec:
        rec.write_encoded("p", "u", b"[]", 0, 0)  # both channels exist: two invalid messages
        rec.write_encoded("p", "y", b"[]", 0, 0)
        for kind, s, how in samples:
            payload = {"ok": sample_payload(s, s, s + 0.25), "nan": sample_payload(s, s, math.nan),
                       "junk": b'{"seq": %d, "t": "x", "value": 1}' % s}[how]
            rec.write_encoded("p", kind, payload, s, s)
    d = read_recording(path).plant()
    seen = {"u": set(), "y": set()}
    dup = 0
    for kind, s, how in samples:
        if how == "ok":
            if s in seen[kind]:
                dup += 1
            seen[kind].add(s)
    both = sorted(seen["u"] & seen["y"])
    assert d.seq.tolist() == both and d.u.tolist() == [s + 0.25 for s in both]
    assert d.counts["duplicates"] == dup
    assert d.counts["nonfinite"] == sum(h == "nan" for _k, _s, h in samples)
    assert d.counts["invalid"] == 2 + sum(h == "junk" for _k, _s, h in samples)
    assert d.counts["unpaired"] == len(seen["u"] ^ seen["y"])
    breaks = sum(1 for a, b in zip(both, both[1:]) if b != a + 1)
    lowest = min(seen["u"] | seen["y"], default=None)
    assert d.counts["gaps"] == breaks + (1 if both and lowest < both[0] else 0)
    assert d.segment_starts == [k + 1 for k, (a, b) in enumerate(zip(both, both[1:])) if b != a + 1]


# --------------------------------------------------------- cost per sample
class _CountingInt(int):
    """An int that counts its order comparisons (what a scan of the buffer would do per key)."""

    calls = 0

    def __lt__(self, other):
        _CountingInt.calls += 1
        return int.__lt__(self, other)

    def __le__(self, other):
        _CountingInt.calls += 1
        return int.__le__(self, other)

    def __gt__(self, other):
        _CountingInt.calls += 1
        return int.__gt__(self, other)

    def __ge__(self, other):
        _CountingInt.calls += 1
        return int.__ge__(self, other)


def test_aligner_cost_per_sample_does_not_grow_with_the_buffer():
    # a stream far ahead of the other (a one-sided batch), then a stalled pop loop over a full buffer
    al = Aligner(window=4096, max_wait=1.0)
    _CountingInt.calls = 0
    m = 40_000
    for s in range(m):
        al.push("u", _CountingInt(s), 0, 0.0, now=0.0)
    per_sample = _CountingInt.calls / m
    assert al.pending == 4096 and al.unpaired == m - 4096
    assert per_sample < 60, per_sample  # a scan of the buffer would cost ~4096 per sample
    al = Aligner(window=1 << 20, max_wait=1.0)
    for s in range(1, 20_001):  # seq 0 missing on y: every later pair waits for max_wait
        al.push("u", _CountingInt(s), 0, 0.0, now=0.0)
        al.push("y", _CountingInt(s), 0, 0.0, now=0.0)
    al.push("u", _CountingInt(0), 0, 0.0, now=0.0)
    _CountingInt.calls = 0
    for _k in range(1000):
        assert al.pop(now=0.5) == []
    assert _CountingInt.calls / 1000 < 20, _CountingInt.calls
    assert len(al.pop(now=2.0)) == 1 + 20_000  # the gap at 0, then every pair


# ------------------------------------------------------------------ the identifier's plain samples
_WARM: dict[str, object] = {}


def _warm_state():
    """The state of an identifier after 3000 samples of the paper system (stage ml), and the data
    that follows; made once."""
    if not _WARM:
        d = generate(paper_system(), 6000, 0.025, seed=21)
        ident = OnlineIdentifier(2, 2, 5)
        ident.update_many(d.u[:3000], d.y[:3000])
        _WARM.update(state=json.dumps(ident.state_dict(), allow_nan=False), u=d.u[3000:].tolist(), y=d.y[3000:].tolist())
    return _WARM


identifier_ops = st.lists(st.one_of(
    st.tuples(st.just("update"), st.integers(1, 80)), st.tuples(st.just("many"), st.integers(1, 80)),
    st.tuples(st.just("nan"), st.just(0)), st.tuples(st.just("restart"), st.just(0)),
    st.tuples(st.just("forgetting"), st.sampled_from([1.0, 0.999, 0.995])), st.tuples(st.just("freeze"), st.just(0)),
    st.tuples(st.just("unfreeze"), st.just(0)), st.tuples(st.just("aux"), st.just(0)),
    st.tuples(st.just("resume"), st.just(0))), min_size=1, max_size=12)


@settings(max_examples=60, deadline=None)
@given(identifier_ops)
@example([("update", 2), ("nan", 0), ("update", 2)])  # a rejection between a block's folds and its statistics
def test_update_gives_the_bits_of_update_many_in_any_sequence_of_calls(ops):
    """``update`` sample by sample (plain samples included: one compiled call, the snapshot from
    the fields the sample before left) gives, after any sequence of calls that change the
    identifier, the estimates and the state of the same calls with ``update_many`` of each
    sample (which never takes the plain way)."""
    w = _warm_state()
    a, b = (OnlineIdentifier.from_state_dict(json.loads(w["state"])) for _ in range(2))
    u, y = w["u"], w["y"]
    i = 0
    for op, arg in ops:
        if op in ("update", "many"):
            for _ in range(arg):
                if i == len(u):
                    break
                ea = a.update(u[i], y[i]) if op == "update" else a.update_many(u[i : i + 1], y[i : i + 1])
                eb = b.update_many([u[i]], [y[i]])
                i += 1
            assert ea.to_dict() == eb.to_dict() and ea.theta.tobytes() == eb.theta.tobytes(), (op, i)
        elif op == "nan":
            assert a.update(math.nan, 0.1).to_dict() == b.update_many([math.nan], [0.1]).to_dict()
        elif op == "restart":
            a.restart_lags()
            b.restart_lags()
        elif op == "forgetting":
            a.set_option("forgetting", arg)
            b.set_option("forgetting", arg)
        elif op in ("freeze", "unfreeze"):
            getattr(a, op)()
            getattr(b, op)()
        elif op == "aux":
            a.set_auxiliary([-1.5, 0.6], [0.4, -0.3], hold=False)
            b.set_auxiliary([-1.5, 0.6], [0.4, -0.3], hold=False)
        else:  # a's state saved and resumed
            a = OnlineIdentifier.from_state_dict(json.loads(json.dumps(a.state_dict(), allow_nan=False)))
    assert json.dumps(a.state_dict()) == json.dumps(b.state_dict())
