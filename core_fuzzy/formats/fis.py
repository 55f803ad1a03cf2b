"""MATLAB Fuzzy Logic Toolbox ``.fis`` files (type-1 Sugeno systems): reader and writer.

Reads the text format written by ``writefis`` in every MATLAB release, including the R2018b+
variants (``Version=2.0``, ``DisableStructuralChecks``, ``AggMethod='sum'``):

* ``[System]``: ``Type='sugeno'`` only; one output; ``AndMethod`` prod|min, ``OrMethod``
  max|probor, ``DefuzzMethod`` wtaver|wtsum; ``ImpMethod`` (prod|min) and ``AggMethod``
  (sum|max|probor) are accepted and ignored, as MATLAB ignores them for Sugeno systems.
  Missing methods take MATLAB's ``sugfis`` defaults (prod, probor, wtaver).
* ``[InputN]`` MFs: trimf, trapmf, gaussmf ``[sigma c]``, gbellmf ``[a b c]`` (width, slope,
  center), sigmf ``[a c]`` (slope, center), gauss2mf ``[sig1 c1 sig2 c2]``, and linsmf /
  linzmf ``[a b]`` (read as two-point piecewise-linear terms).
* ``[Output1]`` MFs: ``constant [v]`` and ``linear [p1 ... pn r]``.
* ``[Rules]``: ``i1 i2 ..., o (weight) : c`` with 0 = don't care, a negative index = NOT,
  ``c`` 1 = AND, 2 = OR. Fractional indices (MATLAB's old hedge encoding) are rejected.

A read spec gets ``no_fire = midrange``: MATLAB outputs the middle of the output range when no
rule fires. Names must already be identifiers (MATLAB allows spaces and more): a file with
other names is rejected with the line to fix, never silently renamed. ``%`` lines are skipped.

Differences a reader should know: exotune always clips inputs to their range (MATLAB evaluates
out-of-range inputs as given, with a warning); with ``wtsum`` and no rule firing MATLAB may
output 0 where exotune outputs the midrange.

Writing refuses what MATLAB cannot express: piecewise terms other than the shapes of trimf,
trapmf, linsmf and linzmf, a rule naming one input twice, and a constant ``no_fire`` value other
than the midrange. Descriptions have no place in a .fis file and are dropped.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from core_fuzzy.errors import FormatError
from core_fuzzy.formats._common import (
    MAX_RULES,
    build,
    check_writable,
    default_name,
    fail,
    finish,
    num,
    parse_number,
    split_lines,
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
from core_fuzzy.rules import Clause, Rule
from core_fuzzy.spec import ControllerSpec, NoFirePolicy
from core_fuzzy.variables import (
    Constant,
    InputVariable,
    Linear,
    OutputTerm,
    OutputVariable,
    Term,
)

EXTENSION = ".fis"
DESCRIPTION = "MATLAB Fuzzy Logic Toolbox FIS (Sugeno)"

_SECTION_RE = re.compile(r"^\[\s*([A-Za-z]+)(\d*)\s*\]$")
_ENTRY_RE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)\s*=\s*(.*)$")
_STRING_RE = re.compile(r"^'([^']*)'$")
_VECTOR_RE = re.compile(r"^\[([^\]\[]*)\]$")
_MF_RE = re.compile(r"^'([^']*)'\s*:\s*'([^']*)'\s*,\s*\[([^\]\[]*)\]$")
_RULE_RE = re.compile(
    r"^(?P<ante>[^,()]*?)\s*,\s*(?P<cons>[^,()]+?)\s*\(\s*(?P<w>[^()]*?)\s*\)\s*:\s*"
    r"(?P<conn>\S+)$")

_SYSTEM_KEYS = {"Name", "Type", "Version", "NumInputs", "NumOutputs", "NumRules", "AndMethod",
                "OrMethod", "ImpMethod", "AggMethod", "DefuzzMethod", "DisableStructuralChecks"}
_VAR_KEYS = {"Name", "Range", "NumMFs"}

#: MATLAB MF name -> (number of parameters, what the parameters are).
_INPUT_MFS: dict[str, tuple[int, str]] = {
    "trimf": (3, "[a b c]"),
    "trapmf": (4, "[a b c d]"),
    "gaussmf": (2, "[sigma c]"),
    "gbellmf": (3, "[a b c]"),
    "sigmf": (2, "[a c]"),
    "gauss2mf": (4, "[sig1 c1 sig2 c2]"),
    "linsmf": (2, "[a b]"),
    "linzmf": (2, "[a b]"),
}
_KNOWN_UNSUPPORTED = {"zmf", "smf", "pimf", "dsigmf", "psigmf", "constant", "linear"}

_AND = {"prod": "product", "min": "min"}
_OR = {"max": "max", "probor": "probor"}
_DEFUZZ = {"wtaver": "weighted_average", "wtsum": "weighted_sum"}
_IMP = {"prod", "min"}
_AGG = {"sum", "max", "probor"}


@dataclass
class _Entry:
    line: int
    key: str
    value: str


@dataclass
class _Section:
    name: str  # "System", "Input1", "Output1", "Rules"
    line: int
    entries: list[_Entry] = field(default_factory=list)
    last: bool = False  # the last section in the file

    def where(self, key: str = "") -> str:
        return f"[{self.name}] {key}".strip()


class _Reader:
    def __init__(self, text: str, source: str) -> None:
        self.source = source
        self.lines = split_lines(text)
        self.n_lines = len(self.lines)

    def error(self, message: str, line: int | None, construct: str) -> FormatError:
        return fail(message, source=self.source, line=line, construct=construct)

    # --- lexical layer ---------------------------------------------------------------------

    def sections(self) -> dict[str, _Section]:
        out: dict[str, _Section] = {}
        current: _Section | None = None
        for no, raw in enumerate(self.lines, start=1):
            text = raw.strip()
            if not text or text.startswith("%"):
                continue
            m = _SECTION_RE.match(text)
            if m:
                name = m.group(1) + m.group(2)
                kind = m.group(1)
                if kind not in ("System", "Input", "Output", "Rules") or (
                        kind in ("Input", "Output") and not m.group(2)) or (
                        kind in ("System", "Rules") and m.group(2)):
                    raise self.error(f"unknown section [{name}]: a .fis file has [System], "
                                     "[Input1]..[InputN], [Output1] and [Rules]", no,
                                     f"[{name}]")
                if name in out:
                    raise self.error(f"section [{name}] appears twice (first on line "
                                     f"{out[name].line})", no, f"[{name}]")
                current = _Section(name, no)
                out[name] = current
                continue
            if current is None:
                raise self.error(f"expected the [System] section, got {text!r}", no,
                                 "[System]")
            if current.name == "Rules":
                current.entries.append(_Entry(no, "", text))
                continue
            m = _ENTRY_RE.match(text)
            if not m:
                raise self.error(f"expected key=value in [{current.name}], got {text!r}", no,
                                 current.where())
            current.entries.append(_Entry(no, m.group(1), m.group(2).strip()))
        if current is not None:
            current.last = True
        return out

    def keyed(self, sec: _Section, allowed: set[str], pattern: re.Pattern[str] | None = None
              ) -> dict[str, _Entry]:
        out: dict[str, _Entry] = {}
        for e in sec.entries:
            if e.key not in allowed and not (pattern and pattern.match(e.key)):
                raise self.error(
                    f"unknown key {e.key!r} in [{sec.name}] (expected "
                    f"{', '.join(sorted(allowed))}{', MFk' if pattern else ''})", e.line,
                    sec.where(e.key))
            if e.key in out:
                raise self.error(f"{e.key} is given twice in [{sec.name}] (first on line "
                                 f"{out[e.key].line})", e.line, sec.where(e.key))
            out[e.key] = e
        return out

    def require(self, sec: _Section, entries: dict[str, _Entry], key: str) -> _Entry:
        if key not in entries:
            hint = " (is the file truncated?)" if sec.last else ""
            raise self.error(f"{key} is missing{hint}",
                             sec.entries[-1].line if sec.last and sec.entries else sec.line,
                             sec.where(key))
        return entries[key]

    def string(self, sec: _Section, e: _Entry) -> str:
        m = _STRING_RE.match(e.value)
        if not m:
            raise self.error(f"{e.key} must be a quoted string like {e.key}='...', got "
                             f"{e.value!r}", e.line, sec.where(e.key))
        return m.group(1)

    def integer(self, sec: _Section, e: _Entry, minimum: int = 0) -> int:
        if not re.fullmatch(r"[+-]?\d+", e.value):
            raise self.error(f"{e.key} must be a whole number, got {e.value!r}", e.line,
                             sec.where(e.key))
        v = int(e.value)
        if v < minimum:
            raise self.error(f"{e.key} must be at least {minimum}, got {v}", e.line,
                             sec.where(e.key))
        return v

    def vector(self, sec: _Section, e: _Entry, body: str, what: str) -> list[float]:
        items = [t for t in re.split(r"[\s,;]+", body.strip()) if t]
        return [parse_number(t, what=what, source=self.source, line=e.line,
                             construct=sec.where(e.key)) for t in items]

    def name(self, sec: _Section, e: _Entry, text: str, what: str) -> str:
        return _check_name(text, what=what, source=self.source, line=e.line,
                           construct=sec.where(e.key))

    # --- the system ------------------------------------------------------------------------

    def read(self) -> ControllerSpec:
        secs = self.sections()
        last_line = self.n_lines or 1
        if "System" not in secs:
            raise self.error("no [System] section: this is not a .fis file (or it is empty)",
                             1 if not secs else min(s.line for s in secs.values()), "[System]")
        sysec = secs["System"]
        sy = self.keyed(sysec, _SYSTEM_KEYS)
        typ = self.string(sysec, self.require(sysec, sy, "Type"))
        if typ.lower() != "sugeno":
            raise self.error(
                f"Type='{typ}' is not supported: exotune reads Sugeno systems only "
                "(type-1 Takagi-Sugeno-Kang)", sy["Type"].line, "[System] Type")
        name = (self.name(sysec, sy["Name"], self.string(sysec, sy["Name"]), "system name")
                if "Name" in sy else default_name(self.source))
        n_in = self.integer(sysec, self.require(sysec, sy, "NumInputs"), minimum=1)
        n_out = self.integer(sysec, self.require(sysec, sy, "NumOutputs"))
        if n_out != 1:
            raise self.error(f"NumOutputs={n_out} is not supported: exotune reads "
                             "single-output systems only", sy["NumOutputs"].line,
                             "[System] NumOutputs")
        n_rules = self.integer(sysec, self.require(sysec, sy, "NumRules"))
        and_m = self.method(sysec, sy, "AndMethod", _AND, "prod")
        or_m = self.method(sysec, sy, "OrMethod", _OR, "probor")
        defuzz = self.method(sysec, sy, "DefuzzMethod", _DEFUZZ, "wtaver")
        for key, allowed in (("ImpMethod", _IMP), ("AggMethod", _AGG)):
            if key in sy:
                v = self.string(sysec, sy[key])
                if v not in allowed:
                    raise self.error(
                        f"{key}='{v}' is not a Sugeno {key} (expected "
                        f"{' or '.join(sorted(allowed))})", sy[key].line, f"[System] {key}")
        for key in ("Version", "DisableStructuralChecks"):
            if key in sy and not re.fullmatch(r"'?[\w.]+'?", sy[key].value):
                raise self.error(f"{key} has an unreadable value {sy[key].value!r}",
                                 sy[key].line, f"[System] {key}")

        for sname, sec in secs.items():
            if sname.startswith("Input") and not 1 <= int(sname[5:]) <= n_in:
                raise self.error(f"[{sname}] but NumInputs={n_in}", sec.line, f"[{sname}]")
            if sname.startswith("Output") and sname != "Output1":
                raise self.error(f"[{sname}] but NumOutputs=1", sec.line, f"[{sname}]")
        inputs: list[InputVariable] = []
        input_lines: dict[str, int] = {}
        for i in range(1, n_in + 1):
            sec = self.section(secs, f"Input{i}", last_line)
            var = self.input(sec)
            if var.name in input_lines:
                raise self.error(f"two inputs are named {var.name!r} (also on line "
                                 f"{input_lines[var.name]})", sec.line, f"[{sec.name}] Name")
            input_lines[var.name] = sec.line
            inputs.append(var)
        osec = self.section(secs, "Output1", last_line)
        output = self.output(osec, n_in)
        if output.name in input_lines:
            raise self.error(f"the output and an input are both named {output.name!r}",
                             osec.line, "[Output1] Name")
        rsec = self.section(secs, "Rules", last_line)
        rules = self.rules(rsec, n_rules, inputs, output)
        return finish(source=self.source, line=sysec.line, name=name, inputs=inputs,
                      output=output, rules=rules, and_method=and_m, or_method=or_m,
                      defuzzifier=defuzz, no_fire=NoFirePolicy(mode="midrange"))

    def section(self, secs: dict[str, _Section], name: str, last_line: int) -> _Section:
        if name not in secs:
            raise self.error(f"the file has no [{name}] section (is it truncated?)",
                             last_line, f"[{name}]")
        return secs[name]

    def method(self, sec: _Section, sy: dict[str, _Entry], key: str, table: dict[str, str],
               default: str) -> str:
        if key not in sy:
            return table[default]
        v = self.string(sec, sy[key])
        if v not in table:
            raise self.error(f"{key}='{v}' is not supported (exotune supports "
                             f"{' and '.join(repr(k) for k in table)})", sy[key].line,
                             f"[System] {key}")
        return table[v]

    def variable_head(self, sec: _Section) -> tuple[str, tuple[float, float], list[_Entry]]:
        entries = self.keyed(sec, _VAR_KEYS, re.compile(r"^MF\d+$"))
        name_e = self.require(sec, entries, "Name")
        name = self.name(sec, name_e, self.string(sec, name_e), "variable name")
        range_e = self.require(sec, entries, "Range")
        m = _VECTOR_RE.match(range_e.value)
        rng = self.vector(sec, range_e, m.group(1), "a range bound") if m else []
        if len(rng) != 2:
            raise self.error(f"Range must be [min max], got {range_e.value!r}", range_e.line,
                             sec.where("Range"))
        if not rng[0] < rng[1]:
            raise self.error(f"Range needs min < max, got {range_e.value}", range_e.line,
                             sec.where("Range"))
        nmf_e = self.require(sec, entries, "NumMFs")
        n_mfs = self.integer(sec, nmf_e, minimum=1)
        mf_entries: list[_Entry] = []
        for k in range(1, n_mfs + 1):
            if f"MF{k}" not in entries:
                given = sum(1 for key in entries if key.startswith("MF"))
                hint = " (is the file truncated?)" if sec.last else ""
                raise self.error(
                    f"wrong number of MFs: NumMFs={n_mfs} but [{sec.name}] has {given} MF "
                    f"line(s) and no MF{k}{hint}", nmf_e.line, sec.where("NumMFs"))
            mf_entries.append(entries[f"MF{k}"])
        extra = [e for key, e in entries.items() if key.startswith("MF") and
                 int(key[2:]) not in range(1, n_mfs + 1)]
        if extra:
            raise self.error(f"wrong number of MFs: NumMFs={n_mfs} but {extra[0].key} is given",
                             extra[0].line, sec.where(extra[0].key))
        return name, (rng[0], rng[1]), mf_entries

    def mf_parts(self, sec: _Section, e: _Entry) -> tuple[str, str, list[float]]:
        m = _MF_RE.match(e.value)
        if not m:
            raise self.error(f"{e.key} must look like {e.key}='name':'type',[params], got "
                             f"{e.value!r}", e.line, sec.where(e.key))
        tname = self.name(sec, e, m.group(1), "MF name")
        params = self.vector(sec, e, m.group(3), f"a parameter of {tname!r}")
        return tname, m.group(2), params

    def input(self, sec: _Section) -> InputVariable:
        name, rng, mf_entries = self.variable_head(sec)
        terms: list[Term] = []
        seen: dict[str, int] = {}
        for e in mf_entries:
            tname, kind, p = self.mf_parts(sec, e)
            construct = sec.where(e.key)
            if tname in seen:
                raise self.error(f"input {name!r} has two MFs named {tname!r} (also on line "
                                 f"{seen[tname]})", e.line, construct)
            seen[tname] = e.line
            if kind not in _INPUT_MFS:
                what = ("is not supported" if kind in _KNOWN_UNSUPPORTED else "is unknown")
                raise self.error(
                    f"MF type '{kind}' {what} (supported input MFs: "
                    f"{', '.join(_INPUT_MFS)})", e.line, construct)
            count, layout = _INPUT_MFS[kind]
            if len(p) != count:
                raise self.error(f"{kind} takes {count} parameters {layout}, got {len(p)}",
                                 e.line, construct)
            mf: object
            kw = {"source": self.source, "line": e.line, "construct": f"{construct} {kind}"}
            if kind == "trimf":
                mf = build(Triangular, a=p[0], b=p[1], c=p[2], **kw)
            elif kind == "trapmf":
                mf = build(Trapezoidal, a=p[0], b=p[1], c=p[2], d=p[3], **kw)
            elif kind == "gaussmf":
                mf = build(Gaussian, sigma=p[0], center=p[1], **kw)
            elif kind == "gbellmf":
                mf = build(Bell, width=p[0], slope=p[1], center=p[2], **kw)
            elif kind == "sigmf":
                mf = build(Sigmoid, slope=p[0], center=p[1], **kw)
            elif kind == "gauss2mf":
                mf = build(Gaussian2, left_sigma=p[0], left_center=p[1], right_sigma=p[2],
                           right_center=p[3], **kw)
            elif kind == "linsmf":
                mf = build(PiecewiseLinear, points=[(p[0], 0.0), (p[1], 1.0)], **kw)
            else:  # linzmf
                mf = build(PiecewiseLinear, points=[(p[0], 1.0), (p[1], 0.0)], **kw)
            terms.append(build(Term, name=tname, mf=mf, **kw))
        return build(InputVariable, source=self.source, line=sec.line,
                     construct=f"[{sec.name}]", name=name, range=rng, terms=terms)

    def output(self, sec: _Section, n_in: int) -> OutputVariable:
        name, rng, mf_entries = self.variable_head(sec)
        terms: list[OutputTerm] = []
        seen: dict[str, int] = {}
        for e in mf_entries:
            tname, kind, p = self.mf_parts(sec, e)
            construct = sec.where(e.key)
            if tname in seen:
                raise self.error(f"output {name!r} has two MFs named {tname!r} (also on line "
                                 f"{seen[tname]})", e.line, construct)
            seen[tname] = e.line
            kw = {"source": self.source, "line": e.line, "construct": f"{construct} {kind}"}
            if kind == "constant":
                if len(p) != 1:
                    raise self.error(f"constant takes 1 parameter [v], got {len(p)}", e.line,
                                     construct)
                cons: object = build(Constant, value=p[0], **kw)
            elif kind == "linear":
                if len(p) != n_in + 1:
                    raise self.error(
                        f"linear takes NumInputs + 1 = {n_in + 1} parameters [p1 ... p{n_in} r]"
                        f", got {len(p)}", e.line, construct)
                cons = build(Linear, coefficients=p[:-1], constant=p[-1], **kw)
            elif kind in _INPUT_MFS or kind in _KNOWN_UNSUPPORTED:
                raise self.error(
                    f"output MF type '{kind}' is a Mamdani output: Sugeno outputs are "
                    "'constant' or 'linear'", e.line, construct)
            else:
                raise self.error(f"output MF type '{kind}' is unknown (Sugeno outputs are "
                                 "'constant' or 'linear')", e.line, construct)
            terms.append(build(OutputTerm, name=tname, consequent=cons, **kw))
        return build(OutputVariable, source=self.source, line=sec.line,
                     construct=f"[{sec.name}]", name=name, range=rng, terms=terms)

    def rules(self, sec: _Section, n_rules: int, inputs: list[InputVariable],
              output: OutputVariable) -> list[Rule]:
        rules: list[Rule] = []
        for k, e in enumerate(sec.entries, start=1):
            construct = f"[Rules] rule {k}"
            if k > MAX_RULES:
                raise too_many_rules(source=self.source, line=e.line, construct=construct)
            if k > n_rules:
                raise self.error(f"more rule lines than NumRules={n_rules}", e.line, construct)
            rules.append(self.rule(e, construct, inputs, output))
        if len(rules) < n_rules:
            line = sec.entries[-1].line if sec.entries else sec.line
            hint = " (is the file truncated?)" if sec.last else ""
            raise self.error(f"NumRules={n_rules} but [Rules] has {len(rules)} rule line(s)"
                             f"{hint}", line, "[Rules]")
        return rules

    def rule(self, e: _Entry, construct: str, inputs: list[InputVariable],
             output: OutputVariable) -> Rule:
        m = _RULE_RE.match(e.value)
        if not m:
            raise self.error(
                f"bad rule line {e.value!r}: expected input MF indices, a comma, the output "
                "MF index, the weight in parentheses and ': 1' (AND) or ': 2' (OR), e.g. "
                "'1 -2, 3 (1) : 1'", e.line, construct)
        ante = m.group("ante").split()
        cons = m.group("cons").split()
        if len(ante) != len(inputs):
            raise self.error(f"rule has {len(ante)} input indices but NumInputs="
                             f"{len(inputs)}", e.line, construct)
        if len(cons) != 1:
            raise self.error(f"rule has {len(cons)} output indices but NumOutputs=1",
                             e.line, construct)
        clauses: list[Clause] = []
        for var, tok in zip(inputs, ante, strict=True):
            idx = self.index(tok, e, construct, f"input {var.name!r}")
            if idx == 0:
                continue
            if abs(idx) > len(var.terms):
                raise self.error(f"MF index {idx} for input {var.name!r}, which has "
                                 f"{len(var.terms)} MFs", e.line, construct)
            clauses.append(Clause(input=var.name, term=var.terms[abs(idx) - 1].name,
                                  negated=idx < 0))
        oidx = self.index(cons[0], e, construct, f"output {output.name!r}")
        if oidx < 0:
            raise self.error("NOT on the consequent (negative output index) is not "
                             "supported for Sugeno outputs", e.line, construct)
        if not 1 <= oidx <= len(output.terms):
            raise self.error(f"output MF index {oidx}, but output {output.name!r} has "
                             f"{len(output.terms)} MFs", e.line, construct)
        if not clauses:
            raise self.error("rule has no antecedent (every input index is 0 = don't care); "
                             "exotune rules need at least one clause", e.line, construct)
        weight = parse_number(m.group("w"), what="rule weight", source=self.source,
                              line=e.line, construct=construct)
        conn = m.group("conn")
        if conn not in ("1", "2"):
            raise self.error(f"rule connection must be 1 (AND) or 2 (OR), got {conn!r}",
                             e.line, construct)
        return build(Rule, source=self.source, line=e.line, construct=construct,
                     when=clauses, connective="and" if conn == "1" else "or",
                     then=output.terms[oidx - 1].name, weight=weight)

    def index(self, tok: str, e: _Entry, construct: str, what: str) -> int:
        if re.fullmatch(r"[+-]?\d+", tok):
            return int(tok)
        v = parse_number(tok, what=f"MF index for {what}", source=self.source, line=e.line,
                         construct=construct)
        raise self.error(f"MF index {v} for {what} is not a whole number: MATLAB's hedge "
                         "encoding (e.g. 1.2 = 'very') is not supported", e.line, construct)


def loads(text: str, source: str = "<fis>") -> ControllerSpec:
    """The spec in MATLAB .fis ``text``; FormatError names the line of any problem."""
    return _Reader(text, source).read()


# --- writer ---------------------------------------------------------------------------------


def _piecewise_as_fis(pw: PiecewiseLinear) -> tuple[str, list[float]] | None:
    xs = [p[0] for p in pw.points]
    ys = tuple(p[1] for p in pw.points)
    shapes = {(0.0, 1.0, 0.0): "trimf", (0.0, 1.0, 1.0, 0.0): "trapmf",
              (0.0, 1.0): "linsmf", (1.0, 0.0): "linzmf"}
    kind = shapes.get(ys)
    return (kind, xs) if kind else None


def _mf(term: Term, var: InputVariable) -> tuple[str, list[float]]:
    mf = term.mf
    if isinstance(mf, Gaussian):
        return "gaussmf", [mf.sigma, mf.center]
    if isinstance(mf, Triangular):
        return "trimf", [mf.a, mf.b, mf.c]
    if isinstance(mf, Trapezoidal):
        return "trapmf", [mf.a, mf.b, mf.c, mf.d]
    if isinstance(mf, Bell):
        return "gbellmf", [mf.width, mf.slope, mf.center]
    if isinstance(mf, Sigmoid):
        return "sigmf", [mf.slope, mf.center]
    if isinstance(mf, Gaussian2):
        return "gauss2mf", [mf.left_sigma, mf.left_center, mf.right_sigma, mf.right_center]
    shape = _piecewise_as_fis(mf)
    if shape is None:
        raise FormatError(
            f"term {term.name!r} of input {var.name!r} is a piecewise-linear point list that "
            "no MATLAB MF expresses (only the shapes of trimf, trapmf, linsmf and linzmf "
            "can be written); write .fcl, .fll or .json instead", source=EXTENSION,
            construct=f"{var.name}.{term.name}")
    return shape


def dumps(spec: ControllerSpec) -> str:
    """``spec`` as MATLAB .fis text (R2018b+ layout, readable by older releases)."""
    check_writable(spec, EXTENSION)
    lo, hi = spec.output.range
    if spec.no_fire.mode == "constant" and spec.no_fire.value != 0.5 * (lo + hi):
        raise FormatError(
            f"no_fire is the constant {spec.no_fire.value!r}, but MATLAB always outputs the "
            f"middle of the output range ({num(0.5 * (lo + hi))}) when no rule fires; set "
            "no_fire to midrange, or write .fll, .fcl or .json instead", source=EXTENSION,
            construct="no_fire")
    out = [
        "[System]",
        f"Name='{spec.name}'",
        "Type='sugeno'",
        "Version=2.0",
        f"NumInputs={len(spec.inputs)}",
        "NumOutputs=1",
        f"NumRules={len(spec.rules)}",
        f"AndMethod='{'prod' if spec.and_method == 'product' else 'min'}'",
        f"OrMethod='{spec.or_method}'",
        "ImpMethod='prod'",
        "AggMethod='sum'",
        f"DefuzzMethod='{'wtaver' if spec.defuzzifier == 'weighted_average' else 'wtsum'}'",
        "",
    ]
    for i, var in enumerate(spec.inputs, start=1):
        out += [f"[Input{i}]", f"Name='{var.name}'",
                f"Range=[{num(var.range[0])} {num(var.range[1])}]", f"NumMFs={len(var.terms)}"]
        for k, term in enumerate(var.terms, start=1):
            kind, params = _mf(term, var)
            out.append(f"MF{k}='{term.name}':'{kind}',[{' '.join(num(p) for p in params)}]")
        out.append("")
    out += ["[Output1]", f"Name='{spec.output.name}'", f"Range=[{num(lo)} {num(hi)}]",
            f"NumMFs={len(spec.output.terms)}"]
    n_in = len(spec.inputs)
    for k, ot in enumerate(spec.output.terms, start=1):
        c = ot.consequent
        if isinstance(c, Constant):
            out.append(f"MF{k}='{ot.name}':'constant',[{num(c.value)}]")
        else:
            params = [*c.coefficients, c.constant]
            if len(c.coefficients) != n_in:
                raise FormatError(f"output term {ot.name!r} has {len(c.coefficients)} "
                                  f"coefficients for {n_in} inputs", source=EXTENSION,
                                  construct=ot.name)
            out.append(f"MF{k}='{ot.name}':'linear',[{' '.join(num(p) for p in params)}]")
    out += ["", "[Rules]"]
    in_index = {v.name: i for i, v in enumerate(spec.inputs)}
    term_index = {v.name: {t.name: k for k, t in enumerate(v.terms, start=1)}
                  for v in spec.inputs}
    out_index = {t.name: k for k, t in enumerate(spec.output.terms, start=1)}
    for r, rule in enumerate(spec.rules, start=1):
        ante = [0] * n_in
        for clause in rule.when:
            i = in_index[clause.input]
            if ante[i] != 0:
                raise FormatError(
                    f"rule {r} names input {clause.input!r} twice; a .fis rule has one MF "
                    "index per input; write .fll, .fcl or .json instead", source=EXTENSION,
                    construct=f"rule {r}")
            k = term_index[clause.input][clause.term]
            ante[i] = -k if clause.negated else k
        conn = 1 if rule.connective == "and" else 2
        out.append(f"{' '.join(str(a) for a in ante)}, {out_index[rule.then]} "
                   f"({num(rule.weight)}) : {conn}")
    return "\n".join(out) + "\n"
