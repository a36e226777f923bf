"""Bounded resources: many dashboard and video clients, some that never read, cannot starve
the control loop or make the daemon's memory grow.

The clients run in a child process (this file run as a script), so their own work
does not share the daemon's interpreter; the daemon runs in this process, where the
test can count the motion loop's cycles and read its RSS.

A client that never reads is a raw TCP socket with a tiny receive buffer: the
kernel buffers fill in a moment, after which every byte the daemon still wanted to
send to it would have to sit in the daemon's memory. It must not: a blocked send
blocks that client's task only (uvicorn's transport flow control), and the client
is dropped when it stops answering WebSocket pings.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]

N_WS_READERS = 10
N_WS_STALLED = 20
N_VIDEO_READERS = 3
N_VIDEO_STALLED = 3
STALL_S = 16.0


# ---------------------------------------------------------------------------- the client process


def _stalled_socket(port: int, request: bytes) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: the window stays small
    s.connect(("127.0.0.1", port))
    s.sendall(request)
    return s


def _drain(s: socket.socket, window_s: float = 0.3) -> int:
    """Bytes that arrive in the first ``window_s`` after the client starts reading.

    A backlog queued for it (in the kernel or the daemon) arrives at loopback speed, GB/s;
    the live stream adds only its own rate (under 0.3 MB for MJPEG in 0.3 s).
    """
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    deadline = time.monotonic() + window_s
    total = 0
    try:
        while (left := deadline - time.monotonic()) > 0:
            s.settimeout(left)
            b = s.recv(1 << 16)
            if not b:
                break
            total += len(b)
    except (TimeoutError, socket.timeout, ConnectionError):
        pass
    return total


async def _ws_reader(url: str, stop: asyncio.Event, counts: dict[str, int]) -> None:
    import websockets

    async with websockets.connect(url, max_size=None) as ws:
        while not stop.is_set():
            try:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 1.0))
            except (TimeoutError, asyncio.TimeoutError):
                continue
            counts[msg.get("type", "?")] = counts.get(msg.get("type", "?"), 0) + 1


async def _video_reader(base: str, stop: asyncio.Event, counts: dict[str, int]) -> None:
    import httpx

    async with httpx.AsyncClient(base_url=base, timeout=10) as c, c.stream("GET", "/video.mjpg") as resp:
        async for chunk in resp.aiter_bytes():
            counts["frames"] = counts.get("frames", 0) + chunk.count(b"Content-Type: image/jpeg")
            if stop.is_set():
                return


async def clients(port: int, seconds: float) -> dict[str, object]:
    base = f"http://127.0.0.1:{port}"
    key = base64.b64encode(os.urandom(16)).decode()
    ws_req = (f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode()
    video_req = f"GET /video.mjpg HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode()
    stalled_ws = [_stalled_socket(port, ws_req) for _ in range(N_WS_STALLED)]
    stalled_video = [_stalled_socket(port, video_req) for _ in range(N_VIDEO_STALLED)]
    stop = asyncio.Event()
    ws_counts = [dict[str, int]() for _ in range(N_WS_READERS)]
    video_counts = [dict[str, int]() for _ in range(N_VIDEO_READERS)]
    tasks = [asyncio.create_task(_ws_reader(base.replace("http", "ws") + "/ws", stop, c)) for c in ws_counts]
    tasks += [asyncio.create_task(_video_reader(base, stop, c)) for c in video_counts]
    print("connected", flush=True)
    await asyncio.sleep(seconds)
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)
    # what each stalled client would receive if it read now: bounded buffering means a few hundred kB at most
    backlog_ws = [_drain(s) for s in stalled_ws]
    backlog_video = [_drain(s) for s in stalled_video]
    for s in stalled_ws + stalled_video:
        s.close()
    return {"ws": ws_counts, "video": video_counts, "backlog_ws": backlog_ws, "backlog_video": backlog_video}


# ---------------------------------------------------------------------------- the test


def _kernel_sndbuf_max() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/tcp_wmem").read_text().split()[2])
    except (OSError, IndexError, ValueError):
        return 4 * 2**20


def _queued_bytes(d) -> tuple[int, int]:
    """(total, largest) bytes the daemon holds in its HTTP/WebSocket transports' write buffers."""
    conns = getattr(getattr(d.daemon.server, "server_state", None), "connections", ())
    sizes = []
    for proto in list(conns):
        t = getattr(proto, "transport", None)
        if t is not None and not t.is_closing():
            sizes.append(t.get_write_buffer_size())
    return sum(sizes), max(sizes, default=0)


def _motion_rate(d, seconds: float) -> float:
    """Motion loop cycles per second of clock time."""
    seq0, t0 = d.ctx.bus.motion.seq, d.ctx.clock.now()
    time.sleep(seconds)
    return (d.ctx.bus.motion.seq - seq0) / (d.ctx.clock.now() - t0)


def test_many_and_stalled_clients_do_not_starve_control_or_grow_memory(make_daemon):
    d = make_daemon()
    d.wait_for(lambda: d.ctx.bus.scan.latest is not None and d.ctx.bus.annotated.latest is not None, 20, what="scans and frames")
    hz = d.cfg.safety.motion_hz
    baseline = _motion_rate(d, 2.0)
    proc = psutil.Process()
    child = subprocess.Popen(
        [sys.executable, __file__, "clients", str(d.daemon.bound_port), str(STALL_S)],
        stdout=subprocess.PIPE, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == b"connected"
        time.sleep(4.0)  # the stalled sockets' kernel buffers fill; from here on any backlog would be the daemon's
        rss = [proc.memory_info().rss]
        rates, queued = [], []
        for _ in range(int(STALL_S - 6)):
            rates.append(_motion_rate(d, 1.0))
            rss.append(proc.memory_info().rss)
            queued.append(d.call(_queued_bytes, d))
        out, _ = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    result = json.loads(out.decode().strip().splitlines()[-1])
    print(f"motion loop: baseline {baseline:.1f} Hz, with clients min {min(rates):.1f} / mean {sum(rates) / len(rates):.1f} Hz "
          f"(target {hz:g}); RSS {rss[0] / 2**20:.1f} -> {rss[-1] / 2**20:.1f} MiB; "
          f"backlog ws max {max(result['backlog_ws'])} B, video max {max(result['backlog_video'])} B; "
          f"daemon write buffers max total {max(q[0] for q in queued)} B, largest {max(q[1] for q in queued)} B; lag {d.ctx.lag.percentiles()}")

    # the control loop kept its rate, second by second, while 36 clients were attached
    # Mean over the window ≥ 90 %: one late cycle in a 1 s bin is already −5 %, and on the shared
    # 2-core machine (load 10+) other processes cost single bins up to 25 %. No second at half rate.
    assert sum(rates) / len(rates) >= 0.9 * hz and min(rates) >= 0.5 * hz, rates
    # the readers were served normally despite the stalled ones (a blocked send blocks only its own client)
    pose_hz = d.cfg.api.ws_pose_hz
    for c in result["ws"]:
        assert c.get("pose", 0) >= 0.5 * pose_hz * STALL_S, c
        assert c.get("scan", 0) > 0 and c.get("status", 0) > 0, c
    for c in result["video"]:
        assert c.get("frames", 0) >= 0.3 * d.cfg.camera.fps * STALL_S, c
    # the stalled clients did not accumulate a backlog beyond what the kernel's socket buffer holds
    # (tcp_wmem max, 4 MiB here): 16 s of unbounded MJPEG would be > 10 MB per client
    assert max(result["backlog_video"]) < _kernel_sndbuf_max() + 2**20, result["backlog_video"]
    assert max(result["backlog_ws"]) < 1 * 2**20, result["backlog_ws"]
    # what the daemon itself holds for them: asyncio's write buffers stay near the transport's high-water
    # mark (64 KiB) plus one message, per client, however long the client stalls
    assert max(q[1] for q in queued) < 512 * 1024, queued
    assert max(q[0] for q in queued) < (N_WS_STALLED + N_VIDEO_STALLED) * 512 * 1024, queued
    # and RSS did not climb grossly: only a coarse check, since the idle daemon's RSS itself swings by
    # ±30 MB (numpy buffers of the mapper and costmap); the write-buffer figures above are the precise one
    growth = (sorted(rss[-4:])[1] - sorted(rss[:4])[1]) / 2**20
    assert growth < 40.0, f"RSS grew {growth:.1f} MiB with stalled clients attached"
    # everything still runs; the dropped and finished clients left nothing behind
    assert all(v.running for v in d.ctx.services.values())
    with d.client() as c:
        assert c.get("/api/health").json()["ok"]


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "clients":
    print(json.dumps(asyncio.run(clients(int(sys.argv[2]), float(sys.argv[3])))), flush=True)
