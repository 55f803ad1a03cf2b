"""Sugeno rules: antecedent clauses joined by AND or OR, a consequent term and a weight."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, field_validator

from core_fuzzy.variables import Name


class Clause(BaseModel):
    """``input IS term`` (or ``input IS NOT term``). An input a rule does not name is a
    "don't care" for that rule."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    input: Name
    term: Name
    negated: Annotated[bool, Strict()] = False

    def text(self) -> str:
        return f"{self.input} IS {'NOT ' if self.negated else ''}{self.term}"


class Rule(BaseModel):
    """IF clause (AND|OR clause ...) THEN output IS term [WITH weight]."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_by_name=True,
                              validate_by_alias=True, serialize_by_alias=True)

    when: list[Clause] = Field(min_length=1, alias="if")
    connective: Literal["and", "or"] = "and"
    then: Name
    weight: Annotated[float, Strict(), Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 1.0

    @field_validator("weight")
    @classmethod
    def _not_subnormal(cls, w: float) -> float:
        # Activations near the subnormal range lose the precision the average needs.
        if 0.0 < w < 1e-100:
            raise ValueError(f"weight {w!r} is too small to compute with: use 0 or >= 1e-100")
        return w

    def text(self, output: str = "output") -> str:
        joined = f" {self.connective.upper()} ".join(c.text() for c in self.when)
        w = f" WITH {self.weight:g}" if self.weight != 1.0 else ""
        return f"IF {joined} THEN {output} IS {self.then}{w}"

    def antecedent_key(self) -> tuple[str, frozenset[tuple[str, str, bool]]]:
        """What the rule's IF part says, independent of clause order."""
        return self.connective, frozenset((c.input, c.term, c.negated) for c in self.when)
