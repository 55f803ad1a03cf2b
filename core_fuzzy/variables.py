"""Linguistic variables: named inputs with a range and terms, and the TSK output variable."""

from __future__ import annotations

import re
from typing import Annotated, ClassVar, Generic, Literal, Protocol, TypeVar, cast

from pydantic import BaseModel, ConfigDict, Field, model_validator

from core_fuzzy.membership import Finite, MembershipFunction

NAME_PATTERN = r"^[A-Za-z_][A-Za-z0-9_]*$"
_NAME_RE = re.compile(NAME_PATTERN)
Name = Annotated[str, Field(pattern=NAME_PATTERN, max_length=64,
                            description="An identifier: letters, digits and _, not first a digit")]


class Term(BaseModel):
    """A named fuzzy set of an input variable."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Name
    mf: MembershipFunction


class _Named(Protocol):
    name: str


T = TypeVar("T", bound=BaseModel)


class _Variable(BaseModel, Generic[T]):
    """What inputs and the output share: a name, a range [min, max] and uniquely named terms."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    _kind: ClassVar[str] = "variable"

    name: Name
    range: tuple[Finite, Finite]
    terms: list[T] = Field(min_length=1)
    description: str = ""

    @model_validator(mode="after")
    def _valid(self) -> _Variable[T]:
        lo, hi = self.range
        if not lo < hi:
            raise ValueError(f"{self._kind} range needs min < max, got [{lo}, {hi}]")
        seen: set[str] = set()
        for t in self.terms:
            name = cast(_Named, t).name
            if name in seen:
                raise ValueError(f"{self._kind} {self.name!r} has two terms named {name!r}")
            seen.add(name)
        return self

    def term(self, name: str) -> T:
        for t in self.terms:
            if cast(_Named, t).name == name:
                return t
        raise KeyError(name)


class InputVariable(_Variable[Term]):
    """An input: values outside ``range`` are clipped to it before fuzzification."""

    _kind: ClassVar[str] = "input"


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


class OutputVariable(_Variable[OutputTerm]):
    """The output; ``range`` documents the intended output span and is checked, not clipped."""

    _kind: ClassVar[str] = "output"


def is_name(text: str) -> bool:
    """True when ``text`` is a valid variable or term name."""
    return bool(_NAME_RE.match(text))
