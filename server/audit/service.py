"""Writing audit entries; the only way rows enter the audit log."""

from __future__ import annotations

import json
from typing import Any

from sqlalchemy import insert
from sqlalchemy.engine import Connection
from sqlalchemy.orm import Session

from server.audit.models import AuditEntry


def _dump(value: Any) -> str | None:
    return None if value is None else json.dumps(value, sort_keys=True, default=str)


def record(db: Session, *, action: str, actor_id: int | None, actor_email: str = "",
           patient_id: int | None = None, target: str = "", old: Any = None, new: Any = None,
           reason: str = "", address: str = "") -> AuditEntry:
    """Add an entry to the current transaction (committed with the change it describes)."""
    entry = AuditEntry(action=action, actor_id=actor_id, actor_email=actor_email,
                       patient_id=patient_id, target=target, old=_dump(old), new=_dump(new),
                       reason=reason, address=address)
    db.add(entry)
    return entry


_INSERT = insert(AuditEntry)


def record_now(conn: Connection, *, action: str, actor_id: int | None, actor_email: str = "",
               patient_id: int | None = None, target: str = "", old: Any = None,
               new: Any = None, reason: str = "", address: str = "") -> None:
    """``record`` as one INSERT on ``conn``'s transaction now, without the ORM's unit of work
    (the same columns and defaults; for the hot save path)."""
    conn.execute(_INSERT, {
        "action": action, "actor_id": actor_id, "actor_email": actor_email,
        "patient_id": patient_id, "target": target, "old": _dump(old), "new": _dump(new),
        "reason": reason, "address": address})
