"""Shared pytest fixtures and helpers."""

from __future__ import annotations

import pytest

import core_fuzzy as cf
from core_fuzzy.membership import Gaussian, Triangular
from core_fuzzy.rules import Clause, Rule
from core_fuzzy.spec import ControllerSpec
from core_fuzzy.variables import Constant, InputVariable, OutputTerm, OutputVariable, Term


@pytest.fixture(scope="session")
def f_ed() -> cf.Controller:
    return cf.compile_spec(cf.preset("f_Ed"))


@pytest.fixture(scope="session")
def f_eo() -> cf.Controller:
    return cf.compile_spec(cf.preset("f_Eo"))


def levels_output(values: dict[str, float], rng: tuple[float, float] = (-3.0, 3.0),
                  name: str = "y") -> OutputVariable:
    return OutputVariable(name=name, range=rng, terms=[
        OutputTerm(name=n, consequent=Constant(value=v)) for n, v in values.items()])


def rule(out: str, **clauses: str) -> Rule:
    """rule("hi", x="a", y="b") -> IF x IS a AND y IS b THEN hi; a leading ~ negates."""
    return Rule(when=[Clause(input=k, term=v.lstrip("~"), negated=v.startswith("~"))
                      for k, v in clauses.items()], then=out)


def triangle_spec(gap: bool) -> ControllerSpec:
    """One input on [0, 10] with two triangles that leave a gap (4, 6) when gap is True."""
    right_start = 6.0 if gap else 3.0
    x = InputVariable(name="x", range=(0.0, 10.0), terms=[
        Term(name="low", mf=Triangular(a=-1.0, b=0.0, c=4.0)),
        Term(name="high", mf=Triangular(a=right_start, b=10.0, c=11.0))])
    return ControllerSpec(name="tri", inputs=[x], output=levels_output({"down": -1.0, "up": 1.0}),
                          rules=[rule("down", x="low"), rule("up", x="high")])


def gauss_input(name: str, rng: tuple[float, float], centers: dict[str, float],
                sigma: float) -> InputVariable:
    return InputVariable(name=name, range=rng, terms=[
        Term(name=t, mf=Gaussian(center=c, sigma=sigma)) for t, c in centers.items()])
