"""IEC 61131-7 Fuzzy Control Language (``.fcl``), jFuzzyLogic dialect: reader and writer.

Reads one ``FUNCTION_BLOCK`` with ``VAR_INPUT`` / ``VAR_OUTPUT`` (REAL), one ``FUZZIFY`` per
input, one ``DEFUZZIFY`` for the single output and one or more ``RULEBLOCK`` blocks (merged;
they must agree on the AND and OR methods their rules use). Keywords are case-insensitive,
names case-sensitive; ``(* ... *)``, ``/* ... */`` and ``//`` comments are skipped.

Input terms: IEC point lists ``(x, y) (x, y) ...`` (piecewise linear, constant beyond the end
points) and jFuzzyLogic's ``trian a b c``, ``trape a b c d``, ``gauss mean sigma``,
``gauss2 mean1 sigma1 mean2 sigma2`` (left and right flank), ``gbell a b mean`` (width, slope,
center: the order jFuzzyLogic's parser reads, as MATLAB's gbellmf; beware that the
``toStringFcl`` of jFuzzyLogic's MembershipFunctionGenBell prints the mean first) and
``sigm gain center`` (slope, center).

Ranges: ``RANGE := (min .. max);`` inside ``FUZZIFY`` / ``DEFUZZIFY`` (IEC, fuzzylite) or right
after the variable's declaration in ``VAR_INPUT`` / ``VAR_OUTPUT`` (jFuzzyLogic). An input
without a range gets the span of its point lists when all its terms are point lists (exact,
since those are constant beyond their end points); otherwise a range is required. exotune
clips inputs to their range. An output without a range spans its singletons.

Output: singleton terms ``TERM t := value;`` with ``METHOD : COGS`` (the center of gravity of
singletons, i.e. the TSK weighted average); any other method or a non-singleton output term is
rejected. ``DEFAULT := v`` becomes a constant no-fire output; no ``DEFAULT`` means 0.0;
``DEFAULT := NC`` (hold the last output) is rejected.

Rule blocks: ``AND : PROD|MIN``, ``OR : MAX|ASUM`` (``PROBOR`` accepted for ASUM); a block
that gives one of them gets the De Morgan dual for the other, one that gives neither MIN/MAX.
``ACT`` is irrelevant for singletons and ignored. ``ACCU``: COGS with ``ACCU : MAX`` (or BSUM,
NSUM, PROBOR) differs from the TSK weighted average once an output term is concluded by more
than one rule, so such a rule base requires ``ACCU : SUM`` (missing ACCU counts as MAX).
Rules: ``RULE n : IF a IS x AND b IS NOT y THEN out IS z WITH w;`` with ``NOT (a IS x)`` and
parentheses allowed; mixed AND/OR in one rule and NOT around a compound condition are
rejected, naming the line.

Writing produces the jFuzzyLogic dialect (input ranges in ``VAR_INPUT``, extension terms for
non-point-list MFs, ``ACCU : MAX`` when no term is concluded twice, else ``ACCU : SUM``).
Linear consequents, ``weighted_sum`` and names that are FCL keywords cannot be written and raise
FormatError suggesting .fis or .fll; a midrange no-fire policy is written as its value and
descriptions as comments (not read back).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from core_fuzzy.errors import FormatError
from core_fuzzy.formats._common import (
    MAX_NESTING,
    MAX_RULES,
    Leaf,
    Neg,
    Node,
    Tree,
    build,
    check_writable,
    clauses_of,
    default_name,
    fail,
    finish,
    flatten,
    multiply_concluded,
    num,
    split_lines,
    too_deep,
    too_many_rules,
)
from core_fuzzy.formats._common import check_name as _check_name
from core_fuzzy.membership import (
    Bell,
    Gaussian,
    Gaussian2,
    PiecewiseLinear,
    Sigmoid,
    Trapezoidal,
    Triangular,
)
from core_fuzzy.rules import Rule
from core_fuzzy.spec import ControllerSpec, NoFirePolicy
from core_fuzzy.variables import (
    Constant,
    InputVariable,
    OutputTerm,
    OutputVariable,
    Term,
)

EXTENSION = ".fcl"
DESCRIPTION = "IEC 61131-7 Fuzzy Control Language (jFuzzyLogic dialect)"

#: Every reserved word of jFuzzyLogic's FCL grammar: names that would break a reader.
KEYWORDS = frozenset({
    "ABS", "ACCU", "ACT", "AND", "ASUM", "BDIF", "BSUM", "COA", "COG", "COGF", "COGS", "COS",
    "COSINE", "DEFAULT", "DEFUZZIFY", "DMAX", "DMIN", "DSIGM", "EINSTEIN", "END_DEFUZZIFY",
    "END_FUNCTION_BLOCK", "END_FUZZIFY", "END_RULEBLOCK", "END_VAR", "EXP", "FUNCTION",
    "FUNCTION_BLOCK", "FUZZIFY", "GAUSS", "GAUSS2", "GBELL", "HAMACHER", "IF", "IS", "LM", "LN",
    "LOG", "LREAL", "MAX", "METHOD", "MIN", "MM", "NC", "NIPMAX", "NIPMIN", "NOT", "NSUM", "OR",
    "PROBOR", "PROD", "RANGE", "REAL", "RM", "RULE", "RULEBLOCK", "SIGM", "SIN", "SINGLETONS",
    "SUM", "TAN", "TERM", "THEN", "TRAPE", "TRIAN", "VAR_INPUT", "VAR_OUTPUT", "WITH",
})

_TOKEN_RE = re.compile(r"""
    (?P<ws>[ \t\r\f\v]+)
  | (?P<nl>\n)
  | (?P<assign>:=)
  | (?P<dots>\.\.)
  | (?P<num>[+-]?(?:\d+(?:\.\d+)?|\.\d+)(?:[eE][+-]?\d+)?)
  | (?P<id>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<punct>[:;(),])
""", re.VERBOSE)

#: jFuzzyLogic MF keyword -> number of parameters.
_MF_ARITY = {"TRIAN": 3, "TRAPE": 4, "GAUSS": 2, "GAUSS2": 4, "GBELL": 3, "SIGM": 2}
_UNSUPPORTED_MF = {"COSINE", "DSIGM", "SINGLETONS", "FUNCTION"}
_AND = {"PROD": "product", "MIN": "min"}
_OR = {"MAX": "max", "ASUM": "probor", "PROBOR": "probor"}
_DUAL_OF_AND = {"PROD": "ASUM", "MIN": "MAX", "BDIF": "BSUM"}
_DUAL_OF_OR = {"ASUM": "PROD", "PROBOR": "PROD", "MAX": "MIN", "BSUM": "BDIF"}
_ACCU = {"MAX", "BSUM", "NSUM", "PROBOR", "SUM"}


@dataclass(frozen=True)
class _Tok:
    kind: str  # num, id, assign, dots, punct, eof
    text: str
    line: int

    @property
    def upper(self) -> str:
        return self.text.upper() if self.kind == "id" else self.text


def _strip_comments(text: str, source: str) -> str:
    """The text with comments replaced by spaces, newlines kept (so line numbers hold)."""
    out: list[str] = []
    i = 0
    n = len(text)
    line = 1
    while i < n:
        two = text[i:i + 2]
        if two in ("(*", "/*"):
            end = text.find("*)" if two == "(*" else "*/", i + 2)
            if end < 0:
                raise FormatError(f"comment {two} is never closed", source=source, line=line,
                                  construct="comment")
            chunk = text[i:end + 2]
            out.append("".join("\n" if ch == "\n" else " " for ch in chunk))
            line += chunk.count("\n")
            i = end + 2
        elif two == "//":
            end = text.find("\n", i)
            end = n if end < 0 else end
            out.append(" " * (end - i))
            i = end
        else:
            ch = text[i]
            if ch == "\n":
                line += 1
            out.append(ch)
            i += 1
    return "".join(out)


def _tokens(text: str, source: str) -> list[_Tok]:
    text = _strip_comments("\n".join(split_lines(text)) + "\n", source)
    toks: list[_Tok] = []
    line = 1
    pos = 0
    while pos < len(text):
        m = _TOKEN_RE.match(text, pos)
        if not m:
            raise FormatError(f"unexpected character {text[pos]!r}", source=source, line=line,
                              construct="syntax")
        kind = m.lastgroup or ""
        if kind == "nl":
            line += 1
        elif kind != "ws":
            toks.append(_Tok(kind, m.group(), line))
        pos = m.end()
    # The end of the file is on its last line (not on a phantom line after a final newline).
    last = max(1, text.count("\n") + (0 if text.endswith("\n") else 1))
    toks.append(_Tok("eof", "", last))
    return toks


@dataclass
class _Var:
    name: str
    line: int
    range: tuple[float, float] | None = None
    range_line: int | None = None


@dataclass
class _RuleText:
    name: str
    line: int
    tree: Tree
    output: str
    term: str
    weight: float
    block: int


@dataclass
class _Block:
    name: str
    line: int
    and_op: tuple[str, int] | None = None
    or_op: tuple[str, int] | None = None
    accu: tuple[str, int] | None = None
    rules: list[_RuleText] = field(default_factory=list)


class _Parser:
    def __init__(self, text: str, source: str) -> None:
        self.source = source
        self.toks = _tokens(text, source)
        self.pos = 0
        self.depth = 0  # of the condition being read (parentheses and NOT)
        self.names: set[str] = set()  # of the variables declared so far
        self.inputs: list[_Var] = []
        self.outputs: list[_Var] = []
        self.fuzzify: dict[str, tuple[int, list[tuple[str, int, object]]]] = {}
        self.fuzzify_range: dict[str, tuple[tuple[float, float], int]] = {}
        self.defuzz_line: int | None = None
        self.defuzz_var = ""
        self.singletons: list[tuple[str, float, int]] = []
        self.singleton_names: set[str] = set()
        self.method: tuple[str, int] | None = None
        self.default: tuple[float, int] | None = None
        self.out_range: tuple[tuple[float, float], int] | None = None
        self.defuzz_accu: tuple[str, int] | None = None
        self.blocks: list[_Block] = []

    # --- token helpers ---------------------------------------------------------------------

    def error(self, message: str, line: int | None, construct: str) -> FormatError:
        return fail(message, source=self.source, line=line, construct=construct)

    @property
    def tok(self) -> _Tok:
        return self.toks[self.pos]

    def next(self) -> _Tok:
        t = self.toks[self.pos]
        if t.kind != "eof":
            self.pos += 1
        return t

    def at(self, *words: str) -> bool:
        return self.tok.kind == "id" and self.tok.upper in words

    def expect(self, kind: str, text: str | None, construct: str, what: str = "") -> _Tok:
        t = self.tok
        ok = t.kind == kind and (text is None or t.upper == text)
        if not ok:
            want = what or (repr(text) if text else kind)
            got = "the end of the file (is it truncated?)" if t.kind == "eof" else repr(t.text)
            raise self.error(f"expected {want} in {construct}, got {got}", t.line, construct)
        return self.next()

    def word(self, text: str, construct: str) -> _Tok:
        return self.expect("id", text, construct)

    def punct(self, text: str, construct: str) -> _Tok:
        kind = {":=": "assign", "..": "dots"}.get(text, "punct")
        return self.expect(kind, text, construct, repr(text))

    def ident(self, construct: str, what: str) -> _Tok:
        t = self.expect("id", None, construct, what)
        _check_name(t.text, what=what, source=self.source, line=t.line, construct=construct)
        return t

    def number(self, construct: str, what: str) -> float:
        t = self.tok
        if t.kind == "id" and t.upper not in KEYWORDS:
            raise self.error(f"{what} must be a number; {t.text!r} (a variable reference) is "
                             "not supported", t.line, construct)
        return float(self.expect("num", None, construct, what).text)

    def end_statement(self, construct: str) -> None:
        self.punct(";", construct)

    # --- grammar ---------------------------------------------------------------------------

    def parse(self) -> ControllerSpec:
        if self.tok.kind == "eof":
            raise self.error("the file is empty: expected FUNCTION_BLOCK", self.tok.line,
                             "FUNCTION_BLOCK")
        start = self.word("FUNCTION_BLOCK", "FUNCTION_BLOCK")
        name = default_name(self.source)
        if self.tok.kind == "id" and self.tok.upper not in KEYWORDS:
            name = self.ident("FUNCTION_BLOCK", "function block name").text
        while not self.at("END_FUNCTION_BLOCK"):
            t = self.tok
            if t.kind == "eof":
                raise self.error("the file ends before END_FUNCTION_BLOCK (is it truncated?)",
                                 t.line, "FUNCTION_BLOCK")
            if self.at("VAR_INPUT"):
                self.variables(self.inputs, "VAR_INPUT")
            elif self.at("VAR_OUTPUT"):
                self.variables(self.outputs, "VAR_OUTPUT")
            elif self.at("FUZZIFY"):
                self.fuzzify_block()
            elif self.at("DEFUZZIFY"):
                self.defuzzify_block()
            elif self.at("RULEBLOCK"):
                self.rule_block()
            else:
                raise self.error(
                    f"unexpected {t.text!r}: expected VAR_INPUT, VAR_OUTPUT, FUZZIFY, DEFUZZIFY, "
                    "RULEBLOCK or END_FUNCTION_BLOCK", t.line, t.text or "FUNCTION_BLOCK")
        self.next()
        if self.tok.kind != "eof":
            t = self.tok
            if self.at("FUNCTION_BLOCK"):
                raise self.error("a second FUNCTION_BLOCK: exotune reads one function block "
                                 "per file", t.line, "FUNCTION_BLOCK")
            raise self.error(f"unexpected {t.text!r} after END_FUNCTION_BLOCK", t.line,
                             "END_FUNCTION_BLOCK")
        return self.build(name, start.line)

    def variables(self, into: list[_Var], block: str) -> None:
        self.next()
        while not self.at("END_VAR"):
            if self.tok.kind == "eof":
                raise self.error("the file ends before END_VAR (is it truncated?)",
                                 self.tok.line, block)
            name = self.ident(block, "variable name")
            self.punct(":", f"{block} {name.text}")
            typ = self.expect("id", None, f"{block} {name.text}", "a type")
            if typ.upper not in ("REAL", "LREAL"):
                raise self.error(f"variable {name.text!r} has type {typ.text}: only REAL is "
                                 "supported", typ.line, f"{block} {name.text}")
            self.end_statement(f"{block} {name.text}")
            if name.text in self.names:
                raise self.error(f"variable {name.text!r} is declared twice", name.line,
                                 f"{block} {name.text}")
            self.names.add(name.text)
            var = _Var(name.text, name.line)
            if self.at("RANGE"):
                var.range_line = self.tok.line
                var.range = self.range_item(f"{block} {name.text} RANGE")
            into.append(var)
        self.next()

    def range_item(self, construct: str) -> tuple[float, float]:
        self.word("RANGE", construct)
        self.punct(":=", construct)
        self.punct("(", construct)
        lo = self.number(construct, "range minimum")
        self.punct("..", construct)
        hi = self.number(construct, "range maximum")
        self.punct(")", construct)
        self.end_statement(construct)
        return lo, hi

    def fuzzify_block(self) -> None:
        head = self.next()
        var = self.ident("FUZZIFY", "input name")
        construct = f"FUZZIFY {var.text}"
        if var.text not in {v.name for v in self.inputs}:
            raise self.error(f"FUZZIFY {var.text}: {var.text!r} is not declared in VAR_INPUT",
                             var.line, construct)
        if var.text in self.fuzzify:
            raise self.error(f"a second FUZZIFY block for {var.text!r} (first on line "
                             f"{self.fuzzify[var.text][0]})", head.line, construct)
        terms: list[tuple[str, int, object]] = []
        seen: set[str] = set()
        self.fuzzify[var.text] = (head.line, terms)
        while not self.at("END_FUZZIFY"):
            t = self.tok
            if t.kind == "eof":
                raise self.error("the file ends before END_FUZZIFY (is it truncated?)",
                                 t.line, construct)
            if self.at("RANGE"):
                self.fuzzify_range[var.text] = (self.range_item(f"{construct} RANGE"), t.line)
            elif self.at("TERM"):
                self.next()
                tname = self.ident(f"{construct} TERM", "term name")
                tc = f"{construct} TERM {tname.text}"
                if tname.text in seen:
                    raise self.error(f"input {var.text!r} has two terms named {tname.text!r}",
                                     tname.line, tc)
                seen.add(tname.text)
                self.punct(":=", tc)
                mf = self.membership(tc, tname.line)
                self.end_statement(tc)
                terms.append((tname.text, tname.line, mf))
            else:
                raise self.error(f"unexpected {t.text!r} in {construct}: expected TERM, RANGE "
                                 "or END_FUZZIFY", t.line, construct)
        self.next()

    def membership(self, construct: str, line: int) -> object:
        t = self.tok
        kw = {"source": self.source, "line": line, "construct": construct}
        if t.kind == "punct" and t.text == "(":
            points: list[tuple[float, float]] = []
            while self.tok.kind == "punct" and self.tok.text == "(":
                self.next()
                x = self.number(construct, "point x")
                self.punct(",", construct)
                y = self.number(construct, "point membership")
                self.punct(")", construct)
                points.append((x, y))
            return build(PiecewiseLinear, points=points, **kw)
        if t.kind == "num":
            raise self.error("a singleton input term is not supported (inputs need a point "
                             "list or a jFuzzyLogic membership function)", t.line, construct)
        if t.kind != "id":
            raise self.error(f"expected a membership function, got {t.text!r}", t.line,
                             construct)
        key = t.upper
        if key in _UNSUPPORTED_MF:
            raise self.error(f"membership function {t.text!r} is not supported (supported: "
                             "point lists, trian, trape, gauss, gauss2, gbell, sigm)", t.line,
                             construct)
        if key not in _MF_ARITY:
            raise self.error(f"unknown membership function {t.text!r} (supported: point "
                             "lists, trian, trape, gauss, gauss2, gbell, sigm)", t.line,
                             construct)
        self.next()
        p = [self.number(construct, f"{t.text} parameter {i + 1}")
             for i in range(_MF_ARITY[key])]
        if self.tok.kind == "num":
            raise self.error(f"{t.text} takes {_MF_ARITY[key]} parameters, got more",
                             self.tok.line, construct)
        construct_kind = f"{construct} ({t.text.lower()})"
        kw["construct"] = construct_kind
        if key == "TRIAN":
            return build(Triangular, a=p[0], b=p[1], c=p[2], **kw)
        if key == "TRAPE":
            return build(Trapezoidal, a=p[0], b=p[1], c=p[2], d=p[3], **kw)
        if key == "GAUSS":
            return build(Gaussian, center=p[0], sigma=p[1], **kw)
        if key == "GAUSS2":
            return build(Gaussian2, left_center=p[0], left_sigma=p[1], right_center=p[2],
                         right_sigma=p[3], **kw)
        if key == "GBELL":
            return build(Bell, width=p[0], slope=p[1], center=p[2], **kw)
        return build(Sigmoid, slope=p[0], center=p[1], **kw)

    def defuzzify_block(self) -> None:
        head = self.next()
        var = self.ident("DEFUZZIFY", "output name")
        construct = f"DEFUZZIFY {var.text}"
        if var.text not in {v.name for v in self.outputs}:
            raise self.error(f"DEFUZZIFY {var.text}: {var.text!r} is not declared in "
                             "VAR_OUTPUT", var.line, construct)
        if self.defuzz_line is not None:
            raise self.error(f"a second DEFUZZIFY block (first on line {self.defuzz_line})",
                             head.line, construct)
        self.defuzz_line = head.line
        self.defuzz_var = var.text
        while not self.at("END_DEFUZZIFY"):
            t = self.tok
            if t.kind == "eof":
                raise self.error("the file ends before END_DEFUZZIFY (is it truncated?)",
                                 t.line, construct)
            if self.at("TERM"):
                self.next()
                tname = self.ident(f"{construct} TERM", "term name")
                tc = f"{construct} TERM {tname.text}"
                if tname.text in self.singleton_names:
                    raise self.error(f"output {var.text!r} has two terms named {tname.text!r}",
                                     tname.line, tc)
                self.singleton_names.add(tname.text)
                self.punct(":=", tc)
                if self.tok.kind != "num":
                    raise self.error(
                        f"output term {tname.text!r} is not a singleton: Mamdani output terms "
                        "are not supported; exotune reads Sugeno outputs (TERM t := value;)",
                        self.tok.line, tc)
                value = self.number(tc, "singleton value")
                self.end_statement(tc)
                self.singletons.append((tname.text, value, tname.line))
            elif self.at("METHOD"):
                self.next()
                self.punct(":", f"{construct} METHOD")
                m = self.expect("id", None, f"{construct} METHOD", "a method")
                if m.upper != "COGS":
                    raise self.error(
                        f"METHOD : {m.text} is not supported: exotune reads Sugeno systems, "
                        "whose FCL form is METHOD : COGS (center of gravity of singletons)",
                        m.line, f"{construct} METHOD")
                self.method = (m.upper, m.line)
                self.end_statement(f"{construct} METHOD")
            elif self.at("DEFAULT"):
                self.next()
                self.punct(":=", f"{construct} DEFAULT")
                if self.at("NC"):
                    raise self.error("DEFAULT := NC (keep the last output) is not supported: "
                                     "give a value", self.tok.line, f"{construct} DEFAULT")
                self.default = (self.number(f"{construct} DEFAULT", "DEFAULT"), t.line)
                self.end_statement(f"{construct} DEFAULT")
            elif self.at("RANGE"):
                self.out_range = (self.range_item(f"{construct} RANGE"), t.line)
            elif self.at("ACCU"):
                self.defuzz_accu = self.accu(f"{construct} ACCU")
            elif self.at("LOCK"):
                raise self.error("LOCK is not supported", t.line, f"{construct} LOCK")
            else:
                raise self.error(f"unexpected {t.text!r} in {construct}: expected TERM, METHOD,"
                                 " DEFAULT, RANGE or END_DEFUZZIFY", t.line, construct)
        self.next()

    def accu(self, construct: str) -> tuple[str, int]:
        self.next()
        self.punct(":", construct)
        a = self.expect("id", None, construct, "an accumulation method")
        if a.upper not in _ACCU:
            raise self.error(f"unknown accumulation method {a.text!r}", a.line, construct)
        self.end_statement(construct)
        return a.upper, a.line

    def rule_block(self) -> None:
        head = self.next()
        name = ""
        if self.tok.kind == "id" and self.tok.upper not in KEYWORDS:
            name = self.next().text
        block = _Block(name, head.line)
        self.blocks.append(block)
        construct = f"RULEBLOCK {name}".strip()
        while not self.at("END_RULEBLOCK"):
            t = self.tok
            if t.kind == "eof":
                raise self.error("the file ends before END_RULEBLOCK (is it truncated?)",
                                 t.line, construct)
            if self.at("AND", "OR"):
                self.next()
                c = f"{construct} {t.upper}"
                self.punct(":", c)
                op = self.expect("id", None, c, "an operator")
                self.end_statement(c)
                if t.upper == "AND":
                    block.and_op = (op.upper, op.line)
                else:
                    block.or_op = (op.upper, op.line)
            elif self.at("ACT"):
                self.next()
                self.punct(":", f"{construct} ACT")
                act = self.expect("id", None, f"{construct} ACT", "an activation method")
                if act.upper not in ("MIN", "PROD"):
                    raise self.error(f"unknown activation method {act.text!r}", act.line,
                                     f"{construct} ACT")
                self.end_statement(f"{construct} ACT")
            elif self.at("ACCU"):
                block.accu = self.accu(f"{construct} ACCU")
            elif self.at("RULE"):
                if sum(len(b.rules) for b in self.blocks) >= MAX_RULES:
                    raise too_many_rules(source=self.source, line=t.line, construct="RULE")
                block.rules.append(self.rule(len(self.blocks) - 1))
            else:
                raise self.error(f"unexpected {t.text!r} in {construct}: expected AND, OR, ACT, "
                                 "ACCU, RULE or END_RULEBLOCK", t.line, construct)
        self.next()

    def rule(self, block: int) -> _RuleText:
        head = self.next()
        label = self.tok
        if label.kind not in ("id", "num"):
            raise self.error(f"expected a rule name after RULE, got {label.text!r}", label.line,
                             "RULE")
        self.next()
        construct = f"RULE {label.text}"
        self.punct(":", construct)
        self.word("IF", construct)
        tree = self.condition(construct)
        self.word("THEN", construct)
        out = self.ident(construct, "output name")
        self.word("IS", construct)
        if self.at("NOT"):
            raise self.error("NOT in the consequent is not supported", self.tok.line,
                             construct)
        term = self.ident(construct, "output term")
        if self.tok.kind == "punct" and self.tok.text == ",":
            raise self.error("a rule with several conclusions is not supported (one output)",
                             self.tok.line, construct)
        weight = 1.0
        if self.at("WITH"):
            self.next()
            weight = self.number(construct, "rule weight")
        self.end_statement(construct)
        return _RuleText(label.text, head.line, tree, out.text, term.text, weight, block)

    def condition(self, construct: str) -> Tree:
        first = self.subcondition(construct)
        node: Node | None = None
        result: Tree = first
        while self.at("AND", "OR"):
            op = self.next().upper.lower()
            rhs = self.subcondition(construct)
            if node is None or node.op != op:
                node = Node(op, [result, rhs])
                result = node
            else:
                node.children.append(rhs)
        return result

    def subcondition(self, construct: str) -> Tree:
        if self.at("NOT") or (self.tok.kind == "punct" and self.tok.text == "("):
            self.depth += 1
            try:
                if self.depth > MAX_NESTING:
                    raise too_deep(source=self.source, line=self.tok.line, construct=construct)
                if self.at("NOT"):
                    self.next()
                    return Neg(self.subcondition(construct))
                self.next()
                inner = self.condition(construct)
                self.punct(")", construct)
                return inner
            finally:
                self.depth -= 1
        var = self.ident(construct, "input name")
        self.word("IS", construct)
        negated = False
        if self.at("NOT"):
            self.next()
            negated = True
        term = self.ident(construct, "term name")
        return Leaf(var.text, term.text, negated)

    # --- semantic checks -------------------------------------------------------------------

    def build(self, name: str, start_line: int) -> ControllerSpec:
        src = self.source
        if not self.inputs:
            raise self.error("no VAR_INPUT variables", start_line, "VAR_INPUT")
        if len(self.outputs) != 1:
            line = self.outputs[1].line if len(self.outputs) > 1 else start_line
            raise self.error(f"{len(self.outputs)} output variables: exotune reads "
                             "single-output systems (one VAR_OUTPUT variable)", line,
                             "VAR_OUTPUT")
        inputs: list[InputVariable] = []
        for v in self.inputs:
            if v.name not in self.fuzzify:
                raise self.error(f"input {v.name!r} has no FUZZIFY block", v.line,
                                 f"VAR_INPUT {v.name}")
            fline, raw_terms = self.fuzzify[v.name]
            if not raw_terms:
                raise self.error(f"FUZZIFY {v.name} has no terms", fline, f"FUZZIFY {v.name}")
            rng, rline = self.resolve_range(v, fline, raw_terms)
            terms = [build(Term, name=n, mf=mf, source=src, line=ln,
                           construct=f"FUZZIFY {v.name} TERM {n}") for n, ln, mf in raw_terms]
            inputs.append(build(InputVariable, source=src, line=rline,
                                construct=f"FUZZIFY {v.name}", name=v.name, range=rng,
                                terms=terms))
        ov = self.outputs[0]
        if self.defuzz_line is None:
            raise self.error(f"output {ov.name!r} has no DEFUZZIFY block", ov.line,
                             f"VAR_OUTPUT {ov.name}")
        dc = f"DEFUZZIFY {ov.name}"
        if not self.singletons:
            raise self.error(f"{dc} has no terms", self.defuzz_line, dc)
        if self.method is None:
            raise self.error(f"{dc} has no METHOD: exotune reads METHOD : COGS",
                             self.defuzz_line, dc)
        if ov.range is not None and self.out_range is not None and ov.range != \
                self.out_range[0]:
            raise self.error(f"{dc} RANGE {self.out_range[0]} differs from the range declared "
                             f"in VAR_OUTPUT {ov.range}", self.out_range[1], f"{dc} RANGE")
        if self.out_range is not None:
            orng, oline = self.out_range
        elif ov.range is not None:
            orng, oline = ov.range, ov.range_line or ov.line
        else:
            values = [v for _, v, _ in self.singletons]
            orng, oline = (min(values), max(values)), self.defuzz_line
            if not orng[0] < orng[1]:
                raise self.error(f"{dc} has no RANGE and its singletons do not span one: add "
                                 "RANGE := (min .. max);", self.defuzz_line, dc)
        if not orng[0] < orng[1]:
            raise self.error(f"RANGE needs min < max, got {orng}", oline, f"{dc} RANGE")
        out_terms = [build(OutputTerm, name=n, consequent=Constant(value=v), source=src,
                           line=ln, construct=f"{dc} TERM {n}")
                     for n, v, ln in self.singletons]
        output = build(OutputVariable, source=src, line=oline, construct=dc, name=ov.name,
                       range=orng, terms=out_terms)
        and_m, or_m, rules = self.rules(inputs, output)
        no_fire = NoFirePolicy(mode="constant",
                               value=self.default[0] if self.default else 0.0)
        return finish(source=src, line=start_line, name=name, inputs=inputs, output=output,
                      rules=rules, and_method=and_m, or_method=or_m,
                      defuzzifier="weighted_average", no_fire=no_fire)

    def resolve_range(self, v: _Var, fline: int, raw_terms: list[tuple[str, int, object]]
                      ) -> tuple[tuple[float, float], int]:
        given = self.fuzzify_range.get(v.name)
        if given is not None and v.range is not None and given[0] != v.range:
            raise self.error(f"FUZZIFY {v.name} RANGE {given[0]} differs from the range "
                             f"declared in VAR_INPUT {v.range}", given[1],
                             f"FUZZIFY {v.name} RANGE")
        if given is not None:
            rng, line = given
        elif v.range is not None:
            rng, line = v.range, v.range_line or v.line
        else:
            if not all(isinstance(mf, PiecewiseLinear) for _, _, mf in raw_terms):
                raise self.error(
                    f"input {v.name!r} has no RANGE and not all its terms are point lists: add "
                    f"RANGE := (min .. max); to FUZZIFY {v.name}", fline, f"FUZZIFY {v.name}")
            xs = [p[0] for _, _, mf in raw_terms for p in mf.points]  # type: ignore[attr-defined]
            rng, line = (min(xs), max(xs)), fline
        if not rng[0] < rng[1]:
            raise self.error(f"the range of input {v.name!r} needs min < max, got {rng}", line,
                             f"FUZZIFY {v.name} RANGE")
        return rng, line

    def rules(self, inputs: list[InputVariable], output: OutputVariable
              ) -> tuple[str, str, list[Rule]]:
        if not self.blocks:
            raise self.error("no RULEBLOCK", self.toks[-1].line, "RULEBLOCK")
        terms_of = {v.name: {t.name for t in v.terms} for v in inputs}
        out_terms = {t.name for t in output.terms}
        # (spec method, line) per connective: the one rules use, else the first declared.
        chosen: dict[str, tuple[str, int] | None] = {"and": None, "or": None}
        used: dict[str, bool] = {"and": False, "or": False}
        rules: list[Rule] = []
        lines: list[int] = []
        for block in self.blocks:
            bc = f"RULEBLOCK {block.name}".strip()
            and_op, or_op = block.and_op, block.or_op
            if and_op is None and or_op is None:
                and_op, or_op = ("MIN", block.line), ("MAX", block.line)
            elif and_op is None:
                assert or_op is not None
                and_op = (_DUAL_OF_OR.get(or_op[0], or_op[0] + " (dual)"), or_op[1])
            elif or_op is None:
                or_op = (_DUAL_OF_AND.get(and_op[0], and_op[0] + " (dual)"), and_op[1])
            ops = {"and": and_op, "or": or_op}
            for conn, op in ops.items():
                table = _AND if conn == "and" else _OR
                if chosen[conn] is None and op[0] in table:
                    chosen[conn] = (table[op[0]], op[1])
            if not block.rules:
                raise self.error(f"{bc} has no rules", block.line, bc)
            for rt in block.rules:
                rc = f"RULE {rt.name}"
                try:
                    conn_or_none, leaves = flatten(rt.tree)
                except ValueError as exc:
                    raise self.error(str(exc), rt.line, rc) from None
                for lf in leaves:
                    if lf.input not in terms_of:
                        what = ("the output" if lf.input == output.name else "not an input")
                        raise self.error(f"{rc} uses {lf.input!r}, which is {what}", rt.line,
                                         rc)
                    if lf.term not in terms_of[lf.input]:
                        raise self.error(f"{rc}: input {lf.input!r} has no term {lf.term!r}",
                                         rt.line, rc)
                if rt.output != output.name:
                    raise self.error(f"{rc} concludes {rt.output!r}, but the output is "
                                     f"{output.name!r}", rt.line, rc)
                if rt.term not in out_terms:
                    raise self.error(f"{rc}: output {output.name!r} has no term {rt.term!r}",
                                     rt.line, rc)
                if conn_or_none is not None:
                    conn = conn_or_none
                    op = ops[conn]
                    table = _AND if conn == "and" else _OR
                    if op[0] not in table:
                        raise self.error(
                            f"{rc} uses {conn.upper()}, but the rule block's "
                            f"{conn.upper()} method {op[0]} is not supported (exotune "
                            f"supports {', '.join(table)})", rt.line, rc)
                    method = table[op[0]]
                    prev = chosen[conn]
                    if used[conn] and prev is not None and prev[0] != method:
                        raise self.error(
                            f"rule blocks use different {conn.upper()} methods (line "
                            f"{prev[1]} and line {op[1]}); exotune has one per controller",
                            op[1], f"{bc} {conn.upper()}")
                    if not used[conn]:
                        chosen[conn] = (method, op[1])
                        used[conn] = True
                rules.append(build(Rule, source=self.source, line=rt.line, construct=rc,
                                   when=clauses_of(leaves), connective=conn_or_none or "and",
                                   then=rt.term, weight=rt.weight))
                lines.append(rt.line)
        and_m = chosen["and"][0] if chosen["and"] else "product"
        or_m = chosen["or"][0] if chosen["or"] else "max"
        for term, idx in multiply_concluded(rules).items():
            for i in idx:
                blk = self.blocks[self._block_of(i)]
                accu = blk.accu or self.defuzz_accu
                if accu is None or accu[0] != "SUM":
                    have = f"ACCU : {accu[0]}" if accu else "no ACCU (MAX)"
                    raise self.error(
                        f"output term {term!r} is concluded by {len(idx)} rules (lines "
                        f"{', '.join(str(lines[j]) for j in idx)}) and the rule block has "
                        f"{have}: COGS then differs from the TSK weighted average; use "
                        "ACCU : SUM", accu[1] if accu else blk.line,
                        f"RULEBLOCK {blk.name} ACCU".replace("  ", " "))
        return and_m, or_m, rules

    def _block_of(self, rule_index: int) -> int:
        k = 0
        for b, block in enumerate(self.blocks):
            k += len(block.rules)
            if rule_index < k:
                return b
        return len(self.blocks) - 1


def loads(text: str, source: str = "<fcl>") -> ControllerSpec:
    """The spec in FCL ``text``; FormatError names the line of any problem."""
    return _Parser(text, source).parse()


# --- writer ---------------------------------------------------------------------------------


def _cannot(what: str, construct: str) -> FormatError:
    return FormatError(f"{what} cannot be written as FCL; write .fis or .fll instead",
                       source=EXTENSION, construct=construct)


def _mf(mf: object) -> str:
    if isinstance(mf, PiecewiseLinear):
        return " ".join(f"({num(x)}, {num(y)})" for x, y in mf.points)
    if isinstance(mf, Triangular):
        return f"trian {num(mf.a)} {num(mf.b)} {num(mf.c)}"
    if isinstance(mf, Trapezoidal):
        return f"trape {num(mf.a)} {num(mf.b)} {num(mf.c)} {num(mf.d)}"
    if isinstance(mf, Gaussian):
        return f"gauss {num(mf.center)} {num(mf.sigma)}"
    if isinstance(mf, Gaussian2):
        return (f"gauss2 {num(mf.left_center)} {num(mf.left_sigma)} {num(mf.right_center)} "
                f"{num(mf.right_sigma)}")
    if isinstance(mf, Bell):
        return f"gbell {num(mf.width)} {num(mf.slope)} {num(mf.center)}"
    assert isinstance(mf, Sigmoid)
    return f"sigm {num(mf.slope)} {num(mf.center)}"


def _comment(text: str) -> str:
    return " ".join(text.replace("(*", "( *").replace("*)", "* )").split())


def dumps(spec: ControllerSpec) -> str:
    """``spec`` as FCL text (jFuzzyLogic dialect)."""
    check_writable(spec, EXTENSION)
    if spec.defuzzifier != "weighted_average":
        raise _cannot("the weighted_sum defuzzifier (FCL's COGS is a weighted average)",
                      "defuzzifier")
    for t in spec.output.terms:
        if not isinstance(t.consequent, Constant):
            raise _cannot(f"output term {t.name!r} has a linear consequent, which", t.name)
    names = [spec.name, spec.output.name, *(t.name for t in spec.output.terms)]
    for v in spec.inputs:
        names += [v.name, *(t.name for t in v.terms)]
    for n in names:
        if n.upper() in KEYWORDS:
            raise FormatError(f"the name {n!r} is an FCL keyword and cannot be written as FCL; "
                              "rename it, or write .fis or .fll instead", source=EXTENSION,
                              construct=n)
    out: list[str] = []
    if spec.description:
        out.append(f"(* {_comment(spec.description)} *)")
    out += [f"FUNCTION_BLOCK {spec.name}", "", "VAR_INPUT"]
    for v in spec.inputs:
        out.append(f"    {v.name} : REAL; RANGE := ({num(v.range[0])} .. {num(v.range[1])});"
                   + (f" (* {_comment(v.description)} *)" if v.description else ""))
    out += ["END_VAR", "", "VAR_OUTPUT",
            f"    {spec.output.name} : REAL;"
            + (f" (* {_comment(spec.output.description)} *)" if spec.output.description
               else ""),
            "END_VAR", ""]
    for v in spec.inputs:
        out.append(f"FUZZIFY {v.name}")
        out += [f"    TERM {t.name} := {_mf(t.mf)};" for t in v.terms]
        out += ["END_FUZZIFY", ""]
    lo, hi = spec.output.range
    out.append(f"DEFUZZIFY {spec.output.name}")
    for t in spec.output.terms:
        assert isinstance(t.consequent, Constant)
        out.append(f"    TERM {t.name} := {num(t.consequent.value)};")
    out += ["    METHOD : COGS;", f"    DEFAULT := {num(spec.fallback_value())};",
            f"    RANGE := ({num(lo)} .. {num(hi)});", "END_DEFUZZIFY", "", "RULEBLOCK rules",
            f"    AND : {'PROD' if spec.and_method == 'product' else 'MIN'};",
            f"    OR : {'ASUM' if spec.or_method == 'probor' else 'MAX'};",
            "    ACT : MIN;",
            f"    ACCU : {'SUM' if multiply_concluded(spec.rules) else 'MAX'};"]
    for r, rule in enumerate(spec.rules, start=1):
        joined = f" {rule.connective.upper()} ".join(
            f"{c.input} IS {'NOT ' if c.negated else ''}{c.term}" for c in rule.when)
        weight = f" WITH {num(rule.weight)}" if rule.weight != 1.0 else ""
        out.append(f"    RULE {r} : IF {joined} THEN {spec.output.name} IS {rule.then}"
                   f"{weight};")
    out += ["END_RULEBLOCK", "", "END_FUNCTION_BLOCK"]
    return "\n".join(out) + "\n"
