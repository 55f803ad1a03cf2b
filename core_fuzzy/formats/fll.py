"""fuzzylite's FuzzyLite Language (``.fll``, fuzzylite 6 to 8, pyfuzzylite): reader and writer.

Reads the files written by fuzzylite's ``FllExporter``: ``Engine:``, ``InputVariable:`` blocks,
one ``OutputVariable:`` and one ``RuleBlock:``, each with its indented ``key: value`` lines;
``#`` starts a comment.

* Input terms: ``Gaussian mean sd``, ``Triangle a b c``, ``Trapezoid a b c d``,
  ``Bell center width slope``, ``Sigmoid inflection slope``,
  ``GaussianProduct meanA sdA meanB sdB``, ``Discrete x1 y1 x2 y2 ...`` and ``Ramp start end``
  (both read as piecewise-linear terms). A trailing height parameter is accepted only when it
  is 1; any other height, and any other term class, is rejected.
* ``lock-range: false`` on an input is accepted, but exotune always clips inputs to their
  range (so inputs outside it evaluate as at its edge, unlike fuzzylite); the writer writes
  ``lock-range: true`` so fuzzylite evaluates exactly as exotune does.
* Output: ``Constant v`` and ``Linear c1 ... cn [k]`` terms; ``defuzzifier: WeightedAverage``
  or ``WeightedSum`` (type ``TakagiSugeno`` or ``Automatic``); other defuzzifiers are Mamdani
  or Tsukamoto and rejected. ``default: v`` becomes a constant no-fire output;
  ``default: nan`` becomes 0.0, since exotune never outputs NaN and 0 is "no change" for its
  incremental controllers (a no-fire event is still counted and reported). ``lock-previous:
  true`` is rejected; ``lock-range: true`` on the output only where it is provably a no-op.
* ``aggregation``: fuzzylite 8 aggregates the activations of an output term concluded by
  several rules with it (fuzzylite 6 and 7 ignore it), so ``none`` and ``UnboundedSum`` (the
  TSK sum) are always accepted and any other only when no term is concluded twice.
* ``RuleBlock``: ``conjunction`` AlgebraicProduct|Minimum, ``disjunction``
  Maximum|AlgebraicSum (others only when no rule uses them), ``implication`` ignored (it does
  not enter a TSK output), ``activation`` General. Rules ``if a is x and b is not y then out
  is z with w``: ``not`` and ``any`` are the only hedges (``any`` is a don't care; in an OR
  rule it would make the rule always fire and is rejected); mixed and/or in one rule, several
  consequents, several output variables or rule blocks are rejected, naming the line.

Every construct rejected on reading raises FormatError naming the line and the construct.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from core_fuzzy.errors import FormatError
from core_fuzzy.formats._common import (
    MAX_NESTING,
    MAX_RULES,
    NUMBER_RE,
    Leaf,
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
    Linear,
    OutputTerm,
    OutputVariable,
    Term,
)

EXTENSION = ".fll"
DESCRIPTION = "fuzzylite FuzzyLite Language"

#: Words of fuzzylite's rule grammar and hedges: names that would break a reader.
KEYWORDS = frozenset({"if", "is", "then", "and", "or", "with", "not", "any", "very",
                      "somewhat", "seldom", "extremely"})
_OTHER_HEDGES = {"very", "somewhat", "seldom", "extremely"}

#: FLL term class -> number of parameters (without the optional height).
_INPUT_TERMS = {"Gaussian": 2, "Triangle": 3, "Trapezoid": 4, "Bell": 3, "Sigmoid": 2,
                "GaussianProduct": 4, "Ramp": 2, "Discrete": -1}
_KNOWN_TERMS = {"Arc", "Binary", "Concave", "Constant", "Cosine", "Function", "Linear",
                "PiShape", "Rectangle", "SemiEllipse", "SigmoidDifference", "SigmoidProduct",
                "Spike", "SShape", "ZShape", "Aggregated", "Activated"}
_CONJUNCTION = {"AlgebraicProduct": "product", "Minimum": "min"}
_DISJUNCTION = {"Maximum": "max", "AlgebraicSum": "probor"}
_TNORMS = {"AlgebraicProduct", "BoundedDifference", "DrasticProduct", "EinsteinProduct",
           "HamacherProduct", "Minimum", "NilpotentMinimum"}
_SNORMS = {"AlgebraicSum", "BoundedSum", "DrasticSum", "EinsteinSum", "HamacherSum",
           "Maximum", "NilpotentMaximum", "NormalizedSum", "UnboundedSum"}
_MAMDANI = {"Centroid", "Bisector", "LargestOfMaximum", "MeanOfMaximum", "SmallestOfMaximum"}

_BLOCK_KEYS = {
    "Engine": {"description"},
    "InputVariable": {"description", "enabled", "range", "lock-range", "term"},
    "OutputVariable": {"description", "enabled", "range", "lock-range", "aggregation",
                       "defuzzifier", "default", "lock-previous", "term"},
    "RuleBlock": {"description", "enabled", "conjunction", "disjunction", "implication",
                  "activation", "rule"},
}
_REPEATABLE = {"term", "rule"}


@dataclass
class _Item:
    line: int
    key: str
    value: str


@dataclass
class _Block:
    kind: str
    name: str
    line: int
    items: list[_Item] = field(default_factory=list)

    def one(self, key: str) -> _Item | None:
        for it in self.items:
            if it.key == key:
                return it
        return None

    def all(self, key: str) -> list[_Item]:
        return [it for it in self.items if it.key == key]


class _Reader:
    def __init__(self, text: str, source: str) -> None:
        self.source = source
        self.text = text
        self._term_names: dict[int, set[str]] = {}

    def term_names(self, variable: InputVariable | OutputVariable) -> set[str]:
        """The names of ``variable``'s terms, made once (rules look them up clause by clause)."""
        names = self._term_names.get(id(variable))
        if names is None:
            names = self._term_names[id(variable)] = {t.name for t in variable.terms}
        return names

    def error(self, message: str, line: int | None, construct: str) -> FormatError:
        return fail(message, source=self.source, line=line, construct=construct)

    def number(self, text: str, line: int, construct: str, what: str) -> float:
        t = text.strip()
        if not NUMBER_RE.fullmatch(t):
            raise self.error(f"{what} must be a finite number, got {t!r}", line, construct)
        return float(t)

    def boolean(self, it: _Item, construct: str) -> bool:
        if it.value not in ("true", "false"):
            raise self.error(f"{it.key} must be true or false, got {it.value!r}", it.line,
                             construct)
        return it.value == "true"

    def blocks(self) -> list[_Block]:
        out: list[_Block] = []
        for no, raw in enumerate(split_lines(self.text), start=1):
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            key, sep, value = line.partition(":")
            key, value = key.strip(), value.strip()
            if not sep:
                raise self.error(f"expected 'key: value', got {line!r}", no, "syntax")
            if key in _BLOCK_KEYS:
                out.append(_Block(key, value, no))
                continue
            if not out:
                raise self.error(f"{key!r} before any Engine:, InputVariable:, OutputVariable: "
                                 "or RuleBlock:", no, key)
            blk = out[-1]
            if key not in _BLOCK_KEYS[blk.kind]:
                raise self.error(
                    f"{key!r} is not a property of {blk.kind} (expected "
                    f"{', '.join(sorted(_BLOCK_KEYS[blk.kind]))})", no, f"{blk.kind} {key}")
            if key not in _REPEATABLE and blk.one(key) is not None:
                raise self.error(f"{key} is given twice in {blk.kind} {blk.name}", no,
                                 f"{blk.kind} {key}")
            blk.items.append(_Item(no, key, value))
        return out

    def read(self) -> ControllerSpec:
        blocks = self.blocks()
        if not blocks:
            raise self.error("the file is empty: expected Engine:", 1, "Engine")
        engines = [b for b in blocks if b.kind == "Engine"]
        if len(engines) > 1:
            raise self.error("a second Engine: exotune reads one engine per file",
                             engines[1].line, "Engine")
        name = default_name(self.source)
        description = ""
        if engines:
            eng = engines[0]
            if eng.name:
                name = _check_name(eng.name, what="engine name", source=self.source,
                                   line=eng.line, construct="Engine")
            d = eng.one("description")
            description = d.value if d else ""
        last = max(it.line for b in blocks for it in [_Item(b.line, "", ""), *b.items])
        ivs = [b for b in blocks if b.kind == "InputVariable"]
        ovs = [b for b in blocks if b.kind == "OutputVariable"]
        rbs = [b for b in blocks if b.kind == "RuleBlock"]
        if not ivs:
            raise self.error("no InputVariable (is the file truncated?)", last,
                             "InputVariable")
        if len(ovs) != 1:
            raise self.error(
                "no OutputVariable (is the file truncated?)" if not ovs else
                "a second OutputVariable: exotune reads single-output engines",
                ovs[1].line if ovs else last, "OutputVariable")
        if len(rbs) != 1:
            raise self.error(
                "no RuleBlock (is the file truncated?)" if not rbs else
                "a second RuleBlock: exotune reads one rule block per engine",
                rbs[1].line if rbs else last, "RuleBlock")
        names: dict[str, int] = {}
        inputs = []
        for b in ivs:
            v = self.input(b)
            if v.name in names:
                raise self.error(f"two variables are named {v.name!r} (also line "
                                 f"{names[v.name]})", b.line, f"InputVariable {v.name}")
            names[v.name] = b.line
            inputs.append(v)
        ob = ovs[0]
        output, default, aggregation, wsum = self.output(ob, len(inputs))
        if output.name in names:
            raise self.error(f"the output and an input are both named {output.name!r}",
                             ob.line, f"OutputVariable {output.name}")
        and_m, or_m, rules = self.rule_block(rbs[0], inputs, output)
        if aggregation is not None:
            agg, agg_line = aggregation
            for term, idx in multiply_concluded(rules).items():
                raise self.error(
                    f"aggregation: {agg} with output term {term!r} concluded by {len(idx)} "
                    "rules: fuzzylite 8 aggregates those activations with it, unlike the TSK "
                    "weighted average (and fuzzylite 6-7); use aggregation: none or "
                    "UnboundedSum", agg_line, "OutputVariable aggregation")
        self.check_output_lock(ob, output, default, wsum)
        return finish(source=self.source, line=engines[0].line if engines else 1, name=name,
                      description=description,
                      inputs=inputs, output=output, rules=rules, and_method=and_m,
                      or_method=or_m, defuzzifier="weighted_sum" if wsum else
                      "weighted_average", no_fire=NoFirePolicy(mode="constant", value=default))

    # --- variables -------------------------------------------------------------------------

    def head(self, b: _Block) -> tuple[str, str, tuple[float, float], int]:
        c = f"{b.kind} {b.name}"
        name = _check_name(b.name, what="variable name", source=self.source, line=b.line,
                           construct=b.kind)
        en = b.one("enabled")
        if en is not None and not self.boolean(en, f"{c} enabled"):
            raise self.error(f"{b.kind} {name} is disabled (enabled: false): not supported",
                             en.line, f"{c} enabled")
        rg = b.one("range")
        if rg is None:
            raise self.error(f"{b.kind} {name} has no range", b.line, f"{c} range")
        parts = rg.value.split()
        if len(parts) != 2:
            raise self.error(f"range must be 'min max', got {rg.value!r}", rg.line,
                             f"{c} range")
        lo, hi = (self.number(p, rg.line, f"{c} range", "a range bound") for p in parts)
        if not lo < hi:
            raise self.error(f"range needs min < max, got {rg.value}", rg.line, f"{c} range")
        if not b.all("term"):
            raise self.error(f"{b.kind} {name} has no terms", b.line, c)
        d = b.one("description")
        return name, d.value if d else "", (lo, hi), rg.line

    def term_parts(self, b: _Block, it: _Item) -> tuple[str, str, list[float], str]:
        parts = it.value.split()
        c = f"{b.kind} {b.name} term"
        if len(parts) < 2:
            raise self.error(f"expected 'term: name Class parameters', got {it.value!r}",
                             it.line, c)
        tname = _check_name(parts[0], what="term name", source=self.source, line=it.line,
                            construct=c)
        c = f"term {tname} {parts[1]}"
        return tname, parts[1], parts[2:], c

    def input(self, b: _Block) -> InputVariable:
        name, description, rng, _ = self.head(b)
        lr = b.one("lock-range")
        if lr is not None:
            self.boolean(lr, f"{b.kind} {name} lock-range")
        terms: list[Term] = []
        seen: dict[str, int] = {}
        for it in b.all("term"):
            tname, cls, raw, c = self.term_parts(b, it)
            if tname in seen:
                raise self.error(f"input {name!r} has two terms named {tname!r} (also line "
                                 f"{seen[tname]})", it.line, c)
            seen[tname] = it.line
            if cls not in _INPUT_TERMS:
                what = "is not supported" if cls in _KNOWN_TERMS else "is unknown"
                raise self.error(f"term class {cls} {what} for inputs (supported: "
                                 f"{', '.join(_INPUT_TERMS)})", it.line, c)
            p = [self.number(x, it.line, c, f"a parameter of {cls}") for x in raw]
            arity = _INPUT_TERMS[cls]
            if arity < 0:  # Discrete: pairs, an odd count ends with the height
                height = p.pop() if len(p) % 2 else 1.0
            elif len(p) == arity + 1:
                height = p.pop()
            elif len(p) == arity:
                height = 1.0
            else:
                raise self.error(f"{cls} takes {arity} parameters (plus an optional height), "
                                 f"got {len(p)}", it.line, c)
            if height != 1.0:
                raise self.error(f"{cls} with height {num(height)} is not supported: exotune "
                                 "terms have height 1", it.line, c)
            kw = {"source": self.source, "line": it.line, "construct": c}
            mf: object
            if cls == "Gaussian":
                mf = build(Gaussian, center=p[0], sigma=p[1], **kw)
            elif cls == "Triangle":
                mf = build(Triangular, a=p[0], b=p[1], c=p[2], **kw)
            elif cls == "Trapezoid":
                mf = build(Trapezoidal, a=p[0], b=p[1], c=p[2], d=p[3], **kw)
            elif cls == "Bell":
                mf = build(Bell, center=p[0], width=p[1], slope=p[2], **kw)
            elif cls == "Sigmoid":
                mf = build(Sigmoid, center=p[0], slope=p[1], **kw)
            elif cls == "GaussianProduct":
                mf = build(Gaussian2, left_center=p[0], left_sigma=p[1], right_center=p[2],
                           right_sigma=p[3], **kw)
            elif cls == "Ramp":
                s, e = p
                if s == e:
                    raise self.error("Ramp with start == end is not supported", it.line, c)
                pts = [(s, 0.0), (e, 1.0)] if s < e else [(e, 1.0), (s, 0.0)]
                mf = build(PiecewiseLinear, points=pts, **kw)
            else:
                if len(p) < 4:
                    raise self.error("Discrete needs at least two points x1 y1 x2 y2", it.line,
                                     c)
                mf = build(PiecewiseLinear, points=list(zip(p[0::2], p[1::2], strict=True)),
                           **kw)
            terms.append(build(Term, name=tname, mf=mf, **kw))
        return build(InputVariable, source=self.source, line=b.line,
                     construct=f"InputVariable {name}", name=name, range=rng, terms=terms,
                     description=description)

    def output(self, b: _Block, n_in: int
               ) -> tuple[OutputVariable, float, tuple[str, int] | None, bool]:
        name, description, rng, _ = self.head(b)
        c = f"OutputVariable {name}"
        dz = b.one("defuzzifier")
        if dz is None or dz.value in ("", "none"):
            raise self.error(f"{c} has no defuzzifier: exotune reads Takagi-Sugeno engines "
                             "(WeightedAverage or WeightedSum)", dz.line if dz else b.line,
                             f"{c} defuzzifier")
        dparts = dz.value.split()
        if dparts[0] in _MAMDANI:
            raise self.error(f"defuzzifier {dparts[0]} is a Mamdani defuzzifier: exotune reads "
                             "Takagi-Sugeno engines (WeightedAverage or WeightedSum)", dz.line,
                             f"{c} defuzzifier")
        if dparts[0] not in ("WeightedAverage", "WeightedSum"):
            raise self.error(f"defuzzifier {dparts[0]} is not supported (WeightedAverage or "
                             "WeightedSum)", dz.line, f"{c} defuzzifier")
        if len(dparts) > 2 or (len(dparts) == 2 and
                               dparts[1] not in ("TakagiSugeno", "Automatic")):
            raise self.error(f"defuzzifier type {' '.join(dparts[1:])!r} is not supported: "
                             "exotune reads TakagiSugeno (or Automatic)", dz.line,
                             f"{c} defuzzifier")
        wsum = dparts[0] == "WeightedSum"
        default = 0.0
        df = b.one("default")
        if df is not None and df.value.lower() != "nan":
            default = self.number(df.value, df.line, f"{c} default", "default")
        lp = b.one("lock-previous")
        if lp is not None and self.boolean(lp, f"{c} lock-previous"):
            raise self.error("lock-previous: true (hold the last output when no rule fires) is "
                             "not supported", lp.line, f"{c} lock-previous")
        aggregation: tuple[str, int] | None = None
        ag = b.one("aggregation")
        if ag is not None and ag.value not in ("", "none", "UnboundedSum"):
            if ag.value not in _SNORMS:
                raise self.error(f"unknown aggregation {ag.value!r}", ag.line,
                                 f"{c} aggregation")
            aggregation = (ag.value, ag.line)
        terms: list[OutputTerm] = []
        seen: dict[str, int] = {}
        for it in b.all("term"):
            tname, cls, raw, tc = self.term_parts(b, it)
            if tname in seen:
                raise self.error(f"output {name!r} has two terms named {tname!r} (also line "
                                 f"{seen[tname]})", it.line, tc)
            seen[tname] = it.line
            kw = {"source": self.source, "line": it.line, "construct": tc}
            p = [self.number(x, it.line, tc, f"a parameter of {cls}") for x in raw] \
                if cls in ("Constant", "Linear") else []
            if cls == "Constant":
                if len(p) != 1:
                    raise self.error(f"Constant takes 1 parameter, got {len(p)}", it.line, tc)
                cons: object = build(Constant, value=p[0], **kw)
            elif cls == "Linear":
                if len(p) not in (n_in, n_in + 1):
                    raise self.error(
                        f"Linear takes one coefficient per input ({n_in}) plus an optional "
                        f"constant, got {len(p)}", it.line, tc)
                cons = build(Linear, coefficients=p[:n_in],
                             constant=p[n_in] if len(p) > n_in else 0.0, **kw)
            elif cls in _INPUT_TERMS or cls in _KNOWN_TERMS:
                raise self.error(
                    f"output term class {cls} is not supported: exotune reads Takagi-Sugeno "
                    "outputs (Constant or Linear terms)", it.line, tc)
            else:
                raise self.error(f"unknown output term class {cls} (Constant or Linear)",
                                 it.line, tc)
            terms.append(build(OutputTerm, name=tname, consequent=cons, **kw))
        output = build(OutputVariable, source=self.source, line=b.line, construct=c, name=name,
                       range=rng, terms=terms, description=description)
        return output, default, aggregation, wsum

    def check_output_lock(self, b: _Block, output: OutputVariable, default: float,
                          wsum: bool) -> None:
        lr = b.one("lock-range")
        if lr is None or not self.boolean(lr, f"OutputVariable {output.name} lock-range"):
            return
        lo, hi = output.range
        noop = not wsum and lo <= default <= hi and all(
            isinstance(t.consequent, Constant) and lo <= t.consequent.value <= hi
            for t in output.terms)
        if not noop:
            raise self.error(
                "lock-range: true on the output clips it to its range, which exotune does not "
                "do; it is accepted only for a weighted average of constants inside the range",
                lr.line, f"OutputVariable {output.name} lock-range")

    # --- rules -----------------------------------------------------------------------------

    def rule_block(self, b: _Block, inputs: list[InputVariable], output: OutputVariable
                   ) -> tuple[str, str, list[Rule]]:
        c = "RuleBlock"
        en = b.one("enabled")
        if en is not None and not self.boolean(en, f"{c} enabled"):
            raise self.error("the rule block is disabled (enabled: false)", en.line,
                             f"{c} enabled")
        act = b.one("activation")
        if act is not None and act.value not in ("", "none", "General"):
            raise self.error(f"activation {act.value} is not supported: exotune fires every "
                             "rule (activation: General)", act.line, f"{c} activation")
        imp = b.one("implication")
        if imp is not None and imp.value not in ("", "none") and imp.value not in _TNORMS:
            raise self.error(f"unknown implication {imp.value!r}", imp.line,
                             f"{c} implication")
        norms: dict[str, tuple[str | None, int]] = {}
        for key, known in (("conjunction", _TNORMS), ("disjunction", _SNORMS)):
            it = b.one(key)
            if it is None or it.value in ("", "none"):
                norms[key] = (None, it.line if it else b.line)
                continue
            if it.value not in known:
                raise self.error(f"unknown {key} {it.value!r}", it.line, f"{c} {key}")
            norms[key] = (it.value, it.line)
        rules: list[Rule] = []
        used = {"and": False, "or": False}
        items = b.all("rule")
        if not items:
            raise self.error("the rule block has no rules", b.line, c)
        for k, it in enumerate(items, start=1):
            if k > MAX_RULES:
                raise too_many_rules(source=self.source, line=it.line, construct=f"rule {k}")
            rule, conn = self.rule(it, k, inputs, output)
            if conn is not None:
                used[conn] = True
                key = "conjunction" if conn == "and" else "disjunction"
                table = _CONJUNCTION if conn == "and" else _DISJUNCTION
                value, line = norms[key]
                if value is None:
                    raise self.error(f"rule {k} uses '{conn}' but the rule block has no "
                                     f"{key}", it.line, f"rule {k}")
                if value not in table:
                    raise self.error(f"{key}: {value} is not supported (exotune supports "
                                     f"{' and '.join(table)})", line, f"{c} {key}")
            rules.append(rule)
        conj = norms["conjunction"][0]
        disj = norms["disjunction"][0]
        and_m = _CONJUNCTION.get(conj or "", "product")
        or_m = _DISJUNCTION.get(disj or "", "max")
        return and_m, or_m, rules

    def rule(self, it: _Item, k: int, inputs: list[InputVariable], output: OutputVariable
             ) -> tuple[Rule, str | None]:
        c = f"rule {k}"
        toks = re.findall(r"\(|\)|[^\s()]+", it.value)
        if not toks or toks[0] != "if":
            raise self.error(f"a rule starts with 'if', got {it.value!r}", it.line, c)
        depth = 0
        then_at = -1
        for i, t in enumerate(toks):
            depth += (t == "(") - (t == ")")
            if t == "then" and depth == 0:
                then_at = i
                break
        if then_at < 0:
            raise self.error(f"the rule has no 'then': {it.value!r}", it.line, c)
        ante = toks[1:then_at]
        cons = toks[then_at + 1:]
        weight = 1.0
        if "with" in cons:
            w = cons.index("with")
            if len(cons) != w + 2:
                raise self.error("expected 'with <weight>' at the end of the rule", it.line, c)
            weight = self.number(cons[w + 1], it.line, c, "rule weight")
            cons = cons[:w]
        if not ante:
            raise self.error("the rule has no antecedent", it.line, c)
        variables = {v.name: v for v in inputs}
        parser = _RuleParser(ante, self, it.line, c, variables, output.name)
        tree = parser.expression()
        if parser.pos != len(ante):
            raise self.error(f"unexpected {ante[parser.pos]!r} in the antecedent", it.line, c)
        try:
            conn, leaves = flatten(tree)
        except ValueError as exc:
            raise self.error(str(exc), it.line, c) from None
        if any(lf.term is None for lf in leaves):
            if conn == "or":
                raise self.error("'any' in an OR rule makes the rule always fire fully, which "
                                 "exotune cannot represent", it.line, f"{c} any")
            leaves = [lf for lf in leaves if lf.term is not None]
            if not leaves:
                raise self.error("every clause of the rule is 'any': a rule that always fires "
                                 "cannot be represented", it.line, f"{c} any")
            conn = conn if len(leaves) > 1 else None
        if len(cons) < 3 or cons[1] != "is":
            raise self.error(f"expected 'then {output.name} is <term>', got "
                             f"{' '.join(cons)!r}", it.line, c)
        if len(cons) > 3:
            if cons[3] == "and":
                raise self.error("a rule with several consequents is not supported (one "
                                 "output)", it.line, c)
            raise self.error(f"unexpected {' '.join(cons[3:])!r} in the consequent", it.line,
                             c)
        if cons[2] in KEYWORDS:
            raise self.error(f"hedge {cons[2]!r} in the consequent is not supported",
                             it.line, f"{c} {cons[2]}")
        if cons[0] != output.name:
            raise self.error(f"the rule concludes {cons[0]!r}, but the output is "
                             f"{output.name!r}", it.line, c)
        if cons[2] not in self.term_names(output):
            raise self.error(f"output {output.name!r} has no term {cons[2]!r}", it.line, c)
        rule = build(Rule, source=self.source, line=it.line, construct=c,
                     when=clauses_of(leaves), connective=conn or "and", then=cons[2],
                     weight=weight)
        return rule, conn


class _RuleParser:
    """Recursive descent over the tokens of an antecedent."""

    def __init__(self, toks: list[str], reader: _Reader, line: int, construct: str,
                 variables: dict[str, InputVariable], output: str) -> None:
        self.toks = toks
        self.pos = 0
        self.r = reader
        self.line = line
        self.c = construct
        self.variables = variables
        self.output = output
        self.depth = 0  # parentheses open around the unit being read

    def error(self, message: str, construct: str | None = None) -> FormatError:
        return self.r.error(message, self.line, construct or self.c)

    def peek(self) -> str | None:
        return self.toks[self.pos] if self.pos < len(self.toks) else None

    def take(self, what: str) -> str:
        t = self.peek()
        if t is None:
            raise self.error(f"the antecedent ends where {what} was expected")
        self.pos += 1
        return t

    def expression(self) -> Tree:
        result = self.unit()
        node: Node | None = None
        while self.peek() in ("and", "or"):
            op = self.take("and/or")
            rhs = self.unit()
            if node is None or node.op != op:
                node = Node(op, [result, rhs])
                result = node
            else:
                node.children.append(rhs)
        return result

    def unit(self) -> Tree:
        if self.peek() == "(":
            self.take("(")
            self.depth += 1
            if self.depth > MAX_NESTING:
                raise too_deep(source=self.r.source, line=self.line, construct=self.c)
            inner = self.expression()
            if self.take("')'") != ")":
                raise self.error("unbalanced parentheses")
            self.depth -= 1
            return inner
        var = self.take("an input name")
        if var not in self.variables:
            what = "the output" if var == self.output else "not an input variable"
            raise self.error(f"{var!r} is {what}")
        if self.take("'is'") != "is":
            raise self.error(f"expected 'is' after {var!r}")
        negated = False
        while True:
            t = self.take("a term or hedge")
            if t == "not":
                negated = not negated
                continue
            if t == "any":
                if negated:
                    raise self.error("'not any' cannot be represented", f"{self.c} any")
                return Leaf(var, None)
            if t in _OTHER_HEDGES:
                raise self.error(f"hedge {t!r} is not supported (only 'not' and 'any')",
                                 f"{self.c} {t}")
            if t in ("and", "or", "(", ")", "is"):
                raise self.error(f"expected a term of {var!r}, got {t!r}")
            if t not in self.r.term_names(self.variables[var]):
                raise self.error(f"input {var!r} has no term {t!r}")
            return Leaf(var, t, negated)


def loads(text: str, source: str = "<fll>") -> ControllerSpec:
    """The spec in FLL ``text``; FormatError names the line of any problem."""
    return _Reader(text, source).read()


# --- writer ---------------------------------------------------------------------------------


def _one_line(text: str) -> str:
    """A description on one line without the comment mark ``#`` (FLL has no escapes)."""
    return " ".join(text.replace("#", " ").split())


def _term(term: Term) -> str:
    mf = term.mf
    if isinstance(mf, Gaussian):
        body = f"Gaussian {num(mf.center)} {num(mf.sigma)}"
    elif isinstance(mf, Triangular):
        body = f"Triangle {num(mf.a)} {num(mf.b)} {num(mf.c)}"
    elif isinstance(mf, Trapezoidal):
        body = f"Trapezoid {num(mf.a)} {num(mf.b)} {num(mf.c)} {num(mf.d)}"
    elif isinstance(mf, Bell):
        body = f"Bell {num(mf.center)} {num(mf.width)} {num(mf.slope)}"
    elif isinstance(mf, Sigmoid):
        body = f"Sigmoid {num(mf.center)} {num(mf.slope)}"
    elif isinstance(mf, Gaussian2):
        body = (f"GaussianProduct {num(mf.left_center)} {num(mf.left_sigma)} "
                f"{num(mf.right_center)} {num(mf.right_sigma)}")
    else:
        body = "Discrete " + " ".join(f"{num(x)} {num(y)}" for x, y in mf.points)
    return f"  term: {term.name} {body}"


def dumps(spec: ControllerSpec) -> str:
    """``spec`` as FLL text, readable by fuzzylite 6-8 and pyfuzzylite's FllImporter."""
    check_writable(spec, EXTENSION)
    names = [spec.output.name, *(t.name for t in spec.output.terms)]
    for v in spec.inputs:
        names += [v.name, *(t.name for t in v.terms)]
    for n in names:
        if n in KEYWORDS:
            raise FormatError(f"the name {n!r} is a word of fuzzylite's rule grammar and "
                              "cannot be written as FLL; rename it", source=EXTENSION,
                              construct=n)
    out = [f"Engine: {spec.name}"]
    if spec.description:
        out.append(f"  description: {_one_line(spec.description)}")
    for v in spec.inputs:
        out.append(f"InputVariable: {v.name}")
        if v.description:
            out.append(f"  description: {_one_line(v.description)}")
        out += ["  enabled: true", f"  range: {num(v.range[0])} {num(v.range[1])}",
                "  lock-range: true"]
        out += [_term(t) for t in v.terms]
    o = spec.output
    out.append(f"OutputVariable: {o.name}")
    if o.description:
        out.append(f"  description: {_one_line(o.description)}")
    defuzz = "WeightedAverage" if spec.defuzzifier == "weighted_average" else "WeightedSum"
    out += ["  enabled: true", f"  range: {num(o.range[0])} {num(o.range[1])}",
            "  lock-range: false", "  aggregation: none",
            f"  defuzzifier: {defuzz} TakagiSugeno", f"  default: {num(spec.fallback_value())}",
            "  lock-previous: false"]
    for t in o.terms:
        c = t.consequent
        if isinstance(c, Constant):
            out.append(f"  term: {t.name} Constant {num(c.value)}")
        else:
            coeffs = " ".join(num(x) for x in [*c.coefficients, c.constant])
            out.append(f"  term: {t.name} Linear {coeffs}")
    out += ["RuleBlock: rules", "  enabled: true",
            f"  conjunction: {'AlgebraicProduct' if spec.and_method == 'product' else 'Minimum'}",
            f"  disjunction: {'Maximum' if spec.or_method == 'max' else 'AlgebraicSum'}",
            "  implication: none", "  activation: General"]
    for rule in spec.rules:
        joined = f" {rule.connective} ".join(
            f"{c.input} is {'not ' if c.negated else ''}{c.term}" for c in rule.when)
        weight = f" with {num(rule.weight)}" if rule.weight != 1.0 else ""
        out.append(f"  rule: if {joined} then {o.name} is {rule.then}{weight}")
    return "\n".join(out) + "\n"

