"""The device loops' timing record (late chunks with their time, a lateness histogram) and
the real-time priority of the threads that share the loops' interpreter lock."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import pytest

from server.devices.sim import SimDevice
from server.sessions import priority as P
from server.sessions.runtime import LATE_EVENTS, LATE_S, LATENESS_EDGES_MS, LiveSession, Timing


class NullRecorder:
    def append(self, rows: np.ndarray) -> None:
        pass

    def event(self, kind: str, t: float, data: dict[str, Any],
              user_id: int | None = None) -> None:
        pass

    def close(self) -> bool:
        return True


class Stalling(SimDevice):
    """A simulated device whose read stalls once, for ``stall_s``, when asked to."""

    def __init__(self) -> None:
        super().__init__(realtime_calibration=False)
        self.stall_s = 0.0

    def read(self, n: int) -> np.ndarray:
        if self.stall_s:
            stall, self.stall_s = self.stall_s, 0.0
            time.sleep(stall)
        return super().read(n)


def test_timing_keeps_the_recent_late_chunks_and_a_histogram() -> None:
    t = Timing()
    t.record(1.0, 0.0004)
    t.record(2.0, LATE_S + 0.001)
    t.record(3.0, 0.5)
    assert t.chunks == 3 and t.max_late_ms == pytest.approx(500.0)
    assert list(t.recent_late) == [(2.0, pytest.approx(6.0)), (3.0, pytest.approx(500.0))]
    assert sum(t.histogram) == 3
    assert t.histogram[0] == 1 and t.histogram[-1] == 1  # <= 1 ms, > 200 ms
    assert t.histogram[LATENESS_EDGES_MS.index(10.0)] == 1  # (5, 10] ms
    for i in range(2 * LATE_EVENTS):
        t.record(10.0 + i, 0.050)
    assert len(t.recent_late) == LATE_EVENTS  # bounded: the newest are kept
    assert t.recent_late[-1][0] == 10.0 + 2 * LATE_EVENTS - 1


def test_a_stalled_chunk_is_listed_with_its_monotonic_time() -> None:
    device = Stalling()
    live = LiveSession(1, device, recorder=NullRecorder())
    live.start()
    try:
        time.sleep(0.1)
        before = time.monotonic()
        device.stall_s = 0.030  # the next chunk starts ~30 ms late
        deadline = time.monotonic() + 5.0
        while not live.snapshot().timing["recent_late"] and time.monotonic() < deadline:
            time.sleep(0.01)
        timing = live.snapshot().timing
    finally:
        live.stop()
    assert timing["late"] >= 1
    (m, ms), *_ = timing["recent_late"]
    assert before < m < time.monotonic() and 20.0 < ms < 200.0
    assert timing["lateness_edges_ms"] == list(LATENESS_EDGES_MS)
    assert sum(timing["lateness_hist"]) == timing["chunks"]


def _permitted() -> bool:
    """SCHED_RR is allowed here (root or CAP_SYS_NICE)."""
    if not P.supported():
        return False
    ok: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(1))
        except PermissionError:
            ok.append(False)
        else:
            ok.append(True)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return ok[0]


needs_rr = pytest.mark.skipif(not _permitted(), reason="SCHED_RR is not permitted here")


class Idle(threading.Thread):
    """A Python thread that waits until told to end, reporting its native id."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.done = threading.Event()

    def run(self) -> None:
        self.done.wait(10.0)

    def end(self) -> None:
        self.done.set()
        self.join()


@needs_rr
def test_shared_threads_run_above_normal_only_while_held() -> None:
    keeper = P.SharedLockPriority(rescan_s=0.05)
    early, loop = Idle(), Idle()
    early.start()
    loop.start()
    keeper.exclude(loop)
    try:
        assert early.native_id is not None and loop.native_id is not None
        keeper.hold()
        assert P.policy_of(early.native_id) == (os.SCHED_RR, P.SHARED_PRIORITY)
        assert P.policy_of(threading.get_native_id()) == (os.SCHED_RR, P.SHARED_PRIORITY)
        assert P.policy_of(loop.native_id)[0] == os.SCHED_OTHER  # a loop sets its own
        # A child process starts at normal priority: an experiment never inherits it.
        child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler"
                                "(0) & ~os.SCHED_RESET_ON_FORK)"], capture_output=True,
                               text=True, check=True, timeout=60)
        assert int(child.stdout) == os.SCHED_OTHER
        late = Idle()  # starts at normal priority; the keeper raises it
        late.start()
        assert late.native_id is not None
        deadline = time.monotonic() + 5.0
        while P.policy_of(late.native_id)[0] != os.SCHED_RR and time.monotonic() < deadline:
            time.sleep(0.01)
        assert P.policy_of(late.native_id) == (os.SCHED_RR, P.SHARED_PRIORITY)
        keeper.hold()  # a second session
        keeper.release()
        assert P.policy_of(early.native_id)[0] == os.SCHED_RR  # one session still runs
        keeper.release()
        for tid in (early.native_id, late.native_id, threading.get_native_id()):
            assert P.policy_of(tid) == (os.SCHED_OTHER, 0)
        assert keeper.raised == frozenset()
        late.end()
    finally:
        keeper.release()
        early.end()
        loop.end()
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def test_without_a_priority_nothing_changes() -> None:
    keeper = P.SharedLockPriority(0)
    keeper.hold()
    try:
        assert P.policy_of(threading.get_native_id())[0] == os.SCHED_OTHER
        assert keeper.raised == frozenset()
    finally:
        keeper.release()


def _tasks(pid: int) -> list[int]:
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def _policies(pid: int) -> dict[int, tuple[int, int]]:
    out = {}
    for tid in _tasks(pid):
        try:
            out[tid] = P.policy_of(tid)
        except OSError:
            continue  # ended meanwhile
    return out


@needs_rr
def test_a_live_session_runs_its_loop_at_real_time_priority_on_the_device_host(
        client, world, app) -> None:
    """The loop runs in the device host's process under SCHED_RR at the session priority;
    the host's other Python threads (they share its interpreter lock) run just above normal
    while sessions run; the web server's own threads keep normal priority throughout."""
    from srvkit import API

    mgr = app.state.session_manager
    r = client.post(f"{API}/sessions", headers=world.clin_a.headers, json={
        "patient_id": world.patient_a, "tuner": False, "device": {
            "kind": "sim", "task": "vertical", "scenario": "normal",
            "virtual_patient_seed": 1}})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    live = mgr.get(sid)
    assert live is not None
    host = live.host
    assert not host.in_process and host.pid != os.getpid()
    deadline = time.monotonic() + 5.0
    while not live.snapshot().timing["realtime"] and time.monotonic() < deadline:
        time.sleep(0.01)
    loop_tid = live.loop_tid
    assert loop_tid in _tasks(host.pid)  # the loop is a thread of the host process
    assert P.policy_of(loop_tid) == (os.SCHED_RR, mgr.rt_priority)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        shared = [t for t, pol in _policies(host.pid).items()
                  if pol == (os.SCHED_RR, P.SHARED_PRIORITY)]
        if shared:
            break
        time.sleep(0.02)
    assert shared, _policies(host.pid)  # the host's request and sender threads
    assert all(pol[0] == os.SCHED_OTHER for pol in _policies(os.getpid()).values())
    r = client.post(f"{API}/sessions/{sid}/stop", headers=world.clin_a.headers)
    assert r.status_code == 200, r.text
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(
            pol[0] != os.SCHED_OTHER for pol in _policies(host.pid).values()):
        time.sleep(0.02)
    assert all(pol[0] == os.SCHED_OTHER for pol in _policies(host.pid).values())
