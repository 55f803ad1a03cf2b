"""The telemetry hub: subscribers get every frame in order (or count what they lost), and a
subscriber is woken once per wait, not once per frame."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

from server.sessions.fanout import TelemetryHub


class CountingLoop:
    """The running loop, counting the wake-ups the hub schedules on it."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.wakes = 0

    def call_soon_threadsafe(self, fn: Any, *args: Any) -> Any:
        self.wakes += 1
        return self.loop.call_soon_threadsafe(fn, *args)


def test_frames_published_while_nobody_waits_wake_nobody_and_arrive_together() -> None:
    async def run() -> None:
        hub = TelemetryHub(capacity=64)
        sub = hub.subscribe()
        assert await sub.next(timeout=0.01) == []  # registers its waiter
        counting = CountingLoop(asyncio.get_running_loop())
        sub._waiter.loop = counting  # type: ignore[union-attr]
        for i in range(10):  # a busy or pacing subscriber: not waiting
            hub.publish({"i": i})
        assert counting.wakes == 0
        got = await sub.next(timeout=1.0)
        assert [p.frame["i"] for p in got] == list(range(10)) and sub.lost == 0

        waiter = asyncio.ensure_future(sub.next(timeout=2.0))
        await asyncio.sleep(0.01)  # now it waits

        def burst() -> None:  # the device host's reader thread
            for i in range(10, 30):
                hub.publish({"i": i})

        t = threading.Thread(target=burst)
        t.start()
        t.join()
        got = await waiter
        assert counting.wakes == 1  # one wake-up for the whole burst
        rest = got + sub.take()
        assert [p.frame["i"] for p in rest] == list(range(10, 30))

    asyncio.run(run())


def test_a_slow_subscriber_counts_what_the_ring_dropped() -> None:
    hub = TelemetryHub(capacity=8)
    sub = hub.subscribe()
    for i in range(20):
        hub.publish({"i": i})
    got = sub.take()
    assert [p.frame["i"] for p in got] == list(range(12, 20))
    assert sub.lost == 12
    hub.publish({"i": 20})
    assert [p.frame["i"] for p in sub.take()] == [20] and sub.lost == 12
    assert sub.take() == []


def test_closing_the_hub_wakes_a_waiting_subscriber() -> None:
    async def run() -> None:
        hub = TelemetryHub()
        sub = hub.subscribe()
        waiter = asyncio.ensure_future(sub.next(timeout=5.0))
        await asyncio.sleep(0.01)
        threading.Thread(target=hub.close).start()
        assert await asyncio.wait_for(waiter, 2.0) == []
        assert hub.closed

    asyncio.run(run())
