"""Request and response schemas for auth, users and care teams."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import Field, StringConstraints

from server.core.schemas import BodyId, Out, StrictIn, text, trimmed
from server.core.security import MIN_PASSWORD_LENGTH

Role = Literal["admin", "clinician", "viewer"]
#: Not stripped (surrounding spaces are refused, not removed); stored in lower case. The
#: character class spells out the spaces and controls so every regex dialect agrees.
_ADDR = r"[^@\s\x00-\x20\x7f-\xa0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000\ufeff]"
Email = Annotated[str, StringConstraints(to_lower=True, max_length=254,
                                         pattern=rf"^{_ADDR}+@{_ADDR}+\.{_ADDR}+$")]
FullName = text(200)
Password = Annotated[str, Field(min_length=MIN_PASSWORD_LENGTH, max_length=256)]
TeamName = trimmed(1, 120)


class Token(Out):
    access_token: str
    token_type: Literal["bearer"] = "bearer"


class UserCreate(StrictIn):
    email: Email
    full_name: FullName = ""
    role: Role
    password: Password

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"email": "ot.lee@clinic.example", "full_name": "Sam Lee", "role": "clinician",
         "password": "correct horse battery"}]}}


class UserUpdate(StrictIn):
    full_name: FullName | None = None
    role: Role | None = None
    is_active: bool | None = None
    password: Password | None = None

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"full_name": "Sam Lee-Park", "role": "viewer"}, {"is_active": False}]}}


class UserOut(Out):
    id: int
    email: str
    full_name: str
    role: Role
    is_active: bool
    created_at: datetime
    team_ids: list[int] = Field(default_factory=list)


class TeamCreate(StrictIn):
    name: TeamName

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"name": "Upper-limb clinic"}]}}


class MemberAdd(StrictIn):
    user_id: BodyId

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [{"user_id": 2}]}}


class TeamOut(Out):
    id: int
    name: str
    created_at: datetime
    member_ids: list[int]
