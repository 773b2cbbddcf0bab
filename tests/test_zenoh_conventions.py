"""Zenoh conventions of ``serve``: a plain Zenoh configuration file, ``--service-config``, ``--cfg``,
and the estimate publishers' encoding, congestion control and priority."""

from __future__ import annotations

import json
import textwrap
import threading
from pathlib import Path

import pytest
import zenoh

from online_wiener.errors import ConfigError
from online_wiener.mcap_io import sample_payload
from online_wiener.service import config_from_file
from online_wiener.systems import generate, paper_system
from online_wiener.transport import wait_matching


def test_a_plain_zenoh_file_with_our_section_a_service_file_and_cfg(tmp_path):
    z = tmp_path / "zenoh.json5"
    z.write_text(textwrap.dedent("""\
        {
          mode: "client",
          connect: { endpoints: ["tcp/127.0.0.1:7999"] },
          online_wiener: { service: { plant: "p1", every: 5 }, identifier: { forgetting: 0.999 } },
        }
    """))
    cfg = config_from_file(str(z))
    assert cfg.plants == ["p1"] and cfg.every == 5 and cfg.options == {"forgetting": 0.999}
    zc = cfg.zenoh_config()
    assert json.loads(zc.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(zc.get_json("scouting/multicast/enabled")) is False  # the safe default stays
    assert json.loads(zc.get_json("listen/endpoints")) == []
    # the same Zenoh settings without our section are a file zenoh itself reads
    plain = tmp_path / "plain.json5"
    plain.write_text('{mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7999"] }}')
    zenoh.Config.from_file(str(plain))
    svc = tmp_path / "svc.json5"
    svc.write_text("{service: { every: 7 }, identifier: { iv_start: 300 }}")
    cfg = config_from_file(str(plain), str(svc), zenoh_cfg=['connect/endpoints:["tcp/127.0.0.1:7555"]'])
    assert cfg.every == 7 and cfg.options == {"iv_start": 300}
    assert json.loads(cfg.zenoh_config().get_json("connect/endpoints")) == ["tcp/127.0.0.1:7555"]
    for bad, needle in ([["mode"], "KEY:VALUE"], [["no/such/key:1"], "--cfg"], [['mode:"nonsense"'], "--cfg"]):
        with pytest.raises(ConfigError, match=needle):
            config_from_file(None, zenoh_cfg=bad)
    z.write_text('{mode: "client", online_wiener: { services: {} }}')
    with pytest.raises(ConfigError, match="unknown section"):
        config_from_file(str(z))
    z.write_text('{mode: "client", bogus: 1}')
    with pytest.raises(ConfigError, match="zenoh"):
        config_from_file(str(z))
    with pytest.raises(ConfigError, match="service and identifier only"):
        config_from_file(None, str(plain))


@pytest.mark.integration
def test_estimates_are_json_with_the_chosen_qos_and_the_config_file_is_used(router, tmp_path, serve_tools):
    z = tmp_path / "zenoh.json5"
    z.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [router]},
                             "online_wiener": {"service": {"plant": "p1", "every": 5}}}))
    svc = serve_tools.Service(tmp_path, "--config", str(z), "--cfg", "scouting/multicast/enabled:false")
    cl = serve_tools.Client(router)
    got, lock = [], threading.Lock()

    def on(sample):
        with lock:
            got.append((str(sample.encoding), sample.priority, sample.congestion_control, sample.payload.to_bytes()))

    try:
        cl.ents.append(cl.session.declare_subscriber("wiener/p1/estimate", on))
        pu, py = cl.publisher("wiener/p1/u"), cl.publisher("wiener/p1/y")
        assert wait_matching([pu, py], serve_tools.DEADLINE)
        d = generate(paper_system(), 100, 0.025, seed=1)
        for s in range(100):
            pu.put(sample_payload(s, 1000 * s, d.u[s]))
            py.put(sample_payload(s, 1000 * s, d.y[s]))
        st = cl.wait_status("p1", lambda s: s["estimates"] == 20, "20 estimates")
        serve_tools.wait_until(lambda: len(got) >= 20, what="estimates received")
        assert svc.terminate() == 0, svc.log()
    finally:
        cl.close()
        svc.kill()
    assert st["every"] == 5
    enc, prio, cc, payload = got[0]
    assert enc == str(zenoh.Encoding.APPLICATION_JSON) and prio == zenoh.Priority.DATA_HIGH
    assert cc == zenoh.CongestionControl.DROP and json.loads(payload)["seq"] == 4


def test_the_example_configurations_are_valid():
    root = Path(__file__).resolve().parents[1] / "services" / "identifier"
    files = sorted(root.glob("*.example.json5"))
    assert len(files) >= 3
    for f in files:
        config_from_file(str(f))
    cfg = config_from_file(str(root / "ros2.example.json5"))
    assert cfg.timed and cfg.ros2_out and cfg.plants == ["line1"] and cfg.options == {"refine": "ml"}
