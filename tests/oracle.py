"""Reference implementation for the tests: the pyfuzzylite 8 Engine equivalent to a ControllerSpec.

The engine is built object by object through the fuzzylite API (terms, variables, rule block,
rules parsed from fuzzylite's own rule text), never through FLL, so it shares no code path with
``core_fuzzy.formats``. Mapping of our semantics onto fuzzylite:

* inputs are clipped to their ranges: ``InputVariable(lock_range=True)``;
* TSK output: ``aggregation=None`` (fuzzylite then sums repeated activations of one term, which
  is our per-rule sum), ``WeightedAverage``/``WeightedSum`` of type ``TakagiSugeno``, no
  ``default_value`` (so a point where no rule fires comes out NaN);
* AND product|min -> ``AlgebraicProduct``/``Minimum``, OR max|probor -> ``Maximum``/
  ``AlgebraicSum``, NOT -> the hedge ``not`` (1 - mu), rule weight -> ``with w``;
* linear consequent ``constant + sum(c_i x_i)`` -> ``Linear([c_1, ..., c_n, constant])``.
"""

from __future__ import annotations

import fuzzylite as fl
import numpy as np

from core_fuzzy.spec import ControllerSpec


def _term(name: str, mf: object) -> fl.Term:
    kind = mf.kind  # type: ignore[attr-defined]
    if kind == "gaussian":
        return fl.Gaussian(name, mf.center, mf.sigma)  # type: ignore[attr-defined]
    if kind == "triangular":
        return fl.Triangle(name, mf.a, mf.b, mf.c)  # type: ignore[attr-defined]
    if kind == "trapezoidal":
        return fl.Trapezoid(name, mf.a, mf.b, mf.c, mf.d)  # type: ignore[attr-defined]
    if kind == "bell":
        return fl.Bell(name, mf.center, mf.width, mf.slope)  # type: ignore[attr-defined]
    if kind == "sigmoid":
        return fl.Sigmoid(name, mf.center, mf.slope)  # type: ignore[attr-defined]
    if kind == "gaussian2":
        return fl.GaussianProduct(name, mf.left_center, mf.left_sigma,  # type: ignore[attr-defined]
                                  mf.right_center, mf.right_sigma)  # type: ignore[attr-defined]
    if kind == "piecewise":
        flat = [float(v) for point in mf.points for v in point]  # type: ignore[attr-defined]
        return fl.Discrete(name, flat)
    raise ValueError(f"no fuzzylite term for membership kind {kind!r}")


def rule_text(spec: ControllerSpec, index: int) -> str:
    """fuzzylite's text of rule ``index`` (0-based):
    ``if x is a and y is not b then o is c with w``."""
    rule = spec.rules[index]
    clauses = [f"{c.input} is {'not ' if c.negated else ''}{c.term}" for c in rule.when]
    text = f"if {f' {rule.connective} '.join(clauses)} then {spec.output.name} is {rule.then}"
    return text + f" with {rule.weight!r}"


def build_engine(spec: ControllerSpec) -> fl.Engine:
    """The fuzzylite Engine that computes what ``spec`` specifies."""
    inputs = [
        fl.InputVariable(name=v.name, minimum=v.range[0], maximum=v.range[1], lock_range=True,
                         terms=[_term(t.name, t.mf) for t in v.terms])
        for v in spec.inputs
    ]
    out_terms: list[fl.Term] = []
    for t in spec.output.terms:
        c = t.consequent
        if c.kind == "constant":
            out_terms.append(fl.Constant(t.name, c.value))
        else:
            out_terms.append(fl.Linear(t.name, [*c.coefficients, c.constant]))
    defuzzifier = (fl.WeightedAverage("TakagiSugeno") if spec.defuzzifier == "weighted_average"
                   else fl.WeightedSum("TakagiSugeno"))
    output = fl.OutputVariable(
        name=spec.output.name, minimum=spec.output.range[0], maximum=spec.output.range[1],
        lock_range=False, lock_previous=False, default_value=fl.nan, aggregation=None,
        defuzzifier=defuzzifier, terms=out_terms)
    block = fl.RuleBlock(
        name="rules",
        conjunction=fl.AlgebraicProduct() if spec.and_method == "product" else fl.Minimum(),
        disjunction=fl.Maximum() if spec.or_method == "max" else fl.AlgebraicSum(),
        implication=None, activation=fl.General(),
        rules=[fl.Rule.create(rule_text(spec, i)) for i in range(len(spec.rules))])
    engine = fl.Engine(name=spec.name, input_variables=inputs, output_variables=[output],
                       rule_blocks=[block])
    errors: list[str] = []
    if not all(rule.is_loaded() for rule in block.rules) or not engine.is_ready(errors):
        raise AssertionError(f"fuzzylite engine for {spec.name!r} is not ready: {errors}")
    return engine


def oracle_eval(engine: fl.Engine, *inputs: np.ndarray | float) -> np.ndarray:
    """fuzzylite's outputs at the points given by the (broadcast) input arrays; NaN where no rule
    fires."""
    cols = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in inputs))
    shape = cols[0].shape
    for var, col in zip(engine.input_variables, cols, strict=True):
        var.value = np.ravel(col).copy()
    engine.process()
    out = np.atleast_1d(np.asarray(engine.output_variables[0].value, dtype=np.float64))
    if out.size == 1 and cols[0].size != 1:
        out = np.full(cols[0].size, out[0])
    return out.reshape(shape)


class Oracle:
    """A spec's fuzzylite engine, callable on arrays."""

    def __init__(self, spec: ControllerSpec) -> None:
        self.spec = spec
        self.engine = build_engine(spec)

    def __call__(self, *inputs: np.ndarray | float) -> np.ndarray:
        return oracle_eval(self.engine, *inputs)
