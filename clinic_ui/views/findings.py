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


def findings_markdown(found: list[FindingOut]) -> str:
    errors = [f for f in found if f.severity == "error"]
    warnings = [f for f in found if f.severity == "warning"]
    if not found:
        return "**Checks:** no findings: complete, consistent and continuous."
    head = "**Checks:** "
    if errors:
        head += (f"{len(errors)} error{'s' * (len(errors) != 1)} — fix them to save"
                 + (f", and {len(warnings)} warning{'s' * (len(warnings) != 1)}"
                    if warnings else ""))
    else:
        head += f"{len(warnings)} warning{'s' * (len(warnings) != 1)} (saving is allowed)"
    lines = [head]
    for f in errors + warnings:
        mark = "⛔" if f.severity == "error" else "⚠️"
        lines.append(f"- {mark} *{html.escape(_where(f))}* — {f.check}: {html.escape(f.message)}")
    return "\n".join(lines)
