"""Driver costs: parser throughput against the devices' byte rates, and CPU at nominal rates.

    .venv/bin/python bench/drivers.py [--seconds 10] [--json OUT]

Part 1 ("parse"): LDS-01 / LDS-02 streams (clean, and with 5 % of the stream
random garbage) and OpenCR status blocks are generated in memory and pushed
through the parsers and revolution assemblers on one core. "× line rate"
compares with what the serial line can carry at the device's baud (LDS-01
230400 → 23 040 B/s, LDS-02 115200 → 11 520 B/s), a bound above the sensors'
real data rate (≈ 12 600 and 9 000 B/s at 5 Hz).

Part 2 ("cpu"): each real driver runs against its fake device for
``--seconds`` at nominal rate — lidar at 5 Hz; wheel bases polled at 20 Hz
with the motion service's 10 Hz command re-send. The fake runs in a child
process, so the CPU measured (this process, all threads) is the driver's: the
reader thread, the SDK transfers, the event loop work.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import random
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.fake.lds import FakeLds01, FakeLds02  # noqa: E402
from drivers.lds import LDS01_BAUD, LDS02_BAUD, Lds01Assembler, Lds01Parser, Lds02Assembler, Lds02Parser  # noqa: E402
from drivers.opencr import READ_LEN, OpenCRState  # noqa: E402


def _stream(fake, seconds: float, garbage: float, seed: int = 1) -> bytes:
    rng = random.Random(seed)
    n = int(fake.packets_per_second() * seconds)
    parts = []
    for i in range(n):
        pkt = fake.packet(i)
        parts.append(pkt)
        if garbage and rng.random() < garbage * 4:
            parts.append(bytes(rng.randrange(256) for _ in range(len(pkt) // 4)))
    return b"".join(parts)


def bench_parser(kind: str, seconds: float, garbage: float) -> dict:
    fake = FakeLds01("/x") if kind == "LDS-01" else FakeLds02("/x")
    data = _stream(fake, seconds, garbage)
    parser = Lds01Parser() if kind == "LDS-01" else Lds02Parser()
    asm = Lds01Assembler() if kind == "LDS-01" else Lds02Assembler()
    chunk = 512  # what the reader thread asks pyserial for
    t0 = time.process_time()
    scans = 0
    for i in range(0, len(data), chunk):
        for pkt in parser.feed(data[i : i + chunk]):
            if asm.add(pkt, 0.0) is not None:  # type: ignore[arg-type]
                scans += 1
    dt = time.process_time() - t0
    line = (LDS01_BAUD if kind == "LDS-01" else LDS02_BAUD) / 10.0
    return {
        "device": kind,
        "stream": "5% garbage" if garbage else "clean",
        "bytes": len(data),
        "scans": scans,
        "cpu_s": round(dt, 4),
        "MB_per_s": round(len(data) / dt / 1e6, 2),
        "x_line_rate": round(len(data) / dt / line, 1),
        "x_real_time": round(seconds / dt, 1),
        "malformed": parser.malformed,
    }


def bench_opencr_decode(n: int = 20000) -> dict:
    block = bytes(random.Random(2).randrange(256) for _ in range(READ_LEN))
    t0 = time.process_time()
    for _ in range(n):
        OpenCRState(block)
    dt = time.process_time() - t0
    return {"device": "OpenCR", "stream": "172-byte block decode", "bytes": n * READ_LEN, "scans": 0,
            "cpu_s": round(dt, 4), "MB_per_s": round(n * READ_LEN / dt / 1e6, 2),
            "x_line_rate": None, "x_real_time": round(n / 20.0 / dt, 1), "malformed": 0}


# ---------------------------------------------------------------------------------------- CPU share


def _fake_main(kind: str, path: str, ready, stop) -> None:
    from drivers.fake import FakeLds01, FakeLds02, fake_opencr, fake_xl430_bus

    if kind == "lds01":
        f = FakeLds01(path).start()
    elif kind == "lds02":
        f = FakeLds02(path).start()
    elif kind == "opencr":
        f, _ = fake_opencr(path)
        f.start()
    else:
        f, _, _ = fake_xl430_bus(path)
        f.start()
    ready.set()
    stop.wait()
    f.stop()


async def _run_driver(kind: str, path: str, seconds: float) -> dict:
    import drivers.dynamixel as dxl_mod

    quiet = dxl_mod.QuietPortHandler
    if kind.endswith("-stock"):  # the SDK's own PortHandler, which spins while waiting for a reply
        import dynamixel_sdk

        dxl_mod.QuietPortHandler = dynamixel_sdk.PortHandler
        kind = kind.removesuffix("-stock")
    try:
        return await _run_driver_inner(kind, path, seconds)
    finally:
        dxl_mod.QuietPortHandler = quiet


async def _run_driver_inner(kind: str, path: str, seconds: float) -> dict:
    from drivers.lds import LdsLidar
    from drivers.opencr import OpenCRBase
    from drivers.xl430 import XL430Base
    from robotd.clock import Clock
    from robotd.config import load_config

    clock = Clock()
    count = 0
    if kind.startswith("lds"):
        dev = LdsLidar(path, clock, model=kind)
        await dev.start()
        stream = dev.scans()
    else:
        cfg = load_config(profile="burger", env={}, overrides={"base": {"port": path, "kind": "xl430" if kind == "xl430" else "opencr"}})
        dev = OpenCRBase(cfg, clock) if kind == "opencr" else XL430Base(cfg, clock)
        await dev.start()
        stream = dev.odometry()

    async def consume():
        nonlocal count
        async for _ in stream:
            count += 1

    async def command():
        while True:  # what the motion service does while driving: re-send every 0.1 s
            try:
                await dev.set_velocity(0.1, 0.2)
            except Exception:
                pass
            await asyncio.sleep(0.1)

    tasks = [asyncio.create_task(consume())]
    if not kind.startswith("lds"):
        tasks.append(asyncio.create_task(command()))
    await asyncio.sleep(1.0)  # warm up: open, detect, first revolution
    count = 0
    c0, w0 = time.process_time(), time.monotonic()
    await asyncio.sleep(seconds)
    cpu, wall = time.process_time() - c0, time.monotonic() - w0
    n = count
    for t in tasks:
        t.cancel()
    await dev.close()
    what = "scans" if kind.startswith("lds") else "odometry"
    return {"driver": kind + ("" if dxl_port_is_quiet() else "-stock"), "seconds": round(wall, 2), f"{what}_per_s": round(n / wall, 1),
            "rate": round(n / wall, 1), "cpu_percent_of_one_core": round(100.0 * cpu / wall, 2),
            "health": dev.health().state}


def dxl_port_is_quiet() -> bool:
    import drivers.dynamixel as dxl_mod

    return dxl_mod.QuietPortHandler.__name__ == "QuietPortHandler"


def bench_cpu(kind: str, seconds: float) -> dict:
    tmp = tempfile.mkdtemp(prefix="bench-drivers-")
    path = os.path.join(tmp, "tty" + kind)
    ctx = mp.get_context("fork")
    ready, stop = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_fake_main, args=(kind.removesuffix("-stock"), path, ready, stop), daemon=True)
    proc.start()
    ready.wait(10)
    try:
        return asyncio.run(_run_driver(kind, path, seconds))
    finally:
        stop.set()
        proc.join(5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="per CPU-share run (default 10)")
    ap.add_argument("--stream-seconds", type=float, default=60.0, help="seconds of sensor data per parser run")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    parse = [bench_parser(k, args.stream_seconds, g) for k in ("LDS-01", "LDS-02") for g in (0.0, 0.05)]
    parse.append(bench_opencr_decode())
    print(f"Parser throughput ({args.stream_seconds:g} s of sensor data per run, one core)")
    print(f"{'device':8} {'stream':22} {'bytes':>9} {'scans':>6} {'cpu s':>7} {'MB/s':>6} {'× line':>7} {'× real':>7} {'bad':>5}")
    for r in parse:
        xl = "-" if r["x_line_rate"] is None else f"{r['x_line_rate']:.0f}"
        print(f"{r['device']:8} {r['stream']:22} {r['bytes']:9d} {r['scans']:6d} {r['cpu_s']:7.3f} {r['MB_per_s']:6.2f} {xl:>7} {r['x_real_time']:7.0f} {r['malformed']:5d}")

    cpu = [bench_cpu(k, args.seconds) for k in ("lds01", "lds02", "opencr", "xl430", "opencr-stock")]
    print(f"\nDriver CPU at nominal rates against the fakes ({args.seconds:g} s each; fake in a child process)")
    print(f"{'driver':13} {'msgs/s':>7} {'CPU % of one core':>18} {'health':>7}")
    for r in cpu:
        print(f"{r['driver']:13} {r['rate']:7.1f} {r['cpu_percent_of_one_core']:18.2f} {r['health']:>7}")
    if args.json:
        args.json.write_text(json.dumps({"parse": parse, "cpu": cpu, "seconds": args.seconds,
                                         "stream_seconds": args.stream_seconds, "cores": os.cpu_count()}, indent=2))


if __name__ == "__main__":
    main()
