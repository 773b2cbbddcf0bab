"""``online-wiener serve --delay auto LO HI``: the online delay search inside the service.

Real Zenoh sessions through a loopback router (the Service and Client helpers of
conftest); the plant's data have delay 2, the search covers 0..4 and reports 0 first.
The expected choices are those of a DelaySearch run offline over the same samples, and the
recording must replay to the same messages (``replay --compare``).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from online_wiener.contract import batch_payload
from online_wiener.errors import ConfigError
from online_wiener.mcap_io import read_recording
from online_wiener.online.delay_search import DelaySearch
from online_wiener.replay import replay
from online_wiener.service import config_from_file
from online_wiener.systems import generate, paper_system
from online_wiener.transport import wait_matching

N = 2000
T0 = 1_000_000_000


def _send(pu, py, d, a, b, batch=100):
    for s in range(a, b, batch):
        e = min(b, s + batch)
        pu.put(batch_payload(s, T0 + s * 1000, 1000, [float(v) for v in d.u[s:e]]))
        py.put(batch_payload(s, T0 + s * 1000, 1000, [float(v) for v in d.y[s:e]]))


def _replay_compare(path):
    p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "replay", str(path), "--compare"],
                       capture_output=True, text=True, timeout=300)
    return p.returncode, p.stdout + p.stderr


@pytest.mark.integration
def test_serve_delay_auto_finds_the_delay_reports_it_and_replays_equal(router, tmp_path, serve_tools):
    d = generate(paper_system(), N, 0.025, seed=11, delay=2)
    recdir = tmp_path / "rec"
    wait_until = serve_tools.wait_until
    svc = serve_tools.Service(tmp_path, "--connect", router, "--plant", "p1", "--orders", "2", "2", "5", "--every", "10",
                  "--delay", "auto", "0", "4", "--record", str(recdir), "--rotate-s", "1", "--rotate-min-s", "1")
    cl = serve_tools.Client(router)
    try:
        cl.subscribe_estimates("p1")
        pu, py = cl.publisher("wiener/p1/u"), cl.publisher("wiener/p1/y")
        assert wait_matching([pu, py], serve_tools.DEADLINE), "the service did not subscribe"
        st0 = cl.wait_status("p1", lambda s: "delay" in s, "status with the search")
        assert st0["delay"] == 0 and st0["delay_switches"] == 0 and st0["delay_evaluations"] == 0
        half = 1000
        for a in range(0, half, 500):
            _send(pu, py, d, a, a + 500)
            cl.wait_status("p1", lambda s, a=a: s["pairs"] == a + 500, f"{a + 500} pairs")
        first = cl.wait_status("p1", lambda s: s["recording"] is not None, "recording")["recording"]
        cl.wait_status("p1", lambda s: s["recording"] != first, "a rotation")  # the next file resumes the search
        for a in range(half, N, 500):
            _send(pu, py, d, a, a + 500)
            cl.wait_status("p1", lambda s, a=a: s["pairs"] == a + 500, f"{a + 500} pairs")
        st = cl.wait_status("p1", lambda s: s["fed"] == N, "all fed")
        model = next(json.loads(r.ok.payload.to_bytes()) for r in cl.session.get("wiener/p1/model", timeout=3.0)
                     if r.ok is not None)
        assert svc.terminate() == 0, svc.log()
        wait_until(lambda: [m for m in cl.got() if json.loads(m)["n"] == N], what="the last estimate")
    finally:
        cl.close()
        svc.kill()
    # the search offline over the same samples: the independent expectation
    search = DelaySearch(2, 2, 5, 0, 4, start=0)
    want = search.update_many(d.u, d.y)
    assert want.delay == 2 and want.switches == 1  # the data's delay, one switch from the start 0
    assert st["delay"] == 2 and st["delay_switches"] == 1 and st["delay_leader"] == 2
    assert {k: st[k] for k in want.to_dict() if k.startswith("delay")} == \
        {k: v for k, v in json.loads(json.dumps(want.to_dict())).items() if k.startswith("delay")}
    assert model["delay"] == 2 and model["b"] == pytest.approx(want.model.b.tolist(), rel=0, abs=0)
    msgs = [json.loads(m) for m in cl.got()]
    assert msgs[0]["delay"] == 0 and msgs[0]["delay_switches"] == 0
    last = msgs[-1]
    assert last["n"] == N and last["delay"] == 2 and last["delay_switches"] == 1
    assert last["a"] == want.model.a.tolist() and last["b"] == want.model.b.tolist()
    assert last["gamma"] == want.model.gamma.tolist()
    switched = [m["seq"] for m in msgs if m["delay"] == 2]
    assert switched and all(m["delay"] == 2 for m in msgs if m["seq"] >= switched[0])
    # recorded with the range, rotated with the search's state, every file replays to the same messages
    files = sorted(recdir.glob("*.mcap"))
    assert len(files) >= 2
    rec0, rec1 = read_recording(files[0]), read_recording(files[1])
    assert rec0.meta_json("delay_search") == [0, 4] and rec0.options["delay"] == 0
    assert "search" in rec1.meta_json("resume")["p1"]
    for f in files:
        if read_recording(f).plants.get("p1") is None or not read_recording(f).plants["p1"].estimates:
            continue
        code, out = _replay_compare(f)
        assert code == 0 and "all equal" in out, out
    res = replay(files[-1], compare=True, exact=True, collect=True)
    assert res.ok and res.compared > 0
    assert res.messages[-1]["delay"] == 2 and res.messages[-1]["delay_switches"] == 1


@pytest.mark.parametrize("args", [["auto", "3", "1"], ["auto", "-1", "2"], ["auto", "0", "x"], ["auto", "1.5", "3"],
                                  ["auto", "1"], ["auto", "0", "2", "3"], ["two"]])
def test_serve_bad_delay_auto_is_a_one_line_exit_2(args):
    p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "serve", "--delay", *args],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert "--delay" in p.stderr


def test_delay_search_service_key_and_its_validation(tmp_path):
    f = tmp_path / "svc.json5"
    f.write_text("{service: {delay_search: [1, 3]}, identifier: {forgetting: 0.999}}")
    cfg = config_from_file(str(f))
    assert cfg.delay_search == [1, 3] and cfg.options["delay"] == 1  # reported first: LO
    cfg = config_from_file(str(f), options={"delay": 2})
    assert cfg.options["delay"] == 2
    for bad, why in (([3, 1], "LO 3 > HI 1"), ([-1, 2], ">= 0"), ([0.5, 2], "two integers"), (["a", 2], "two integers"),
                     ([1], "two integers"), (True, "two integers")):
        with pytest.raises(ConfigError, match=why):
            config_from_file(None, delay_search=bad)
    with pytest.raises(ConfigError, match="start delay"):
        config_from_file(None, delay_search=[0, 2], options={"delay": 3})


@pytest.mark.integration
def test_controls_act_on_the_delay_search_and_replay_reproduces_them(router, tmp_path, serve_tools):
    d = generate(paper_system(), N, 0.025, seed=5, delay=2)
    recdir = tmp_path / "rec"
    svc = serve_tools.Service(tmp_path, "--connect", router, "--plant", "p2", "--every", "10",
                              "--delay", "auto", "1", "3", "--record", str(recdir))
    cl = serve_tools.Client(router)
    steps = [(800, {"command": "freeze"}), (1000, {"command": "set", "option": "forgetting", "value": 0.9995}),
             (1000, {"command": "unfreeze"}), (1500, {"command": "reset"})]
    try:
        cl.subscribe_estimates("p2")
        pu, py = cl.publisher("wiener/p2/u"), cl.publisher("wiener/p2/y")
        assert wait_matching([pu, py], serve_tools.DEADLINE), "the service did not subscribe"
        sent = 0
        for at, cmd in steps:
            if at > sent:
                _send(pu, py, d, sent, at)
                sent = at
                cl.wait_status("p2", lambda s, at=at: s["fed"] == at, f"{at} fed")
            ok, st = cl.control("p2", json.dumps(cmd))
            assert ok == "ok", st
        st_reset = st
        _send(pu, py, d, sent, N)
        cl.wait_status("p2", lambda s: s["fed"] == N, "all fed")
        assert svc.terminate() == 0, svc.log()
        serve_tools.wait_until(lambda: any(json.loads(m)["seq"] == N - 1 for m in cl.got()), what="last estimate")
    finally:
        cl.close()
        svc.kill()
    assert st_reset["delay"] == 1 and st_reset["delay_switches"] == 0 and st_reset["delay_evaluations"] == 0
    live = {json.loads(m)["seq"]: m for m in cl.got()}
    # independently: the identifier and the search with the controls' documented effects
    from online_wiener.contract import encode, estimate_message
    from online_wiener.recursive import OnlineIdentifier

    ident, search = OnlineIdentifier(2, 2, 5, delay=1), DelaySearch(2, 2, 5, 1, 3, start=1)
    ident.update_many(d.u[:800], d.y[:800])
    search.update_many(d.u[:800], d.y[:800])
    ident.freeze()
    ident.update_many(d.u[800:1000], d.y[800:1000])  # the search is not fed while frozen
    ident.set_option("forgetting", 0.9995)
    search.forgetting = 0.9995
    ident.unfreeze()
    search.restart_lags()
    ident.update_many(d.u[1000:1500], d.y[1000:1500])
    search.update_many(d.u[1000:1500], d.y[1000:1500])
    ident.reset()
    search.reset()
    est = ident.update_many(d.u[1500:], d.y[1500:])
    choice = search.update_many(d.u[1500:], d.y[1500:])
    assert encode(estimate_message(est, N - 1, T0 + (N - 1) * 1000, choice)) == live[N - 1]
    files = sorted(recdir.glob("*.mcap"))
    code, out = _replay_compare(files[0])
    assert code == 0 and "all equal" in out, out


@pytest.mark.integration
def test_a_standby_resumes_the_delay_search_of_a_sigkilled_primary(router, tmp_path, serve_tools):
    from online_wiener.contract import encode, estimate_message
    from online_wiener.recursive import OnlineIdentifier

    d = generate(paper_system(), N, 0.025, seed=9, delay=2)
    args = ["--connect", router, "--plant", "p3", "--delay", "auto", "0", "4"]
    (tmp_path / "p").mkdir()
    (tmp_path / "s").mkdir()
    primary = serve_tools.Service(tmp_path / "p", *args)
    standby = serve_tools.Service(tmp_path / "s", *args, "--standby")
    cl = serve_tools.Client(router)
    states = []
    try:
        cl.ents.append(cl.session.declare_subscriber("wiener/p3/resume", lambda s: states.append(
            json.loads(s.payload.to_bytes()))))
        cl.subscribe_estimates("p3")
        pu, py = cl.publisher("wiener/p3/u"), cl.publisher("wiener/p3/y")
        assert wait_matching([pu, py], serve_tools.DEADLINE), "the service did not subscribe"
        serve_tools.wait_until(lambda: "standby: no output" in standby.log(), what="the standby up")
        cl.wait_status("p3", lambda s: s["pid"] == primary.proc.pid, "the primary up")  # its subscribers too
        _send(pu, py, d, 0, N // 2)
        cl.wait_status("p3", lambda s: s["fed"] == N // 2, "the primary fed the first half")
        serve_tools.wait_until(lambda: any(st["fed"] == N // 2 for st in states), what="a resume state")
        assert all("search" in st for st in states)
        primary.proc.kill()
        primary.proc.wait(timeout=10)
        cl.wait_status("p3", lambda s: s["pid"] == standby.proc.pid, "the standby's takeover")
        _send(pu, py, d, N // 2, N)
        st = cl.wait_status("p3", lambda s: s["fed"] == N, "every sample fed by the standby")
        assert standby.terminate() == 0, standby.log()
        serve_tools.wait_until(lambda: any(json.loads(m)["seq"] == N - 1 for m in cl.got()), what="last estimate")
    finally:
        cl.close()
        primary.kill()
        standby.kill()
    assert "state of the primary" in standby.log()
    ident, search = OnlineIdentifier(2, 2, 5, delay=0), DelaySearch(2, 2, 5, 0, 4, start=0)
    est, choice = ident.update_many(d.u, d.y), search.update_many(d.u, d.y)
    assert st["delay"] == choice.delay == 2 and st["delay_switches"] == 1
    last = [m for m in cl.got() if json.loads(m)["seq"] == N - 1][-1]
    assert last == encode(estimate_message(est, N - 1, T0 + (N - 1) * 1000, choice))  # as uninterrupted


@pytest.mark.integration
def test_delay_search_on_streams_paired_by_time_with_a_gap_replays_equal(router, tmp_path, serve_tools):
    """``--u/--y`` JSON streams (the timed path): the grid's gap restarts the search's lags as the identifier's."""
    d = generate(paper_system(), N, 0.025, seed=13, delay=2)
    period = 1_000_000
    lost = set(range(1200, 1203))  # measurements never sent: a gap on the grid
    recdir = tmp_path / "rec"
    svc = serve_tools.Service(tmp_path, "--connect", router, "--plant", "r2", "--u", "lab/r2/cmd.u",
                              "--y", "lab/r2/meas.y", "--period", "0.001", "--hold", "inf", "--record", str(recdir),
                              "--delay", "auto", "0", "4")
    cl = serve_tools.Client(router)
    try:
        pu, py = cl.publisher("lab/r2/cmd"), cl.publisher("lab/r2/meas")
        assert wait_matching([pu, py], serve_tools.DEADLINE), "the service did not subscribe"
        sent_y = 0
        for a in range(0, N, 500):
            for i in range(a, a + 500):
                t = T0 + i * period

                def stamp(t):
                    return {"sec": t // 10**9, "nanosec": t % 10**9}

                pu.put(json.dumps({"header": {"stamp": stamp(t - period // 3)}, "u": float(d.u[i])}).encode())
                if i not in lost:
                    py.put(json.dumps({"header": {"stamp": stamp(t)}, "y": float(d.y[i])}).encode())
                    sent_y += 1
            cl.wait_status("r2", lambda s, k=a + 500, m=sent_y: s["messages"]["u"] >= k and s["messages"]["y"] >= m,
                           f"up to {a + 500}")
        st = cl.wait_status("r2", lambda s: s["time_pairing"]["samples"] >= N - 1 - len(lost), "grid samples")
        assert svc.terminate() == 0, svc.log()
    finally:
        cl.close()
        svc.kill()
    assert st["gaps"] == 1 and st["delay"] == 2 and st["delay_switches"] == 1, st
    f = sorted(recdir.glob("*.mcap"))[0]
    pd = read_recording(f, plant="r2").plant("r2")
    assert list(pd.segment_starts) and pd.estimates[-1]["delay"] == 2
    # independently: the search over the two gap-free segments, its lags restarted between them
    search = DelaySearch(2, 2, 5, 0, 4, start=0)
    search.update_many(d.u[:1200], d.y[:1200])
    search.restart_lags()
    choice = search.update_many(pd.u[1200:], pd.y[1200:])
    assert pd.estimates[-1]["delay_loglik"] == json.loads(json.dumps(choice.to_dict()))["delay_loglik"]
    assert pd.estimates[-1]["b"] == choice.model.b.tolist()
    code, out = _replay_compare(f)
    assert code == 0 and "all equal" in out, out
