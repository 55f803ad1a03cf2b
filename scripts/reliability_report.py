"""Run the reliability, security and schemathesis suites and write docs/reliability.md: one table
of what was tried, how often, and what held, with the date, machine, commit and total time.

    .venv/bin/python scripts/reliability_report.py            # run everything, write the page
    .venv/bin/python scripts/reliability_report.py --from-junit run.xml   # only render a run
    .venv/bin/python scripts/reliability_report.py -- -k bad_input       # extra pytest args

The table has a row per test function (its parametrized cases together): the area (the suite
and module), what was tried (the first paragraph of the test's docstring, which by the suites'
convention says in one sentence what was tried and what must hold), how often (the sum of what
the test recorded with ``record_property("tries", n)``, else the Hypothesis examples it ran,
else its number of cases) and what held (passed / failed, and what it recorded with
``record_property("held", ...)``). Suites that do not exist yet are left out.

This file is also the pytest plugin of the run (``-p reliability_report``): it records each
test's docstring as a junit property, since junit XML has no place for one.
"""

from __future__ import annotations

import argparse
import base64
import inspect
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: The suites, in the table's order, and how their area is named.
SUITES = {"tests/reliability": "reliability", "tests/security": "security",
          "tests/server_schemathesis": "API fuzzing (schemathesis)"}
OUT = ROOT / "docs" / "reliability.md"
PG_ENV = "EXOTUNE_TEST_POSTGRES_URL"
#: The whole run may take this long (the suites bound their own waits; this bounds the rest).
RUN_TIMEOUT_S = 3600


# --- the pytest plugin ----------------------------------------------------------------------


def summary(doc: str | None) -> str:
    """The first paragraph of a docstring, on one line."""
    if not doc:
        return ""
    first = inspect.cleandoc(doc).split("\n\n", 1)[0]
    return " ".join(first.split())


def pytest_sessionstart(session: Any) -> None:
    """Say in the XML whether PostgreSQL was there (its tests skip themselves otherwise)."""
    from _pytest.junitxml import xml_key  # where pytest keeps its junit writer

    xml = session.config.stash.get(xml_key, None)
    if xml is not None:
        xml.add_global_property("postgres", "yes" if os.environ.get(PG_ENV, "").strip()
                                else "no")


def pytest_collection_modifyitems(items: list[Any]) -> None:
    for item in items:
        function = getattr(item, "function", None)
        item.user_properties.append(("doc", summary(inspect.getdoc(function))))
        module = getattr(item, "module", None)
        item.user_properties.append(("module_doc", summary(getattr(module, "__doc__", ""))))


# --- reading a run --------------------------------------------------------------------------


@dataclass
class Row:
    """One test function and its parametrized cases."""

    area: str
    module: str
    name: str
    doc: str = ""
    module_doc: str = ""
    cases: int = 0
    outcomes: Counter[str] = field(default_factory=Counter)
    tries: int = 0
    tried: bool = False  # some case recorded tries
    examples: int = 0  # Hypothesis examples, from its statistics
    held: list[tuple[str, str]] = field(default_factory=list)  # (case, text)
    skips: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    seconds: float = 0.0


def _area(classname: str) -> tuple[str, str]:
    """(area, module) of a junit classname such as ``tests.security.test_access``."""
    parts = classname.split(".")
    for suite, label in SUITES.items():
        prefix = suite.split("/")
        if parts[:len(prefix)] == prefix:
            module = parts[len(prefix)] if len(parts) > len(prefix) else ""
            return label, module
    return parts[0], parts[-1]


def _examples(statistics: str) -> int:
    """How many examples a Hypothesis statistics text says ran (passing and failing)."""
    return sum(int(a) + int(b) for a, b in re.findall(r"(\d+) passing, (\d+) failing",
                                                      statistics))


def read_junit(path: Path) -> tuple[list[Row], dict[str, float]]:
    tree = ET.parse(path)
    root = tree.getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    rows: dict[tuple[str, str], Row] = {}
    totals = Counter[str]()
    # One entry per test item that ran Hypothesis, named by its node id, which parametrized
    # items can share (schemathesis' do): all of them count.
    stats: dict[str, int] = Counter()
    for prop in root.iter("property"):
        name = prop.get("name", "")
        if name.startswith("hypothesis-statistics-"):
            text = base64.b64decode(prop.get("value", "")).decode(errors="replace")
            stats[name.removeprefix("hypothesis-statistics-")] += _examples(text)
        elif name == "postgres":
            totals["postgres"] = 1.0 if prop.get("value") == "yes" else 0.0
    nodeids: dict[tuple[str, str], set[str]] = {}
    for suite in suites:
        totals["seconds"] += float(suite.get("time", 0) or 0)
        for case in suite.iter("testcase"):
            classname, full = case.get("classname", ""), case.get("name", "")
            base, _, param = full.partition("[")
            area, module = _area(classname)
            row = rows.setdefault((classname, base), Row(area, module, base))
            row.cases += 1
            row.seconds += float(case.get("time", 0) or 0)
            props = {p.get("name"): p.get("value", "") for p in case.iter("property")}
            row.doc = row.doc or props.get("doc", "")
            row.module_doc = row.module_doc or props.get("module_doc", "")
            if "tries" in props:
                row.tries += int(float(props["tries"]))
                row.tried = True
            else:
                row.tries += 1
            nodeids.setdefault((classname, base), set()).add(
                f"{classname.replace('.', '/')}.py::{full}")
            if props.get("held"):
                row.held.append((param.rstrip("]"), props["held"]))
            outcome = _outcome(case)
            row.outcomes[outcome] += 1
            totals[outcome] += 1
            if outcome in ("failed", "error"):
                bad = case.find("failure" if outcome == "failed" else "error")
                message = ((bad.get("message") if bad is not None else "") or "").strip()
                first = message.splitlines()[0][:160] if message else outcome
                row.failures.append(f"{param.rstrip(']')}: {first}" if param else first)
            elif outcome in ("skipped", "xfailed"):
                skipped = case.find("skipped")
                row.skips.append(((skipped.get("message") if skipped is not None else "")
                                  or "").strip())
    for key, ids in nodeids.items():
        rows[key].examples = sum(stats.get(i, 0) for i in ids)
    order = list(SUITES.values())
    ranked = sorted(rows.values(), key=lambda r: (
        order.index(r.area) if r.area in order else len(order), r.module))
    return ranked, dict(totals)


def _outcome(case: ET.Element) -> str:
    if case.find("failure") is not None:
        return "failed"
    if case.find("error") is not None:
        return "error"
    skipped = case.find("skipped")
    if skipped is not None:
        return "xfailed" if skipped.get("type") == "pytest.xfail" else "skipped"
    return "passed"


# --- rendering ------------------------------------------------------------------------------


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ").strip()


def _tried(row: Row) -> str:
    if row.doc:
        return row.doc
    words = row.name.removeprefix("test_").replace("_", " ")
    return f"{words} (no docstring; the module: {row.module_doc})" if row.module_doc else words


def _how_often(row: Row) -> str:
    cases = f"{row.cases} cases" if row.cases > 1 else ""
    if row.tried:
        total = f"{row.tries:,}".replace(",", " ")
        return f"{total} ({cases})" if cases else total
    if row.examples:
        total = f"{row.examples:,}".replace(",", " ")
        return f"{total} generated (Hypothesis)" + (f", {cases}" if cases else "")
    return cases or "1"


def _held(row: Row) -> str:
    o = row.outcomes
    ran = o["passed"] + o["failed"] + o["error"]
    if ran == 0:
        reasons = sorted({s for s in row.skips if s})
        what = "**expected failure** (xfail)" if o["xfailed"] else "skipped"
        held = sorted({text for _, text in row.held})
        return what + (f": {'; '.join(reasons)}" if reasons else "") + \
            (f"; {'; '.join(held)}" if held else "")
    bad = o["failed"] + o["error"]
    parts = ["**passed**" if not bad else
             f"**FAILED** {bad} of {ran}: {'; '.join(row.failures[:3])}"]
    if o["skipped"]:
        parts.append(f"{o['skipped']} skipped ({'; '.join(sorted(set(row.skips)))})")
    texts = {text for _, text in row.held}
    if len(texts) == 1:
        parts.append(texts.pop())
    elif texts:
        parts.append("; ".join(f"{case}: {text}" if case else text for case, text in row.held))
    return "; ".join(parts)


def _commit() -> str:
    def git(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=30)
        return done.stdout.strip() if done.returncode == 0 else ""

    rev = git("rev-parse", "--short=12", "HEAD") or "unknown"
    subject = git("log", "-1", "--format=%s")[:80]
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return f"`{rev}`" + (f" ({subject})" if subject else "") + \
        (", with uncommitted changes" if dirty else "")


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _load() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


@dataclass
class Machine:
    when: str
    cpu: str
    cores: int
    load_before: str
    load_after: str = ""
    python: str = platform.python_version()
    postgres: bool = False

    @classmethod
    def now(cls) -> Machine:
        return cls(datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"), _cpu(), os.cpu_count() or 0,
                   _load(), postgres=bool(os.environ.get(PG_ENV, "").strip()))


def render(rows: list[Row], totals: dict[str, float], machine: Machine, commit: str,
           wall_s: float, command: str) -> str:
    n = {k: int(totals.get(k, 0))
         for k in ("passed", "failed", "error", "skipped", "xfailed")}
    present = Counter(row.area for row in rows for _ in range(row.cases))
    suites = ", ".join(f"{label} ({present[label]} test cases)" if present[label] else
                       f"{label} (not run: no tests)" for label in SUITES.values())
    lines = [
        "# Reliability and security: what was tried and what held",
        "",
        "Written by `.venv/bin/python scripts/reliability_report.py`, which runs the reliability "
        "(`tests/reliability`), security (`tests/security`) and API-fuzzing "
        "(`tests/server_schemathesis`) suites with pytest and renders this table from their junit "
        "XML. What a test tried is the first paragraph of its docstring; how often is what it "
        "recorded as `tries` (requests, files, checks), else the Hypothesis examples it ran, "
        "else its number of cases; what held is its outcome and what it recorded as `held`.",
        "",
        f"- **Run**: {machine.when}, `{command}`",
        f"- **Machine**: {machine.cpu}, {machine.cores} cores, load average (1/5/15 min) "
        f"{machine.load_before} before, {machine.load_after} after; Python {machine.python}; "
        "PostgreSQL " + ("tests on (EXOTUNE_TEST_POSTGRES_URL set)" if machine.postgres
                         else "tests skipped (EXOTUNE_TEST_POSTGRES_URL not set)"),
        f"- **Commit**: {commit}",
        f"- **Suites**: {suites}",
        f"- **Total**: {wall_s:.0f} s wall; {n['passed']} passed, {n['failed']} failed, "
        f"{n['error']} errors, {n['skipped']} skipped, {n['xfailed']} expected failures",
        "",
        "| area | what was tried (and what must hold) | how often | what held | time |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        topic = row.module.removeprefix("test_").replace("_", " ")
        area = f"{row.area}: {topic}" if topic and topic not in row.area else row.area
        lines.append(f"| {_cell(area)} | {_cell(_tried(row))} | {_cell(_how_often(row))} | "
                     f"{_cell(_held(row))} | {row.seconds:.1f} s |")
    lines.append("")
    return "\n".join(lines)


# --- running --------------------------------------------------------------------------------


def _postgres() -> None:
    """Point the run at a PostgreSQL: the caller's, else (as root) the one
    scripts/ci_postgres.sh starts, as scripts/test.sh does."""
    if os.environ.get(PG_ENV, "").strip() or os.geteuid() != 0:
        return
    done = subprocess.run(["bash", "scripts/ci_postgres.sh"], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    url = done.stdout.strip().splitlines()[-1] if done.returncode == 0 and done.stdout else ""
    if url:
        os.environ[PG_ENV] = url
    else:
        print(f"PostgreSQL did not start ({done.stderr.strip()[-200:]}); its tests are skipped",
              file=sys.stderr)


def run_suites(junit: Path, extra: list[str]) -> tuple[int, float, str]:
    paths = [s for s in SUITES if (ROOT / s).is_dir()]
    if not paths:
        raise SystemExit("none of the suites exists: " + ", ".join(SUITES))
    args = [sys.executable, "-m", "pytest", *paths, "-p", "reliability_report",
            f"--junitxml={junit}", "-o", "junit_family=xunit1", "-q", *extra]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT / "scripts"), *filter(None, [os.environ.get("PYTHONPATH")])])}
    command = "pytest " + shlex.join(paths + extra)
    t0 = time.monotonic()
    try:
        code = subprocess.run(args, cwd=ROOT, env=env, timeout=RUN_TIMEOUT_S).returncode
    except subprocess.TimeoutExpired:
        code = -1
    return code, time.monotonic() - t0, command


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--out", type=Path, default=OUT, help="where to write (docs/...)")
    parser.add_argument("--junit", type=Path,
                        default=Path(tempfile.gettempdir()) / "exotune-reliability-junit.xml",
                        help="where pytest writes its junit XML")
    parser.add_argument("--from-junit", type=Path, default=None,
                        help="render this junit XML instead of running the suites")
    parser.add_argument("--no-postgres", action="store_true",
                        help="do not start PostgreSQL (its tests are skipped if the URL is unset)")
    parser.add_argument("pytest_args", nargs="*", help="after --: passed to pytest")
    args = parser.parse_args(argv)
    if args.from_junit is not None:
        machine = Machine.now()
        rows, totals = read_junit(args.from_junit)
        machine.load_after = machine.load_before
        machine.postgres = bool(totals.get("postgres"))
        text = render(rows, totals, machine, _commit(), totals.get("seconds", 0.0),
                      f"rendered from {args.from_junit.name}")
        args.out.write_text(text)
        print(f"wrote {args.out}")
        return 0
    if not args.no_postgres:
        _postgres()
    machine = Machine.now()
    commit = _commit()  # before the run: what was tested
    args.junit.unlink(missing_ok=True)
    code, wall, command = run_suites(args.junit, args.pytest_args)
    machine.load_after = _load()
    if not args.junit.exists():
        print(f"pytest wrote no junit XML (exit {code}): no report", file=sys.stderr)
        return code or 1
    rows, totals = read_junit(args.junit)
    machine.postgres = bool(totals.get("postgres", machine.postgres))
    args.out.write_text(render(rows, totals, machine, commit, wall, command))
    print(f"wrote {args.out} ({len(rows)} rows, {wall:.0f} s)")
    return code


if __name__ == "__main__":
    sys.exit(main())
