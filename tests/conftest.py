"""Helpers shared by the test files, as fixtures (the suite imports test files with importlib)."""

from __future__ import annotations

import asyncio
import json
import struct
from types import SimpleNamespace

import numpy as np
import pytest
import websockets

from online_wiener.mcap_io import estimate_message, read_recording
from online_wiener.recursive import OnlineIdentifier
from online_wiener.transport import free_port, loopback_endpoint, open_router
from servicetools import DEADLINE, ClientSession, Service, wait_until


FOXGLOVE_SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
_OP_MESSAGE_DATA = 1
_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time (ns)


def strict_json(data):
    """``json.loads`` that refuses NaN and Infinity."""
    def no_constant(name):
        raise AssertionError(f"non-JSON constant {name}")

    return json.loads(data, parse_constant=no_constant)


async def foxglove_read(port, want_topic, n_messages, done=None, timeout=30):
    """A Foxglove WebSocket client: subscribe to ``want_topic``, read ``n_messages`` message frames.

    Returns ``(channels by topic, [(log_time, payload)])``; calls ``done()`` (in a thread)
    once it has them, still connected.
    """
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=FOXGLOVE_SUBPROTOCOLS,
                                  open_timeout=10, close_timeout=0.5) as ws:
        assert ws.subprotocol in FOXGLOVE_SUBPROTOCOLS
        info = strict_json(await asyncio.wait_for(ws.recv(), timeout))
        assert info["op"] == "serverInfo"
        channels = {}
        while want_topic not in channels:
            op = strict_json(await asyncio.wait_for(ws.recv(), timeout))
            if op["op"] == "advertise":
                channels.update({c["topic"]: c for c in op["channels"]})
        ch = channels[want_topic]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 42, "channelId": ch["id"]}]}))
        frames = []
        while len(frames) < n_messages:
            msg = await asyncio.wait_for(ws.recv(), timeout)
            if isinstance(msg, bytes):
                op, sub, log_time = _HEADER.unpack_from(msg)
                assert (op, sub) == (_OP_MESSAGE_DATA, 42)
                frames.append((log_time, msg[_HEADER.size:]))
            elif strict_json(msg)["op"] == "advertise":
                channels.update({c["topic"]: c for c in strict_json(msg)["channels"]})
        if done is not None:
            await asyncio.to_thread(done)
        return channels, frames


@pytest.fixture
def foxglove_client():
    """``foxglove_read`` (see there) and ``strict_json``."""
    return foxglove_read, strict_json


# ------------------------------------------------ a service in a subprocess, a client
class Client(ClientSession):
    """A zenoh-python client session: estimates received, status queries."""

    def __init__(self, ep):
        super().__init__(ep)
        self._est = []

    def subscribe_estimates(self, plant):
        def on(sample):
            with self._lock:
                self._est.append(sample.payload.to_bytes())

        self.ents.append(self.session.declare_subscriber(f"wiener/{plant}/estimate", on))

    def got(self):
        with self._lock:
            return list(self._est)

    def status(self, plant):
        for rep in self.session.get(f"wiener/{plant}/status", timeout=3.0):
            if rep.ok is not None:
                return json.loads(rep.ok.payload.to_bytes())
        return None

    def wait_status(self, plant, cond, what):
        return self.wait_for(lambda: self.status(plant), cond, what)

    def publisher(self, k):
        return self.blocking_publisher(k)

    def control(self, plant, payload):
        """A control query; ``("ok", status)`` or ``("err", {"error": reason})``."""
        for rep in self.session.get(f"wiener/{plant}/control", payload=payload, timeout=10.0):
            if rep.ok is not None:
                return "ok", json.loads(rep.ok.payload.to_bytes())
            return "err", json.loads(rep.err.payload.to_bytes())
        return None, None


@pytest.fixture
def router():
    """A Zenoh router on a free loopback port; its endpoint."""
    ep = loopback_endpoint(free_port())
    r = open_router(ep)
    try:
        yield ep
    finally:
        r.close()


@pytest.fixture
def serve_tools():
    """``Service`` (``online-wiener serve`` in a subprocess), ``Client`` (a Zenoh client) and ``wait_until``."""
    return SimpleNamespace(Service=Service, Client=Client, wait_until=wait_until, DEADLINE=DEADLINE)


def _ulp_perturbed_estimates(path, seed: int = 0) -> dict[int, dict]:
    """The recorded estimates of ``path`` recomputed from its samples, each moved by one ulp at random.

    The arithmetic then differs from the recording's at the level of a BLAS kernel's rounding:
    how the tests make "another platform" without changing the machine's BLAS settings.
    """
    rec = read_recording(path)
    p = rec.plant()
    rng = np.random.default_rng(seed)
    u = np.where(rng.random(p.n) < 0.5, np.nextafter(p.u, np.inf), p.u)
    y = np.where(rng.random(p.n) < 0.5, np.nextafter(p.y, -np.inf), p.y)
    ident = OnlineIdentifier(*rec.orders, **rec.options)
    out, pos = {}, 0
    index = {s: i for i, s in enumerate(p.seq.tolist())}
    for m in p.estimates:
        i = index[m["seq"]]
        est = ident.update_many(u[pos : i + 1], y[pos : i + 1])
        pos = i + 1
        out[m["seq"]] = estimate_message(est, m["seq"], m["t"])
    return out


@pytest.fixture(scope="session")
def ulp_perturbed_estimates():
    """``f(path, seed=0)``: a recording's estimates recomputed from its samples moved by one ulp."""
    return _ulp_perturbed_estimates


@pytest.fixture
def reference_kernel(monkeypatch):
    """Identifiers made in the test run the numpy reference (as ``ONLINE_WIENER_KERNEL=numpy``),
    not the compiled kernels."""
    from online_wiener import kernels

    monkeypatch.setattr(kernels, "name", lambda: "numpy")
