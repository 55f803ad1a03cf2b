"""The ``exotune experiment paper`` command: the paper's protocol on the simulator."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pydantic import ValidationError
from tqdm import tqdm

from sim_device.experiment import run_patient, run_population, summarize
from sim_device.params import ModelParams
from sim_device.report import write_figure, write_population, write_results, write_tables
from sim_device.settings import TuningProfile
from sim_device.tasks import SCENARIOS, TASKS


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    exp = sub.add_parser("experiment", help="run experiments on the simulated device")
    cmds = exp.add_subparsers(dest="experiment_command", required=True, metavar="EXPERIMENT")
    p = cmds.add_parser("paper", help="the paper's 3 tasks x 3 scenarios, fuzzy vs manual")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--patients", type=int, default=0,
                   help="also run N virtual patients and report the distribution of r")
    p.add_argument("--profile", type=Path, default=None,
                   help="a tuning profile JSON (controllers, device, tuner); default: the "
                        "paper's presets")
    p.add_argument("--workers", type=int, default=2, help="processes for --patients")
    p.set_defaults(handler=cmd_paper)


def _profile(path: Path | None) -> TuningProfile:
    if path is None:
        return TuningProfile()
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"cannot read profile {path}: {exc.strerror}") from None
    try:
        return TuningProfile.model_validate_json(text)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
                             for e in exc.errors()[:5])
        raise ValueError(f"profile {path} is not valid: {problems}") from None


def cmd_paper(args: argparse.Namespace) -> int:
    if args.seed < 0 or args.patients < 0 or args.workers < 1:
        raise ValueError("--seed and --patients must be >= 0, --workers >= 1")
    profile = _profile(args.profile)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    params = ModelParams()
    started = time.perf_counter()
    cells_total = len(TASKS) * len(SCENARIOS)
    with tqdm(total=cells_total, desc="paper protocol", unit="cell", file=sys.stderr) as bar:
        cells, trials = run_patient(params, profile, args.seed, progress=bar.update, keep=True)
    extra: dict[str, object] = {"elapsed_s": time.perf_counter() - started}
    written = [*write_tables(out, cells), write_figure(out, trials)]
    if args.patients:
        with tqdm(total=args.patients, desc="virtual patients", unit="patient",
                  file=sys.stderr) as bar:
            population = run_population(args.patients, profile, args.seed, args.workers,
                                        progress=bar.update)
        summary = summarize(population)
        extra["population"] = {"n": args.patients, "seeds": [args.seed + 1 + i for i in
                                                           range(args.patients)],
                               "summary": summary}
        written += write_population(out, summary, population)
    written.insert(0, write_results(out, cells, args.seed, params,
                                    profile.model_dump_json(), extra))
    print((out / "tables.md").read_text())
    for path in written:
        print(f"wrote {path}")
    return 0
