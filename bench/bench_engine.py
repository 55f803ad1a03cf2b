"""Benchmark of the core_fuzzy engine against pyfuzzylite, simpful, plain Python and numpy.

Run: ``.venv/bin/python bench/bench_engine.py`` (about a minute). Measures, on both paper
presets (f_Ed, f_Eo): microseconds per scalar controller call and nanoseconds per point of a
100,000-point batch, checks that every peer computes the same numbers, prints a Markdown
report and writes it to ``bench/results/``.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import io
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import core_fuzzy as cf  # noqa: E402
from core_fuzzy import kernels as K  # noqa: E402
from core_fuzzy.spec import ControllerSpec  # noqa: E402

if TYPE_CHECKING:
    import fuzzylite as fl
    import simpful as sf

PRESETS = ("f_Ed", "f_Eo")
N_BATCH = 100_000
TARGET_SCALAR_US = 1.0
TARGET_BATCH_NS = 5.0


# --- timing --------------------------------------------------------------------------------


MEDIANS: dict[str, list[float]] = {}  # label -> medians of the timed runs, for the notes


def best_of(fn: Callable[[], object], repeat: int, label: str = "") -> float:
    """The shortest of ``repeat`` timed runs of fn(), in seconds (after one warm-up run); with
    a label, the median is kept in MEDIANS too."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    if label:
        MEDIANS.setdefault(label, []).append(float(np.median(times)))
    return min(times)


def scalar_us(call: Callable[[float, float], float], points: Sequence[tuple[float, float]],
              repeat: int) -> float:
    """Microseconds per call of call(a, b) over the points, best of repeat passes."""

    def run() -> None:
        for a, b in points:
            call(a, b)

    return best_of(run, repeat) / len(points) * 1e6


# --- peers ---------------------------------------------------------------------------------


def _gaussians(spec: ControllerSpec) -> None:
    for v in spec.inputs:
        for t in v.terms:
            if t.mf.kind != "gaussian":
                raise ValueError("the peers are written for the Gaussian presets")


def _rule_table(spec: ControllerSpec) -> list[tuple[list[tuple[int, float, float]], float, float]]:
    """Per rule: [(input index, center, sigma) per clause], weight, constant consequent."""
    idx = {v.name: i for i, v in enumerate(spec.inputs)}
    consts = {t.name: t.consequent.value for t in spec.output.terms}  # type: ignore[union-attr]
    table = []
    for r in spec.rules:
        clauses = []
        for c in r.when:
            mf = spec.input(c.input).term(c.term).mf
            clauses.append((idx[c.input], mf.center, mf.sigma))  # type: ignore[union-attr]
        table.append((clauses, r.weight, consts[r.then]))
    return table


def python_controller(spec: ControllerSpec) -> Callable[[float, float], float]:
    """The controller as a plain-Python function of math calls (clip, Gaussians, product,
    weighted average), unrolled from the spec."""
    _gaussians(spec)
    (lo1, hi1), (lo2, hi2) = (v.range for v in spec.inputs)
    terms = [[(t.mf.center, t.mf.sigma) for t in v.terms] for v in spec.inputs]  # type: ignore[union-attr]
    pos = {(v.name, t.name): j for v in spec.inputs for j, t in enumerate(v.terms)}
    rules = [(pos[(r.when[0].input, r.when[0].term)], pos[(r.when[1].input, r.when[1].term)],
              r.weight, spec.output.term(r.then).consequent.value)  # type: ignore[union-attr]
             for r in spec.rules]
    fallback = spec.fallback_value()
    exp = math.exp

    def f(a: float, b: float) -> float:
        a = lo1 if a < lo1 else hi1 if a > hi1 else a
        b = lo2 if b < lo2 else hi2 if b > hi2 else b
        m1 = [exp(-(a - c) * (a - c) / (2.0 * s * s)) for c, s in terms[0]]
        m2 = [exp(-(b - c) * (b - c) / (2.0 * s * s)) for c, s in terms[1]]
        num = den = 0.0
        for i, j, w, z in rules:
            act = w * (m1[i] * m2[j])
            num += act * z
            den += act
        return num / den if den > 0.0 else fallback

    return f


def numpy_controller(spec: ControllerSpec) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """The controller as whole-array numpy expressions."""
    _gaussians(spec)
    table = _rule_table(spec)
    ranges = [v.range for v in spec.inputs]
    fallback = spec.fallback_value()

    def f(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
        xs = [np.clip(x1, *ranges[0]), np.clip(x2, *ranges[1])]
        memo: dict[tuple[int, float, float], np.ndarray] = {}
        num = np.zeros(x1.shape)
        den = np.zeros(x1.shape)
        for clauses, w, z in table:
            prod: np.ndarray | None = None
            for key in clauses:
                if key not in memo:
                    i, c, s = key
                    memo[key] = np.exp(-np.square(xs[i] - c) / (2.0 * s * s))
                prod = memo[key] if prod is None else prod * memo[key]
            act = w * prod  # type: ignore[operator]
            num += act * z
            den += act
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0.0, num / den, fallback)

    return f


def fuzzylite_engine(spec: ControllerSpec) -> fl.Engine:
    """The same controller built with the pyfuzzylite 8 API: Gaussian terms, Constant
    outputs, AlgebraicProduct conjunction, WeightedAverage TakagiSugeno, no aggregation,
    inputs with lock_range (clipped)."""
    import fuzzylite as fl

    _gaussians(spec)
    inputs = [fl.InputVariable(name=v.name, minimum=v.range[0], maximum=v.range[1],
                               lock_range=True,
                               terms=[fl.Gaussian(t.name, t.mf.center, t.mf.sigma)  # type: ignore[union-attr]
                                      for t in v.terms])
              for v in spec.inputs]
    output = fl.OutputVariable(
        name=spec.output.name, minimum=spec.output.range[0], maximum=spec.output.range[1],
        lock_range=False, default_value=fl.nan, aggregation=None,
        defuzzifier=fl.WeightedAverage("TakagiSugeno"),
        terms=[fl.Constant(t.name, t.consequent.value)  # type: ignore[union-attr]
               for t in spec.output.terms])
    rules = [fl.Rule.create(
        "if " + " and ".join(f"{c.input} is {c.term}" for c in r.when)
        + f" then {spec.output.name} is {r.then} with {r.weight!r}") for r in spec.rules]
    block = fl.RuleBlock(name="rules", conjunction=fl.AlgebraicProduct(), disjunction=None,
                         implication=None, activation=fl.General(), rules=rules)
    return fl.Engine(name=spec.name, input_variables=inputs, output_variables=[output],
                     rule_blocks=[block])


def simpful_system(spec: ControllerSpec) -> sf.FuzzySystem:
    """The same controller in simpful 2.12: Sugeno inference with product AND (simpful does
    not clip inputs, so it is fed points inside the ranges)."""
    import simpful as sf

    _gaussians(spec)
    fs = sf.FuzzySystem(operators=["AND_PRODUCT"], show_banner=False, verbose=False)
    for v in spec.inputs:
        sets = [sf.FuzzySet(function=sf.Gaussian_MF(t.mf.center, t.mf.sigma), term=t.name)  # type: ignore[union-attr]
                for t in v.terms]
        fs.add_linguistic_variable(v.name, sf.LinguisticVariable(
            sets, concept=v.name, universe_of_discourse=list(v.range)))
    for t in spec.output.terms:
        fs.set_crisp_output_value(t.name, t.consequent.value, verbose=False)  # type: ignore[union-attr]
    fs.add_rules([
        "IF " + " AND ".join(f"({c.input} IS {c.term})" for c in r.when)
        + f" THEN ({spec.output.name} IS {r.then})" for r in spec.rules], verbose=False)
    return fs


# --- report --------------------------------------------------------------------------------


def machine_info() -> dict[str, str]:
    import llvmlite
    import numba

    cpu = ""
    flags = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not cpu:
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = line + " "
    except OSError:
        pass
    cpu = cpu or platform.processor() or platform.machine()
    simd = "AVX-512" if " avx512f " in flags else "AVX2" if " avx2 " in flags else "?"
    versions = {}
    for mod in ("fuzzylite", "simpful"):
        try:
            from importlib.metadata import version
            versions[mod] = version("pyfuzzylite" if mod == "fuzzylite" else mod)
        except Exception:  # not installed
            versions[mod] = "not installed"
    return {
        "date": dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
        "cpu": f"{cpu} ({simd})",
        "cores": f"{os.cpu_count()} logical; numba {numba.get_num_threads()} threads, "
                 f"{numba.threading_layer()} layer",
        "os": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": f"{numba.__version__} (llvmlite {llvmlite.__version__})",
        "pyfuzzylite": versions["fuzzylite"],
        "simpful": versions["simpful"],
    }


_COMPILE_SNIPPET = """
import time
t0 = time.perf_counter()
import numpy as np
import core_fuzzy as cf
t1 = time.perf_counter()
c = cf.compile_spec(cf.preset("f_Ed"))
c.evaluate(0.3, 5.0)
t2 = time.perf_counter()
c.evaluate_batch(np.array([0.3, 0.7]), np.array([5.0, 9.0]))
t3 = time.perf_counter()
c.trace(0.3, 5.0)
t4 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, t4 - t3)
"""


def compile_times() -> dict[str, list[float]]:
    """Seconds for: import, first evaluate, first evaluate_batch, first trace, in a fresh
    interpreter, with an empty numba cache (cold: everything compiles) and then with the
    cache it left (warm: what every later start pays)."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for label in ("cold", "warm"):
            res = subprocess.run([sys.executable, "-c", _COMPILE_SNIPPET], env=env, cwd=ROOT,
                                 capture_output=True, text=True, check=True)
            out[label] = [float(v) for v in res.stdout.split()]
    return out


def fmt(v: float, digits: int = 3) -> str:
    if not math.isfinite(v):
        return "n/a"
    return f"{v:.{digits}g}" if v < 100 else f"{v:,.0f}"


def table(title: str, unit: str, rows: list[tuple[str, list[float], list[float]]],
          note: str) -> list[str]:
    """rows: (engine, [value per preset], [max |diff| vs core_fuzzy per preset])."""
    base = rows[0][1]
    head = [f"| {title} | " + " | ".join(f"{p} ({unit})" for p in PRESETS)
            + " | " + " | ".join(f"x vs core_fuzzy ({p})" for p in PRESETS)
            + " | max abs diff vs core_fuzzy |",
            "|---" * (1 + 2 * len(PRESETS) + 1) + "|"]
    for name, vals, diffs in rows:
        ratios = [v / b for v, b in zip(vals, base, strict=True)]
        d = max(diffs) if diffs else math.nan
        diff = ("(reference)" if name == rows[0][0] else f"{d:.1e}" if math.isfinite(d)
                else "-")
        head.append(f"| {name} | " + " | ".join(fmt(v) for v in vals) + " | "
                    + " | ".join(f"{r:.3g}x" for r in ratios) + f" | {diff} |")
    return [*head, "", note, ""]


# --- main ----------------------------------------------------------------------------------


def bench_preset(name: str, rng: np.random.Generator, rep: int, n_scalar: int,
                 n_slow: int) -> tuple[dict[str, float], dict[str, float], dict[str, float],
                                       dict[str, float]]:
    """(scalar us, scalar max diff, batch ns/point, batch max diff) per engine on one preset;
    the differences are against core_fuzzy's evaluate_batch on the same points."""
    import numba

    spec = cf.preset(name)
    ctrl = cf.compile_spec(spec)
    (lo1, hi1), (lo2, hi2) = (v.range for v in spec.inputs)
    x1 = rng.uniform(lo1, hi1, N_BATCH)
    x2 = rng.uniform(lo2, hi2, N_BATCH)
    pts = list(zip(x1[:n_scalar].tolist(), x2[:n_scalar].tolist(), strict=True))
    ref = ctrl.evaluate_batch(x1, x2)
    scal: dict[str, float] = {}
    sdiff: dict[str, float] = {}
    bat: dict[str, float] = {}
    bdiff: dict[str, float] = {}

    def check(call: Callable[[float, float], float], some: Sequence[tuple[float, float]]
              ) -> float:
        return max(abs(call(a, b) - ref[i]) for i, (a, b) in enumerate(some))

    # scalar ----------------------------------------------------------------------------
    scal["noop"] = scalar_us(lambda a, b: a, pts, rep)
    sdiff["noop"] = math.nan
    ev = ctrl.evaluate
    scal["core"] = scalar_us(ev, pts, rep)
    sdiff["core"] = check(ev, pts)
    k2, ints, floats = K.eval_point2, ctrl.I, ctrl.F
    scal["kernel"] = scalar_us(lambda a, b: k2(ints, floats, a, b), pts, rep)
    sdiff["kernel"] = check(lambda a, b: k2(ints, floats, a, b), pts)
    py = python_controller(spec)
    scal["python"] = scalar_us(py, pts, rep)
    sdiff["python"] = check(py, pts)
    eng = fuzzylite_engine(spec)
    v1, v2 = eng.input_variables
    out = eng.output_variables[0]

    def fl_call(a: float, b: float) -> float:
        v1.value = a
        v2.value = b
        eng.process()
        return float(np.asarray(out.value).reshape(-1)[0])

    few = pts[:n_slow]
    scal["fuzzylite"] = scalar_us(fl_call, few, max(1, rep // 3))
    sdiff["fuzzylite"] = check(fl_call, few)
    with contextlib.redirect_stdout(io.StringIO()):  # simpful prints its model type
        fs = simpful_system(spec)
        fs.set_variable(spec.input_names[0], lo1, verbose=False)
        fs.set_variable(spec.input_names[1], lo2, verbose=False)
        fs.Sugeno_inference([spec.output.name])
    oname = spec.output.name
    n1, n2 = spec.input_names

    def sf_call(a: float, b: float) -> float:
        fs.set_variable(n1, a, verbose=False)
        fs.set_variable(n2, b, verbose=False)
        return float(fs.Sugeno_inference([oname])[oname])

    few_sf = pts[:max(50, n_slow // 4)]
    scal["simpful"] = scalar_us(sf_call, few_sf, 1)
    sdiff["simpful"] = check(sf_call, few_sf)

    # batch -----------------------------------------------------------------------------
    def per_point(fn: Callable[[], object], r: int = 3 * rep, label: str = "") -> float:
        return best_of(fn, r, label) / N_BATCH * 1e9

    bat["core"] = per_point(lambda: ctrl.evaluate_batch(x1, x2), label="core")
    bdiff["core"] = 0.0
    X = np.stack([x1, x2])
    kout = np.empty(N_BATCH)
    kst = np.empty(N_BATCH, dtype=np.int8)
    bat["kernel"] = per_point(lambda: K.eval_batch(ints, floats, X, kout, kst), label="kernel")
    bdiff["kernel"] = float(np.max(np.abs(kout - ref)))
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        bat["core1"] = per_point(lambda: ctrl.evaluate_batch(x1, x2))
        bdiff["core1"] = float(np.max(np.abs(ctrl.evaluate_batch(x1, x2) - ref)))
    finally:
        numba.set_num_threads(threads)
    npf = numpy_controller(spec)
    bat["numpy"] = per_point(lambda: npf(x1, x2), r=rep)
    bdiff["numpy"] = float(np.max(np.abs(npf(x1, x2) - ref)))

    def fl_batch() -> np.ndarray:
        v1.value = x1
        v2.value = x2
        eng.process()
        return np.asarray(out.value)

    bat["fuzzylite"] = per_point(fl_batch, r=max(1, rep // 2))
    bdiff["fuzzylite"] = float(np.max(np.abs(fl_batch() - ref)))
    sub = N_BATCH // 50  # simpful: a Python loop over a 2,000-point subset, scaled

    def sf_batch() -> np.ndarray:
        return np.array([sf_call(a, b) for a, b in zip(x1[:sub], x2[:sub], strict=True)])

    bat["simpful"] = best_of(sf_batch, 1) / sub * 1e9
    bdiff["simpful"] = float(np.max(np.abs(sf_batch() - ref[:sub])))
    return scal, sdiff, bat, bdiff


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    ap.add_argument("--no-compile", action="store_true", help="skip the compile-time runs")
    args = ap.parse_args(argv)
    rep = 2 if args.quick else 7
    n_scalar = 2_000 if args.quick else 20_000
    n_slow = 300 if args.quick else 2_000  # pyfuzzylite and simpful scalar: slow peers
    rng = np.random.default_rng(2024)
    info = machine_info()
    print(f"core_fuzzy benchmark, {info['date']}, {info['cpu']}", flush=True)
    ctimes = None if args.no_compile else compile_times()
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    scal: dict[str, list[float]] = {}
    sdiff: dict[str, list[float]] = {}
    bat: dict[str, list[float]] = {}
    bdiff: dict[str, list[float]] = {}
    for name in PRESETS:
        res = bench_preset(name, rng, rep, n_scalar, n_slow)
        for store, got in zip((scal, sdiff, bat, bdiff), res, strict=True):
            for k, v in got.items():
                store.setdefault(k, []).append(v)
        print(f"  {name}: evaluate {scal['core'][-1]:.3f} us, evaluate_batch "
              f"{bat['core'][-1]:.2f} ns/pt", flush=True)

    names = {
        "noop": "Python loop calling a no-op `f(a, b)` (floor)",
        "core": "core_fuzzy `Controller.evaluate` / `evaluate_batch`",
        "kernel": "core_fuzzy kernel alone (`eval_point2` / `eval_batch`)",
        "core1": "core_fuzzy `evaluate_batch`, 1 thread",
        "python": "plain Python (`math.exp` loop)",
        "numpy": "plain numpy (whole-array expressions)",
        "fuzzylite": "pyfuzzylite 8 (`Engine.process`)",
        "simpful": "simpful 2.12 (`Sugeno_inference`)",
    }
    lines = ["## core_fuzzy engine", "",
             f"Measured {info['date']} by `bench/bench_engine.py` on: {info['cpu']}; "
             f"{info['cores']}; {info['os']}; Python {info['python']}, numpy {info['numpy']}, "
             f"numba {info['numba']}, pyfuzzylite {info['pyfuzzylite']}, "
             f"simpful {info['simpful']}.", ""]
    srows = [(names[k], scal[k], sdiff[k])
             for k in ("core", "kernel", "noop", "python", "fuzzylite", "simpful")]
    lines += table("scalar, one call", "us/call", srows,
                   f"Per call from a Python loop over {n_scalar:,} random in-range points "
                   f"(pyfuzzylite {n_slow:,}, simpful {max(50, n_slow // 4):,}), best of "
                   f"{rep} passes (the no-op row is the loop's own cost). Target: core_fuzzy "
                   f"<= {TARGET_SCALAR_US} us.")
    brows = [(names[k], bat[k], bdiff[k])
             for k in ("core", "kernel", "core1", "numpy", "fuzzylite", "simpful")]
    lines += table("batch, 100,000 points", "ns/point", brows,
                   f"One call on {N_BATCH:,} random in-range points, best of {3 * rep} "
                   "(numpy, pyfuzzylite fewer); simpful has no batch mode, so it is a Python "
                   f"loop over the first {N_BATCH // 50:,} points, scaled. `evaluate_batch` "
                   "includes its checks and the stacking of the inputs into one array. Medians "
                   "of the same runs: evaluate_batch "
                   + " / ".join(f"{v / N_BATCH * 1e9:.2f}" for v in MEDIANS["core"])
                   + ", kernel " + " / ".join(f"{v / N_BATCH * 1e9:.2f}" for v in MEDIANS["kernel"])
                   + f" ns/point. Target: core_fuzzy <= {TARGET_BATCH_NS} ns/point.")
    if ctimes:
        lab = ("import", "first evaluate", "first evaluate_batch", "first trace")
        lines += ["| compile / first call (s) | " + " | ".join(lab) + " | total |",
                  "|---" * (len(lab) + 2) + "|"]
        for k, v in ctimes.items():
            desc = ("cold: empty numba cache, every kernel compiles" if k == "cold"
                    else "warm: kernels loaded from numba's on-disk cache")
            lines.append(f"| {desc} | " + " | ".join(f"{t:.2f}" for t in v)
                         + f" | {sum(v):.2f} |")
        lines.append("")
    ok_s = max(scal["core"]) <= TARGET_SCALAR_US
    ok_b = max(bat["core"]) <= TARGET_BATCH_NS
    lines.append(f"Targets: scalar {'met' if ok_s else 'MISSED'} "
                 f"({max(scal['core']):.3f} us), batch {'met' if ok_b else 'MISSED'} "
                 f"({max(bat['core']):.2f} ns/point).")
    report = "\n".join(lines) + "\n"
    print()
    print(report)
    results = ROOT / "bench" / "results"
    results.mkdir(exist_ok=True)
    path = results / f"bench_engine-{dt.datetime.now().strftime('%Y%m%d-%H%M%S')}.md"
    path.write_text(report)
    print(f"written to {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
