"""core_fuzzy: a fast, checked Takagi-Sugeno-Kang engine with the paper's gain tuners."""

from core_fuzzy.engine import Controller, NoFireEvent, RuleTrace, Trace, compile_spec
from core_fuzzy.errors import (
    FormatError,
    FuzzyError,
    NonFiniteInputError,
    NumericalError,
    SpecError,
)
from core_fuzzy.findings import Finding
from core_fuzzy.presets import preset
from core_fuzzy.spec import ControllerSpec, NoFirePolicy

__all__ = [
    "Controller",
    "ControllerSpec",
    "Finding",
    "FormatError",
    "FuzzyError",
    "NoFireEvent",
    "NoFirePolicy",
    "NonFiniteInputError",
    "NumericalError",
    "RuleTrace",
    "SpecError",
    "Trace",
    "compile_spec",
    "preset",
]
