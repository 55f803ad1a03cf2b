"""Sensor and device faults against a running server with several sessions: dropout, NaN,
saturation, a flat channel, a simulated device that is lost, an LSL publisher killed."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import httpx
import numpy as np
import pytest
import relkit
import srvkit
from relkit import S, bearer, wait_until
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from server.app import create_app
from server.devices.base import Device, DeviceLost
from server.devices.sim import SimDevice
from server.recordings.models import SessionEvent
from server.sessions.manager import default_device_factory
from server.sessions.schemas import SimDeviceIn
from sim_device import model as M

BACKGROUND = 3  # sessions that run through every test beside the one that breaks
#: Share of its 10 ms chunks a loop that keeps running must complete in a window (a busy
#: 2-core VM loses some to stalls; a stalled or dead loop completes none).
RUNNING_SHARE = 0.8
EMG_B = M.CHANNELS.index("emg_raw_b")


class FaultyDevice(Device):
    """The simulated device, whose sensors or link a test breaks on demand (``fault``)."""

    kind = "sim"
    channels = M.CHANNELS
    rate_hz = 1000.0
    #: A full scale for the bicep sEMG, so the watchdog can see it pinned to a rail (the
    #: simulator declares none: its signals never clip).
    sensor_ranges: ClassVar[dict[str, tuple[float, float]]] = {"emg_raw_b": (-4.0, 4.0)}

    def __init__(self, inner: SimDevice) -> None:
        self.inner = inner
        self.fault: str | None = None
        self.fault_t: float | None = None  # device time of the first broken row
        self.last_t: float | None = None  # device time of the last row handed out

    def read(self, n: int) -> np.ndarray:
        if self.fault == "lost":
            raise DeviceLost("the device's link went away")
        if self.fault == "dropout":
            return np.empty((0, len(self.channels)))
        rows = self.inner.read(n)
        if self.fault is not None and self.fault_t is None:
            self.fault_t = float(rows[0, 0])
        if self.fault == "nan":
            rows[n // 2:, EMG_B] = math.nan
        elif self.fault == "flat":
            rows[:, EMG_B] = 0.25
        elif self.fault == "saturated":
            rows[:, EMG_B] = 4.0
        self.last_t = float(rows[-1, 0])
        return rows

    def set_gains(self, b: float, t: float) -> None:
        self.inner.set_gains(b, t)

    def set_mode(self, mode: str) -> None:
        self.inner.set_mode(mode)

    def set_thresholds(self, b: float, t: float) -> None:
        self.inner.set_thresholds(b, t)

    def set_movement_type(self, m: str) -> None:
        self.inner.set_movement_type(m)

    @property
    def mode(self) -> str:
        return self.inner.mode

    @property
    def movement_type(self) -> str:
        return self.inner.movement_type

    @property
    def latched(self) -> str | None:
        return self.inner.latched

    def calibrate(self, progress: Any = None) -> Any:
        return self.inner.calibrate(progress)


@dataclass
class Rig:
    """One server (in this process, on loopback) with BACKGROUND sessions running."""

    app: Any
    server: relkit.InProcessServer
    http: httpx.Client
    world: srvkit.World
    made: list[FaultyDevice] = field(default_factory=list)
    devices: dict[int, FaultyDevice] = field(default_factory=dict)
    background: list[int] = field(default_factory=list)

    @property
    def token(self) -> str:
        return self.world.clin_a.token

    @property
    def engine(self) -> Any:
        return self.app.state.engine

    def start(self, device: dict[str, Any]) -> int:
        n = len(self.made)
        sid = relkit.start_session(self.http, self.token, self.world.patient_a, device)
        if len(self.made) > n:
            self.devices[sid] = self.made[-1]
        return sid

    def state(self, sid: int) -> dict[str, Any]:
        return relkit.session_state(self.http, self.token, sid)

    def others(self) -> dict[int, tuple[int, int, float]]:
        """(chunks the loop ran, chunks stored, when) of each background session."""
        out = {}
        for sid in self.background:
            chunks = self.state(sid)["live"]["timing"]["chunks"]
            out[sid] = (chunks, relkit.chunk_count(self.engine, sid), time.monotonic())
        return out

    def check_others(self, before: dict[int, tuple[int, int, float]]) -> float:
        """The background sessions ran on since ``before``: loops running, no fault,
        recordings growing; the REST API answers. The lowest share of chunks a loop ran."""
        wait_until(lambda: all(relkit.chunk_count(self.engine, s) > before[s][1]
                               for s in self.background), 3.0,
                   "every other session stored a new second")
        shares = []
        for sid, (chunks, _stored, t0) in before.items():
            state = self.state(sid)
            assert state["status"] == "running" and state["live"]["faults"] == [], state
            ran = state["live"]["timing"]["chunks"] - chunks
            shares.append(ran / ((time.monotonic() - t0) / 0.010))
        assert min(shares) >= RUNNING_SHARE, shares
        h = bearer(self.token)
        assert self.http.get(f"{relkit.API}/patients", headers=h).status_code == 200
        assert self.http.get("/healthz").status_code == 200
        return min(shares)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    url = f"sqlite:///{tmp_path_factory.mktemp('faults') / 'faults.db'}"
    app = create_app(srvkit.make_settings(url), migrate=True)
    world = srvkit.seed(app.state.sessions, app.state.settings)
    made: list[FaultyDevice] = []

    def factory(spec: Any, profile: Any) -> Device:
        if not isinstance(spec, SimDeviceIn):
            return default_device_factory(spec, profile)
        d = FaultyDevice(SimDevice(spec.task, spec.scenario, spec.virtual_patient_seed,
                                   profile.device, noise_seed=spec.virtual_patient_seed or 0,
                                   realtime_calibration=False))
        made.append(d)
        return d

    app.state.session_manager.device_factory = factory
    server = relkit.InProcessServer(app)
    server.start()
    http = httpx.Client(base_url=server.base, timeout=15)
    r = Rig(app, server, http, world, made)
    try:
        for i in range(BACKGROUND):
            r.background.append(r.start(relkit.sim_device(i + 1, ("vertical", "horizontal",
                                                                   "push")[i % 3])))
        yield r
    finally:
        http.close()
        server.stop()
        app.state.engine.dispose()


def fault_events(engine: Any, sid: int) -> list[tuple[float, str]]:
    with Session(engine) as db:
        return list(db.execute(select(SessionEvent.t, SessionEvent.data).where(
            SessionEvent.session_id == sid, SessionEvent.kind == "fault")).all())


def fault_audit(engine: Any, sid: int) -> list[Any]:
    with engine.connect() as conn:
        return conn.execute(text("SELECT new FROM audit_log WHERE action = 'session.fault' "
                                 "AND target = :t"), {"t": f"session:{sid}"}).all()


# (fault, the watchdog's name for it, device time from the first broken row to the fault)
FAULTS = [("dropout", "dropout", None), ("nan", "non_finite:emg_raw_b", 0.0),
          ("saturated", "saturated:emg_raw_b", 0.5), ("flat", "flat:emg_raw_b", 0.5),
          ("lost", "device_lost", None)]


@pytest.mark.parametrize(("fault", "name", "within"), FAULTS, ids=[f[0] for f in FAULTS])
def test_a_broken_sensor_or_lost_device_is_a_standby_the_server_rides_out(
        rig: Rig, fault: str, name: str, within: float | None, record_property: Any) -> None:
    """One session's sensor or device breaks while three others run: it goes to standby with
    the fault logged and what it recorded intact, and the others, their recordings and the
    REST API carry on."""
    sid = rig.start(relkit.sim_device(20 + len(rig.made), "push"))
    dev = rig.devices[sid]
    wait_until(lambda: relkit.chunk_count(rig.engine, sid) >= 1, 5.0, "a first second stored")
    stored = relkit.check_chunks(rig.engine, sid, len(M.CHANNELS))
    before = rig.others()
    t0 = time.monotonic()
    dev.fault = fault
    wait_until(lambda: dev.mode == "standby", 3.0, f"the device in standby after {fault}",
               step=0.002)
    took = time.monotonic() - t0
    # the API reads the state the loop is in, once the chunk's batch has crossed from the
    # device host (a chunk or so after the device itself)
    state = wait_until(lambda: (st := rig.state(sid))["live"]["frame"]["mode"] == "standby"
                       and st, 1.0, "the API shows the standby", step=0.002)
    live = state["live"]
    assert state["status"] == "standby" and live["standby_reason"] == "fault", state
    assert name in live["faults"] and live["mode"] == "standby", live
    assert live["frame"]["status"] == "fault" and live["frame"]["mode"] == "standby"
    # logged: the session's event (device time) and the audit log
    # (a channel pinned to its rail is flat too: that may come as a second event)
    ev_t, _ = wait_until(lambda: next((e for e in fault_events(rig.engine, sid)
                                       if name in e[1]), None), 3.0, "the fault event stored")
    wait_until(lambda: any(name in e.new for e in fault_audit(rig.engine, sid)), 3.0,
               "the fault audited")
    if within is not None:  # timed in device time: exact whatever the load
        assert dev.fault_t is not None
        assert within - 0.002 <= ev_t - dev.fault_t <= within + 0.011, ev_t - dev.fault_t
    else:  # dropout trips after 0.1 s of wall time without data, a lost device at once
        assert took <= (0.1 if fault == "dropout" else 0.0) + 0.5, took
    share = rig.check_others(before)
    # the session still leaves standby only by an explicit resume
    r = rig.http.patch(f"{S}/{sid}/settings", headers=bearer(rig.token), json={"mode": "dual"})
    assert r.status_code == 409, r.text
    r = rig.http.post(f"{S}/{sid}/stop", headers=bearer(rig.token))
    assert r.status_code == 200 and r.json()["status"] == "stopped", r.text
    # nothing already written is lost, and every row the device gave is recorded
    after = relkit.check_chunks(rig.engine, sid, len(M.CHANNELS))
    assert after.contiguous and all(n == 1000 for n in after.samples[:-1]), after.seqs
    n = sum(stored.samples)
    assert np.array_equal(after.data[:n], stored.data)
    assert dev.last_t is not None and math.isclose(float(after.data[-1, 0]), dev.last_t,
                                                   abs_tol=1e-3)
    record_property("held", f"standby {took * 1e3:.0f} ms after the fault, "
                            f"{after.data.shape[0]} rows recorded, other loops ran "
                            f">= {share:.0%} of their chunks")


def test_an_lsl_device_whose_publisher_is_killed_goes_to_standby(rig: Rig,
                                                                 record_property: Any) -> None:
    """The process publishing an LSL device is killed with SIGKILL mid-session: the session
    goes to standby with the device's loss logged and its recording intact, while the other
    sessions and the REST API carry on."""
    serial = f"rel-{os.getpid()}"
    pub = relkit.Child(["-m", "server.cli", "device", "sim", "--lsl", "--serial", serial,
                        "--task", "vertical", "--seed", "7"])
    try:
        pub.wait_for("publishing")
        sid = rig.start({"kind": "lsl", "serial": serial})
        wait_until(lambda: relkit.chunk_count(rig.engine, sid) >= 1, 8.0,
                   "a first second of the LSL device stored")
        stored = relkit.check_chunks(rig.engine, sid)
        before = rig.others()
        t0 = time.monotonic()
        pub.kill9()
        state = wait_until(lambda: (s := rig.state(sid))["status"] == "standby" and s, 5.0,
                           "the LSL session in standby")
        took = time.monotonic() - t0
    finally:
        pub.kill9()
    faults = set(state["live"]["faults"])
    assert faults & {"device_lost", "dropout"}, faults
    assert state["live"]["standby_reason"] == "fault"
    wait_until(lambda: fault_events(rig.engine, sid), 3.0, "the fault event stored")
    wait_until(lambda: fault_audit(rig.engine, sid), 3.0, "the fault audited")
    share = rig.check_others(before)
    r = rig.http.post(f"{S}/{sid}/stop", headers=bearer(rig.token))
    assert r.status_code == 200, r.text
    after = relkit.check_chunks(rig.engine, sid)
    assert after.contiguous and all(n == 1000 for n in after.samples[:-1]), after.seqs
    assert np.array_equal(after.data[:sum(stored.samples)], stored.data)
    record_property("held", f"standby {took * 1e3:.0f} ms after the kill "
                            f"({', '.join(sorted(faults))}), {after.data.shape[0]} rows "
                            f"recorded, other loops ran >= {share:.0%} of their chunks")
