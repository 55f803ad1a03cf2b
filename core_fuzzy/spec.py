"""The controller specification: a JSON-serializable pydantic model of a TSK system."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from core_fuzzy.membership import Finite
from core_fuzzy.rules import Rule
from core_fuzzy.variables import InputVariable, Name, OutputVariable


class NoFirePolicy(BaseModel):
    """What the controller outputs when no rule fires at all (possible with triangular or
    trapezoidal terms): ``constant`` outputs ``value``; ``midrange`` outputs the middle of the
    output range (MATLAB's behaviour). Every such event is counted and reported."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["constant", "midrange"] = "constant"
    value: Finite = 0.0


class ControllerSpec(BaseModel):
    """A single-output Takagi-Sugeno-Kang controller.

    Defaults are the paper's inference: product t-norm, singleton fuzzifier and center-average
    (weighted average) defuzzifier.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Name
    description: str = ""
    inputs: list[InputVariable] = Field(min_length=1, max_length=16)
    output: OutputVariable
    rules: list[Rule] = Field(min_length=1, max_length=4096)
    and_method: Literal["product", "min"] = "product"
    or_method: Literal["max", "probor"] = "max"
    defuzzifier: Literal["weighted_average", "weighted_sum"] = "weighted_average"
    no_fire: NoFirePolicy = NoFirePolicy()

    @model_validator(mode="after")
    def _names(self) -> ControllerSpec:
        names = [v.name for v in self.inputs]
        for n in names:
            if names.count(n) > 1:
                raise ValueError(f"two inputs are named {n!r}")
        if self.output.name in names:
            raise ValueError(f"the output and an input are both named {self.output.name!r}")
        return self

    @property
    def input_names(self) -> list[str]:
        return [v.name for v in self.inputs]

    def input(self, name: str) -> InputVariable:
        for v in self.inputs:
            if v.name == name:
                return v
        raise KeyError(name)

    def fallback_value(self) -> float:
        if self.no_fire.mode == "midrange":
            lo, hi = self.output.range
            return 0.5 * (lo + hi)
        return self.no_fire.value
