"""Patient schemas: a pseudonymous code, the care team, free-text notes; no names."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import StringConstraints

from server.core.schemas import BodyId, Out, StrictIn, text

Code = Annotated[str, StringConstraints(min_length=1, max_length=64,
                                        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")]
Notes = text(10_000)


class PatientCreate(StrictIn):
    code: Code
    team_id: BodyId
    notes: Notes = ""

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"code": "P-0042", "team_id": 1, "notes": "Left arm, post-stroke, 8 months"}]}}


class PatientUpdate(StrictIn):
    code: Code | None = None
    notes: Notes | None = None

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"notes": "Left arm, post-stroke, 9 months; tires after 20 minutes"}]}}


class PatientOut(Out):
    id: int
    code: str
    team_id: int
    notes: str
    active_version: int | None
    created_at: datetime
