"""Integration tests of the Zenoh identifier service on real Zenoh sessions.

The service runs in a subprocess (``python -m online_wiener.cli serve``); the
test talks to it with plain zenoh-python sessions (publisher, subscriber,
queries) through a router on a free loopback port.  Every session has
multicast scouting off and loopback endpoints only.  Waits are poll loops with
deadlines on observable conditions (matching subscribers, status counters).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from servicetools import DEADLINE, ClientSession, Service, wait_until
from online_wiener.mcap_io import encode, estimate_message, read_recording, sample_payload
from online_wiener.recursive import OnlineIdentifier
from online_wiener.systems import generate, paper_system
from online_wiener.transport import (
    ROUTER_PROGRAM,
    batch_payload,
    free_port,
    loopback_endpoint,
    wait_matching,
)

from online_wiener.service import config_from_file, load_config_file
from online_wiener.errors import ConfigError



# ------------------------------------------------------------------ helpers
class Client(ClientSession):
    """A plain zenoh-python client session of the test."""

    def __init__(self, ep, prefix="wiener"):
        super().__init__(ep)
        self.prefix = prefix
        self.estimates = {}

    def publisher(self, plant, kind):
        return self.blocking_publisher(f"{self.prefix}/{plant}/{kind}")

    def pubs(self, plant):
        pu, py = self.publisher(plant, "u"), self.publisher(plant, "y")
        assert wait_matching([pu, py], DEADLINE), "the service did not subscribe"
        return pu, py

    def subscribe_estimates(self, pattern="*"):
        def on(sample):
            plant = str(sample.key_expr).split("/")[-2]
            with self._lock:
                self.estimates.setdefault(plant, []).append(sample.payload.to_bytes())

        self.ents.append(self.session.declare_subscriber(f"{self.prefix}/{pattern}/estimate", on))

    def got(self, plant):
        with self._lock:
            return list(self.estimates.get(plant, []))

    def query(self, plant, kind="status", timeout=3.0):
        out = []
        for rep in self.session.get(f"{self.prefix}/{plant}/{kind}", timeout=timeout):
            if rep.ok is not None:
                out.append(json.loads(rep.ok.payload.to_bytes()))
        return out

    def status(self, plant):
        r = self.query(plant, "status")
        return r[0] if r else None

    def wait_status(self, plant, cond, what, timeout=DEADLINE):
        return self.wait_for(lambda: self.status(plant), cond, what, timeout)


def send(pu, py, d, seqs, t0=1_000_000_000):
    for s in seqs:
        pu.put(sample_payload(s, t0 + s * 1000, d.u[s]))
        py.put(sample_payload(s, t0 + s * 1000, d.y[s]))


def offline_replay(path, plant):
    """Replay a recording with OnlineIdentifier (recorded orders/options, lags restarted at gaps)."""
    rec = read_recording(path, plant=plant)
    pd = rec.plant(plant)
    ident = OnlineIdentifier(*rec.orders, **rec.options)
    starts = [0] + list(pd.segment_starts) + [pd.n]
    est = None
    for k in range(len(starts) - 1):
        if k > 0:
            ident.restart_lags()
        est = ident.update_many(pd.u[starts[k]:starts[k + 1]], pd.y[starts[k]:starts[k + 1]])
    return rec, pd, encode(estimate_message(est, int(pd.seq[-1]), int(pd.t[-1])))


@pytest.fixture
def data():
    return generate(paper_system(), 3000, 0.025, seed=7)


# ------------------------------------------------------------ configuration
def test_config_file_json5_sections_and_overrides(tmp_path):
    f = tmp_path / "svc.json5"
    f.write_text(textwrap.dedent("""\
        {
          // Zenoh passthrough
          zenoh: { mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] }, },
          service: { plant: "line-$*", every: 5, orders: [1, 1, 2], },
          identifier: { forgetting: 0.999, },
        }
    """))
    doc = load_config_file(str(f))
    assert doc["zenoh"]["connect"]["endpoints"] == ["tcp/127.0.0.1:7999"]
    cfg = config_from_file(str(f), every=7)
    assert cfg.plants == ["line-$*"] and cfg.every == 7 and cfg.orders == (1, 1, 2)
    assert cfg.options == {"forgetting": 0.999}
    zc = cfg.zenoh_config()
    assert json.loads(zc.get_json("scouting/multicast/enabled")) is False
    bad = tmp_path / "bad.json5"
    for text, needle in [("{service: {every: }}", "invalid JSON5"), ("{services: {}}", "unknown section"),
                         ("{service: {evry: 3}}", "unknown service option"),
                         ("{identifier: {forget: 1}}", "unknown identifier option"),
                         ("{service: {every: 0}}", "every must be"), ("[1]", "object")]:
        bad.write_text(text)
        with pytest.raises(ConfigError, match=needle) as ei:
            config_from_file(str(bad))
        assert "\n" not in str(ei.value)
    for plants in (["a/b"], ["**"], ["line-**"], [""]):
        with pytest.raises(ConfigError, match="invalid plant"):
            config_from_file(None, plants=plants)


def test_serve_bad_arguments_exit_2_without_traceback(tmp_path):
    for args in (["--orders", "0", "1", "1"], ["--connect", "nonsense"], ["--config", str(tmp_path / "none.json5")],
                 # an option only the identifier refuses (p0 of the wrong size): before anything is opened
                 ["--option", "p0=[[1, 2], [2, 1]]", "--record", str(tmp_path / "rec")]):
        p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "serve", *args],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not list((tmp_path / "rec").glob("*.mcap"))  # no recording was begun


# -------------------------------------------------------------- integration
@pytest.mark.integration
def test_estimates_arrive_live_equals_replay_and_sigterm_leaves_complete_mcap(router, data, tmp_path):
    recdir = tmp_path / "rec"
    svc = Service(tmp_path, "--connect", router, "--plant", "p1", "--record", str(recdir), "--every", "10")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("p1")
        n = 1995  # not a multiple of K: the last estimate comes from the shutdown
        send(pu, py, data, range(n))
        st = cl.wait_status("p1", lambda s: s["pairs"] == n, "all pairs aligned")
        wait_until(lambda: len(cl.got("p1")) >= n // 10, what="estimates")
        assert st["rejected"] == 0 and st["gaps"] == 0
        assert cl.query("p1", "model")[0]["n"] == (n // 10) * 10
        rc, secs = svc.terminate_timed()
        assert rc == 0, svc.log()
        assert secs < 2.0, f"shutdown took {secs:.2f} s"
        final = wait_until(lambda: [m for m in cl.got("p1") if json.loads(m)["n"] == n], what="last estimate")[-1]
    finally:
        cl.close()
        svc.kill()
    live = cl.got("p1")
    assert [json.loads(m)["seq"] for m in live[: n // 10]] == list(range(9, n, 10))
    files = sorted(recdir.glob("*.mcap"))
    assert len(files) == 1
    # complete file: the official reader finds the summary; every message is there
    from mcap.reader import make_reader

    with open(files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == 2 * n + n // 10 + 1
    rec, pd, replayed = offline_replay(files[0], "p1")
    assert not rec.truncated and pd.n == n
    np.testing.assert_array_equal(pd.u, data.u[:n])
    np.testing.assert_array_equal(pd.y, data.y[:n])
    assert replayed == final  # bit for bit
    # every recorded estimate is the one published live
    assert [encode(m) for m in pd.estimates] == live[: len(pd.estimates)]


@pytest.mark.integration
def test_reorder_duplicates_late_and_gap(router, data, tmp_path):
    recdir = tmp_path / "rec"
    svc = Service(tmp_path, "--connect", router, "--plant", "p2", "--record", str(recdir), "--every", "1",
                  "--max-wait", "1.0")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("p2")
        rng = np.random.default_rng(3)
        first = np.arange(0, 300)
        blocks = [rng.permutation(first[i:i + 10]) for i in range(0, 300, 10)]
        for blk in blocks:               # u in a shuffled order, y in another
            for s in blk:
                pu.put(sample_payload(int(s), int(s) * 1000, data.u[s]))
            for s in blk[::-1]:
                py.put(sample_payload(int(s), int(s) * 1000, data.y[s]))
        for s in (5, 17, 17):            # duplicates of used samples
            pu.put(sample_payload(s, s * 1000, 123.0))
        send(pu, py, data, range(305, 600))   # 300..304 lost: a gap
        st = cl.wait_status("p2", lambda s: s["pairs"] == 595, "pairs after the gap")
        assert (st["gaps"], st["gap_samples"], st["duplicates"], st["late"]) == (1, 5, 3, 0)
        send(pu, py, data, [302])        # arrives after the gap was decided: late (u and y)
        st = cl.wait_status("p2", lambda s: s["late"] == 2, "late samples")
        assert st["rejected"] == 0 and st["pairs"] == 595
        rc, _ = svc.terminate_timed()
        assert rc == 0, svc.log()
        final = wait_until(lambda: [m for m in cl.got("p2") if json.loads(m)["seq"] == 599], what="final")[-1]
    finally:
        cl.close()
        svc.kill()
    rec, pd, replayed = offline_replay(sorted(recdir.glob("*.mcap"))[0], "p2")
    assert pd.seq.tolist() == list(range(300)) + list(range(305, 600))
    assert pd.segment_starts == [300]
    np.testing.assert_array_equal(pd.u[:300], data.u[:300])   # duplicates (value 123) were dropped
    assert replayed == final
    # the lag buffers were restarted at the gap: a replay that ignores the gap differs
    ident = OnlineIdentifier(*rec.orders, **rec.options)
    assert encode(estimate_message(ident.update_many(pd.u, pd.y), 599, int(pd.t[-1]))) != final


@pytest.mark.integration
def test_malformed_payloads_are_counted_and_the_service_keeps_running(router, data, tmp_path):
    svc = Service(tmp_path, "--connect", router, "--plant", "p3", "--every", "5")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("p3")
        bad = [b"not json", b"{", b"[1, 2, 3]", b'{"seq": 1, "t": 0}', b'{"t": 0, "value": 1.0}',
               b'{"seq": "1", "t": 0, "value": 1.0}', b'{"seq": 1, "t": 0, "value": true}',
               b'{"seq": 1, "t": 0, "value": NaN}', b'{"seq": 1, "t": 0, "value": Infinity}',
               b'{"seq": -3, "t": 0, "value": 1.0}', b'{"seq": 0, "t": 0, "dt": 1, "values": [1, "a"]}',
               b'{"seq": 0, "t": 0, "value": ' + b"1" * 400 + b"}", b"\xff" * 10,
               b'{"seq": 0, "t": 0, "value": 0.5' + b" " * ((1 << 20) + 1000) + b"}"]   # oversized (1 MiB + 1 kB)
        for i, payload in enumerate(bad):
            (pu if i % 2 else py).put(payload)
        st = cl.wait_status("p3", lambda s: s["rejected"] == len(bad), "rejected count")
        assert st["rejected_reasons"]["oversized"] == 1 and st["rejected_reasons"]["non-finite"] == 3
        assert st["pairs"] == 0
        assert svc.proc.poll() is None, svc.log()
        send(pu, py, data, range(100))
        wait_until(lambda: any(json.loads(m)["n"] == 100 for m in cl.got("p3")), what="estimates after garbage")
        st = cl.status("p3")
        assert st["rejected"] == len(bad) and st["pairs"] == 100 and st["errors"] == 0
        svc.stop_ok()
    finally:
        cl.close()
        svc.kill()


@pytest.mark.integration
def test_a_full_receive_queue_drops_oldest_and_counts_the_samples_as_gaps(router, data, tmp_path):
    # one message per channel: a burst overflows it for sure; every lost sample must show in gap_samples
    svc = Service(tmp_path, "--connect", router, "--plant", "p9", "--every", "10", "--queue", "1",
                  "--max-wait", "0.1")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("p9")
        send(pu, py, data, range(1))
        cl.wait_status("p9", lambda s: s["pairs"] == 1, "the first pair")
        n = 2000
        send(pu, py, data, range(1, n))  # as fast as the publisher goes
        send(pu, py, data, range(n, n + 1))  # a complete last pair: everything before it is decided
        st = cl.wait_status("p9", lambda s: s["pairs"] + s["gap_samples"] == n + 1, "pairs + gap samples")
        assert st["gap_samples"] > 0 and st["gaps"] > 0, st
        assert st["pairs"] >= 2 and st["rejected"] == 0 and st["errors"] == 0
        assert st["queue"] == {"capacity": 1}
        svc.stop_ok()
    finally:
        cl.close()
        svc.kill()


@pytest.mark.integration
def test_sigterm_with_a_backlog_counts_what_is_left_and_finalises(router, tmp_path):
    # batches published without pause: the service falls behind; SIGTERM must still end it promptly
    recdir = tmp_path / "rec"
    svc = Service(tmp_path, "--connect", router, "--plant", "p8", "--every", "100", "--record", str(recdir))
    cl = Client(router)
    stop = threading.Event()
    sent = [0]

    def flood():
        k, vals = 0, [0.1 * (i % 7) - 0.3 for i in range(200)]
        while not stop.is_set() and k < 20_000_000:
            pu.put(batch_payload(k, k, 1000, vals))
            py.put(batch_payload(k, k, 1000, [v * v for v in vals]))
            k += 200
        sent[0] = k

    try:
        pu, py = cl.pubs("p8")
        th = threading.Thread(target=flood, daemon=True)
        th.start()
        cl.wait_status("p8", lambda s: s["pairs"] > 5000, "pairs during the flood")
        time.sleep(1.0)
        secs = svc.stop_ok()
        stop.set()
        th.join(timeout=10)
        assert secs < 5.0, f"shutdown took {secs:.2f} s"  # hang check; the 2 s target is tested above
        line = [ln for ln in svc.log().splitlines() if "stopped in" in ln][-1]
        assert "left unprocessed at the shutdown deadline" in line, line
    finally:
        stop.set()
        cl.close()
        svc.kill()
    files = sorted(recdir.glob("*.mcap"))
    assert len(files) == 1
    rec, pd, _ = offline_replay(files[0], "p8")
    assert not rec.truncated and 5000 < pd.n < sent[0]
    assert pd.estimates and pd.estimates[-1]["n"] == pd.n  # the last estimate includes every fed sample


def _start_router(ep):
    p = subprocess.Popen([sys.executable, "-c", ROUTER_PROGRAM, ep], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "up"
    return p


@pytest.mark.integration
def test_service_survives_a_router_restart(data, tmp_path):
    ep = loopback_endpoint(free_port())
    rp = _start_router(ep)
    svc = Service(tmp_path, "--connect", ep, "--plant", "p4", "--every", "10", "--max-wait", "0.2")
    cl = None
    try:
        cl = Client(ep)
        cl.subscribe_estimates()
        pu, py = cl.pubs("p4")
        send(pu, py, data, range(500))
        wait_until(lambda: any(json.loads(m)["seq"] == 499 for m in cl.got("p4")), what="estimates before")
        rp.kill()
        rp.wait(timeout=10)
        rp = _start_router(ep)
        # keep publishing (samples sent while the links are down are lost) until estimates resume
        seq = [500]

        def resumed():
            send(pu, py, data, range(seq[0], seq[0] + 20))
            seq[0] += 20
            return any(json.loads(m)["seq"] > 520 for m in cl.got("p4"))

        wait_until(resumed, timeout=DEADLINE, what="estimates after the router restart", interval=0.1)
        assert seq[0] < len(data.u)
        assert svc.proc.poll() is None
        st = cl.wait_status("p4", lambda s: s["pairs"] > 500, "status after restart")
        assert st["rejected"] == 0
        rc, _ = svc.terminate_timed()
        assert rc == 0, svc.log()
    finally:
        if cl is not None:
            cl.close()
        svc.kill()
        rp.kill()
        rp.wait(timeout=10)


@pytest.mark.integration
def test_two_plants_at_once_with_wildcard(router, tmp_path):
    recdir = tmp_path / "rec"
    svc = Service(tmp_path, "--connect", router, "--plant", "*", "--record", str(recdir), "--every", "25")
    cl = Client(router)
    n = 1000
    ds = {"alpha": generate(paper_system(), n, 0.025, seed=1), "beta": generate(paper_system(), n, 0.05, seed=2)}
    try:
        cl.subscribe_estimates()
        pubs = {name: cl.pubs(name) for name in ds}
        for k in range(0, n, 50):        # interleaved: a batch message per stream and plant
            for name, d in ds.items():
                pu, py = pubs[name]
                pu.put(batch_payload(k, k * 1000, 1000, d.u[k:k + 50]))
                py.put(batch_payload(k, k * 1000, 1000, d.y[k:k + 50]))
        for name in ds:
            wait_until(lambda name=name: any(json.loads(m)["n"] == n for m in cl.got(name)), what=f"estimates of {name}")
        statuses = {s["plant"]: s for s in cl.query("*", "status")}
        assert set(statuses) == {"alpha", "beta"}
        assert all(s["pairs"] == n and s["samples"] == {"u": n, "y": n} for s in statuses.values())
        alive = [str(r.ok.key_expr) for r in cl.session.liveliness().get("wiener/*/alive", timeout=3.0) if r.ok]
        assert sorted(alive) == ["wiener/alpha/alive", "wiener/beta/alive"]
        models = {m["plant"]: m for m in cl.query("*", "model")}
        assert models["alpha"]["a"] != models["beta"]["a"]
        rc, _ = svc.terminate_timed()
        assert rc == 0, svc.log()
    finally:
        cl.close()
        svc.kill()
    for name, d in ds.items():   # each plant had its own identifier: equal to its own offline replay
        ident = OnlineIdentifier(2, 2, 5)
        est = ident.update_many(d.u, d.y)
        last = [m for m in cl.got(name) if json.loads(m)["n"] == n][-1]
        assert encode(estimate_message(est, n - 1, (n - 1) * 1000)) == last
        _, pd, replayed = offline_replay(sorted(recdir.glob("*.mcap"))[0], name)
        assert replayed == last


@pytest.mark.integration
def test_a_recording_of_batches_equals_the_recording_of_the_same_samples_sent_singly(router, data, tmp_path):
    # plant "batched" gets batch messages of varied lengths (one lost on both streams: a gap, one sent
    # again: duplicates); plant "single" the same samples in single-sample messages, u and y in turns
    recdir = tmp_path / "rec"
    svc = Service(tmp_path, "--connect", router, "--plant", "*", "--record", str(recdir), "--every", "7",
                  "--max-wait", "0.2")
    cl = Client(router)
    rng = np.random.default_rng(11)
    plan, s = [], 0
    while s < 2800:
        n = int(rng.choice([1, 2, 3, 50, 100, 100, 250]))
        plan.append((s, n))
        s += n
    lost, again = plan[12], plan[5]
    msgs = [m for m in plan if m != lost]
    msgs.insert(15, again)
    t0 = 1_000_000_000
    try:
        bu, by = cl.pubs("batched")
        su, sy = cl.pubs("single")
        for a, n in msgs:
            bu.put(batch_payload(a, t0 + a * 1000, 1000, data.u[a:a + n]))
            by.put(batch_payload(a, t0 + a * 1000, 1000, data.y[a:a + n]))
            for k in range(a, a + n):
                su.put(sample_payload(k, t0 + k * 1000, data.u[k]))
                sy.put(sample_payload(k, t0 + k * 1000, data.y[k]))
        kept = s - lost[1]
        for plant in ("batched", "single"):
            cl.wait_status(plant, lambda st: st["pairs"] == kept and st["fed"] == kept - kept % 7, f"pairs of {plant}")
        st = {p: cl.status(p) for p in ("batched", "single")}
        rc, _ = svc.terminate_timed()
        assert rc == 0, svc.log()
    finally:
        cl.close()
        svc.kill()
    names = ("gaps", "gap_samples", "duplicates", "late", "unpaired", "out_of_order", "pairs", "fed", "rejected")
    assert {k: st["batched"][k] for k in names} == {k: st["single"][k] for k in names}
    assert (st["single"]["gaps"], st["single"]["gap_samples"], st["single"]["duplicates"]) == (1, lost[1], 2 * again[1])
    rec = read_recording(sorted(recdir.glob("*.mcap"))[0])
    b, one = rec.plant("batched"), rec.plant("single")
    seqs = [k for a, n in plan if (a, n) != lost for k in range(a, a + n)]
    assert b.seq.tolist() == one.seq.tolist() == seqs
    assert b.t.tolist() == one.t.tolist() == [t0 + k * 1000 for k in seqs]
    np.testing.assert_array_equal(b.u, data.u[seqs])
    np.testing.assert_array_equal(b.y, data.y[seqs])
    np.testing.assert_array_equal(one.u, data.u[seqs])
    np.testing.assert_array_equal(one.y, data.y[seqs])
    assert b.segment_starts == one.segment_starts == [lost[0]]
    assert b.counts == one.counts
    assert len(b.estimates) == len(one.estimates) == kept // 7 + 1  # + the last one, at the shutdown
    assert b.estimates == one.estimates  # sample for sample, estimate for estimate
    assert encode(b.estimates[-1]) == offline_replay(sorted(recdir.glob("*.mcap"))[0], "single")[2]


@pytest.mark.integration
@pytest.mark.parametrize("by", ["age", "size"])
def test_rotated_recordings_resume_the_identifier_state(router, data, tmp_path, by):
    recdir = tmp_path / "rec"
    flag, n1, n2 = (["--rotate-s", "1"], 600, 1205) if by == "age" else (["--rotate-mb", "0.02"], 1500, 1600)
    svc = Service(tmp_path, "--connect", router, "--plant", "p5", "--record", str(recdir), "--every", "10", *flag)
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("p5")
        send(pu, py, data, range(n1))
        first = cl.wait_status("p5", lambda s: s["pairs"] == n1, "first part")["recording"]
        cl.wait_status("p5", lambda s: s["recording"] != first, f"rotation by {by}")
        send(pu, py, data, range(n1, n2))
        cl.wait_status("p5", lambda s: s["pairs"] == n2, "second part")
        rc, _ = svc.terminate_timed()
        assert rc == 0, svc.log()
        final = wait_until(lambda: [m for m in cl.got("p5") if json.loads(m)["n"] == n2], what="final")[-1]
    finally:
        cl.close()
        svc.kill()
    assert f"rotating the recording ({by} " in svc.log()
    files = sorted(recdir.glob("*.mcap"))
    assert len(files) >= 2
    if by == "size":
        assert os.path.getsize(files[0]) >= 0.02e6  # the first file reached the limit before it rotated
    ident, total, last = None, 0, None
    for k, f in enumerate(files):
        rec = read_recording(f)
        assert not rec.truncated
        resume = rec.meta_json("resume")
        if k == 0:
            assert resume is None
            ident = OnlineIdentifier(*rec.orders, **rec.options)
        else:
            assert resume is not None and rec.metadata["previous"] == files[k - 1].name
            state = resume["p5"]["state"]
            # the file starts where the previous one ended (compared as the JSON the metadata holds)
            assert state == json.loads(encode(ident.state_dict()))
            ident = OnlineIdentifier.from_state_dict(state)   # and the state can be restored
        if "p5" in rec.plants and rec.plants["p5"].n:
            pd = rec.plants["p5"]
            est = ident.update_many(pd.u, pd.y)
            total += pd.n
            last = encode(estimate_message(est, int(pd.seq[-1]), int(pd.t[-1])))
    assert total == n2 and last == final


def _file_size_limit(limit):
    """preexec_fn: writes past ``limit`` bytes fail with EFBIG (SIGXFSZ ignored, so no kill)."""
    import resource

    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@pytest.mark.parametrize("where", ["chunk", "flush"])
def test_a_recording_write_error_stops_the_recording_not_the_service(router, data, tmp_path, where):
    # "chunk": the error hits while samples are written (a full chunk); "flush": in the periodic
    # flush, after a burst smaller than a chunk
    limit, n = (40_000, 2800) if where == "chunk" else (6_000, 300)
    recdir = tmp_path / "rec"
    recdir.mkdir()
    log_path = tmp_path / "svc.log"
    conf = tmp_path / "svc.json5"  # Zenoh's shared-memory segment would hit the limit too
    conf.write_text("{ zenoh: { transport: { shared_memory: { enabled: false } } } }")
    with open(log_path, "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "online_wiener.cli", "serve", "--config", str(conf),
                                 "--connect", router, "--plant", "p7", "--record", str(recdir), "--every", "10"],
                                stdout=log, stderr=subprocess.STDOUT, preexec_fn=_file_size_limit(limit))
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        pu, py = cl.pubs("p7")
        first = 0
        if where == "flush":  # a few samples, and once the recorder has flushed them, the burst: the
            # burst stays in memory until the next periodic flush (a second later), which fails
            (path,) = recdir.glob("*.mcap")
            size0 = os.path.getsize(path)
            send(pu, py, data, range(10))  # fed (and recorded) with the estimate at the 10th
            wait_until(lambda: os.path.getsize(path) > size0, what="the first flush", interval=0.01)
            first = 10
        send(pu, py, data, range(first, n))
        st = cl.wait_status("p7", lambda s: s["pairs"] == n and s["recording_error"], "a recording error")
        assert st["recording"] is None and "File too large" in st["recording_error"]
        assert st["rejected"] == 0
        send(pu, py, data, range(n, n + 100))  # the service goes on without a recording
        wait_until(lambda: any(json.loads(m)["n"] == n + 100 for m in cl.got("p7")), what="estimates go on")
        st = cl.status("p7")
        assert st["fed"] == n + 100 and st["errors"] == 1 and st["recording"] is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        cl.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    text = log_path.read_text(errors="replace")
    assert text.count("recording stopped after an error") == 1 and "Traceback" not in text
    (path,) = recdir.glob("*.mcap")
    assert os.path.getsize(path) <= limit
    if where == "chunk":  # what was written before the error is readable
        rec = read_recording(path)
        assert rec.truncated and 0 < rec.plants["p7"].n < n


@pytest.mark.integration
def test_replay_rate_republishes_a_recording_into_a_live_service(router, tmp_path):
    from online_wiener.mcap_io import write_simulation

    src = tmp_path / "sim.mcap"
    d = generate(paper_system(), 1500, 0.025, seed=11)
    write_simulation(src, d, with_estimates=True, seed=11, system="paper", plant="sim")
    svc = Service(tmp_path, "--connect", router, "--plant", "sim", "--every", "10")
    cl = Client(router)
    try:
        cl.subscribe_estimates()
        # wait until the service is up (it answers its status), then re-publish at 20x real time
        cl.wait_status("sim", lambda s: True, "service up")
        p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "replay", str(src), "--rate", "20",
                            "--connect", router], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        assert "re-published 1500 samples" in p.stdout
        cl.wait_status("sim", lambda s: s["pairs"] == 1500, "republished samples")
        rc, _ = svc.terminate_timed()
        assert rc == 0, svc.log()
    finally:
        cl.close()
        svc.kill()
    recorded = read_recording(src).plant("sim").estimates
    live = [json.loads(m) for m in cl.got("sim")]
    # same samples, same options: the live estimates equal the recorded ones except for t (re-publication time)
    strip = lambda m: {k: v for k, v in m.items() if k != "t"}  # noqa: E731
    assert [strip(m) for m in live[:150]] == [strip(m) for m in recorded]


@pytest.mark.integration
def test_demo_runs_by_itself_and_leaves_recording_and_report(tmp_path):
    out = tmp_path / "demo"
    p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "demo", "--duration", "2.5", "--output", str(out)],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stdout + p.stderr
    mcaps = sorted(out.glob("*.mcap"))
    assert len(mcaps) == 1 and sorted(x.name for x in out.glob("*.png")) == \
        ["nonlinearity.png", "parameters.png", "residuals.png"]
    assert str(mcaps[0]) in p.stdout and "final estimate after 2500 samples" in p.stdout
    rec, pd, replayed = offline_replay(mcaps[0], "paper")
    assert pd.n == 2500 and encode(pd.estimates[-1]) == replayed
    assert rec.meta_json("truth")[0]["model"] == paper_system().to_dict()


@pytest.mark.integration
def test_demo_stops_cleanly_on_ctrl_c(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "online_wiener.cli", "demo", "--duration", "120", "--output",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(lambda: list(out.glob("*.mcap")) and os.path.getsize(next(out.glob("*.mcap"))) > 20000,
                   what="demo recording")
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 130, text
    assert "Traceback" not in text
    rec = read_recording(next(out.glob("*.mcap")))
    assert not rec.truncated and rec.plant("paper").n > 0
