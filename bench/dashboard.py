"""What the dashboard costs: WebSocket telemetry per client, and drawing the map in a browser.

    .venv/bin/python bench/dashboard.py [--seconds 20] [--json OUT]

Phase "telemetry": one raw WebSocket client on /ws for the duration, while the
simulated robot drives a slow circle; bytes and messages per second by message
type (what one dashboard tab costs the network and the daemon).
Phase "browser": the dashboard in headless Debian Chromium for the duration
(same driving): map draw time p50/p99/max and draws per second (from the
page's own MapView.stats()), JS heap, and the daemon's loop lag meanwhile.
The browser phase is skipped, saying why, when /usr/bin/chromium is missing.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import websockets

ROOT = Path(__file__).resolve().parents[1]
# the repository before bench/ (whose drivers.py would shadow the drivers package), then tests/
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]
from conftest import RunningDaemon, sim_overrides  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]


def _drive_circle(d: RunningDaemon, stop: threading.Event) -> None:
    """Keep the robot moving (so pose, scan and map change) through the same API the dashboard uses."""
    with d.client() as c:
        while not stop.is_set():
            c.post("/api/cmd_vel", json={"linear": 0.12, "angular": 0.35})
            time.sleep(0.2)


def telemetry(d: RunningDaemon, seconds: float) -> dict[str, Any]:
    counts: dict[str, list[int]] = defaultdict(lambda: [0, 0])

    async def run() -> None:
        async with websockets.connect(d.url.replace("http", "ws") + "/ws", max_size=2**24) as ws:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                raw = await asyncio.wait_for(ws.recv(), 5)
                kind = json.loads(raw).get("type", "?")
                counts[kind][0] += 1
                counts[kind][1] += len(raw)

    asyncio.run(run())
    rows = {k: {"msgs_per_s": round(n / seconds, 2), "bytes_per_msg": round(b / max(1, n)), "kB_per_s": round(b / seconds / 1024, 2)}
            for k, (n, b) in sorted(counts.items())}
    total = sum(b for _, b in counts.values())
    return {"by_type": rows, "total_kB_per_s": round(total / seconds / 1024, 2)}


def browser(d: RunningDaemon, seconds: float) -> dict[str, Any]:
    if not CHROMIUM.exists():
        return {"skipped": f"{CHROMIUM} is missing"}
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
        page = b.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(d.url + "/")
        page.wait_for_function("document.querySelector('#conn').dataset.state === 'connected'", timeout=20_000)
        page.wait_for_function("window.robotd.map.pose !== null", timeout=20_000)
        page.evaluate("window.robotd.map._drawMs.length = 0; window.robotd.map._draws = 0; window.robotd.map.gridMs.length = 0")
        d.ctx.lag.samples.clear()
        t0 = time.monotonic()
        time.sleep(seconds)
        dt = time.monotonic() - t0
        st = page.evaluate("window.robotd.map.stats()")
        heap = page.evaluate("performance.memory ? performance.memory.usedJSHeapSize : null")
        grid = page.evaluate("+(document.querySelector('canvas[aria-label=Map]').dataset.gridKnown || 0)")
        grid_ms = page.evaluate("window.robotd.map.gridMs.slice().sort((a, b) => a - b)")
        grid_size = page.evaluate("window.robotd.map.grid ? [window.robotd.map.grid.width, window.robotd.map.grid.height] : null")
        b.close()
    return {
        "map_draws_per_s": round(st["draws"] / dt, 1),
        "map_draw_p50_ms": round(st["p50_ms"], 2),
        "map_draw_p99_ms": round(st["p99_ms"], 2),
        "map_draw_max_ms": round(st["max_ms"], 2),
        "grid_cells_known": grid,
        "grid_size": grid_size,
        "grid_decode_p50_ms": round(grid_ms[len(grid_ms) // 2], 2) if grid_ms else None,
        "grid_decode_max_ms": round(grid_ms[-1], 2) if grid_ms else None,
        "js_heap_mb": round(heap / 2**20, 1) if heap else None,
        "daemon_loop_lag": d.ctx.lag.percentiles(),
        "console_errors": len(errors),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = RunningDaemon(sim_overrides(Path(tmp))).start()
        stop = threading.Event()
        driver = threading.Thread(target=_drive_circle, args=(d, stop), daemon=True)
        driver.start()
        try:
            tel = telemetry(d, a.seconds)
            br = browser(d, a.seconds)
        finally:
            stop.set()
            driver.join(2)
            d.stop()
    print(f"WS telemetry, one client, {a.seconds:.0f} s (robot driving a circle)")
    print(f"{'type':<12}{'msgs/s':>9}{'bytes/msg':>11}{'kB/s':>8}")
    for k, r in tel["by_type"].items():
        print(f"{k:<12}{r['msgs_per_s']:>9}{r['bytes_per_msg']:>11}{r['kB_per_s']:>8}")
    print(f"{'total':<12}{'':>9}{'':>11}{tel['total_kB_per_s']:>8}")
    print()
    if "skipped" in br:
        print(f"browser phase skipped: {br['skipped']}")
    else:
        print(f"Dashboard in headless Chromium, {a.seconds:.0f} s")
        for k, v in br.items():
            print(f"  {k:<20} {v}")
    if a.json:
        a.json.write_text(json.dumps({"seconds": a.seconds, "telemetry": tel, "browser": br}, indent=2))


if __name__ == "__main__":
    main()
