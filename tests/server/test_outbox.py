"""The device host's outbox: what the loops produce crosses in batches, rows in pieces of a
few chunks, and never after something of the session that must follow them (an event, the
end of the recording, a reply)."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from server.sessions import worker
from server.sessions.worker import _Outbox


class Pipe:
    """The connection to the server: records every batch sent."""

    def __init__(self) -> None:
        self.batches: list[list[tuple[Any, ...]]] = []
        self.lock = threading.Lock()

    def send(self, batch: list[tuple[Any, ...]]) -> None:
        with self.lock:
            self.batches.append(batch)

    def items(self) -> list[tuple[Any, ...]]:
        with self.lock:
            return [it for b in self.batches for it in b]


class Live:
    def __init__(self) -> None:
        self.n = 0

    def snapshot(self) -> int:
        self.n += 1
        return self.n


def chunk(i: int) -> np.ndarray:
    return np.full((10, 3), float(i))


def rows_of(items: list[tuple[Any, ...]], sid: int) -> np.ndarray:
    got = [it[2] for it in items if it[0] == "rows" and it[1] == sid]
    return np.concatenate(got) if got else np.empty((0, 3))


def test_rows_cross_in_pieces_and_in_order_and_all_of_them_by_the_close() -> None:
    pipe = Pipe()
    out = _Outbox(pipe, {1: Live(), 2: Live()})  # type: ignore[arg-type]
    for i in range(23):
        out.put(("rows", 1, chunk(i)))
        out.put(("frame", 1, {"i": i}))
        out.put(("rows", 2, chunk(100 + i)))
        time.sleep(0.002)
    time.sleep(0.05)
    items = pipe.items()
    pieces = [it[2].shape[0] for it in items if it[0] == "rows" and it[1] == 1]
    assert pieces and all(n == 10 * worker.ROWS_EVERY_CHUNKS for n in pieces)
    assert len(pieces) == 23 // worker.ROWS_EVERY_CHUNKS
    assert [it[2]["i"] for it in items if it[0] == "frame"] == list(range(23))  # every frame
    out.put(("close", 1))
    out.close()
    items = pipe.items()
    got = rows_of(items, 1)
    assert np.array_equal(got[:, 0], np.repeat(np.arange(23.0), 10))  # all, in order
    last_rows = max(k for k, it in enumerate(items) if it[0] == "rows" and it[1] == 1)
    assert last_rows < items.index(("close", 1))
    # the other session's rest is sent when the outbox closes (the host ends)
    assert np.array_equal(rows_of(items, 2)[:, 0], np.repeat(100 + np.arange(23.0), 10))


def test_an_event_or_a_reply_comes_after_every_row_queued_before_it() -> None:
    pipe = Pipe()
    out = _Outbox(pipe, {1: Live()})  # type: ignore[arg-type]
    out.put(("rows", 1, chunk(0)))
    out.put(("event", 1, "marker", 0.01, {"label": "x"}, None))
    out.put(("rows", 1, chunk(1)))
    out.put(("reply", 7, True, None, None, None))
    time.sleep(0.05)
    items = pipe.items()
    kinds = [(it[0], it[2][0, 0] if it[0] == "rows" else None) for it in items
             if it[0] in ("rows", "event", "reply")]
    assert kinds == [("rows", 0.0), ("event", None), ("rows", 1.0), ("reply", None)]
    out.close()


def test_a_sessions_snapshot_crosses_with_its_changes_and_at_least_every_interval() -> None:
    pipe = Pipe()
    live = Live()
    out = _Outbox(pipe, {1: live})  # type: ignore[arg-type]
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < 0.3:  # a frame every 10 ms chunk
        out.put(("rows", 1, chunk(i)))
        out.put(("frame", 1, {"i": i}))
        i += 1
        time.sleep(0.01)
    time.sleep(0.02)
    snaps = [it for it in pipe.items() if it[0] == "snap"]
    # far fewer than one per frame, yet more than one while frames flow (one per interval
    # at most: a busy machine may delay the sender)
    assert 2 <= len(snaps) <= 0.3 / worker.SNAPSHOT_INTERVAL_S + 2 < i
    out.put(("change", 1, "fault", {"faults": ["nan"]}))
    time.sleep(0.05)
    last = pipe.batches[-1]
    assert ("change", 1, "fault", {"faults": ["nan"]}) in last
    assert last[-1][0] == "snap" and last[-1][2] == live.n  # the state the change made
    out.close()
