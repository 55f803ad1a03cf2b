"""The device host: the loops in a process of their own, and what happens when it or the
server goes away."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from srvkit import API, TestClient, World, running

S = f"{API}/sessions"


def wait_for(predicate: Any, timeout: float, what: str, step: float = 0.01) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = predicate()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(step)


def start(client: TestClient, w: World, seed: int = 1, tuner: bool = True) -> int:
    r = client.post(S, headers=w.clin_a.headers, json={
        "patient_id": w.patient_a, "tuner": tuner, "device": {
            "kind": "sim", "task": "vertical", "scenario": "normal",
            "virtual_patient_seed": seed}})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def state(client: TestClient, w: World, sid: int) -> dict[str, Any]:
    r = client.get(f"{S}/{sid}", headers=w.clin_a.headers)
    assert r.status_code == 200, r.text
    return r.json()


def test_the_loops_run_in_a_process_of_their_own(client, world, app) -> None:
    sid = start(client, world, tuner=False)  # the gains stay as set
    live = app.state.session_manager.get(sid)
    host = live.host
    assert not host.in_process and host.pid != os.getpid() and running(host.pid)
    wait_for(lambda: live.loop_tid, 5.0, "the loop reported")
    assert str(live.loop_tid) in os.listdir(f"/proc/{host.pid}/task")
    t0 = state(client, world, sid)["live"]["t"]
    with client.websocket_connect(f"{S}/{sid}/telemetry?token={world.clin_a.token}") as ws:
        frames = [json.loads(ws.receive_text()) for _ in range(20)]
    assert all(f["session_id"] == sid for f in frames)
    assert frames[-1]["t"] > frames[0]["t"] >= t0
    # a command crosses to the loop and its result comes back
    r = client.patch(f"{S}/{sid}/settings", headers=world.clin_a.headers,
                     json={"gain_bicep": 7.5, "reason": "host test"})
    assert r.status_code == 200, r.text
    assert state(client, world, sid)["live"]["gain_bicep"] == 7.5
    r = client.post(f"{S}/{sid}/resume", headers=world.clin_a.headers)
    assert r.status_code == 409 and "not in standby" in r.text
    time.sleep(1.2)
    assert client.post(f"{S}/{sid}/stop", headers=world.clin_a.headers).status_code == 200
    r = client.get(f"{S}/{sid}/recording.csv", headers=world.clin_a.headers)
    assert r.status_code == 200
    rows = [ln for ln in r.text.splitlines() if ln and ln[0].isdigit()]
    assert len(rows) >= 1000  # at least the first whole second crossed to the writer


def test_a_second_app_in_this_process_shares_the_host(client, world, app, make_app) -> None:
    sid = start(client, world)
    other = make_app()
    host = app.state.session_manager.get(sid).host
    assert other.state.session_manager.host() is host


def test_a_killed_host_fails_its_sessions_and_the_server_goes_on(client, world, app) -> None:
    sids = [start(client, world, seed) for seed in (1, 2)]
    mgr = app.state.session_manager
    host = mgr.get(sids[0]).host
    assert mgr.get(sids[1]).host is host
    # rows cross in pieces of a few chunks: some of both sessions' have
    wait_for(lambda: all(mgr.get(s).recorder.stats.samples_appended >= 100 for s in sids),
             5.0, "both sessions' rows crossed to the writer")
    os.kill(host.pid, signal.SIGKILL)
    def ended(sid: int) -> dict[str, Any] | None:
        st = state(client, world, sid)
        if st["status"] == "failed":  # at once, and while its row is being written, says why
            assert "device host process ended unexpectedly" in st["end_reason"], st
        return st if st["live"] is None else None  # the row is final

    for sid in sids:
        got = wait_for(lambda s=sid: ended(s), 10.0, f"session {sid} ended", step=0.001)
        assert got["status"] == "failed", got
        assert got["live"] is None
        r = client.post(f"{S}/{sid}/estop", headers=world.clin_a.headers)
        assert r.status_code == 409, r.text
        # what crossed before the kill is recorded and reads back
        assert client.get(f"{S}/{sid}/recording.csv",
                          headers=world.clin_a.headers).status_code == 200
    assert client.get("/healthz").status_code == 200
    # the next session starts a new host and runs
    sid = start(client, world, 3)
    new = mgr.get(sid).host
    assert new is not host and new.pid != host.pid
    wait_for(lambda: state(client, world, sid)["live"]["t"] > 0.1, 10.0, "the new one ran")


PARENT = """
import time
from server.sessions.host import DeviceHost
from server.sessions.schemas import SimDeviceIn
from server.sessions.worker import HostConfig, RunConfig
from sim_device.settings import TuningProfile

class Recorder:
    closed, stats, rows = False, None, 0
    def append(self, rows): self.rows += len(rows)
    def event(self, *a, **k): pass
    def close(self): self.closed = True; return True

host = DeviceHost(HostConfig())
opened = host.open(SimDeviceIn(kind="sim", task="vertical", scenario="normal",
                               virtual_patient_seed=1), TuningProfile())
rec = Recorder()
host.run(opened.token, 1, RunConfig(True, 0.1, (20.0, 20.0), (10.0, 10.0)), rec,
         lambda kind, data: None)
while rec.rows < 200:
    time.sleep(0.01)
print(host.pid, flush=True)
time.sleep(60)
"""


def test_a_host_whose_server_is_killed_ends_its_sessions_and_exits() -> None:
    """The server process is killed with SIGKILL while its host runs a session: the host
    sees the pipe close and exits by itself (its devices put in standby first)."""
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE,
                              text=True, cwd=Path(__file__).resolve().parents[2])
    try:
        assert parent.stdout is not None
        line = parent.stdout.readline()
        assert line.strip().isdigit(), line
        host_pid = int(line)
        assert running(host_pid)
        parent.kill()
        parent.wait(10)
        wait_for(lambda: not running(host_pid), 10.0, "the orphaned host exited")
    finally:
        if parent.poll() is None:
            parent.kill()


class ListRecorder:
    """A recorder that keeps what reaches it (a RecordingWriter's calls, no database)."""

    def __init__(self) -> None:
        self.rows = 0
        self.events: list[str] = []
        self.closed = False
        self.stats = None

    def append(self, rows: Any) -> None:
        self.rows += len(rows)

    def event(self, kind: str, t: float, data: Any, user_id: int | None = None) -> None:
        self.events.append(kind)

    def close(self) -> bool:
        self.closed = True
        return True


def test_a_host_on_a_thread_ends_its_sessions_when_closed() -> None:
    """A device factory of this process only gets a host on a thread, driven the same way;
    closing it ends its sessions (the recording closed, the end reported) promptly."""
    from server.devices.factory import default_device_factory
    from server.sessions.host import DeviceHost
    from server.sessions.schemas import SimDeviceIn
    from server.sessions.worker import HostConfig, RunConfig
    from sim_device.settings import TuningProfile

    ended: list[dict[str, Any]] = []
    host = DeviceHost(HostConfig(), default_device_factory)
    assert host.in_process and host.pid == os.getpid()
    opened = host.open(SimDeviceIn(kind="sim", task="vertical", scenario="normal",
                                   virtual_patient_seed=2), TuningProfile())
    rec = ListRecorder()
    remote = host.run(opened.token, 1, RunConfig(False, 0.1, (20.0, 20.0), (10.0, 10.0)),
                      rec, lambda kind, data: ended.append(data) if kind == "ended" else None)  # type: ignore[arg-type]
    wait_for(lambda: rec.rows >= 100, 5.0, "rows crossed")
    assert remote.marker("m1", "", None) > 0
    t0 = time.monotonic()
    host.close()
    assert time.monotonic() - t0 < 3.0
    assert not remote.alive and remote.wait_stopped(1.0) and rec.closed
    assert rec.events[-1] == "stop" and "marker" in rec.events
    assert ended and ended[0]["status"] == "stopped"


def test_a_device_that_does_not_open_is_a_clear_error(client, world) -> None:
    r = client.post(S, headers=world.clin_a.headers, json={
        "patient_id": world.patient_a, "tuner": False,
        "device": {"kind": "lsl", "serial": "NO-SUCH-DEVICE-HERE"}})
    assert r.status_code == 422, r.text
    assert "NO-SUCH-DEVICE-HERE" in r.text


def test_a_channel_held_at_its_declared_full_scale_puts_the_session_in_standby() -> None:
    """The simulated device declares its DAQ's range for the pads; a pad pinned at the top
    of it for the watchdog's 500 ms is a fault: the session goes to standby and says so."""
    from server.devices.sim import SimDevice
    from server.sessions.host import DeviceHost
    from server.sessions.schemas import SimDeviceIn
    from server.sessions.worker import HostConfig, RunConfig
    from sim_device.settings import TuningProfile

    class Pinned(SimDevice):
        pinned = False

        def read(self, n: int) -> Any:
            rows = super().read(n)
            if self.pinned:
                rows[:, self.channels.index("pressure_b_v")] = \
                    self.sensor_ranges["pressure_b_v"][1]
            return rows

    made: list[Pinned] = []

    def factory(spec: Any, profile: Any) -> Pinned:
        made.append(Pinned(realtime_calibration=False))
        return made[-1]

    changes: list[tuple[str, dict[str, Any]]] = []
    host = DeviceHost(HostConfig(), factory)
    try:
        opened = host.open(SimDeviceIn(kind="sim", task="vertical", scenario="normal",
                                       virtual_patient_seed=1), TuningProfile())
        remote = host.run(opened.token, 1, RunConfig(False, 0.1, (20.0, 20.0), (10.0, 10.0)),
                          ListRecorder(), lambda kind, data: changes.append((kind, data)))  # type: ignore[arg-type]
        wait_for(lambda: remote.snapshot().t > 0.2, 5.0, "the session ran")
        assert remote.snapshot().status == "running"
        t0 = time.monotonic()
        made[0].pinned = True
        wait_for(lambda: remote.snapshot().status == "standby", 3.0, "standby")
        took = time.monotonic() - t0
        snap = remote.snapshot()
        assert snap.faults == ["saturated:pressure_b_v"] and snap.standby_reason == "fault"
        assert 0.45 <= took < 1.5, took
        faults = [d for k, d in changes if k == "fault"]
        assert faults and faults[0]["faults"] == ["saturated:pressure_b_v"]
    finally:
        host.close()


def test_one_sessions_unrecordable_rows_do_not_end_the_others() -> None:
    """A device whose rows the recorder refuses (a non-finite device time) is that session's
    recording error; the host's other sessions go on being recorded."""
    from server.devices.sim import SimDevice
    from server.sessions.host import DeviceHost
    from server.sessions.schemas import SimDeviceIn
    from server.sessions.worker import HostConfig, RunConfig
    from sim_device.settings import TuningProfile

    class Strict(ListRecorder):
        def append(self, rows: Any) -> None:
            if not np.isfinite(rows[:, 0]).all():
                raise ValueError("row 0 has a non-finite t")
            super().append(rows)

    class BadTime(SimDevice):
        broken = False

        def read(self, n: int) -> Any:
            rows = super().read(n)
            if self.broken:
                rows[:, 0] = np.nan
            return rows

    made: list[BadTime] = []

    def factory(spec: Any, profile: Any) -> BadTime:
        made.append(BadTime(realtime_calibration=False))
        return made[-1]

    host = DeviceHost(HostConfig(), factory)
    try:
        spec = SimDeviceIn(kind="sim", task="vertical", scenario="normal",
                           virtual_patient_seed=1)
        recs = [Strict(), Strict()]
        remotes = []
        for i, rec in enumerate(recs):
            opened = host.open(spec, TuningProfile())
            remotes.append(host.run(opened.token, i + 1, RunConfig(False, 0.1, (20.0, 20.0),
                                                                  (10.0, 10.0)),
                                    rec, lambda kind, data: None))  # type: ignore[arg-type]
        wait_for(lambda: all(r.rows >= 100 for r in recs), 5.0, "both recorded")
        made[0].broken = True
        wait_for(lambda: remotes[0].recording_error, 3.0, "the refused rows reported")
        assert "non-finite t" in remotes[0].recording_error
        n = recs[1].rows
        wait_for(lambda: recs[1].rows >= n + 200, 3.0, "the other session still recorded")
        assert host.alive and remotes[1].alive
    finally:
        host.close()


def test_a_row_read_before_its_end_was_written_reads_ended(client, world, app) -> None:
    """A reader that gets a session's row from just before its end was written (or while
    that write waits for the database) is told how it ended, not that it runs."""
    from sqlalchemy import update

    from server.sessions.models import DeviceSession

    sid = start(client, world)
    assert client.post(f"{S}/{sid}/stop", headers=world.clin_a.headers).status_code == 200
    with app.state.sessions() as db:  # the row as it was a moment before
        db.execute(update(DeviceSession).where(DeviceSession.id == sid)
                   .values(status="running", end_reason="", ended_at=None))
        db.commit()
    got = state(client, world, sid)
    assert got["status"] == "stopped" and got["live"] is None, got
    assert got["end_reason"].startswith("stopped by") and got["ended_at"] is not None
