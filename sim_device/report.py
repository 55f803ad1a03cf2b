"""Writing an experiment's results: results.json, the 3x3 tables beside the paper's, the
Fig. 4-style figure, and the population study's distribution table and figure."""

from __future__ import annotations

import csv
import json
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from sim_device import model as M
from sim_device.experiment import MUSCLES, PAD_COLUMN, Trial
from sim_device.params import ModelParams
from sim_device.tasks import SCENARIOS, TASKS, TRIAL_S, rep_boundaries


def software_version() -> str:
    try:
        return version("exotune")
    except PackageNotFoundError:
        return "unknown"


def _pct(x: float) -> str:
    return f"{100.0 * x:.1f} %"


def write_results(out: Path, cells: list[dict[str, object]], seed: int, params: ModelParams,
                  profile_json: str, extra: dict[str, object] | None = None) -> Path:
    data = {"cells": cells, "seed": seed, "software_version": software_version(),
            "model_parameters": params.model_dump(), "profile": json.loads(profile_json),
            **(extra or {})}
    path = out / "results.json"
    path.write_text(json.dumps(data, indent=2, allow_nan=True))
    return path


def write_tables(out: Path, cells: list[dict[str, object]]) -> list[Path]:
    """Per muscle: a Markdown and a CSV 3x3 table of r (ours | paper), rows = scenarios."""
    paths = []
    md = []
    for muscle in MUSCLES:
        get = {(c["task"], c["scenario"]): c for c in cells if c["muscle"] == muscle}
        md.append(f"### {muscle} pressure: r = (A_m − A_f) / max(A_f, A_m), ours (paper)\n")
        md.append("| scenario | " + " | ".join(TASKS) + " |")
        md.append("|---|" + "---|" * len(TASKS))
        rows = []
        for scenario in SCENARIOS:
            line = [scenario]
            row = {"scenario": scenario}
            for task_name in TASKS:
                c = get[(task_name, scenario)]
                line.append(f"{_pct(float(c['r']))} ({_pct(float(c['r_paper']))})")
                row[f"{task_name}_r"] = float(c["r"])
                row[f"{task_name}_r_above_rest"] = float(c["r_above_rest"])
                row[f"{task_name}_r_paper"] = float(c["r_paper"])
            md.append("| " + " | ".join(line) + " |")
            rows.append(row)
        md.append("")
        path = out / f"table_{muscle}.csv"
        with path.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        paths.append(path)
    path = out / "tables.md"
    path.write_text("\n".join(md))
    paths.append(path)
    return paths


def _pyplot():  # noqa: ANN202 - matplotlib's module type
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_figure(out: Path, trials: list[Trial]) -> Path:
    """3x3 grid like the paper's Fig. 4: rows scenarios, columns tasks; both pads with the
    fuzzy tuner (blue) and manual gains (red), the joint angle on a second axis, dashed lines
    at repetition boundaries."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 3, figsize=(15, 9), sharex=True)
    by = {(t.task, t.scenario, t.tuned): t for t in trials}
    for i, scenario in enumerate(SCENARIOS):
        for j, task_name in enumerate(TASKS):
            ax = axes[i, j]
            # 200 Hz is plenty for the eye and keeps the PNG small.
            fz = by[(task_name, scenario, True)].telemetry[::5]
            mn = by[(task_name, scenario, False)].telemetry[::5]
            t = fz[:, M.C_T] - fz[0, M.C_T]
            for muscle, style in (("bicep", "-"), ("tricep", ":")):
                col = PAD_COLUMN[muscle]
                ax.plot(t, mn[:, col], style, color="tab:red", lw=0.8, label=f"manual {muscle}")
                ax.plot(t, fz[:, col], style, color="tab:blue", lw=0.8, label=f"fuzzy {muscle}")
            for b in rep_boundaries(TASKS[task_name]):
                ax.axvline(b, ls="--", color="0.6", lw=0.6)
            ax2 = ax.twinx()
            ax2.plot(t, fz[:, M.C_THETA], color="0.3", lw=0.6, alpha=0.6)
            ax2.set_ylim(-5, 135)
            if j == 2:
                ax2.set_ylabel("joint angle [°]")
            if i == 0:
                ax.set_title(task_name)
            if j == 0:
                ax.set_ylabel(f"{scenario}\npressure [V]")
            if i == 2:
                ax.set_xlabel("time [s]")
            ax.set_xlim(0, TRIAL_S)
    axes[0, 0].legend(fontsize="x-small", loc="upper left")
    fig.suptitle("Pressure pads with the fuzzy tuner (blue) and manual gains (red)")
    fig.tight_layout()
    path = out / "fig4.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_population(out: Path, summary: list[dict[str, object]],
                     population: list[list[dict[str, object]]]) -> list[Path]:
    """The distribution of r per cell over the virtual patients, as a table and a figure."""
    plt = _pyplot()
    md = ["| muscle | task | scenario | n | median r | IQR | improved | paper |",
          "|---|---|---|---|---|---|---|---|"]
    for r in summary:
        md.append(f"| {r['muscle']} | {r['task']} | {r['scenario']} | {r['n']} | "
                  f"{_pct(float(r['median_r']))} | {_pct(float(r['q1_r']))} to "
                  f"{_pct(float(r['q3_r']))} | {_pct(float(r['share_improved']))} | "
                  f"{_pct(float(r['r_paper']))} |")
    table = out / "population.md"
    table.write_text("\n".join(md) + "\n")
    csv_path = out / "population.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(summary[0]))
        w.writeheader()
        w.writerows(summary)
    fig, axes = plt.subplots(1, 2, figsize=(14, 5), sharey=True)
    for ax, muscle in zip(axes, MUSCLES, strict=True):
        labels, data, paper = [], [], []
        for r in summary:
            if r["muscle"] != muscle:
                continue
            labels.append(f"{r['task'][:4]}\n{r['scenario'][:4]}")
            data.append([c["r"] for cells in population for c in cells
                         if c["muscle"] == muscle and c["task"] == r["task"]
                         and c["scenario"] == r["scenario"]])
            paper.append(r["r_paper"])
        ax.boxplot(data, tick_labels=labels)
        ax.plot(np.arange(1, len(paper) + 1), paper, "r*", label="paper (one subject)")
        ax.axhline(0, color="0.5", lw=0.8)
        ax.set_title(f"{muscle} pad: r over {len(population)} virtual patients")
        ax.legend(fontsize="small")
    axes[0].set_ylabel("r = (A_m − A_f) / max(A_f, A_m)")
    fig.tight_layout()
    fig_path = out / "population.png"
    fig.savefig(fig_path, dpi=110)
    plt.close(fig)
    return [table, csv_path, fig_path]
