"""exotune's own JSON form of a spec (the pydantic model, by alias): reader and writer.

The JSON is ``ControllerSpec.model_dump_json(by_alias=True, indent=2)``, so it expresses every
spec exactly. Reading reports malformed JSON with its line and column, and validation errors
with the path of every offending field (``inputs.0.terms.1.mf.gaussian.sigma: ...``); a spec
whose rules name inputs or terms that do not exist is rejected too, like in every other format.
"""

from __future__ import annotations

import json

from pydantic import ValidationError

from core_fuzzy.errors import FormatError
from core_fuzzy.findings import reference_findings
from core_fuzzy.formats._common import validation_message
from core_fuzzy.spec import ControllerSpec

EXTENSION = ".json"
DESCRIPTION = "exotune controller spec (JSON)"


def loads(text: str, source: str = "<json>") -> ControllerSpec:
    """The spec in JSON ``text``; FormatError lists the offending fields."""
    try:
        json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(f"not valid JSON: {exc.msg} (column {exc.colno})", source=source,
                          line=exc.lineno, construct="JSON") from None
    try:
        spec = ControllerSpec.model_validate_json(text)
    except ValidationError as exc:
        n = exc.error_count()
        raise FormatError(f"invalid controller spec ({n} problem{'s' if n > 1 else ''}): "
                          f"{validation_message(exc)}", source=source,
                          construct="ControllerSpec") from None
    problems = [f for f in reference_findings(spec) if f.severity == "error"]
    if problems:
        raise FormatError("invalid controller spec: " + " ".join(
            (f"rules.{f.rule - 1}: " if f.rule else "") + f.message for f in problems),
            source=source, construct="rules")
    return spec


def dumps(spec: ControllerSpec) -> str:
    """``spec`` as indented JSON (field aliases, e.g. a rule's ``if``)."""
    return spec.model_dump_json(by_alias=True, indent=2) + "\n"
