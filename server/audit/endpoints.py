"""Route: reading the audit log (admin)."""

from __future__ import annotations

import json
from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Query
from pydantic import BaseModel, ConfigDict
from sqlalchemy import select

from server.audit.models import AuditEntry
from server.core.deps import AdminUser, SessionDep, TokenFirstRoute
from server.core.schemas import ERRORS, INVALID, MAX_ID, Timestamp

router = APIRouter(prefix="/api/v1/audit", tags=["audit"], route_class=TokenFirstRoute)


class AuditOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    at: datetime
    actor_id: int | None
    actor_email: str
    action: str
    patient_id: int | None
    target: str
    old: Any
    new: Any
    reason: str
    address: str


def _out(e: AuditEntry) -> AuditOut:
    return AuditOut(id=e.id, at=e.at, actor_id=e.actor_id, actor_email=e.actor_email,
                    action=e.action, patient_id=e.patient_id, target=e.target,
                    old=json.loads(e.old) if e.old else None,
                    new=json.loads(e.new) if e.new else None, reason=e.reason,
                    address=e.address)


@router.get("", response_model=list[AuditOut], responses={**ERRORS, **INVALID})
def read_audit(
    _: AdminUser, db: SessionDep,
    patient_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    user_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
    action: Annotated[str | None, Query(max_length=64)] = None,
    since: Annotated[Timestamp | None, Query(description="RFC 3339, e.g. 2025-01-31T14:00:00Z")]
    = None,
    until: Annotated[Timestamp | None, Query(description="RFC 3339, with its offset")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
) -> list[AuditOut]:
    """Newest first; filter by patient, user (who acted), action and time (UTC)."""
    q = select(AuditEntry).order_by(AuditEntry.id.desc())
    if patient_id is not None:
        q = q.where(AuditEntry.patient_id == patient_id)
    if user_id is not None:
        q = q.where(AuditEntry.actor_id == user_id)
    if action is not None:
        q = q.where(AuditEntry.action == action)
    if since is not None:
        q = q.where(AuditEntry.at >= since)
    if until is not None:
        q = q.where(AuditEntry.at <= until)
    return [_out(e) for e in db.scalars(q.limit(limit).offset(offset))]
