"""Why a gain changes: the tuner's inputs at a telemetry frame, and each rule's share of f_Ed
and f_Eo there (pure logic over core_fuzzy, no viser)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from core_fuzzy.engine import Controller, Trace
from core_fuzzy.rules import Clause, Rule
from core_fuzzy.tuner import Muscle

#: Frame status -> the direction the device moves, i.e. the muscle that crossed its threshold.
_MOVING: dict[str, Muscle] = {"flexing": "bicep", "extending": "tricep"}


def _finite(frame: Mapping[str, Any], key: str) -> float | None:
    value = frame.get(key)
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


class Latch:
    """The dominant muscle as GainTuner latches it, followed from the frames alone.

    The tuner latches the muscle whose effort last crossed its threshold, which is the
    direction the device moves or last moved: a frame's status ``flexing`` latches the
    bicep, ``extending`` the tricep. The tuner keeps its latch through standby and
    calibration, so this does too. A frame may name the latch itself (``latched``:
    "bicep", "tricep" or None), which wins."""

    def __init__(self) -> None:
        self.muscle: Muscle | None = None

    def update(self, frame: Mapping[str, Any]) -> Muscle | None:
        if "latched" in frame:
            named = frame["latched"]
            self.muscle = named if named in ("bicep", "tricep") else None
            return self.muscle
        status = frame.get("status")
        if status in _MOVING:
            self.muscle = _MOVING[str(status)]
        return self.muscle

    def reset(self) -> None:
        self.muscle = None


@dataclass(frozen=True)
class OperatingPoint:
    """The tuner's inputs at one frame (core_fuzzy.tuner.GainTuner.step, exactly)."""

    t: float
    i_h: float
    dominant: Muscle
    latched: bool  # False: no crossing yet, the larger effort is taken (not latched)
    gain_dominant: float  # G_d, f_Ed's second input
    gain_opposing: float
    delta_e: float  # E_d - E_o in [-100, 100], f_Eo's second input


def operating_point(frame: Mapping[str, Any], latched: Muscle | None) -> OperatingPoint | None:
    """The point f_Ed and f_Eo are evaluated at for ``frame``; None when an input is missing
    or not finite (the tuner then leaves the gains unchanged)."""
    values = {k: _finite(frame, k) for k in ("i_h", "effort_b", "effort_t", "gain_b", "gain_t")}
    if any(v is None for v in values.values()):
        return None
    i_h, e_b, e_t = values["i_h"], values["effort_b"], values["effort_t"]
    g_b, g_t = values["gain_b"], values["gain_t"]
    assert i_h is not None and e_b is not None and e_t is not None
    assert g_b is not None and g_t is not None
    # GainTuner: before any crossing the muscle with the larger effort (tricep only when
    # strictly larger) is dominant.
    d: Muscle = latched or ("tricep" if e_t > e_b else "bicep")
    e_d, e_o = (e_b, e_t) if d == "bicep" else (e_t, e_b)
    g_d, g_o = (g_b, g_t) if d == "bicep" else (g_t, g_b)
    delta_e = min(max(e_d - e_o, -100.0), 100.0)
    return OperatingPoint(_finite(frame, "t") or 0.0, i_h, d, latched is not None, g_d, g_o,
                          delta_e)


@dataclass(frozen=True)
class RuleBar:
    """One rule's bar: its share of the output and which way it pushes."""

    index: int
    text: str
    share: float  # normalized firing strength in [0, 1]
    activation: float
    consequent: float  # the rule's δ
    contribution: float


@dataclass(frozen=True)
class ControllerTrace:
    name: str
    inputs: dict[str, float]
    output: float  # δ of this period, before the tuner's change limit and band
    fired: bool
    bars: list[RuleBar]


def trace(controller: Controller, *inputs: float) -> ControllerTrace:
    """Each rule of ``controller`` at ``inputs``, one bar per rule, in rule order."""
    t: Trace = controller.trace(*inputs)
    bars = [RuleBar(r.index, r.text, r.normalized, r.activation, r.consequent, r.contribution)
            for r in t.rules]
    return ControllerTrace(t.controller, t.clipped, t.output, t.fired, bars)


def trace_both(f_ed: Controller, f_eo: Controller,
               point: OperatingPoint) -> tuple[ControllerTrace, ControllerTrace]:
    """f_Ed at (I_h, G_d) and f_Eo at (I_h, ΔE), as GainTuner evaluates them."""
    return (trace(f_ed, point.i_h, point.gain_dominant),
            trace(f_eo, point.i_h, point.delta_e))


def rule_label(rule: Rule) -> str:
    """A rule as a clinician reads it: ``I_h still · G_d normal → small decrease``."""
    def clause(c: Clause) -> str:
        return f"{c.input} {'not ' if c.negated else ''}{c.term.replace('_', ' ')}"

    joiner = " or " if rule.connective == "or" else " · "
    weight = f" (weight {rule.weight:g})" if rule.weight != 1.0 else ""
    return (f"{joiner.join(clause(c) for c in rule.when)} → {rule.then.replace('_', ' ')}"
            f"{weight}")
