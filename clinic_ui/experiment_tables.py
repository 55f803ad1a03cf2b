"""The paper protocol's results as Markdown: the two 3x3 tables of r beside the paper's, the
population summary, and two runs side by side with their difference (no viser here)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from sim_device.experiment import MUSCLES
from sim_device.tasks import SCENARIOS, TASKS

Cells = Sequence[Mapping[str, Any]]


def _pct(x: Any) -> str:
    # A null r is an undefined ratio (no pressure in either trial): say so, not 0 %.
    if not isinstance(x, int | float) or not math.isfinite(x):
        return "–"
    return f"{100.0 * x:.1f} %"


def _signed(x: Any) -> str:
    if not isinstance(x, int | float) or not math.isfinite(x):
        return "–"
    return f"{100.0 * x:+.1f}"


def _index(cells: Cells, muscle: str) -> dict[tuple[str, str], Mapping[str, Any]]:
    return {(c["task"], c["scenario"]): c for c in cells if c.get("muscle") == muscle}


def r_tables(cells: Cells) -> str:
    """Per muscle, rows scenarios and columns tasks: our r in bold, the paper's beside it."""
    lines: list[str] = []
    for muscle in MUSCLES:
        get = _index(cells, muscle)
        lines += [f"**{muscle.capitalize()} pressure**: r, ours (paper)", "",
                  "| scenario | " + " | ".join(TASKS) + " |",
                  "| --- |" + " ---: |" * len(TASKS)]
        for scenario in SCENARIOS:
            row = [scenario]
            for task in TASKS:
                c = get.get((task, scenario))
                row.append("–" if c is None else
                           f"**{_pct(c.get('r'))}** ({_pct(c.get('r_paper'))})")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    lines.append("r = (A_m − A_f) / max(A_f, A_m) of each pad's pressure area: positive when "
                 "the fuzzy tuner pressed less than manual gains of 10.")
    return "\n".join(lines)


def population_table(population: Mapping[str, Any]) -> str:
    """Median r and its interquartile range per cell over the virtual patients."""
    summary: Iterable[Mapping[str, Any]] = population.get("summary") or ()
    rows = list(summary)
    lines = [f"Over {population.get('n', len(rows))} virtual patients: median r "
             "[interquartile range]", ""]
    for muscle in MUSCLES:
        get = {(r["task"], r["scenario"]): r for r in rows if r.get("muscle") == muscle}
        lines += [f"**{muscle.capitalize()}**", "",
                  "| scenario | " + " | ".join(TASKS) + " |",
                  "| --- |" + " ---: |" * len(TASKS)]
        for scenario in SCENARIOS:
            row = [scenario]
            for task in TASKS:
                r = get.get((task, scenario))
                row.append("–" if r is None else f"{_pct(r.get('median_r'))} "
                           f"[{_pct(r.get('q1_r'))}, {_pct(r.get('q3_r'))}]")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def differences(a: Cells, b: Cells) -> dict[tuple[str, str, str], float | None]:
    """r of ``b`` minus r of ``a`` per (muscle, task, scenario); None where either is
    undefined or missing."""
    out: dict[tuple[str, str, str], float | None] = {}
    for muscle in MUSCLES:
        ga, gb = _index(a, muscle), _index(b, muscle)
        for task in TASKS:
            for scenario in SCENARIOS:
                ra = ga.get((task, scenario), {}).get("r")
                rb = gb.get((task, scenario), {}).get("r")
                ok = all(isinstance(x, int | float) and math.isfinite(x) for x in (ra, rb))
                out[(muscle, task, scenario)] = float(rb) - float(ra) if ok else None
    return out


def compare_tables(a: Cells, b: Cells, label_a: str, label_b: str) -> str:
    """Both runs' r side by side per muscle, task and scenario, with b − a and the paper's."""
    diff = differences(a, b)
    lines = [f"**{label_a}** against **{label_b}**: Δ = r({label_b}) − r({label_a}) in "
             f"percentage points; Δ > 0: the tuner of {label_b} relieved the pads more.", ""]
    for muscle in MUSCLES:
        ga, gb = _index(a, muscle), _index(b, muscle)
        lines += [f"**{muscle.capitalize()} pressure**", "",
                  f"| task · scenario | {label_a} | {label_b} | Δ | paper |",
                  "| --- | ---: | ---: | ---: | ---: |"]
        for task in TASKS:
            for scenario in SCENARIOS:
                ca, cb = ga.get((task, scenario), {}), gb.get((task, scenario), {})
                d = diff[(muscle, task, scenario)]
                delta = "–" if d is None else f"**{_signed(d)}**" if abs(d) >= 0.0005 \
                    else _signed(d)
                paper = ca.get("r_paper", cb.get("r_paper"))
                lines.append(f"| {task} · {scenario} | {_pct(ca.get('r'))} | "
                             f"{_pct(cb.get('r'))} | {delta} | {_pct(paper)} |")
        lines.append("")
    better = sum(1 for d in diff.values() if d is not None and d > 0.0005)
    worse = sum(1 for d in diff.values() if d is not None and d < -0.0005)
    lines.append(f"{label_b} relieved the pads more in {better} of {len(diff)} cells and less "
                 f"in {worse}.")
    return "\n".join(lines)
