"""The paper's two controllers, f_Ed and f_Eo, with exotune's default membership functions.

The paper gives ranges, term names and rule tables (Tables I and II) but no numeric
membership parameters; the Gaussian centers and sigmas below are exotune's documented
assumption (DESIGN.md) and are editable per patient.
"""

from __future__ import annotations

from core_fuzzy.membership import Gaussian
from core_fuzzy.rules import Clause, Rule
from core_fuzzy.spec import ControllerSpec
from core_fuzzy.variables import Constant, InputVariable, OutputTerm, OutputVariable, Term

#: Output terms shared by both controllers: the change of a gain per tuning period.
DELTA_TERMS: tuple[tuple[str, float], ...] = (
    ("decrease", -3.0),
    ("small_decrease", -1.5),
    ("no_change", 0.0),
    ("small_increase", 1.5),
    ("increase", 3.0),
)

#: Table I: f_Ed(I_h, G_d); rows are the intention, columns the current dominant gain.
TABLE_I: dict[str, dict[str, str]] = {
    "movement": {"resistant": "increase", "normal": "increase", "sensitive": "small_increase"},
    "still": {"resistant": "no_change", "normal": "small_decrease", "sensitive": "decrease"},
}

#: Table II: f_Eo(I_h, ΔE); rows are the intention, columns the effort difference.
TABLE_II: dict[str, dict[str, str]] = {
    "movement": {"dominant": "no_change", "co_contraction": "small_decrease",
                 "opposing": "decrease"},
    "still": {"dominant": "no_change", "co_contraction": "decrease", "opposing": "decrease"},
}


def _intention() -> InputVariable:
    return InputVariable(
        name="I_h", range=(0.0, 1.0), description="human intention (0 still, 1 movement)",
        terms=[Term(name="still", mf=Gaussian(center=0.0, sigma=0.3)),
               Term(name="movement", mf=Gaussian(center=1.0, sigma=0.3))])


def _delta(description: str) -> OutputVariable:
    return OutputVariable(
        name="delta", range=(-3.0, 3.0), description=description,
        terms=[OutputTerm(name=n, consequent=Constant(value=v)) for n, v in DELTA_TERMS])


def _rules(table: dict[str, dict[str, str]], second: str) -> list[Rule]:
    return [Rule(when=[Clause(input="I_h", term=row), Clause(input=second, term=col)],
                 then=out)
            for row, cols in table.items() for col, out in cols.items()]


def f_Ed() -> ControllerSpec:
    """Dominant-gain controller: δG_d = f_Ed(I_h, G_d)."""
    gain = InputVariable(
        name="G_d", range=(1.0, 20.0), description="current dominant gain",
        terms=[Term(name="resistant", mf=Gaussian(center=1.0, sigma=3.5)),
               Term(name="normal", mf=Gaussian(center=10.0, sigma=3.5)),
               Term(name="sensitive", mf=Gaussian(center=20.0, sigma=3.5))])
    return ControllerSpec(
        name="f_Ed", description="Dominant gain tuner (paper Table I)",
        inputs=[_intention(), gain], output=_delta("change of the dominant gain per period"),
        rules=_rules(TABLE_I, "G_d"))


def f_Eo() -> ControllerSpec:
    """Opposing-gain controller: δG_o = f_Eo(I_h, ΔE)."""
    effort = InputVariable(
        name="dE", range=(-100.0, 100.0),
        description="effort difference E_d - E_o in % (negative: the opposing muscle wins)",
        terms=[Term(name="opposing", mf=Gaussian(center=-100.0, sigma=35.0)),
               Term(name="co_contraction", mf=Gaussian(center=0.0, sigma=35.0)),
               Term(name="dominant", mf=Gaussian(center=100.0, sigma=35.0))])
    return ControllerSpec(
        name="f_Eo", description="Opposing gain tuner (paper Table II)",
        inputs=[_intention(), effort], output=_delta("change of the opposing gain per period"),
        rules=_rules(TABLE_II, "dE"))


PRESETS = {"f_Ed": f_Ed, "f_Eo": f_Eo}


def preset(name: str) -> ControllerSpec:
    """The preset spec called ``name`` (f_Ed or f_Eo)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise KeyError(f"no preset {name!r}; presets are {', '.join(PRESETS)}") from None
