"""Profile version schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field

from core_fuzzy import formats
from core_fuzzy.findings import Finding
from core_fuzzy.presets import f_Ed
from server.core.schemas import BodyId, Out, StrictIn, trimmed
from sim_device.settings import TuningProfile

Version = BodyId
Reason = trimmed(3, 2000)


class ProfileCreate(StrictIn):
    """A new version: what it is based on (null for a patient's first), why, and the whole
    profile (both controllers, device settings, tuner settings)."""

    base_version: Version | None
    reason: Reason
    spec: TuningProfile

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"base_version": 1, "reason": "Patient reports the arm lags when starting to flex",
         "spec": TuningProfile().model_dump(mode="json", by_alias=True)}]}}


class ActivateRequest(StrictIn):
    version: Version
    reason: Reason

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"version": 1, "reason": "Back to the presets: version 2 made the arm jerky"}]}}


class ImportRequest(StrictIn):
    """A controller file (MATLAB .fis, FCL, fuzzylite FLL) replacing one controller of the
    base version in a new version."""

    base_version: Version | None
    reason: Reason
    controller: Literal["f_Ed", "f_Eo"]
    format: Literal["fis", "fcl", "fll"]
    content: Annotated[str, Field(min_length=1, max_length=1_000_000)]

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"base_version": 2, "reason": "Tuned in MATLAB's Fuzzy Logic Designer",
         "controller": "f_Ed", "format": "fis", "content": formats.dumps(f_Ed(), "fis")}]}}


class FindingOut(BaseModel):
    controller: str
    severity: Literal["error", "warning"]
    check: str
    message: str
    rule: int | None = None
    variable: str | None = None
    term: str | None = None

    @classmethod
    def of(cls, controller: str, f: Finding) -> FindingOut:
        return cls(controller=controller, **f.model_dump())


class ProfileSummary(Out):
    version: int
    base_version: int | None
    author_id: int | None
    reason: str
    created_at: datetime
    active: bool = False


class ProfileOut(ProfileSummary):
    spec: TuningProfile
    warnings: list[FindingOut] = Field(default_factory=list)


class Change(BaseModel):
    path: str
    old: Any = None
    new: Any = None


class DiffOut(BaseModel):
    from_version: int
    to_version: int
    changes: list[Change]


class CheckFailed(BaseModel):
    """422 from a save: the rule-base checks found errors."""

    detail: str
    findings: list[FindingOut]
