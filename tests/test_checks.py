"""Rule-base checks: the presets pass, and each kind of mistake is found and located."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
from conftest import gauss_input, levels_output, rule, triangle_spec
from hypothesis import HealthCheck, given, settings
from strategies import controller_specs

import core_fuzzy as cf
from core_fuzzy import checks
from core_fuzzy import kernels as K
from core_fuzzy.checks import NO_FIRE_LEVEL, check, check_json, completeness, has_errors
from core_fuzzy.engine import pack
from core_fuzzy.membership import Gaussian, Triangular
from core_fuzzy.spec import ControllerSpec
from core_fuzzy.variables import InputVariable, Term

LEVELS = {"dec": -3.0, "sdec": -1.5, "zero": 0.0, "sinc": 1.5, "inc": 3.0}


def grid_spec(table: dict[tuple[str, str], str], **kw: object) -> ControllerSpec:
    a = gauss_input("a", (0.0, 1.0), {"lo": 0.0, "hi": 1.0}, 0.3)
    b = gauss_input("b", (0.0, 10.0), {"s": 0.0, "m": 5.0, "l": 10.0}, 2.0)
    rules = [rule(out, a=ta, b=tb) for (ta, tb), out in table.items()]
    return ControllerSpec(name="g", inputs=[a, b], output=levels_output(LEVELS),
                          rules=rules, **kw)


SMOOTH = {("lo", "s"): "zero", ("lo", "m"): "sdec", ("lo", "l"): "dec",
          ("hi", "s"): "sinc", ("hi", "m"): "zero", ("hi", "l"): "sdec"}


def by_check(findings: list[cf.Finding], name: str) -> list[cf.Finding]:
    return [f for f in findings if f.check == name]


@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
def test_presets_have_no_errors(name: str) -> None:
    findings = check(cf.preset(name))
    assert not has_errors(findings), [str(f) for f in findings]
    assert not by_check(findings, "completeness")
    assert not by_check(findings, "consistency")


def test_preset_continuity_warnings_are_the_intention_jumps_of_table_i() -> None:
    # Table I flips from decreasing to increasing as I_h goes from still to movement: each
    # column jumps over at least one output term. We report that rather than hide it.
    cont = by_check(check(cf.preset("f_Ed")), "continuity")
    assert {f.variable for f in cont} == {"I_h"}
    assert len(cont) == 3
    assert all(f.severity == "warning" for f in cont)


def test_preset_f_eo_warnings() -> None:
    findings = check(cf.preset("f_Eo"))
    assert sorted(f.term for f in by_check(findings, "unused-term")) == ["increase",
                                                                        "small_increase"]
    cont = by_check(findings, "continuity")
    assert len(cont) == 1 and cont[0].variable == "dE"
    assert "co_contraction" in cont[0].message and "dominant" in cont[0].message


def test_smooth_full_table_is_clean() -> None:
    findings = check(grid_spec(SMOOTH))
    assert [f for f in findings if f.check != "unused-term"] == []


def test_contradicting_rules_are_an_error_naming_both() -> None:
    spec = grid_spec(SMOOTH)
    spec = spec.model_copy(update={"rules": [*spec.rules, rule("inc", b="m", a="lo")]})
    findings = by_check(check(spec), "consistency")
    assert len(findings) == 1
    f = findings[0]
    assert f.severity == "error" and f.rule == 7
    assert "rules 2 and 7" in f.message and "'sdec'" in f.message and "'inc'" in f.message


def test_duplicate_rule_is_a_warning() -> None:
    spec = grid_spec(SMOOTH)
    spec = spec.model_copy(update={"rules": [*spec.rules, rule("sdec", a="lo", b="m")]})
    dup = by_check(check(spec), "duplicate")
    assert len(dup) == 1 and dup[0].severity == "warning" and dup[0].rule == 7


def test_general_rule_overlapping_a_specific_one_is_flagged() -> None:
    spec = grid_spec(SMOOTH)
    spec = spec.model_copy(update={"rules": [*spec.rules, rule("inc", a="hi")]})
    overlap = by_check(check(spec), "overlap")
    assert overlap and all(f.severity == "warning" for f in overlap)
    assert any("rule 7 applies whenever rule 4" in f.message for f in overlap)


def test_jump_in_table_is_a_continuity_warning() -> None:
    table = dict(SMOOTH)
    table[("lo", "m")] = "inc"  # zero -> inc -> dec along b
    cont = by_check(check(grid_spec(table)), "continuity")
    assert cont and all(f.severity == "warning" and f.variable in {"a", "b"} for f in cont)
    assert any("skipping 'sinc'" in f.message for f in cont)


def test_gap_between_triangles_is_an_incompleteness_error_at_the_gap() -> None:
    findings = by_check(check(triangle_spec(gap=True)), "completeness")
    assert len(findings) == 1 and findings[0].severity == "error"
    x = float(findings[0].message.split("x=")[1].split(" ")[0])
    assert 4.0 <= x <= 6.0  # both triangles are 0 on the closed gap
    assert not by_check(check(triangle_spec(gap=False)), "completeness")


def test_missing_corner_rule_gives_weak_coverage_warning() -> None:
    table = {k: v for k, v in SMOOTH.items() if k != ("hi", "l")}
    findings = by_check(check(grid_spec(table)), "completeness")
    assert len(findings) == 1 and findings[0].severity == "warning"
    # Worst where neither the far rule (lo, l) nor (hi, m) reaches: a ~ 0.78, b = 10, where
    # max(mu_lo(a), mu_hi(a) * mu_m(10)) is smallest (~0.0336).
    msg = findings[0].message
    assert "b=10 " in msg
    a = float(msg.split("a=")[1].split(",")[0])
    assert 0.7 < a < 0.86
    assert "0.033" in msg
    # A looser epsilon accepts the same table.
    assert not completeness(grid_spec(table), epsilon=1e-3)


def test_narrow_gap_is_found_by_refinement() -> None:
    # Two trapezoids on [0, 100] leaving a gap only 0.02 wide: coarser than the first grid.
    from core_fuzzy.membership import Trapezoidal

    x = InputVariable(name="x", range=(0.0, 100.0), terms=[
        Term(name="low", mf=Trapezoidal(a=-1, b=0, c=40.0, d=40.01)),
        Term(name="high", mf=Trapezoidal(a=40.03, b=40.04, c=100, d=101))])
    spec = ControllerSpec(name="n", inputs=[x], output=levels_output({"d": -1.0, "u": 1.0}),
                          rules=[rule("d", x="low"), rule("u", x="high")])
    found = by_check(check(spec), "completeness")
    assert found and found[0].severity == "error"


def test_unknown_term_is_reported_not_raised() -> None:
    spec = grid_spec(SMOOTH)
    spec = spec.model_copy(update={"rules": [*spec.rules, rule("zero", a="middle")]})
    findings = check(spec)
    assert has_errors(findings)
    f = by_check(findings, "unknown-term")[0]
    assert f.rule == 7 and f.term == "middle" and "lo, hi" in f.message
    with pytest.raises(cf.SpecError, match="middle"):
        cf.compile_spec(spec)


def test_unknown_output_term_and_input() -> None:
    spec = grid_spec(SMOOTH)
    spec = spec.model_copy(update={"rules": [rule("huge", a="lo"), rule("zero", c="lo")]})
    checks = {f.check for f in check(spec)}
    assert {"unknown-term", "unknown-input"} <= checks


def test_constant_outside_output_range_is_an_error() -> None:
    spec = grid_spec(SMOOTH)
    out = levels_output({**LEVELS, "inc": 4.5})
    findings = by_check(check(spec.model_copy(update={"output": out})), "output-range")
    assert len(findings) == 1 and findings[0].severity == "error" and findings[0].term == "inc"


def test_unused_input_and_term_and_zero_weight() -> None:
    table = {k: v for k, v in SMOOTH.items() if k[1] != "l"}
    spec = grid_spec(table)
    c = gauss_input("c", (0.0, 1.0), {"x": 0.0}, 1.0)
    zero = rule("zero", a="lo").model_copy(update={"weight": 0.0})
    spec = spec.model_copy(update={"inputs": [*spec.inputs, c], "rules": [*spec.rules, zero]})
    findings = check(spec)
    assert any(f.check == "unused-input" and f.variable == "c" for f in findings)
    assert any(f.check == "unused-term" and f.variable == "b" and f.term == "l"
               for f in findings)
    assert any(f.check == "zero-weight" and f.rule == 5 for f in findings)


def test_terms_out_of_order_and_unreachable() -> None:
    x = InputVariable(name="x", range=(0.0, 10.0), terms=[
        Term(name="high", mf=Gaussian(center=10.0, sigma=2.0)),
        Term(name="low", mf=Gaussian(center=0.0, sigma=2.0)),
        Term(name="far", mf=Triangular(a=20.0, b=25.0, c=30.0))])
    spec = ControllerSpec(name="o", inputs=[x], output=levels_output({"d": -1.0, "u": 1.0}),
                          rules=[rule("u", x="high"), rule("d", x="low"), rule("u", x="far")])
    findings = check(spec)
    assert any(f.check == "term-order" and "low, high, far" in f.message for f in findings)
    assert any(f.check == "unreachable-term" and f.term == "far" for f in findings)


def test_negated_clauses_count_for_completeness() -> None:
    x = InputVariable(name="x", range=(0.0, 10.0), terms=[
        Term(name="low", mf=Triangular(a=0.0, b=0.0, c=4.0))])
    spec = ControllerSpec(name="neg", inputs=[x], output=levels_output({"d": -1.0, "u": 1.0}),
                          rules=[rule("d", x="low"), rule("u", x="~low")])
    assert not by_check(check(spec), "completeness")


def test_findings_are_sorted_errors_first_and_render() -> None:
    spec = grid_spec(SMOOTH)
    spec = spec.model_copy(update={"rules": [*spec.rules, rule("inc", b="m", a="lo"),
                                             rule("sdec", a="lo", b="m")]})
    findings = check(spec)
    sev = [f.severity for f in findings]
    assert sev == sorted(sev, key=lambda s: s != "error")
    assert str(findings[0]).startswith("error: consistency [rule 7]")


def test_bad_epsilon_rejected() -> None:
    with pytest.raises(ValueError, match="epsilon"):
        check(cf.preset("f_Ed"), epsilon=0.0)


def test_no_fire_level_is_below_any_gaussian_coverage() -> None:
    assert NO_FIRE_LEVEL < 1e-6


# --- the compiled completeness search computes what the point-by-point one did -------------


def _as_bits(values: object) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).view(np.int64)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(controller_specs(max_inputs=4, max_rules=16))
def test_the_grid_kernel_is_the_traced_inference_point_by_point(spec: ControllerSpec) -> None:
    """The grid kernel computes each membership once per axis value; the activations are
    bit for bit the inference kernel's at every point of the grid (as ``act.max()``)."""
    ints, floats = pack(spec)
    axes = checks._axis_candidates(spec, 5)
    best, shape = checks._grid_best(ints, floats, axes)
    grid = np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(axes), -1)
    xc, mu = np.empty(len(axes)), np.empty(int(ints[K.H_NTERM]))
    act, z = np.empty(int(ints[K.H_NRULE])), np.empty(int(ints[K.H_NRULE]))
    expected = np.empty(grid.shape[1])
    for p in range(grid.shape[1]):
        K.trace_point(ints, floats, np.ascontiguousarray(grid[:, p]), xc, mu, act, z)
        expected[p] = act.max()
    assert shape == tuple(len(a) for a in axes)
    assert np.array_equal(_as_bits(best), _as_bits(expected))


@pytest.mark.parametrize(("start", "stop", "lo", "hi"), [
    (0.2, 0.4, 0.0, 1.0), (-0.1, 0.1, 0.0, 1.0), (0.9, 1.1, 0.0, 1.0), (3.0, 3.0, 1.0, 20.0),
    (1.0, 1.0 + 5e-324, 0.0, 2.0), (-1e-310, 1e-310, -1.0, 1.0), (7.1, 7.3, 7.2, 7.25),
    (-100.0, -100.0 + 1e-13, -100.0, 100.0), (0.1, 0.7, 0.3, 0.3)])
@pytest.mark.parametrize("n", [2, 5, 9])
def test_the_compiled_linspace_rounds_as_numpy(start: float, stop: float, lo: float,
                                                hi: float, n: int) -> None:
    out = np.empty(n)
    checks._linspace_clipped(start, stop, n, lo, hi, out)
    assert np.array_equal(_as_bits(out), _as_bits(np.clip(np.linspace(start, stop, n), lo, hi)))


def test_check_json_is_check_of_the_spec() -> None:
    for spec in (cf.presets.f_Ed(), cf.presets.f_Eo(), triangle_spec(gap=True)):
        assert check_json(spec.model_dump_json()) == check(spec)
    with pytest.raises(pydantic.ValidationError):
        check_json('{"name": "x"}')
    with pytest.raises(ValueError, match="epsilon"):
        check_json(cf.presets.f_Ed().model_dump_json(), epsilon=0.0)
