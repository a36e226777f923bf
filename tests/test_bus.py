import asyncio
import threading

import pytest

from robotd.bus import Bus, Topic


async def test_latest_value_and_subscribe_skips_when_slow():
    t: Topic[int] = Topic("x")
    assert t.latest is None
    seen = []

    async def consumer():
        async for v in t.subscribe():
            seen.append(v)
            await asyncio.sleep(0.05)  # slow consumer
            if v == 99:
                return

    task = asyncio.create_task(consumer())
    await asyncio.sleep(0)
    for i in range(100):
        t.publish(i)  # never blocks, even with a slow subscriber
        await asyncio.sleep(0.001)
    await asyncio.wait_for(task, 5)
    assert t.latest == 99
    assert seen[-1] == 99
    assert len(seen) < 20  # intermediate values were skipped, not queued
    assert seen == sorted(seen)


async def test_subscribe_yields_current_value_first_unless_skipped():
    t: Topic[str] = Topic("s")
    t.publish("a")
    it = t.subscribe()
    assert await asyncio.wait_for(it.__anext__(), 1) == "a"
    it2 = t.subscribe(skip_current=True)
    nxt = asyncio.ensure_future(it2.__anext__())
    await asyncio.sleep(0.01)
    assert not nxt.done()
    t.publish("b")
    assert await asyncio.wait_for(nxt, 1) == "b"


async def test_wait_newer_timeout():
    t: Topic[int] = Topic("t")
    with pytest.raises((TimeoutError, asyncio.TimeoutError)):
        await t.wait_newer(0, timeout=0.05)


async def test_publish_from_a_thread():
    bus = Bus()
    bus.bind_loop(asyncio.get_running_loop())
    th = threading.Thread(target=lambda: bus.scan.publish_threadsafe("from-thread"))  # type: ignore[arg-type]
    th.start()
    th.join()
    seq, value = await asyncio.wait_for(bus.scan.wait_newer(0), 1)
    assert (seq, value) == (1, "from-thread")


def test_publish_threadsafe_needs_a_loop():
    with pytest.raises(RuntimeError, match="not bound"):
        Topic("lonely").publish_threadsafe(1)
