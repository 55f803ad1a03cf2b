"""A two-input controller's rules as a table: rows are the first input's terms, columns the
second's, each cell the output term of the rule for that pair (the paper's Tables I and II)."""

from __future__ import annotations

import html
from dataclasses import dataclass

from core_fuzzy.presets import TABLE_I, TABLE_II
from core_fuzzy.rules import Clause, Rule
from core_fuzzy.spec import ControllerSpec

#: The paper's row and column order of each table (the specs list terms in axis order).
PAPER_ORDER: tuple[dict[str, dict[str, str]], ...] = (TABLE_I, TABLE_II)


@dataclass(frozen=True)
class RuleTable:
    row_input: str
    col_input: str
    rows: tuple[str, ...]
    cols: tuple[str, ...]
    #: (row term, column term) -> indexes of the rules for that cell (0, 1 or more).
    cells: dict[tuple[str, str], tuple[int, ...]]
    #: Rules that are not one cell (OR, NOT, one clause, ...): kept, listed, not in the grid.
    others: tuple[int, ...]

    def outputs(self, spec: ControllerSpec, row: str, col: str) -> list[str]:
        return [spec.rules[i].then for i in self.cells.get((row, col), ())]


def _order(terms: list[str], axis: str) -> tuple[str, ...]:
    for table in PAPER_ORDER:
        paper = list(table) if axis == "row" else list(next(iter(table.values())))
        if sorted(paper) == sorted(terms):
            return tuple(paper)
    return tuple(terms)


def cell_of(rule: Rule, row_input: str, col_input: str) -> tuple[str, str] | None:
    if len(rule.when) != 2 or rule.connective != "and" or any(c.negated for c in rule.when):
        return None
    by_input = {c.input: c.term for c in rule.when}
    if set(by_input) != {row_input, col_input}:
        return None
    return by_input[row_input], by_input[col_input]


def table_of(spec: ControllerSpec) -> RuleTable:
    """The table of a two-input controller."""
    if len(spec.inputs) != 2:
        raise ValueError(f"{spec.name} has {len(spec.inputs)} inputs; a rule table needs two")
    a, b = spec.inputs
    cells: dict[tuple[str, str], list[int]] = {}
    others: list[int] = []
    for i, rule in enumerate(spec.rules):
        cell = cell_of(rule, a.name, b.name)
        if cell is None:
            others.append(i)
        else:
            cells.setdefault(cell, []).append(i)
    return RuleTable(a.name, b.name, _order([t.name for t in a.terms], "row"),
                     _order([t.name for t in b.terms], "col"),
                     {k: tuple(v) for k, v in cells.items()}, tuple(others))


def with_cell(spec: ControllerSpec, row: str, col: str, out: str | None) -> ControllerSpec:
    """``spec`` with the cell (row, col) concluding ``out`` (None: no rule for it). The cell's
    first rule keeps its place and weight; duplicates of the cell are dropped."""
    table = table_of(spec)
    indexes = table.cells.get((row, col), ())
    rules = [r.model_dump(by_alias=True) for r in spec.rules]
    if indexes:
        first, *duplicates = indexes
        if out is None:
            drop = set(indexes)
        else:
            rules[first]["then"] = out
            drop = set(duplicates)
        rules = [r for i, r in enumerate(rules) if i not in drop]
    elif out is not None:
        rules.append(Rule(when=[Clause(input=table.row_input, term=row),
                                Clause(input=table.col_input, term=col)],
                          then=out).model_dump(by_alias=True))
    return ControllerSpec.model_validate({**spec.model_dump(by_alias=True), "rules": rules})


def label(name: str) -> str:
    """A term name as a clinician reads it: ``small_increase`` -> ``small increase``."""
    return name.replace("_", " ")


def markdown(spec: ControllerSpec, changed: set[tuple[str, str]] | None = None) -> str:
    """The table as the paper prints it; changed cells in bold."""
    table = table_of(spec)
    changed = changed or set()
    head = f"| {table.row_input} \\\\ {table.col_input} | " + " | ".join(
        label(c) for c in table.cols) + " |"
    lines = [head, "|" + " --- |" * (len(table.cols) + 1)]
    for row in table.rows:
        cells = []
        for col in table.cols:
            outs = table.outputs(spec, row, col)
            text = " / ".join(label(o) for o in outs) if outs else "—"
            text = html.escape(text)
            cells.append(f"**{text}**" if (row, col) in changed else text)
        lines.append(f"| **{label(row)}** | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def changed_cells(before: ControllerSpec, after: ControllerSpec) -> set[tuple[str, str]]:
    old, new = table_of(before), table_of(after)
    keys = {(r, c) for r in new.rows for c in new.cols}
    return {k for k in keys if old.outputs(before, *k) != new.outputs(after, *k)}
