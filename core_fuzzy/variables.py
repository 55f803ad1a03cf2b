"""Linguistic variables: named inputs with a range and terms, and the TSK output variable."""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from core_fuzzy.membership import Finite, MembershipFunction

NAME_PATTERN = r"^[A-Za-z_][A-Za-z0-9_]*$"
_NAME_RE = re.compile(NAME_PATTERN)
Name = Annotated[str, Field(pattern=NAME_PATTERN, max_length=64,
                            description="An identifier: letters, digits and _, not first a digit")]


def _check_range(rng: tuple[float, float], what: str) -> tuple[float, float]:
    lo, hi = rng
    if not lo < hi:
        raise ValueError(f"{what} range needs min < max, got [{lo}, {hi}]")
    return rng


class Term(BaseModel):
    """A named fuzzy set of an input variable."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Name
    mf: MembershipFunction


class InputVariable(BaseModel):
    """An input: values outside ``range`` are clipped to it before fuzzification."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Name
    range: tuple[Finite, Finite]
    terms: list[Term] = Field(min_length=1)
    description: str = ""

    @field_validator("range")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        return _check_range(v, "input")

    @model_validator(mode="after")
    def _unique(self) -> InputVariable:
        _unique_names([t.name for t in self.terms], f"input {self.name!r}")
        return self

    def term(self, name: str) -> Term:
        for t in self.terms:
            if t.name == name:
                return t
        raise KeyError(name)


class Constant(BaseModel):
    """A zero-order consequent: the rule outputs ``value``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["constant"] = "constant"
    value: Finite


class Linear(BaseModel):
    """A first-order consequent: ``constant + sum(coefficients[i] * input_i)``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["linear"] = "linear"
    coefficients: list[Finite] = Field(min_length=1)
    constant: Finite = 0.0


Consequent = Annotated[Constant | Linear, Field(discriminator="kind")]


class OutputTerm(BaseModel):
    """A named consequent of the output variable."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Name
    consequent: Consequent


class OutputVariable(BaseModel):
    """The output; ``range`` documents the intended output span and is checked, not clipped."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Name
    range: tuple[Finite, Finite]
    terms: list[OutputTerm] = Field(min_length=1)
    description: str = ""

    @field_validator("range")
    @classmethod
    def _range(cls, v: tuple[float, float]) -> tuple[float, float]:
        return _check_range(v, "output")

    @model_validator(mode="after")
    def _unique(self) -> OutputVariable:
        _unique_names([t.name for t in self.terms], f"output {self.name!r}")
        return self

    def term(self, name: str) -> OutputTerm:
        for t in self.terms:
            if t.name == name:
                return t
        raise KeyError(name)


def _unique_names(names: list[str], where: str) -> None:
    seen: set[str] = set()
    for n in names:
        if n in seen:
            raise ValueError(f"{where} has two terms named {n!r}")
        seen.add(n)


def is_name(text: str) -> bool:
    """True when ``text`` is a valid variable or term name."""
    return bool(_NAME_RE.match(text))
