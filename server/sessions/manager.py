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
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from server.audit.service import record
from server.core.db import UNAVAILABLE, unavailable_reason, utcnow, write_later
from server.core.schemas import unknown_reference
from server.devices.factory import DeviceFactory, default_device_factory
from server.patients.models import Patient
from server.patients.service import get_visible
from server.profiles.models import ProfileVersion
from server.recordings.writer import RecordingWriter
from server.sessions.host import DeviceHost, HostGone, RemoteSession, shared_host
from server.sessions.models import FINAL_STATUSES, LIVE_STATUSES, DeviceSession
from server.sessions.runtime import SessionError
from server.sessions.schemas import LslDeviceIn, SessionStart, SimDeviceIn
from server.sessions.watchdog import WatchdogLimits
from server.sessions.worker import SWITCH_INTERVAL_S, HostConfig, Opened, RunConfig
from server.users.models import User
from sim_device.settings import TuningProfile

log = logging.getLogger(__name__)

#: Ended sessions whose end the manager remembers (``SessionManager.ended``).
RECENT_ENDS = 1024

class SessionManager:
    """Every live session of this process, by id.

    The device loops run on a device host (``server.sessions.worker``): by default one
    process of its own, started with the first session, so the loops share no interpreter
    lock or garbage collector with the web server. A ``device_factory`` other than the
    default (tests inject faults that way) exists only in this process: its sessions run on
    a host on a thread here, through the same protocol."""

    def __init__(self, sessions: sessionmaker[Session],
                 device_factory: DeviceFactory = default_device_factory,
                 watchdog: WatchdogLimits | None = None, max_sessions: int = 16,
                 rt_priority: int = 0, loop_process: bool = True) -> None:
        self.max_sessions = max_sessions
        self.rt_priority = rt_priority
        self.loop_process = loop_process
        self._db = sessions
        self.device_factory = device_factory
        self.watchdog = watchdog
        self._live: dict[int, RemoteSession] = {}
        #: How the sessions that ended lately ended (status, reason, when), for a reader that
        #: read a row a moment before its end was written (or while it waits for the database)
        self._ends: OrderedDict[int, tuple[str, str, datetime]] = OrderedDict()
        self._hosts: dict[int, tuple[DeviceFactory, DeviceHost]] = {}
        self._lock = threading.Lock()
        self._host_lock = threading.Lock()
        # One thread writes what the device loops report (status changes, faults), so no
        # loop ever waits for the database.
        self._persist = ThreadPoolExecutor(max_workers=1, thread_name_prefix="session-db")

    def host(self) -> DeviceHost:
        """The device host for the present device factory, started if need be."""
        factory = self.device_factory
        config = HostConfig(rt_priority=self.rt_priority, watchdog=self.watchdog)
        if factory is default_device_factory and self.loop_process:
            return shared_host(config)
        with self._host_lock:
            got = self._hosts.get(id(factory))
            if got is not None and got[0] is factory and got[1].alive:
                return got[1]
            # The loops of a host on a thread share this interpreter's lock, which by default a
            # busy request handler keeps up to 5 ms, a chunk's whole lateness budget. (Not for
            # the process host: there, switching every 1 ms between the request handlers and
            # the reader thread only costs the server throughput under load.)
            if sys.getswitchinterval() > SWITCH_INTERVAL_S:
                sys.setswitchinterval(SWITCH_INTERVAL_S)
            host = DeviceHost(config, factory)
            self._hosts[id(factory)] = (factory, host)
            return host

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
        """Stop every live session and wait until their ends are written; end the hosts on
        threads of this process (the shared host process idles until this process ends)."""
        for live in self.all():
            live.stop("server shut down", timeout)
        for live in self.all():
            self._persist_end(live.id, live)
        self._persist.submit(lambda: None).result(timeout)
        with self._host_lock:
            hosts, self._hosts = [h for _f, h in self._hosts.values()], {}
        for host in hosts:
            host.close()

    def settle(self, timeout: float = 10.0) -> bool:
        """Wait until what the live sessions recorded so far (rows and events) and every
        status change queued before this call are in the database; True if all are."""
        lives = self.all()
        ok = True
        for host in {id(live.host): live.host for live in lives}.values():
            ok = host.sync(timeout) and ok  # rows on their way from the loops first
        for live in lives:
            ok = live.recorder.flush(timeout) and ok
        self._persist.submit(lambda: None).result(timeout)
        return ok

    # --- queries -----------------------------------------------------------------------------

    def get(self, session_id: int) -> RemoteSession | None:
        with self._lock:
            return self._live.get(session_id)

    def ended(self, session_id: int) -> tuple[str, str, datetime] | None:
        """(status, end reason, ended at) of a session this manager ended lately."""
        with self._lock:
            return self._ends.get(session_id)

    def all(self) -> list[RemoteSession]:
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
        host = self.host()
        try:
            opened = host.open(req.device, profile)
        except HostGone as exc:
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE,
                                f"the device host is not running ({exc}): try again",
                                headers={"Retry-After": "1"}) from None
        except (LookupError, ValueError, TimeoutError) as exc:
            if isinstance(req.device, LslDeviceIn):
                raise unknown_reference(("body", "device", "serial"), str(exc),
                                        req.device.serial) from None
            raise unknown_reference(("body", "device"), str(exc), None) from None
        try:
            session_row = self._insert(db, user, req, patient, version, opened, address)
        except BaseException:
            host.discard(opened.token)
            raise
        sid, pid = session_row.id, patient.id
        recorder = RecordingWriter(self._db, sid, opened.channels, opened.rate_hz,
                                   on_error=lambda err: self._recording_failed(sid, pid, err))
        recorder.event("start", 0.0, {"profile_version": version,
                                      "device": req.device.model_dump(mode="json"),
                                      "tuner": req.tuner, "settings":
                                      profile.device.model_dump(mode="json")}, user.id)
        cfg = RunConfig(tuner_enabled=req.tuner, tuner_period_s=profile.tuner.period_s,
                        thresholds=_thresholds(req.device, profile),
                        gains=(profile.device.gain_bicep, profile.device.gain_tricep))
        try:
            live = host.run(opened.token, sid, cfg, recorder, self._changed_callback(sid, pid))
        except BaseException as exc:
            recorder.close()
            self._fail_start(sid, f"the device host did not start the session: {exc}")
            raise
        # A full collection of the imported world holds the interpreter lock for 50-100 ms;
        # objects alive now stay alive, and out of the collector's sight a later full
        # collection is short (telemetry and requests pause less).
        gc.collect(1)
        gc.freeze()
        with self._lock:
            self._live[sid] = live
        return session_row

    def _insert(self, db: Session, user: User, req: SessionStart, patient: Patient,
                version: int, opened: Opened, address: str) -> DeviceSession:
        if req.tuner and not opened.tunable:
            raise unknown_reference(("body", "tuner"), "this device does not report "
                                    "i_h, effort_b and effort_t: the tuner cannot run", True)
        session_row = DeviceSession(
            patient_id=patient.id, profile_version=version, started_by=user.id,
            device_kind=req.device.kind, device=req.device.model_dump_json(),
            tuner=req.tuner, status="running", channels=json.dumps(list(opened.channels)),
            rate_hz=opened.rate_hz, end_reason="")
        db.add(session_row)
        db.flush()
        record(db, action="session.start", actor_id=user.id, actor_email=user.email,
               patient_id=patient.id, target=f"session:{session_row.id}",
               new={"device": req.device.model_dump(mode="json"), "profile_version":
                    version, "tuner": req.tuner}, address=address)
        db.commit()
        return session_row

    def _fail_start(self, session_id: int, reason: str) -> None:
        try:
            with self._db() as db:
                db.execute(update(DeviceSession).where(DeviceSession.id == session_id)
                           .values(status="failed", ended_at=utcnow(), end_reason=reason))
                db.commit()
        except Exception:
            log.exception("session %s: %s (not recorded)", session_id, reason)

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
        at = utcnow()

        def write(db: Session) -> None:
            record(db, action="session.recording_error", actor_id=None, actor_email="system",
                   patient_id=patient_id, target=f"session:{session_id}",
                   new={"error": message[:2000]}).at = at
        self._write(f"session {session_id}'s recording error", write)

    def _write(self, what: str, write: Callable[[Session], None]) -> None:
        """``write(db)`` and commit now; while the database is away, again once it is back
        (``write_later``): what a loop reported must reach the rows and the audit log."""
        try:
            with self._db() as db:
                write(db)
                db.commit()
        except UNAVAILABLE as exc:
            log.warning("%s waits for the database: %s", what, unavailable_reason(exc))
            write_later(self._db, what, write)
        except Exception:
            log.exception("%s not written", what)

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
        if kind == "ended":
            live = self.get(session_id)
            if live is not None:
                self._persist_end(session_id, live)
            return
        at = utcnow()

        def write(db: Session) -> None:
            # The status as it is when written, so writes that waited for the database
            # cannot land out of order; an ended session's end writes its own.
            live = self.get(session_id)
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
                       reason="the sensor watchdog put the device in standby").at = at
            elif kind in ("calibration", "calibration_failed"):
                record(db, action=f"session.{kind}", actor_id=data.get("user_id"),
                       patient_id=patient_id, target=f"session:{session_id}",
                       new={k: v for k, v in data.items() if k != "user_id"}).at = at
        self._write(f"session {session_id}'s {kind}", write)

    def _persist_end(self, session_id: int, live: RemoteSession) -> None:
        live.wait_stopped(10.0)
        final = live.status if live.status in FINAL_STATUSES else "stopped"
        values = {"status": final, "ended_at": utcnow(), "end_reason": live.end_reason}

        def write(db: Session) -> None:
            db.execute(update(DeviceSession).where(
                DeviceSession.id == session_id, DeviceSession.status.in_(LIVE_STATUSES))
                .values(**values))
        with self._lock:
            self._ends[session_id] = (final, live.end_reason, values["ended_at"])
            while len(self._ends) > RECENT_ENDS:
                self._ends.popitem(last=False)
        try:
            self._write(f"session {session_id}'s end", write)
        finally:
            with self._lock:
                self._live.pop(session_id, None)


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
