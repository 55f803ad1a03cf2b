"""Simulator benchmark: compile time, the paper's full protocol, 100 virtual patients, and the
compiled 1 kHz step against the same step run as plain Python (numba's py_func)."""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COLD = """
import time
t = time.perf_counter()
from sim_device.experiment import run_patient
from sim_device.params import ModelParams
from sim_device.settings import TuningProfile
t_import = time.perf_counter() - t
t = time.perf_counter()
run_patient(ModelParams(), TuningProfile(), 0)
print(t_import, time.perf_counter() - t)
"""


def first_run(cache_dir: str) -> tuple[float, float]:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    out = subprocess.run([sys.executable, "-c", COLD], env=env, capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout.split()
    return float(out[0]), float(out[1])


def main() -> None:
    from sim_device import model as M
    from sim_device.device import SimulatedDevice
    from sim_device.experiment import run_patient, run_population
    from sim_device.params import ModelParams
    from sim_device.settings import TuningProfile

    rows: list[tuple[str, str, str]] = []
    with tempfile.TemporaryDirectory() as cache:
        imp, cold = first_run(cache)
        imp2, warm = first_run(cache)
    rows.append(("first protocol run, empty numba cache (compiles)", f"{cold:.2f} s",
                 f"imports {imp:.2f} s"))
    rows.append(("first protocol run, warm on-disk cache", f"{warm:.2f} s",
                 f"imports {imp2:.2f} s"))

    profile = TuningProfile()
    run_patient(ModelParams(), profile, 0)
    times = []
    for _ in range(5):
        t = time.perf_counter()
        run_patient(ModelParams(), profile, 0)
        times.append(time.perf_counter() - t)
    rows.append(("full protocol: 9 cells x fuzzy+manual x 30 s at 1 kHz (+ calibration)",
                 f"{statistics.median(times):.3f} s", "median of 5; target <= 0.3 s"))

    t = time.perf_counter()
    run_population(100, profile, 0, workers=2)
    rows.append(("100 virtual patients x full protocol, 2 processes",
                 f"{time.perf_counter() - t:.1f} s", "target <= 30 s"))

    dev = SimulatedDevice("vertical", seed=0)
    n = 30_000
    plan = dev._period_plan[np.arange(n) % dev._period_plan.shape[0]]
    noise = np.random.default_rng(0).standard_normal((n, 4))
    out = np.empty((n, len(M.CHANNELS)))
    state = dev._s.copy()
    M.advance(dev._p, state, plan, noise, dev._sos_bp, dev._sos_env, out)
    t = time.perf_counter()
    M.advance(dev._p, dev._s.copy(), plan, noise, dev._sos_bp, dev._sos_env, out)
    compiled = (time.perf_counter() - t) / n
    m = 2_000
    # The same source run by the interpreter: numba keeps the Python function as py_func.
    import sim_device.model as model_module

    saved = {name: getattr(model_module, name) for name in
             ("_stop_torque", "_biquad", "_band", "pad_voltage", "effort", "command_speed")}
    try:
        for name, fn in saved.items():
            setattr(model_module, name, fn.py_func)
        import core_fuzzy.intention as intention

        saved_step = intention.intention_step
        model_module.intention_step = saved_step.py_func
        s_py = dev._s.copy().view(np.recarray)
        t = time.perf_counter()
        M.advance.py_func(dev._p.view(np.recarray), s_py, plan[:m], noise[:m], dev._sos_bp,
                          dev._sos_env, out[:m])
        python = (time.perf_counter() - t) / m
    finally:
        for name, fn in saved.items():
            setattr(model_module, name, fn)
        model_module.intention_step = saved_step
    rows.append(("one 1 kHz step, compiled (numba)", f"{compiled * 1e6:.3f} us", ""))
    rows.append(("one 1 kHz step, same code as plain Python", f"{python * 1e6:.1f} us",
                 f"x{python / compiled:.0f} slower"))

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numba

    lines = [f"Simulator benchmark, {date.today().isoformat()}, {cpu}, {os.cpu_count()} cores, "
             f"Python {platform.python_version()}, numpy {np.__version__}, "
             f"numba {numba.__version__}", "", "| measurement | value | note |",
             "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    text = "\n".join(lines)
    print(text)
    results = ROOT / "bench" / "results"
    results.mkdir(exist_ok=True)
    (results / "bench_sim.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
