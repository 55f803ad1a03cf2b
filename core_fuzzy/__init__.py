"""core_fuzzy: a fast, checked Takagi-Sugeno-Kang engine with the paper's gain tuners."""

from core_fuzzy.checks import check, has_errors
from core_fuzzy.engine import Controller, NoFireEvent, RuleTrace, Trace, compile_spec
from core_fuzzy.errors import (
    FormatError,
    FuzzyError,
    NonFiniteInputError,
    NumericalError,
    SpecError,
)
from core_fuzzy.findings import Finding
from core_fuzzy.loading import load, load_spec
from core_fuzzy.presets import preset
from core_fuzzy.spec import ControllerSpec, NoFirePolicy
from core_fuzzy.tuner import GainTuner, TunerSettings, TunerStep

__all__ = [
    "Controller",
    "ControllerSpec",
    "Finding",
    "FormatError",
    "FuzzyError",
    "GainTuner",
    "NoFireEvent",
    "NoFirePolicy",
    "NonFiniteInputError",
    "NumericalError",
    "RuleTrace",
    "SpecError",
    "Trace",
    "TunerSettings",
    "TunerStep",
    "check",
    "compile_spec",
    "has_errors",
    "load",
    "load_spec",
    "preset",
]
