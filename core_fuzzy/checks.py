"""Static rule-base checks (Wang, A Course in Fuzzy Systems and Control): completeness,
consistency, continuity, and the mistakes a clinician editing a rule table can make.

Every finding has a severity, a location (rule, variable, term) and a plain sentence.
Errors mean the controller does something its author cannot have meant (a situation where
no rule applies, two rules that contradict each other, a rule naming a term that does not
exist, an output beyond its declared range); warnings point at things worth a second look.
"""

from __future__ import annotations

import functools
import itertools
import math

import numba as nb
import numpy as np

from core_fuzzy import kernels as K
from core_fuzzy.engine import pack
from core_fuzzy.findings import Finding, reference_findings
from core_fuzzy.spec import ControllerSpec

#: A point where the best rule fires below this is treated as covered by no rule at all.
NO_FIRE_LEVEL = 1e-9
#: Default weakest acceptable best firing degree (completeness with margin).
DEFAULT_EPSILON = 0.05
#: Budget of grid points for the completeness search (before refinement): uniform samples
#: plus every term's breakpoints and the midpoints between them (where gaps open).
GRID_BUDGET = 1_500
#: Rounds of the local search around the weakest grid point (the step shrinks 4x a round).
REFINE_ROUNDS = 6


def check(spec: ControllerSpec, *, epsilon: float = DEFAULT_EPSILON) -> list[Finding]:
    """All findings for ``spec``, errors first (cached: the checks are pure functions of the
    spec, and a profile save usually leaves one of its two controllers unchanged)."""
    if not 0.0 < epsilon < 1.0:
        raise ValueError(f"epsilon must lie in (0, 1), got {epsilon}")
    return list(_check_cached(spec.model_dump_json(), epsilon))


def check_json(spec_json: str, *, epsilon: float = DEFAULT_EPSILON) -> list[Finding]:
    """``check`` of the spec written as ``spec_json`` (``ControllerSpec.model_dump_json``),
    validated once: a process that receives specs as JSON (the server's checks child) would
    otherwise validate, dump and validate again (~0.1 ms). Raises as validating it would."""
    if not 0.0 < epsilon < 1.0:
        raise ValueError(f"epsilon must lie in (0, 1), got {epsilon}")
    return list(_check_cached(spec_json, epsilon))


@functools.lru_cache(maxsize=512)
def _check_cached(spec_json: str, epsilon: float) -> tuple[Finding, ...]:
    return tuple(_check(ControllerSpec.model_validate_json(spec_json), epsilon))


def _check(spec: ControllerSpec, epsilon: float) -> list[Finding]:
    found = reference_findings(spec)
    if found:
        # The remaining checks need every reference resolved.
        return _sorted(found)
    found += consistency(spec)
    found += continuity(spec)
    found += usage(spec)
    found += term_order(spec)
    found += output_range(spec)
    found += reachability(spec)
    found += completeness(spec, epsilon=epsilon)
    return _sorted(found)


def has_errors(findings: list[Finding]) -> bool:
    return any(f.severity == "error" for f in findings)


def _sorted(findings: list[Finding]) -> list[Finding]:
    return sorted(findings, key=lambda f: (f.severity != "error", f.rule or 0))


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def _describe(spec: ControllerSpec, r: int) -> str:
    rule = spec.rules[r]
    return f"rule {r + 1} ({rule.text(spec.output.name)})"


# --- consistency ---------------------------------------------------------------------------


def consistency(spec: ControllerSpec) -> list[Finding]:
    """Rules with the same IF part must conclude the same thing; flag overlaps too."""
    out: list[Finding] = []
    seen: dict[object, int] = {}
    keys = [rule.antecedent_key() for rule in spec.rules]  # the pairs below need each n times
    for r, rule in enumerate(spec.rules):
        key = keys[r]
        if key in seen:
            first = seen[key]
            other = spec.rules[first]
            if other.then != rule.then:
                out.append(Finding(
                    severity="error", check="consistency", rule=r + 1,
                    message=f"rules {first + 1} and {r + 1} have the same IF part but "
                            f"conclude {other.then!r} and {rule.then!r}; the controller "
                            "would average two contradicting answers."))
            else:
                out.append(Finding(
                    severity="warning", check="duplicate", rule=r + 1,
                    message=f"rule {r + 1} repeats rule {first + 1}; the duplicate doubles "
                            "that rule's influence."))
        else:
            seen[key] = r
    # A general AND rule (fewer clauses) that contains a more specific one and concludes
    # differently: both apply wherever the specific one does.
    for (a, ra), (b, rb) in itertools.permutations(enumerate(spec.rules), 2):
        if ra.connective != "and" or rb.connective != "and" or ra.then == rb.then:
            continue
        ka, kb = keys[a][1], keys[b][1]
        if ka < kb:
            names = ", ".join(sorted({c[0] for c in kb - ka}))
            out.append(Finding(
                severity="warning", check="overlap", rule=b + 1,
                message=f"rule {a + 1} applies whenever rule {b + 1} does (it ignores "
                        f"{names}) but concludes {ra.then!r} instead of {rb.then!r}; where "
                        "both apply the output is a blend of the two."))
    return out


# --- continuity ----------------------------------------------------------------------------


def _ordered_terms(spec: ControllerSpec) -> dict[str, list[str]]:
    return {v.name: [t.name for t in sorted(v.terms, key=lambda t: t.mf.location)]
            for v in spec.inputs}


def continuity(spec: ControllerSpec) -> list[Finding]:
    """Neighbouring rules (adjacent terms of one input, the rest equal) should conclude
    equal or adjacent output terms (ordered by value)."""
    consts = {t.name: t.consequent.value for t in spec.output.terms
              if t.consequent.kind == "constant"}
    if len(consts) != len(spec.output.terms):
        return []  # first-order consequents have no order to compare
    levels = sorted(set(consts.values()))
    level_of = {name: levels.index(v) for name, v in consts.items()}
    order = _ordered_terms(spec)
    plain: dict[frozenset[tuple[str, str]], int] = {}
    for r, rule in enumerate(spec.rules):
        if rule.connective == "and" and not any(c.negated for c in rule.when):
            plain.setdefault(frozenset((c.input, c.term) for c in rule.when), r)
    out: list[Finding] = []
    for key, r in plain.items():
        clauses = dict(key)
        if len(clauses) != len(key):
            continue  # one input named twice
        for var, term in clauses.items():
            terms = order[var]
            i = terms.index(term)
            if i + 1 >= len(terms):
                continue
            neighbour = frozenset({*(key - {(var, term)}), (var, terms[i + 1])})
            s = plain.get(neighbour)
            if s is None:
                continue
            a, b = spec.rules[r].then, spec.rules[s].then
            gap = abs(level_of[a] - level_of[b])
            if gap > 1:
                skipped = [n for n, v in sorted(consts.items(), key=lambda kv: kv[1])
                           if min(consts[a], consts[b]) < v < max(consts[a], consts[b])]
                out.append(Finding(
                    severity="warning", check="continuity", rule=max(r, s) + 1, variable=var,
                    message=f"rules {r + 1} and {s + 1} are neighbours ({var} is {term} vs "
                            f"{terms[i + 1]}, the rest equal) but jump from {a!r} to {b!r}, "
                            f"skipping {', '.join(repr(n) for n in skipped)}; the output "
                            f"changes steeply as {var} moves between these terms."))
    return out


# --- usage, order, ranges ------------------------------------------------------------------


def usage(spec: ControllerSpec) -> list[Finding]:
    """Inputs, terms and output terms that no rule uses; rules that can never fire."""
    out: list[Finding] = []
    used = {(c.input, c.term) for rule in spec.rules for c in rule.when}
    used_inputs = {c.input for rule in spec.rules for c in rule.when}
    for var in spec.inputs:
        if var.name not in used_inputs:
            out.append(Finding(
                severity="warning", check="unused-input", variable=var.name,
                message=f"no rule looks at {var.name}, so it has no effect on the output."))
            continue
        for t in var.terms:
            if (var.name, t.name) not in used:
                out.append(Finding(
                    severity="warning", check="unused-term", variable=var.name, term=t.name,
                    message=f"no rule uses {var.name} is {t.name!r}; that situation is only "
                            "covered by rules about neighbouring terms."))
    concluded = {rule.then for rule in spec.rules}
    for t in spec.output.terms:
        if t.name not in concluded:
            out.append(Finding(
                severity="warning", check="unused-term", variable=spec.output.name,
                term=t.name,
                message=f"no rule concludes {spec.output.name} is {t.name!r}."))
    for r, rule in enumerate(spec.rules):
        if rule.weight == 0.0:
            out.append(Finding(
                severity="warning", check="zero-weight", rule=r + 1,
                message=f"rule {r + 1} has weight 0 and never contributes."))
    return out


def term_order(spec: ControllerSpec) -> list[Finding]:
    """Terms listed in a different order than they lie along their input."""
    out: list[Finding] = []
    for var in spec.inputs:
        declared = [t.name for t in var.terms]
        ordered = [t.name for t in sorted(var.terms, key=lambda t: t.mf.location)]
        if declared != ordered:
            out.append(Finding(
                severity="warning", check="term-order", variable=var.name,
                message=f"the terms of {var.name} are listed as {', '.join(declared)} but lie "
                        f"along the axis as {', '.join(ordered)}; tables and the continuity "
                        "check use the axis order."))
        locs = sorted(t.mf.location for t in var.terms)
        for a, b in itertools.pairwise(locs):
            if a == b:
                out.append(Finding(
                    severity="warning", check="term-order", variable=var.name,
                    message=f"two terms of {var.name} peak at the same value {_fmt(a)}; "
                            "they cannot be told apart by position."))
                break
    return out


def output_range(spec: ControllerSpec) -> list[Finding]:
    """Consequents that can leave the output's declared range."""
    lo, hi = spec.output.range
    out: list[Finding] = []
    for t in spec.output.terms:
        c = t.consequent
        if c.kind == "constant":
            if not lo <= c.value <= hi:
                out.append(Finding(
                    severity="error", check="output-range", variable=spec.output.name,
                    term=t.name,
                    message=f"{spec.output.name} is {t.name!r} means {_fmt(c.value)}, outside "
                            f"the output range [{_fmt(lo)}, {_fmt(hi)}]."))
        else:
            z_lo = z_hi = c.constant
            for coef, var in zip(c.coefficients, spec.inputs, strict=False):
                a, b = coef * var.range[0], coef * var.range[1]
                z_lo += min(a, b)
                z_hi += max(a, b)
            if z_lo < lo or z_hi > hi:
                out.append(Finding(
                    severity="warning", check="output-range", variable=spec.output.name,
                    term=t.name,
                    message=f"{spec.output.name} is {t.name!r} spans [{_fmt(z_lo)}, "
                            f"{_fmt(z_hi)}] over the input ranges, beyond the output range "
                            f"[{_fmt(lo)}, {_fmt(hi)}]."))
    if spec.defuzzifier == "weighted_sum":
        out.append(Finding(
            severity="warning", check="output-range", variable=spec.output.name,
            message="with a weighted sum the output is not bounded by the consequents; "
                    "several rules firing together can exceed the output range."))
    return out


def _axis_samples(var_range: tuple[float, float], n: int) -> np.ndarray:
    return np.linspace(var_range[0], var_range[1], n)


def reachability(spec: ControllerSpec) -> list[Finding]:
    """Terms that are (almost) zero everywhere inside their input's range."""
    out: list[Finding] = []
    for var in spec.inputs:
        locations = np.clip([t.mf.location for t in var.terms], *var.range)
        xs = None
        for t, at in zip(var.terms, locations, strict=True):
            # Its location (clipped) is one of the samples, so a term plainly true there
            # peaks above the level over all of them: the common case, answered without
            # evaluating the 2,001 samples (the margin of 2 covers any last-bit rounding).
            if float(t.mf(at)) >= 2.0 * NO_FIRE_LEVEL:
                continue
            if xs is None:
                xs = np.unique(np.concatenate([_axis_samples(var.range, 2001), locations]))
            peak = float(np.max(t.mf(xs)))
            if peak < NO_FIRE_LEVEL:
                out.append(Finding(
                    severity="warning", check="unreachable-term", variable=var.name,
                    term=t.name,
                    message=f"{var.name} is {t.name!r} is never true inside the range "
                            f"[{_fmt(var.range[0])}, {_fmt(var.range[1])}]; rules using it "
                            "never fire."))
    return out


# --- completeness --------------------------------------------------------------------------


# The kernels' own compile options (FMA contraction, numpy's division semantics): the inlined
# membership equations must round exactly as they do in the inference kernel.
@K._jit(nogil=True)
def _best_activation(I: np.ndarray, F: np.ndarray, values: np.ndarray,
                     starts: np.ndarray) -> np.ndarray:
    """The largest rule activation at each point of the grid spanned by the axes
    ``values[starts[i]:starts[i + 1]]``, in the order of ``np.meshgrid(*axes,
    indexing="ij")`` flattened (the last axis fastest).

    The same arithmetic as the inference kernel (``K.infer``) point by point -- clipped
    inputs, ``K.mf_value``, the rule's join in clause order, times the weight, the maximum
    as ``np.max`` takes it (NaN wins) -- but a grid is separable: each term's membership
    depends on one axis, so it is computed once per axis value instead of once per point
    (the points are all the products of the axes). That was ~90 % of the check's time."""
    u = np.uint64  # unsigned indices, as in the kernels: no negative-index wraparound
    nin = u(I[K.H_NIN])
    nterm = u(I[K.H_NTERM])
    nrule = u(I[K.H_NRULE])
    lo = u(I[K.H_F_LO])
    hi = u(I[K.H_F_HI])
    tin = u(I[K.H_T_INPUT])
    tkind = u(I[K.H_T_KIND])
    tpoff = u(I[K.H_T_POFF])
    size = np.empty(nin, dtype=np.uint64)
    longest = u(0)
    n = u(1)
    for i in range(nin):
        size[i] = u(starts[i + 1] - starts[i])
        longest = max(longest, size[i])
        n *= size[i]
    mu = np.empty((nterm, longest))
    for t in range(nterm):
        i = u(I[tin + t])
        kind = I[tkind + t]
        off = u(I[tpoff + t])
        for j in range(size[i]):
            x = K.clip(values[u(starts[i]) + j], F[lo + i], F[hi + i])
            mu[t, j] = K.mf_value(kind, F, off, x)
    conn = u(I[K.H_R_CONN])
    ncl = u(I[K.H_R_NCL])
    cl0 = u(I[K.H_R_CL0])
    cterm = u(I[K.H_C_TERM])
    cneg = u(I[K.H_C_NEG])
    wts = u(I[K.H_F_WEIGHT])
    and_m = I[K.H_AND]
    or_m = I[K.H_OR]
    at = np.zeros(nin, dtype=np.uint64)  # the point's index on each axis
    cur = np.empty(nterm)  # each term's membership at the current point
    for t in range(nterm):
        cur[t] = mu[t, 0]
    best = np.empty(n)
    for p in range(n):
        top = 0.0
        for r in range(nrule):
            op = K.rule_op(I[conn + r], and_m, or_m)
            c0 = u(I[cl0 + r])
            m = cur[u(I[cterm + c0])]
            acc = 1.0 - m if I[cneg + c0] != 0 else m
            for c in range(c0 + u(1), c0 + u(I[ncl + r])):
                m = cur[u(I[cterm + c])]
                acc = K.join(acc, 1.0 - m if I[cneg + c] != 0 else m, op)
            w = F[wts + r] * acc
            if r == 0 or (top == top and (w > top or w != w)):  # once NaN, NaN
                top = w
        best[p] = top
        # The next point: an odometer over the axes, the last one fastest; only the terms of
        # the axes that moved change.
        i = nin
        while i > 0:
            i -= u(1)
            at[i] += u(1)
            if at[i] < size[i]:
                break
            at[i] = u(0)
        for t in range(nterm):
            k = u(I[tin + t])
            if k >= i:
                cur[t] = mu[t, at[k]]
    return best


def _grid_best(ints: np.ndarray, floats: np.ndarray,
               axes: list[np.ndarray]) -> tuple[np.ndarray, tuple[int, ...]]:
    """``_best_activation`` over the grid of ``axes``, and the grid's shape."""
    sizes = tuple(len(a) for a in axes)
    starts = np.array([0, *itertools.accumulate(sizes)], dtype=np.int64)
    values = np.concatenate(axes, dtype=np.float64)
    return _best_activation(ints, floats, values, starts), sizes


def _axis_marks(spec: ControllerSpec) -> list[np.ndarray]:
    """Each input's range ends, its terms' locations and breakpoints (clipped into the
    range) and the midpoints between them: the candidates that do not depend on the number
    of uniform samples."""
    out = []
    for var in spec.inputs:
        lo, hi = var.range
        marks = [lo, hi]
        for t in var.terms:
            marks += [t.mf.location, *t.mf.breakpoints()]
        marks = sorted({min(max(x, lo), hi) for x in marks})
        mids = [0.5 * (a + b) for a, b in itertools.pairwise(marks)]
        out.append(np.array(marks + mids, dtype=np.float64))
    return out


def _axis_candidates(spec: ControllerSpec, n: int,
                     marks: list[np.ndarray] | None = None) -> list[np.ndarray]:
    """Per input: ``n`` uniform samples and the ``_axis_marks``, sorted, without repeats."""
    if marks is None:
        marks = _axis_marks(spec)
    lo = np.array([v.range[0] for v in spec.inputs], dtype=np.float64)
    hi = np.array([v.range[1] for v in spec.inputs], dtype=np.float64)
    return [np.unique(np.concatenate([samples, m]))
            for samples, m in zip(_linspaces(lo, hi, n), marks, strict=True)]


@nb.njit(cache=True, nogil=True)
def _linspace_clipped(start: float, stop: float, n: int, lo: float, hi: float,
                      out: np.ndarray) -> None:
    """``out[:] = np.clip(np.linspace(start, stop, n), lo, hi)`` (n >= 2), rounded as numpy
    rounds it: ``k * step`` and ``+ start`` separately (compiled without FMA contraction),
    ``(k / div) * delta`` when the step is zero, the last value ``stop`` exactly, and the
    clip's maximum then minimum, NaN kept."""
    div = n - 1
    delta = stop - start
    step = delta / div
    for k in range(n):
        y = (k / div) * delta if step == 0.0 else k * step
        out[k] = y + start
    out[n - 1] = stop
    for k in range(n):
        x = out[k]
        x = x if (x != x or x > lo) else lo
        out[k] = x if (x != x or x < hi) else hi


@nb.njit(cache=True, nogil=True)
def _refine(I: np.ndarray, F: np.ndarray, point: np.ndarray, step: np.ndarray, n: int,
            lo: np.ndarray, hi: np.ndarray, worst: float, rounds: int) -> float:
    """The local search of ``completeness``, compiled: each round, the grid of ``n`` values
    per input over ``point +- step`` (clipped into the range); its weakest point, if weaker
    than ``worst``, becomes ``point`` (updated in place); the step shrinks 4x. Returns the
    weakest best activation found. The same values as the NumPy loop it replaces (argmin's
    first-minimum-or-first-NaN included), without its ~25 us of calls per round."""
    nin = point.size
    values = np.empty(nin * n)
    starts = np.arange(0, (nin + 1) * n, n)
    for _ in range(rounds):
        for i in range(nin):
            _linspace_clipped(point[i] - step[i], point[i] + step[i], n, lo[i], hi[i],
                              values[i * n:(i + 1) * n])
        b = _best_activation(I, F, values, starts)
        j = 0
        m = b[0]
        if m == m:
            for p in range(1, b.size):
                v = b[p]
                if v != v:
                    j = p
                    break
                if v < m:
                    m = v
                    j = p
        if b[j] < worst:
            worst = b[j]
            rest = j
            for i in range(nin - 1, -1, -1):  # unravel: the last axis varies fastest
                point[i] = values[i * n + rest % n]
                rest //= n
        for i in range(nin):
            step[i] = step[i] / 4.0
    return worst


def _linspaces(start: np.ndarray, stop: np.ndarray, n: int) -> list[np.ndarray]:
    """``np.linspace(start[i], stop[i], n)`` for each i, in one call: linspace's arithmetic
    is elementwise, so on arrays it gives every column as the scalar call would -- unless
    some step is zero, where it switches all columns to another formula (for subnormal
    steps), so then each is done alone."""
    if np.any(stop == start):
        return [np.linspace(a, b, n) for a, b in zip(start, stop, strict=True)]
    return list(np.linspace(start, stop, n).T)


def _weakest(spec: ControllerSpec) -> tuple[float, np.ndarray]:
    """The weakest best rule activation found over the input domain, and where."""
    ints, floats = pack(spec)
    n_in = len(spec.inputs)
    per_axis = max(3, int(GRID_BUDGET ** (1.0 / n_in)))
    marks = _axis_marks(spec)
    axes = _axis_candidates(spec, per_axis, marks)
    while math.prod(len(a) for a in axes) > 2 * GRID_BUDGET and per_axis > 3:
        per_axis = max(3, per_axis // 2)
        axes = _axis_candidates(spec, per_axis, marks)
    while math.prod(len(a) for a in axes) > 8 * GRID_BUDGET:
        # Many terms on many inputs: thin the candidate lists evenly.
        axes = [a[::2] if len(a) > 3 else a for a in axes]
    best, shape = _grid_best(ints, floats, axes)
    k = int(np.argmin(best))
    point = np.array([a[i] for a, i in zip(axes, np.unravel_index(k, shape), strict=True)],
                     dtype=np.float64)
    worst = float(best[k])
    # Refine around the worst grid point: shrinking local grids, a few rounds.
    step = np.array([(v.range[1] - v.range[0]) / max(per_axis - 1, 1) for v in spec.inputs])
    lo = np.array([v.range[0] for v in spec.inputs], dtype=np.float64)
    hi = np.array([v.range[1] for v in spec.inputs], dtype=np.float64)
    worst = float(_refine(ints, floats, point, step, 9 if n_in <= 3 else 5, lo, hi, worst,
                          REFINE_ROUNDS))
    return worst, point


def completeness(spec: ControllerSpec, *, epsilon: float = DEFAULT_EPSILON) -> list[Finding]:
    """Search the input domain for the point where the best rule fires least."""
    worst, point = _weakest(spec)
    where = ", ".join(f"{v.name}={_fmt(x)}" for v, x in zip(spec.inputs, point, strict=True))
    if worst < NO_FIRE_LEVEL:
        return [Finding(
            severity="error", check="completeness",
            message=f"no rule applies at {where} (best firing degree {worst:.3g}); there the "
                    f"controller can only output its fallback value "
                    f"{_fmt(spec.fallback_value())}. Add a rule or widen a term.")]
    if worst < epsilon:
        return [Finding(
            severity="warning", check="completeness",
            message=f"at {where} the best rule fires only at {worst:.3g} (below {epsilon:g}); "
                    "the output there rests on weak evidence and reacts strongly to noise.")]
    return []
