"""A live session's events as the plots show them: read from its recording's event rows (so
changes made from the REST API or another tab appear too) and put in a clinician's words."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from server.audit.models import AuditEntry
from server.recordings.models import SessionEvent
from server.users.models import User
from sim_device.settings import TuningProfile


@dataclass(frozen=True)
class Event:
    id: int
    t: float
    kind: str
    data: dict[str, Any]
    who: str  # the user's email, "" for the system

    @property
    def label(self) -> str:
        text = describe(self.kind, self.data)
        return f"{text} · {self.who}" if self.who else text


def _pair(values: Any) -> str:
    if isinstance(values, list | tuple):
        return "/".join(f"{v:g}" if isinstance(v, int | float) else str(v) for v in values)
    return f"{values:g}" if isinstance(values, int | float) else str(values)


def describe(kind: str, data: Mapping[str, Any]) -> str:
    """One event in a few words: ``gains 10/10 → 12/10``, ``E-STOP``, a marker's label."""
    if kind == "settings":
        parts = []
        for name, change in data.items():
            if name in ("t", "user_id") or not isinstance(change, list | tuple) or \
                    len(change) != 2:
                continue
            old, new = change
            if name == "tuner":
                parts.append("tuner on" if new else "tuner off")
            else:
                parts.append(f"{name.replace('_', ' ')} {_pair(old)} → {_pair(new)}")
        return "; ".join(parts) or "settings"
    if kind == "marker":
        return f"marker: {data.get('label', '')}"
    if kind == "fault":
        faults = data.get("faults") or []
        return "fault: " + ", ".join(map(str, faults)) if faults else "fault"
    if kind == "resume":
        return f"resumed ({data.get('mode', '')})"
    if kind == "calibration":
        return "calibrated"
    if kind == "calibration_failed":
        return f"calibration failed: {data.get('error', '')}"
    return {"start": "session started", "stop": "session stopped", "estop": "E-STOP",
            "calibration_start": "calibration started",
            "calibration_cancelled": "calibration cancelled",
            "controllers": "profile tried on the device (not saved)",
            "recording_gap": "recording gap"}.get(kind, kind.replace("_", " "))


class EventReader:
    """The events of one session not read yet, oldest first, with who made them."""

    def __init__(self, session_id: int) -> None:
        self.session_id = session_id
        self.last_id = 0
        self._emails: dict[int, str] = {}

    def read(self, db: Session) -> list[Event]:
        rows = db.scalars(select(SessionEvent).where(
            SessionEvent.session_id == self.session_id, SessionEvent.id > self.last_id)
            .order_by(SessionEvent.id)).all()
        out = []
        for row in rows:
            self.last_id = max(self.last_id, row.id)
            try:
                data = json.loads(row.data)
            except ValueError:
                data = {}
            out.append(Event(row.id, row.t, row.kind, data if isinstance(data, dict) else {},
                             self._email(db, row.user_id)))
        return out

    def _email(self, db: Session, user_id: int | None) -> str:
        if user_id is None:
            return ""
        if user_id not in self._emails:
            user = db.get(User, user_id)
            self._emails[user_id] = user.email if user is not None else f"user {user_id}"
        return self._emails[user_id]


def tried_profile(db: Session, session_id: int) -> tuple[TuningProfile, str, str] | None:
    """The profile last tried on the session (service.try_profile audits it in full): the
    profile, who tried it and when (UTC, HH:MM:SS); None if none was."""
    entry = db.scalar(select(AuditEntry).where(
        AuditEntry.action == "session.try_profile", AuditEntry.target == f"session:{session_id}")
        .order_by(AuditEntry.id.desc()).limit(1))
    if entry is None or not entry.new:
        return None
    try:
        profile = TuningProfile.model_validate(json.loads(entry.new)["profile"])
    except (ValueError, KeyError, TypeError):
        return None
    return profile, entry.actor_email, f"{entry.at:%H:%M:%S}"
