"""Helpers shared by the test files, as fixtures (the suite imports test files with importlib)."""

from __future__ import annotations

import asyncio
import json
import struct

import pytest
import websockets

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
