"""Hypothesis strategies: random valid ControllerSpecs and input points for them.

Parameters are drawn relative to each input's range so that every membership function kind
overlaps the range in interesting ways (peaks inside and slightly outside, shoulders, gaps
between triangles, flat piecewise segments). Scales are bounded on purpose: Gaussians and
sigmoids never go below ~1e-50 inside the (clipped) range, so no membership underflows to 0 in
one engine and to a subnormal in another, and consequents stay within a few thousand so that
1e-12 is a fair tolerance for two different summation orders.

Names are fixed identifiers (x0.., t0.., y, o0..) that are no keyword or hedge of fuzzylite.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from hypothesis import strategies as st

from core_fuzzy.membership import (
    Bell,
    Gaussian,
    Gaussian2,
    PiecewiseLinear,
    Sigmoid,
    Trapezoidal,
    Triangular,
)
from core_fuzzy.rules import Clause, Rule
from core_fuzzy.spec import ControllerSpec, NoFirePolicy
from core_fuzzy.variables import (
    Constant,
    InputVariable,
    Linear,
    OutputTerm,
    OutputVariable,
    Term,
)

MF_KINDS: tuple[str, ...] = (
    "gaussian", "triangular", "trapezoidal", "bell", "sigmoid", "gaussian2", "piecewise")

# A position along an input, as a fraction of its range: -0.2 .. 1.2 (peaks may lie outside).
_grid = st.integers(-20, 120).map(lambda k: k / 100.0)
_frac = st.one_of(_grid, st.floats(-0.2, 1.2, allow_nan=False))


def _at(lo: float, width: float, u: float) -> float:
    return lo + u * width


@st.composite
def membership_functions(draw: st.DrawFn, lo: float, hi: float,
                         kinds: Sequence[str] = MF_KINDS) -> object:
    """A membership function of one of ``kinds`` placed relative to the range [lo, hi]."""
    width = hi - lo
    kind = draw(st.sampled_from(list(kinds)))
    if kind == "gaussian":
        return Gaussian(center=_at(lo, width, draw(_frac)),
                        sigma=width * draw(st.floats(0.1, 1.0)))
    if kind == "triangular":
        a, b, c = sorted(_at(lo, width, draw(_frac)) for _ in range(3))
        if a == c:
            c = a + 0.1 * width
        return Triangular(a=a, b=b, c=c)
    if kind == "trapezoidal":
        a, b, c, d = sorted(_at(lo, width, draw(_frac)) for _ in range(4))
        if a == d:
            d = a + 0.1 * width
        return Trapezoidal(a=a, b=b, c=c, d=d)
    if kind == "bell":
        return Bell(center=_at(lo, width, draw(_frac)), width=width * draw(st.floats(0.05, 1.0)),
                    slope=draw(st.floats(0.1, 5.0)))
    if kind == "sigmoid":
        return Sigmoid(center=_at(lo, width, draw(_frac)),
                       slope=draw(st.floats(-20.0, 20.0)) / width)
    if kind == "gaussian2":
        return Gaussian2(left_center=_at(lo, width, draw(_frac)),
                         left_sigma=width * draw(st.floats(0.1, 1.0)),
                         right_center=_at(lo, width, draw(_frac)),
                         right_sigma=width * draw(st.floats(0.1, 1.0)))
    # piecewise: x on a grid (no vanishing segments), y on a grid of 1/20 (flat runs happen)
    ks = sorted(draw(st.lists(st.integers(-20, 120), min_size=2, max_size=6, unique=True)))
    ys = draw(st.lists(st.integers(0, 20), min_size=len(ks), max_size=len(ks)))
    return PiecewiseLinear(points=[(_at(lo, width, k / 100.0), y / 20.0)
                                   for k, y in zip(ks, ys, strict=True)])


@st.composite
def input_variables(draw: st.DrawFn, index: int, max_terms: int = 5,
                    kinds: Sequence[str] = MF_KINDS) -> InputVariable:
    lo = draw(st.one_of(st.sampled_from([0.0, -1.0, -100.0]), st.floats(-50.0, 50.0)))
    width = draw(st.one_of(st.sampled_from([1.0, 19.0, 200.0]), st.floats(0.5, 100.0)))
    hi = lo + width
    n = draw(st.integers(1, max_terms))
    terms = [Term(name=f"t{j}", mf=draw(membership_functions(lo, hi, kinds))) for j in range(n)]
    return InputVariable(name=f"x{index}", range=(lo, hi), terms=terms)


#: Rule weights: 0, or from the smallest weight a Rule accepts (1e-100) up to 1.
WEIGHTS = st.one_of(st.just(1.0), st.just(0.0), st.floats(1e-100, 1.0))
#: Weights whose products with memberships (>= ~1e-200 here) stay normal floats.
NORMAL_WEIGHTS = WEIGHTS


@st.composite
def controller_specs(
    draw: st.DrawFn,
    min_inputs: int = 1,
    max_inputs: int = 3,
    max_terms: int = 5,
    min_rules: int = 1,
    max_rules: int = 12,
    kinds: Sequence[str] = MF_KINDS,
    consequents: Sequence[str] = ("constant", "linear"),
    defuzzifiers: Sequence[str] = ("weighted_average", "weighted_sum"),
    allow_not: bool = True,
    allow_or: bool = True,
    weights: st.SearchStrategy[float] = WEIGHTS,
) -> ControllerSpec:
    """A random valid single-output TSK spec (every reference resolves, so it compiles)."""
    n_in = draw(st.integers(min_inputs, max_inputs))
    inputs = [draw(input_variables(i, max_terms, kinds)) for i in range(n_in)]
    n_out = draw(st.integers(1, 5))
    out_terms = []
    for j in range(n_out):
        kind = draw(st.sampled_from(list(consequents)))
        if kind == "constant":
            cons: Constant | Linear = Constant(value=draw(st.floats(-10.0, 10.0)))
        else:
            cons = Linear(coefficients=[draw(st.floats(-5.0, 5.0)) for _ in range(n_in)],
                          constant=draw(st.floats(-10.0, 10.0)))
        out_terms.append(OutputTerm(name=f"o{j}", consequent=cons))
    out_lo = draw(st.floats(-20.0, 0.0))
    output = OutputVariable(name="y", range=(out_lo, out_lo + draw(st.floats(0.5, 40.0))),
                            terms=out_terms)
    rules = []
    for _ in range(draw(st.integers(min_rules, max_rules))):
        n_cl = draw(st.integers(1, min(4, n_in + 1)))
        clauses = []
        for _ in range(n_cl):
            var = inputs[draw(st.integers(0, n_in - 1))]
            clauses.append(Clause(
                input=var.name, term=var.terms[draw(st.integers(0, len(var.terms) - 1))].name,
                negated=draw(st.booleans()) if allow_not else False))
        rules.append(Rule(
            when=clauses, connective=draw(st.sampled_from(["and", "or"])) if allow_or else "and",
            then=out_terms[draw(st.integers(0, n_out - 1))].name, weight=draw(weights)))
    return ControllerSpec(
        name="random",
        inputs=inputs,
        output=output,
        rules=rules,
        and_method=draw(st.sampled_from(["product", "min"])),
        or_method=draw(st.sampled_from(["max", "probor"])),
        defuzzifier=draw(st.sampled_from(list(defuzzifiers))),
        no_fire=NoFirePolicy(mode=draw(st.sampled_from(["constant", "midrange"])),
                             value=draw(st.floats(-10.0, 10.0))),
    )


def breakpoints(var: InputVariable) -> list[float]:
    """The input values where some term of ``var`` has a corner, peak or center."""
    out = [float(var.range[0]), float(var.range[1])]
    for t in var.terms:
        mf = t.mf
        if mf.kind == "piecewise":
            out += [float(p[0]) for p in mf.points]
        else:
            out += [float(v) for v in mf.params()]
    return out


@st.composite
def input_values(draw: st.DrawFn, var: InputVariable) -> float:
    """One value for ``var``: anywhere in or somewhat beyond its range, an exact breakpoint,
    or far outside (clipping)."""
    lo, hi = var.range
    width = hi - lo
    return draw(st.one_of(
        st.floats(lo - 0.3 * width, hi + 0.3 * width),
        st.sampled_from(breakpoints(var)),
        st.sampled_from([lo - 1e6, hi + 1e6, lo - width, hi + width]),
    ))


@st.composite
def points(draw: st.DrawFn, spec: ControllerSpec, min_size: int = 1,
           max_size: int = 20) -> list[np.ndarray]:
    """``k`` points for ``spec``, as one float array per input."""
    k = draw(st.integers(min_size, max_size))
    return [np.array([draw(input_values(v)) for _ in range(k)], dtype=np.float64)
            for v in spec.inputs]
