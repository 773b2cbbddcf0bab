"""Unit tests of online_wiener.transport: payload parsing, u/y alignment, queue counters, Zenoh config."""

from __future__ import annotations

import json
import threading
import time

import pytest

from online_wiener.errors import ConfigError
from online_wiener.transport import (
    DEFAULT_ENDPOINT,
    MAX_BATCH,
    Aligner,
    BoundedQueue,
    Gap,
    Inbox,
    Message,
    PayloadError,
    batch_payload,
    close_session,
    free_port,
    loopback_endpoint,
    open_session,
    parse_payload,
    wait_matching,
    zenoh_config,
)
from online_wiener.mcap_io import sample_payload


# ------------------------------------------------------------------ parsing
def test_single_and_batch_messages_parse():
    assert parse_payload(b'{"seq": 3, "t": 7, "value": -0.25}') == Message(3, 7, 0, (-0.25,))
    assert parse_payload(sample_payload(9, 123, 1e-300)) == Message(9, 123, 0, (1e-300,))
    m = parse_payload(b'{"seq": 10, "t": 1000, "dt": 5, "values": [1, 0.5, -2]}')
    assert list(m.samples()) == [(10, 1000, 1.0), (11, 1005, 0.5), (12, 1010, -2.0)]
    vals = [0.1 * k for k in range(50)]
    assert parse_payload(batch_payload(4, 8, 2, vals)).values == tuple(vals)  # exact round trip
    # unknown fields are ignored (forward compatible)
    assert parse_payload(b'{"seq": 0, "t": 0, "value": 1, "unit": "V"}').values == (1.0,)


@pytest.mark.parametrize("values, expect", [
    ("[1e308, 1e308, -1e308]", (1e308, 1e308, -1e308)),  # each finite, their sum is not: accepted
    ("[0.5, 1e400]", "non-finite"),                      # a literal past a double: rejected
    ("[-1e400, 1e400]", "non-finite"),
    ("[0.5, null]", "type"),
    ("[0.5, true]", "type"),
    ("[0.5, 2]", (0.5, 2.0)),
])
def test_batch_values_are_checked_as_one_by_one(values, expect):
    payload = ('{"seq": 0, "t": 0, "dt": 1, "values": %s}' % values).encode()
    if isinstance(expect, str):
        with pytest.raises(PayloadError) as err:
            parse_payload(payload)
        assert err.value.reason == expect
    else:
        m = parse_payload(payload)
        assert m.values == expect and all(type(v) is float for v in m.values)


@pytest.mark.parametrize("payload, reason", [
    (b"not json at all", "not-json"),
    (b"\xff\xfe\x00", "not-json"),
    (b"", "not-json"),
    (b"[1, 2]", "not-object"),
    (b'"text"', "not-object"),
    (b'{"t": 0, "value": 1.0}', "missing"),
    (b'{"seq": 0, "value": 1.0}', "missing"),
    (b'{"seq": 0, "t": 0}', "missing"),
    (b'{"seq": "1", "t": 0, "value": 1.0}', "type"),
    (b'{"seq": 1.0, "t": 0, "value": 1.0}', "type"),
    (b'{"seq": true, "t": 0, "value": 1.0}', "type"),
    (b'{"seq": 0, "t": 0, "value": "1.0"}', "type"),
    (b'{"seq": 0, "t": 0, "value": false}', "type"),
    (b'{"seq": 0, "t": 0, "value": null}', "type"),
    (b'{"seq": 0, "t": 0, "value": [1]}', "type"),
    (b'{"seq": -1, "t": 0, "value": 1.0}', "range"),
    (b'{"seq": 0, "t": -5, "value": 1.0}', "range"),
    (b'{"seq": 99999999999999999999, "t": 0, "value": 1.0}', "range"),
    (b'{"seq": 0, "t": 0, "value": NaN}', "non-finite"),
    (b'{"seq": 0, "t": 0, "value": Infinity}', "non-finite"),
    (b'{"seq": 0, "t": 0, "value": -Infinity}', "non-finite"),
    (b'{"seq": 0, "t": 0, "value": 1e400}', "non-finite"),
    (b'{"seq": 0, "t": 0, "value": ' + b"9" * 400 + b"}", "non-finite"),
    (b'{"seq": 0, "t": 0, "dt": 1, "values": []}', "range"),
    (b'{"seq": 0, "t": 0, "values": [1.0]}', "missing"),
    (b'{"seq": 0, "t": 0, "dt": 1.5, "values": [1.0]}', "type"),
    (b'{"seq": 0, "t": 0, "dt": -1, "values": [1.0]}', "range"),
    (b'{"seq": 0, "t": 0, "dt": 1, "values": 1.0}', "type"),
    (b'{"seq": 0, "t": 0, "dt": 1, "values": [1.0, "x"]}', "type"),
    (b'{"seq": 0, "t": 0, "dt": 1, "values": [1.0, NaN]}', "non-finite"),
    (b'{"seq": 0, "t": 0, "dt": 1, "values": [1.0], "value": 1.0}', "type"),
    (b"[" * 100000 + b"]" * 100000, "not-json"),
])
def test_malformed_payloads_are_rejected_with_a_reason(payload, reason):
    with pytest.raises(PayloadError) as ei:
        parse_payload(payload)
    assert ei.value.reason == reason
    assert "\n" not in str(ei.value)


@pytest.mark.parametrize("payload", [
    b'{"seq":0,"t":0,"value":0.5}', b'{"seq":12,"t":34,"value":-7}', b'{"seq":1,"t":2,"value":-0.0}',
    b'{"seq":1,"t":2,"value":2.5E-310}', b'{"seq":1,"t":2,"value":123456789012345678901234567890}',
    b'{"seq":9223372036854775807,"t":0,"value":1.5}', b'{"seq":9223372036854775808,"t":0,"value":1.5}',
    b'{"seq":0,"t":9223372036854775808,"value":1.5}', b'{"seq":0,"t":-1,"value":1.5}',
    b'{"seq":0,"t":0,"value":1e400}', b'{"seq":0,"t":0,"value":-1e309}', b'{"seq":00,"t":0,"value":1.0}',
])
def test_canonical_fast_path_agrees_with_the_json_path(payload):
    # bytes in the canonical form take a regex fast path; a str always goes through json
    def outcome(data):
        try:
            m = parse_payload(data)
            return ("ok", m.seq, m.t, m.dt, [float.hex(v) for v in m.values])
        except PayloadError as exc:
            return ("error", exc.reason)

    assert outcome(payload) == outcome(payload.decode())


def test_oversized_payload_and_batch():
    big = b'{"seq": 0, "t": 0, "value": 1.0' + b" " * 2000 + b"}"
    with pytest.raises(PayloadError) as ei:
        parse_payload(big, max_bytes=1000)
    assert ei.value.reason == "oversized"
    assert parse_payload(big).values == (1.0,)
    with pytest.raises(PayloadError) as ei:
        parse_payload(batch_payload(0, 0, 1, [0.0] * (MAX_BATCH + 1)), max_bytes=10**9)
    assert ei.value.reason == "oversized"


# ---------------------------------------------------------------- alignment
def _pairs(events):
    return [e[0] for e in events if not isinstance(e, Gap)]


def _push_both(al, seqs, now=0.0):
    for s in seqs:
        al.push("u", s, s * 10, float(s), now)
        al.push("y", s, s * 10 + 1, -float(s), now)


def test_in_order_pairs_carry_both_values_and_times():
    al = Aligner(window=16)
    _push_both(al, range(5))
    ev = al.pop(0.0)
    assert ev == [(s, s * 10, float(s), s * 10 + 1, -float(s)) for s in range(5)]
    assert al.pairs == 5 and al.pending == 0 and al.next_seq == 5


def test_reordered_streams_are_aligned_by_seq():
    al = Aligner(window=64)
    order = [3, 0, 2, 1, 7, 5, 4, 6]
    for s in order:
        al.push("y", s, 0, -float(s), 0.0)
    for s in reversed(order):
        al.push("u", s, 0, float(s), 0.0)
    ev = al.pop(0.0)
    assert _pairs(ev) == list(range(8))
    assert all(e[2] == -e[4] == float(e[0]) for e in ev)
    assert al.duplicates == al.late == al.gaps == 0


def test_pairs_wait_for_the_partner_without_a_gap():
    al = Aligner(window=64, max_wait=0.1)
    al.push("u", 0, 0, 0.0, 0.0)
    al.push("u", 1, 0, 1.0, 0.0)
    assert al.pop(10.0) == []          # y missing everywhere: nothing to skip to
    al.push("y", 1, 0, 1.0, 10.0)      # later pair complete, 0 incomplete: wait max_wait
    assert al.pop(10.05) == []
    al.push("y", 0, 0, 0.0, 10.06)
    assert _pairs(al.pop(10.06)) == [0, 1]
    assert al.gaps == 0


def test_duplicates_pending_and_processed_are_dropped_and_counted():
    al = Aligner(window=64)
    al.push("u", 0, 0, 1.0, 0.0)
    assert al.push("u", 0, 0, 2.0, 0.0) is False      # pending duplicate: first one wins
    al.push("y", 0, 0, 3.0, 0.0)
    assert al.pop(0.0) == [(0, 0, 1.0, 0, 3.0)]
    assert al.push("y", 0, 0, 3.0, 0.0) is False      # already used
    assert al.duplicates == 2 and al.pending == 0


def test_gap_after_max_wait_skips_missing_and_counts_late():
    al = Aligner(window=64, max_wait=0.5)
    _push_both(al, [0, 1, 2, 6, 7])
    assert _pairs(al.pop(0.0)) == [0, 1, 2]
    assert al.pop(0.4) == []                           # still waiting for 3..5
    ev = al.pop(0.6)
    assert ev[0] == Gap(3, 6, False) and _pairs(ev) == [6, 7]
    assert (al.gaps, al.gap_samples) == (1, 3)
    # a skipped sample that arrives now is late, an old used one a duplicate
    assert al.push("u", 4, 0, 0.0, 1.0) is False
    assert al.push("y", 1, 0, 0.0, 1.0) is False
    assert (al.late, al.duplicates) == (1, 1)


def test_half_present_sample_in_a_gap_is_dropped():
    al = Aligner(window=64, max_wait=0.1)
    _push_both(al, [0])
    al.push("u", 1, 0, 0.0, 0.0)                       # y_1 lost
    _push_both(al, [2, 3])
    al.pop(0.0)
    ev = al.pop(1.0)
    assert ev[0] == Gap(1, 2, False) and _pairs(ev) == [2, 3]
    assert al.pending == 0
    al.push("y", 1, 0, 0.0, 1.0)
    assert al.late == 1


def test_window_bounds_memory_and_forces_a_gap():
    al = Aligner(window=8, max_wait=100.0)
    _push_both(al, [0])
    for s in range(2, 40):                             # seq 1 never comes
        al.push("u", s, 0, 0.0, 0.0)
        al.push("y", s, 0, 0.0, 0.0)
        assert al.pending <= 2 * al.window
    ev = al.pop(0.0)
    assert ev[1] == Gap(1, 2, False)
    assert _pairs(ev) == [0] + list(range(2, 40))


def test_jump_far_ahead_is_one_gap():
    al = Aligner(window=16, max_wait=100.0)
    _push_both(al, range(3))
    _push_both(al, [1000, 1001])
    ev = al.pop(0.0)
    assert [e for e in ev if isinstance(e, Gap)] == [Gap(3, 1000, False)]
    assert _pairs(ev) == [0, 1, 2, 1000, 1001]
    assert al.gap_samples == 997


def test_source_restart_is_detected():
    al = Aligner(window=16)
    _push_both(al, range(100))
    al.pop(0.0)
    _push_both(al, range(5))                           # the plant restarted at seq 0
    ev = al.pop(0.0)
    assert ev[0] == Gap(100, 0, True)
    assert _pairs(ev) == list(range(5))
    assert al.restarts == 1 and al.duplicates == 0


def test_force_returns_every_complete_pair():
    al = Aligner(window=64, max_wait=100.0)
    _push_both(al, [0, 2, 5])
    assert _pairs(al.pop(0.0)) == [0]
    ev = al.pop(0.0, force=True)
    assert ev == [Gap(1, 2, False), (2, 20, 2.0, 21, -2.0), Gap(3, 5, False), (5, 50, 5.0, 51, -5.0)]


def test_start_is_the_lowest_seq_before_the_first_pair_and_earlier_ones_are_late():
    al = Aligner(window=64, max_wait=0.5)
    al.push("y", 51, 0, 0.0, 0.0)
    _push_both(al, [50])                               # lower seq before any pair: start there
    assert _pairs(al.pop(0.0)) == [50]
    al.push("u", 49, 0, 0.0, 0.0)                      # after the first pair: late
    al.push("u", 51, 0, 0.0, 0.0)
    assert _pairs(al.pop(0.0)) == [51]
    assert al.late == 1 and al.gaps == 0


def test_aligner_rejects_bad_configuration():
    with pytest.raises(ConfigError):
        Aligner(window=0)
    with pytest.raises(ConfigError):
        Aligner(max_wait=float("nan"))


# -------------------------------------------------------------------- queue
def test_bounded_queue_counts_every_refused_item():
    q = BoundedQueue(100)
    n_threads, per = 4, 500
    taken = []

    def produce():
        taken.append(sum(q.put(i) for i in range(per)))

    ts = [threading.Thread(target=produce) for _ in range(n_threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    got = q.get_many(10**6, timeout=0.0)
    assert len(got) == sum(taken)
    assert sum(taken) + q.dropped == n_threads * per
    assert q.dropped > 0 and q.high_water <= 100 + n_threads


def test_bounded_queue_wakes_a_waiting_consumer():
    q = BoundedQueue(10)
    out = []
    t = threading.Thread(target=lambda: out.extend(q.get_many(10, timeout=30.0)))
    t.start()
    q.put("x")
    t.join(timeout=10.0)
    assert out == ["x"]


@pytest.fixture
def sessions():
    """Two real Zenoh sessions on a free loopback port (a listening peer and a client)."""
    ep = loopback_endpoint(free_port())
    a = open_session(zenoh_config(listen=[ep]))
    b = open_session(zenoh_config(connect=[ep]))
    ents = []
    try:
        yield a, b, ents
    finally:
        close_session(b, ents)
        close_session(a)


def _delivered(a, b, ents, timeout=10.0):
    """Return once everything ``b`` published before this call has reached ``a``'s subscribers.

    A marker put after the samples on the same link (same priority, FIFO) is seen last, so the
    samples are in the receive channels by then, however slow the machine.
    """
    seen = threading.Event()
    sub = a.declare_subscriber("marker/done", lambda _s: seen.set())
    pub = b.declare_publisher("marker/done")
    ents += [pub, sub]
    assert wait_matching([pub], timeout)
    pub.put(b"1")
    assert seen.wait(timeout), "the marker did not arrive"


def _take_all(inbox, n, timeout=10.0):
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        got = inbox.take(1000)
        out += got
        if not got:
            time.sleep(0.01)
    return out


def test_inbox_takes_both_streams_in_turns_names_plants_and_skips_oversized(sessions):
    a, b, ents = sessions
    inbox = Inbox(a, "w", ["fixed", "p$*"], capacity=1000, max_payload=64)
    pubs = {k: b.declare_publisher(k) for k in ("w/fixed/u", "w/fixed/y", "w/p7/u", "w/p7/y")}
    ents += list(pubs.values())
    assert wait_matching(pubs.values(), 10.0)
    for i in range(40):
        pubs["w/fixed/u"].put(sample_payload(i, i, 0.5))
    for i in range(40):
        pubs["w/fixed/y"].put(sample_payload(i, i, 0.25))
    pubs["w/p7/y"].put(b"x" * 65)  # larger than max_payload: not copied
    pubs["w/p7/u"].put(sample_payload(0, 0, 1.0))
    _delivered(a, b, ents)  # everything in the channels before the first take
    got = _take_all(inbox, 82)
    assert len(got) == 82
    fixed = [(kind, data) for plant, kind, data in got if plant == "fixed"]
    assert [d for k, d in fixed if k == "u"] == [sample_payload(i, i, 0.5) for i in range(40)]
    assert [d for k, d in fixed if k == "y"] == [sample_payload(i, i, 0.25) for i in range(40)]
    # in turns: the y stream is not left behind the whole u backlog
    first_y = next(j for j, (k, _) in enumerate(fixed) if k == "y")
    assert first_y <= 8
    assert sorted((p, k, d) for p, k, d in got if p == "p7") == [("p7", "u", sample_payload(0, 0, 1.0)),
                                                                 ("p7", "y", None)]
    inbox.undeclare()
    assert inbox.take() == []  # undeclared: nothing, no error


def test_inbox_full_channel_drops_the_oldest(sessions):
    a, b, ents = sessions
    inbox = Inbox(a, "w", ["q"], capacity=5)
    pu = b.declare_publisher("w/q/u")
    ents.append(pu)
    assert wait_matching([pu], 10.0)
    for i in range(50):
        pu.put(sample_payload(i, i, 0.0))
    _delivered(a, b, ents)
    got = [d for _, _, d in inbox.take()]
    assert got == [sample_payload(i, i, 0.0) for i in range(45, 50)]
    inbox.undeclare()


def test_inbox_rejects_a_zero_capacity(sessions):
    with pytest.raises(ConfigError, match="queue size"):
        Inbox(sessions[0], "w", ["x"], capacity=0)


# ------------------------------------------------------------------- config
def _j(cfg, k):
    return json.loads(cfg.get_json(k))


def test_default_config_is_loopback_client_without_scouting():
    c = zenoh_config()
    assert _j(c, "mode") == "client"
    assert _j(c, "connect/endpoints") == [DEFAULT_ENDPOINT]
    assert _j(c, "listen/endpoints") == []
    assert _j(c, "scouting/multicast/enabled") is False
    assert _j(c, "scouting/gossip/enabled") is False


def test_listen_makes_a_peer_and_router_defaults_to_loopback():
    c = zenoh_config(listen=["tcp/127.0.0.1:7999"])
    assert _j(c, "mode") == "peer" and _j(c, "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert _j(c, "connect/endpoints") == []
    r = zenoh_config(mode="router")
    assert _j(r, "listen/endpoints") == [DEFAULT_ENDPOINT]
    assert _j(r, "scouting/multicast/enabled") is False


def test_passthrough_config_is_kept_and_flags_override_it():
    base = {"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:7001"]},
            "scouting": {"multicast": {"enabled": True}}, "transport": {"link": {"tx": {"lease": 5000}}}}
    c = zenoh_config(base)
    assert _j(c, "scouting/multicast/enabled") is True       # explicit choice of the configuration file
    assert _j(c, "scouting/gossip/enabled") is False
    assert _j(c, "transport/link/tx/lease") == 5000
    c = zenoh_config(base, mode="client", connect=["tcp/127.0.0.1:7002"])
    assert _j(c, "mode") == "client" and _j(c, "connect/endpoints") == ["tcp/127.0.0.1:7002"]
    assert base["mode"] == "peer"                              # not modified


@pytest.mark.parametrize("kw", [{"mode": "satellite"}, {"connect": ["127.0.0.1:7447"]},
                                {"connect": [""]}, {"base": {"scouting": 3}}, {"base": {"no_such_key": 1}}])
def test_bad_config_is_a_one_line_config_error(kw):
    base = kw.pop("base", None)
    with pytest.raises(ConfigError) as ei:
        zenoh_config(base, **kw)
    assert "\n" not in str(ei.value)
