"""Findings of the rule-base checks, and the reference checks every compile needs."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict

from core_fuzzy.spec import ControllerSpec

Severity = Literal["error", "warning"]


class Finding(BaseModel):
    """One problem found in a controller: how bad, what kind, where, and a plain sentence."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    severity: Severity
    check: str
    message: str
    rule: int | None = None  # 1-based, as a clinician counts rows
    variable: str | None = None
    term: str | None = None

    def __str__(self) -> str:
        where = []
        if self.rule is not None:
            where.append(f"rule {self.rule}")
        if self.variable is not None:
            where.append(self.variable + (f".{self.term}" if self.term else ""))
        loc = f" [{', '.join(where)}]" if where else ""
        return f"{self.severity}: {self.check}{loc}: {self.message}"


def reference_findings(spec: ControllerSpec) -> list[Finding]:
    """Rules that name inputs or terms that do not exist, and malformed linear consequents."""
    out: list[Finding] = []
    inputs = {v.name: v for v in spec.inputs}
    out_terms = {t.name: t for t in spec.output.terms}
    for r, rule in enumerate(spec.rules, start=1):
        for clause in rule.when:
            var = inputs.get(clause.input)
            if var is None:
                out.append(Finding(
                    severity="error", check="unknown-input", rule=r, variable=clause.input,
                    message=f"rule {r} uses an input called {clause.input!r}, but the "
                            f"controller's inputs are {', '.join(inputs)}."))
            elif clause.term not in {t.name for t in var.terms}:
                out.append(Finding(
                    severity="error", check="unknown-term", rule=r, variable=clause.input,
                    term=clause.term,
                    message=f"rule {r} says {clause.input} is {clause.term!r}, but "
                            f"{clause.input} only has the terms "
                            f"{', '.join(t.name for t in var.terms)}."))
        if rule.then not in out_terms:
            out.append(Finding(
                severity="error", check="unknown-term", rule=r, variable=spec.output.name,
                term=rule.then,
                message=f"rule {r} concludes {spec.output.name} is {rule.then!r}, but the "
                        f"output only has {', '.join(out_terms)}."))
    for t in spec.output.terms:
        c = t.consequent
        if c.kind == "linear" and len(c.coefficients) != len(spec.inputs):
            out.append(Finding(
                severity="error", check="linear-arity", variable=spec.output.name, term=t.name,
                message=f"output term {t.name!r} has {len(c.coefficients)} coefficients but "
                        f"the controller has {len(spec.inputs)} inputs; it needs one each."))
    return out
