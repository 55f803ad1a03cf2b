"""Behaviour tests of the compiled engine: they try to break it.

Covered: the three evaluation paths agree with each other and with a plain-Python reading of
the trace; non-finite and malformed inputs; broadcasting and empty batches; clipping; the
no-fire fallback and its reporting; output bounds; spec validation and dangling references;
the paper's presets; JSON round trips; concurrent batches.
"""

from __future__ import annotations

import copy
import json
import math
import threading
from fractions import Fraction
from typing import Any

import numpy as np
import pydantic
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from strategies import NORMAL_WEIGHTS, controller_specs, points

import core_fuzzy as cf
from core_fuzzy import NonFiniteInputError, NumericalError, SpecError
from core_fuzzy.spec import ControllerSpec

TOL = 1e-12
BAD_VALUES = [math.nan, math.inf, -math.inf]


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= TOL * max(1.0, abs(b))


def gauss_spec(n_inputs: int, name: str = "g") -> ControllerSpec:
    """n inputs x0.. on [0, 10], terms lo/hi; one rule per input and term."""
    inputs = [{"name": f"x{i}", "range": [0.0, 10.0], "terms": [
        {"name": "lo", "mf": {"kind": "gaussian", "center": 0.0, "sigma": 4.0}},
        {"name": "hi", "mf": {"kind": "gaussian", "center": 10.0, "sigma": 4.0}}]}
        for i in range(n_inputs)]
    rules = []
    for i in range(n_inputs):
        rules.append({"if": [{"input": f"x{i}", "term": "lo"}], "then": "down"})
        rules.append({"if": [{"input": f"x{i}", "term": "hi"}], "then": f"up{i}"})
    terms = [{"name": "down", "consequent": {"kind": "constant", "value": -1.0}}]
    terms += [{"name": f"up{i}", "consequent": {"kind": "linear",
               "coefficients": [0.1 * (j + 1) for j in range(n_inputs)], "constant": float(i)}}
              for i in range(n_inputs)]
    return ControllerSpec.model_validate({
        "name": name, "inputs": inputs, "rules": rules,
        "output": {"name": "y", "range": [-5.0, 5.0], "terms": terms}})


def gap_spec(**no_fire: Any) -> ControllerSpec:
    """One input on [0, 10] with triangles on [0, 2] and [8, 10]: nothing fires in (2, 8)."""
    return ControllerSpec.model_validate({
        "name": "gap",
        "inputs": [{"name": "x", "range": [0.0, 10.0], "terms": [
            {"name": "left", "mf": {"kind": "triangular", "a": 0.0, "b": 1.0, "c": 2.0}},
            {"name": "right", "mf": {"kind": "triangular", "a": 8.0, "b": 9.0, "c": 10.0}}]}],
        "output": {"name": "y", "range": [-2.0, 6.0], "terms": [
            {"name": "neg", "consequent": {"kind": "constant", "value": -1.0}},
            {"name": "pos", "consequent": {"kind": "constant", "value": 1.0}}]},
        "rules": [{"if": [{"input": "x", "term": "left"}], "then": "neg"},
                  {"if": [{"input": "x", "term": "right"}], "then": "pos"}],
        "no_fire": no_fire,
    })


# --- the three paths agree -------------------------------------------------------------------


def _python_reading(spec: ControllerSpec, tr: cf.Trace) -> tuple[list[float], list[float]]:
    """Each rule's activation and consequent, recomputed in plain Python from the trace's
    memberships and clipped inputs with the documented semantics."""
    acts, zs = [], []
    out_terms = {t.name: t.consequent for t in spec.output.terms}
    for rule in spec.rules:
        degs = []
        for c in rule.when:
            m = tr.memberships[c.input][c.term]
            degs.append(1.0 - m if c.negated else m)
        acc = degs[0]
        for d in degs[1:]:
            if rule.connective == "and":
                acc = acc * d if spec.and_method == "product" else min(acc, d)
            else:
                acc = max(acc, d) if spec.or_method == "max" else acc + d - acc * d
        acts.append(rule.weight * acc)
        cons = out_terms[rule.then]
        if cons.kind == "constant":
            zs.append(cons.value)
        else:
            zs.append(cons.constant + sum(k * tr.clipped[v.name]
                                          for k, v in zip(cons.coefficients, spec.inputs,
                                                          strict=True)))
    return acts, zs


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_three_paths_agree_on_random_specs(data: st.DataObject) -> None:
    # up to 5 inputs: 1, 2 and 3 inputs have their own fast paths, more take the generic one
    spec = data.draw(controller_specs(max_inputs=5), label="spec")
    cols = data.draw(points(spec, 1, 15), label="points")
    ctrl = cf.compile_spec(spec)
    batch = ctrl.evaluate_batch(*cols)
    assert batch.shape == cols[0].shape
    for p in range(cols[0].size):
        x = [float(c[p]) for c in cols]
        y = ctrl.evaluate(*x)
        tr = ctrl.trace(*x)
        assert _close(y, batch[p]), (x, y, batch[p])
        assert _close(tr.output, y), (x, tr.output, y)
        assert math.isfinite(y)
        # the trace explains the output
        for var, v in zip(spec.inputs, x, strict=True):
            lo, hi = var.range
            assert tr.inputs[var.name] == v
            assert tr.clipped[var.name] == min(max(v, lo), hi)
            for term in var.terms:
                assert tr.memberships[var.name][term.name] == pytest.approx(
                    float(term.mf(tr.clipped[var.name])), abs=1e-15)
        acts, zs = _python_reading(spec, tr)
        for rt, a, z in zip(tr.rules, acts, zs, strict=True):
            assert rt.activation == pytest.approx(a, abs=1e-15, rel=1e-13)
            assert rt.consequent == pytest.approx(z, abs=1e-12, rel=1e-13)
            assert rt.activation >= 0.0
        total = sum(rt.activation for rt in tr.rules)
        assert tr.total_activation == pytest.approx(total, rel=1e-13, abs=0.0)
        assert tr.fired == (total > 0.0)
        if tr.fired:
            assert sum(rt.normalized for rt in tr.rules) == pytest.approx(1.0, rel=1e-12)
            assert sum(rt.contribution for rt in tr.rules) == pytest.approx(
                tr.output, rel=1e-12, abs=1e-12)
        else:
            assert tr.output == spec.fallback_value()
            assert all(rt.normalized == 0.0 and rt.contribution == 0.0 for rt in tr.rules)


# --- non-finite inputs -----------------------------------------------------------------------


@pytest.mark.parametrize("n_inputs", [1, 2, 3, 4])
@pytest.mark.parametrize("bad", BAD_VALUES, ids=["nan", "inf", "-inf"])
def test_non_finite_scalar_input_names_the_input(n_inputs: int, bad: float) -> None:
    ctrl = cf.compile_spec(gauss_spec(n_inputs))
    for i in range(n_inputs):
        x = [5.0] * n_inputs
        x[i] = bad
        for path in (ctrl.evaluate, ctrl.trace):
            with pytest.raises(NonFiniteInputError, match=rf"input 'x{i}' is") as exc:
                path(*x)
            assert exc.value.variable == f"x{i}"
            assert exc.value.controller == "g"
            assert exc.value.value == bad or (math.isnan(bad) and math.isnan(exc.value.value))
    assert ctrl.stats.no_fire == 0


@pytest.mark.parametrize("n_inputs", [1, 2, 3, 4])
@pytest.mark.parametrize("bad", BAD_VALUES, ids=["nan", "inf", "-inf"])
def test_non_finite_batch_input_names_input_and_index(n_inputs: int, bad: float) -> None:
    ctrl = cf.compile_spec(gauss_spec(n_inputs))
    for i in range(n_inputs):
        cols = [np.full((3, 700), 5.0) for _ in range(n_inputs)]  # more than one block
        cols[i][2, 613] = bad
        with pytest.raises(NonFiniteInputError) as exc:
            ctrl.evaluate_batch(*cols)
        assert exc.value.variable == f"x{i}[2, 613]"
        assert f"x{i}[2, 613]" in str(exc.value)
        # 1-d
        cols = [np.linspace(0.0, 10.0, 9) for _ in range(n_inputs)]
        cols[i][4] = bad
        with pytest.raises(NonFiniteInputError, match=rf"x{i}\[4\]"):
            ctrl.evaluate_batch(*cols)


def test_non_finite_batch_reports_first_bad_point_after_broadcasting() -> None:
    ctrl = cf.compile_spec(cf.preset("f_Ed"))
    ih = np.array([[0.1], [0.2], [np.nan]])  # broadcasts against 4 gains: shape (3, 4)
    with pytest.raises(NonFiniteInputError, match=r"I_h\[2, 0\]"):
        ctrl.evaluate_batch(ih, np.array([1.0, 5.0, 10.0, 20.0]))
    with pytest.raises(NonFiniteInputError, match=r"G_d\[1\]"):
        ctrl.evaluate_batch([0.5, 0.5, np.inf], [1.0, -np.inf, 3.0])


# --- malformed inputs ------------------------------------------------------------------------


@pytest.mark.parametrize("n_inputs", [1, 2, 3, 4])
def test_wrong_number_of_inputs_is_a_type_error(n_inputs: int) -> None:
    ctrl = cf.compile_spec(gauss_spec(n_inputs))
    for count in (n_inputs - 1, n_inputs + 1):
        args = [1.0] * count
        with pytest.raises(TypeError, match=rf"\b{n_inputs}\b.*\b{count}\b|\b{count}\b.*"
                                            rf"\b{n_inputs}\b|missing"):
            ctrl.evaluate(*args)
        for path in (ctrl.trace, ctrl.evaluate_batch):
            with pytest.raises(TypeError, match=rf"controller 'g' takes {n_inputs} input.*"
                                                rf"x0.*got {count}"):
                path(*args)


@pytest.mark.parametrize("n_inputs", [
    1, 2, 3, 4,
])
def test_wrong_number_of_inputs_message_names_controller_and_inputs(n_inputs: int) -> None:
    ctrl = cf.compile_spec(gauss_spec(n_inputs))
    with pytest.raises(TypeError, match=rf"controller 'g' takes {n_inputs} inputs \(x0"):
        ctrl.evaluate(*([1.0] * (n_inputs + 1)))
    with pytest.raises(TypeError, match=rf"controller 'g' takes {n_inputs} inputs \(x0"):
        ctrl.evaluate(*([1.0] * (n_inputs - 1)))


@pytest.mark.parametrize("n_inputs", [1, 2, 3, 4])
@pytest.mark.parametrize("bad", ["0.5", "a", None, 1 + 2j, [0.5], np.array([0.5]), {"x": 1}],
                         ids=["numeric-str", "str", "None", "complex", "list", "ndarray", "dict"])
def test_non_numeric_scalar_input_is_a_type_error_naming_it(n_inputs: int, bad: object) -> None:
    ctrl = cf.compile_spec(gauss_spec(n_inputs))
    for i in range(n_inputs):
        x: list[object] = [5.0] * n_inputs
        x[i] = bad
        for path in (ctrl.evaluate, ctrl.trace):
            with pytest.raises(TypeError, match=rf"input 'x{i}' must be a number, got "
                                                rf"{type(bad).__name__}"):
                path(*x)


@pytest.mark.parametrize("bad", [["a", "b"], [object()], {"x": 1}], ids=["str", "object", "dict"])
def test_non_numeric_batch_input_is_a_type_error(bad: object) -> None:
    ctrl = cf.compile_spec(cf.preset("f_Ed"))
    with pytest.raises(TypeError, match="must be numeric"):
        ctrl.evaluate_batch(bad, [1.0, 2.0])


def test_none_in_batch_is_a_type_error() -> None:
    ctrl = cf.compile_spec(cf.preset("f_Ed"))
    with pytest.raises(TypeError):
        ctrl.evaluate_batch(None, 1.0)


def test_numeric_strings_in_batch_are_a_type_error() -> None:
    ctrl = cf.compile_spec(cf.preset("f_Ed"))
    with pytest.raises(TypeError):
        ctrl.evaluate_batch(["0.5"], [1.0])


def test_every_real_number_is_accepted_by_every_path() -> None:
    ctrl = cf.compile_spec(cf.preset("f_Ed"))
    assert ctrl.trace(Fraction(1, 2), 1.0).output == ctrl.evaluate(0.5, 1.0)
    assert ctrl.evaluate(Fraction(1, 2), 1.0) == ctrl.evaluate(0.5, 1.0)


def test_numpy_and_integer_scalars_are_accepted() -> None:
    ctrl = cf.compile_spec(cf.preset("f_Ed"))
    ref = ctrl.evaluate(0.5, 3.0)
    for a, b in [(np.float64(0.5), 3), (np.float32(0.5), np.int64(3)), (0.5, np.int32(3))]:
        assert ctrl.evaluate(a, b) == ref
        assert ctrl.trace(a, b).output == ref


# --- batches ---------------------------------------------------------------------------------


def test_batch_broadcasts_like_numpy() -> None:
    ctrl = cf.compile_spec(cf.preset("f_Ed"))
    ih = np.linspace(-0.2, 1.2, 5).reshape(5, 1)
    gd = np.linspace(0.0, 21.0, 7)
    out = ctrl.evaluate_batch(ih, gd)
    assert out.shape == (5, 7)
    for i in range(5):
        for j in range(7):
            assert _close(out[i, j], ctrl.evaluate(float(ih[i, 0]), float(gd[j])))
    # scalar against array, list against scalar, 0-d against 0-d
    row = ctrl.evaluate_batch(0.3, gd)
    assert row.shape == (7,)
    assert np.allclose(row, [ctrl.evaluate(0.3, float(g)) for g in gd], rtol=0, atol=TOL)
    assert ctrl.evaluate_batch([0.3, 0.9], 4.0).shape == (2,)
    zero_d = ctrl.evaluate_batch(0.3, 4.0)
    assert zero_d.shape == ()
    assert _close(float(zero_d), ctrl.evaluate(0.3, 4.0))
    # 3-d
    cube = ctrl.evaluate_batch(np.full((2, 3, 4), 0.7), np.arange(4.0))
    assert cube.shape == (2, 3, 4)
    with pytest.raises(TypeError, match="broadcastable"):
        ctrl.evaluate_batch(np.zeros(3), np.zeros(4))


@pytest.mark.parametrize(("shape_a", "shape_b", "expected"), [
    ((0,), (0,), (0,)), ((0,), (), (0,)), ((2, 0), (0,), (2, 0)), ((0, 3), (1, 3), (0, 3))])
def test_batch_of_nothing_is_empty(shape_a: tuple[int, ...], shape_b: tuple[int, ...],
                                   expected: tuple[int, ...]) -> None:
    ctrl = cf.compile_spec(gap_spec(value=4.0))
    calls: list[object] = []
    ctrl.on_no_fire(calls.append)
    one = cf.compile_spec(cf.preset("f_Eo"))
    out = one.evaluate_batch(np.empty(shape_a), np.empty(shape_b) if shape_b else 1.0)
    assert out.shape == expected
    assert out.dtype == np.float64
    assert ctrl.evaluate_batch(np.empty(0)).shape == (0,)
    assert ctrl.stats.no_fire == 0
    assert calls == []


def test_large_strided_and_typed_batches_match_scalar_path() -> None:
    ctrl = cf.compile_spec(cf.preset("f_Eo"))
    rng = np.random.default_rng(7)
    ih = rng.uniform(-0.5, 1.5, size=(40, 257))  # 10 280 points: many blocks and threads
    de = rng.uniform(-150.0, 150.0, size=(257, 40)).T  # a transposed (non-contiguous) view
    ih_copy, de_copy = ih.copy(), de.copy()
    out = ctrl.evaluate_batch(ih, de)
    assert np.array_equal(ih, ih_copy)
    assert np.array_equal(de, de_copy), "evaluate_batch must not modify its inputs"
    pairs = zip(ih.flat, de.flat, strict=True)
    ref = np.array([ctrl.evaluate(float(a), float(b)) for a, b in pairs])
    assert np.max(np.abs(out.ravel() - ref)) <= TOL * 3.0
    # every other element, read-only, float32 and int inputs
    view = ih[:, ::2]
    view.setflags(write=False)
    assert np.allclose(ctrl.evaluate_batch(view, de[:, ::2]), out[:, ::2], rtol=0, atol=TOL)
    ints = np.arange(-100, 101, 25)
    assert np.allclose(ctrl.evaluate_batch(np.float32(0.5), ints),
                       [ctrl.evaluate(0.5, int(v)) for v in ints], rtol=0, atol=TOL)


# --- clipping --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
def test_inputs_beyond_the_range_give_the_range_end(name: str) -> None:
    spec = cf.preset(name)
    ctrl = cf.compile_spec(spec)
    (a_lo, a_hi), (b_lo, b_hi) = spec.inputs[0].range, spec.inputs[1].range
    b_mid = 0.5 * (b_lo + b_hi)
    a_mid = 0.5 * (a_lo + a_hi)
    cases = [((a_lo - 0.5, b_mid), (a_lo, b_mid)), ((a_hi + 3.0, b_mid), (a_hi, b_mid)),
             ((a_mid, b_lo - 1e9), (a_mid, b_lo)), ((a_mid, b_hi + 1e300), (a_mid, b_hi)),
             ((-1e308, 1e308), (a_lo, b_hi))]
    for beyond, end in cases:
        y_end = ctrl.evaluate(*end)
        assert ctrl.evaluate(*beyond) == y_end
        tr = ctrl.trace(*beyond)
        assert tr.output == y_end
        assert tuple(tr.clipped.values()) == end
        assert tuple(tr.inputs.values()) == beyond
        assert float(ctrl.evaluate_batch(*beyond)) == pytest.approx(y_end, abs=TOL)
    # the output really depends on the input near the end, so clipping is observable
    assert ctrl.evaluate(a_hi, b_mid) != ctrl.evaluate(a_hi - 0.2, b_mid)


def test_linear_consequents_use_the_clipped_input() -> None:
    ctrl = cf.compile_spec(gauss_spec(1))
    # y = (w_lo * -1 + w_hi * (0.1 x)) / (w_lo + w_hi); at x = 1e6 it must use x = 10
    assert ctrl.evaluate(1e6) == ctrl.evaluate(10.0)
    assert ctrl.trace(1e6).rules[1].consequent == pytest.approx(1.0)


# --- no rule fires ---------------------------------------------------------------------------


@pytest.mark.parametrize(("policy", "fallback"), [
    ({"value": 7.5}, 7.5), ({"mode": "constant", "value": -0.25}, -0.25),
    ({"mode": "midrange", "value": 99.0}, 2.0), ({}, 0.0)])
def test_no_fire_gives_the_fallback_counts_and_notifies(policy: dict[str, Any],
                                                         fallback: float) -> None:
    ctrl = cf.compile_spec(gap_spec(**policy))
    assert ctrl.fallback == fallback
    events: list[cf.NoFireEvent] = []
    ctrl.on_no_fire(events.append)
    second: list[int] = []
    ctrl.on_no_fire(lambda e: second.append(e.count))

    assert ctrl.evaluate(1.0) == -1.0  # fires: nothing reported
    assert ctrl.evaluate(9.5) == 1.0
    assert ctrl.stats.no_fire == 0
    assert events == []

    assert ctrl.evaluate(5.0) == fallback
    assert ctrl.stats.no_fire == 1
    assert events == [cf.NoFireEvent("gap", 1, fallback, (5.0,))]

    assert ctrl(2.5) == fallback  # __call__ is evaluate
    assert ctrl.stats.no_fire == 2

    out = ctrl.evaluate_batch(np.array([5.0, 1.0, 3.0, 9.0, 7.999]))
    assert out.tolist() == [fallback, -1.0, fallback, 1.0, fallback]
    assert ctrl.stats.no_fire == 5
    assert events[-1] == cf.NoFireEvent("gap", 3, fallback, None)

    tr = ctrl.trace(6.0)
    assert tr.fired is False
    assert tr.output == fallback
    assert tr.total_activation == 0.0
    assert all(r.activation == 0.0 and r.normalized == 0.0 for r in tr.rules)
    assert ctrl.stats.no_fire == 6
    assert events[-1] == cf.NoFireEvent("gap", 1, fallback, (6.0,))
    assert second == [1, 1, 3, 1]
    assert len(events) == 4

    ctrl.evaluate_batch(np.array([1.0, 9.0]))  # all fire: no report
    assert ctrl.stats.no_fire == 6
    assert len(events) == 4


def test_no_fire_from_zero_weights_negation_and_many_inputs() -> None:
    spec = gauss_spec(4)
    data = spec.model_dump(by_alias=True)
    for r in data["rules"]:
        r["weight"] = 0.0
    data["no_fire"] = {"value": 1.25}
    ctrl = cf.compile_spec(ControllerSpec.model_validate(data))
    assert ctrl.evaluate(1.0, 2.0, 3.0, 4.0) == 1.25
    assert ctrl.trace(1.0, 2.0, 3.0, 4.0).fired is False
    assert ctrl.stats.no_fire == 2
    # NOT of a term that is fully true does not fire (two-input fast path)
    data = gap_spec(value=3.0).model_dump(by_alias=True)
    data["inputs"].append({"name": "z", "range": [0.0, 1.0], "terms": [
        {"name": "all", "mf": {"kind": "trapezoidal", "a": -1.0, "b": 0.0, "c": 1.0,
                               "d": 2.0}}]})
    data["rules"] = [{"if": [{"input": "z", "term": "all", "negated": True}], "then": "pos"}]
    ctrl = cf.compile_spec(ControllerSpec.model_validate(data))
    assert ctrl.evaluate(5.0, 0.5) == 3.0
    assert ctrl.stats.no_fire == 1


# --- properties ------------------------------------------------------------------------------


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_weighted_average_of_constants_stays_within_the_constants(data: st.DataObject) -> None:
    # Normal weights only: subnormal activations lose the property (see the xfail below).
    spec = data.draw(controller_specs(consequents=("constant",),
                                      defuzzifiers=("weighted_average",),
                                      weights=NORMAL_WEIGHTS), label="spec")
    cols = data.draw(points(spec, 1, 30), label="points")
    consts = {t.name: t.consequent.value for t in spec.output.terms}  # type: ignore[union-attr]
    used = [consts[r.then] for r in spec.rules]
    lo, hi = min(used), max(used)
    slack = 1e-12 * max(1.0, abs(lo), abs(hi))  # rounding of sum(w z) / sum(w)
    ctrl = cf.compile_spec(spec)
    out = ctrl.evaluate_batch(*cols)
    for p in range(out.size):
        x = [float(c[p]) for c in cols]
        if ctrl.trace(*x).fired:
            assert lo - slack <= out[p] <= hi + slack, (x, out[p], lo, hi)
        else:
            assert out[p] == spec.fallback_value()


@pytest.mark.parametrize("weight", [5e-324, 2.2250738585e-313, 1e-101])
def test_subnormal_range_weights_are_rejected(weight: float) -> None:
    # A subnormal activation loses the weighted average (weight 5e-324, constant 1.75 gave
    # 2.0), so such weights are refused when the spec is built.
    data = gap_spec().model_dump(by_alias=True)
    data["rules"][0]["weight"] = weight
    with pytest.raises(pydantic.ValidationError, match="too small"):
        ControllerSpec.model_validate(data)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_output_does_not_depend_on_rule_order(data: st.DataObject) -> None:
    spec = data.draw(controller_specs(), label="spec")
    order = data.draw(st.permutations(range(len(spec.rules))), label="order")
    cols = data.draw(points(spec, 1, 20), label="points")
    shuffled = spec.model_copy(update={"rules": [spec.rules[i] for i in order]})
    a = cf.compile_spec(spec).evaluate_batch(*cols)
    b = cf.compile_spec(shuffled).evaluate_batch(*cols)
    assert np.all(np.abs(a - b) <= TOL * np.maximum(1.0, np.abs(a)))


# --- spec validation -------------------------------------------------------------------------


def _f_ed() -> dict[str, Any]:
    return cf.preset("f_Ed").model_dump(by_alias=True)


def _mf(data: dict[str, Any], mf: dict[str, Any], var: int = 1, term: int = 0) -> None:
    data["inputs"][var]["terms"][term]["mf"] = mf


def _set(path: tuple[Any, ...], value: Any) -> Any:
    def edit(data: dict[str, Any]) -> None:
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return edit


GAUSS = ("inputs", 1, "terms", 0, "mf")
BAD_SPECS = {
    "sigma-zero": (_set((*GAUSS, "sigma"), 0.0), "sigma", "greater than 0"),
    "sigma-negative": (_set((*GAUSS, "sigma"), -3.5), "sigma", "greater than 0"),
    "sigma-nan": (_set((*GAUSS, "sigma"), math.nan), "sigma", "finite number"),
    "center-nan": (_set((*GAUSS, "center"), math.nan), "center", "finite number"),
    "center-inf": (_set((*GAUSS, "center"), math.inf), "center", "finite number"),
    "center-false": (_set((*GAUSS, "center"), False), "center", "valid number"),
    "sigma-true": (_set((*GAUSS, "sigma"), True), "sigma", "valid number"),
    "center-string": (_set((*GAUSS, "center"), "1.0"), "center", "valid number"),
    "triangle-a-gt-b": (lambda d: _mf(d, {"kind": "triangular", "a": 5.0, "b": 1.0, "c": 9.0}),
                        "triangular", "a <= b <= c"),
    "triangle-b-gt-c": (lambda d: _mf(d, {"kind": "triangular", "a": 1.0, "b": 9.5, "c": 9.0}),
                        "triangular", "a <= b <= c"),
    "triangle-point": (lambda d: _mf(d, {"kind": "triangular", "a": 2.0, "b": 2.0, "c": 2.0}),
                       "triangular", "a < c"),
    "triangle-nan": (lambda d: _mf(d, {"kind": "triangular", "a": math.nan, "b": 1.0, "c": 2.0}),
                     "triangular", "finite number"),
    "trapezoid-order": (lambda d: _mf(d, {"kind": "trapezoidal", "a": 0.0, "b": 3.0, "c": 2.0,
                                          "d": 4.0}), "trapezoidal", "a <= b <= c <= d"),
    "bell-width-zero": (lambda d: _mf(d, {"kind": "bell", "center": 0.0, "width": 0.0,
                                          "slope": 1.0}), "width", "greater than 0"),
    "gaussian2-sigma": (lambda d: _mf(d, {"kind": "gaussian2", "left_center": 0.0,
                                          "left_sigma": -1.0, "right_center": 1.0,
                                          "right_sigma": 1.0}), "left_sigma", "greater than 0"),
    "sigmoid-bool": (lambda d: _mf(d, {"kind": "sigmoid", "center": 0.0, "slope": True}),
                     "slope", "valid number"),
    "piecewise-x-order": (lambda d: _mf(d, {"kind": "piecewise",
                                            "points": [[0.0, 0.0], [2.0, 1.0], [1.0, 0.0]]}),
                          "piecewise", "strictly increasing x"),
    "piecewise-y-range": (lambda d: _mf(d, {"kind": "piecewise",
                                            "points": [[0.0, 0.0], [2.0, 1.5]]}),
                          "piecewise", "outside [0, 1]"),
    "piecewise-one-point": (lambda d: _mf(d, {"kind": "piecewise", "points": [[0.0, 1.0]]}),
                            "points", "at least 2"),
    "piecewise-bool": (lambda d: _mf(d, {"kind": "piecewise",
                                         "points": [[False, 0.0], [1.0, 1.0]]}),
                       "points", "valid number"),
    "unknown-kind": (lambda d: _mf(d, {"kind": "cauchy", "center": 0.0}), "mf", "cauchy"),
    "misspelled-param": (lambda d: _mf(d, {"kind": "gaussian", "centre": 0.0, "sigma": 1.0}),
                         "centre", "Extra inputs"),
    "input-range-equal": (_set(("inputs", 0, "range"), [1.0, 1.0]), "range", "min < max"),
    "input-range-reversed": (_set(("inputs", 1, "range"), [20.0, 1.0]), "range", "min < max"),
    "input-range-bool": (_set(("inputs", 0, "range"), [False, True]), "range", "valid number"),
    "input-range-nan": (_set(("inputs", 0, "range"), [0.0, math.nan]), "range", "finite"),
    "output-range-reversed": (_set(("output", "range"), [3.0, -3.0]), "range", "min < max"),
    "duplicate-input-term": (_set(("inputs", 1, "terms", 1, "name"), "resistant"),
                             "inputs", "two terms named 'resistant'"),
    "duplicate-output-term": (_set(("output", "terms", 1, "name"), "decrease"),
                              "output", "two terms named 'decrease'"),
    "duplicate-input": (_set(("inputs", 1, "name"), "I_h"), "two inputs", "'I_h'"),
    "output-named-like-input": (_set(("output", "name"), "G_d"), "output", "'G_d'"),
    "bad-name": (_set(("inputs", 0, "name"), "1 h"), "name", "pattern"),
    "weight-above-one": (_set(("rules", 0, "weight"), 1.5), "weight", "less than or equal to 1"),
    "weight-negative": (_set(("rules", 0, "weight"), -0.1), "weight",
                        "greater than or equal to 0"),
    "weight-nan": (_set(("rules", 0, "weight"), math.nan), "weight", "finite"),
    "weight-true": (_set(("rules", 0, "weight"), True), "weight", "valid number"),
    "negated-string": (_set(("rules", 0, "if", 0, "negated"), "yes"), "negated", "valid boolean"),
    "negated-int": (_set(("rules", 0, "if", 0, "negated"), 1), "negated", "valid boolean"),
    "constant-false": (_set(("output", "terms", 0, "consequent", "value"), False), "value",
                       "valid number"),
    "constant-nan": (_set(("output", "terms", 0, "consequent", "value"), math.nan), "value",
                     "finite"),
    "coefficient-bool": (_set(("output", "terms", 0, "consequent"),
                              {"kind": "linear", "coefficients": [True, 0.0]}),
                         "coefficients", "valid number"),
    "no-fire-bool": (_set(("no_fire",), {"value": False}), "value", "valid number"),
    "no-rules": (_set(("rules",), []), "rules", "at least 1"),
    "empty-antecedent": (_set(("rules", 0, "if"), []), "if", "at least 1"),
    "unknown-and-method": (_set(("and_method",), "lukasiewicz"), "and_method", "product"),
}


@pytest.mark.parametrize("case", list(BAD_SPECS), ids=list(BAD_SPECS))
def test_spec_validation_rejects_bad_parameters(case: str) -> None:
    edit, where, why = BAD_SPECS[case]
    data = _f_ed()
    ControllerSpec.model_validate(copy.deepcopy(data))  # the base is valid
    edit(data)
    with pytest.raises(pydantic.ValidationError) as exc:
        ControllerSpec.model_validate(data)
    text = str(exc.value)
    assert where in text, text
    assert why in text, text
    # the JSON route rejects it the same way (NaN and infinity have no JSON form)
    if "nan" not in case and "inf" not in case:
        with pytest.raises(pydantic.ValidationError):
            ControllerSpec.model_validate_json(json.dumps(data))


def test_validation_errors_are_value_errors_and_point_at_the_field() -> None:
    data = _f_ed()
    data["inputs"][1]["terms"][2]["mf"]["sigma"] = 0.0
    with pytest.raises(ValueError, match=r"inputs\.1\.terms\.2\.mf\.gaussian\.sigma"):
        ControllerSpec.model_validate(data)


# --- dangling references ---------------------------------------------------------------------


def _dangling(edit: Any) -> ControllerSpec:
    data = _f_ed()
    edit(data)
    return ControllerSpec.model_validate(data)  # the model alone accepts it


@pytest.mark.parametrize(("edit", "pattern"), [
    (_set(("rules", 1, "if", 0, "input"), "I_x"),
     r"rule 2 uses an input called 'I_x'.*I_h, G_d"),
    (_set(("rules", 3, "if", 1, "term"), "sturdy"),
     r"rule 4 says G_d is 'sturdy'.*resistant, normal, sensitive"),
    (_set(("rules", 5, "then"), "explode"),
     r"rule 6 concludes delta is 'explode'.*decrease"),
    (_set(("rules", 0, "if", 0, "term"), "resistant"),  # a term of another input
     r"rule 1 says I_h is 'resistant'.*still, movement"),
], ids=["input", "term", "output-term", "term-of-other-input"])
def test_dangling_references_raise_spec_error_naming_the_rule(edit: Any, pattern: str) -> None:
    spec = _dangling(edit)
    with pytest.raises(SpecError, match=pattern) as exc:
        cf.compile_spec(spec)
    assert "'f_Ed'" in str(exc.value)
    assert isinstance(exc.value, ValueError)


def test_every_dangling_reference_is_reported_at_once() -> None:
    def edit(d: dict[str, Any]) -> None:
        d["rules"][1]["if"][0]["input"] = "I_x"
        d["rules"][4]["then"] = "explode"
    with pytest.raises(SpecError, match=r"rule 2 .*rule 5 "):
        cf.compile_spec(_dangling(edit))


@pytest.mark.parametrize("n_coefficients", [1, 3])
def test_linear_consequent_with_wrong_arity_is_a_spec_error(n_coefficients: int) -> None:
    # The problem lives in the output term (used by rules 1 and 2), and the message names it.
    spec = _dangling(_set(("output", "terms", 4, "consequent"),
                          {"kind": "linear", "coefficients": [0.5] * n_coefficients}))
    with pytest.raises(SpecError, match=rf"output term 'increase' has {n_coefficients} "
                                        r"coefficients but the controller has 2 inputs"):
        cf.compile_spec(spec)


# --- the paper's presets ---------------------------------------------------------------------

TABLE_I = {  # f_Ed(I_h, G_d), paper Table I
    ("movement", "resistant"): "increase", ("movement", "normal"): "increase",
    ("movement", "sensitive"): "small_increase",
    ("still", "resistant"): "no_change", ("still", "normal"): "small_decrease",
    ("still", "sensitive"): "decrease",
}
TABLE_II = {  # f_Eo(I_h, dE), paper Table II
    ("movement", "dominant"): "no_change", ("movement", "co_contraction"): "small_decrease",
    ("movement", "opposing"): "decrease",
    ("still", "dominant"): "no_change", ("still", "co_contraction"): "decrease",
    ("still", "opposing"): "decrease",
}
DESIGN_MFS = {  # DESIGN.md, "The tuner": (range, {term: (center, sigma)})
    "I_h": ((0.0, 1.0), {"still": (0.0, 0.3), "movement": (1.0, 0.3)}),
    "G_d": ((1.0, 20.0), {"resistant": (1.0, 3.5), "normal": (10.0, 3.5),
                          "sensitive": (20.0, 3.5)}),
    "dE": ((-100.0, 100.0), {"opposing": (-100.0, 35.0), "co_contraction": (0.0, 35.0),
                             "dominant": (100.0, 35.0)}),
}
DESIGN_DELTA = {"decrease": -3.0, "small_decrease": -1.5, "no_change": 0.0,
                "small_increase": 1.5, "increase": 3.0}


@pytest.mark.parametrize(("name", "second", "table"), [
    ("f_Ed", "G_d", TABLE_I), ("f_Eo", "dE", TABLE_II)])
def test_presets_are_the_papers_rule_tables(name: str, second: str,
                                            table: dict[tuple[str, str], str]) -> None:
    spec = cf.preset(name)
    assert spec.name == name
    assert spec.input_names == ["I_h", second]
    got: dict[tuple[str, str], str] = {}
    for rule in spec.rules:
        assert rule.connective == "and"
        assert rule.weight == 1.0
        assert [c.input for c in rule.when] == ["I_h", second]
        assert not any(c.negated for c in rule.when)
        key = (rule.when[0].term, rule.when[1].term)
        assert key not in got, f"duplicate rule for {key}"
        got[key] = rule.then
    assert got == table


@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
def test_presets_use_the_design_defaults(name: str) -> None:
    spec = cf.preset(name)
    assert (spec.and_method, spec.defuzzifier) == ("product", "weighted_average")
    for var in spec.inputs:
        rng, terms = DESIGN_MFS[var.name]
        assert var.range == rng
        assert {t.name: (t.mf.kind, t.mf.params()) for t in var.terms} == {
            n: ("gaussian", list(cs)) for n, cs in terms.items()}
    assert spec.output.name == "delta"
    assert spec.output.range == (-3.0, 3.0)
    assert {t.name: (t.consequent.kind, t.consequent.value)  # type: ignore[union-attr]
            for t in spec.output.terms} == {n: ("constant", v) for n, v in DESIGN_DELTA.items()}


def test_presets_behave_like_the_tables_at_the_corners() -> None:
    ed = cf.compile_spec(cf.preset("f_Ed"))
    assert ed.evaluate(1.0, 1.0) > 2.9  # movement, resistant: increase
    assert ed.evaluate(0.0, 20.0) < -2.9  # still, sensitive: decrease
    assert abs(ed.evaluate(0.0, 1.0)) < 0.1  # still, resistant: no change
    eo = cf.compile_spec(cf.preset("f_Eo"))
    assert eo.evaluate(1.0, -100.0) < -2.9  # movement, opposing: decrease
    assert abs(eo.evaluate(0.0, 100.0)) < 0.1  # still, dominant: no change
    with pytest.raises(KeyError, match="f_Ed, f_Eo"):
        cf.preset("f_X")


# --- JSON round trip -------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
def test_preset_json_round_trip(name: str) -> None:
    spec = cf.preset(name)
    text = spec.model_dump_json()
    assert '"if"' in text
    back = ControllerSpec.model_validate_json(text)
    assert back == spec
    assert back.model_dump_json() == text
    grid = np.linspace(-0.1, 1.1, 13), np.linspace(-120.0, 120.0, 13)
    assert np.array_equal(cf.compile_spec(back).evaluate_batch(*grid),
                          cf.compile_spec(spec).evaluate_batch(*grid))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=controller_specs(max_inputs=4))
def test_random_spec_json_round_trip(spec: ControllerSpec) -> None:
    back = ControllerSpec.model_validate_json(spec.model_dump_json())
    assert back == spec
    a, b = cf.compile_spec(spec), cf.compile_spec(back)
    assert np.array_equal(a.I, b.I)
    assert np.array_equal(a.F, b.F)


# --- numerical trouble -----------------------------------------------------------------------


def _overflow_spec(n_inputs: int) -> ControllerSpec:
    data = gauss_spec(n_inputs).model_dump(by_alias=True)
    for t in data["output"]["terms"][1:]:
        t["consequent"]["coefficients"] = [1e308] * n_inputs
    return ControllerSpec.model_validate(data)


@pytest.mark.parametrize("n_inputs", [1, 4])
def test_overflowing_output_in_batch_is_a_numerical_error(n_inputs: int) -> None:
    ctrl = cf.compile_spec(_overflow_spec(n_inputs))
    with pytest.raises(NumericalError, match="non-finite output"):
        ctrl.evaluate_batch(*([10.0] * n_inputs))


@pytest.mark.parametrize("n_inputs", [1, 4])
@pytest.mark.parametrize("path", ["evaluate", "trace"])
def test_overflowing_output_is_a_numerical_error_in_every_path(n_inputs: int, path: str) -> None:
    ctrl = cf.compile_spec(_overflow_spec(n_inputs))
    with pytest.raises(NumericalError):
        getattr(ctrl, path)(*([10.0] * n_inputs))


@pytest.mark.parametrize("sigma", [1e-200, 1.4e-162, 1e-151])
def test_underflowing_sigma_is_rejected_by_validation(sigma: float) -> None:
    # 2*sigma**2 would underflow to 0 and divide by zero in the kernels.
    data = gauss_spec(1).model_dump(by_alias=True)
    data["inputs"][0]["terms"][0]["mf"]["sigma"] = sigma
    with pytest.raises(pydantic.ValidationError, match="too small"):
        ControllerSpec.model_validate(data)


# --- threads ---------------------------------------------------------------------------------


def test_concurrent_batches_from_four_threads_are_correct() -> None:
    ed = cf.compile_spec(cf.preset("f_Ed"))
    eo = cf.compile_spec(cf.preset("f_Eo"))
    gap = cf.compile_spec(gap_spec(value=5.0))
    rng = np.random.default_rng(11)
    ih = rng.uniform(-0.1, 1.1, 20_000)
    gd = rng.uniform(0.0, 21.0, 20_000)
    de = rng.uniform(-120.0, 120.0, 20_000)
    xs = rng.uniform(-1.0, 11.0, 20_000)
    jobs = [
        (ed, (ih, gd)), (eo, (ih, de)), (ed, (ih[::-1], gd)), (gap, (xs,)),
    ]
    expected = [ctrl.evaluate_batch(*args) for ctrl, args in jobs]
    c = np.clip(xs, 0.0, 10.0)  # the triangles are 0 at their feet, 0 and 10 included
    misses = ~(((c > 0.0) & (c < 2.0)) | ((c > 8.0) & (c < 10.0)))
    gap_misses = int(np.count_nonzero(misses))
    assert gap.stats.no_fire == gap_misses > 0
    rounds = 8
    barrier = threading.Barrier(len(jobs))
    failures: list[str] = []

    def work(k: int) -> None:
        ctrl, args = jobs[k]
        barrier.wait()
        for r in range(rounds):
            out = ctrl.evaluate_batch(*args)
            if not np.array_equal(out, expected[k]):
                failures.append(f"job {k} round {r}: {np.count_nonzero(out != expected[k])} "
                                "points differ")
            # scalar calls interleaved with the other threads' batches
            p = (r * 997) % len(args[0])
            y = ctrl.evaluate(*(float(a[p]) for a in args))
            if abs(y - expected[k][p]) > TOL * max(1.0, abs(y)):
                failures.append(f"job {k} round {r}: scalar {y} != {expected[k][p]}")

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads)
    assert failures == []
    # every no-fire point of every round was counted exactly once
    assert gap.stats.no_fire == gap_misses * (1 + rounds) + sum(
        1 for r in range(rounds) if misses[(r * 997) % len(xs)])
