"""WS /ws with several dashboards: each message is encoded once, not once per client.

The sender loops run on the event loop, so per-client encoding made the loop's work
grow with the number of dashboards (the soak's loop lag, issue 7).
"""

from __future__ import annotations

import asyncio
import json
import time

import websockets

N_CLIENTS = 5
SECONDS = 3.0


def test_many_dashboards_share_one_encoding_of_each_message(sim_daemon):
    d = sim_daemon
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None, what="a first scan")
    url = d.url.replace("http", "ws") + "/ws"
    shared = d.daemon.server.config.app.state

    async def client(out: list[str], extensions: list[str | None]) -> None:
        async with websockets.connect(url, max_size=None) as ws:
            extensions.append(ws.response.headers.get("Sec-WebSocket-Extensions"))
            t_end = time.monotonic() + SECONDS
            while time.monotonic() < t_end:
                try:
                    out.append(await asyncio.wait_for(ws.recv(), 1.0))
                except (TimeoutError, asyncio.TimeoutError):
                    pass

    async def main() -> tuple[list[list[str]], list[str | None], int, dict[str, int]]:
        outs: list[list[str]] = [[] for _ in range(N_CLIENTS)]
        ext: list[str | None] = []
        seq0 = d.call(lambda: d.ctx.bus.scan.seq)
        builds0 = dict(getattr(shared, "ws_shared").builds) if hasattr(shared, "ws_shared") else {}
        await asyncio.gather(*(client(o, ext) for o in outs))
        scans = d.call(lambda: d.ctx.bus.scan.seq) - seq0
        builds = {k: v - builds0.get(k, 0) for k, v in shared.ws_shared.builds.items()}
        return outs, ext, scans, builds

    outs, ext, scans, builds = asyncio.run(main())
    scans_seen = [[m for m in o if json.loads(m)["type"] == "scan"] for o in outs]
    # every dashboard gets the scans at the lidar rate ...
    assert scans >= SECONDS * 5 * 0.6
    for got in scans_seen:
        assert len(got) >= scans * 0.6, f"a client got {len(got)} of {scans} scans"
    # ... but each scan was encoded once for all of them (a scan published just before the
    # clients connected may be encoded inside the window too)
    assert builds["scan"] <= scans + 1, f"{builds['scan']} scan encodings for {scans} scans and {N_CLIENTS} clients"
    assert builds["status"] <= SECONDS + 2
    # the same scan is the same text for everyone
    common = set(scans_seen[0]).intersection(*map(set, scans_seen[1:]))
    assert len(common) >= scans * 0.5
    # no per-client compression on the event loop
    assert ext == [None] * N_CLIENTS
