"""The ``exotune fuzzy`` commands: eval, check, convert, plot, and the presets demo."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import TextIO

import numpy as np

from core_fuzzy.checks import check, has_errors
from core_fuzzy.engine import Controller, compile_spec
from core_fuzzy.errors import FuzzyError
from core_fuzzy.loading import load_spec
from core_fuzzy.presets import PRESETS
from core_fuzzy.tuner import GainTuner

SOURCE_HELP = "a .fis, .fcl, .fll or .json file, or preset:f_Ed / preset:f_Eo"


class CliError(Exception):
    """A user mistake on the command line: printed without a traceback, exit code 2."""


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``fuzzy`` command group to the top-level parser."""
    fuzzy = sub.add_parser("fuzzy", help="evaluate, check, convert and plot TSK controllers")
    cmds = fuzzy.add_subparsers(dest="fuzzy_command", required=True, metavar="COMMAND")

    p = cmds.add_parser("eval", help="evaluate a controller at the points of a CSV file")
    p.add_argument("source", help=SOURCE_HELP)
    p.add_argument("--points", required=True, type=Path,
                   help="CSV file whose header names the inputs (one row per point)")
    p.set_defaults(handler=cmd_eval)

    p = cmds.add_parser("check", help="run the rule-base checks; exit code 1 on any error")
    p.add_argument("source", help=SOURCE_HELP)
    p.add_argument("--json", action="store_true", help="print the findings as JSON")
    p.add_argument("--epsilon", type=float, default=0.05,
                   help="weakest acceptable best firing degree (default 0.05)")
    p.set_defaults(handler=cmd_check)

    p = cmds.add_parser("convert", help="convert between .fis, .fcl, .fll and .json")
    p.add_argument("input", help=SOURCE_HELP)
    p.add_argument("output", type=Path, help="target file; the format follows its extension")
    p.set_defaults(handler=cmd_convert)

    p = cmds.add_parser("plot", help="membership functions and control surface as PNG")
    p.add_argument("source", help=SOURCE_HELP)
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.set_defaults(handler=cmd_plot)

    demo = sub.add_parser("demo", help="check, plot and exercise the paper's two controllers")
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    demo.set_defaults(handler=cmd_demo)


def _read_points(path: Path, controller: Controller) -> np.ndarray:
    try:
        handle: TextIO = path.open(newline="")
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc.strerror}") from None
    with handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise CliError(f"{path}: the file is empty; the first line must name the inputs")
        header = [h.strip() for h in header]
        names = list(controller.input_names)
        unknown = [h for h in header if h not in names]
        missing = [n for n in names if n not in header]
        if unknown or missing:
            parts = []
            if missing:
                parts.append(f"missing input column(s) {', '.join(missing)}")
            if unknown:
                parts.append(f"unknown column(s) {', '.join(unknown)}")
            raise CliError(f"{path}, line 1: {'; '.join(parts)}; {controller.name} takes "
                           f"{', '.join(names)}")
        if len(set(header)) != len(header):
            raise CliError(f"{path}, line 1: a column name appears twice")
        cols = [header.index(n) for n in names]
        rows: list[list[float]] = []
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise CliError(f"{path}, line {line_no}: {len(row)} values, expected "
                               f"{len(header)}")
            values = []
            for name, c in zip(names, cols, strict=True):
                cell = row[c].strip()
                try:
                    v = float(cell)
                except ValueError:
                    raise CliError(f"{path}, line {line_no}, column {name}: {cell!r} is not "
                                   "a number") from None
                if not np.isfinite(v):
                    raise CliError(f"{path}, line {line_no}, column {name}: {cell!r} is not "
                                   "a finite number")
                values.append(v)
            rows.append(values)
    return np.array(rows, dtype=np.float64).reshape(-1, len(names))


def cmd_eval(args: argparse.Namespace) -> int:
    controller = compile_spec(load_spec(args.source))
    points = _read_points(args.points, controller)
    y = controller.evaluate_batch(*points.T) if len(points) else np.empty(0)
    out = csv.writer(sys.stdout, lineterminator="\n")
    out.writerow([*controller.input_names, controller.output_name])
    for row, value in zip(points, y, strict=True):
        out.writerow([repr(float(v)) for v in row] + [repr(float(value))])
    if controller.stats.no_fire:
        print(f"note: no rule fired at {controller.stats.no_fire} point(s); the fallback "
              f"{controller.fallback!r} was output there", file=sys.stderr)
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    spec = load_spec(args.source)
    try:
        findings = check(spec, epsilon=args.epsilon)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps([f.model_dump() for f in findings], indent=2))
    else:
        errors = sum(f.severity == "error" for f in findings)
        warnings = len(findings) - errors
        for f in findings:
            print(f)
        print(f"{spec.name}: {errors} error(s), {warnings} warning(s)")
    return 1 if has_errors(findings) else 0


def cmd_convert(args: argparse.Namespace) -> int:
    from core_fuzzy import formats

    spec = load_spec(args.input)
    formats.write(spec, args.output)
    print(f"wrote {args.output}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from core_fuzzy.plots import plot_controller

    for path in plot_controller(compile_spec(load_spec(args.source)), args.out):
        print(f"wrote {path}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job until the server exists: the paper's controllers, checked and shown."""
    from core_fuzzy.plots import plot_controller

    print("exotune: the paper's TSK gain tuners (DESIGN.md defaults)\n")
    controllers = {name: compile_spec(make()) for name, make in PRESETS.items()}
    for name, c in controllers.items():
        findings = check(c.spec)
        errors = sum(f.severity == "error" for f in findings)
        print(f"{name}({', '.join(c.input_names)}): {len(c.spec.rules)} rules, "
              f"{errors} error(s), {len(findings) - errors} warning(s)")
        for f in findings:
            print(f"  {f}")
        for path in plot_controller(c, args.out):
            print(f"  wrote {path}")
    print("\nA wearer who wants to move while the gain is low: why the dominant gain rises")
    trace = controllers["f_Ed"].trace(0.9, 4.0)
    for r in trace.top(3):
        print(f"  {r.normalized:6.1%}  {r.text}  (-> {r.consequent:+.2f})")
    print(f"  output δG_d = {trace.output:+.3f} per period")
    print("\nTuner on a scripted sequence (0.1 s periods): rest, flex, fight, rest")
    tuner = GainTuner(controllers["f_Ed"], controllers["f_Eo"])
    script = ([(0.05, 2.0, 2.0, None)] * 5 + [(0.95, 45.0, 5.0, "bicep")] * 10
              + [(0.6, 25.0, 40.0, None)] * 5 + [(0.05, 2.0, 2.0, None)] * 10)
    print("   t[s]   I_h  E_b  E_t  dominant  gain_b  gain_t")
    for k, (i_h, e_b, e_t, active) in enumerate(script):
        step = tuner.step(i_h, e_b, e_t, active)
        if k % 5 == 4:
            print(f"  {0.1 * (k + 1):5.1f}  {i_h:4.2f} {e_b:4.0f} {e_t:4.0f}  {step.dominant:8s}"
                  f"  {step.gain_bicep:6.2f}  {step.gain_tricep:6.2f}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run a parsed ``fuzzy``/``demo`` command, turning user errors into messages."""
    try:
        return int(args.handler(args))
    except (CliError, FuzzyError, ValueError, KeyError, OSError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
        print(f"error: {message}", file=sys.stderr)
        return 2
