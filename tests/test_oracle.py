"""Differential tests: our engine against pyfuzzylite 8 on the presets and on random systems.

The reference engine is built through fuzzylite's object API (tests/oracle.py). Every one of
our three paths (evaluate, evaluate_batch, trace) must agree with it within 1e-12, absolute
for outputs up to 1 and relative beyond.

The one place where the two engines differ on purpose: where no rule fires, fuzzylite outputs
NaN, while we output the spec's ``no_fire`` fallback, count the event and notify listeners.
There the tests assert our documented behaviour instead of equality. Nothing else is excluded;
strategies.py only bounds the parameter scales (see its docstring).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from oracle import Oracle
from strategies import MF_KINDS, controller_specs, points

import core_fuzzy as cf
from core_fuzzy.spec import ControllerSpec

TOL = 1e-12


def _close(ours: np.ndarray | float, ref: np.ndarray | float) -> np.ndarray:
    ours = np.asarray(ours, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    return np.abs(ours - ref) <= TOL * np.maximum(1.0, np.abs(ref))


def _assert_close(ours: np.ndarray | float, ref: np.ndarray | float, what: str) -> None:
    ok = _close(ours, ref)
    if not np.all(ok):
        ours_a = np.broadcast_to(np.asarray(ours, dtype=np.float64), ok.shape)
        ref_a = np.broadcast_to(np.asarray(ref, dtype=np.float64), ok.shape)
        i = np.unravel_index(int(np.argmin(ok)), ok.shape) if ok.shape else ()
        raise AssertionError(
            f"{what}: {int(np.size(ok) - np.count_nonzero(ok))} point(s) disagree; first at "
            f"{i}: ours {ours_a[i]!r}, fuzzylite {ref_a[i]!r}, diff {abs(ours_a[i] - ref_a[i])!r}")


# --- (a) the paper's presets on a dense grid over and beyond their ranges -------------------


def _grid(spec: ControllerSpec, n: int) -> tuple[np.ndarray, np.ndarray]:
    axes = []
    for var in spec.inputs:
        lo, hi = var.range
        w = hi - lo
        # 10 % beyond each end (clipping), plus the exact ends and centers of the range
        axes.append(np.unique(np.concatenate([np.linspace(lo - 0.1 * w, hi + 0.1 * w, n),
                                              [lo, hi, 0.5 * (lo + hi)]])))
    a, b = np.meshgrid(*axes, indexing="ij")
    return a, b


@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
def test_preset_batch_matches_fuzzylite_on_dense_grid(name: str) -> None:
    spec = cf.preset(name)
    ctrl = cf.compile_spec(spec)
    a, b = _grid(spec, 401)
    ref = Oracle(spec)(a, b)
    assert np.all(np.isfinite(ref)), "Gaussian presets fire everywhere"
    ours = ctrl.evaluate_batch(a, b)
    assert ours.shape == a.shape
    _assert_close(ours, ref, f"{name} evaluate_batch")
    assert ctrl.stats.no_fire == 0
    # not a constant function: the grid really exercises the rule table
    assert ref.max() - ref.min() > 1.0


@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
def test_preset_scalar_and_trace_match_fuzzylite(name: str) -> None:
    spec = cf.preset(name)
    ctrl = cf.compile_spec(spec)
    a, b = _grid(spec, 61)
    ref = Oracle(spec)(a, b)
    pairs = [(float(x), float(y)) for x, y in zip(a.flat, b.flat, strict=True)]
    scalar = np.array([ctrl.evaluate(x, y) for x, y in pairs])
    _assert_close(scalar.reshape(a.shape), ref, f"{name} evaluate")
    traced = np.array([ctrl.trace(x, y).output for x, y in pairs])
    _assert_close(traced.reshape(a.shape), ref, f"{name} trace().output")


@pytest.mark.parametrize("name", ["f_Ed", "f_Eo"])
def test_preset_rule_activations_match_fuzzylite(name: str) -> None:
    spec = cf.preset(name)
    ctrl = cf.compile_spec(spec)
    oracle = Oracle(spec)
    a, b = _grid(spec, 21)
    oracle(a, b)
    ref_act = [np.asarray(r.activation_degree).reshape(a.shape)
               for r in oracle.engine.rule_blocks[0].rules]
    for idx in np.ndindex(a.shape):
        tr = ctrl.trace(float(a[idx]), float(b[idx]))
        for r, rt in enumerate(tr.rules):
            assert abs(rt.activation - ref_act[r][idx]) <= TOL, (name, idx, r)


# --- (b) random systems ---------------------------------------------------------------------


def _check_agreement(spec: ControllerSpec, cols: list[np.ndarray]) -> None:
    ctrl = cf.compile_spec(spec)
    oracle = Oracle(spec)
    ref = oracle(*cols)
    ref_act = [np.broadcast_to(np.asarray(r.activation_degree, dtype=np.float64), ref.shape)
               for r in oracle.engine.rule_blocks[0].rules]
    no_fire = np.isnan(ref)
    fallback = spec.fallback_value()
    n = ref.size

    batch = ctrl.evaluate_batch(*cols)
    assert batch.shape == ref.shape
    _assert_close(batch[~no_fire], ref[~no_fire], "evaluate_batch")
    assert np.all(batch[no_fire] == fallback), "no-fire points must give the fallback"
    assert ctrl.stats.no_fire == int(no_fire.sum())

    before = ctrl.stats.no_fire
    for p in range(n):
        x = [float(c[p]) for c in cols]
        y = ctrl.evaluate(*x)
        tr = ctrl.trace(*x)
        if no_fire[p]:
            assert y == fallback, f"evaluate at {x}: {y!r}, expected fallback {fallback!r}"
            assert tr.output == fallback
            assert tr.fired is False
        else:
            _assert_close(y, ref[p], f"evaluate at {x}")
            _assert_close(tr.output, ref[p], f"trace at {x}")
            assert tr.fired is True
        for r, rt in enumerate(tr.rules):
            assert abs(rt.activation - ref_act[r][p]) <= TOL, (
                f"rule {r + 1} activation at {x}: ours {rt.activation!r}, "
                f"fuzzylite {ref_act[r][p]!r}")
    # each scalar path counts each of its no-fire points once
    assert ctrl.stats.no_fire - before == 2 * int(no_fire.sum())


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_systems_match_fuzzylite(data: st.DataObject) -> None:
    spec = data.draw(controller_specs(), label="spec")
    cols = data.draw(points(spec, 1, 20), label="points")
    _check_agreement(spec, cols)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_random_systems_with_gaps_match_fuzzylite(data: st.DataObject) -> None:
    """Only triangles and trapezoids: points where no rule fires are common here."""
    spec = data.draw(controller_specs(kinds=("triangular", "trapezoidal")), label="spec")
    cols = data.draw(points(spec, 5, 20), label="points")
    _check_agreement(spec, cols)


@pytest.mark.parametrize("kind", MF_KINDS)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_each_membership_kind_matches_fuzzylite(kind: str, data: st.DataObject) -> None:
    """Systems built from a single MF kind, so each kind is exercised on its own."""
    spec = data.draw(controller_specs(kinds=(kind,)), label="spec")
    cols = data.draw(points(spec, 1, 20), label="points")
    _check_agreement(spec, cols)


def test_oracle_detects_a_wrong_engine() -> None:
    """The differential check is able to fail: a consequent 1e-9 off is caught."""
    spec = cf.preset("f_Ed")
    data = spec.model_dump()
    for term in data["output"]["terms"]:
        if term["name"] == "increase":
            term["consequent"]["value"] += 1e-9
    other = ControllerSpec.model_validate(data)
    a, b = _grid(spec, 11)
    with pytest.raises(AssertionError, match="disagree"):
        _assert_close(cf.compile_spec(other).evaluate_batch(a, b), Oracle(spec)(a, b), "x")
