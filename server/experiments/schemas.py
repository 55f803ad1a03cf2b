"""Experiment request and response schemas."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from pydantic import Field

from server.core.schemas import BodyId, Out, StrictIn


class ExperimentCreate(StrictIn):
    """Run the paper protocol (3 tasks x 3 scenarios, fuzzy tuner against manual gains of
    10) for one of a patient's profile versions (default: the active one) on the nominal
    virtual patient, and optionally over ``patients`` more virtual patients."""

    patient_id: BodyId
    profile_version: Annotated[int, Field(ge=1, le=2_147_483_647)] | None = None
    patients: Annotated[int, Field(ge=0, le=100)] = 0
    seed: Annotated[int, Field(ge=0, le=1_000_000)] = 0

    model_config = StrictIn.model_config | {"json_schema_extra": {"examples": [
        {"patient_id": 1}, {"patient_id": 1, "profile_version": 2, "patients": 20,
                            "seed": 7}]}}


class ExperimentOut(Out):
    id: int
    patient_id: int
    profile_version: int
    patients: int
    seed: int
    status: str = Field(description="queued, running, done, failed or interrupted")
    progress: float = Field(description="0 to 1")
    created_at: datetime
    finished_at: datetime | None
    error: str
    result: dict[str, Any] | None = Field(
        None, description="when done: `cells` (one per muscle x task x scenario, with r, the "
                          "areas and the paper's r), `tables_md` (the two 3x3 tables beside "
                          "the paper's) and, with patients, `population`")
    figure_url: str | None = None
