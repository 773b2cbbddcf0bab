"""The operator's controls (``wiener/<plant>/control`` queries) on a real Zenoh service.

Freeze, a refused set, a live set of the forgetting factor and unfreeze while samples flow;
the estimates stop moving while frozen; the accepted controls are in the recording, and
both ``replay --compare`` and an independent loop over ``OnlineIdentifier`` with the same
controls at the same samples give the live estimates.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from online_wiener.contract import parse_control
from online_wiener.errors import DataError
from online_wiener.mcap_io import encode, estimate_message, read_recording, sample_payload
from online_wiener.recursive import OnlineIdentifier
from online_wiener.systems import generate, paper_system
from online_wiener.transport import wait_matching


def _send(pu, py, d, seqs, t0=1_000_000_000):
    for s in seqs:
        pu.put(sample_payload(s, t0 + s * 1000, d.u[s]))
        py.put(sample_payload(s, t0 + s * 1000, d.y[s]))


@pytest.mark.integration
def test_controls_change_the_identifier_and_replay_reproduces_them(router, tmp_path, serve_tools):
    data = generate(paper_system(), 3000, 0.025, seed=3)
    recdir = tmp_path / "rec"
    svc = serve_tools.Service(tmp_path, "--connect", router, "--plant", "p1", "--record", str(recdir),
                              "--every", "10")
    cl = serve_tools.Client(router)
    try:
        cl.subscribe_estimates("p1")
        pu, py = cl.publisher("wiener/p1/u"), cl.publisher("wiener/p1/y")
        assert wait_matching([pu, py], serve_tools.DEADLINE)
        _send(pu, py, data, range(1500))
        cl.wait_status("p1", lambda s: s["fed"] == 1500, "1500 fed")
        ok, st = cl.control("p1", json.dumps({"command": "freeze"}))
        assert ok == "ok" and st["frozen"] is True and st["controls"] == 1, st
        for payload, needle in [({"command": "freeze"}, "already frozen"),
                                ({"command": "set", "option": "iv_start", "value": 10}, "cannot change"),
                                ({"command": "set", "option": "forgetting", "value": 2.0}, "forgetting"),
                                ({"command": "stop"}, "unknown command"), ("not json", "JSON")]:
            ok, rep = cl.control("p1", payload if isinstance(payload, str) else json.dumps(payload))
            assert ok == "err" and needle in rep["error"], (payload, rep)
        ok, rep = cl.control("*", json.dumps({"command": "reset"}))
        assert ok == "err" and "one plant" in rep["error"]
        _send(pu, py, data, range(1500, 2000))
        cl.wait_status("p1", lambda s: s["fed"] == 2000, "2000 fed")
        ok, st = cl.control("p1", json.dumps({"command": "set", "option": "forgetting", "value": 0.999}))
        assert ok == "ok" and st["forgetting"] == 0.999 and st["controls"] == 2
        ok, st = cl.control("p1", json.dumps({"command": "unfreeze"}))
        assert ok == "ok" and st["frozen"] is False and st["controls"] == 3
        _send(pu, py, data, range(2000, 3000))
        cl.wait_status("p1", lambda s: s["fed"] == 3000, "3000 fed")
        assert svc.terminate() == 0, svc.log()
        serve_tools.wait_until(lambda: any(json.loads(m)["seq"] == 2999 for m in cl.got()), what="last estimate")
    finally:
        cl.close()
        svc.kill()
    live = {json.loads(m)["seq"]: m for m in cl.got()}
    frozen = [json.loads(live[s]) for s in range(1499, 2000, 10)]
    assert all((m["n"], m["a"], m["b"], m["gamma"]) == (frozen[0]["n"], frozen[0]["a"], frozen[0]["b"],
                                                        frozen[0]["gamma"]) for m in frozen)  # not moving
    after = [json.loads(live[s]) for s in range(2009, 3000, 10)]
    # adapting again: the refined estimate moves once per published block (100 samples), 10 blocks here
    assert len({json.dumps(m["a"]) for m in after}) >= 8 and after[-1]["n"] > frozen[0]["n"]
    files = sorted(recdir.glob("*.mcap"))
    pd = read_recording(str(files[0]), plant="p1").plant("p1")
    assert pd.controls == [{"seq": 1500, "command": "freeze"},
                           {"seq": 2000, "command": "set", "option": "forgetting", "value": 0.999},
                           {"seq": 2000, "command": "unfreeze"}]
    p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "replay", str(files[0]), "--compare"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    out = tmp_path / "replayed.mcap"
    p = subprocess.run([sys.executable, "-m", "online_wiener.cli", "replay", str(files[0]), "--output", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert read_recording(str(out), plant="p1").plant("p1").controls == pd.controls
    # independently: the identifier with the same controls between the same samples
    ident = OnlineIdentifier(2, 2, 5)
    ident.update_many(data.u[:1500], data.y[:1500])
    ident.freeze()
    ident.update_many(data.u[1500:2000], data.y[1500:2000])
    ident.set_option("forgetting", 0.999)
    ident.unfreeze()
    est = ident.update_many(data.u[2000:], data.y[2000:])
    assert encode(estimate_message(est, 2999, 1_000_000_000 + 2999 * 1000)) == live[2999]


def test_control_payloads_are_checked():
    assert parse_control(b'{"command": "reset"}') == {"command": "reset"}
    for bad in (None, b"", b"[1]", b'{"command": 3}', b'{"command": "reset", "value": 1}',
                b'{"command": "set", "option": "forgetting"}', b'{"command": "freeze", "x": 1}', b"x" * 5000):
        with pytest.raises(DataError):
            parse_control(bad)
    ident = OnlineIdentifier(1, 1, 2)
    with pytest.raises(Exception, match="cannot change"):
        ident.set_option("p0", 1.0)
    ident.set_option("forgetting", 0.99)
    assert ident.options["forgetting"] == 0.99
    assert OnlineIdentifier.from_state_dict(ident.state_dict()).options["forgetting"] == 0.99
