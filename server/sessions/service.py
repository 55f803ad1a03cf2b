"""Session actions with their audit entries: what the REST API and the dashboard both call.

Each function checks the session is live, applies the action on its device loop (answering
once applied), writes the audit entry and commits. A state that forbids the action raises
HTTPException 409 with a sentence saying why."""

from __future__ import annotations

import logging
from collections.abc import Callable
from datetime import datetime
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from server.audit.service import record
from server.core.db import UNAVAILABLE, make_sessionmaker, utcnow, write_later
from server.sessions.host import RemoteSession
from server.sessions.manager import SessionManager
from server.sessions.models import FINAL_STATUSES, DeviceSession
from server.sessions.runtime import SessionError
from server.users.models import User
from sim_device.settings import TuningProfile

log = logging.getLogger(__name__)

#: How long an audit entry of an action taken while the database was away is retried.
AUDIT_RETRY_S = 600.0


def live_session(mgr: SessionManager, row: DeviceSession) -> RemoteSession:
    live = mgr.get(row.id)
    if live is None or not live.alive or row.status in FINAL_STATUSES:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            f"session {row.id} is not running (it is {row.status})")
    return live


def _conflict(exc: SessionError) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT, str(exc))


def _audit(db: Session, row: DeviceSession, user: User, action: str, address: str,
           old: Any = None, new: Any = None, reason: str = "") -> None:
    record(db, action=action, actor_id=user.id, actor_email=user.email,
           patient_id=row.patient_id, target=f"session:{row.id}", old=old, new=new,
           reason=reason, address=address)
    db.commit()


def audit_later(engine: Engine, at: datetime, write: Callable[[Session], Any]) -> None:
    """Write an audit entry once the database answers again: ``write(db)`` records it (its
    time is set to ``at``, when the action happened), retried with backoff for up to
    AUDIT_RETRY_S (``server.core.db.write_later``). For an action that had to happen while
    the database was away (an e-stop); a server that stops meanwhile loses the entry (the
    session's own event of it is in its recording)."""
    def stamped(db: Session) -> None:
        write(db).at = at
    write_later(make_sessionmaker(engine), f"audit entry of {at.isoformat()}", stamped,
                AUDIT_RETRY_S)


def estop_audit(row_id: int, user_id: int, address: str, before: Any,
                patient_id: int | None = None, email: str | None = None
                ) -> Callable[[Session], Any]:
    """The e-stop's audit entry as ``audit_later`` writes it (the patient and the user's email
    read then, when the e-stop had to be taken without the database)."""
    def write(db: Session) -> Any:
        pid = patient_id if patient_id is not None else db.get(DeviceSession, row_id).patient_id
        mail = email if email is not None else db.get(User, user_id).email
        return record(db, action="session.estop", actor_id=user_id, actor_email=mail,
                      patient_id=pid, target=f"session:{row_id}",
                      old={"status": before.status, "mode": before.mode},
                      new={"status": "standby", "mode": "standby"}, address=address,
                      reason="taken while the database was unavailable; written later")
    return write


def estop(db: Session, mgr: SessionManager, row: DeviceSession, user: User,
          address: str) -> bool:
    """Standby within one chunk; leaving it needs resume. True once audited; False when the
    database could not take the audit entry now (the e-stop stands; the entry follows when
    it is back, see ``audit_later``)."""
    live = live_session(mgr, row)
    before = live.snapshot()
    at = utcnow()
    try:
        live.estop(user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    try:
        _audit(db, row, user, "session.estop", address,
               old={"status": before.status, "mode": before.mode},
               new={"status": "standby", "mode": "standby"})
    except UNAVAILABLE:
        db.rollback()
        audit_later(db.get_bind(), at, estop_audit(row.id, user.id, address, before,
                                                      row.patient_id, user.email))
        return False
    return True


def resume(db: Session, mgr: SessionManager, row: DeviceSession, user: User,
           address: str) -> str:
    """Leave standby (e-stop, fault or a standby setting) to the last mode; that mode."""
    live = live_session(mgr, row)
    before = live.snapshot()
    try:
        mode = live.resume(user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    _audit(db, row, user, "session.resume", address,
           old={"standby_reason": before.standby_reason, "faults": before.faults},
           new={"mode": mode})
    return mode


def change_settings(db: Session, mgr: SessionManager, row: DeviceSession, user: User,
                    changes: dict[str, Any], reason: str, address: str) -> dict[str, Any]:
    """Apply already-validated changes (sessions.schemas.SettingsPatch); {name: [old, new]}."""
    live = live_session(mgr, row)
    try:
        diff = live.update(changes, user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    if diff:
        _audit(db, row, user, "session.settings", address,
               old={k: v[0] for k, v in diff.items()}, new={k: v[1] for k, v in diff.items()},
               reason=reason)
    return diff


def add_marker(mgr: SessionManager, row: DeviceSession, user: User, label: str,
               note: str = "") -> float:
    """A marker at the current device time (stored with the recording); that time."""
    live = live_session(mgr, row)
    try:
        return live.marker(label, note, user.id)
    except SessionError as exc:
        raise _conflict(exc) from None


def calibrate(db: Session, mgr: SessionManager, row: DeviceSession, user: User,
              address: str) -> None:
    """Start the guided calibration; progress in the snapshot and the frames."""
    live = live_session(mgr, row)
    if live.snapshot().standby_reason in ("estop", "fault"):
        raise HTTPException(status.HTTP_409_CONFLICT, "the session is in standby after an "
                            "e-stop or fault: resume it first")
    try:
        live.calibrate(user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    _audit(db, row, user, "session.calibrate", address, new={"started": True})


def try_profile(db: Session, mgr: SessionManager, row: DeviceSession, user: User,
                profile: TuningProfile, address: str) -> None:
    """Run both controllers and the tuner settings of an unsaved ``profile`` on the session
    ("try on device"); nothing is saved as a version. The caller has validated and checked
    the profile (profiles.service.findings) as it would before a save."""
    live = live_session(mgr, row)
    try:
        live.use_controllers(profile, user.id)
    except SessionError as exc:
        raise _conflict(exc) from None
    _audit(db, row, user, "session.try_profile", address,
           new={"profile": profile.model_dump(mode="json", by_alias=True)},
           reason="tried on the device, not saved")
