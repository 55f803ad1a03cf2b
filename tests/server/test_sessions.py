"""Device sessions over HTTP and WebSocket: a simulated session end to end, settings, e-stop,
resume, markers, calibration, the sensor watchdog, failure isolation and restart recovery."""

from __future__ import annotations

import itertools
import json
import math
import time
from typing import Any, ClassVar

import numpy as np
import pytest
from sqlalchemy import select, text
from srvkit import API, TestClient, World, names_field
from starlette.websockets import WebSocketDisconnect

from server.devices.base import Device, DeviceLost
from server.devices.sim import SimDevice
from server.recordings.models import RecordingChunk, SessionEvent
from server.sessions.models import DeviceSession
from server.sessions.schemas import SimDeviceIn
from sim_device import model as M

S = f"{API}/sessions"


def sim_request(w: World, **device: Any) -> dict[str, Any]:
    return {"patient_id": w.patient_a, "tuner": device.pop("tuner", True),
            "device": {"kind": "sim", "task": "vertical", "scenario": "normal",
                       "virtual_patient_seed": 3, **device}}


def wait_for(predicate: Any, timeout: float, step: float = 0.005) -> float:
    """Seconds until predicate() held; fails after ``timeout``."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"not within {timeout} s")
        time.sleep(step)
    return time.monotonic() - t0


class Faulty(Device):
    """A simulated device whose sensors can be broken on demand."""

    kind = "sim"
    channels = M.CHANNELS
    rate_hz = 1000.0
    sensor_ranges: ClassVar[dict[str, tuple[float, float]]] = {"emg_raw_b": (-4.0, 4.0)}

    def __init__(self, inner: SimDevice) -> None:
        self.inner = inner
        self.fault: str | None = None
        self.fault_t: float | None = None  # device time of the first broken row

    def read(self, n: int) -> np.ndarray:
        if self.fault == "lost":
            raise DeviceLost("the device's stream vanished")
        if self.fault == "error":
            raise RuntimeError("the driver crashed")
        if self.fault == "dropout":
            return np.empty((0, len(self.channels)))
        rows = self.inner.read(n)
        c = M.CHANNELS.index("emg_raw_b")
        if self.fault is not None and self.fault_t is None:
            self.fault_t = float(rows[0, 0])
        if self.fault == "nan":
            rows[n // 2:, c] = math.nan
        elif self.fault == "flat":
            rows[:, c] = 0.25
        elif self.fault == "saturated":
            rows[:, c] = 4.0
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


@pytest.fixture
def devices(app) -> list[Faulty]:
    """Sessions started in this test get Faulty devices (fast calibration) built here."""
    made: list[Faulty] = []

    def factory(spec: Any, profile: Any) -> Device:
        assert isinstance(spec, SimDeviceIn)
        d = Faulty(SimDevice(spec.task, spec.scenario, spec.virtual_patient_seed,
                             profile.device, realtime_calibration=False))
        made.append(d)
        return d

    mgr = app.state.session_manager
    saved = mgr.device_factory
    mgr.device_factory = factory
    yield made
    mgr.device_factory = saved


def start(client: TestClient, w: World, **device: Any) -> dict[str, Any]:
    r = client.post(S, headers=w.clin_a.headers, json=sim_request(w, **device))
    assert r.status_code == 201, r.text
    return r.json()


def frames(client: TestClient, sid: int, token: str, seconds: float,
           rate: float = 50) -> list[dict[str, Any]]:
    out = []
    with client.websocket_connect(f"{S}/{sid}/telemetry?rate={rate}&token={token}") as ws:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            out.append(json.loads(ws.receive_text()))
    return out


def test_a_simulated_session_end_to_end(client, world, engine) -> None:
    s = start(client, world)
    assert s["status"] == "running" and s["channels"] == list(M.CHANNELS)
    got = frames(client, s["id"], world.clin_a.token, 2.5)
    # 50 Hz by default (in device time: a loaded machine may deliver fewer), every DESIGN.md
    # field present
    assert 60 <= len(got) <= 135, len(got)
    spacing = np.median(np.diff([f["t"] for f in got]))
    assert 0.019 <= spacing <= 0.021, spacing
    for name in ("t", "mode", "movement_type", "status", "theta_deg", "theta_target_deg",
                 "omega_dps", "emg_raw_b", "emg_raw_t", "env_b", "env_t", "effort_b",
                 "effort_t", "delta_e", "dominant", "i_h", "gain_b", "gain_t", "threshold_b",
                 "threshold_t", "pressure_b_v", "pressure_t_v", "faults"):
        assert name in got[-1], name
    theta = [f["theta_deg"] for f in got]
    assert max(theta) - min(theta) > 10.0  # the elbow moves
    gains = {round(f["gain_b"], 6) for f in got}
    assert len(gains) > 5  # the tuner re-tunes
    assert all(0.2 <= f["gain_b"] <= 20 and 0.2 <= f["gain_t"] <= 20 for f in got)
    ts = [f["t"] for f in got]
    assert ts == sorted(ts) and ts[-1] - ts[0] > 2.0  # real time, in order
    r = client.post(f"{S}/{s['id']}/stop", headers=world.clin_a.headers)
    assert r.status_code == 200 and r.json()["status"] == "stopped"
    assert r.json()["ended_at"] is not None and r.json()["live"] is None
    # the recording holds every second, in order, with no gap
    with engine.connect() as conn:
        chunks = conn.execute(select(RecordingChunk.seq, RecordingChunk.samples,
                                     RecordingChunk.t0).where(
            RecordingChunk.session_id == s["id"]).order_by(RecordingChunk.seq)).all()
    assert [c.seq for c in chunks] == list(range(len(chunks))) and len(chunks) >= 3
    assert all(c.samples == 1000 for c in chunks[:-1])
    assert all(math.isclose(b.t0 - a.t0, 1.0, abs_tol=1e-9)
               for a, b in itertools.pairwise(chunks))
    # stopping again is a conflict, reading still works
    assert client.post(f"{S}/{s['id']}/stop", headers=world.clin_a.headers).status_code == 409
    assert client.get(f"{S}/{s['id']}", headers=world.view_a.headers).json()["status"] == \
        "stopped"


def test_estop_reaches_standby_within_one_chunk_and_needs_a_resume(client, world, devices,
                                                                   engine) -> None:
    s = start(client, world)
    sid = s["id"]
    time.sleep(0.3)
    t0 = time.monotonic()
    r = client.post(f"{S}/{sid}/estop", headers=world.view_a.headers)  # viewers may e-stop
    elapsed = time.monotonic() - t0
    assert r.status_code == 200, r.text
    assert devices[0].mode == "standby"  # the device itself, when the call answers
    assert r.json()["status"] == "standby" and r.json()["live"]["standby_reason"] == "estop"
    assert elapsed < 0.5
    # the tuner stops; setting a mode does not leave the e-stop
    r = client.patch(f"{S}/{sid}/settings", headers=world.clin_a.headers, json={"mode": "dual"})
    assert r.status_code == 409 and "resume" in r.json()["detail"]
    assert devices[0].mode == "standby"
    got = frames(client, sid, world.clin_a.token, 0.3)
    assert {f["mode"] for f in got} == {"standby"} and {f["status"] for f in got} == {
        "standby"}
    r = client.post(f"{S}/{sid}/resume", headers=world.view_a.headers)
    assert r.status_code == 403
    r = client.post(f"{S}/{sid}/resume", headers=world.clin_a.headers)
    assert r.status_code == 200 and r.json()["status"] == "running"
    assert devices[0].mode == "dual"
    assert client.post(f"{S}/{sid}/resume", headers=world.clin_a.headers).status_code == 409
    client.post(f"{S}/{sid}/stop", headers=world.clin_a.headers)
    with engine.connect() as conn:
        actions = conn.execute(text("SELECT action, actor_email FROM audit_log "
                                    "ORDER BY id")).all()
        kinds = conn.execute(select(SessionEvent.kind).where(
            SessionEvent.session_id == sid).order_by(SessionEvent.id)).scalars().all()
    assert [a.action for a in actions] == ["session.start", "session.estop", "session.resume",
                                           "session.stop"]
    assert actions[1].actor_email == world.view_a.email
    assert kinds == ["start", "estop", "resume", "stop"]


def test_settings_are_validated_applied_and_audited(client, world, devices, engine) -> None:
    s = start(client, world, tuner=False)
    sid = s["id"]
    url = f"{S}/{sid}/settings"
    h = world.clin_a.headers
    for body, field in (({"gain_bicep": 25.0}, "gain_bicep"), ({"gain_bicep": 0.1}, "gain_bicep"),
                        ({"gain_tricep": False}, "gain_tricep"), ({"mode": "turbo"}, "mode"),
                        ({"threshold_bicep": 0.5}, "threshold_bicep"),
                        ({"movement_type": "fast"}, "movement_type"),
                        ({"gain_bicep": "12"}, "gain_bicep"), ({"tuner": 1}, "tuner"),
                        ({"gain_bicep": 12.0, "volume": 3}, "volume")):
        r = client.patch(url, headers=h, json=body)
        assert r.status_code == 422 and names_field(r, "body", field), (body, r.text)
    r = client.patch(url, headers=h, json={})
    assert r.status_code == 422 and "at least one" in r.text
    assert devices[0].inner.gains == (10.0, 10.0)
    r = client.patch(url, headers=h, json={"gain_bicep": 12.5, "threshold_tricep": 30.0,
                                           "movement_type": "constant",
                                           "reason": "bicep felt sluggish"})
    assert r.status_code == 200, r.text
    live = r.json()["live"]
    assert (live["gain_bicep"], live["threshold_tricep"], live["movement_type"]) == (
        12.5, 30.0, "constant")
    assert devices[0].inner.gains == (12.5, 10.0)
    assert devices[0].movement_type == "constant"
    r = client.patch(url, headers=h, json={"mode": "standby"})
    assert r.json()["status"] == "standby" and r.json()["live"]["standby_reason"] == "settings"
    r = client.patch(url, headers=h, json={"mode": "bicep"})  # a chosen standby needs no resume
    assert r.json()["status"] == "running" and devices[0].mode == "bicep"
    r = client.patch(url, headers=h, json={"tuner": True})
    assert r.status_code == 200 and r.json()["live"]["tuner_enabled"] is True
    r = client.post(f"{S}/{sid}/markers", headers=h, json={"label": "cup lifted",
                                                            "note": "second try"})
    assert r.status_code == 201 and r.json()["label"] == "cup lifted"
    assert client.post(f"{S}/{sid}/markers", headers=h, json={"label": " x"}).status_code == 422
    client.post(f"{S}/{sid}/stop", headers=h)
    with engine.connect() as conn:
        entry = conn.execute(text("SELECT old, new, reason FROM audit_log WHERE action = "
                                  "'session.settings' ORDER BY id")).first()
        events = conn.execute(select(SessionEvent.kind, SessionEvent.data).where(
            SessionEvent.session_id == sid).order_by(SessionEvent.id)).all()
    assert entry.reason == "bicep felt sluggish"
    assert json.loads(entry.old) == {"gains": [10.0, 10.0], "thresholds": [20.0, 20.0],
                                     "movement_type": "proportional"}
    assert json.loads(entry.new) == {"gains": [12.5, 10.0], "thresholds": [20.0, 30.0],
                                     "movement_type": "constant"}
    assert [e.kind for e in events].count("settings") == 4
    marker = next(json.loads(e.data) for e in events if e.kind == "marker")
    assert marker == {"label": "cup lifted", "note": "second try"}


@pytest.mark.parametrize(("fault", "name", "within"), [
    ("nan", "non_finite:emg_raw_b", 0.0),
    ("flat", "flat:emg_raw_b", 0.5),
    ("saturated", "saturated:emg_raw_b", 0.5),
])
def test_the_watchdog_puts_a_broken_sensor_in_standby_in_time(client, world, devices, engine,
                                                              fault, name, within) -> None:
    s = start(client, world)
    sid = s["id"]
    time.sleep(0.2)
    devices[0].fault = fault
    wait_for(lambda: devices[0].mode == "standby", 3.0)
    # the API shows it once the chunk's batch has crossed from the device host
    got: list[Any] = []
    wait_for(lambda: got.append(client.get(f"{S}/{sid}", headers=world.clin_a.headers)
                                .json()) or got[-1]["live"]["frame"]["mode"] == "standby",
             1.0, step=0.002)
    r = got[-1]
    assert r["status"] == "standby" and r["live"]["standby_reason"] == "fault"
    assert name in r["live"]["faults"] and r["live"]["frame"]["status"] == "fault"
    wait_for(lambda: _events(engine, sid, "fault"), 2.0)
    ev_t, ev_data = _events(engine, sid, "fault")[0]
    # timed in device time: exact whatever the machine's load
    assert devices[0].fault_t is not None
    delay = ev_t - devices[0].fault_t
    assert within - 0.002 <= delay <= within + 0.011, delay
    assert json.loads(ev_data)["faults"] == [name]
    wait_for(lambda: _audit(engine, "session.fault"), 2.0)
    # leaving standby needs a resume; with the sensor still broken it trips again
    r = client.patch(f"{S}/{sid}/settings", headers=world.clin_a.headers, json={"mode": "dual"})
    assert r.status_code == 409
    devices[0].fault = None
    r = client.post(f"{S}/{sid}/resume", headers=world.clin_a.headers)
    assert r.status_code == 200 and r.json()["live"]["faults"] == []
    time.sleep(0.6)
    assert client.get(f"{S}/{sid}", headers=world.clin_a.headers).json()["status"] == "running"
    client.post(f"{S}/{sid}/stop", headers=world.clin_a.headers)


@pytest.mark.parametrize(("fault", "name"), [("dropout", "dropout"), ("lost", "device_lost"),
                                             ("error", "device_error:RuntimeError")])
def test_no_data_or_a_lost_device_is_a_fault_and_the_server_carries_on(
        client, world, devices, engine, fault, name) -> None:
    a = start(client, world)
    b = start(client, world, virtual_patient_seed=4)
    time.sleep(0.2)
    devices[0].fault = fault
    t0 = time.monotonic()
    took = wait_for(lambda: client.get(
        f"{S}/{a['id']}", headers=world.clin_a.headers).json()["status"] == "standby", 3.0)
    assert took <= (0.1 if fault == "dropout" else 0.0) + 0.25, took
    state = client.get(f"{S}/{a['id']}", headers=world.clin_a.headers).json()
    assert name in state["live"]["faults"]
    # the other session and the rest of the API are untouched
    other = client.get(f"{S}/{b['id']}", headers=world.clin_a.headers).json()
    assert other["status"] == "running" and other["live"]["faults"] == []
    assert client.get("/healthz").status_code == 200
    assert client.get(f"{API}/patients", headers=world.clin_a.headers).status_code == 200
    assert time.monotonic() - t0 < 3.0
    wait_for(lambda: _events(engine, a["id"], "fault"), 2.0)
    for s in (a, b):
        assert client.post(f"{S}/{s['id']}/stop",
                           headers=world.clin_a.headers).status_code == 200


def _events(engine, sid: int, kind: str) -> list[Any]:
    with engine.connect() as conn:
        return list(conn.execute(select(SessionEvent.t, SessionEvent.data).where(
            SessionEvent.session_id == sid, SessionEvent.kind == kind)).all())


def _audit(engine, action: str) -> list[Any]:
    with engine.connect() as conn:
        return conn.execute(text("SELECT * FROM audit_log WHERE action = :a"),
                            {"a": action}).all()


def test_a_guided_calibration_reports_progress_and_its_result(client, world, devices,
                                                              engine) -> None:
    s = start(client, world, tuner=False)
    sid = s["id"]
    r = client.post(f"{S}/{sid}/calibrate", headers=world.clin_a.headers)
    assert r.status_code == 202
    wait_for(lambda: (client.get(f"{S}/{sid}", headers=world.clin_a.headers).json()["live"]
                      ["calibration"] or {}).get("done"), 10.0, 0.05)
    cal = client.get(f"{S}/{sid}", headers=world.clin_a.headers).json()["live"]["calibration"]
    res = cal["result"]
    assert res["env_max_b"] > 0 and res["env_max_t"] > 0 and res["width_i"] > 0
    assert client.get(f"{S}/{sid}", headers=world.clin_a.headers).json()["live"]["mode"] == \
        "dual"
    client.post(f"{S}/{sid}/stop", headers=world.clin_a.headers)
    assert len(_events(engine, sid, "calibration")) == 1
    wait_for(lambda: _audit(engine, "session.calibration"), 2.0)
    assert _audit(engine, "session.calibrate")


def test_telemetry_needs_a_token_and_a_visible_session(client, world) -> None:
    s = start(client, world, tuner=False)
    url = f"{S}/{s['id']}/telemetry"
    for suffix, code in (("", 4401), ("?token=nonsense", 4401),
                         (f"?token={world.clin_b.token}", 4404),
                         (f"?token={world.view_a.token}&rate=0", 4400),
                         (f"?token={world.view_a.token}&rate=500", 4400),
                         (f"?token={world.view_a.token}&rate=fast", 4400)):
        with pytest.raises(WebSocketDisconnect) as err, client.websocket_connect(url + suffix) \
                as ws:
            ws.receive_text()
        assert err.value.code == code, suffix
    ghost = f"{S}/999999/telemetry?token={world.admin.token}"
    with pytest.raises(WebSocketDisconnect) as err, client.websocket_connect(ghost) as ws:
        ws.receive_text()
    assert err.value.code == 4404
    # the header works too, and the rate is per connection
    with client.websocket_connect(f"{url}?rate=10", headers=world.view_a.headers) as ws:
        t0 = time.monotonic()
        ts = []
        while time.monotonic() - t0 < 1.0:
            ts.append(json.loads(ws.receive_text())["t"])
    assert 8 <= len(ts) <= 12, ts
    # evenly spaced from the first frame on (device time: 10 ms chunks)
    assert min(b - a for a, b in itertools.pairwise(ts)) >= 0.09 - 1e-9, ts
    client.post(f"{S}/{s['id']}/stop", headers=world.clin_a.headers)


def test_a_session_another_process_left_running_reads_interrupted(make_app, world,
                                                                  engine) -> None:
    with engine.begin() as conn:
        conn.execute(DeviceSession.__table__.insert().values(
            patient_id=world.patient_a, profile_version=1, device_kind="sim", device="{}",
            tuner=True, status="running", channels="[]", rate_hz=1000.0,
            started_at=__import__("datetime").datetime.now(__import__("datetime").UTC),
            end_reason=""))
    app2 = make_app()
    with TestClient(app2) as c:
        rows = c.get(S, headers=world.clin_a.headers).json()
    assert [r["status"] for r in rows] == ["interrupted"]
    assert "server stopped" in rows[0]["end_reason"] and rows[0]["ended_at"]


def test_start_refuses_what_does_not_exist(client, world) -> None:
    h = world.clin_a.headers
    for body, field in ((sim_request(world) | {"patient_id": world.patient_b}, "patient_id"),
                        (sim_request(world) | {"profile_version": 7}, "profile_version"),
                        (sim_request(world, task="swim"), "task"),
                        (sim_request(world, kind="usb"), "device"),
                        (sim_request(world) | {"tuner": "yes"}, "tuner")):
        r = client.post(S, headers=h, json=body)
        assert r.status_code == 422, (body, r.text)
        assert names_field(r, "body", field) or field in r.text, (field, r.text)
    assert client.get(S, headers=h).json() == []
    assert client.post(S, headers=world.view_a.headers, json=sim_request(world)).status_code \
        == 403


def test_lists_filter_by_patient_and_status_and_hide_other_teams(client, world) -> None:
    a = start(client, world, tuner=False)
    r = client.post(S, headers=world.clin_b.headers, json=sim_request(world) | {
        "patient_id": world.patient_b})
    b = r.json()
    client.post(f"{S}/{a['id']}/estop", headers=world.clin_a.headers)
    ids = lambda who, **q: [s["id"] for s in client.get(  # noqa: E731
        S, headers=world.accounts[who].headers, params=q).json()]
    assert ids("clin_a") == [a["id"]] and ids("clin_b") == [b["id"]]
    assert ids("admin") == [b["id"], a["id"]]
    assert ids("admin", status="standby") == [a["id"]]
    assert ids("admin", status="running") == [b["id"]]
    assert ids("admin", patient_id=world.patient_b) == [b["id"]]
    client.post(f"{S}/{a['id']}/stop", headers=world.clin_a.headers)
    assert ids("admin", status="stopped") == [a["id"]]
    assert client.get(S, headers=world.admin.headers, params={"status": "odd"}).status_code \
        == 422
    client.post(f"{S}/{b['id']}/stop", headers=world.clin_b.headers)


def test_the_recording_downloads_as_csv_and_edf(client, world, engine, tmp_path) -> None:
    import edfio

    from server.recordings.export import read_csv
    from server.recordings.reader import read_recording

    s = start(client, world)
    sid = s["id"]
    h = world.clin_a.headers
    assert client.get(f"{S}/{sid}/recording.edf", headers=h).status_code == 409  # nothing yet
    time.sleep(1.1)
    client.post(f"{S}/{sid}/markers", headers=h, json={"label": "cup lifted"})
    client.patch(f"{S}/{sid}/settings", headers=h, json={"tuner": False, "gain_bicep": 9.0,
                                                          "reason": "manual for a bit"})
    time.sleep(1.2)
    client.post(f"{S}/{sid}/stop", headers=h)
    with engine.connect() as conn:
        from sqlalchemy.orm import Session

        rec = read_recording(Session(bind=conn), sid)
    r = client.get(f"{S}/{sid}/recording.csv", headers=world.view_a.headers)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert "PA-001" in r.headers["content-disposition"]
    back = read_csv(r.text)
    assert back.channels == rec.channels and np.array_equal(back.data, rec.data)
    assert back.units["theta_deg"] == "deg" and back.units["t"] == "s"
    r = client.get(f"{S}/{sid}/recording.edf", headers=world.view_a.headers)
    assert r.status_code == 200
    path = tmp_path / "x.edf"
    path.write_bytes(r.content)
    edf = edfio.read_edf(path)
    labels = [sig.label for sig in edf.signals]
    for label in ("EMG biceps", "EMG triceps", "EMG env biceps", "EMG env triceps",
                  "Pressure biceps", "Pressure triceps", "Elbow angle"):
        assert label in labels
    assert edf.duration >= rec.duration_s and edf.duration - rec.duration_s < 1.0
    assert rec.duration_s >= 2.0
    texts = [a.text for a in edf.annotations]
    assert any("cup lifted" in t for t in texts)
    assert any("gain" in t.lower() for t in texts)
    assert edf.patient.code == "PA-001" and "patient of team A" not in r.content.decode(
        "latin-1")
    angle = edf.signals[labels.index("Elbow angle")].data
    n = min(angle.size, rec.n_samples)
    step = (edf.signals[labels.index("Elbow angle")].physical_range[1] -
            edf.signals[labels.index("Elbow angle")].physical_range[0]) / 65535
    assert np.max(np.abs(angle[:n] - rec.column("theta_deg")[:n])) <= step


def test_a_recording_the_database_refuses_is_reported_and_the_session_runs_on(
        client, world, engine, backend) -> None:
    with engine.begin() as conn:
        if backend == "sqlite":
            conn.execute(text("CREATE TRIGGER refuse_chunks BEFORE INSERT ON recording_chunks "
                              "BEGIN SELECT RAISE(ABORT, 'disk quota exceeded'); END"))
        else:
            conn.execute(text("CREATE FUNCTION refuse_chunks() RETURNS trigger LANGUAGE "
                              "plpgsql AS $$ BEGIN RAISE EXCEPTION 'disk quota exceeded'; "
                              "END $$"))
            conn.execute(text("CREATE TRIGGER refuse_chunks BEFORE INSERT ON "
                              "recording_chunks FOR EACH ROW EXECUTE FUNCTION "
                              "refuse_chunks()"))
    try:
        s = start(client, world, tuner=False)
        sid = s["id"]
        wait_for(lambda: client.get(f"{S}/{sid}", headers=world.clin_a.headers).json()[
            "live"]["recording_error"], 5.0, 0.05)
        state = client.get(f"{S}/{sid}", headers=world.clin_a.headers).json()
        assert "disk quota exceeded" in state["live"]["recording_error"]
        assert state["status"] == "running"  # the device is fine: it keeps running
        wait_for(lambda: _audit(engine, "session.recording_error"), 3.0)
        assert client.post(f"{S}/{sid}/stop", headers=world.clin_a.headers).status_code == 200
    finally:
        with engine.begin() as conn:
            conn.execute(text("DROP TRIGGER refuse_chunks" if backend == "sqlite" else
                              "DROP TRIGGER refuse_chunks ON recording_chunks"))
            if backend != "sqlite":
                conn.execute(text("DROP FUNCTION refuse_chunks()"))


def test_the_server_runs_at_most_max_sessions(client, world, app) -> None:
    mgr = app.state.session_manager
    saved = mgr.max_sessions
    mgr.max_sessions = 2
    try:
        a, b = start(client, world, tuner=False), start(client, world, tuner=False)
        r = client.post(S, headers=world.clin_a.headers, json=sim_request(world))
        assert r.status_code == 409 and "EXOTUNE_MAX_SESSIONS" in r.json()["detail"]
        client.post(f"{S}/{a['id']}/stop", headers=world.clin_a.headers)
        c = start(client, world, tuner=False)
        for s in (b, c):
            client.post(f"{S}/{s['id']}/stop", headers=world.clin_a.headers)
    finally:
        mgr.max_sessions = saved


def test_trying_a_profile_on_the_device_changes_the_tuning_without_saving(
        client, world, app, engine) -> None:
    from server.sessions import service
    from server.users.models import User
    from sim_device.settings import TuningProfile

    s = start(client, world)
    sid = s["id"]
    time.sleep(0.5)
    spec = TuningProfile().model_dump(mode="json", by_alias=True)
    for name in ("f_Ed", "f_Eo"):  # every rule says "no change"
        for term in spec["controllers"][name]["output"]["terms"]:
            term["consequent"]["value"] = 0.0
    still = TuningProfile.model_validate(spec)
    mgr = app.state.session_manager
    with app.state.sessions() as db:
        row = db.get(DeviceSession, sid)
        user = db.get(User, world.clin_a.id)
        service.try_profile(db, mgr, row, user, still, "127.0.0.1")
    time.sleep(0.15)  # the next tuning period runs the tried controllers
    got = frames(client, sid, world.clin_a.token, 1.0)
    assert len({(f["gain_b"], f["gain_t"]) for f in got}) == 1  # nothing moves the gains now
    versions = client.get(f"{API}/patients/{world.patient_a}/profiles",
                          headers=world.clin_a.headers).json()
    assert len(versions) == 1  # nothing saved
    assert _audit(engine, "session.try_profile")
    client.post(f"{S}/{sid}/stop", headers=world.clin_a.headers)
