"""Schema conventions: strict input models and shared response pieces."""

from __future__ import annotations

import re
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import Path
from fastapi.exceptions import RequestValidationError
from pydantic import AfterValidator, AwareDatetime, BaseModel, BeforeValidator, ConfigDict, Field

#: Ids in paths: positive and within a 32-bit integer, as the databases store them.
IdPath = Annotated[int, Path(ge=1, le=2_147_483_647)]
MAX_ID = 2_147_483_647


def path_id(value: object) -> int | None:
    """A raw path parameter as the id FastAPI will validate it to (``IdPath``), when it
    plainly is one: for dependencies that read before the path is validated."""
    if isinstance(value, int):
        number = value
    elif isinstance(value, str) and value.isascii() and value.isdigit():
        number = int(value)
    else:
        return None
    return number if 1 <= number <= MAX_ID else None


def _integral(value: Any) -> Any:
    return int(value) if isinstance(value, float) and value.is_integer() else value


#: An id in a body: an integer as JSON Schema counts them (3 or 3.0: JSON has one number type),
#: never true or "3", positive and within a 32-bit integer.
BodyId = Annotated[int, Field(ge=1, le=MAX_ID), BeforeValidator(_integral)]


#: Characters that may not begin or end a name or reason: controls and spaces (ASCII and the
#: Unicode spaces), listed explicitly so Python, Rust and ECMAScript regexes all agree.
_EDGE = r"\x00-\x20\x7f-\xa0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000\ufeff"
NO_NUL = r"^[^\x00]*$"
TRIMMED = rf"^[^{_EDGE}](?:[^\x00]*[^{_EDGE}])?$"

# (Lone surrogates, which JSON escapes can carry, pydantic refuses in every string.)


def text(max_length: int) -> Any:
    """Free text as both databases store it: no NUL (PostgreSQL refuses it)."""
    return Annotated[str, Field(max_length=max_length, pattern=NO_NUL)]


def trimmed(min_length: int, max_length: int) -> Any:
    """Text that neither begins nor ends with a space or control character, and has no NUL;
    surrounding spaces are refused, not silently stripped, so what is stored is what was
    sent."""
    return Annotated[str, Field(min_length=min_length, max_length=max_length,
                                pattern=TRIMMED)]


_RFC3339 = re.compile(
    r"[0-9]{4}-[0-9]{2}-[0-9]{2}[Tt][0-9]{2}:[0-9]{2}:[0-9]{2}(?:\.[0-9]+)?(?:[Zz]|[+-][0-9]{2}:[0-9]{2})")


def _rfc3339(value: Any) -> Any:
    if isinstance(value, str) and not _RFC3339.fullmatch(value):
        raise ValueError("expected an RFC 3339 date-time with a UTC offset, "
                         "e.g. 2025-01-31T14:00:00Z")
    return value


def _in_utc(value: datetime) -> datetime:
    try:
        return value.astimezone(UTC)
    except OverflowError:
        raise ValueError("the time is out of range once converted to UTC") from None


#: A point in time in a query: RFC 3339 with its offset (no bare numbers, no naive times).
Timestamp = Annotated[AwareDatetime, BeforeValidator(_rfc3339), AfterValidator(_in_utc)]


class StrictIn(BaseModel):
    """Request bodies: no unknown fields, no coercion (``false`` is not 0.0, "1" is not 1)."""

    model_config = ConfigDict(strict=True, extra="forbid")


class Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Problem(BaseModel):
    """An error: what is wrong, in a sentence."""

    detail: str


class FieldError(BaseModel):
    """One invalid field: where (``loc``, e.g. ``["body", "spec", "device", "gain_bicep"]``),
    what is wrong (``msg``) and the kind of error (``type``)."""

    loc: list[str | int]
    msg: str
    type: str
    input: Any = None
    ctx: dict[str, Any] | None = None


class Invalid(BaseModel):
    """The request does not fit the schema; one entry per invalid field."""

    detail: list[FieldError]


def unknown_reference(loc: tuple[str | int, ...], message: str,
                      value: Any) -> RequestValidationError:
    """422 in the shape of Invalid, for a body value that fits the schema but names nothing
    that exists (a care team, user or version): the target of the URL exists, so 404 would
    mislead."""
    return RequestValidationError([{"type": "unknown_reference", "loc": loc, "msg": message,
                                    "input": value}])


ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": Problem, "description": "not authenticated"},
    403: {"model": Problem, "description": "the role does not allow this"},
    404: {"model": Problem, "description": "not found (or not in your care teams)"}}
#: Routes with path or query parameters.
INVALID: dict[int | str, dict[str, Any]] = {
    422: {"model": Invalid, "description": "invalid input: `detail` names each field"}}
#: Routes with a request body.
BODY_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": Problem, "description": "the body cannot be read (not UTF-8)"},
    413: {"model": Problem, "description": "the body is over 2 MiB"},
    **INVALID}


def naming(what: str) -> dict[int | str, dict[str, Any]]:
    """BODY_ERRORS for a body that names ``what`` (which must exist)."""
    return {**BODY_ERRORS, 422: {"model": Invalid, "description": (
        f"invalid input, or no such {what}: `detail` names each field")}}


def as_json(responses: dict[int | str, dict[str, Any]]) -> dict[int | str, dict[str, Any]]:
    """``responses`` documented as application/json whatever the route's own response class
    (errors of a plain-text route are still JSON). The models must appear in the schema
    through another route, as Problem and Invalid do."""
    out: dict[int | str, dict[str, Any]] = {}
    for status, response in responses.items():
        response = dict(response)
        model = response.pop("model", None)
        if model is not None:
            refs = [{"$ref": f"#/components/schemas/{m.__name__}"}
                    for m in getattr(model, "__args__", (model,))]
            response["content"] = {"application/json": {
                "schema": refs[0] if len(refs) == 1 else {"anyOf": refs}}}
        out[status] = response
    return out
