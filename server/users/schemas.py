"""Request and response schemas for auth, users and care teams."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import Field, StringConstraints

from server.core.schemas import MAX_ID, Out, StrictIn
from server.core.security import MIN_PASSWORD_LENGTH

Role = Literal["admin", "clinician", "viewer"]
Email = Annotated[str, StringConstraints(strip_whitespace=True, to_lower=True, max_length=254,
                                         pattern=r"^[^@\s]+@[^@\s]+\.[^@\s]+$")]
Password = Annotated[str, Field(min_length=MIN_PASSWORD_LENGTH, max_length=256)]
UserId = Annotated[int, Field(ge=1, le=MAX_ID)]


class Token(Out):
    access_token: str
    token_type: Literal["bearer"] = "bearer"


class UserCreate(StrictIn):
    email: Email
    full_name: Annotated[str, Field(max_length=200)] = ""
    role: Role
    password: Password

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"email": "ot.lee@clinic.example", "full_name": "Sam Lee", "role": "clinician",
         "password": "correct horse battery"}]}}


class UserUpdate(StrictIn):
    full_name: Annotated[str, Field(max_length=200)] | None = None
    role: Role | None = None
    is_active: bool | None = None
    password: Password | None = None


class UserOut(Out):
    id: int
    email: str
    full_name: str
    role: Role
    is_active: bool
    created_at: datetime
    team_ids: list[int] = Field(default_factory=list)


class TeamCreate(StrictIn):
    name: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1,
                                           max_length=120)]

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"name": "Upper-limb clinic"}]}}


class MemberAdd(StrictIn):
    user_id: UserId


class TeamOut(Out):
    id: int
    name: str
    created_at: datetime
    member_ids: list[int]
