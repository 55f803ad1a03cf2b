"""The session manager: starts, tracks and ends live sessions, and keeps their rows current.

Live sessions exist in this process only; the database row is their durable record. A row
left ``running`` or ``standby`` by a process that died is marked ``interrupted`` when the
server starts again (its recording holds every completed second)."""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from core_fuzzy.engine import compile_spec
from core_fuzzy.tuner import GainTuner
from server.audit.service import record
from server.core.db import utcnow
from server.core.schemas import unknown_reference
from server.devices.base import Device
from server.patients.models import Patient
from server.patients.service import get_visible
from server.profiles.models import ProfileVersion
from server.recordings.writer import RecordingWriter
from server.sessions.fanout import TelemetryHub
from server.sessions.models import FINAL_STATUSES, LIVE_STATUSES, DeviceSession
from server.sessions.priority import SHARED_PRIORITY, SharedLockPriority
from server.sessions.runtime import LiveSession, SessionError
from server.sessions.schemas import LslDeviceIn, SessionStart, SimDeviceIn
from server.sessions.watchdog import WatchdogLimits
from server.users.models import User
from sim_device.settings import TuningProfile

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 0.001

#: Builds the device a start request names (replaceable in tests, e.g. to inject faults).
DeviceFactory = Callable[[SimDeviceIn | LslDeviceIn, TuningProfile], Device]


def default_device_factory(spec: SimDeviceIn | LslDeviceIn, profile: TuningProfile) -> Device:
    if isinstance(spec, SimDeviceIn):
        from server.devices.sim import SimDevice
        return SimDevice(spec.task, spec.scenario, spec.virtual_patient_seed, profile.device,
                         noise_seed=spec.virtual_patient_seed)
    from server.devices.lsl import LslDevice
    return LslDevice(spec.serial)


def sensor_ranges(device: Device) -> dict[str, tuple[float, float]]:
    """Full-scale ranges the watchdog calls saturation, as the device declares them."""
    ranges = getattr(device, "sensor_ranges", None)
    return dict(ranges) if ranges else {}


class SessionManager:
    """Every live session of this process, by id."""

    def __init__(self, sessions: sessionmaker[Session],
                 device_factory: DeviceFactory = default_device_factory,
                 watchdog: WatchdogLimits | None = None, max_sessions: int = 16,
                 rt_priority: int = 0) -> None:
        self.max_sessions = max_sessions
        self.rt_priority = rt_priority
        # A device loop waking for its deadline waits for the interpreter lock; by default a
        # busy thread keeps it up to 5 ms, the whole lateness budget of a chunk.
        if sys.getswitchinterval() > SWITCH_INTERVAL_S:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        # The threads the loops wait for when they need the interpreter lock run above
        # other processes while sessions do (see server.sessions.priority); that needs the
        # loops themselves a step higher.
        self.shared_priority = SharedLockPriority(
            SHARED_PRIORITY if rt_priority > SHARED_PRIORITY else 0)
        self._db = sessions
        self.device_factory = device_factory
        self.watchdog = watchdog
        self._live: dict[int, LiveSession] = {}
        self._lock = threading.Lock()
        # One thread writes what the device loops report (status changes, faults), so no
        # loop ever waits for the database.
        self._persist = ThreadPoolExecutor(max_workers=1, thread_name_prefix="session-db")

    # --- start-up and shut-down --------------------------------------------------------------

    def recover(self) -> int:
        """Mark sessions another process left live as interrupted; how many there were.
        Called at start-up, before any session runs: the moment for a full collection."""
        if not self.all():
            gc.collect()
            gc.freeze()
        with self._lock:
            mine = list(self._live)
        with self._db() as db:
            result = db.execute(
                update(DeviceSession).where(DeviceSession.status.in_(LIVE_STATUSES),
                                            DeviceSession.id.not_in(mine))
                .values(status="interrupted", ended_at=utcnow(),
                        end_reason="the server stopped while the session ran"))
            n = result.rowcount or 0
            if n:
                record(db, action="session.interrupted", actor_id=None, actor_email="system",
                       new={"sessions": n}, reason="found live at start-up")
            db.commit()
        return n

    def shutdown(self, timeout: float = 5.0) -> None:
        """Stop every live session and wait until their ends are written."""
        for live in self.all():
            live.stop("server shut down", timeout)
        for live in self.all():
            self._persist_end(live.id, live)
        self._persist.submit(lambda: None).result(timeout)

    def settle(self, timeout: float = 10.0) -> bool:
        """Wait until what the live sessions recorded so far (rows and events) and every
        status change queued before this call are in the database; True if all are."""
        ok = all(live.recorder.flush(timeout) for live in self.all())
        self._persist.submit(lambda: None).result(timeout)
        return ok

    # --- queries -----------------------------------------------------------------------------

    def get(self, session_id: int) -> LiveSession | None:
        with self._lock:
            return self._live.get(session_id)

    def all(self) -> list[LiveSession]:
        with self._lock:
            return list(self._live.values())

    # --- start -------------------------------------------------------------------------------

    def start(self, db: Session, user: User, req: SessionStart, address: str) -> DeviceSession:
        patient = _patient_for_body(db, user, req.patient_id)
        if len(self.all()) >= self.max_sessions:
            raise HTTPException(status.HTTP_409_CONFLICT,
                                f"{self.max_sessions} sessions are running, the most this "
                                "server runs at once (EXOTUNE_MAX_SESSIONS): stop one first")
        version = req.profile_version or patient.active_version
        if version is None:
            raise unknown_reference(("body", "profile_version"),
                                    f"patient {patient.id} has no active profile version; "
                                    "save one or name profile_version", None)
        row = db.scalar(select(ProfileVersion).where(ProfileVersion.patient_id == patient.id,
                                                     ProfileVersion.version == version))
        if row is None:
            raise unknown_reference(("body", "profile_version"),
                                    f"patient {patient.id} has no profile version {version}",
                                    version)
        profile = TuningProfile.model_validate_json(row.spec)
        try:
            device = self.device_factory(req.device, profile)
        except (LookupError, ValueError, TimeoutError) as exc:
            if isinstance(req.device, LslDeviceIn):
                raise unknown_reference(("body", "device", "serial"), str(exc),
                                        req.device.serial) from None
            raise unknown_reference(("body", "device"), str(exc), None) from None
        try:
            tuner = GainTuner(compile_spec(profile.controllers.f_Ed),
                              compile_spec(profile.controllers.f_Eo), profile.tuner,
                              gain_bicep=profile.device.gain_bicep,
                              gain_tricep=profile.device.gain_tricep)
            needs = {"i_h", "effort_b", "effort_t"}
            if not needs <= set(device.channels):
                tuner = None  # a device that reports no efforts cannot be tuned
            if req.tuner and tuner is None:
                raise unknown_reference(("body", "tuner"), "this device does not report "
                                        "i_h, effort_b and effort_t: the tuner cannot run",
                                        True)
            thresholds = _thresholds(req.device, profile)
            session_row = DeviceSession(
                patient_id=patient.id, profile_version=version, started_by=user.id,
                device_kind=req.device.kind, device=req.device.model_dump_json(),
                tuner=req.tuner, status="running", channels=json.dumps(list(device.channels)),
                rate_hz=float(device.rate_hz), end_reason="")
            db.add(session_row)
            db.flush()
            record(db, action="session.start", actor_id=user.id, actor_email=user.email,
                   patient_id=patient.id, target=f"session:{session_row.id}",
                   new={"device": req.device.model_dump(mode="json"), "profile_version":
                        version, "tuner": req.tuner}, address=address)
            db.commit()
        except BaseException:
            device.close()
            raise
        sid, pid = session_row.id, patient.id
        live = LiveSession(
            session_row.id, device, recorder=RecordingWriter(
                self._db, session_row.id, device.channels, device.rate_hz,
                on_error=lambda err: self._recording_failed(sid, pid, err)),
            hub=TelemetryHub(), tuner=tuner, tuner_enabled=req.tuner,
            tuner_period_s=profile.tuner.period_s, thresholds=thresholds,
            gains=(profile.device.gain_bicep, profile.device.gain_tricep),
            ranges=sensor_ranges(device), watchdog=self.watchdog,
            on_change=self._changed_callback(session_row.id, patient.id),
            rt_priority=self.rt_priority)
        # A full collection of the imported world (numpy, numba, SQLAlchemy: ~300k objects)
        # holds the interpreter lock for 50-100 ms, ten device chunks. Objects alive now
        # stay alive; out of the collector's sight, a later full collection is short. A
        # young collection first (milliseconds), so recent cyclic garbage is not frozen.
        gc.collect(1)
        gc.freeze()
        self.shared_priority.exclude(live.thread)
        with self._lock:
            self._live[session_row.id] = live
        self.shared_priority.hold()  # released when _persist_end forgets the session
        live.recorder.event("start", 0.0, {"profile_version": version,
                                           "device": req.device.model_dump(mode="json"),
                                           "tuner": req.tuner, "settings":
                                           profile.device.model_dump(mode="json")}, user.id)
        live.start()
        return session_row

    # --- end ---------------------------------------------------------------------------------

    def stop(self, db: Session, row: DeviceSession, user: User, address: str) -> None:
        live = self.get(row.id)
        if live is None or row.status in FINAL_STATUSES:
            raise HTTPException(status.HTTP_409_CONFLICT,
                                f"session {row.id} is not running (it is {row.status})")
        live.stop(f"stopped by {user.email}")
        self._persist_end(row.id, live)
        record(db, action="session.stop", actor_id=user.id, actor_email=user.email,
               patient_id=row.patient_id, target=f"session:{row.id}",
               old={"status": "running"}, new={"status": "stopped"}, address=address)
        db.commit()
        db.refresh(row)

    # --- what the loops report ---------------------------------------------------------------

    def _recording_failed(self, session_id: int, patient_id: int, error: Exception) -> None:
        """The recording lost data or cannot reach the database: say so in the session's
        state and the audit log (called from the device loop or the writer: no waiting)."""
        live = self.get(session_id)
        if live is not None:
            live.recording_error = str(error)
        with contextlib.suppress(RuntimeError):
            self._persist.submit(self._audit_recording_error, session_id, patient_id,
                                 str(error))

    def _audit_recording_error(self, session_id: int, patient_id: int, message: str) -> None:
        try:
            with self._db() as db:
                record(db, action="session.recording_error", actor_id=None,
                       actor_email="system", patient_id=patient_id,
                       target=f"session:{session_id}", new={"error": message[:2000]})
                db.commit()
        except Exception:  # the database itself is what failed
            log.exception("session %s: recording error not audited: %s", session_id, message)

    def _changed_callback(self, session_id: int, patient_id: int) -> Callable[
            [str, dict[str, Any]], None]:
        def changed(kind: str, data: dict[str, Any]) -> None:
            if kind not in ("fault", "estop", "resume", "settings", "ended", "calibration",
                            "calibration_failed"):
                return
            # After shut-down began, shutdown's own stop writes the end.
            with contextlib.suppress(RuntimeError):
                self._persist.submit(self._persist_change, session_id, patient_id, kind, data)
        return changed

    def _persist_change(self, session_id: int, patient_id: int, kind: str,
                        data: dict[str, Any]) -> None:
        live = self.get(session_id)
        try:
            if kind == "ended":
                if live is not None:
                    self._persist_end(session_id, live)
                return
            with self._db() as db:
                if live is not None:
                    db.execute(update(DeviceSession).where(
                        DeviceSession.id == session_id,
                        DeviceSession.status.in_(LIVE_STATUSES)).values(
                        status=live.snapshot().status))
                if kind == "fault":
                    record(db, action="session.fault", actor_id=None, actor_email="system",
                           patient_id=patient_id, target=f"session:{session_id}",
                           new={"faults": data.get("faults"), "detail": data.get("detail"),
                                "t": data.get("t")},
                           reason="the sensor watchdog put the device in standby")
                elif kind in ("calibration", "calibration_failed"):
                    record(db, action=f"session.{kind}", actor_id=data.get("user_id"),
                           patient_id=patient_id, target=f"session:{session_id}",
                           new={k: v for k, v in data.items() if k != "user_id"})
                db.commit()
        except Exception:
            log.exception("session %s: could not record %s", session_id, kind)

    def _persist_end(self, session_id: int, live: LiveSession) -> None:
        live.wait_stopped(10.0)
        final = live.status if live.status in FINAL_STATUSES else "stopped"
        with self._db() as db:
            db.execute(update(DeviceSession).where(
                DeviceSession.id == session_id, DeviceSession.status.in_(LIVE_STATUSES))
                .values(status=final, ended_at=utcnow(), end_reason=live.end_reason))
            db.commit()
        with self._lock:
            ended = self._live.pop(session_id, None)
        if ended is not None:
            self.shared_priority.release()


def _patient_for_body(db: Session, user: User, patient_id: int) -> Patient:
    """The patient a body names: one outside the user's care teams does not exist (422)."""
    try:
        return get_visible(db, user, patient_id)
    except HTTPException:
        raise unknown_reference(("body", "patient_id"), f"no patient {patient_id}",
                                patient_id) from None


def _thresholds(spec: SimDeviceIn | LslDeviceIn, profile: TuningProfile) -> tuple[float, float]:
    if isinstance(spec, SimDeviceIn) and spec.scenario is not None:
        from sim_device.tasks import SCENARIOS
        v = SCENARIOS[spec.scenario]
        return v, v
    return profile.device.threshold_bicep, profile.device.threshold_tricep


def session_for(db: Session, user: User, session_id: int) -> DeviceSession:
    """A session the user may see (404 for one of a patient outside their care teams)."""
    row = db.get(DeviceSession, session_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no session {session_id}")
    try:
        get_visible(db, user, row.patient_id)
    except HTTPException:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no session {session_id}") from None
    return row


__all__ = ["SessionError", "SessionManager", "session_for"]
