"""Helpers shared by the format readers and writers: numbers, names, rule trees and errors."""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from core_fuzzy.errors import FormatError
from core_fuzzy.findings import reference_findings
from core_fuzzy.rules import Clause, Rule
from core_fuzzy.spec import ControllerSpec
from core_fuzzy.variables import is_name

#: A plain decimal number: no ``inf``, ``nan``, underscores or hex (unlike ``float()``).
NUMBER_RE = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")

#: The longest name the spec accepts (variables.Name).
MAX_NAME = 64
def _max_length(model: type[BaseModel], name: str) -> int:
    limits = [m.max_length for m in model.model_fields[name].metadata
              if isinstance(getattr(m, "max_length", None), int)]
    assert limits, f"{model.__name__}.{name} has no max_length"
    return limits[0]


#: The most rules a spec holds (ControllerSpec.rules): a reader says so at the first rule
#: past it, rather than the spec's validation afterwards, which knows no line.
MAX_RULES = _max_length(ControllerSpec, "rules")
#: How deep a rule's condition may nest (parentheses, NOT): far beyond any real rule, and far
#: below where the recursive-descent readers would exhaust Python's stack.
MAX_NESTING = 64
#: The longest error message: the offending text is quoted in it, and a file can put a whole
#: megabyte on one line.
MAX_MESSAGE = 1000

M = TypeVar("M", bound=BaseModel)


def shorten(message: str) -> str:
    """``message`` cut in the middle to MAX_MESSAGE characters: its start says what is wrong,
    its end what was found."""
    if len(message) <= MAX_MESSAGE:
        return message
    head = MAX_MESSAGE * 3 // 4
    return f"{message[:head]} [... {len(message) - MAX_MESSAGE} characters ...] " \
        f"{message[-(MAX_MESSAGE - head):]}"


def fail(message: str, *, source: str, line: int | None, construct: str) -> FormatError:
    """A FormatError whose message starts with the construct it is about."""
    if construct and not message.startswith(construct):
        message = f"{construct}: {message}"
    return FormatError(shorten(message), source=source, line=line, construct=construct)


def too_many_rules(*, source: str, line: int | None, construct: str) -> FormatError:
    return fail(f"more than {MAX_RULES} rules: a controller holds at most {MAX_RULES}",
                source=source, line=line, construct=construct)


def too_deep(*, source: str, line: int | None, construct: str) -> FormatError:
    return fail(f"the condition nests more than {MAX_NESTING} levels of parentheses and NOT; "
                "write it flatter", source=source, line=line, construct=construct)


def split_lines(text: str) -> list[str]:
    """The lines of ``text`` for any line ending (LF, CRLF, CR), as editors number them."""
    lines = re.split(r"\r\n|\r|\n", text)
    if lines and lines[-1] == "":
        lines.pop()
    return lines


def num(x: float) -> str:
    """``x`` written so that reading it back gives the same float (``repr``, never ``%g``)."""
    return repr(float(x))


def parse_number(text: str, *, what: str, source: str, line: int | None,
                 construct: str) -> float:
    """The float in ``text``, or a FormatError saying that ``what`` must be a number."""
    t = text.strip()
    if not NUMBER_RE.fullmatch(t):
        raise fail(f"{what} must be a finite number, got {t!r}", source=source, line=line,
                   construct=construct)
    return float(t)


def check_name(text: str, *, what: str, source: str, line: int | None,
               construct: str) -> str:
    """``text`` when it is a valid spec name, else a FormatError explaining the rule."""
    if not is_name(text) or len(text) > MAX_NAME:
        raise fail(
            f"{what} {text!r} is not a valid name: names must be identifiers (letters, digits "
            f"and _, not starting with a digit, at most {MAX_NAME} characters); rename it in "
            "the source file", source=source, line=line, construct=construct)
    return text


def default_name(source: str) -> str:
    """A controller name for a file that does not give one: the file's stem if usable."""
    stem = Path(source).stem if source else ""
    return stem if is_name(stem) and len(stem) <= MAX_NAME else "controller"


def validation_message(exc: ValidationError) -> str:
    """A pydantic error as ``field.path: problem; ...``."""
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err.get("loc", ()))
        msg = str(err.get("msg", "invalid"))
        msg = msg.removeprefix("Value error, ").removeprefix("Assertion failed, ")
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


def build(cls: type[M], *, source: str, line: int | None, construct: str, **kwargs: Any) -> M:
    """``cls(**kwargs)``, with a validation error turned into a FormatError at ``line``."""
    try:
        return cls(**kwargs)
    except ValidationError as exc:
        raise fail(validation_message(exc), source=source, line=line,
                   construct=construct) from None


def finish(*, source: str, line: int | None = None, **kwargs: Any) -> ControllerSpec:
    """The ControllerSpec of a read file; also rejects dangling rule references."""
    spec = build(ControllerSpec, source=source, line=line, construct="controller", **kwargs)
    problems = [f.message for f in reference_findings(spec) if f.severity == "error"]
    if problems:
        raise FormatError(shorten(" ".join(problems)), source=source, line=line,
                          construct="controller")
    return spec


def check_writable(spec: ControllerSpec, fmt: str) -> None:
    """Refuse to write a spec whose rules name inputs or terms that do not exist."""
    problems = [f.message for f in reference_findings(spec) if f.severity == "error"]
    if problems:
        raise FormatError(f"cannot write {spec.name!r} as {fmt}: " + " ".join(problems),
                          source=fmt, construct="controller")


def multiply_concluded(rules: list[Rule]) -> dict[str, list[int]]:
    """Output terms concluded by more than one rule, with the 0-based indices of those rules."""
    counts = Counter(r.then for r in rules)
    out: dict[str, list[int]] = {}
    for i, r in enumerate(rules):
        if counts[r.then] > 1:
            out.setdefault(r.then, []).append(i)
    return out


# --- antecedent trees (FCL and FLL rules) ---------------------------------------------------


@dataclass
class Leaf:
    """``input IS [NOT] term``; ``term`` None is fuzzylite's ``any`` hedge."""

    input: str
    term: str | None
    negated: bool = False


@dataclass
class Node:
    """Clauses joined by one connective (``and`` or ``or``)."""

    op: str
    children: list[Leaf | Node | Neg] = field(default_factory=list)


@dataclass
class Neg:
    """``NOT (...)`` around a sub-condition (FCL)."""

    child: Leaf | Node | Neg


Tree = Leaf | Node | Neg


def flatten(tree: Tree) -> tuple[str | None, list[Leaf]]:
    """The single connective and the clauses of an antecedent, or ValueError saying why the
    tree is not a flat AND or OR (mixed connectives, NOT around a compound condition)."""
    if isinstance(tree, Leaf):
        return None, [tree]
    if isinstance(tree, Neg):
        inner = tree.child
        while isinstance(inner, Node) and len(inner.children) == 1:
            inner = inner.children[0]
        if isinstance(inner, Neg):
            conn, leaves = flatten(inner.child)
            if conn is None:
                return None, leaves
            raise ValueError("NOT around a compound condition cannot be represented; "
                             "write NOT on each clause (a IS NOT x)")
        if isinstance(inner, Leaf):
            if inner.term is None:
                raise ValueError("NOT around 'any' cannot be represented")
            return None, [Leaf(inner.input, inner.term, not inner.negated)]
        raise ValueError("NOT around a compound condition cannot be represented; "
                         "write NOT on each clause (a IS NOT x)")
    conn: str | None = tree.op if len(tree.children) > 1 else None
    leaves: list[Leaf] = []
    for child in tree.children:
        c, sub = flatten(child)
        if c is not None:
            if conn is not None and c != conn:
                raise ValueError(
                    "mixed AND/OR in one rule cannot be represented: each rule joins all its "
                    "clauses with one connective; split it into several rules")
            conn = c
        leaves += sub
    return conn, leaves


def clauses_of(leaves: list[Leaf]) -> list[Clause]:
    """The spec clauses of leaves that all name a term (no ``any``)."""
    return [Clause(input=lf.input, term=lf.term, negated=lf.negated)
            for lf in leaves if lf.term is not None]
