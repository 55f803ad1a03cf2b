"""Telemetry fan-out: the device loop publishes, any number of subscribers read, nobody waits.

The device thread appends to a bounded ring and wakes the subscribers that are waiting with
``call_soon_threadsafe`` (a non-blocking write to the loop's self-pipe), once per wait: one
that is busy, or pacing itself, is not woken for every frame. A subscriber that reads too
slowly finds its oldest frames gone (``lost`` counts them); the loop never blocks on it, never
holds more than ``capacity`` frames, and never serialises a frame twice."""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class Published:
    seq: int
    frame: dict[str, object]
    wall: float  # time.time() when published
    _text: str | None = None

    @property
    def text(self) -> str:
        # Serialised on first use by any subscriber, once for all of them.
        if self._text is None:
            self._text = json.dumps(self.frame, separators=(",", ":"), allow_nan=False)
        return self._text


@dataclass(eq=False)  # hashed by identity: one per subscription
class _Waiter:
    loop: asyncio.AbstractEventLoop
    event: asyncio.Event
    #: Set by the subscriber just before it waits, cleared by the first publish that wakes it.
    waiting: bool = False


@dataclass
class Subscription:
    """One subscriber's place in the stream."""

    hub: TelemetryHub
    last_seq: int
    lost: int = 0
    _waiter: _Waiter | None = field(default=None, repr=False)

    def take(self) -> list[Published]:
        """The frames published since the last take (the oldest may be gone: see ``lost``)."""
        items = self.hub._after(self.last_seq)
        if items:
            expected = items[-1].seq - self.last_seq
            self.lost += expected - len(items)
            self.last_seq = items[-1].seq
        return items

    async def next(self, timeout: float | None = None) -> list[Published]:
        """Wait (up to ``timeout`` s) for frames after the last take and return them."""
        items = self.take()
        if items or self.hub.closed:
            return items
        w = self._waiter
        if w is None:
            w = self._waiter = _Waiter(asyncio.get_running_loop(), asyncio.Event())
            self.hub._add_waiter(w)
        w.event.clear()
        w.waiting = True
        # A frame published before ``waiting`` was set woke nobody: it is in the ring by now.
        items = self.take()
        if items:
            w.waiting = False
            return items
        try:
            async with asyncio.timeout(timeout):
                await w.event.wait()
        except TimeoutError:
            return []
        finally:
            w.waiting = False
        return self.take()

    def close(self) -> None:
        if self._waiter is not None:
            self.hub._remove_waiter(self._waiter)
            self._waiter = None


class TelemetryHub:
    """A bounded ring of frames with thread-safe publishing and async or polled readers."""

    def __init__(self, capacity: int = 512) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._ring: deque[Published] = deque(maxlen=capacity)
        self._lock = threading.Lock()
        self._seq = 0
        self._waiters: set[_Waiter] = set()
        self._listeners: list[Callable[[Published], None]] = []
        self.closed = False

    def publish(self, frame: dict[str, object]) -> Published:
        with self._lock:
            self._seq += 1
            item = Published(self._seq, frame, time.time())
            self._ring.append(item)
            waiters = list(self._waiters)
            listeners = list(self._listeners)
        for w in waiters:
            if not w.waiting:
                continue
            w.waiting = False  # the rest of this wait's frames need no wake-up of their own
            try:
                w.loop.call_soon_threadsafe(w.event.set)
            except RuntimeError:  # that subscriber's loop has closed
                self._remove_waiter(w)
        for listener in listeners:
            try:
                listener(item)
            except Exception:  # a listener's failure must not reach the device loop
                self.remove_listener(listener)
        return item

    def close(self) -> None:
        """No more frames: wake every subscriber so it can finish."""
        with self._lock:
            self.closed = True
            waiters = list(self._waiters)
        for w in waiters:
            with contextlib.suppress(RuntimeError):  # that loop has closed
                w.loop.call_soon_threadsafe(w.event.set)

    def latest(self) -> Published | None:
        with self._lock:
            return self._ring[-1] if self._ring else None

    def subscribe(self, from_latest: bool = True) -> Subscription:
        with self._lock:
            start = self._seq if from_latest else (self._ring[0].seq - 1 if self._ring else 0)
        return Subscription(self, start)

    def add_listener(self, listener: Callable[[Published], None]) -> None:
        """Call ``listener`` on the device thread for every frame; it must be quick and must
        not block (hand the frame to your own queue)."""
        with self._lock:
            self._listeners.append(listener)

    def remove_listener(self, listener: Callable[[Published], None]) -> None:
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    @property
    def subscribers(self) -> int:
        with self._lock:
            return len(self._waiters)

    def _after(self, seq: int) -> list[Published]:
        with self._lock:
            if not self._ring or self._ring[-1].seq <= seq:
                return []
            # newest first from the right end: a subscriber that keeps up takes one or two
            n = min(self._ring[-1].seq - seq, len(self._ring))
            return [self._ring[i] for i in range(-n, 0)]

    def _add_waiter(self, w: _Waiter) -> None:
        with self._lock:
            self._waiters.add(w)

    def _remove_waiter(self, w: _Waiter) -> None:
        with self._lock:
            self._waiters.discard(w)
