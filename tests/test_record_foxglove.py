"""The live Foxglove WebSocket (extra ``foxglove``): the recorder's channels to a connected client."""

from __future__ import annotations

import asyncio
import json
import struct

import pytest
import websockets

from robotd.config import ConfigError, load_config
from robotd.record.live import check_access

pytest.importorskip("foxglove", reason="the foxglove extra (foxglove-sdk) is not installed")


def test_foxglove_client_sees_the_channels_and_gets_scans(make_daemon):
    d = make_daemon({"foxglove": {"enabled": True, "port": 0}}, speed=2.0)
    live = d.ctx.foxglove
    d.wait_for(lambda: live.port, what="the Foxglove server to listen")

    async def client():
        async with websockets.connect(f"ws://127.0.0.1:{live.port}", subprotocols=["foxglove.sdk.v1"], max_size=2**26) as ws:
            channels = {}
            while "/scan" not in channels or "/odom" not in channels:
                msg = await asyncio.wait_for(ws.recv(), 20)
                if isinstance(msg, str):
                    j = json.loads(msg)
                    if j["op"] == "advertise":
                        channels.update({c["topic"]: c for c in j["channels"]})
            scan = channels["/scan"]
            assert scan["schemaName"] == "foxglove.LaserScan" and scan["encoding"] == "json"
            assert channels["/odom"]["schemaName"] == "foxglove.PoseInFrame"
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": scan["id"]}]}))
            while True:
                msg = await asyncio.wait_for(ws.recv(), 20)
                if isinstance(msg, bytes) and msg[0] == 0x01:
                    sub, ts = struct.unpack_from("<IQ", msg, 1)
                    body = json.loads(msg[13:])
                    assert sub == 7 and ts > 0
                    return body

    body = asyncio.run(client())
    assert body["frame_id"] == "laser" and len(body["ranges"]) > 100


def test_foxglove_refuses_a_network_address_it_cannot_protect():
    cfg = load_config(overrides={"foxglove": {"enabled": True, "host": "0.0.0.0"}, "api": {"token": "s3cret"}}, env={})
    with pytest.raises(ConfigError, match="cannot check api.token"):
        check_access(cfg)
    cfg = load_config(overrides={"foxglove": {"enabled": True, "host": "0.0.0.0"}}, env={})
    with pytest.raises(ConfigError, match="api.insecure"):
        check_access(cfg)
    check_access(load_config(overrides={"foxglove": {"enabled": True, "host": "0.0.0.0"}, "api": {"insecure": True}}, env={}))
    check_access(load_config(overrides={"foxglove": {"enabled": True}, "api": {"token": "s3cret"}}, env={}))  # loopback: fine
