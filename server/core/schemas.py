"""Schema conventions: strict input models and shared response pieces."""

from __future__ import annotations

from typing import Annotated

from fastapi import Path
from pydantic import BaseModel, ConfigDict

#: Ids in paths: positive and within a 32-bit integer, as the databases store them.
IdPath = Annotated[int, Path(ge=1, le=2_147_483_647)]
MAX_ID = 2_147_483_647


class StrictIn(BaseModel):
    """Request bodies: no unknown fields, no coercion (``false`` is not 0.0, "1" is not 1)."""

    model_config = ConfigDict(strict=True, extra="forbid")


class Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Problem(BaseModel):
    """An error: what is wrong, in a sentence."""

    detail: str


ERRORS = {401: {"model": Problem, "description": "not authenticated"},
          403: {"model": Problem, "description": "the role does not allow this"},
          404: {"model": Problem, "description": "not found (or not in your care teams)"}}
