"""Patient schemas: a pseudonymous code, the care team, free-text notes; no names."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from pydantic import Field, StringConstraints

from server.core.schemas import MAX_ID, Out, StrictIn

Code = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=64,
                                        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")]
Notes = Annotated[str, Field(max_length=10_000)]


class PatientCreate(StrictIn):
    code: Code
    team_id: Annotated[int, Field(ge=1, le=MAX_ID)]
    notes: Notes = ""

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"code": "P-0042", "team_id": 1, "notes": "Left arm, post-stroke, 8 months"}]}}


class PatientUpdate(StrictIn):
    code: Code | None = None
    notes: Notes | None = None


class PatientOut(Out):
    id: int
    code: str
    team_id: int
    notes: str
    active_version: int | None
    created_at: datetime
