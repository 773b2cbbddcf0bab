"""Foxglove live view: a Foxglove WebSocket client (the websockets package) against FoxgloveLive."""

from __future__ import annotations

import asyncio
import itertools
import json
import threading
import time

import pytest
import websockets

from online_wiener import OnlineIdentifier
from online_wiener.errors import ConfigError, DataError
from online_wiener.foxglove_live import CHANNEL_KINDS, FoxgloveLive, foxglove_topic, parse_address
from online_wiener.mcap_io import ESTIMATE_SCHEMA, MODEL_SCHEMA, SAMPLE_SCHEMA, encode, estimate_message
from online_wiener.systems import generate, paper_system

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _strict_json(data: bytes):
    def no_constant(name):
        raise AssertionError(f"non-JSON constant {name}")

    return json.loads(data, parse_constant=no_constant)


class Feeder(threading.Thread):
    """Samples flowing through an identifier, logged to Foxglove until stopped (bounded in time,
    ``seconds``: not in samples, which a fast machine would log before the client subscribes)."""

    def __init__(self, live, plant, seconds=60.0, every=10):
        super().__init__(daemon=True)
        self.live, self.plant, self.seconds, self.every = live, plant, seconds, every
        self.data = generate(paper_system(), 5000, sigma=0.025, seed=1)
        self.stop = threading.Event()
        self.sent: dict[int, bytes] = {}
        self.error: BaseException | None = None

    def run(self):
        try:
            ident = OnlineIdentifier(2, 2, 5)
            n = len(self.data.u)
            deadline = time.monotonic() + self.seconds
            for i in itertools.count():  # the data again and again, until the client has its messages
                if self.stop.is_set() or time.monotonic() >= deadline:
                    return
                u, y = self.data.u[i % n], self.data.y[i % n]
                t = 1_765_000_000_000_000_000 + i * 1_000_000  # 1 kHz sample clock
                self.live.log_sample(self.plant, "u", i, t, u)
                self.live.log_sample(self.plant, "y", i, t, y)
                est = ident.update(u, y)
                if i % self.every == self.every - 1:
                    msg = estimate_message(est, seq=i, t=t)
                    self.sent[i] = encode(msg)
                    self.live.log(self.plant, "estimate", msg)
                    self.live.log(self.plant, "model", {**est.model.to_dict(), "plant": self.plant, "n": est.n,
                                                        "stage": est.stage, "seq": i, "t": t})
                if i % 100 == 99:
                    time.sleep(0.001)  # a stream's pace (about 50 kHz): the client's thread gets the GIL
        except BaseException as exc:  # reported by the test
            self.error = exc


@pytest.mark.integration
def test_a_websocket_client_receives_plottable_estimates_while_samples_flow(foxglove_client):
    foxglove_read, _ = foxglove_client
    with FoxgloveLive("127.0.0.1:0") as live:
        live.add_plant("line1")
        feeder = Feeder(live, "line1")

        def done():
            feeder.stop.set()
            feeder.join(timeout=30)
            live.close()

        feeder.start()
        try:
            channels, frames = asyncio.run(foxglove_read(live.port, "/wiener/line1/estimate", 30, done))
        finally:
            done()
        assert feeder.error is None
    for kind, schema in (("u", SAMPLE_SCHEMA), ("y", SAMPLE_SCHEMA), ("estimate", ESTIMATE_SCHEMA),
                         ("model", MODEL_SCHEMA)):
        ch = channels[f"/wiener/line1/{kind}"]
        assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"]) == ("json", "jsonschema", schema["title"])
        assert _strict_json(ch["schema"]) == schema
    seqs = []
    for log_time, payload in frames:
        msg = _strict_json(payload)
        assert payload == feeder.sent[msg["seq"]]  # exactly what was logged, in order
        assert log_time == msg["t"]  # log time = sample time
        assert isinstance(msg["gamma"][2], (float, type(None))) and len(msg["gamma"]) == 6
        assert all(isinstance(v, (int, float, type(None))) for v in msg["a"] + msg["b"] + msg["se_gamma"])
        seqs.append(msg["seq"])
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert any(isinstance(_strict_json(p)["gamma"][2], float) for _, p in frames)


@pytest.mark.integration
def test_close_disconnects_clients_and_stops_logging():
    live = FoxgloveLive(":0")
    live.add_plant("p")
    assert live.topics() == sorted(f"/wiener/p/{k}" for k in CHANNEL_KINDS)

    async def connected_then_closed():
        async with websockets.connect(f"ws://127.0.0.1:{live.port}", subprotocols=SUBPROTOCOLS,
                                      open_timeout=10) as ws:
            assert _strict_json(await asyncio.wait_for(ws.recv(), 10))["op"] == "serverInfo"
            live.close()
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await asyncio.wait_for(ws.recv(), 10)

    asyncio.run(connected_then_closed())
    live.close()  # idempotent
    assert live.topics() == []
    with pytest.raises(ConfigError):
        live.log("p", "u", {"seq": 0, "t": 0, "value": 1.0})


@pytest.mark.integration
def test_a_port_in_use_is_a_config_error():
    with FoxgloveLive("127.0.0.1:0") as a:
        with pytest.raises(ConfigError, match="cannot start the Foxglove server"):
            FoxgloveLive(f"127.0.0.1:{a.port}")


def test_bad_messages_and_names_are_data_errors():
    with FoxgloveLive("127.0.0.1:0", prefix="w") as live:
        assert foxglove_topic("w", "p", "model") == "/w/p/model"
        with pytest.raises(DataError):
            live.log("p", "status", {"t": 0})
        with pytest.raises(DataError):
            live.log("a/b", "u", {"seq": 0, "t": 0, "value": 1.0})
        for t in (None, -1, 1.5, "3"):
            with pytest.raises(DataError):
                live.log("p", "estimate", {"seq": 0, "t": t})
        with pytest.raises(DataError):
            live.log_sample("p", "estimate", 0, 0, 1.0)
        live.log("p", "estimate", {"seq": 0}, t=5)  # an explicit log time
        assert not live.subscribed("p", "estimate") and not live.subscribed("q", "u")


@pytest.mark.parametrize("spec", ["", "host", "127.0.0.1:", "127.0.0.1:65536", "a:b:1", "127.0.0.1:-1", "[::1"])
def test_bad_addresses_are_config_errors(spec):
    with pytest.raises(ConfigError):
        parse_address(spec)
