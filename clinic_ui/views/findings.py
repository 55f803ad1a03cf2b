"""Rule-base check findings as the calm list the editor shows before saving."""

from __future__ import annotations

import html

from server.profiles.schemas import FindingOut


def _where(f: FindingOut) -> str:
    parts = [f.controller]
    if f.rule is not None:
        parts.append(f"rule {f.rule}")
    if f.variable is not None:
        parts.append(f.variable + (f".{f.term}" if f.term else ""))
    return " · ".join(parts)


def _line(f: FindingOut) -> str:
    mark = "⛔" if f.severity == "error" else "⚠️"
    return f"- {mark} *{html.escape(_where(f))}* — {f.check}: {html.escape(f.message)}"


def findings_markdown(found: list[FindingOut]) -> tuple[str, str]:
    """What stays in sight (a summary, and every error: they block saving) and the warnings
    (worth a look, shown folded)."""
    errors = [f for f in found if f.severity == "error"]
    warnings = [f for f in found if f.severity == "warning"]
    if not found:
        return "**Checks:** no findings: complete, consistent and continuous.", ""
    parts = []
    if errors:
        parts.append(f"{len(errors)} error{'s' * (len(errors) != 1)}: fix them to save")
    if warnings:
        parts.append(f"{len(warnings)} warning{'s' * (len(warnings) != 1)}"
                     + ("" if errors else " (saving is allowed; see Warnings below)"))
    head = "**Checks:** " + ", ".join(parts)
    if errors:
        head += "\n" + "\n".join(_line(f) for f in errors)
    return head, "\n".join(_line(f) for f in warnings) or "No warnings."
