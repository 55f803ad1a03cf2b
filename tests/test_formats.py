"""Interchange formats: round trips, real-world files, fuzzylite cross-checks and errors."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import fuzzylite as fl
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import core_fuzzy
from core_fuzzy import ControllerSpec, FormatError, compile_spec
from core_fuzzy import formats as F
from core_fuzzy.formats import fcl, fis, fll, jsonspec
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
from core_fuzzy.spec import NoFirePolicy
from core_fuzzy.variables import (
    Constant,
    InputVariable,
    Linear,
    OutputTerm,
    OutputVariable,
    Term,
)

DATA = Path(__file__).parent / "data" / "formats"
EXTS = [".fis", ".fcl", ".fll", ".json"]


# --- helpers --------------------------------------------------------------------------------


def grid(spec: ControllerSpec, n: int = 13, margin: float = 0.0) -> list[np.ndarray]:
    """A grid over the input ranges (widened by ``margin`` of each range on both sides)."""
    axes = []
    for v in spec.inputs:
        lo, hi = v.range
        w = hi - lo
        axes.append(np.linspace(lo - margin * w, hi + margin * w, n))
    return [a.ravel() for a in np.meshgrid(*axes, indexing="ij")]


def outputs(spec: ControllerSpec, pts: list[np.ndarray]) -> np.ndarray:
    return compile_spec(spec).evaluate_batch(*pts)


def assert_same_eval(a: ControllerSpec, b: ControllerSpec, n: int = 13) -> None:
    pts = grid(a, n, margin=0.1)
    np.testing.assert_allclose(outputs(b, pts), outputs(a, pts), rtol=1e-12, atol=1e-12)


def normalized(spec: ControllerSpec, fmt: str) -> ControllerSpec:
    """What a spec becomes after a write and read in ``fmt``, where the format loses nothing
    that matters: the differences are documented in each format module."""
    d = spec.model_dump(by_alias=True)
    for r in d["rules"]:
        if len(r["if"]) == 1 and fmt in (".fcl", ".fll"):
            r["connective"] = "and"  # a one-clause rule has no connective in FCL/FLL
    if fmt == ".fis":
        d["description"] = ""
        d["output"]["description"] = ""
        for v in d["inputs"]:
            v["description"] = ""
        d["no_fire"] = {"mode": "midrange", "value": 0.0}
        order = {v["name"]: i for i, v in enumerate(d["inputs"])}
        for r in d["rules"]:
            r["if"].sort(key=lambda c: order[c["input"]])
    elif fmt == ".fcl":
        d["description"] = ""
        d["output"]["description"] = ""
        for v in d["inputs"]:
            v["description"] = ""
    if fmt in (".fcl", ".fll"):
        d["no_fire"] = {"mode": "constant", "value": spec.fallback_value()}
    return ControllerSpec.model_validate(d)


def round_trip(spec: ControllerSpec, fmt: str) -> ControllerSpec:
    return F.loads(F.dumps(spec, fmt), fmt, source=f"round{fmt}")


def raises_at(text: str, fmt: str, line: int | None, *needles: str) -> FormatError:
    with pytest.raises(FormatError) as info:
        F.loads(text, fmt, source=f"bad{fmt}")
    err = info.value
    msg = str(err)
    assert err.line == line, msg
    if line is not None:
        assert f"line {line}:" in msg
    for n in needles:
        assert n.lower() in msg.lower(), (n, msg)
    assert err.source == f"bad{fmt}"
    return err


def line_of(text: str, fragment: str) -> int:
    for no, line in enumerate(text.splitlines(), start=1):
        if fragment in line:
            return no
    raise AssertionError(fragment)


def mf(name: str, m: Any) -> Term:
    return Term(name=name, mf=m)


def rule(*clauses: tuple[str, str, bool], then: str, conn: str = "and",
         weight: float = 1.0) -> Rule:
    return Rule(when=[Clause(input=i, term=t, negated=n) for i, t, n in clauses],
                connective=conn, then=then, weight=weight)


def rich_spec(*, linear: bool = True, fis_piecewise: bool = False, and_method: str = "min",
              or_method: str = "probor", defuzzifier: str = "weighted_average",
              no_fire: NoFirePolicy | None = None) -> ControllerSpec:
    """Every MF kind, NOT, don't care, OR, weights and (optionally) linear consequents."""
    pw1 = ([(-1.0, 0.0), (0.5, 1.0), (2.0, 0.0)] if fis_piecewise
           else [(-1.0, 0.0), (0.0, 0.75), (0.5, 1.0), (2.0, 0.2)])
    pw2 = [(0.1, 1.0), (0.9, 0.0)]
    x = InputVariable(name="x", range=(-2.0, 2.0), description="first input",
                      terms=[mf("g", Gaussian(center=-1.0, sigma=0.7)),
                             mf("tri", Triangular(a=-2.0, b=-0.5, c=1.0)),
                             mf("trap", Trapezoidal(a=-0.5, b=0.25, c=1.0, d=2.0)),
                             mf("pw", PiecewiseLinear(points=pw1))])
    y = InputVariable(name="y", range=(0.0, 1.0),
                      terms=[mf("bell", Bell(center=0.5, width=0.2, slope=2.5)),
                             mf("sig", Sigmoid(center=0.3, slope=-12.0)),
                             mf("g2", Gaussian2(left_center=0.2, left_sigma=0.1,
                                                right_center=0.6, right_sigma=0.25)),
                             mf("ramp", PiecewiseLinear(points=pw2))])
    z = InputVariable(name="z", range=(10.0, 30.0),
                      terms=[mf("cold", Gaussian(center=10.0, sigma=5.0)),
                             mf("warm", Trapezoidal(a=15.0, b=20.0, c=25.0, d=30.0))])
    outs = [OutputTerm(name="low", consequent=Constant(value=-2.5)),
            OutputTerm(name="mid", consequent=Constant(value=0.1)),
            OutputTerm(name="high", consequent=Constant(value=3.0))]
    if linear:
        outs.append(OutputTerm(name="slope", consequent=Linear(
            coefficients=[0.5, -1.25, 0.03125], constant=0.3)))
    rules = [
        rule(("x", "g", False), ("y", "bell", True), then="low"),
        rule(("x", "tri", False), ("z", "cold", False), then="mid", conn="or", weight=0.7),
        rule(("y", "sig", False), then="high", weight=0.5),
        rule(("x", "trap", True), ("y", "g2", False), ("z", "warm", True), then="mid"),
        rule(("x", "pw", False), ("y", "ramp", True), then="low", conn="or", weight=0.25),
        rule(("x", "g", True), ("z", "warm", False), then="slope" if linear else "high"),
        rule(("y", "ramp", False), then="high", conn="or"),
    ]
    return ControllerSpec(
        name="rich", description="hand-made: every construct", inputs=[x, y, z],
        output=OutputVariable(name="out", range=(-3.0, 3.0), description="the output",
                              terms=outs),
        rules=rules, and_method=and_method, or_method=or_method, defuzzifier=defuzzifier,
        no_fire=no_fire or NoFirePolicy(mode="constant", value=-0.125))


def gauss(x: float, c: float, s: float) -> float:
    return math.exp(-((x - c) ** 2) / (2 * s * s))


def trap(x: float, a: float, b: float, c: float, d: float) -> float:
    if x < a or x > d:
        return 0.0
    if b <= x <= c:
        return 1.0
    return (x - a) / (b - a) if x < b else (d - x) / (d - c)


def probor(a: float, b: float) -> float:
    return a + b - a * b


def fl_outputs(engine: fl.Engine, pts: list[np.ndarray]) -> np.ndarray:
    for var, col in zip(engine.input_variables, pts, strict=True):
        var.value = np.asarray(col, dtype=float)
    engine.process()
    return np.asarray(engine.output_variables[0].value, dtype=float)


def fl_engine(fll_text: str) -> fl.Engine:
    return fl.FllImporter().from_string(fll_text)


# --- common API -----------------------------------------------------------------------------


def test_formats_table_and_dispatch() -> None:
    assert set(F.FORMATS) == set(EXTS)
    assert F.FORMATS[".fis"] is fis
    assert F.FORMATS[".fcl"] is fcl
    assert F.FORMATS[".fll"] is fll
    assert F.FORMATS[".json"] is jsonspec
    spec = core_fuzzy.preset("f_Ed")
    for ext in EXTS:
        assert F.dumps(spec, ext) == F.dumps(spec, ext.lstrip(".").upper())


@pytest.mark.parametrize("ext", EXTS)
def test_read_write_files(tmp_path: Path, ext: str) -> None:
    spec = core_fuzzy.preset("f_Eo")
    path = tmp_path / f"f_Eo{ext}"
    F.write(spec, path)
    back = F.read(path)
    assert back == normalized(spec, ext)
    assert_same_eval(spec, back)
    assert F.read(str(path)) == back


def test_unknown_extension_is_named(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match=r"'\.xml'.*\.fis, \.fcl, \.fll, \.json"):
        F.write(core_fuzzy.preset("f_Ed"), tmp_path / "c.xml")
    with pytest.raises(FormatError, match=r"'\.yaml'"):
        F.read(tmp_path / "c.yaml")
    with pytest.raises(FormatError, match=r"'\.mat'"):
        F.loads("", "mat")
    with pytest.raises(FormatError, match="no extension"):
        F.read(tmp_path / "controller")
    assert not (tmp_path / "c.xml").exists()


def test_failed_write_leaves_no_file(tmp_path: Path) -> None:
    path = tmp_path / "rich.fcl"
    with pytest.raises(FormatError):
        F.write(rich_spec(linear=True), path)
    assert not path.exists()


def test_read_decodes_bom_and_latin1(tmp_path: Path) -> None:
    text = (DATA / "tipper_sugeno.fis").read_text()
    (tmp_path / "bom.fis").write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert F.read(tmp_path / "bom.fis").name == "tipper_sugeno"
    latin = text.replace("[System]", "% caf\xe9 tip\n[System]")
    (tmp_path / "latin.fis").write_bytes(latin.encode("latin-1"))
    assert F.read(tmp_path / "latin.fis").name == "tipper_sugeno"


# --- round trips ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
@pytest.mark.parametrize("ext", EXTS)
def test_presets_round_trip(name: str, ext: str) -> None:
    spec = core_fuzzy.preset(name)
    back = round_trip(spec, ext)
    assert back == normalized(spec, ext)
    assert_same_eval(spec, back, n=41)


@pytest.mark.parametrize("ext", [".fll", ".json"])
@pytest.mark.parametrize(("and_method", "or_method", "defuzzifier"), [
    ("min", "probor", "weighted_average"), ("product", "max", "weighted_sum")])
def test_rich_spec_round_trips_exactly(ext: str, and_method: str, or_method: str,
                                       defuzzifier: str) -> None:
    spec = rich_spec(and_method=and_method, or_method=or_method, defuzzifier=defuzzifier)
    back = round_trip(spec, ext)
    assert back == normalized(spec, ext)
    assert_same_eval(spec, back)


def test_rich_spec_fis() -> None:
    spec = rich_spec(fis_piecewise=True, no_fire=NoFirePolicy(mode="midrange"))
    text = F.dumps(spec, ".fis")
    assert "MF4='pw':'trimf',[-1.0 0.5 2.0]" in text
    assert "MF4='ramp':'linzmf',[0.1 0.9]" in text
    assert "1 -1 0, 1 (1.0) : 1" in text  # x is g and y is not bell
    assert "-3 3 -2, 2 (1.0) : 1" in text
    back = F.loads(text, ".fis")
    assert_same_eval(spec, back)
    # The triangle-shaped point list comes back as a trimf; everything else is equal.
    expected = normalized(spec, ".fis").model_dump(by_alias=True)
    expected["inputs"][0]["terms"][3]["mf"] = {"kind": "triangular", "a": -1.0, "b": 0.5,
                                               "c": 2.0}
    assert back == ControllerSpec.model_validate(expected)
    # Written again, the file is the same.
    assert F.dumps(back, ".fis") == text
    wsum = rich_spec(fis_piecewise=True, defuzzifier="weighted_sum", and_method="product",
                     or_method="max", no_fire=NoFirePolicy(mode="constant", value=0.0))
    assert_same_eval(wsum, round_trip(wsum, ".fis"))


def test_rich_spec_fcl() -> None:
    spec = rich_spec(linear=False)
    text = F.dumps(spec, ".fcl")
    assert "TERM bell := gbell 0.2 2.5 0.5;" in text  # width slope center
    assert "TERM sig := sigm -12.0 0.3;" in text  # gain center
    assert "TERM g2 := gauss2 0.2 0.1 0.6 0.25;" in text
    assert "TERM pw := (-1.0, 0.0) (0.0, 0.75) (0.5, 1.0) (2.0, 0.2);" in text
    assert "ACCU : SUM;" in text  # 'mid', 'low' and 'high' are concluded twice
    back = F.loads(text, ".fcl")
    assert back == normalized(spec, ".fcl")
    assert_same_eval(spec, back)
    single = rich_spec(linear=False).model_copy(update={"rules": rich_spec().rules[:3]})
    assert "ACCU : MAX;" in F.dumps(single, ".fcl")


# --- hypothesis: random specs ---------------------------------------------------------------

_num = st.floats(-50, 50, allow_nan=False, allow_infinity=False)
_pos = st.floats(0.01, 30, allow_nan=False, allow_infinity=False)


@st.composite
def _mf(draw: st.DrawFn, kinds: list[str]) -> Any:
    kind = draw(st.sampled_from(kinds))
    if kind == "gaussian":
        return Gaussian(center=draw(_num), sigma=draw(_pos))
    if kind == "bell":
        return Bell(center=draw(_num), width=draw(_pos), slope=draw(st.floats(0.1, 5)))
    if kind == "sigmoid":
        return Sigmoid(center=draw(_num), slope=draw(st.floats(-20, 20)))
    if kind == "gaussian2":
        return Gaussian2(left_center=draw(_num), left_sigma=draw(_pos),
                         right_center=draw(_num), right_sigma=draw(_pos))
    if kind in ("triangular", "trapezoidal"):
        k = 3 if kind == "triangular" else 4
        xs = sorted(draw(st.lists(_num, min_size=k, max_size=k)))
        if xs[0] == xs[-1]:
            xs[-1] = xs[0] + 1.0
        return Triangular(a=xs[0], b=xs[1], c=xs[2]) if k == 3 else Trapezoidal(
            a=xs[0], b=xs[1], c=xs[2], d=xs[3])
    xs = sorted(draw(st.sets(_num, min_size=2, max_size=8)))
    ys = draw(st.lists(st.floats(0, 1), min_size=len(xs), max_size=len(xs)))
    return PiecewiseLinear(points=list(zip(xs, ys, strict=True)))


ALL_KINDS = ["gaussian", "triangular", "trapezoidal", "bell", "sigmoid", "gaussian2",
             "piecewise"]


@st.composite
def specs(draw: st.DrawFn, kinds: list[str], linear: bool = True, wsum: bool = True,
          constant_no_fire: bool = True) -> ControllerSpec:
    n_in = draw(st.integers(1, 3))
    inputs = []
    for i in range(n_in):
        lo = draw(_num)
        n_t = draw(st.integers(1, 3))
        inputs.append(InputVariable(
            name=f"in{i}", range=(lo, lo + draw(_pos)),
            terms=[Term(name=f"t{k}", mf=draw(_mf(kinds))) for k in range(n_t)]))
    outs = []
    for k in range(draw(st.integers(1, 4))):
        if linear and draw(st.booleans()):
            cons: Any = Linear(coefficients=draw(st.lists(_num, min_size=n_in, max_size=n_in)),
                               constant=draw(_num))
        else:
            cons = Constant(value=draw(_num))
        outs.append(OutputTerm(name=f"o{k}", consequent=cons))
    rules = []
    for _ in range(draw(st.integers(1, 6))):
        used = sorted(draw(st.sets(st.integers(0, n_in - 1), min_size=1)))
        clauses = [Clause(input=inputs[i].name,
                          term=draw(st.sampled_from([t.name for t in inputs[i].terms])),
                          negated=draw(st.booleans())) for i in used]
        rules.append(Rule(when=clauses, connective=draw(st.sampled_from(["and", "or"])),
                          then=draw(st.sampled_from([t.name for t in outs])),
                          weight=draw(st.one_of(st.just(0.0), st.floats(1e-100, 1)))))
    if constant_no_fire and draw(st.booleans()):
        no_fire = NoFirePolicy(mode="constant", value=draw(_num))
    else:
        no_fire = NoFirePolicy(mode="midrange")
    lo = draw(_num)
    return ControllerSpec(
        name="random", inputs=inputs,
        output=OutputVariable(name="out", range=(lo, lo + draw(_pos)), terms=outs),
        rules=rules, and_method=draw(st.sampled_from(["product", "min"])),
        or_method=draw(st.sampled_from(["max", "probor"])),
        defuzzifier=draw(st.sampled_from(["weighted_average", "weighted_sum"]))
        if wsum else "weighted_average",
        no_fire=no_fire)


_SETTINGS = settings(max_examples=60, deadline=None,
                     suppress_health_check=[HealthCheck.too_slow])


@_SETTINGS
@given(specs(ALL_KINDS))
def test_random_specs_json_and_fll(spec: ControllerSpec) -> None:
    assert round_trip(spec, ".json") == spec
    assert round_trip(spec, ".fll") == normalized(spec, ".fll")


@_SETTINGS
@given(specs(ALL_KINDS, linear=False, wsum=False))
def test_random_specs_fcl(spec: ControllerSpec) -> None:
    assert round_trip(spec, ".fcl") == normalized(spec, ".fcl")


@_SETTINGS
@given(specs([k for k in ALL_KINDS if k != "piecewise"], constant_no_fire=False))
def test_random_specs_fis(spec: ControllerSpec) -> None:
    back = round_trip(spec, ".fis")
    assert back == normalized(spec, ".fis")
    pts = grid(spec, 5)
    np.testing.assert_array_equal(outputs(back, pts), outputs(spec, pts))


# --- MATLAB .fis files ----------------------------------------------------------------------


def _tipper_by_hand(service: float, food: float) -> float:
    poor, good, excellent = (gauss(service, c, 1.5) for c in (0.0, 5.0, 10.0))
    rancid = trap(food, -2, 0, 1, 3)
    delicious = trap(food, 7, 9, 10, 12)
    w = [probor(poor, rancid), good, probor(excellent, delicious), 0.5 * (1 - rancid)]
    average = 0.5 * service + 0.2 * food + 10
    z = [5.0, average, 25.0, average]
    return sum(wi * zi for wi, zi in zip(w, z, strict=True)) / sum(w)


def test_matlab_tipper_sugeno() -> None:
    spec = F.read(DATA / "tipper_sugeno.fis")
    assert spec.name == "tipper_sugeno"
    assert spec.input_names == ["service", "food"]
    assert spec.and_method == "product"
    assert spec.or_method == "probor"
    assert spec.no_fire.mode == "midrange"
    assert spec.inputs[0].term("good").mf == Gaussian(center=5.0, sigma=1.5)
    assert spec.output.term("average").consequent == Linear(coefficients=[0.5, 0.2],
                                                           constant=10.0)
    assert spec.rules[3] == Rule(when=[Clause(input="food", term="rancid", negated=True)],
                                 then="average", weight=0.5)
    ctl = compile_spec(spec)
    for s, f in [(0.0, 0.0), (2.5, 8.0), (5.0, 5.0), (7.3, 1.9), (10.0, 10.0), (1.0, 9.5)]:
        assert ctl.evaluate(s, f) == pytest.approx(_tipper_by_hand(s, f), rel=1e-12)

    # The same system built with pyfuzzylite's API.
    engine = fl.Engine(
        name="tipper",
        input_variables=[
            fl.InputVariable("service", minimum=0.0, maximum=10.0, lock_range=True, terms=[
                fl.Gaussian("poor", 0.0, 1.5), fl.Gaussian("good", 5.0, 1.5),
                fl.Gaussian("excellent", 10.0, 1.5)]),
            fl.InputVariable("food", minimum=0.0, maximum=10.0, lock_range=True, terms=[
                fl.Trapezoid("rancid", -2.0, 0.0, 1.0, 3.0),
                fl.Trapezoid("delicious", 7.0, 9.0, 10.0, 12.0)])],
        output_variables=[fl.OutputVariable(
            "tip", minimum=0.0, maximum=30.0, defuzzifier=fl.WeightedAverage("TakagiSugeno"),
            terms=[fl.Constant("cheap", 5.0), fl.Linear("average", [0.5, 0.2, 10.0]),
                   fl.Constant("generous", 25.0)])],
        rule_blocks=[fl.RuleBlock(
            "rules", conjunction=fl.AlgebraicProduct(), disjunction=fl.AlgebraicSum(),
            activation=fl.General(), rules=[])])
    engine.output_variables[0].terms[1].update_reference(engine)
    for text in ["if service is poor or food is rancid then tip is cheap",
                 "if service is good then tip is average",
                 "if service is excellent or food is delicious then tip is generous",
                 "if food is not rancid then tip is average with 0.5"]:
        engine.rule_blocks[0].rules.append(fl.Rule.create(text, engine))
    pts = grid(spec, 21)
    np.testing.assert_allclose(ctl.evaluate_batch(*pts), fl_outputs(engine, pts),
                               rtol=1e-12, atol=1e-12)


def _arm_spec() -> ControllerSpec:
    """arm_variants.fis, built by hand from MATLAB's parameter orders."""
    effort = InputVariable(name="effort", range=(-100.0, 100.0), terms=[
        mf("low", PiecewiseLinear(points=[(-80.0, 1.0), (-20.0, 0.0)])),
        mf("mid", Bell(width=30.0, slope=2.5, center=0.0)),
        mf("high", Sigmoid(slope=0.08, center=40.0)),
        mf("band", Gaussian2(left_sigma=10.0, left_center=-30.0, right_sigma=15.0,
                             right_center=20.0))])
    gain = InputVariable(name="gain", range=(0.2, 20.0), terms=[
        mf("soft", Triangular(a=0.2, b=0.2, c=10.0)),
        mf("stiff", PiecewiseLinear(points=[(5.0, 0.0), (18.0, 1.0)]))])
    out = OutputVariable(name="delta", range=(-3.0, 3.0), terms=[
        OutputTerm(name="down", consequent=Constant(value=-2.5)),
        OutputTerm(name="hold", consequent=Constant(value=0.0)),
        OutputTerm(name="up", consequent=Linear(coefficients=[0.01, -0.05], constant=1.25))])
    return ControllerSpec(
        name="arm_sugeno", inputs=[effort, gain], output=out,
        rules=[rule(("effort", "low", False), ("gain", "soft", False), then="up"),
               rule(("effort", "mid", False), then="hold", weight=0.8),
               rule(("effort", "high", False), ("gain", "stiff", True), then="down",
                    conn="or"),
               rule(("effort", "band", True), ("gain", "stiff", False), then="down",
                    weight=0.25),
               rule(("effort", "band", False), ("gain", "soft", False), then="up",
                    conn="or")],
        and_method="min", or_method="max", defuzzifier="weighted_sum",
        no_fire=NoFirePolicy(mode="midrange"))


def test_matlab_variants_crlf_and_every_mf() -> None:
    spec = F.read(DATA / "arm_variants.fis")
    assert spec == _arm_spec()
    engine = fl_engine(F.dumps(spec, ".fll"))
    pts = grid(spec, 25)
    np.testing.assert_allclose(outputs(spec, pts), fl_outputs(engine, pts), rtol=1e-12,
                               atol=1e-12)
    assert F.loads(F.dumps(spec, ".fis"), ".fis") == spec


def test_fis_defaults_and_old_layout() -> None:
    text = (DATA / "tipper_sugeno.fis").read_text()
    for key in ("Version=2.0\n", "AndMethod='prod'\n", "OrMethod='probor'\n",
                "ImpMethod='prod'\n", "AggMethod='sum'\n", "DefuzzMethod='wtaver'\n"):
        text = text.replace(key, "")
    spec = fis.loads(text.replace("NumRules=4", "NumRules=4\n% a comment line"))
    assert (spec.and_method, spec.or_method, spec.defuzzifier) == (
        "product", "probor", "weighted_average")
    assert spec == F.read(DATA / "tipper_sugeno.fis")
    nameless = fis.loads(text.replace("Name='tipper_sugeno'\n", ""), source="x/my_fis.fis")
    assert nameless.name == "my_fis"


def test_fis_write_refusals() -> None:
    with pytest.raises(FormatError, match=r"no_fire is the constant -0\.125.*midrange"):
        F.dumps(rich_spec(fis_piecewise=True), ".fis")
    with pytest.raises(FormatError, match=r"'pw' of input 'x' is a piecewise.*\.fll"):
        F.dumps(rich_spec(no_fire=NoFirePolicy(mode="midrange")), ".fis")
    spec = core_fuzzy.preset("f_Ed")
    twice = spec.model_copy(update={"rules": [rule(("G_d", "normal", False),
                                                   ("G_d", "sensitive", True), then="decrease")]})
    with pytest.raises(FormatError, match="rule 1 names input 'G_d' twice"):
        F.dumps(twice, ".fis")
    dangling = spec.model_copy(update={"rules": [rule(("G_d", "huge", False), then="decrease")]})
    for ext in (".fis", ".fcl", ".fll"):
        with pytest.raises(FormatError, match="'huge'"):
            F.dumps(dangling, ext)


TIPPER_FIS = (DATA / "tipper_sugeno.fis").read_text()


def test_fis_mamdani_file_is_rejected() -> None:
    with pytest.raises(FormatError) as info:
        F.read(DATA / "tipper_mamdani.fis")
    err = info.value
    assert err.line == 3
    assert err.construct == "[System] Type"
    assert "Type='mamdani' is not supported: exotune reads Sugeno systems only" in str(err)
    assert "tipper_mamdani.fis, line 3" in str(err)


@pytest.mark.parametrize(("old", "new", "at", "needles"), [
    ("MF2='good':'gaussmf',[1.5 5]", "MF2='good':'zmf',[1 5]", "MF2='good'",
     ("MF type 'zmf' is not supported", "[Input1] MF2")),
    ("MF2='good':'gaussmf',[1.5 5]", "MF2='good':'wavymf',[1 5]", "MF2='good'",
     ("'wavymf' is unknown",)),
    ("MF2='good':'gaussmf',[1.5 5]", "MF2='good':'gaussmf',[1.5 5 7]", "MF2='good'",
     ("gaussmf takes 2 parameters",)),
    ("MF2='good':'gaussmf',[1.5 5]", "MF2='good':'gaussmf',[-1.5 5]", "MF2='good'",
     ("sigma", "greater than 0")),
    ("MF1='rancid':'trapmf',[-2 0 1 3]", "MF1='rancid':'trapmf',[-2 2 1 3]", "MF1='rancid'",
     ("trapezoidal needs a <= b <= c <= d",)),
    ("2 0, 2 (1) : 1", "2 x, 2 (1) : 1", "2 x, 2", ("[Rules] rule 2", "got 'x'")),
    ("2 0, 2 (1) : 1", "2 0 2 (1) : 1", "2 0 2", ("bad rule line",)),
    ("2 0, 2 (1) : 1", "2 0, 2 (1) : 3", "2 0, 2", ("connection must be 1 (AND) or 2 (OR)",)),
    ("2 0, 2 (1) : 1", "2 0, 2 (1.5) : 1", "2 0, 2", ("weight", "less than or equal to 1")),
    ("2 0, 2 (1) : 1", "2 1.2, 2 (1) : 1", "2 1.2", ("hedge",)),
    ("2 0, 2 (1) : 1", "2 4, 2 (1) : 1", "2 4, 2", ("MF index 4 for input 'food'",)),
    ("2 0, 2 (1) : 1", "2 0, -2 (1) : 1", "2 0, -2", ("NOT on the consequent",)),
    ("2 0, 2 (1) : 1", "0 0, 2 (1) : 1", "0 0, 2", ("no antecedent",)),
    ("2 0, 2 (1) : 1", "2, 2 (1) : 1", "2, 2 (1)", ("1 input indices but NumInputs=2",)),
    ("NumMFs=3", "NumMFs=4", "NumMFs=4", ("wrong number of MFs: NumMFs=4", "no MF4")),
    ("NumMFs=2\nMF1='rancid'", "NumMFs=1\nMF1='rancid'", "MF2='delicious'",
     ("wrong number of MFs: NumMFs=1 but MF2 is given",)),
    ("Name='service'", "Name='service quality'", "Name='service quality'",
     ("'service quality' is not a valid name",)),
    ("NumOutputs=1", "NumOutputs=2", "NumOutputs=2", ("single-output",)),
    ("AndMethod='prod'", "AndMethod='myand'", "AndMethod", ("AndMethod='myand'",)),
    ("DefuzzMethod='wtaver'", "DefuzzMethod='centroid'", "DefuzzMethod",
     ("DefuzzMethod='centroid' is not supported",)),
    ("ImpMethod='prod'", "ImpMethod='bogus'", "ImpMethod", ("ImpMethod='bogus'",)),
    ("MF3='generous':'constant',[25]", "MF3='generous':'trimf',[20 25 30]", "MF3='generous'",
     ("Mamdani output", "[Output1] MF3")),
    ("MF2='average':'linear',[0.5 0.2 10]", "MF2='average':'linear',[0.5 10]",
     "MF2='average'", ("linear takes NumInputs + 1 = 3 parameters",)),
    ("Range=[0 30]", "Range=[30 0]", "Range=[30 0]", ("min < max",)),
    ("Range=[0 30]", "Range=[0 inf]", "Range=[0 inf]", ("finite number",)),
    ("Version=2.0", "Colour='blue'", "Colour", ("unknown key 'Colour'",)),
    ("[Input2]", "[Input5]", "[Input5]", ("[Input5] but NumInputs=2",)),
    ("[Input2]", "[Inputs]", "[Inputs]", ("unknown section",)),
    ("MF3='excellent'", "MF2='excellent'", "MF2='excellent'", ("MF2 is given twice",)),
    ("Name='food'", "Name='service'", "[Input2]", ("two inputs are named 'service'",)),
    ("Name='tip'", "Name='food'", "[Output1]", ("the output and an input",)),
    ("NumRules=4", "NumRules=3", "0 -1, 2", ("more rule lines than NumRules=3",)),
])
def test_fis_errors_name_line_and_construct(old: str, new: str, at: str,
                                            needles: tuple[str, ...]) -> None:
    assert old in TIPPER_FIS
    text = TIPPER_FIS.replace(old, new, 1)
    raises_at(text, ".fis", line_of(text, at), *needles)


def test_fis_truncated_files() -> None:
    lines = TIPPER_FIS.splitlines()
    cut = "\n".join(lines[:line_of(TIPPER_FIS, "MF2='delicious'") - 1])
    raises_at(cut, ".fis", line_of(cut, "NumMFs=2"), "wrong number of MFs", "truncated")
    cut = "\n".join(lines[:line_of(TIPPER_FIS, "[Output1]") + 1])
    raises_at(cut, ".fis", len(cut.splitlines()), "[Output1] Range: Range is missing", "truncated")
    cut = "\n".join(lines[:line_of(TIPPER_FIS, "3 2, 3")])
    raises_at(cut, ".fis", len(cut.splitlines()), "NumRules=4 but [Rules] has 3", "truncated")
    cut = "\n".join(lines[:line_of(TIPPER_FIS, "[Rules]") - 1])
    raises_at(cut, ".fis", len(cut.splitlines()), "no [Rules] section", "truncated")
    cut = "\n".join(lines[:line_of(TIPPER_FIS, "MF2='good'")]) + "\nMF3='excellent':'gaussmf',[1."
    raises_at(cut, ".fis", len(cut.splitlines()), "MF3 must look like")
    raises_at("", ".fis", 1, "no [System] section")


# --- FCL ------------------------------------------------------------------------------------


def test_fcl_tipper() -> None:
    spec = F.read(DATA / "tipper.fcl")
    assert spec.name == "tipper"
    assert spec.inputs[0].range == (0.0, 10.0)
    assert spec.inputs[1].term("rancid").mf == PiecewiseLinear(
        points=[(0.0, 1.0), (1.0, 1.0), (3.0, 0.0)])
    assert (spec.and_method, spec.or_method) == ("product", "probor")
    assert spec.no_fire == NoFirePolicy(mode="constant", value=0.0)
    assert spec.rules[2] == rule(("service", "excellent", False), ("food", "delicious", False),
                                 then="generous", conn="or")
    assert spec.rules[3] == rule(("food", "rancid", True), ("service", "poor", True),
                                 then="average", weight=0.5)

    def by_hand(s: float, f: float) -> float:
        poor, good, excellent = (gauss(s, c, 1.5) for c in (0.0, 5.0, 10.0))
        rancid = 1.0 if f <= 1 else max(0.0, (3 - f) / 2)
        delicious = trap(f, 7, 9, 10, 12)
        w = [probor(poor, rancid), good, probor(excellent, delicious),
             0.5 * (1 - rancid) * (1 - poor)]
        return sum(wi * zi for wi, zi in zip(w, [5, 15, 25, 15], strict=True)) / sum(w)

    ctl = compile_spec(spec)
    for s, f in [(0.0, 0.0), (3.0, 2.0), (5.0, 5.0), (8.5, 9.5), (10.0, 10.0), (-4.0, 14.0)]:
        expected = by_hand(min(max(s, 0.0), 10.0), min(max(f, 0.0), 10.0))
        assert ctl.evaluate(s, f) == pytest.approx(expected, rel=1e-12)
    assert F.loads(F.dumps(spec, ".fcl"), ".fcl") == spec


def test_fcl_extensions_and_inferred_ranges() -> None:
    spec = F.read(DATA / "extensions.fcl")
    x = InputVariable(name="x", range=(-10.0, 10.0), terms=[
        mf("a", Triangular(a=-10.0, b=-5.0, c=0.0)),
        mf("b", Trapezoidal(a=-6.0, b=-2.0, c=2.0, d=6.0)),
        mf("c", Bell(width=2.0, slope=3.0, center=1.5)),
        mf("d", Sigmoid(slope=-1.25, center=4.0)),
        mf("e", Gaussian2(left_center=-1.0, left_sigma=0.5, right_center=2.0,
                          right_sigma=1.5))])
    y = InputVariable(name="y", range=(0.0, 1.0), terms=[
        mf("lo", PiecewiseLinear(points=[(0.0, 1.0), (0.25, 0.5), (0.5, 0.0)])),
        mf("hi", PiecewiseLinear(points=[(0.25, 0.0), (1.0, 1.0)]))])
    z = OutputVariable(name="z", range=(-1.0, 0.25), terms=[
        OutputTerm(name="neg", consequent=Constant(value=-1.0)),
        OutputTerm(name="zero", consequent=Constant(value=0.0)),
        OutputTerm(name="pos", consequent=Constant(value=0.25))])
    expected = ControllerSpec(
        name="ext", inputs=[x, y], output=z, and_method="min", or_method="max",
        no_fire=NoFirePolicy(mode="constant", value=-0.5),
        rules=[rule(("x", "a", False), ("y", "lo", False), then="neg"),
               rule(("x", "b", True), ("y", "hi", False), ("x", "c", False), then="pos",
                    weight=0.75),
               rule(("x", "d", False), ("x", "e", False), ("y", "lo", True), then="zero",
                    conn="or")])
    assert spec == expected
    assert round_trip(spec, ".fcl") == spec


FCL_MIN = """FUNCTION_BLOCK t
VAR_INPUT
    a : REAL; RANGE := (0 .. 1);
    b : REAL; RANGE := (0 .. 1);
END_VAR
VAR_OUTPUT
    y : REAL;
END_VAR
FUZZIFY a
    TERM lo := (0, 1) (1, 0);
    TERM hi := (0, 0) (1, 1);
END_FUZZIFY
FUZZIFY b
    TERM lo := (0, 1) (1, 0);
    TERM hi := gauss 1 0.4;
END_FUZZIFY
DEFUZZIFY y
    TERM down := -1;
    TERM up := 1;
    METHOD : COGS;
    RANGE := (-1 .. 1);
END_DEFUZZIFY
RULEBLOCK rb
    AND : MIN;
    ACCU : MAX;
    RULE 1 : IF a IS lo AND b IS lo THEN y IS down;
    RULE 2 : IF a IS hi OR b IS hi THEN y IS up;
END_RULEBLOCK
END_FUNCTION_BLOCK
"""


def test_fcl_minimal_defaults() -> None:
    spec = fcl.loads(FCL_MIN)
    assert spec.no_fire == NoFirePolicy(mode="constant", value=0.0)
    assert (spec.and_method, spec.or_method) == ("min", "max")
    lower = fcl.loads(FCL_MIN.replace("FUNCTION_BLOCK t", "function_block t").replace(
        "END_FUZZIFY", "end_fuzzify").replace("METHOD : COGS", "method : cogs"))
    assert lower == spec
    assert fcl.loads(FCL_MIN.replace("FUNCTION_BLOCK t", "FUNCTION_BLOCK"),
                     source="dir/tuner.fcl").name == "tuner"


@pytest.mark.parametrize(("old", "new", "at", "needles"), [
    ("IF a IS hi OR b IS hi", "IF a IS hi OR b IS hi AND a IS lo", "RULE 2",
     ("mixed AND/OR", "RULE 2")),
    ("IF a IS lo AND b IS lo", "IF NOT (a IS lo AND b IS lo)", "RULE 1",
     ("NOT around a compound condition",)),
    ("METHOD : COGS", "METHOD : COG", "METHOD", ("METHOD : COG is not supported", "COGS")),
    ("TERM up := 1;", "TERM up := (0, 0) (1, 1);", "TERM up", ("Mamdani output terms",)),
    ("THEN y IS up", "THEN y IS down", "ACCU : MAX", ("'down' is concluded by 2 rules",
                                                      "(lines 26, 27)", "ACCU : SUM")),
    ("TERM hi := gauss 1 0.4;", "TERM hi := cosine 1 0.4;", "TERM hi",
     ("'cosine' is not supported",)),
    ("TERM hi := gauss 1 0.4;", "TERM hi := wiggle 1 0.4;", "TERM hi",
     ("unknown membership function 'wiggle'",)),
    ("TERM hi := gauss 1 0.4;", "TERM hi := gauss 1 -0.4;", "TERM hi",
     ("sigma", "greater than 0")),
    ("TERM hi := gauss 1 0.4;", "TERM hi := gauss 1 0.4 7;", "TERM hi", ("takes 2",)),
    ("TERM hi := gauss 1 0.4;", "TERM hi := gauss 1 width;", "TERM hi",
     ("variable reference",)),
    ("TERM hi := gauss 1 0.4;", "TERM hi := (0, 0) (1, 1.5);", "TERM hi",
     ("outside [0, 1]",)),
    ("TERM hi := gauss 1 0.4;", "TERM hi := 0.5;", "TERM hi", ("singleton input term",)),
    ("AND : MIN;", "AND : HAMACHER;", "RULE 1", ("AND method HAMACHER is not supported",)),
    ("    RANGE := (-1 .. 1);\n", "    DEFAULT := NC;\n", "DEFAULT", ("DEFAULT := NC",)),
    ("b IS lo THEN", "c IS lo THEN", "RULE 1", ("'c', which is not an input",)),
    ("b IS lo THEN", "b IS mid THEN", "RULE 1", ("input 'b' has no term 'mid'",)),
    ("THEN y IS up", "THEN y IS up, y IS down", "RULE 2", ("several conclusions",)),
    ("    b : REAL; RANGE := (0 .. 1);\n", "    b : INT;\n", "b : INT", ("only REAL",)),
    ("b : REAL; RANGE := (0 .. 1);", "b : REAL;", "FUZZIFY b",
     ("no RANGE and not all its terms are point lists",)),
    ("RANGE := (-1 .. 1);", "RANGE := (1 .. -1);", "RANGE := (1 .. -1)", ("min < max",)),
    ("RULE 2 :", "RULE 2 =", "RULE 2", ("unexpected character '='",)),
    ("RULE 2 :", "RULE 2 IF", "RULE 2", ("expected ':' in RULE 2",)),
    ("TERM lo := (0, 1) (1, 0);\n    TERM hi := gauss",
     "TERM lo := (0, 1) (1, 0);\n    TERM lo := gauss", "TERM lo := gauss",
     ("two terms named 'lo'",)),
    ("END_FUNCTION_BLOCK", "END_FUNCTION_BLOCK\nFUNCTION_BLOCK u", "FUNCTION_BLOCK u",
     ("a second FUNCTION_BLOCK",)),
    ("RULE 1 :", "RULE 1 : (* unclosed", "unclosed", ("never closed",)),
    ("AND : MIN;", "AND : MIN; $", "$", ("unexpected character",)),
])
def test_fcl_errors_name_line_and_construct(old: str, new: str, at: str,
                                            needles: tuple[str, ...]) -> None:
    assert old in FCL_MIN
    text = FCL_MIN.replace(old, new, 1)
    if at == "TERM hi":
        at = new
    raises_at(text, ".fcl", line_of(text, at), *needles)


def test_fcl_truncated_and_empty() -> None:
    cut = FCL_MIN[:FCL_MIN.index("RULE 2")]
    raises_at(cut, ".fcl", len(cut.splitlines()), "RULEBLOCK rb", "truncated")
    cut = FCL_MIN[:FCL_MIN.index("DEFUZZIFY")]
    raises_at(cut, ".fcl", len(cut.splitlines()), "END_FUNCTION_BLOCK", "truncated")
    cut = FCL_MIN[:FCL_MIN.index("RANGE := (-1")]
    raises_at(cut, ".fcl", len(cut.splitlines()), "DEFUZZIFY y", "truncated")
    cut = FCL_MIN[:FCL_MIN.index("THEN y IS up")]
    raises_at(cut, ".fcl", len(cut.splitlines()), "RULE 2", "expected 'THEN'", "truncated")
    raises_at("(* nothing *)\n", ".fcl", 1, "empty")


def test_fcl_accepts_duplicate_conclusions_only_with_sum() -> None:
    text = FCL_MIN.replace("THEN y IS up", "THEN y IS down")
    spec = fcl.loads(text.replace("ACCU : MAX", "ACCU : SUM"))
    assert [r.then for r in spec.rules] == ["down", "down"]
    raises_at(text.replace("    ACCU : MAX;\n", ""), ".fcl", line_of(text, "RULEBLOCK rb"),
              "no ACCU (MAX)")


def test_fcl_write_refusals() -> None:
    with pytest.raises(FormatError, match=r"'slope' has a linear consequent.*\.fis or \.fll"):
        F.dumps(rich_spec(linear=True), ".fcl")
    with pytest.raises(FormatError, match=r"weighted_sum.*\.fis or \.fll"):
        F.dumps(rich_spec(linear=False, defuzzifier="weighted_sum"), ".fcl")
    spec = core_fuzzy.preset("f_Ed")
    renamed = ControllerSpec.model_validate(
        spec.model_dump(by_alias=True) | {"name": "Range"})
    with pytest.raises(FormatError, match="'Range' is an FCL keyword"):
        F.dumps(renamed, ".fcl")


def test_fcl_midrange_no_fire_is_written_as_its_value() -> None:
    spec = core_fuzzy.preset("f_Ed").model_copy(
        update={"no_fire": NoFirePolicy(mode="midrange"),
                "output": OutputVariable(name="delta", range=(-1.0, 3.0),
                                         terms=core_fuzzy.preset("f_Ed").output.terms)})
    text = F.dumps(spec, ".fcl")
    assert "DEFAULT := 1.0;" in text
    assert fcl.loads(text).no_fire == NoFirePolicy(mode="constant", value=1.0)


# --- FLL ------------------------------------------------------------------------------------


def _fl_engine(conj: fl.TNorm, disj: fl.SNorm, defuzz: fl.Defuzzifier) -> fl.Engine:
    engine = fl.Engine(
        name="tsk", description="built with the pyfuzzylite API",
        input_variables=[
            fl.InputVariable("a", minimum=0.0, maximum=10.0, lock_range=False, terms=[
                fl.Gaussian("lo", 0.0, 2.5), fl.Bell("mid", 5.0, 2.0, 3.0),
                fl.Discrete("hi", fl.Discrete.to_xy([5.0, 8.0, 10.0], [0.0, 0.5, 1.0])),
                fl.Ramp("up", 2.0, 9.0), fl.Ramp("down", 7.0, 1.5)]),
            fl.InputVariable("b", minimum=-1.0, maximum=1.0, lock_range=True, terms=[
                fl.Sigmoid("neg", -0.25, -8.0),
                fl.GaussianProduct("pos", 0.2, 0.3, 0.5, 0.2),
                fl.Triangle("zero", -0.5, 0.0, 0.5), fl.Trapezoid("edge", 0.5, 0.75, 1.0, 1.25)]),
        ],
        output_variables=[fl.OutputVariable(
            "y", minimum=-5.0, maximum=5.0, defuzzifier=defuzz, aggregation=None,
            default_value=fl.nan,
            terms=[fl.Constant("c1", -2.0), fl.Constant("c2", 1.5),
                   fl.Linear("l1", [0.25, -1.5, 0.5]), fl.Linear("l2", [0.125, 2.0])])],
        rule_blocks=[fl.RuleBlock("", conjunction=conj, disjunction=disj, implication=None,
                                  activation=fl.General(), rules=[])])
    for t in engine.output_variables[0].terms:
        t.update_reference(engine)
    for text in ["if a is lo and b is not neg then y is c1",
                 "if a is any and b is pos then y is l1 with 0.5",
                 "if a is hi or b is zero then y is c2",
                 "if (a is up or a is not down) or b is edge then y is l2 with 0.25",
                 "if b is not zero then y is c1 with 0.75",
                 "if a is mid and (b is neg and a is not up) then y is l1"]:
        engine.rule_blocks[0].rules.append(fl.Rule.create(text, engine))
    return engine


@pytest.mark.parametrize(("conj", "disj", "defuzz"), [
    (fl.AlgebraicProduct(), fl.AlgebraicSum(), fl.WeightedAverage("TakagiSugeno")),
    (fl.Minimum(), fl.Maximum(), fl.WeightedAverage()),
    (fl.AlgebraicProduct(), fl.Maximum(), fl.WeightedSum("TakagiSugeno")),
])
def test_fll_reads_pyfuzzylite_export(conj: fl.TNorm, disj: fl.SNorm,
                                      defuzz: fl.Defuzzifier) -> None:
    engine = _fl_engine(conj, disj, defuzz)
    text = fl.FllExporter().to_string(engine)
    assert "default: nan" in text
    spec = fll.loads(text, source="pyfuzzylite.fll")
    assert spec.name == "tsk"
    assert spec.description == "built with the pyfuzzylite API"
    assert spec.no_fire == NoFirePolicy(mode="constant", value=0.0)
    assert spec.inputs[0].term("down").mf == PiecewiseLinear(points=[(1.5, 1.0), (7.0, 0.0)])
    assert spec.rules[1].when == [Clause(input="b", term="pos")]  # 'a is any' is dropped
    assert spec.output.term("l2").consequent == Linear(coefficients=[0.125, 2.0])
    pts = grid(spec, 31)
    np.testing.assert_allclose(outputs(spec, pts), fl_outputs(engine, pts), rtol=1e-12,
                               atol=1e-12)


@pytest.mark.parametrize("spec", [
    core_fuzzy.preset("f_Ed"), core_fuzzy.preset("f_Eo"), rich_spec(),
    rich_spec(and_method="product", or_method="max", defuzzifier="weighted_sum"),
    _arm_spec()], ids=["f_Ed", "f_Eo", "rich", "rich_wsum", "arm"])
def test_pyfuzzylite_reads_our_fll(spec: ControllerSpec) -> None:
    engine = fl_engine(F.dumps(spec, ".fll"))
    assert engine.name == spec.name
    # Points outside the ranges too: lock-range makes fuzzylite clip like exotune.
    pts = grid(spec, 17, margin=0.2)
    np.testing.assert_allclose(fl_outputs(engine, pts), outputs(spec, pts), rtol=1e-12,
                               atol=1e-12)


def test_fll_no_fire_default_reaches_fuzzylite() -> None:
    spec = rich_spec(linear=False)
    one_rule = spec.model_copy(update={"rules": [rule(("x", "tri", False), then="high")]})
    engine = fl_engine(F.dumps(one_rule, ".fll"))
    pts = [np.array([1.5, -1.0]), np.array([0.5, 0.5]), np.array([20.0, 20.0])]
    np.testing.assert_allclose(fl_outputs(engine, pts), [-0.125, 3.0])
    np.testing.assert_allclose(outputs(one_rule, pts), [-0.125, 3.0])


FLL_MIN = """# a small engine
Engine: small
InputVariable: a
  enabled: true
  range: 0.000 1.000
  lock-range: false
  term: lo Triangle 0.000 0.000 1.000
  term: hi Gaussian 1.000 0.400
InputVariable: b
  range: 0.000 1.000
  term: lo Trapezoid 0.000 0.000 0.200 0.800
  term: hi Sigmoid 0.500 10.000
OutputVariable: y
  enabled: true
  range: -1.000 1.000
  lock-range: false
  aggregation: none
  defuzzifier: WeightedAverage TakagiSugeno
  default: 0.25
  lock-previous: false
  term: down Constant -1.000
  term: up Constant 1.000
RuleBlock: rb
  enabled: true
  conjunction: Minimum
  disjunction: AlgebraicSum
  implication: AlgebraicProduct
  activation: General
  rule: if a is lo and b is lo then y is down
  rule: if a is hi or b is not hi then y is up with 0.5
"""


def test_fll_minimal() -> None:
    spec = fll.loads(FLL_MIN)
    assert spec.name == "small"
    assert spec.no_fire == NoFirePolicy(mode="constant", value=0.25)
    assert (spec.and_method, spec.or_method) == ("min", "probor")
    assert spec.inputs[0].term("lo").mf == Triangular(a=0.0, b=0.0, c=1.0)
    engine = fl_engine(FLL_MIN)
    pts = grid(spec, 21)
    np.testing.assert_allclose(outputs(spec, pts), fl_outputs(engine, pts), rtol=1e-12,
                               atol=1e-12)
    heights = FLL_MIN.replace("Gaussian 1.000 0.400", "Gaussian 1.000 0.400 1.0")
    assert fll.loads(heights) == spec
    nameless = fll.loads(FLL_MIN.replace("Engine: small", "Engine:"), source="/x/eng.fll")
    assert nameless.name == "eng"


@pytest.mark.parametrize(("old", "new", "at", "needles"), [
    ("if a is hi or b is not hi", "if a is very hi or b is not hi", "a is very hi",
     ("hedge 'very' is not supported", "rule 2")),
    ("if a is hi or b is not hi", "if a is hi or b is somewhat hi", "somewhat",
     ("hedge 'somewhat'",)),
    ("if a is lo and b is lo", "if a is lo and b is lo or a is hi", "a is hi then y is down",
     ("mixed AND/OR", "rule 1")),
    ("if a is hi or b is not hi", "if a is hi or b is any", "b is any", ("'any' in an OR",)),
    ("if a is lo and b is lo", "if a is any and b is any", "b is any", ("every clause",)),
    ("term: hi Gaussian 1.000 0.400", "term: hi Cosine 1.000 0.400", "Cosine",
     ("term class Cosine is not supported", "term hi Cosine")),
    ("term: hi Gaussian 1.000 0.400", "term: hi Blob 1.000 0.400", "Blob", ("Blob is unknown",)),
    ("term: hi Gaussian 1.000 0.400", "term: hi Gaussian 1.000 0.400 0.5", "Gaussian",
     ("height 0.5 is not supported",)),
    ("term: hi Sigmoid 0.500 10.000", "term: hi Sigmoid 0.5", "Sigmoid 0.5",
     ("Sigmoid takes 2 parameters",)),
    ("term: hi Gaussian 1.000 0.400", "term: hi Gaussian 1.000 nan", "Gaussian 1.000 nan",
     ("finite number",)),
    ("defuzzifier: WeightedAverage TakagiSugeno", "defuzzifier: Centroid 100", "Centroid",
     ("Centroid is a Mamdani defuzzifier",)),
    ("defuzzifier: WeightedAverage TakagiSugeno", "defuzzifier: WeightedAverage Tsukamoto",
     "Tsukamoto", ("Tsukamoto",)),
    ("term: up Constant 1.000", "term: up Triangle 0 0.5 1", "term: up",
     ("output term class Triangle is not supported",)),
    ("term: up Constant 1.000", "term: up Linear 1 2 3 4", "term: up",
     ("Linear takes one coefficient per input (2)",)),
    ("conjunction: Minimum", "conjunction: EinsteinProduct", "conjunction",
     ("conjunction: EinsteinProduct is not supported",)),
    ("conjunction: Minimum", "conjunction: none", "a is lo and b is lo",
     ("has no conjunction",)),
    ("activation: General", "activation: Highest 2", "activation", ("activation Highest",)),
    ("lock-previous: false", "lock-previous: true", "lock-previous", ("lock-previous",)),
    ("  enabled: true\n  range: 0.000 1.000\n  lock-range: false\n  term: lo Triangle",
     "  enabled: false\n  range: 0.000 1.000\n  lock-range: false\n  term: lo Triangle",
     "enabled: false", ("disabled",)),
    ("then y is down", "then y is down and y is up", "y is down and", ("several consequents",)),
    ("then y is down", "then y is very down", "very down", ("in the consequent",)),
    ("then y is down", "then y is left", "is left", ("no term 'left'",)),
    ("if a is lo and b is lo", "if c is lo and b is lo", "if c is", ("'c' is not an input",)),
    ("if a is lo and b is lo", "a is lo and b is lo", "a is lo and b is lo then",
     ("starts with 'if'",)),
    ("RuleBlock: rb", "OutputVariable: z\n  range: 0 1\n  defuzzifier: WeightedSum\n"
     "  term: k Constant 1\nRuleBlock: rb", "OutputVariable: z", ("single-output",)),
    ("  rule: if a is hi", "RuleBlock: two\n  rule: if a is hi", "RuleBlock: two",
     ("a second RuleBlock",)),
    ("lock-previous: false", "colour: blue", "colour", ("'colour' is not a property",)),
    ("  range: -1.000 1.000\n", "  range: 1 -1\n", "range: 1 -1", ("min < max",)),
    ("InputVariable: b", "InputVariable: a b", "InputVariable: a b", ("'a b' is not a valid",)),
    ("InputVariable: b", "InputVariable: a", line_of(FLL_MIN, "InputVariable: b"),
     ("two variables are named 'a'",)),
])
def test_fll_errors_name_line_and_construct(old: str, new: str, at: str | int,
                                            needles: tuple[str, ...]) -> None:
    assert old in FLL_MIN
    text = FLL_MIN.replace(old, new, 1)
    raises_at(text, ".fll", at if isinstance(at, int) else line_of(text, at), *needles)


def test_fll_aggregation() -> None:
    maximum = FLL_MIN.replace("aggregation: none", "aggregation: Maximum")
    assert fll.loads(maximum) == fll.loads(FLL_MIN)  # no term is concluded twice
    assert fll.loads(FLL_MIN.replace("aggregation: none", "aggregation: UnboundedSum")) == \
        fll.loads(FLL_MIN)
    twice = maximum.replace("then y is up with 0.5", "then y is down with 0.5")
    raises_at(twice, ".fll", line_of(twice, "aggregation"),
              "aggregation: Maximum with output term 'down' concluded by 2 rules")
    summed = fll.loads(twice.replace("aggregation: Maximum", "aggregation: none"))
    engine = fl_engine(twice.replace("aggregation: Maximum", "aggregation: UnboundedSum"))
    pts = grid(summed, 15)
    np.testing.assert_allclose(outputs(summed, pts), fl_outputs(engine, pts), rtol=1e-12,
                               atol=1e-12)


def test_fll_output_lock_range() -> None:
    locked = FLL_MIN.replace("  lock-range: false\n  aggregation", "  lock-range: true\n"
                             "  aggregation")
    assert fll.loads(locked) == fll.loads(FLL_MIN)  # a no-op: constants inside the range
    text = locked.replace("term: up Constant 1.000", "term: up Constant 2.000")
    raises_at(text, ".fll", line_of(text, "lock-range: true"), "lock-range: true on the output")


def test_fll_truncated_and_empty() -> None:
    cut = FLL_MIN[:FLL_MIN.index("RuleBlock")]
    raises_at(cut, ".fll", len(cut.splitlines()), "no RuleBlock", "truncated")
    cut = FLL_MIN[:FLL_MIN.index("OutputVariable")]
    raises_at(cut, ".fll", len(cut.splitlines()), "no OutputVariable", "truncated")
    raises_at("# nothing\n", ".fll", 1, "empty")
    raises_at("range: 0 1\n", ".fll", 1, "before any Engine")


def test_fll_write_refusals_and_descriptions() -> None:
    spec = core_fuzzy.preset("f_Ed")
    d = spec.model_dump(by_alias=True)
    d["output"]["terms"][0]["name"] = "very"
    d["rules"] = [r | {"then": "very" if r["then"] == "decrease" else r["then"]}
                  for r in d["rules"]]
    with pytest.raises(FormatError, match="'very' is a word of fuzzylite's rule grammar"):
        F.dumps(ControllerSpec.model_validate(d), ".fll")
    messy = spec.model_copy(update={"description": "tuner # v2\nsecond line"})
    assert round_trip(messy, ".fll").description == "tuner v2 second line"


# --- JSON -----------------------------------------------------------------------------------


def test_json_is_the_pydantic_dump() -> None:
    spec = rich_spec()
    text = F.dumps(spec, ".json")
    assert text == spec.model_dump_json(by_alias=True, indent=2) + "\n"
    assert '"if": [' in text
    assert ControllerSpec.model_validate_json(text) == spec


def test_json_errors() -> None:
    text = F.dumps(core_fuzzy.preset("f_Ed"), ".json")
    broken = text.replace('"sigma": 3.5', '"sigma": 3.5,,', 1)
    raises_at(broken, ".json", line_of(broken, ",,"), "not valid JSON")
    bad = text.replace('"sigma": 0.3', '"sigma": -0.3', 1).replace(
        '"and_method": "product"', '"and_method": "lukasiewicz"')
    err = raises_at(bad, ".json", None, "2 problems", "inputs.0.terms.0.mf.gaussian.sigma",
                    "and_method")
    assert err.construct == "ControllerSpec"
    dangling = text.replace('"term": "resistant"', '"term": "brittle"', 1)
    raises_at(dangling, ".json", None, "rules.0", "'brittle'")


@pytest.mark.parametrize("newline", ["\r\n", "\r"])
def test_line_numbers_with_other_line_endings(newline: str) -> None:
    text = FCL_MIN.replace("IF a IS hi OR b IS hi", "IF a IS hi OR b IS hi AND a IS lo")
    raises_at(text.replace("\n", newline), ".fcl", line_of(text, "RULE 2"), "mixed AND/OR")
    text = FLL_MIN.replace("b is not hi", "b is very hi")
    raises_at(text.replace("\n", newline), ".fll", line_of(text, "very"), "'very'")
    text = TIPPER_FIS.replace("2 0, 2 (1) : 1", "2 0, 2 (1) : 7")
    raises_at(text.replace("\n", newline), ".fis", line_of(text, "2 0, 2"), "connection")
    assert fcl.loads(FCL_MIN.replace("\n", newline)) == fcl.loads(FCL_MIN)
